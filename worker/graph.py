"""The bake as a task graph: prepare → irradiance → depth → assemble (DESIGN §6).

`run_bake` drives one bake on any executor (`worker.executors`): prepare is one task, irradiance and
depth are batches of consecutive probes, assemble runs here and reads only stored results. Every task
result is written to the bake's `BatchStore` before it is reported done, so calling `run_bake` again on
the same workdir after a crash traces only the probes that were not stored.

Batches are sized from measurement: the first ones are small, and each finished batch updates the
measured rate (probes per second of task time) from which the next size is chosen to take about
`BatchSizing.target_seconds`. Sizing never changes results: randomness is per probe (the task functions
seed from (bake seed, probe index)).

Events go to one callback, in order, from the thread that called `run_bake`:
``stage_started``, ``progress`` (a batch stored, or retried), ``stage_done`` per stage, then exactly one of
``succeeded``, ``failed``, ``cancelled``. ``done``/``total`` count probes.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, wait
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from lightprobes.atomic import write_atomic
from lightprobes.layout import Layout
from lightprobes.volume import FLAG_INSIDE, FLAG_RELOCATED, FLAG_VALID, write_volume
from worker.executors import (
    ContextSpec,
    ExecutorClosed,
    Shared,
    TaskAborted,
    TaskFailed,
    TaskStopped,
    WorkerLost,
    stop_requested,
)
from worker.quality import Quality
from worker.store import BatchStore, gaps

STAGES = ("prepare", "irradiance", "depth", "assemble")
#: The stage the `cache` estimator adds between prepare and irradiance (worker.cache).
CACHE_STAGE = "cache"
#: Before it, the seed cache its paths end on (`quality.cache_seed_points_per_probe` > 0).
SEED_STAGE = "cache_seed"
EVENT_KINDS = ("stage_started", "progress", "stage_done", "succeeded", "failed", "cancelled")

#: Bumped when stored batch results change meaning, so older ones are not resumed from.
#: 2: batches of invalid probes hold zeros (nothing traced), and the seed's paths play roulette sooner.
STORE_VERSION = 2
#: How often (seconds) the graph looks at the cancel flag while tasks run.
_POLL_S = 0.05


@dataclass(frozen=True)
class BakeRequest:
    """scene_path holds `Scene.to_bytes()`; `metadata` is added to the volume's (e.g. the service's
    ``created``; by default ``created`` is the time the bake first started, kept across resumes)."""

    scene_path: Path
    layout: Layout
    quality: Quality
    metadata: dict[str, str] = field(default_factory=dict)
    base: BaseBake | None = None


@dataclass(frozen=True)
class BaseBake:
    """A finished bake of an earlier version of the scene whose unaffected probes are kept
    (docs/incremental.md): its id, its scene file (`Scene.to_bytes()`) and its workdir (which holds
    ``volume.lpv`` and ``probes.npz``)."""

    bake_id: str
    scene_path: Path
    workdir: Path


@dataclass(frozen=True)
class Event:
    """kind: one of EVENT_KINDS; stage: one of `bake_stages(quality)` (None for a bake-level event);
    done/total in probes."""

    kind: str
    stage: str | None
    done: int
    total: int
    message: str = ""

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class RetryPolicy:
    """A batch whose worker died is run again, up to `max_attempts` runs in all. A batch that raises is
    never retried: the same inputs raise again."""

    max_attempts: int = 3

    def __post_init__(self):
        if not isinstance(self.max_attempts, int) or self.max_attempts < 1:
            raise ValueError(f"max_attempts: must be an integer >= 1, got {self.max_attempts!r}")


@dataclass(frozen=True)
class BatchSizing:
    """target_seconds: task time one batch should take; first_batch: probes in the first batches of a
    stage (before any rate is measured); max_growth: a batch is at most this many times the previous
    size (one fast measurement must not make one huge batch); fixed: a constant size instead."""

    target_seconds: float = 1.0
    first_batch: int = 2
    max_growth: float = 4.0
    max_batch: int = 4096
    fixed: int | None = None

    def __post_init__(self):
        if not (self.target_seconds > 0 and math.isfinite(self.target_seconds)):
            raise ValueError(f"target_seconds: must be a positive number, got {self.target_seconds!r}")
        for name in ("first_batch", "max_batch") + (("fixed",) if self.fixed is not None else ()):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}: must be an integer >= 1, got {value!r}")


@dataclass(frozen=True)
class BakeTasks:
    """The functions the graph runs (module-level, so they pickle to workers).

    build_context(payload: bytes) -> context                       once per worker and scene
    prepare(context, layout, quality) -> setup                     positions (N,3), flags (N,), depth_max (N,), counts
    irradiance(context, positions, probe_indices, quality) -> obj  .sh (B,9,3) f64, .error (B,) f64, .rays_traced
    depth(context, positions, probe_indices, depth_max, quality)   .depth (B,R,R,2) f32, .rays_traced
    assemble(setup, sh, error, depth, metadata) -> Volume
    cache(context, positions, probe_indices, quality, grid, seed, seed_pass) -> dict  keys, radiance, rays_traced
                                                     (and links to the seed) (estimator "cache")
    """

    build_context: Callable[[bytes], Any]
    prepare: Callable
    irradiance: Callable
    depth: Callable
    assemble: Callable
    cache: Callable | None = None


def default_tasks() -> BakeTasks:
    """The bake engine's tasks (`worker.tasks`)."""
    from worker import tasks

    return BakeTasks(_build_bake_context, tasks.prepare_probes, tasks.irradiance_batch, tasks.depth_batch,
                     tasks.assemble_volume, tasks.cache_batch)


def cache_stages(quality: Quality) -> tuple[str, ...]:
    """The stages the cache estimator adds after prepare: `cache_seed` (where it has a seed), `cache`."""
    if quality.estimator != "cache":
        return ()
    return ((SEED_STAGE,) if quality.cache_seed_points_per_probe > 0 else ()) + (CACHE_STAGE,)


def bake_stages(quality: Quality) -> tuple[str, ...]:
    """The stages a bake of `quality` runs, in order: STAGES, with the cache estimator's after prepare
    (added stages: the others keep their names and meaning)."""
    return STAGES[:1] + cache_stages(quality) + STAGES[1:]


def _build_bake_context(payload: bytes):
    from worker.integrator import BakeContext
    from worker.scene import Scene

    return BakeContext.from_scene(Scene.from_bytes(payload))


@dataclass
class BakeResult:
    """status: "succeeded" | "failed" | "cancelled" | "interrupted". On success the paths and `report`
    are set; on failure `error` is ``{"stage", "batch": [start, stop] or None, "message"}``."""

    status: str
    workdir: Path
    volume_path: Path | None = None
    volume_sha256: str | None = None
    report: dict | None = None
    error: dict | None = None


class BakeFailed(Exception):
    def __init__(self, stage: str, batch: tuple[int, int] | None, message: str):
        where = f"{stage} batch {batch[0]}-{batch[1]}" if batch else stage
        super().__init__(f"{where}: {message}")
        self.stage, self.batch, self.message = stage, batch, message


class _Cancelled(Exception):
    pass


class _Interrupted(Exception):
    pass


# -- worker-side wrappers: plain arrays back, so the store and the pipe see only numpy ----------------


def _prepare_task(context, tasks: BakeTasks, layout, quality):
    return tasks.prepare(context, layout, quality)


def _load_context_task(context) -> None:
    """Nothing but the context: a worker that runs it has the scene loaded for the batches to come."""


#: A batch is traced in pieces of about this many camera rays, with a stop check between them: a
#: cancelled bake's workers stop within a fraction of a second without being killed. The integrator is
#: as fast on a few probes as on many (measured: 4 probes per call cost no more per probe than 48), and
#: randomness is per probe, so the pieces give the same bits as one call.
STOP_CHECK_RAYS = 1 << 15
#: The cache estimator's gathers do per-call numpy work that 2 probes a call do not amortise (measured
#: on the Cornell box's interior bake: 17 ms a probe in calls of 2, 11 ms in calls of 16). Where rounds
#: stop at a target, later steps trace only a call's live probes: on Sponza's interior bake 48 a call
#: cost 8.4 ms a probe against 9.2 for 16 (96: 9.8, its wavefronts outgrow the caches).
STOP_CHECK_CACHE_PROBES = 48
#: Depth maps are cheaper per probe (R² texels of a few rays): this many probes per piece.
STOP_CHECK_DEPTH_PROBES = 256


def _pieces(n: int, step: int):
    for a in range(0, n, step):
        if a and stop_requested():
            raise TaskStopped()
        yield slice(a, min(n, a + step))


def _traced_pieces(traced: np.ndarray, step: int):
    """`_pieces` over the rows where `traced` holds: their indices into the batch, `step` at a time."""
    rows = np.flatnonzero(traced)
    for piece in _pieces(len(rows), step):
        yield rows[piece]


def _irradiance_task(context, tasks: BakeTasks, positions, probe_indices, traced, quality,
                     cache=None) -> dict[str, np.ndarray]:
    """The batch's probes where `traced` (B,) holds; the others (invalid: the volume stores them as zeros)
    get zeros without a ray."""
    sh, error, rays = np.zeros((len(probe_indices), 9, 3)), np.zeros(len(probe_indices)), 0
    extra = () if cache is None else (cache,)  # only the cache estimator passes one
    least = STOP_CHECK_CACHE_PROBES if cache is not None else 1
    for sel in _traced_pieces(traced, max(least, STOP_CHECK_RAYS // quality.rays_per_probe)):
        r = tasks.irradiance(context, positions[sel], probe_indices[sel], quality, *extra)
        sh[sel], error[sel] = r.sh, r.error
        rays += int(r.rays_traced)
    return {"sh": sh, "error": error, "rays_traced": np.int64(rays)}


def _cache_task(context, tasks: BakeTasks, positions, probe_indices, quality, grid, seed=None,
                seed_pass=False) -> dict[str, np.ndarray]:
    from worker.cache import join_points

    n = quality.cache_seed_points_per_probe if seed_pass else quality.cache_points_per_probe
    # a batch of invalid probes alone still returns a (empty) batch of the stage's shape
    pieces = list(_pieces(len(probe_indices), max(1, STOP_CHECK_RAYS // n))) or [slice(0, 0)]
    parts = [tasks.cache(context, positions[piece], probe_indices[piece], quality, grid, seed, seed_pass)
             for piece in pieces]
    return join_points(parts)


def _depth_task(context, tasks: BakeTasks, positions, probe_indices, traced, depth_max,
                quality) -> dict[str, np.ndarray]:
    """Depth maps of the batch's probes where `traced` holds, zeros for the others (as `_irradiance_task`)."""
    res = quality.depth_resolution
    depth, rays = np.zeros((len(probe_indices), res, res, 2), np.float32), 0
    for sel in _traced_pieces(traced, STOP_CHECK_DEPTH_PROBES):
        r = tasks.depth(context, positions[sel], probe_indices[sel], depth_max[sel], quality)
        depth[sel] = r.depth
        rays += int(r.rays_traced)
    return {"depth": depth, "rays_traced": np.int64(rays)}


def bake_key(scene_sha256: str, layout: Layout, quality: Quality) -> str:
    """Hash of everything a bake's stored results depend on."""
    h = hashlib.sha256()
    h.update(f"probebake-store-v{STORE_VERSION}\0{scene_sha256}\0".encode())
    positions = np.ascontiguousarray(layout.positions, dtype=np.float64)
    h.update(repr((positions.shape, layout.grid_shape) + ((layout.grid_refined,) if layout.grid_refined else ())).encode())
    h.update(positions.tobytes())
    for part in (layout.grid_min, layout.grid_max):
        h.update(b"-" if part is None else np.ascontiguousarray(part, np.float64).tobytes())
    h.update(json.dumps(dataclasses.asdict(quality), sort_keys=True).encode())
    return h.hexdigest()


def run_bake(
    request: BakeRequest,
    workdir: Path,
    executor,
    on_event: Callable[[Event], None],
    cancel: threading.Event,
    *,
    tasks: BakeTasks | None = None,
    retry: RetryPolicy = RetryPolicy(),
    sizing: BatchSizing = BatchSizing(),
    cancel_grace_s: float = 0.5,
    interrupt: threading.Event | None = None,
) -> BakeResult:
    """Run (or resume) the bake of `request` in `workdir` on `executor`.

    workdir receives ``batches/`` (the stored task results), then ``volume.lpv``, ``textures/<name>.bin``,
    ``textures/manifest.json`` and ``report.json``. Never raises for a failing task or a cancel: the result
    and the last event say how the bake ended. On `cancel`, running tasks are asked to stop
    (`worker.executors.stop_requested`) and their workers killed if they still run after
    `cancel_grace_s`; the stored batches are removed and the bake ends `cancelled`.
    `interrupt` (a service shutting down) stops the same way but keeps the stored batches and sends no
    final event: the result's status is ``"interrupted"`` and a later call on `workdir` resumes. Closing
    the executor under a running bake interrupts it the same way.
    """
    bake = None
    try:
        bake = _Bake(request, Path(workdir), executor, on_event, cancel, tasks or default_tasks(), retry, sizing)
        bake.interrupt = interrupt or threading.Event()
        bake.run()
    except _Interrupted:
        bake.stop_in_flight(cancel_grace_s)
        return BakeResult("interrupted", bake.workdir)
    except _Cancelled:
        bake.stop_in_flight(cancel_grace_s)
        bake.store.clear()
        on_event(Event("cancelled", bake.stage, bake.done, bake.total, "cancelled"))
        return BakeResult("cancelled", bake.workdir)
    except Exception as exc:
        if isinstance(exc, BakeFailed):
            stage, batch, message, where = exc.stage, exc.batch, exc.message, str(exc)
        else:  # a fault of the graph itself (disk full, unreadable scene file): still one ending
            stage = bake.stage if bake else "prepare"
            batch, message = None, f"{type(exc).__name__}: {exc}"
            where = f"{stage}: {message}"
        if bake:
            bake.stop_in_flight(cancel_grace_s)
        done, total = (bake.done, bake.total) if bake else (0, request.layout.probe_count)
        on_event(Event("failed", stage, done, total, where))
        return BakeResult("failed", Path(workdir),
                          error={"stage": stage, "batch": list(batch) if batch else None, "message": message})
    on_event(Event("succeeded", None, bake.total, bake.total, "succeeded"))
    return BakeResult("succeeded", bake.workdir, bake.workdir / "volume.lpv", bake.volume_sha256, bake.report)


class _Bake:
    """The state of one `run_bake` call."""

    def __init__(self, request, workdir, executor, on_event, cancel, tasks, retry, sizing):
        self.request, self.workdir, self.executor = request, workdir, executor
        self.on_event, self.cancel, self.tasks = on_event, cancel, tasks
        self.interrupt = threading.Event()
        self.retry, self.sizing = retry, sizing
        self.stage = "prepare"
        self.done = 0
        self.total = request.layout.probe_count
        self.stage_total = self.total  # probes this stage traces: a base's kept probes are not counted
        self.reuse = None  # worker.incremental.ReusePlan when the request names a base
        self.base_results: dict[str, dict[str, np.ndarray]] = {}
        self.in_flight: dict[Future, tuple[int, int, int]] = {}
        self.retries = 0
        self.task_seconds = {"irradiance": 0.0, "depth": 0.0}  # this run's, summed over batches
        self.flows: dict[str, StageFlow | dict] = {}  # where each stage's time went, this run
        self.cache = None  # worker.cache.SurfaceCache of the cache estimator
        self.volume_sha256 = None
        self.report = None
        with open(request.scene_path, "rb") as f:
            scene_sha = hashlib.file_digest(f, "sha256").hexdigest()
        self.spec = ContextSpec(scene_sha, Path(request.scene_path), tasks.build_context)
        self.store = BatchStore(workdir / "batches", bake_key(scene_sha, request.layout, request.quality))
        self.scene_sha256 = scene_sha

    def emit(self, kind: str, message: str = "") -> None:
        self.on_event(Event(kind, self.stage, self.done, self.stage_total, message))

    def run(self) -> None:
        timings = self.store.get_object("timings", {})
        started = self.store.get_object("started")
        if started is None:
            started = datetime.now(UTC).isoformat(timespec="seconds")
            self.store.put_object("started", started)

        self.enter("prepare")
        t0 = time.perf_counter()
        setup = self.store.get_object("setup")
        if setup is None:
            setup = self.prepare()
            self.store.put_object("setup", setup)
            timings["prepare"] = time.perf_counter() - t0
            self.store.put_object("timings", timings)
        self.finish_stage()

        skip = {"irradiance": np.zeros(self.total, bool), "depth": np.zeros(self.total, bool)}
        if self.request.base is not None:
            self.reuse = self.store.get_object("reuse")
            if self.reuse is None:
                self.reuse = self.plan_reuse(setup)
                self.store.put_object("reuse", self.reuse)
            self.base_results = self.load_base()
            skip = {"irradiance": self.reuse.irradiance >= 0, "depth": self.reuse.depth >= 0}

        positions = np.asarray(setup.positions, np.float64)
        depth_max = np.asarray(setup.depth_max, np.float64)
        quality = self.request.quality

        # invalid probes are stored as zeros (`assemble_volume`): no stage traces them
        valid = (np.asarray(setup.flags) & FLAG_VALID) != 0
        shared_cache = None
        if quality.estimator == "cache":
            self.cache, shared_cache = self.surface_cache(setup, valid, timings)

        def irradiance_args(a, b):
            extra = () if shared_cache is None else (shared_cache,)
            return (_irradiance_task, self.tasks, positions[a:b], np.arange(a, b, dtype=np.int64), valid[a:b],
                    quality, *extra)

        def depth_args(a, b):
            return (_depth_task, self.tasks, positions[a:b], np.arange(a, b, dtype=np.int64), valid[a:b],
                    depth_max[a:b], quality)

        for stage, args in (("irradiance", irradiance_args), ("depth", depth_args)):
            self.enter(stage, int((~skip[stage] & valid).sum()))
            t0 = time.perf_counter()
            ran = self.batched(stage, args, skip[stage], counted=valid)
            if ran:
                timings[stage] = timings.get(stage, 0.0) + time.perf_counter() - t0
                self.store.put_object("timings", timings)
            self.finish_stage()

        self.enter("assemble")
        t0 = time.perf_counter()
        self.assemble(setup, timings, started, t0)
        self.finish_stage()

    def enter(self, stage: str, total: int | None = None) -> None:
        self.stage = stage
        self.done = 0
        self.stage_total = self.total if total is None else total
        self.emit("stage_started")

    def finish_stage(self) -> None:
        self.done = self.stage_total
        self.emit("stage_done")

    # -- incremental rebake (docs/incremental.md) --------------------------------------------------------

    def plan_reuse(self, setup):
        """Which probes keep the base bake's results; computed once and stored, so a resume agrees."""
        from lightprobes.volume import read_volume
        from worker.incremental import plan_reuse, scene_change
        from worker.quality import Quality
        from worker.scene import Scene

        base = self.request.base
        probes_path = Path(base.workdir) / "probes.npz"
        if not probes_path.is_file():
            from worker.incremental import ReusePlan

            none = np.full(self.total, -1, np.int64)
            return ReusePlan(none, none.copy(), {}, f"bake {base.bake_id} left no probes.npz to match against")
        with np.load(probes_path, allow_pickle=False) as z:
            base_positions, base_flags, base_depth_max = z["positions"], z["flags"], z["depth_max"]
        volume = read_volume(Path(base.workdir) / "volume.lpv")
        base_quality = Quality(**json.loads(volume.metadata["bake_params"]))
        quality = self.request.quality
        same_irradiance = dataclasses.replace(base_quality, depth_resolution=0) == dataclasses.replace(
            quality, depth_resolution=0)
        same_depth = (base_quality.depth_resolution, base_quality.seed) == (quality.depth_resolution, quality.seed)
        change = scene_change(Scene.from_bytes(Path(base.scene_path).read_bytes()),
                              Scene.from_bytes(Path(self.request.scene_path).read_bytes()))
        return plan_reuse(change, setup.positions, setup.flags, setup.depth_max, base_positions, base_flags,
                          base_depth_max, same_irradiance, same_depth)

    def load_base(self) -> dict[str, dict[str, np.ndarray]]:
        """The base volume's stored results at the kept probes (float32 as stored: the same bits go out)."""
        from lightprobes.volume import read_volume

        volume = read_volume(Path(self.request.base.workdir) / "volume.lpv")
        irr, dep = self.reuse.irradiance, self.reuse.depth
        return {"irradiance": {"sh": np.asarray(volume.probe_sh)[irr[irr >= 0]],
                               "error": np.asarray(volume.probe_error)[irr[irr >= 0]]},
                "depth": {"depth": np.asarray(volume.probe_depth)[dep[dep >= 0]]}}

    # -- the surface cache (estimator "cache", worker.cache) ----------------------------------------------

    def surface_cache(self, setup, valid: np.ndarray, timings: dict):
        """The cache stages: the seed (where there is one), then the cache, each in batches by probe over
        the valid probes and one reduction in probe order (the same bits for any split), stored so a
        resume reads them back. → (cache, its `Shared` reference for the irradiance batches)"""
        from worker.cache import cache_grid

        quality = self.request.quality
        positions = np.asarray(setup.positions, np.float64)
        grid = cache_grid(positions[valid], quality.cache_cell)
        seed = self.cache_pass(SEED_STAGE, positions, valid, grid, (None, None), timings) \
            if SEED_STAGE in cache_stages(quality) else (None, None)
        return self.cache_pass(CACHE_STAGE, positions, valid, grid, seed, timings)

    def cache_pass(self, stage: str, positions, valid, grid, seed, timings: dict):
        """One cache stage; `seed` is (the seed's cache, its `Shared` reference) or (None, None). The
        batches take the seed by reference: pickled into every task, a real interior's (40 MB) held the
        pool's dispatch thread. → (cache, its reference: the stored stage object itself)"""
        from worker.cache import reduce_cache

        quality = self.request.quality
        seed_pass = stage == SEED_STAGE
        self.task_seconds[stage] = 0.0
        self.enter(stage, int(valid.sum()))
        t0 = time.perf_counter()

        seed, shared_seed = seed

        def cache_args(a, b):
            # batches span invalid probes (not split at each: Sponza's 336 would make 127 pieces of its
            # grid) and pass the valid ones alone
            sel = a + np.flatnonzero(valid[a:b])
            return (_cache_task, self.tasks, positions[sel], sel.astype(np.int64), quality, grid, shared_seed,
                    seed_pass)

        ran = self.batched(stage, cache_args, np.zeros(self.total, bool), counted=valid)
        cache = self.store.get_object(stage)
        if cache is None:
            _, batches = self.store.covered(stage, self.total)
            parts = [self.store.load_batch(b) for b in sorted(batches, key=lambda b: b.start)]
            cache = reduce_cache(grid, parts, seed, quality.seed)
            self.store.put_object(stage, cache)
            ran = True
        shared = Shared.of_file(self.store.object_path(stage))
        if ran:  # the reduction is the stage's too: it runs here, while the workers wait
            timings[stage] = timings.get(stage, 0.0) + time.perf_counter() - t0
            self.store.put_object("timings", timings)
        self.finish_stage()
        return cache, shared

    # -- running tasks ---------------------------------------------------------------------------------

    def check_cancel(self) -> None:
        if self.cancel.is_set():
            raise _Cancelled()
        if self.interrupt.is_set():
            raise _Interrupted()

    def submit(self, fn, *args) -> Future:
        try:
            return self.executor.submit(self.spec, fn, *args)
        except ExecutorClosed as exc:  # a shutdown closed it under the bake
            raise _Interrupted() from exc

    def prepare(self):
        """The prepare task's value, retried like a batch when its worker dies, watching the cancel flag.
        The other workers meanwhile load the scene, so the first batches do not wait for it."""
        for _ in range(int(self.executor.workers) - 1):
            self.submit(_load_context_task)
        for attempt in range(1, self.retry.max_attempts + 1):
            t0 = time.perf_counter()
            future = self.submit(_prepare_task, self.tasks, self.request.layout, self.request.quality)
            self.in_flight[future] = (0, self.total, attempt)
            while not future.done():
                self.check_cancel()
                wait([future], timeout=_POLL_S)
            del self.in_flight[future]
            try:
                outcome = future.result()
                self.flows["prepare"] = {
                    "task_seconds": round(outcome.seconds, 6),
                    "context_seconds": round(outcome.context_seconds, 6),
                    # the worker was not free or not started yet, the pipe, the result's way back
                    "waiting_seconds": round(max(0.0, time.perf_counter() - t0 - outcome.seconds
                                                 - outcome.context_seconds), 6),
                }
                return outcome.value
            except WorkerLost as exc:
                if attempt == self.retry.max_attempts:
                    raise BakeFailed(self.stage, None, f"worker lost {attempt} times; last: {exc}") from exc
                self.retries += 1
                self.emit("progress", f"prepare retried after {exc}")
            except TaskAborted as exc:  # the graph aborts only on its way out: the executor was closed
                raise _Interrupted() from exc
            except TaskFailed as exc:
                raise BakeFailed(self.stage, None, str(exc)) from exc

    def stop_in_flight(self, grace_s: float) -> None:
        """Abort the running tasks (their results are dropped): they are asked to stop, and their workers
        are killed if they still run after `grace_s`."""
        if self.in_flight:
            self.executor.abort(list(self.in_flight), grace_s)
            self.in_flight.clear()

    def batched(self, stage: str, make_args, skip: np.ndarray, counted: np.ndarray | None = None) -> bool:
        """Run `stage` over every probe without a stored result and not in `skip` (kept from a base);
        False when all were stored already. Progress counts the probes in `counted` (default all): those
        a batch traces."""
        mask, _ = self.store.covered(stage, self.total)
        counted = np.ones(self.total, bool) if counted is None else counted
        counts = np.concatenate([[0], np.cumsum(counted)])
        self.done = int((mask & ~skip & counted).sum())
        mask = mask | skip
        if self.done:
            self.emit("progress", f"resumed: {self.done} probes already stored")
        todo = deque(gaps(mask))
        if not todo:
            return False
        undispatched = sum(b - a for a, b in todo)
        retry_queue: deque[tuple[int, int, int]] = deque()
        size = self.sizing.fixed or self.sizing.first_batch
        rate = None  # probes per second of task time, smoothed
        workers = max(1, int(self.executor.workers))
        flow = self.flows[stage] = StageFlow(workers)

        def dispatch() -> None:
            nonlocal undispatched
            while len(self.in_flight) < workers and (retry_queue or todo):
                if retry_queue:
                    a, b, attempt = retry_queue.popleft()
                else:
                    a, stop = todo.popleft()
                    # near the end of a stage, split what is left evenly so no worker idles
                    n = size if rate is None or self.sizing.fixed else min(size, math.ceil(undispatched / workers))
                    b = min(stop, a + max(1, n))
                    if b < stop:
                        todo.appendleft((b, stop))
                    undispatched -= b - a
                    attempt = 0
                fn, *args = make_args(a, b)
                self.in_flight[self.submit(fn, *args)] = (a, b, attempt)

        while todo or retry_queue or self.in_flight:
            self.check_cancel()
            dispatch()
            finished, _ = wait(list(self.in_flight), timeout=_POLL_S, return_when=FIRST_COMPLETED)
            results = []
            for future in finished:
                a, b, attempt = self.in_flight.pop(future)
                try:
                    outcome = future.result()
                except WorkerLost as exc:
                    if attempt + 1 >= self.retry.max_attempts:
                        raise BakeFailed(stage, (a, b), f"worker lost {attempt + 1} times; last: {exc}") from exc
                    self.retries += 1
                    retry_queue.append((a, b, attempt + 1))
                    self.emit("progress", f"batch {a}-{b} retried after {exc}")
                    continue
                except TaskAborted as exc:  # the executor was closed under the bake (a shutdown)
                    raise _Interrupted() from exc
                except TaskFailed as exc:
                    raise BakeFailed(stage, (a, b), str(exc)) from exc
                results.append((a, b, outcome))
                measured = (b - a) / max(outcome.seconds, 1e-6)
                rate = measured if rate is None else 0.5 * rate + 0.5 * measured
                if not self.sizing.fixed:
                    wanted = int(self.sizing.target_seconds * rate)
                    size = max(1, min(wanted, int(size * self.sizing.max_growth), self.sizing.max_batch))
            if results and not (self.cancel.is_set() or self.interrupt.is_set()):
                dispatch()  # the freed workers start their next batch before these results are stored
            for a, b, outcome in results:
                self.store.put_batch(stage, a, b, outcome.value)
                self.task_seconds[stage] += outcome.seconds
                flow.record(b - a, outcome)
                self.done += int(counts[b] - counts[a])
                self.emit("progress")
        flow.finish()
        return True

    # -- assemble ----------------------------------------------------------------------------------------

    def load_stage(self, stage: str) -> tuple[dict[str, np.ndarray], int]:
        """Concatenated arrays of every stored batch of `stage`, in probe order, and the rays they cast."""
        mask, batches = self.store.covered(stage, self.total)
        kept = getattr(self.reuse, stage) >= 0 if self.reuse is not None else np.zeros(self.total, bool)
        if not (mask | kept).all():
            missing = gaps(mask | kept)[0]
            raise BakeFailed(stage, missing, "stored results are missing for these probes")
        parts = [self.store.load_batch(b) for b in batches]
        rays = int(sum(int(p.pop("rays_traced")) for p in parts))
        base = self.base_results.get(stage, {})
        names = list(parts[0].keys()) if parts else list(base)
        out = {}
        for k in names:
            first = parts[0][k] if parts else base[k]
            full = np.zeros((self.total,) + first.shape[1:], np.float64 if k != "depth" else np.float32)
            for b, p in zip(batches, parts, strict=True):
                full[b.start : b.stop] = p[k]
            if kept.any():  # a batch may overlap kept probes (stored before the plan): the base wins
                full[kept] = base[k]
            out[k] = full
        return out, rays

    def assemble(self, setup, timings: dict, started: str, t0: float) -> None:
        from lightprobes.sampler import layout_grid_metadata
        from lightprobes.textures import volume_textures
        from worker.tasks import bake_metadata

        irr, irr_rays = self.load_stage("irradiance")
        dep, dep_rays = self.load_stage("depth")
        metadata = {**bake_metadata(self.scene_sha256, self.request.quality, started),
                    **layout_grid_metadata(self.request.layout), **self.request.metadata}
        volume = self.tasks.assemble(setup, irr["sh"], irr["error"], dep["depth"], metadata)
        del irr, dep  # the volume holds their float32 copies; the file and textures are made next

        self.workdir.mkdir(parents=True, exist_ok=True)
        self.volume_sha256 = write_volume(self.workdir / "volume.lpv", volume)
        # what a later incremental bake matches its probes against (float64, before float32 storage)
        probes = io.BytesIO()
        np.savez(probes, positions=np.asarray(setup.positions, np.float64), flags=np.asarray(setup.flags),
                 depth_max=np.asarray(setup.depth_max, np.float64))
        write_atomic(self.workdir / "probes.npz", probes.getvalue())

        textures_dir = self.workdir / "textures"
        manifest = {}
        for name, texture in volume_textures(volume).items():
            write_atomic(textures_dir / f"{name}.bin", texture.data)
            manifest[name] = texture.manifest()
        write_atomic(textures_dir / "manifest.json", json.dumps(manifest, indent=2, sort_keys=True).encode())

        timings = {**timings, "assemble": time.perf_counter() - t0}
        cache_rays = 0 if self.cache is None else self.cache.total_rays
        self.report = build_report(volume, setup, timings, irr_rays + dep_rays + cache_rays, self.executor.workers,
                                   self.retries, self.task_seconds)
        self.report["time_breakdown"] = {s: f.summary() if isinstance(f, StageFlow) else f
                                         for s, f in self.flows.items()}
        if self.cache is not None:
            self.report["cache"] = self.cache.summary()
        if self.request.base is not None:
            self.report["incremental"] = {
                "base": self.request.base.bake_id,
                "reused": {s: int((getattr(self.reuse, s) >= 0).sum()) for s in ("irradiance", "depth")},
                # probes inside geometry are neither reused nor traced
                "traced": {s: int(((getattr(self.reuse, s) < 0) & ((setup.flags & FLAG_VALID) != 0)).sum())
                           for s in ("irradiance", "depth")},
                "reason": self.reuse.reason,
                **self.reuse.counts,
            }
        write_atomic(self.workdir / "report.json", json.dumps(self.report, indent=2).encode())


class StageFlow:
    """Where a batched stage's worker time went, from each batch's `Outcome` (worker clocks: on Ray
    nodes of other machines the idle split is as good as their clocks agree).

    Per worker, the stage's wall time is: idle before its first batch (dispatch, a worker still
    starting) + building contexts + running batches + idle between batches (result round trips) +
    idle after its last batch until the stage ended (the tail). Summed over the `workers` slots.
    `task_cpu_seconds` over `task_seconds` is the share of a core the batches got (other work on the
    machine takes the rest).
    """

    def __init__(self, workers: int):
        self.workers = workers
        self.t0 = time.time()
        self.t1 = self.t0
        self.batches: list[tuple[int, Any]] = []  # (probes, Outcome)

    def record(self, probes: int, outcome) -> None:
        self.batches.append((probes, outcome))

    def finish(self) -> None:
        self.t1 = time.time()

    def summary(self) -> dict[str, float | int]:
        wall = self.t1 - self.t0
        by_worker: dict[int, list] = {}
        for probes, o in sorted(self.batches, key=lambda b: b[1].started):
            by_worker.setdefault(o.worker, []).append((probes, o))
        start = tail = context = busy = cpu = first_extra = 0.0
        per_probe = [o.seconds / p for ws in by_worker.values() for p, o in ws[1:] if p]
        typical = float(np.median(per_probe)) if per_probe else None
        for ws in by_worker.values():
            first, last = ws[0][1], ws[-1][1]
            start += max(0.0, first.started - first.context_seconds - self.t0)
            tail += max(0.0, self.t1 - (last.started + last.seconds))
            context += sum(o.context_seconds for _, o in ws)
            busy += sum(o.seconds for _, o in ws)
            cpu += sum(o.cpu_seconds for _, o in ws)
            if typical is not None:  # first batches that ran slower than the rest: compiling, caches
                first_extra += max(0.0, first.seconds - ws[0][0] * typical)
        start += wall * max(0, self.workers - len(by_worker))  # slots that got no batch at all
        between = max(0.0, wall * self.workers - start - tail - context - busy)
        return {"batches": len(self.batches), "wall_seconds": round(wall, 6), "task_seconds": round(busy, 6),
                "task_cpu_seconds": round(cpu, 6),
                "context_seconds": round(context, 6), "first_batches_extra_seconds": round(first_extra, 6),
                "idle_start_seconds": round(start, 6), "idle_between_seconds": round(between, 6),
                "idle_tail_seconds": round(tail, 6)}


def build_report(volume, setup, stage_seconds: dict, batch_rays: int, workers: int, retries: int,
                 task_seconds: dict) -> dict:
    """The quality report of DESIGN §4 ``/report``. `stage_seconds` is wall time per stage (summed over
    resumed runs); `task_seconds` the time workers spent in batches of this run (over `workers` × the
    stage's wall time, the share of the pool the graph kept busy)."""
    flags = np.asarray(volume.probe_flags)
    valid = (flags & FLAG_VALID) != 0
    error = np.asarray(volume.probe_error, np.float64)[valid]
    counts = dict(setup.counts)
    stats = {k: None for k in ("min", "mean", "p50", "p95", "max")}
    if error.size:
        stats = {"min": float(error.min()), "mean": float(error.mean()), "p50": float(np.percentile(error, 50)),
                 "p95": float(np.percentile(error, 95)), "max": float(error.max())}
    return {
        "probes": {
            "total": int(flags.size),
            "valid": int(valid.sum()),
            "invalid": int((~valid).sum()),
            "inside": int(((flags & FLAG_INSIDE) != 0).sum()),
            "relocated": int(((flags & FLAG_RELOCATED) != 0).sum()),
        },
        "classification": {k: int(v) for k, v in counts.items()},
        "error": stats,
        "stage_seconds": {s: round(float(stage_seconds.get(s, 0.0)), 6)
                          for s in STAGES[:1] + tuple(c for c in (SEED_STAGE, CACHE_STAGE) if c in stage_seconds)
                          + STAGES[1:]},
        "task_seconds": {s: round(float(v), 6) for s, v in task_seconds.items()},
        "rays_traced": batch_rays + int(setup.rays_traced),
        "workers": int(workers),
        "retries": int(retries),
        "tets": int(np.asarray(volume.tet_vertices).shape[0]),
    }
