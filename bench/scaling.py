"""How the job graph scales: speed-up of 2 workers over 1, per-batch overhead, memory per worker.

    .venv/bin/python bench/scaling.py [--probes-per-axis 8] [--no-ray] [--skip-memory]

Prints, for the local process pool (and Ray, when installed):
- wall time of the same Cornell-box bake (production quality) on 1 and 2 workers, and the speed-up
  (the machine has 2 cores; the target is ≥ 1.8), the bakes' volumes compared for equal bytes; before
  each pair, the speed-up two plain processes get on the same machine at that moment (the baseline:
  other work on a shared machine caps both);
- per-batch overhead: the round trip (dispatch, run, result return) of a task that does nothing but
  return an array the size of a real batch result, so what is measured is the executor alone;
- resident memory per worker for a 1.3M-triangle scene (a subdivided sphere): idle, and after it built
  its embree scene and traced a batch.
Writes bench/out/scaling.png.
"""

from __future__ import annotations

import argparse
import hashlib
import multiprocessing
import os
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from lightprobes.layout import grid
from worker.executors import ContextSpec
from worker.executors.local import LocalExecutor
from worker.graph import BakeRequest, _build_bake_context, run_bake
from worker.loaders import load_scene_file
from worker.quality import PRESETS

sys.path.insert(0, str(Path(__file__).resolve().parent))
from scale import peak_kib  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "bench" / "out"


def cornell_request(workdir: Path, per_axis: int) -> BakeRequest:
    scene = load_scene_file(ROOT / "examples" / "cornell-box" / "CornellBox-Original.obj")
    path = workdir / "cornell.scene"
    path.write_bytes(scene.to_bytes())
    lo, hi = scene.bounds
    pad = 0.1 * (hi - lo)
    layout = grid(lo + pad, hi - pad, resolution=(per_axis - 1,) * 3)
    return BakeRequest(path, layout, PRESETS["production"], metadata={"created": "2026-01-01T00:00:00Z"})


def timed_bake(request: BakeRequest, executor, workdir: Path) -> tuple[float, dict, bytes]:
    t0 = time.perf_counter()
    result = run_bake(request, workdir, executor, lambda e: None, threading.Event())
    wall = time.perf_counter() - t0
    assert result.status == "succeeded", result.error
    return wall, result.report, result.volume_path.read_bytes()


def warm(executor, request: BakeRequest) -> None:
    """Start every worker, build its context and trace one probe (compiling what compiles on first
    use), so the timings compare baking, not start-up."""
    spec = ContextSpec(hashlib.sha256(request.scene_path.read_bytes()).hexdigest(), request.scene_path,
                       _build_bake_context)
    futures = [executor.submit(spec, _trace_one, request.layout.positions[:1], request.quality)
               for _ in range(executor.workers)]
    for f in futures:
        f.result()


def _trace_one(ctx, positions, quality):
    from worker import graph

    graph._irradiance_task(ctx, graph.default_tasks(), positions, np.zeros(1, np.int64), quality)
    graph._depth_task(ctx, graph.default_tasks(), positions, np.zeros(1, np.int64), np.ones(1), quality)
    time.sleep(0.3)  # keep this worker busy so the next warm-up task goes to another one


def _sleep(ctx, seconds):
    time.sleep(seconds)


def _build_nothing(payload: bytes) -> None:
    return None


def _return_array(ctx, nbytes: int):
    return np.zeros(nbytes // 8)


def _burn(seconds_hint: float) -> float:
    """Pure Python CPU work (no BLAS threads) for about `seconds_hint` on an idle core."""
    t0 = time.perf_counter()
    x = 0
    for i in range(int(seconds_hint * 1e7)):
        x += i * i
    return time.perf_counter() - t0


def machine_speedup(pool) -> float:
    """What two processes gain over one on this machine right now (others share it): the baseline."""
    t0 = time.perf_counter()
    pool.map(_burn, [1.0])
    one = time.perf_counter() - t0
    t0 = time.perf_counter()
    pool.map(_burn, [1.0, 1.0], chunksize=1)
    two = time.perf_counter() - t0
    return 2 * one / two


def speedup(make, label: str, request: BakeRequest, tmp: Path, repeats: int, control) -> dict:
    """1 and 2 workers, interleaved `repeats` times, each pair after a baseline of plain processes."""
    rows = {1: [], 2: []}
    ratios, baselines = [], []
    for rep in range(repeats):
        baselines.append(machine_speedup(control))
        for workers in (1, 2):
            with make(workers) as executor:
                warm(executor, request)
                load = os.getloadavg()[0]
                wall, report, data = timed_bake(request, executor, tmp / f"{label}-{workers}-{rep}")
            rows[workers].append((wall, report, data))
            busy = report["task_seconds"]["irradiance"] / (workers * report["stage_seconds"]["irradiance"])
            stages = ", ".join(f"{k} {v:.2f}s" for k, v in report["stage_seconds"].items())
            print(f"  {label:5s} {workers} worker(s): {wall:6.2f} s wall  ({stages}; "
                  f"{report['rays_traced'] / wall / 1e6:.2f} M rays/s; workers busy {busy:.1%} of irradiance; "
                  f"load average before {load:.1f})")
        ratios.append(rows[1][-1][0] / rows[2][-1][0])
        slowdown = rows[2][-1][1]["task_seconds"]["irradiance"] / rows[1][-1][1]["task_seconds"]["irradiance"]
        print(f"  {label:5s} pair {rep + 1}: speed-up {ratios[-1]:.2f}x; plain processes gained "
              f"{baselines[-1]:.2f}x on the same machine just before; the same probes took {slowdown:.2f}x "
              f"the task time with both cores busy")
    best = {w: min(r, key=lambda row: row[0]) for w, r in rows.items()}
    ratio = best[1][0] / best[2][0]
    same = len({row[2] for r in rows.values() for row in r}) == 1
    print(f"  {label:5s} speed-up 2 over 1: best walls {ratio:.2f}x, best pair {max(ratios):.2f}x, "
          f"median pair {statistics.median(ratios):.2f}x (baseline median {statistics.median(baselines):.2f}x); "
          f"all volumes equal bytes: {same}")
    return {"walls": {w: b[0] for w, b in best.items()}, "speedup": ratio, "volume": best[2][2]}


def overhead(make, label: str, request: BakeRequest, sizes: dict[str, int], repeats: int = 60) -> dict:
    spec = ContextSpec(hashlib.sha256(request.scene_path.read_bytes()).hexdigest(), request.scene_path,
                       _build_bake_context)
    out = {}
    with make(1) as executor:
        warm(executor, request)
        for name, nbytes in sizes.items():
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                executor.submit(spec, _return_array, nbytes).result()
                times.append(time.perf_counter() - t0)
            out[name] = statistics.median(times)
            print(f"  {label:5s} round trip, result {name:28s}: median {out[name] * 1e3:7.2f} ms"
                  f"  (p90 {np.percentile(times, 90) * 1e3:.2f} ms)")
    return out


def rss_kib(pid: int) -> int:
    return peak_kib(pid, "VmRSS")


def sphere_scene(subdivisions: int = 8):
    """A closed icosphere of radius 10 (1,310,720 triangles at 8 subdivisions), grey, lit by a point
    light at its centre: a large mesh with nothing else to it."""
    import trimesh

    from worker.scene import Material, PointLight, Scene

    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=10.0)
    return Scene(vertices=np.asarray(sphere.vertices, np.float64), faces=np.asarray(sphere.faces, np.int32),
                 face_material=np.zeros(len(sphere.faces), np.int32),
                 materials=[Material("white", np.full(3, 0.5), np.zeros(3))], lights=[PointLight(
                     np.zeros(3), np.full(3, 10.0))])


def memory(make, label: str, tmp: Path) -> None:
    scene = sphere_scene()
    path = tmp / "sphere.scene"
    path.write_bytes(scene.to_bytes())
    spec = ContextSpec(hashlib.sha256(path.read_bytes()).hexdigest(), path, _build_bake_context)
    layout = grid([-3, -3, -3], [3, 3, 3], resolution=(1, 1, 1))
    from worker import graph

    tiny = tmp / "tiny.bin"
    tiny.write_bytes(b"start")
    idle_spec = ContextSpec(hashlib.sha256(b"start").hexdigest(), tiny, _build_nothing)
    with make(2) as executor:
        for f in [executor.submit(idle_spec, _sleep, 0.3) for _ in range(2)]:
            f.result()
        idle = {pid: rss_kib(pid) for pid in executor.worker_pids()}
        futures = [executor.submit(spec, graph._irradiance_task, graph.default_tasks(), layout.positions[:4],
                                   np.arange(4), PRESETS["preview"]) for _ in range(4)]
        for f in futures:
            f.result()
        loaded = {pid: rss_kib(pid) for pid in executor.worker_pids()}
    print(f"  {label:5s} scene: {len(scene.faces):,} triangles, {path.stat().st_size / 2**20:.0f} MiB as bytes")
    for pid in loaded:
        print(f"  {label:5s} worker {pid}: idle {idle.get(pid, 0) / 1024:6.0f} MiB, with the scene "
              f"{loaded[pid] / 1024:6.0f} MiB")


def plot(results: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    for i, (label, r) in enumerate(results.items()):
        walls = r["speedup"]["walls"]
        ax[0].bar([i * 3, i * 3 + 1], [walls[1], walls[2]], label=label)
        ax[0].text(i * 3 + 0.5, max(walls.values()), f"{r['speedup']['speedup']:.2f}x", ha="center")
        names = list(r["overhead"])
        ax[1].bar(np.arange(len(names)) + 0.4 * i, [r["overhead"][n] * 1e3 for n in names], width=0.4, label=label)
        ax[1].set_xticks(np.arange(len(names)) + 0.2, names, rotation=15, fontsize=7)
    ax[0].set_ylabel("bake wall time (s), 1 then 2 workers")
    ax[1].set_ylabel("per-batch round trip (ms)")
    ax[0].legend()
    ax[1].legend()
    fig.tight_layout()
    OUT.mkdir(parents=True, exist_ok=True)
    fig.savefig(OUT / "scaling.png", dpi=120)
    print(f"wrote {OUT / 'scaling.png'}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--probes-per-axis", type=int, default=9)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--no-ray", action="store_true")
    parser.add_argument("--skip-memory", action="store_true")
    args = parser.parse_args()

    executors = {"local": lambda n: LocalExecutor(workers=n)}
    if not args.no_ray:
        try:
            import ray

            from worker.executors.ray_executor import RayExecutor

            ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
            executors["ray"] = lambda n: RayExecutor(workers=n)
        except ImportError:
            print("ray is not installed: local pool only")

    # a batch result as big as the largest real ones: 4096 probes of 12x12 depth, or 64 probes of SH
    sizes = {"empty": 8, "irradiance, 64 probes (14 KiB)": 64 * 28 * 8,
             "depth, 4096 probes (4.5 MiB)": 4096 * 12 * 12 * 2 * 4}
    results = {}
    with tempfile.TemporaryDirectory() as tmpdir:
        tmp = Path(tmpdir)
        request = cornell_request(tmp, args.probes_per_axis)
        print(f"Cornell box, {request.layout.probe_count} probes, production quality "
              f"({request.quality.rays_per_probe} rays per probe)")
        with multiprocessing.get_context("spawn").Pool(2) as control:
            control.map(_burn, [0.01, 0.01])
            for label, make in executors.items():
                results[label] = {"speedup": speedup(make, label, request, tmp, args.repeats, control)}
        if len(results) == 2:
            same = results["local"]["speedup"]["volume"] == results["ray"]["speedup"]["volume"]
            print(f"  local and ray volumes equal bytes: {same}")
        print("Per-batch overhead (1 worker, context already built):")
        for label, make in executors.items():
            results[label]["overhead"] = overhead(make, label, request, sizes)
        if not args.skip_memory:
            print("Memory per worker, 1.3M-triangle sphere:")
            for label, make in executors.items():
                memory(make, label, tmp)
    plot(results)


if __name__ == "__main__":
    main()
