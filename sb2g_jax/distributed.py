"""Studies as several cooperating processes on JAX's distributed runtime (issue 23).

Every process of the job calls ``initialize(DistributedConfig(...))`` (the arguments of
``jax.distributed.initialize``, before any other JAX call) and then
``study.run_study(spec, out_dir, cluster=cluster)`` with the same arguments; ``sb2g study
--coordinator HOST:PORT --num-processes N --process-id I`` (or ``--distributed``) does both.

How the work is split (``Cluster``):

* The episode axis of every batch is split over the global mesh: all processes' devices, process 0's
  first. With ``P`` processes of ``L`` devices each (every process must have the same ``L``), a batch
  of ``B`` episodes (``B`` a multiple of ``P * L``) gives process ``p`` the contiguous rows
  ``[p B / P, (p + 1) B / P)`` (``Cluster.rows``), ``B / (P L)`` per device.
* Each process builds only the worlds of its own rows, over all batches (``study_spec._build_worlds``),
  padded to sizes that the processes agree on (the element-wise maximum of theirs,
  ``world.stack_sizes``), which are the sizes of the single-process study; the finest resolution,
  which fits the episode settings (``episode.config_for``), is agreed the same way. Keys and flags
  come from the spec. Its inputs become global arrays
  (``jax.make_array_from_process_local_data``) and the compiled programs run SPMD over them. The
  episodes are independent, but the programs hold collectives all the same: ``bnb.search_where``
  sorts and gathers the batch's searching episodes at every decision, which crosses devices and
  processes once the batch is split.
* Once per batch each process sends its rows' results (the per-episode reductions of
  ``study_results._reduce``, and the paths of the traced episodes) to process 0 through the runtime's
  coordination service (``Cluster.gather``), process 0 writes the checkpoint, and all meet at a
  barrier. So the results equal those of one process running the same spec on as many devices
  (the per-device programs are the same); see tests/test_distributed.py.
* Every process compiles its programs itself (``Cluster.ready``: all compile, then meet, then run).
  JAX writes the persistent compilation cache from process 0 only, and on CPU the other processes'
  cache keys differ from process 0's, so on CPU only process 0 starts faster from a warm cache.

The checks of a start (``study.run_study``) hold as in one process: every process checks the spec
and its own worlds (maps readable, room to move, the memory of a batch on its devices), process 0
alone the output folder (another study there, a non-empty folder, writable, free space), and
process 0 writes spec.json only after a barrier that every process reaches once its checks passed.
A refusal in any process (one line, as in one process) stops the others at that barrier with a
``DistributedError`` that quotes it, and nothing is written. One process runs the same code as a
job of one (``Local``: no runtime, sync points that return at once).

Checkpoints, and why one writer: the batch state is the per-episode results, host arrays of a few
kB per episode that must be in one place anyway for the summary files. Process 0 holds the gathered
results and checkpoints them with orbax exactly as a single-process study does (each step written to
a temporary folder and renamed), so a step is complete or absent and no cross-process commit is
needed. The other processes hold no state (worlds and keys derive from the spec); they learn from
process 0 which batch to resume from (``Cluster.broadcast``) and never touch ``out_dir``, which
therefore only needs to be visible to process 0 (a shared filesystem works as well). orbax's
multi-process mode (each process writing its shards of a global array, the primary host
committing) is for state too large to gather, which this is not.

Resume: start every process again with the same command. Process 0 continues from its latest
complete checkpoint; a process killed at any point loses at most the batch in flight, which runs
again; results are stored by episode index, so nothing is counted twice.

Failures are bounded in time and, where Python sees them, one line that names the process
(``DistributedError``, "process I of N: ..."):

* joining: a process that cannot join all ``N`` within ``init_timeout`` prints one line and exits
  with ``EXIT_STATUS`` (a watchdog: JAX's own timeout aborts the process with a stack trace);
* agreement: right after joining, the processes compare the study record (spec, EpisodeConfig,
  chunk, and the world fingerprints: each map's YAML and image SHA-256, so that one path holding
  other files on another host is found), the package versions (and a hash of sb2g_jax's source
  files), the platform and the local device count; any difference raises in every process, naming
  the processes that differ from
  process 0 and the first differing field;
* each sync point (gather, barrier, broadcast) waits at most ``sync_timeout``, then raises naming
  the processes that did not arrive (a watchdog stops a call that outlives its timeout);
* an exception in one process (e.g. process 0 finding another study in ``out_dir``) is posted to
  the others (``Cluster.abort``), which raise at their next sync point, within a second if they
  wait there;
* a process that dies: JAX's runtime sees its heartbeats stop within ``heartbeat_timeout`` and
  terminates every other process itself ("The following tasks are unhealthy (stopped sending
  heartbeats): I", or, when process 0 died, "Failed to send RPC to coordination service"), with a
  stack trace and exit status 134. That is JAX's design (all processes stop when one dies) and
  cannot be caught from Python.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import importlib.metadata
import io
import json
import os
import pathlib
import platform
import sys
import threading
import time

import numpy as np

EXIT_STATUS = 3  # exit status of a process stopped by a watchdog (the CLI's for a DistributedError too)
GRACE_S = 30.0  # a runtime call may outlive its own timeout by this much before the watchdog stops the process
_POLL_S = 1.0  # s: a process waiting at a sync point looks for another process's abort this often
_ABORT_KEY = "sb2g/abort"
PACKAGES = ("sb2g_jax", "jax", "jaxlib", "numpy", "mujoco", "mujoco-mjx", "orbax-checkpoint", "chex", "optax")


class DistributedError(RuntimeError):
    """A multi-process run cannot go on: the processes disagree, or some did not arrive in time.

    The message is one line starting with "process I of N:".
    """


@dataclasses.dataclass(frozen=True)
class DistributedConfig:
    """How a process joins a multi-process study: the arguments of ``jax.distributed.initialize``.

    ``coordinator``, ``num_processes`` and ``process_id`` left ``None`` are detected by JAX from the
    cluster environment (SLURM, Open MPI, Cloud TPU, Kubernetes; see ``jax.distributed.initialize``).
    """

    coordinator: str | None = None  # "HOST:PORT" where process 0 serves the coordination service
    num_processes: int | None = None  # >= 1
    process_id: int | None = None  # 0 .. num_processes - 1; process 0 writes the outputs
    init_timeout: float = 300.0  # s (> 0) for all processes to join
    sync_timeout: float = 600.0  # s (> 0) a process waits for the others at a sync point: covers their
    # difference in speed (one compiling while another loads from the cache), not a batch's duration
    heartbeat_timeout: float = 100.0  # s (> 0) without heartbeats before JAX declares a process dead

    def validate(self) -> "DistributedConfig":
        """Raises ``ValueError`` naming the field when a setting is invalid."""
        if self.coordinator is not None:
            host, _, port = str(self.coordinator).rpartition(":")
            if not host or not port.isdigit() or not 0 < int(port) < 65536:
                raise ValueError(f"coordinator must be HOST:PORT (port 1..65535), got {self.coordinator!r}")
        n = self.num_processes
        if n is not None and (not isinstance(n, int) or isinstance(n, bool) or n < 1):
            raise ValueError(f"num_processes must be an int >= 1, got {n!r}")
        i = self.process_id
        if i is not None and (not isinstance(i, int) or isinstance(i, bool) or i < 0 or (n is not None and i >= n)):
            raise ValueError(f"process_id must be an int in 0..num_processes - 1, got {i!r} (num_processes {n})")
        for name in ("init_timeout", "sync_timeout", "heartbeat_timeout"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0 and np.isfinite(v)):
                raise ValueError(f"{name} must be > 0 seconds, got {v!r}")
        return self

    @classmethod
    def from_env(cls, environ=None) -> "DistributedConfig | None":
        """From ``SB2G_COORDINATOR``, ``SB2G_NUM_PROCESSES``, ``SB2G_PROCESS_ID`` when all three are set."""
        env = os.environ if environ is None else environ
        values = [env.get(k) for k in ("SB2G_COORDINATOR", "SB2G_NUM_PROCESSES", "SB2G_PROCESS_ID")]
        if not all(values):
            return None
        try:
            return cls(coordinator=values[0], num_processes=int(values[1]), process_id=int(values[2]))
        except ValueError as err:
            raise ValueError(f"SB2G_NUM_PROCESSES and SB2G_PROCESS_ID must be ints: {err}") from err


def cluster_env_detected(environ=None) -> bool:
    """Whether this process is one task of a multi-task SLURM step (``srun``) or Open MPI job.

    Those environments tell ``jax.distributed.initialize()`` everything it needs; other clusters (Cloud
    TPU, Kubernetes) are joined with an explicit ``--distributed``. A single-task job is not a cluster.
    """
    env = os.environ if environ is None else environ

    def count(name):
        try:
            return int(env.get(name, "1"))
        except ValueError:
            return 1

    slurm = all(k in env for k in ("SLURM_JOB_ID", "SLURM_STEP_NODELIST", "SLURM_NTASKS", "SLURM_PROCID",
                                   "SLURM_LOCALID")) and count("SLURM_NTASKS") > 1
    ompi = "OMPI_MCA_orte_hnp_uri" in env and count("OMPI_COMM_WORLD_SIZE") > 1
    return slurm or ompi


@contextlib.contextmanager
def watchdog(label: str, what: str, seconds: float):
    """Stops the process with one line on stderr and ``EXIT_STATUS`` if the block outlives ``seconds``.

    For calls into the runtime that block in C++ (and release the GIL), where no Python exception can
    arrive: joining the cluster, or a sync call that outlives its own timeout.
    """
    def fire():
        sys.stderr.write(f"sb2g: error: {label}: {what}: no answer within {seconds:g} s; stopping\n")
        sys.stderr.flush()
        os._exit(EXIT_STATUS)

    timer = threading.Timer(seconds, fire)
    timer.daemon = True
    timer.start()
    try:
        yield
    finally:
        timer.cancel()


def source_hash() -> str:
    """SHA-256 (first 16 hex digits) of sb2g_jax's source files: two checkouts of one version differ."""
    h = hashlib.sha256()
    for p in sorted(pathlib.Path(__file__).resolve().parent.glob("*.py")):
        h.update(p.name.encode() + b"\0" + p.read_bytes())
    return h.hexdigest()[:16]


def versions() -> dict:
    """The versions every process must share: Python, ``PACKAGES``, and sb2g_jax's source hash."""
    out = {"python": platform.python_version(), "sb2g_jax source": source_hash()}
    for name in PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out


def _flatten(tree, prefix=""):
    # Insertion order: a fingerprint lists what to report first (the spec before the EpisodeConfig).
    if isinstance(tree, dict):
        out = {}
        for k, v in tree.items():
            out.update(_flatten(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    return {prefix: tree}


def _excerpt(value, ref, width: int = 40) -> str:
    """``repr(value)``, cut to the part around its first difference from ``ref`` when long."""
    a, b = repr(value), repr(ref)
    if len(a) <= 2 * width:
        return a
    i = next((k for k, (x, y) in enumerate(zip(a, b)) if x != y), min(len(a), len(b)))
    lo = max(0, i - width // 2)
    return ("..." if lo else "") + a[lo: lo + width] + ("..." if lo + width < len(a) else "")


def disagreement(fingerprints: list) -> str | None:
    """The first difference between the processes' fingerprints (JSON-able dicts, index = process id,
    fields in the order to report them), as one line naming the processes that differ from process
    0; ``None`` when all are equal."""
    flat = [_flatten(f) for f in fingerprints]
    keys = list(dict.fromkeys(k for f in flat for k in f))
    for key in keys:
        ref = flat[0].get(key)
        odd = [p for p, f in enumerate(flat) if f.get(key) != ref]
        if odd:
            shown = "; ".join(f"process {p} has {_excerpt(flat[p].get(key), ref)}" for p in odd[:3])
            more = f" (and {len(odd) - 3} more)" if len(odd) > 3 else ""
            return f"{key} differs: process 0 has {_excerpt(ref, flat[odd[0]].get(key))}, {shown}{more}"
    return None


def _client():
    # The runtime's coordination-service client (as orbax uses it): the one JAX API with timeouts.
    from jax._src import distributed as jax_distributed

    client = jax_distributed.global_state.client
    if client is None:
        raise RuntimeError("jax.distributed is not initialized")
    return client


def initialize(config: DistributedConfig | None = None) -> "Cluster":
    """Joins this process to the job (``jax.distributed.initialize``) and returns its ``Cluster``.

    Must come before any other JAX call (devices, arrays, computations). Stops the process with one
    line and ``EXIT_STATUS`` when the job is not complete within ``config.init_timeout``; raises
    ``ValueError`` for an invalid config or when no cluster environment supplies what it leaves out.
    """
    import jax

    config = (config or DistributedConfig()).validate()
    if config.process_id is not None and config.num_processes is not None:
        label = f"process {config.process_id} of {config.num_processes}"
    else:
        label = "this process"
    where = config.coordinator or "the cluster environment's coordinator"
    # Our watchdog speaks first; JAX's own timeout (later) aborts with a stack trace.
    with watchdog(label, f"joining the job at {where} (are all processes started, with the same "
                         "--coordinator and --num-processes?)", config.init_timeout):
        jax.distributed.initialize(
            coordinator_address=config.coordinator, num_processes=config.num_processes,
            process_id=config.process_id, initialization_timeout=int(config.init_timeout + GRACE_S),
            heartbeat_timeout_seconds=max(1, int(round(config.heartbeat_timeout))),
            shutdown_timeout_seconds=max(1, int(round(config.sync_timeout))))
    # Not jax_share_binary_between_hosts (process 0 compiles, the others receive the binary): on CPU
    # (jax 0.10) the processes' cache keys differ (the topology fingerprint is per process), so the
    # others would wait for a binary that never comes.
    return Cluster(config)


def current() -> "Cluster | None":
    """The ``Cluster`` of a job this process joined with ``jax.distributed.initialize`` itself
    (default timeouts), or ``None`` when it runs alone."""
    import jax

    if jax.process_count() == 1:
        return None
    return Cluster(DistributedConfig(num_processes=jax.process_count(), process_id=jax.process_index()))


class Cluster:
    """This process's view of a joined job: its rank, the global sharding, and timed sync points.

    Sync points are collective: every process must call them in the same order with the same
    ``name`` (a study does). Names are made unique per call, so a job may run several studies.
    """

    def __init__(self, config: DistributedConfig):
        import jax

        self.config = config
        self.process_id = jax.process_index()
        self.num_processes = jax.process_count()
        self.label = f"process {self.process_id} of {self.num_processes}"
        self._seq = 0
        self._ready = set()  # programs compiled (``ready``)
        self.sync_seconds = 0.0  # wall time spent in sync points (benchmarks/bench_distributed.py)

    @property
    def is_writer(self) -> bool:
        """Process 0 writes out_dir (spec, checkpoints, summaries); the others never touch it."""
        return self.process_id == 0

    def _key(self, name: str) -> str:
        self._seq += 1
        return f"sb2g/{self._seq}/{name}"

    def _fail(self, text: str):
        raise DistributedError(f"{self.label}: {text}")

    def _wait(self, name: str, keys: list, *, raw: bool = False) -> list:
        """The values of ``keys`` once all are set; ``DistributedError`` naming the processes whose keys
        (``prefix/<process id>``) are missing after ``sync_timeout``, or as soon as one process aborted."""
        import jax

        client = _client()
        get = client.blocking_key_value_get_bytes if raw else client.blocking_key_value_get
        t0 = time.perf_counter()
        deadline = time.monotonic() + self.config.sync_timeout
        out = []
        with watchdog(self.label, name, self.config.sync_timeout + GRACE_S):
            for key in keys:
                while True:
                    self._check_abort()
                    left = deadline - time.monotonic()
                    if left <= 0:
                        absent = [k.rsplit("/", 1)[1] for k in keys[len(out):]]
                        self._fail(f"{name}: no answer from process(es) {', '.join(absent)} within "
                                   f"{self.config.sync_timeout:g} s")
                    try:
                        # Short waits, so that another process's abort is seen within a second.
                        out.append(get(key, max(1, int(min(left, _POLL_S) * 1000))))
                        break
                    except jax.errors.JaxRuntimeError as err:
                        if "DEADLINE_EXCEEDED" not in str(err):
                            self._fail(f"{name}: {str(err).splitlines()[0]}")
        self.sync_seconds += time.perf_counter() - t0
        return out

    def _check_abort(self):
        import jax

        try:
            why = _client().key_value_try_get(_ABORT_KEY)
        except jax.errors.JaxRuntimeError:  # NOT_FOUND: nobody aborted
            return
        self._fail(f"stopping because {why}")

    def abort(self, why: str):
        """Tells the other processes that this one stopped (``why``: one line); they raise at their next
        sync point (within a second when waiting there). The first abort of a job is kept."""
        import jax

        try:
            _client().key_value_set(_ABORT_KEY, f"{self.label} stopped: {why}")
        except jax.errors.JaxRuntimeError:  # already set, or the service is gone
            pass

    @contextlib.contextmanager
    def abort_on_error(self):
        """Runs a block; an exception in it is reported to the other processes (``abort``) and re-raised."""
        try:
            yield self
        except Exception as err:
            if not isinstance(err, DistributedError):  # theirs came from another process's abort, or a sync
                self.abort((str(err).splitlines() or [type(err).__name__])[0])
            raise

    def allgather(self, name: str, text: str) -> list:
        """Every process's ``text`` (index = process id), on every process."""
        key = self._key(name)
        _client().key_value_set(f"{key}/{self.process_id}", text)
        return self._wait(name, [f"{key}/{p}" for p in range(self.num_processes)])

    def broadcast(self, name: str, text: str | None) -> str:
        """Process 0's ``text`` on every process (the others pass ``None``)."""
        key = self._key(name)
        if self.is_writer:
            _client().key_value_set(f"{key}/0", text)
            return text
        return self._wait(name, [f"{key}/0"])[0]

    def barrier(self, name: str):
        """Returns when every process has called it; raises naming the absent ones after ``sync_timeout``."""
        self.allgather(name, "")

    def gather(self, name: str, arrays: dict) -> list | None:
        """Process 0 receives every process's ``arrays`` (a dict of numpy arrays) as a list indexed by
        process id; the others send theirs and get ``None``."""
        key = self._key(name)
        if not self.is_writer:
            buf = io.BytesIO()
            np.savez(buf, **arrays)
            _client().key_value_set_bytes(f"{key}/{self.process_id}", buf.getvalue())
            return None
        keys = [f"{key}/{p}" for p in range(1, self.num_processes)]
        out = [arrays]
        for k, raw in zip(keys, self._wait(name, keys, raw=True)):
            _client().key_value_delete(k)  # the coordinator keeps values in memory
            with np.load(io.BytesIO(raw)) as z:
                out.append({n: z[n] for n in z.files})
        return out

    def check_study(self, record: dict):
        """Raises ``DistributedError`` in every process unless all run the same study (``record``: the
        spec.json record, whose world fingerprints identify each map by its files' bytes, the chunk,
        ...) with the same packages, platform and local device count."""
        import jax

        mine = {"study": record, "versions": versions(),
                "devices": {"platform": jax.default_backend(), "local": jax.local_device_count()}}
        found = disagreement([json.loads(t) for t in self.allgather("agreement", json.dumps(mine))])
        if found:
            self._fail(f"the processes disagree ({found}); start every process with the same command, "
                       "packages, map files and devices")

    def orbax_options(self) -> dict:
        """``CheckpointManagerOptions`` keywords for the writer's own manager: process 0 alone saves and
        restores, so orbax must not wait for the others at its barriers."""
        import orbax.checkpoint as ocp

        return {"multiprocessing_options": ocp.options.MultiprocessingOptions(primary_host=0, active_processes={0})}

    def ready(self, program, *args):
        """Compiles the jitted ``program`` for ``args`` and waits for the other processes, the first time
        this process runs it with such arguments (a no-op later).

        A multi-process program may hold collectives (e.g. a reduction over the batch); a process
        that enters one while another still compiles waits there with no bound we control (the CPU
        runtime's Gloo rendezvous gives up after 30 s), so everyone compiles first, then meets.
        The jitted call that follows reuses the compiled executable.
        """
        import jax

        leaves, tree = jax.tree.flatten(args)
        key = (id(program), tree, tuple((np.shape(a), str(getattr(a, "dtype", type(a))),
                                         str(getattr(a, "sharding", None))) for a in leaves))
        if key in self._ready:
            return
        program.lower(*args).compile()
        self.barrier(f"compiled {getattr(program, '__name__', 'program')} (every process compiles its own)")
        self._ready.add(key)

    def sharding(self):
        """The batch sharding: the leading (episode) axis split over all processes' devices, process 0's first."""
        import jax
        from jax.sharding import Mesh, NamedSharding, PartitionSpec

        from sb2g_jax.study import EPISODE_AXIS

        devices = sorted(jax.devices(), key=lambda d: (d.process_index, d.id))
        return NamedSharding(Mesh(np.array(devices), (EPISODE_AXIS,)), PartitionSpec(EPISODE_AXIS))

    def rows(self, batch_size: int) -> slice:
        """This process's rows of a batch of ``batch_size`` episodes (contiguous, ``batch_size / N`` of them)."""
        per = batch_size // self.num_processes
        return slice(self.process_id * per, (self.process_id + 1) * per)

    def put(self, tree, batch_size: int):
        """Global arrays ``[batch_size, ...]`` from this process's rows ``tree`` (leading axis
        ``batch_size / N``), sharded as ``sharding()``."""
        import jax

        sharding = self.sharding()
        rows = self.rows(batch_size)
        # The layout assumed by ``rows``; guards against a runtime that orders devices differently.
        for index in sharding.addressable_devices_indices_map((batch_size,)).values():
            lo, hi, _ = index[0].indices(batch_size)
            if not rows.start <= lo < hi <= rows.stop:
                self._fail(f"its devices hold rows {lo}..{hi - 1} of a batch, outside its rows "
                           f"{rows.start}..{rows.stop - 1}")
        return jax.tree.map(lambda a: jax.make_array_from_process_local_data(
            sharding, np.asarray(a), (batch_size, *np.shape(a)[1:])), tree)

    def local(self, x) -> np.ndarray:
        """This process's rows of a global array ``[B, ...]`` split along its leading axis (numpy)."""
        if not hasattr(x, "addressable_shards"):
            return np.asarray(x)[self.rows(np.shape(x)[0])]
        rows = self.rows(x.shape[0])
        out = np.empty((rows.stop - rows.start, *x.shape[1:]), x.dtype)
        filled = np.zeros(rows.stop - rows.start, bool)
        for shard in x.addressable_shards:
            if any(s != slice(None) for s in shard.index[1:]):
                self._fail(f"an array of shape {x.shape} is split along a trailing axis ({shard.index})")
            lo, hi, _ = shard.index[0].indices(x.shape[0])
            a, b = max(lo, rows.start), min(hi, rows.stop)
            if a < b:
                out[a - rows.start: b - rows.start] = np.asarray(shard.data)[a - lo: b - lo]
                filled[a - rows.start: b - rows.start] = True
        if not filled.all():
            self._fail(f"its devices do not hold all its rows {rows.start}..{rows.stop - 1} of an array {x.shape}")
        return out

    def gather_batch(self, name: str, reduced: dict, trace: dict, items: list):
        """Process 0 gets the whole batch: ``(reduced, {"pose", "node"})`` with leading axis ``B`` from
        every process's rows (``reduced``: ``study_results._reduce``'s dict; ``trace``: this process's ``run_batch``
        trace; ``items``: its rows' ``(method, episode)``); only the traced episodes' paths travel (the
        others' rows are zeros). The other processes send theirs and get ``(None, None)``."""
        from sb2g_jax.study import TRACED_EPISODES

        keep = np.array([i < TRACED_EPISODES for _, i in items])
        payload = {**{f"r/{k}": v for k, v in reduced.items()}, "keep": keep, "pose": trace["pose"][keep],
                   "node": trace["node"][keep]}
        parts = self.gather(name, payload)
        if parts is None:
            return None, None
        whole = {k: np.concatenate([p[f"r/{k}"] for p in parts]) for k in reduced}
        kept = np.concatenate([p["keep"] for p in parts])
        paths = {}
        for k in ("pose", "node"):
            paths[k] = np.zeros((len(kept), *trace[k].shape[1:]), trace[k].dtype)
            paths[k][kept] = np.concatenate([p[k] for p in parts])
        return whole, paths


class Local(Cluster):
    """A job of one process, without the distributed runtime: what ``study.run_study`` runs on when
    it is not given a ``Cluster``, so that one process runs the code of several. Its sync points
    return at once and it holds every row of a batch."""

    def __init__(self):
        super().__init__(DistributedConfig(num_processes=1, process_id=0))

    def allgather(self, name: str, text: str) -> list:
        return [text]

    def broadcast(self, name: str, text: str | None) -> str:
        return text

    def gather(self, name: str, arrays: dict) -> list:
        return [arrays]

    def abort(self, why: str):
        pass

    def ready(self, program, *args):
        pass  # the first call compiles; nobody to wait for

    def orbax_options(self) -> dict:
        return {}


__all__ = ["DistributedConfig", "DistributedError", "Cluster", "Local", "initialize", "current",
           "cluster_env_detected", "watchdog", "versions", "source_hash", "disagreement", "EXIT_STATUS"]
