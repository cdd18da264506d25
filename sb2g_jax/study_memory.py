"""The memory a study needs: device bytes per episode and batch, host bytes of the results, disk bytes
of the outputs, and the check that a batch fits (``check_memory``, which suggests a batch size)."""

from __future__ import annotations

import math
import os

import jax

from sb2g_jax import episode as ep
from sb2g_jax.config import NUM_CLASSES
from sb2g_jax.study_spec import CHUNK_DECISIONS, SCALARS, TRACED_EPISODES, SpecError, StudySpec, chunking

# Share of the device memory (host memory on a CPU) a batch may be estimated to take.
MEMORY_FRACTION = 0.8


# Device memory of a batch: a linear fit to XLA's memory analysis (arguments + outputs +
# temporaries) of the compiled chunk program for four worlds (two offices of 8512 and 34048 cells,
# the aws_small_house and intel_lab_seattle maps: 24477 cells / 128 wall boxes and 134112 cells /
# 2496 boxes; CPU, default EpisodeConfig, batch 1; residuals under 0.6 MB): 5.1 MB + 66 B per cell
# (floors x rows x columns: the belief's maps, the distance fields) + 9.5 KB per wall box of a floor
# (the simulator's geoms, which every LIDAR ray tests). A second episode in the batch added less
# than that (0.5 MB of the 1.5 MB predicted at 8512 cells), so counting every term but the fixed one
# per episode is on the safe side. Measured on a CPU; a GPU's temporaries may differ.
_BATCH_BYTES_FIXED = 5 * 2**20
_EPISODE_BYTES_PER_CELL = 66
_EPISODE_BYTES_PER_BOX = 9500
_TRACE_BYTES_PER_DECISION = 64


def episode_bytes(config: ep.EpisodeConfig, worlds, chunk: int = CHUNK_DECISIONS) -> int:
    """Estimated device bytes one episode adds to a batch (``worlds`` stacked or one World)."""
    f, h, w = (int(n) for n in worlds.occupancy.shape[-3:])
    boxes = int(worlds.wall_boxes.shape[-2])
    length, _ = chunking(config.num_decisions, chunk)
    return (_EPISODE_BYTES_PER_CELL * f * h * w + _EPISODE_BYTES_PER_BOX * boxes
            + _TRACE_BYTES_PER_DECISION * length)


def planner_bytes(planner) -> int:
    """Estimated device bytes of one search (``bnb.search`` under ``search_where``) with ``planner``
    (``PlannerConfig``): the open-node arrays and their per-iteration copies, plus the start's tables.

    ``8 * frontier_capacity * node bytes + 12 MiB``, on the safe side of XLA's memory analysis of the
    vmapped search (temporaries per search, CPU): 14.7 MiB for the CPU loop planner (estimate 17.6 MiB),
    55 MiB for Table I's (estimate 98 MiB); ``tests/test_bnb.py`` checks both.
    """
    node = 4 * (4 + 1 + planner.num_samples * (1 + NUM_CLASSES) + planner.horizon) + 1  # bnb_tree.Node
    return 8 * planner.frontier_capacity * node + 12 * 2**20


def searching(config: ep.EpisodeConfig, episodes: int) -> int:
    """Searches one device holds at once for a batch share of ``episodes``: ``search_where``'s sub-batch,
    ``ceil(search_fraction * episodes)`` (0 for no episodes)."""
    return 0 if episodes <= 0 else max(1, min(episodes, math.ceil(config.search_fraction * episodes)))


def results_bytes(spec: StudySpec, num_decisions: int, num_objects: int) -> int:
    """Host bytes of the per-episode results (``_empty_results``) of the whole study."""
    e, d, o, k = spec.episodes, num_decisions, num_objects, min(TRACED_EPISODES, spec.episodes)
    per_method = 4 * e * (len(SCALARS) + 4 * d + 3 * o) + e * o + k * d * 20
    return per_method * len(spec.methods)


def output_bytes(spec: StudySpec, config: ep.EpisodeConfig, worlds) -> int:
    """Disk bytes a study writes, roughly: two checkpoints of the results, the details and the rest."""
    f, h, w = (int(n) for n in worlds.occupancy.shape[-3:])
    results = results_bytes(spec, config.num_decisions, int(worlds.obj_mask.shape[-1]))
    return 3 * results + min(TRACED_EPISODES, spec.episodes) * f * h * w + 2**20


def available_memory() -> tuple[int, str]:
    """``(bytes, where)``: the first local device's memory limit, or on a CPU the host's available memory."""
    dev = jax.local_devices()[0]
    try:  # None on backends that keep no statistics (the CPU); an XLA runtime error on some plugins
        stats = dev.memory_stats() or {}
    except RuntimeError:
        stats = {}
    if stats.get("bytes_limit"):
        return int(stats["bytes_limit"]), f"{dev.device_kind} memory"
    try:
        with open("/proc/meminfo") as f:
            info = dict(line.split(":", 1) for line in f)
        return int(info["MemAvailable"].split()[0]) * 1024, "available host memory"
    except (OSError, KeyError, ValueError):
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"), "host memory"


def memory_plan(spec: StudySpec, config: ep.EpisodeConfig, worlds, *, limit: int | None = None,
                chunk: int = CHUNK_DECISIONS) -> dict:
    """The memory estimate of a study: ``episode`` (``episode_bytes``) and ``batch`` bytes on one device
    (a fixed part, one ``episode`` per episode of the batch's share of that device and one ``planner``,
    ``planner_bytes``, per search it runs at once: ``searching``), ``results``
    bytes on the host, the ``limit`` they are held to (``MEMORY_FRACTION`` of ``available_memory()``,
    one device's, unless given), ``where`` that limit comes from and the largest batch size that
    ``fits`` (a multiple of the device count)."""
    avail, where = available_memory()
    limit = int(MEMORY_FRACTION * avail) if limit is None else int(limit)
    per = episode_bytes(config, worlds, chunk)
    search = planner_bytes(config.planner)
    n = jax.device_count()  # a batch is split over all devices (every process's): each holds batch_size / n

    def batch(share):  # bytes of a device's share of a batch
        return _BATCH_BYTES_FIXED + per * share + search * searching(config, share)

    share = max(0, limit - _BATCH_BYTES_FIXED) // (per + search)  # fits (a search per episode at most) ...
    while batch(share + 1) <= limit:  # ... and the largest share that does
        share += 1
    return {"episode": per, "planner": search, "batch": batch(spec.batch_size // n), "limit": limit,
            "where": where, "results": results_bytes(spec, config.num_decisions, int(worlds.obj_mask.shape[-1])),
            "fits": share * n}


def _gib(b: float) -> str:
    return f"{b / 2**30:.1f} GiB" if b >= 2**30 else f"{b / 2**20:.0f} MiB"


def check_memory(spec: StudySpec, config: ep.EpisodeConfig, worlds, *, limit: int | None = None,
                 chunk: int = CHUNK_DECISIONS) -> dict:
    """``memory_plan``, raising ``SpecError`` (``batch_size``, or ``episodes`` for the host-side results)
    when the study would not fit, with the batch size that would."""
    plan = memory_plan(spec, config, worlds, limit=limit, chunk=chunk)
    f, h, w = (int(n) for n in worlds.occupancy.shape[-3:])
    if plan["batch"] > plan["limit"]:
        size = f"{f} floor(s) of {h} x {w} cells"
        hint = (f"use a batch size of {plan['fits']} or less" if plan["fits"] >= 1 else
                "even one episode does not fit: use a smaller map or coarser cells")
        raise SpecError("batch_size", f"{spec.batch_size}: a batch needs about {_gib(plan['batch'])} a device "
                                      f"({_gib(plan['episode'])} per episode of {size}, {_gib(plan['planner'])} per search "
                                      f"of its planner), over the {_gib(plan['limit'])} "
                                      f"it may take ({MEMORY_FRACTION:.0%} of the {plan['where']}); {hint}")
    if plan["results"] > plan["limit"]:
        raise SpecError("episodes", f"{spec.episodes} x {spec.duration:g} s: the per-decision results need about "
                                    f"{_gib(plan['results'])} of host memory, over {_gib(plan['limit'])}; "
                                    "run fewer episodes or shorter ones")
    return plan
