"""Small real task functions for testing the job graph apart from the path tracer.

The "scene" is a JSON payload of knobs; the context is built from it once per worker. Irradiance and
depth are deterministic numpy functions of (seed, probe index) only, so any batch split or worker
count gives the same bits, and each probe can be made to take a set time, to raise, or to kill the
worker process running it.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import Delaunay

from lightprobes.layout import Layout
from lightprobes.volume import FLAG_VALID, NO_NEIGHBOUR, Volume
from worker.executors import TaskStopped, stop_requested
from worker.graph import BakeRequest, BakeTasks, BatchSizing, Event, RetryPolicy, run_bake
from worker.quality import Quality

BUILDS = {"count": 0}


def write_scene(path: Path, **knobs) -> Path:
    """knobs: seconds_per_probe, raise_at_probe, prepare_raises, kill_at_probe (every time),
    kill_once_at_probe or kill_once_in_prepare + marker (a file: the first worker to get there creates
    it and dies)."""
    path.write_bytes(json.dumps(knobs, sort_keys=True).encode())
    return path


def build_context(payload: bytes) -> dict:
    BUILDS["count"] += 1
    return {"knobs": json.loads(payload), "pid": os.getpid(), "builds": BUILDS["count"]}


@dataclass
class Setup:
    positions: np.ndarray
    flags: np.ndarray
    depth_max: np.ndarray
    counts: dict = field(default_factory=dict)
    rays_traced: int = 0


def prepare(ctx, layout, quality) -> Setup:
    if ctx["knobs"].get("prepare_raises"):
        raise ValueError("scene has no triangles")
    if ctx["knobs"].get("kill_once_in_prepare"):
        _kill_once(ctx["knobs"]["marker"])
    n = layout.probe_count
    return Setup(np.asarray(layout.positions, np.float64), np.full(n, FLAG_VALID, np.uint8),
                 np.full(n, 2.0), {"valid": n}, 10 * n)


@dataclass
class Irradiance:
    sh: np.ndarray
    error: np.ndarray
    rays_traced: int


@dataclass
class Depth:
    depth: np.ndarray
    rays_traced: int


def _per_probe(ctx, probe_indices, quality):
    knobs = ctx["knobs"]
    for i in probe_indices.tolist():
        if i == knobs.get("raise_at_probe"):
            raise RuntimeError(f"probe {i} diverged")
        if i == knobs.get("kill_at_probe"):
            os.kill(os.getpid(), signal.SIGKILL)
        if i == knobs.get("kill_once_at_probe"):
            _kill_once(knobs["marker"])
        _sleep_unless_stopped(knobs.get("seconds_per_probe", 0.0))
        yield i, np.random.default_rng([quality.seed, i])


def _kill_once(marker: str) -> None:
    """SIGKILL this worker the first time any worker gets here (`marker` records that it happened)."""
    try:
        os.close(os.open(marker, os.O_CREAT | os.O_EXCL))
    except FileExistsError:
        return
    os.kill(os.getpid(), signal.SIGKILL)


def _sleep_unless_stopped(seconds: float) -> None:
    """Sleep in slices, checking between them as a path tracer checks between rounds of rays."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if stop_requested():
            raise TaskStopped()
        time.sleep(min(0.01, max(0.0, end - time.monotonic())))


def irradiance(ctx, positions, probe_indices, quality) -> Irradiance:
    sh = np.empty((len(probe_indices), 9, 3))
    err = np.empty(len(probe_indices))
    for k, (_i, rng) in enumerate(_per_probe(ctx, probe_indices, quality)):
        sh[k] = rng.normal(size=(9, 3)) + positions[k].sum()
        err[k] = rng.uniform(0.001, 0.1)
    return Irradiance(sh, err, 100 * len(probe_indices))


def depth(ctx, positions, probe_indices, depth_max, quality) -> Depth:
    r = quality.depth_resolution
    out = np.empty((len(probe_indices), r, r, 2), np.float32)
    for k, (_i, rng) in enumerate(_per_probe(ctx, probe_indices, quality)):
        mean = rng.uniform(0, depth_max[k], size=(r, r))
        out[k, ..., 0] = mean
        out[k, ..., 1] = mean * mean
    return Depth(out, r * r * len(probe_indices))


def assemble(setup, sh, error, depth, metadata) -> Volume:
    tri = Delaunay(setup.positions)
    vertices = tri.simplices.astype(np.int64)
    neighbours = tri.neighbors.astype(np.int64)
    p = setup.positions[vertices]
    negative = np.einsum("ij,ij->i", np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), p[:, 3] - p[:, 0]) < 0
    vertices[negative] = vertices[negative][:, [1, 0, 2, 3]]
    neighbours[negative] = neighbours[negative][:, [1, 0, 2, 3]]
    neighbours[neighbours < 0] = NO_NEIGHBOUR
    lo, hi = setup.positions.min(0), setup.positions.max(0)
    return Volume(
        probe_positions=setup.positions.astype(np.float32),
        probe_sh=sh.astype(np.float32),
        probe_depth=depth.astype(np.float32),
        probe_flags=setup.flags,
        probe_error=error.astype(np.float32),
        tet_vertices=vertices.astype(np.uint32),
        tet_neighbours=neighbours.astype(np.uint32),
        lookup=np.zeros((2, 2, 2), np.uint32),
        lookup_min=lo,
        lookup_max=hi,
        metadata={"octahedral": "y-up-v1", "sh_basis": "meep-l2-cs", "depth_max": json.dumps("per probe"),
                  "lookup_min": json.dumps(lo.tolist()), "lookup_max": json.dumps(hi.tolist()), **metadata},
    )


TASKS = BakeTasks(build_context, prepare, irradiance, depth, assemble)


def echo(ctx, value):
    """An executor task: what the worker knows, and the value back."""
    return {"pid": os.getpid(), "builds": ctx["builds"], "context_pid": ctx["pid"], "value": value}


def shared_identity(ctx, seconds, obj):
    """An executor task taking a `Shared` argument: the object's id in its worker, and what it holds."""
    time.sleep(seconds)
    return {"pid": os.getpid(), "object": id(obj), "sum": float(obj["values"].sum()), "label": obj["label"]}


def _announce(started: str | None) -> None:
    """Create the file `started` (when given): the test's sign that the task is running."""
    if started:
        Path(started).touch()


def sleep_then_echo(ctx, seconds, value, started=None):
    _announce(started)
    time.sleep(seconds)
    return echo(ctx, value)


def sleep_until_stopped(ctx, seconds, started=None):
    """Cooperates with abort: returns early, raising TaskStopped, when asked to stop."""
    _announce(started)
    _sleep_unless_stopped(seconds)
    return echo(ctx, "not stopped")


def fail(ctx, message):
    raise KeyError(message)


def die(ctx):
    os.kill(os.getpid(), signal.SIGKILL)


def process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a killed child stays a zombie until reaped; /proc tells a zombie from a live process
    with open(f"/proc/{pid}/stat") as f:
        return f.read().split(") ")[1][0] != "Z"


# -- running bakes in tests ---------------------------------------------------------------------------


def grid_layout(n_side: int = 4) -> Layout:
    axis = np.arange(n_side, dtype=np.float64)
    z, y, x = np.meshgrid(axis, axis, axis, indexing="ij")
    return Layout(np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1))


def bake(tmp_path: Path, executor, name="bake", layout=None, quality=Quality(depth_resolution=4),
         sizing=BatchSizing(), retry=RetryPolicy(), cancel=None, on_event=None, **knobs):
    """Bake the toy scene with `knobs` on `executor` into tmp_path/name; returns (result, events)."""
    scene = write_scene(tmp_path / f"{name}-scene.json", **knobs)
    events: list[Event] = []

    def record(event):
        events.append(event)
        if on_event:
            on_event(event)

    request = BakeRequest(scene, layout or grid_layout(), quality, metadata={"created": "2026-01-01T00:00:00"})
    result = run_bake(request, tmp_path / name, executor, record, cancel or threading.Event(),
                      tasks=TASKS, sizing=sizing, retry=retry)
    return result, events


def volume_content(path: Path) -> tuple[dict[str, bytes], dict[str, str]]:
    """A volume file's tensors (raw bytes) and metadata, less the scene hash (the test scenes' knobs
    differ where the results must not)."""
    from safetensors import safe_open

    with safe_open(str(path), "numpy") as f:
        meta = dict(f.metadata())
        tensors = {k: f.get_tensor(k).tobytes() for k in f.keys()}
    meta.pop("scene_sha256", None)
    return tensors, meta


def bake_cancelled_mid_batch(tmp_path: Path, executor):
    """Bake on `executor` and cancel it while a long batch runs; the executor must offer `busy_pids()`.

    The first two batches are one probe each; the next are half the rest each (15 s), so the cancel lands
    inside one. Returns (result, events, pids busy at the cancel, seconds from the cancel to the end).
    """
    cancel = threading.Event()
    two_stored = threading.Event()
    busy_at_cancel: list[int] = []
    cancelled_at: list[float] = []

    def on_event(event):
        if event.kind == "progress" and event.stage == "irradiance" and event.done >= 2:
            two_stored.set()

    def cancel_while_a_long_batch_runs():
        two_stored.wait(30)
        while not busy_at_cancel:
            busy_at_cancel.extend(executor.busy_pids())
            time.sleep(0.02)
        cancelled_at.append(time.monotonic())
        cancel.set()

    threading.Thread(target=cancel_while_a_long_batch_runs, daemon=True).start()
    sizing = BatchSizing(first_batch=1, max_growth=1000, target_seconds=100.0)
    result, events = bake(tmp_path, executor, sizing=sizing, cancel=cancel, on_event=on_event,
                          seconds_per_probe=0.5)
    return result, events, busy_at_cancel, time.monotonic() - cancelled_at[0]
