"""``sb2g demo``: the four methods on the default office, in one vmapped call, then the paper's figures.

``run`` runs one episode of the default two-floor office per method (``sb2g``, ``coverage``,
``coverage_inspect``, ``oracle``; the same world, seed and start for each) as ONE batch: the
methods differ only by traced ``MethodFlags``, so a single compiled ``vmap`` runs all four (a
study with ``mix_methods``; ``study.run_study`` writes a normal results folder, so ``sb2g plot``
works on it too). It then writes the three figures of ``plots`` and prints a table of the
per-method metrics. On a 2-core CPU the default ``DEFAULT_DURATION`` = 200 simulated seconds takes
about 4 to 5 minutes, half of it compiling; the paper's episodes are 700 s (``sb2g study``).

``run_belief`` is the earlier scripted demo of the belief core alone (``sb2g demo --belief``): a
robot walks a corridor past a fire extinguisher and a look-alike; detections are sampled from
the observation model (with the confusion that makes a distractor look like an extinguisher),
the update ``tau`` with gated data association, negative information from missed detections,
and the belief sets of DESIGN section 7. The whole walk is one jitted ``lax.scan``.
"""

from __future__ import annotations

import pathlib
import textwrap
import time

import jax
import jax.numpy as jnp
import numpy as np

from sb2g_jax import belief as bel
from sb2g_jax import episode as ep
from sb2g_jax import observation as obs
from sb2g_jax import plots, study
from sb2g_jax.config import CLASS_NAMES, FIRE_EXTINGUISHER, OTHER, SensorParams, TransitionThresholds
from sb2g_jax.grid import OccupancyGrid

DEFAULT_DURATION = 200.0  # s simulated per episode: under 5 minutes on a 2-core CPU, compile included
DEFAULT_OUT = "sb2g_demo"
PAPER_DURATION = 700.0  # s: the paper's episodes (DESIGN section 8)
# What one short episode per method can and cannot show, said before and after the run.
SHOWS = ("what this shows: how each method explores one office and what it inspects in {duration:g} s. "
         "What it cannot show: the paper's comparison. That needs {paper:g} s episodes over many offices: on 20 "
         "offices x 700 s, SB2G inspected 9.30 of 10 objects, coverage + inspection 6.30, coverage 5.25 "
         "(README, benchmarks/RESULTS.md); at {duration:g} s the methods have covered too little of the office to "
         "be told apart, and one episode per method says nothing about spread.")
PAPER_COMMAND = ("sb2g study --methods sb2g,coverage_inspect,coverage --episodes 5 --duration 700 "
                 "--out runs/paper")


def demo_spec(*, duration: float = DEFAULT_DURATION, seed: int = 0, methods=ep.METHODS) -> study.StudySpec:
    """The demo as a study: one office episode per method, all methods in one batch."""
    n = jax.local_device_count()
    batch = -(-len(methods) // n) * n  # a multiple of the device count (padding repeats an episode)
    return study.StudySpec(methods=tuple(methods), worlds=(study.OFFICE,), episodes=1, duration=float(duration),
                           seed=int(seed), batch_size=batch, mix_methods=True)


def metrics_table(summary: dict, methods) -> str:
    """A small text table of the per-method metrics of a study (means over its episodes)."""
    lines = [f"  {'method':<18}{'inspected':>10}{'false':>7}{'path (m)':>10}{'all done at (s)':>17}{'failed':>8}"]
    for m in methods:
        r = summary[m]
        tta = r["time_to_all_mean"]
        count = f"{r['inspected_mean']:.3g}/{r['objects_mean']:.3g}"
        done = "-" if tta is None else f"{tta:.0f}"
        failed = f"{r['failures_mean']:.2g}"
        lines.append(f"  {m:<18}{count:>10}{r['false_inspections_mean']:>7.3g}{r['path_length_mean']:>10.1f}"
                     f"{done:>17}{failed:>8}")
    return "\n".join(lines)


def what_it_shows(duration: float) -> str:
    """The plain statement of what a demo of ``duration`` s can and cannot show (``SHOWS``)."""
    if duration >= PAPER_DURATION:
        return (f"what this shows: one {duration:g} s episode per method in one office, the paper's episode length; "
                "the paper's comparison is a mean over many offices: " + PAPER_COMMAND)
    return SHOWS.format(duration=duration, paper=PAPER_DURATION)


def run(*, duration: float = DEFAULT_DURATION, seed: int = 0, out_dir=DEFAULT_OUT, methods=ep.METHODS,
        say=print, live=None, force: bool = False) -> dict:
    """Runs the demo into ``out_dir`` (a study folder) and writes its figures; returns a dict with the
    ``summary``, the ``figures`` written and the ``wall`` seconds.

    A folder that already holds this demo is reused (resumed or only re-plotted); one holding
    another study raises ``study.DifferentStudyError`` and is not touched; a non-empty folder
    holding no study raises ``study.NotEmptyError`` unless ``force``.
    """
    t0 = time.perf_counter()
    spec = demo_spec(duration=duration, seed=seed, methods=methods).validate()
    out = pathlib.Path(out_dir)
    say(f"sb2g demo: {len(spec.methods)} methods ({', '.join(spec.methods)}) x 1 episode of {spec.duration:g} s "
        f"on the default two-floor office (seed {spec.seed}), one vmapped batch on {jax.devices()[0].device_kind}")
    say(textwrap.fill(what_it_shows(spec.duration), 100, subsequent_indent="  "))
    summary = study.run_study(spec, out, progress=None, live=live if live is not None else study.ProgressLine(),
                              force=force)
    figures = plots.write_figures(out)
    wall = time.perf_counter() - t0
    say(metrics_table(summary, spec.methods))
    say("figures:")
    for p in figures:
        say(f"  {p}")
    say(f"results in {out} (sb2g plot {out} redraws the figures); wall {wall:.0f} s.")
    if spec.duration < PAPER_DURATION:
        say(f"The paper's finding needs {PAPER_DURATION:g} s episodes over many offices: {PAPER_COMMAND}")
    return {"summary": summary, "figures": figures, "wall": wall}


# A 20 m x 4 m corridor (0.25 m cells) walled on both long sides.
_RES = 0.25
_OBJECTS = np.array([[8.0, 1.9, 0.6], [14.0, -1.9, 0.6]], dtype=np.float32)  # extinguisher, distractor
_TRUE_CLASS = np.array([FIRE_EXTINGUISHER, OTHER], dtype=np.int32)


def corridor_grid() -> OccupancyGrid:
    data = np.zeros((18, 84), dtype=np.int8)
    data[0, :] = 1
    data[-1, :] = 1
    return OccupancyGrid.create(data, _RES, origin=(-1.0, -2.25))


def _walk(params, grid, key, num_steps: int):
    poses = jnp.stack([jnp.linspace(0.0, 19.0, num_steps), jnp.zeros(num_steps), jnp.zeros(num_steps),
                       jnp.zeros(num_steps)], -1)
    objects = jnp.asarray(_OBJECTS)
    classes = jnp.asarray(_TRUE_CLASS)

    def step(b, inputs):
        pose, k = inputs
        keys = jax.random.split(k, objects.shape[0])
        det = jax.vmap(lambda kk, y, c: obs.sample_detection(kk, params, pose, y, 0.0, c, grid))(keys, objects, classes)
        frame = det  # the sampled detections, vmapped over objects, are a frame (object_id unknown)
        b = b.replace(robot=b.robot.replace(mean=pose))
        b = bel.update(b, frame, params, grid)
        return b, (det.mask, det.label, b.objects.class_probs, b.objects.active)

    b0 = bel.init_belief(4, poses[0])
    return jax.lax.scan(step, b0, (poses, jax.random.split(key, num_steps)))


def run_belief(seed: int = 0, num_steps: int = 39, out=print) -> dict:
    """Runs the walk and prints what happens. Returns the final class beliefs of the opened slots."""
    params = SensorParams.default()
    thresholds = TransitionThresholds.default()
    grid = corridor_grid()
    out("sb2g demo: belief core on a scripted corridor walk (default sensor model)")
    out(f"  objects: fire extinguisher at {_OBJECTS[0, :2].tolist()}, FE-like distractor at {_OBJECTS[1, :2].tolist()}")
    t0 = time.perf_counter()
    final, (detected, labels, probs, active) = jax.jit(_walk, static_argnums=3)(params, grid, jax.random.PRNGKey(seed), num_steps)
    jax.block_until_ready(final)
    out(f"  {num_steps} steps jitted and run in {time.perf_counter() - t0:.2f} s on {jax.devices()[0].device_kind}")
    detected, labels, probs, active = map(np.asarray, (detected, labels, probs, active))
    for k in range(0, num_steps, 4):
        seen = [f"obj{i}->{CLASS_NAMES[labels[k, i]]}" for i in range(2) if detected[k, i]]
        slots = [f"slot{j} p(FE)={probs[k, j, FIRE_EXTINGUISHER]:.2f} p(other)={probs[k, j, OTHER]:.2f}"
                 for j in range(probs.shape[1]) if active[k, j]]
        out(f"  t={k:2d} x={19.0 * k / (num_steps - 1):5.1f} m  detections: {', '.join(seen) or '-':38s} {'; '.join(slots)}")
    result = {}
    robot_end = np.asarray(final.robot.mean)
    sets = bel.belief_sets(final.objects, final.robot.mean, FIRE_EXTINGUISHER, thresholds)
    for j in np.flatnonzero(np.asarray(final.objects.active)):
        mean = np.asarray(final.objects.mean[j])
        p = np.asarray(final.objects.class_probs[j])
        where = "search set (worth an active search)" if bool(sets.search[j]) else (
            "reject set (not an extinguisher)" if bool(sets.reject[j]) else "neither set yet")
        out(f"  final slot {j}: mean=({mean[0]:.2f}, {mean[1]:.2f}) "
            f"class={CLASS_NAMES[int(p.argmax())]} p={p.max():.2f} -> {where}")
        result[int(j)] = p
    out(f"  detections dropped for lack of slots: {int(final.dropped)}; robot ended at x={robot_end[0]:.1f} m")
    return result
