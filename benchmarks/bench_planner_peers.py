"""Peers of the branch-and-bound planner, measured in the same run on the same problems (issue 18).

Every planner solves the problem of ``sb2g_jax.bnb.search`` (DESIGN.md section 5): choose ``T``
of the ``n`` motion primitives (drawn from ``key_prim``) minimising the CRN objective ``J_K`` (its
uniforms from ``key_obs``; ``key_prim, key_obs = jax.random.split(key)``). Each planner's final
sequence is scored the same way, ``expected_entropy(mean, cov, class_probs, poses[None], params,
key_obs, K, grid)[0]`` of its ``bnb.rollout`` poses (``+inf`` if a step is blocked), with the
instance's key, the one ``bnb.search`` gets. Per config, a markdown table: the share of instances
on which the planner is within 1e-4 nats of the best value any planner found on that instance,
the mean gap to that best (with the half-width of its 95% interval, ``measure.interval95``), the
median run time (``measure.timed``; compilation is measured apart, on the first instance), and
the nodes it expanded (median over instances).

Planners:

* **bnb** -- ``bnb.search`` with the config's node budget (``PlannerConfig`` defaults otherwise:
  expansion batch 64, frontier 16384, beam 8, unless given). **bnb beam only** is the same call
  with ``node_budget=1``: the loop never runs, so its plan is bnb's beam incumbent.
* **random shooting** -- ``S`` sequences of primitive indices, uniform and independent, scored in
  one batch by ``expected_entropy`` (in chunks of ``--chunk`` under ``lax.map``), best kept.
* **CEM** -- a categorical distribution per step over the ``n`` primitives (uniform at first);
  ``--cem-iters`` iterations of: sample ``P`` sequences, score them, refit each step's
  distribution to ``alpha * (elite frequencies) + (1 - alpha) * (old)`` with the best
  ``--cem-elite`` fraction as elites (``alpha = --cem-alpha``); the best sequence seen is kept.
* **mctx** -- ``mctx.gumbel_muzero_policy`` over the primitive tree, batch 1. The embedding is
  the partial sequence: step index, the ``[T]`` primitive indices so far, the last pose and
  whether every step so far is free. ``recurrent_fn`` appends a primitive (reward 0, discount 1);
  the value of a node is minus ``J_K`` of its prefix **completed by the default primitive 0
  (stand still)** -- a full-length sequence, so every value is the DESIGN value of some complete
  sequence -- shifted by ``J_K`` of standing still for ``T`` steps (mctx's completed-Q transform
  rescales Q by its min and max, so the shift changes nothing) and ``-1`` for a blocked prefix.
  The prior is uniform over the primitives whose next step is free (blocked ones get logit -1e9;
  at the root they are ``invalid_actions``); ``max_depth = T``, ``max_num_considered_actions = n``.
  The plan is the best completed sequence of any node in the search tree.
* **POUCT** -- ``pomdp_py.POUCT`` on the CPU (pure Python tree search) on a tiny POMDP with the
  same model: the state is the primitive prefix (its length is the step index), the actions are
  the ``n`` primitives, transitions are deterministic, there is one observation, the reward is 0
  except on the step that completes the sequence, where it is ``J_K(stand still) - J_K(sequence)``
  (-1 if a step is blocked; each full sequence's ``J_K`` is one jitted call, memoised); discount 1,
  ``max_depth = T``, exploration constant 1, random rollouts, planning-time budgets of
  ``--pouct-budgets`` seconds. The plan is the best complete sequence whose reward it computed.

Sizes: shooting's ``S``, CEM's ``P`` and mctx's simulations are set so that their run time on the
first instance matches bnb's median over the instances (a pilot size, then up to three sizes scaled
by the time ratio until within 20%; the closest is kept, so a row's median can still be off by
that much or more on a shared machine); ``nodes expanded`` is sequences for shooting,
samples (``iterations x P``) for CEM, simulations for mctx and POUCT, ``nodes_expanded`` for bnb.

Instances: a robot in the left half of a 16 m x 16 m grid (0.25 m cells) and a target belief
(mean within 4 m of it, random covariance and class belief), as ``bench_planner``; odd instances
are in the room with walls of ``sb2g_jax.bench_kernels._room`` (a wall with a 2 m door), even
ones on a grid of the same size with no walls (so all share one compiled program of each
planner). When ``n^T <= --exhaustive-max`` a line compares the best of the planners with
``bnb.exhaustive``.

mctx and pomdp-py are optional (``pip install '.[bench]'``): without them their rows say so.

Usage::

    python benchmarks/bench_planner_peers.py                        # (12, 4, K=16, 256), (20, 8, K=32, 8192)
    python benchmarks/bench_planner_peers.py --configs 12:4:16:256 --instances 10
    python benchmarks/bench_planner_peers.py --configs 3:2:4:8 --instances 2 --pouct-budgets 0.01   # tiny
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import importlib
import random
import statistics
import sys

import jax
import jax.numpy as jnp
import numpy as np

from sb2g_jax import SensorParams, bnb, entropy
from sb2g_jax.bench_kernels import _room
from sb2g_jax.config import PlannerConfig
from sb2g_jax.grid import OccupancyGrid
from sb2g_jax.measure import interval95, timed

INSTALL_NOTE = "not installed: pip install '.[bench]'"
TOL = 1e-4  # nats: "found the best"
BLOCKED = -1.0  # score (improvement over standing still) of a sequence with a blocked step


def _optional(name):
    try:
        return importlib.import_module(name)
    except ImportError:
        return None


# ----------------------------------------------------------------------------- instances, objective


def _instances(count: int, seed: int):
    """``count`` tuples ``(mean, cov, class_probs, robot_pose, grid, key)``; odd ones in the room."""
    rng = np.random.RandomState(seed)
    room, open_ = _room(64), OccupancyGrid.create(np.zeros((64, 64), np.int8), 0.25, (0.0, 0.0))
    out = []
    for i in range(count):
        robot = np.array([rng.uniform(2, 6), rng.uniform(2, 14), 0.5, rng.uniform(-np.pi, np.pi)], np.float32)
        mean = np.array([*(robot[:2] + rng.uniform(-4, 4, 2)), rng.uniform(0.2, 1.0)], np.float32)
        a = rng.normal(size=(3, 3)) * 0.5
        cov = (a @ a.T + 0.1 * np.eye(3)).astype(np.float32)
        probs = rng.dirichlet(np.ones(4)).astype(np.float32)
        out.append((jnp.asarray(mean), jnp.asarray(cov), jnp.asarray(probs), jnp.asarray(robot),
                    room if i % 2 else open_, jax.random.PRNGKey(100 + i)))
    return out


def _values(inst, indices, params, config):
    """DESIGN section 5 value of each index sequence ``[S, T]`` (inf if a step is blocked). ``[S]``."""
    mean, cov, probs, robot, grid, key = inst
    key_prim, key_obs = jax.random.split(key)
    prims = bnb.motion_primitives(key_prim, config)
    poses, valid = jax.vmap(lambda idx: bnb.rollout(robot, prims, idx, grid, config.dt))(indices)
    v = entropy.expected_entropy(mean, cov, probs, poses, params, key_obs, config.num_samples, grid,
                                 w_pose=config.w_pose, w_class=config.w_class)
    return jnp.where(valid[:, -1], v, jnp.inf)


def _chunked_values(inst, indices, params, config, chunk):
    s = indices.shape[0]
    if s <= chunk:
        return _values(inst, indices, params, config)
    pad = -s % chunk  # padded sequences are scored and dropped
    padded = jnp.concatenate([indices, jnp.zeros((pad, config.horizon), indices.dtype)])
    return jax.lax.map(lambda c: _values(inst, c, params, config),
                       padded.reshape(-1, chunk, config.horizon)).reshape(-1)[:s]


def _round_up(x: int, quantum: int) -> int:
    return max(quantum, -(-int(x) // quantum) * quantum)


# ----------------------------------------------------------------------------- planners (jitted)


def _bnb_fn(params, config):
    return jax.jit(lambda m, c, p, r, g, k: bnb.search(m, c, p, r, g, params, config, k))


def _shooting_fn(params, config, size, chunk):
    def plan(*inst):
        key = jax.random.fold_in(inst[-1], 1)
        idx = jax.random.randint(key, (size, config.horizon), 0, config.num_primitives, jnp.int32)
        vals = _chunked_values(inst, idx, params, config, chunk)
        return idx[jnp.argmin(vals)], jnp.int32(size)
    return jax.jit(plan)


def _cem_fn(params, config, pop, chunk, iters, elite_frac, alpha):
    n, horizon = config.num_primitives, config.horizon
    elites = max(1, int(round(elite_frac * pop)))

    def plan(*inst):
        def body(carry, key):
            logp, best_v, best_idx = carry
            idx = jax.random.categorical(key, logp, axis=-1, shape=(pop, horizon)).astype(jnp.int32)
            vals = _chunked_values(inst, idx, params, config, chunk)
            _, top = jax.lax.top_k(-vals, elites)
            w = jnp.isfinite(vals[top]).astype(jnp.float32)  # elites with no blocked step
            freq = jnp.einsum("e,etn->tn", w, jax.nn.one_hot(idx[top], n)) / jnp.maximum(jnp.sum(w), 1.0)
            old = jnp.exp(logp)
            probs = jnp.where(jnp.sum(w) > 0, alpha * freq + (1 - alpha) * old, old)
            j = jnp.argmin(vals)
            better = vals[j] < best_v
            return (jnp.log(probs), jnp.where(better, vals[j], best_v),
                    jnp.where(better, idx[j], best_idx)), None

        keys = jax.random.split(jax.random.fold_in(inst[-1], 2), iters)
        init = (jnp.full((horizon, n), -jnp.log(n)), jnp.float32(jnp.inf), jnp.zeros(horizon, jnp.int32))
        (_, _, best_idx), _ = jax.lax.scan(body, init, keys)
        return best_idx, jnp.int32(iters * pop)
    return jax.jit(plan)


def _mctx_fn(mctx, params, config, sims):
    n, horizon, dt = config.num_primitives, config.horizon, config.dt

    def plan(*inst):
        mean, cov, probs, robot, grid, key = inst
        key_prim, _ = jax.random.split(key)
        prims = bnb.motion_primitives(key_prim, config)

        def completed(path, depth):  # prefix path[:depth], then primitive 0 (stand still)
            return jnp.where(jnp.arange(horizon) < depth, path, 0)

        def j_of(full):
            return _values(inst, full[None], params, config)[0]

        j_stop = j_of(jnp.zeros(horizon, jnp.int32))

        def next_free(pose):
            nxt = jax.vmap(lambda c: bnb.step_pose(pose, c, dt))(prims)
            return jax.vmap(lambda e: bnb.step_valid(grid, pose, e))(nxt)

        def recurrent(_params, _rng, action, emb):
            def one(a, e):
                pose = bnb.step_pose(e["pose"], prims[a], dt)
                ok = e["ok"] & bnb.step_valid(grid, e["pose"], pose)
                path = e["path"].at[e["depth"]].set(a, mode="drop")
                depth = jnp.minimum(e["depth"] + 1, horizon)
                v = j_of(completed(path, depth))
                score = jnp.where(ok & jnp.isfinite(v), j_stop - v, BLOCKED)
                logits = jnp.where(next_free(pose), 0.0, -1e9)
                return (mctx.RecurrentFnOutput(reward=jnp.float32(0.0), discount=jnp.float32(1.0),
                                               prior_logits=logits, value=score),
                        dict(depth=depth, path=path, pose=pose, ok=ok, score=score))
            return jax.vmap(one)(action, emb)

        free0 = next_free(robot)
        root_emb = dict(depth=jnp.int32(0), path=jnp.zeros(horizon, jnp.int32), pose=robot, ok=jnp.array(True),
                        score=jnp.float32(0.0))
        root = mctx.RootFnOutput(prior_logits=jnp.where(free0, 0.0, -1e9)[None], value=jnp.zeros(1),
                                 embedding=jax.tree_util.tree_map(lambda x: x[None], root_emb))
        out = mctx.gumbel_muzero_policy(params=(), rng_key=jax.random.fold_in(key, 3), root=root,
                                        recurrent_fn=recurrent, num_simulations=sims,
                                        invalid_actions=(~free0)[None], max_depth=horizon,
                                        max_num_considered_actions=n)
        tree = out.search_tree
        emb = jax.tree_util.tree_map(lambda x: x[0], tree.embeddings)
        score = jnp.where(tree.node_visits[0] > 0, emb["score"], -jnp.inf)
        b = jnp.argmax(score)
        return completed(emb["path"][b], emb["depth"][b]), jnp.int32(sims)
    return jax.jit(plan)


# ----------------------------------------------------------------------------- POUCT (pomdp_py)


def _pouct_planner(pomdp_py, params, config):
    """``plan(inst, budget_s, seed) -> (indices, simulations)``; compiles the value function first."""
    horizon, n = config.horizon, config.num_primitives
    value_fn = jax.jit(lambda m, c, p, r, g, k, idx: _values((m, c, p, r, g, k), idx[None], params, config)[0])

    class State(pomdp_py.State):
        def __init__(self, prefix):
            self.prefix = prefix

        def __hash__(self):
            return hash(self.prefix)

        def __eq__(self, other):
            return isinstance(other, State) and self.prefix == other.prefix

    class Action(pomdp_py.Action):
        def __init__(self, index):
            self.index = index

        def __hash__(self):
            return self.index

        def __eq__(self, other):
            return isinstance(other, Action) and self.index == other.index

    class Obs(pomdp_py.Observation):
        def __hash__(self):
            return 0

        def __eq__(self, other):
            return isinstance(other, Obs)

    actions, obs = [Action(i) for i in range(n)], Obs()

    class Transition(pomdp_py.TransitionModel):
        def sample(self, state, action):
            if len(state.prefix) >= horizon:
                return state
            return State(state.prefix + (action.index,))

        def probability(self, next_state, state, action):
            return float(next_state == self.sample(state, action))

    class Observe(pomdp_py.ObservationModel):
        def sample(self, next_state, action):
            return obs

        def probability(self, observation, next_state, action):
            return 1.0

    class Reward(pomdp_py.RewardModel):
        def __init__(self, score):
            self.score = score

        def sample(self, state, action, next_state):
            if len(state.prefix) == horizon - 1 and len(next_state.prefix) == horizon:
                return self.score(next_state.prefix)
            return 0.0

    class Policy(pomdp_py.RolloutPolicy):
        def sample(self, state):
            return random.choice(actions)

        def rollout(self, state, history=None):
            return random.choice(actions)

        def get_all_actions(self, state=None, history=None):
            return actions

    def plan(inst, budget_s, seed):
        memo = {}
        j_stop = float(value_fn(*inst, jnp.zeros(horizon, jnp.int32)))

        def score(prefix):
            if prefix not in memo:
                v = float(value_fn(*inst, jnp.asarray(prefix, jnp.int32)))
                memo[prefix] = j_stop - v if np.isfinite(v) else BLOCKED
            return memo[prefix]

        random.seed(seed)
        policy = Policy()
        agent = pomdp_py.Agent(pomdp_py.Histogram({State(()): 1.0}), policy, Transition(), Observe(), Reward(score))
        planner = pomdp_py.POUCT(max_depth=horizon, planning_time=budget_s, num_sims=-1, discount_factor=1.0,
                                 exploration_const=1.0, rollout_policy=policy)
        planner.plan(agent)
        best = max(memo, key=memo.get) if memo else (0,) * horizon
        return np.asarray(best, np.int32), int(planner.last_num_sims)

    value_fn(*_instances(1, 0)[0], jnp.zeros(horizon, jnp.int32)).block_until_ready()  # compile
    return plan


# ----------------------------------------------------------------------------- measurement


def _run(fn, instances, repeats, first=None):
    """Per instance: (run seconds, output); compile seconds from the first instance."""
    times, outs, compile_s = [], [], 0.0
    for i, inst in enumerate(instances):
        if i == 0 and first is not None:
            t, out = first
            times.append(t.run_s)
            outs.append(out)
            compile_s = t.compile_s
            continue
        got = []
        t = timed(lambda: got.append(fn(*inst)) or got[-1], repeats=repeats)
        if i == 0:
            compile_s = t.compile_s
        times.append(t.run_s)
        outs.append(got[-1])
    return compile_s, times, outs


def _matched(build, size, target_s, inst, repeats, quantum, name, tries=4):
    """A size whose run on ``inst`` takes about ``target_s``: (size, fn, (timing, output) at that size).

    Each try scales the size by the time ratio, with the exponent fitted to the last two tries (run
    time is not always linear in the size: mctx's per-simulation cost grows with its tree).
    """
    seen = []  # (size, seconds)
    best = None
    for _ in range(tries):
        fn = build(size)
        got = []
        t = timed(lambda: got.append(fn(*inst)) or got[-1], repeats=repeats)
        print(f"    {name}: size {size} -> {t.run_s * 1e3:.1f} ms (target {target_s * 1e3:.1f} ms)", flush=True)
        seen.append((size, max(t.run_s, 1e-6)))
        if best is None or abs(np.log(t.run_s / target_s)) < abs(np.log(best[2][0].run_s / target_s)):
            best = (size, fn, (t, got[-1]))
        if abs(t.run_s / target_s - 1) <= 0.2:
            break
        power = 1.0
        if len(seen) > 1 and seen[-1][0] != seen[-2][0]:
            (s1, t1), (s2, t2) = seen[-2:]
            power = float(np.clip(np.log(t2 / t1) / np.log(s2 / s1), 0.5, 2.0))
        new = _round_up(size * (target_s / seen[-1][1]) ** (1.0 / power), quantum)
        if new in [sz for sz, _ in seen]:
            break
        size = new
    return best


def bench_config(args, params, n, horizon, k, budget, count, mctx, pomdp_py):
    kw = dict(horizon=horizon, num_primitives=n, num_samples=k, node_budget=budget)
    for name in ("expansion_batch", "frontier_capacity", "beam_width", "dive_batch", "shooting_samples"):
        if getattr(args, name) is not None:
            kw[name] = getattr(args, name)
    base = PlannerConfig.cpu_small() if args.preset == "cpu_small" else PlannerConfig()
    config = dataclasses.replace(base, **kw).validate()
    assert config.include_stop, "mctx's and POUCT's values complete a prefix with primitive 0 (stand still)"
    instances = _instances(count, args.seed)
    final = jax.jit(lambda m, c, p, r, g, kk, idx: _values((m, c, p, r, g, kk), idx[None], params, config)[0])
    rows = []  # dicts: name, values [count], times [count], nodes [count], compile_s

    def add(name, compile_s, times, indices, nodes):
        vals = [float(final(*inst, jnp.asarray(idx, jnp.int32))) for inst, idx in zip(instances, indices)]
        rows.append(dict(name=name, values=vals, times=times, nodes=nodes, compile_s=compile_s, indices=indices))
        print(f"  {name}: median {statistics.median(times) * 1e3:.1f} ms, values "
              f"{' '.join(f'{v:.4f}' for v in vals)}", flush=True)

    print(f"\n## n={n}, T={horizon}, K={k}, node budget {budget}: {count} instances", flush=True)
    fn = _bnb_fn(params, config)
    c, times, outs = _run(fn, instances, args.repeats)
    add(f"bnb (budget {budget})", c, times, [np.asarray(o.indices) for o in outs],
        [int(o.nodes_expanded) for o in outs])
    bnb_out = outs
    target = statistics.median(times)
    beam_out = None
    if not args.no_beam:
        beam_cfg = PlannerConfig(**{**kw, "node_budget": 1}).validate()
        c, times, outs = _run(_bnb_fn(params, beam_cfg), instances, args.repeats)
        add("bnb beam only (budget 1)", c, times, [np.asarray(o.indices) for o in outs],
            [int(o.nodes_expanded) for o in outs])
        beam_out = outs

    def sampled(name, build, size0, quantum):
        if args.fixed_sizes:  # no matching (the smoke test): one compile per planner
            size0 = args.fixed_sizes[name]
            return size0, *_run(build(size0), instances, args.repeats)
        size, fn, first = _matched(build, size0, target, instances[0], args.repeats, quantum, name)
        c, times, outs = _run(fn, instances, args.repeats, first=first)
        return size, c, times, outs

    chunk = args.chunk
    size, c, times, outs = sampled("random shooting", lambda s: _shooting_fn(params, config, s, min(s, chunk)),
                                   _round_up(256, min(256, chunk)), min(256, chunk))
    add(f"random shooting (S={size})", c, times, [np.asarray(o[0]) for o in outs], [int(o[1]) for o in outs])
    iters = args.cem_iters
    size, c, times, outs = sampled(
        "CEM", lambda p: _cem_fn(params, config, p, min(p, chunk), iters, args.cem_elite, args.cem_alpha),
        _round_up(64, min(64, chunk)), min(64, chunk))
    add(f"CEM ({iters} x {size})", c, times, [np.asarray(o[0]) for o in outs], [int(o[1]) for o in outs])
    skipped = []
    if mctx is None:
        skipped.append(f"mctx Gumbel MuZero: {'skipped (--no-mctx)' if args.no_mctx else INSTALL_NOTE}")
    else:
        size, c, times, outs = sampled("mctx", lambda s: _mctx_fn(mctx, params, config, s), 256, 8)
        add(f"mctx Gumbel MuZero ({size} sims)", c, times, [np.asarray(o[0]) for o in outs],
            [int(o[1]) for o in outs])
    if pomdp_py is None:
        skipped.append(f"POUCT (pomdp_py): {'skipped (--no-pouct)' if args.no_pouct else INSTALL_NOTE}")
    else:
        plan = _pouct_planner(pomdp_py, params, config)
        for budget_s in args.pouct_budgets:
            times, idxs, sims = [], [], []
            for i, inst in enumerate(instances):
                got = []
                t = timed(lambda: got.append(plan(inst, budget_s, i)) or got[-1], repeats=1)
                times.append(t.run_s)
                idxs.append(got[-1][0])
                sims.append(got[-1][1])
            add(f"POUCT {budget_s * 1e3:g} ms (CPU)", 0.0, times, idxs, sims)

    best = np.min(np.array([r["values"] for r in rows]), axis=0)
    print(f"\n### Planner peers: n={n}, T={horizon}, K={k}, node budget {budget}, {count} instances "
          f"({(count + 1) // 2} open, {count // 2} room), {jax.devices()[0].device_kind}\n")
    print(f"| planner | within {TOL:g} of best | mean gap to best (nats, ±95%) | median ms | nodes expanded "
          "(median) | compile s |")
    print("|---|---:|---:|---:|---:|---:|")
    for r in rows:
        gap = np.array(r["values"]) - best
        hit = float(np.mean(gap <= TOL))
        m, h = interval95(gap) if np.all(np.isfinite(gap)) else (float("inf"), float("nan"))
        print(f"| {r['name']} | {hit:.0%} | {m:.4f} ± {h:.4f} | {statistics.median(r['times']) * 1e3:.1f} | "
              f"{statistics.median(r['nodes']):g} | {r['compile_s']:.1f} |")
    for s in skipped:
        print(f"| {s} | - | - | - | - | - |")
    rescored = max(abs(float(o.value) - v) for o, v in zip(bnb_out, rows[0]["values"]))
    optimal = sum(bool(o.optimal) for o in bnb_out)
    beam = ""
    if beam_out is not None:
        same = sum(bool(np.array_equal(np.asarray(a.indices), np.asarray(b.indices))) for a, b in zip(bnb_out, beam_out))
        beam = f"bnb's plan is its beam incumbent on {same}/{count} instances; "
    gaps = np.array([float(o.value - o.lower_bound) for o in bnb_out])
    print(f"\n{beam}bnb proven optimal on {optimal}/{count}; certified gap (value - lower_bound) <= 0.05 nats on "
          f"{int(np.sum(gaps <= 0.05))}/{count}, median {np.median(gaps):.4f}, max {np.max(gaps):.4f}; "
          f"|result.value - rescored value| <= {rescored:.1e}.")
    beaters = [r["name"] for r in rows[1:] if any(v < b - TOL for v, b in zip(r["values"], rows[0]["values"]))]
    print(f"Planners better than bnb by more than {TOL:g} on some instance: {', '.join(beaters) or 'none'}.")
    if n ** horizon <= args.exhaustive_max:
        ex = jax.jit(lambda m, c, p, r, g, kk: bnb.exhaustive(m, c, p, r, g, params, config, kk))
        opt = np.array([float(ex(*inst).value) for inst in instances])
        print(f"Exhaustive optimum (n^T = {n ** horizon}): the best of the planners is within {TOL:g} of it on "
              f"{int(np.sum(best - opt <= TOL))}/{count} instances; bnb on "
              f"{int(np.sum(np.array(rows[0]['values']) - opt <= TOL))}/{count}.")
    return rows


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--configs", default="12:4:16:256,20:8:32:8192", help="comma list of n:T:K:node_budget")
    parser.add_argument("--instances", default="10,3", help="instances per config (one value, or one per config)")
    parser.add_argument("--pouct-budgets", default="0.01,0.1,1", help="POUCT planning times (s), comma list")
    parser.add_argument("--repeats", type=int, default=1, help="timed calls per instance (median)")
    parser.add_argument("--chunk", type=int, default=2048, help="sequences scored per lax.map step")
    parser.add_argument("--cem-iters", type=int, default=5)
    parser.add_argument("--cem-elite", type=float, default=0.1)
    parser.add_argument("--cem-alpha", type=float, default=0.7)
    parser.add_argument("--expansion-batch", dest="expansion_batch", type=int, default=None)
    parser.add_argument("--frontier", dest="frontier_capacity", type=int, default=None)
    parser.add_argument("--beam-width", dest="beam_width", type=int, default=None)
    parser.add_argument("--exhaustive-max", type=int, default=100_000, help="largest n^T compared with exhaustive")
    parser.add_argument("--no-mctx", action="store_true", help="skip mctx even if installed")
    parser.add_argument("--no-pouct", action="store_true", help="skip pomdp_py even if installed")
    parser.add_argument("--no-beam", action="store_true", help="skip the beam-only row (one compile less)")
    parser.add_argument("--fixed-sizes", default=None, metavar="S,P,SIMS",
                        help="shooting S, CEM population P, mctx simulations, instead of matching bnb's time")
    parser.add_argument("--preset", choices=("default", "cpu_small"), default="default",
                        help="bnb's other settings: PlannerConfig() or PlannerConfig.cpu_small()")
    parser.add_argument("--dive-batch", dest="dive_batch", type=int, default=None)
    parser.add_argument("--shooting", dest="shooting_samples", type=int, default=None)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.fixed_sizes is not None:
        s, p, sims = (int(v) for v in args.fixed_sizes.split(","))
        args.fixed_sizes = {"random shooting": s, "CEM": p, "mctx": sims}
    configs = [tuple(int(v) for v in c.split(":")) for c in args.configs.split(",")]
    counts = [int(v) for v in args.instances.split(",")]
    counts = counts * len(configs) if len(counts) == 1 else counts
    if len(counts) != len(configs) or any(len(c) != 4 for c in configs):
        parser.error("--configs is n:T:K:budget,...; --instances one count or one per config")
    args.pouct_budgets = [float(v) for v in args.pouct_budgets.split(",")]
    mctx = None if args.no_mctx else _optional("mctx")
    pomdp_py = None if args.no_pouct else _optional("pomdp_py")
    versions = [f"jax {jax.__version__}"]
    versions.append(f"mctx {mctx.__version__}" if mctx else "mctx not installed")
    if pomdp_py:
        from importlib.metadata import version
        versions.append(f"pomdp-py {version('pomdp-py')}")
    else:
        versions.append("pomdp-py not installed")
    print(f"## bench_planner_peers — {jax.devices()[0].device_kind} ({jax.default_backend()}), "
          f"{datetime.datetime.now().isoformat(timespec='seconds')}; {', '.join(versions)}")
    print(f"command: {' '.join([sys.argv[0]] + (argv if argv is not None else sys.argv[1:]))}", flush=True)
    params = SensorParams.default()
    out = {}
    for (n, horizon, k, budget), count in zip(configs, counts):
        out[(n, horizon, k, budget)] = bench_config(args, params, n, horizon, k, budget, count, mctx, pomdp_py)
    return out


if __name__ == "__main__":
    main()
