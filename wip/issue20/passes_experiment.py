"""sb2g on a ROS map as two-floor worlds: coverage_passes 1 vs 2 (one compile, per-episode EpisodeParams)."""
import sys, time, warnings, dataclasses
import jax, jax.numpy as jnp, numpy as np
from sb2g_jax import episode as ep, study as st, world, diagnostics
map_yaml, n, duration = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
method = sys.argv[4] if len(sys.argv) > 4 else "sb2g"
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    ws = [world.from_ros_map(map_yaml, jax.random.PRNGKey(i), num_floors=2) for i in range(n)]
worlds = world.stack_worlds(ws + ws)
keys = jnp.concatenate([jax.random.split(jax.random.PRNGKey(7), n)] * 2)
cfg = ep.config_for(ep.EpisodeConfig(duration=duration), worlds)
p = cfg.params()
per = jax.tree.map(lambda x: jnp.stack([jnp.asarray(x)] * (2 * n)), p)
per = dataclasses.replace(per, coverage_passes=jnp.asarray([1.0] * n + [2.0] * n, jnp.float32))
t0 = time.time()
final, trace = st.run_batch(cfg, worlds, keys, ep.method_flags(method), chunk=50,
                            params=st.StudyParams(episode=per), axes=(None, None, None, None, 0))
interest = np.asarray(jax.vmap(ep.interest_mask)(worlds))
insp = np.asarray(final.inspected) & interest
print(f"{method} {map_yaml.split('/')[-2]} {n} placements x {duration:g} s, wall {time.time()-t0:.0f} s")
for j, passes in enumerate((1, 2)):
    rows = slice(j * n, (j + 1) * n)
    got = insp[rows].sum(1); tot = interest[rows].sum(1)
    print(f"  coverage_passes={passes}: inspected {got.tolist()} of {tot.tolist()}, mean {got.mean():.2f}, all {int((got == tot).sum())}/{n}")
