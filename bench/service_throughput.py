"""Whole-bake throughput through the service, against embree alone and the single-core bench rate.

    OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1 .venv/bin/python bench/service_throughput.py
        [--probes-per-axis 10] [--workers 2] [--skip-lazy] [--preset production|interior]
        [--scene cornell|sponza] [--quality '{"field": value, ...}' --label NAME]

What a user waits for: a real service (`InProcessServer`, as the CLI starts it) with `--workers` local
workers, the Cornell box uploaded through the SDK, a 10³ grid, a production bake followed to the end
(`Bake.wait`), its report read back. Bakes, in order:

  lazy    (skipped by --skip-lazy) a service whose pool starts at the first bake (`warm_workers`
          off, as the service ran before): process start and kernel loading land inside the bake
  cold    a fresh service with warm workers (the default for `probebake serve`), baking at once
  warm    a second bake on that same service: workers, their kernels and the scene already loaded

Then, in this process with the workers idle, on one core: embree closest-hit alone on rays prepared in
advance (`bench/ray_rate.py`'s figure) and the bench rate of the tracer (`trace_probes` on every 8th
probe of the bake, in batches of 64), each by CPU time and by the wall clock (on a shared machine the
wall-clock ratios compare like with like; on a quiet one the two agree). Printed per bake:

  rays/s   every ray of the bake (report `rays_traced`) / the wall time the client waited, and its
           ratio to raw embree (target ≥ 0.6)
  stage    the irradiance stage's wall time against probes × rays per probe / (workers × the
           single-core rate in camera rays/s) (target ≤ 1.2)
  where    the client's wait split into stages, and each batched stage's worker time into batches,
           scene loading, slow first batches (compiling), idle before the first batch, between
           batches and at the end (the report's `time_breakdown`)

With `--preset interior` (the surface cache on a seed) the bakes use that preset; its rays/s ratio is the
figure to read (the tracer's bench rate and the irradiance stage's ideal stay the path tracer's).
`--scene sponza` bakes the real interior of examples/sponza instead (converted there first; its
settings.json, the 1.5 m grid of bench/estimator_cache.py, 3168 probes), raw embree measured on it.
`--quality` overrides fields of the preset (a configuration being weighed for one), `--label` names
its files. Writes bench/results/service_throughput.json and .png (`service_throughput_interior.*` for
interior, `service_throughput_sponza[_interior].*` on Sponza, `_<label>` after a `--label`).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from cornell import cornell_obj_path, cornell_scene  # noqa: E402
from ray_rate import raw_closest_hit_rate  # noqa: E402

from worker.sampling import sample_uniform_sphere  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def load_average() -> float:
    return os.getloadavg()[0]


def bake_once(pb, scene, layout: dict, label: str, volume_dir: Path, preset: str | dict = "production") -> dict:
    """One bake of `preset` through the SDK: the client's wall time, the report, the volume's SH."""
    from client import Volume

    load = load_average()
    t0 = time.perf_counter()
    bake = pb.bake(scene, layout, preset)
    bake.wait(progress=False)
    wall = time.perf_counter() - t0
    report = bake.report()
    path = bake.download_volume(volume_dir / f"{label}.lpv")
    volume = Volume.load(path)
    return {"label": label, "wall_seconds": wall, "load_before": load, "load_after": load_average(),
            "report": report, "positions": np.asarray(volume.positions, np.float64),
            "sh": np.asarray(volume.sh)}


def scene_files(name: str) -> tuple[Path, Path | None]:
    """The scene file the bench uploads, and its settings."""
    if name == "cornell":
        return cornell_obj_path(), None
    folder = Path(__file__).resolve().parents[1] / "examples" / "sponza"
    obj = folder / "model" / "sponza.obj"
    if not obj.exists():
        sys.exit(f"{obj} is missing: run examples/sponza/convert.py on a downloaded copy first")
    return obj, folder / "settings.json"


def bench_scene(name: str):
    if name == "cornell":
        return cornell_scene()
    from reference_scene import sponza_scene

    return sponza_scene()[0]


def bench_layout(name: str, scene, probes_per_axis: int) -> dict:
    """The layout baked: the Cornell box's n³ grid, or Sponza's 1.5 m grid over `scene`'s bounds."""
    if name == "cornell":
        n = probes_per_axis - 1
        return {"grid": {"min": [-0.9, 0.1, -0.9], "max": [0.9, 1.9, 0.9], "resolution": [n, n, n]}}
    lo, hi = (np.asarray(b, np.float64) for b in scene.bounds)
    margin = 0.01 * (hi - lo)
    return {"grid": {"min": (lo + margin).tolist(), "max": (hi - margin).tolist(), "spacing": 1.5}}


def run_service(workers: int, warm_workers: bool, labels: list[str], tmp: Path, layout: dict,
                preset: str | dict = "production", scene_name: str = "cornell") -> list[dict]:
    from client import Client
    from service.config import Settings
    from service.main import InProcessServer

    settings = Settings(data_dir=tmp / f"data-{labels[0]}", workers=workers, warm_workers=warm_workers)
    t0 = time.perf_counter()
    with InProcessServer(settings=settings) as url, Client(url) as pb:
        started = time.perf_counter() - t0
        t1 = time.perf_counter()
        scene = pb.upload_scene(*scene_files(scene_name))
        upload = time.perf_counter() - t1
        bakes = [bake_once(pb, scene, layout, label, tmp, preset) for label in labels]
    bakes[0]["service_start_seconds"], bakes[0]["upload_seconds"] = started, upload
    return bakes


def raw_wall_rate(ctx, positions: np.ndarray, rays: int, repeats: int = 5) -> float:
    """`raw_closest_hit_rate` by the wall clock (median of `repeats`): what embree alone gets of a core
    under the machine's present load, as the bake does."""
    o = np.repeat(positions, rays // len(positions), axis=0) - ctx.tracer.shift
    d = sample_uniform_sphere(np.random.default_rng(0).random((len(o), 2)))
    o32, d32 = np.ascontiguousarray(o, np.float32), np.ascontiguousarray(d, np.float32)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        ctx.tracer._scene.run(o32, d32, output=1)
        times.append(time.perf_counter() - t0)
    return len(o) / float(np.median(times))


def single_core_rates(positions: np.ndarray, batch: int = 64, scene=None) -> dict:
    """Raw embree closest-hit rays/s and the tracer's probes/s on one core (this process): by CPU time
    (what a core gives) and by the wall clock (what it gives under the present load)."""
    from worker.integrator import BakeContext, trace_probes
    from worker.quality import PRESETS

    quality = PRESETS["production"]
    ctx = BakeContext.from_scene(scene if scene is not None else cornell_scene())
    raw = raw_closest_hit_rate(ctx, positions[:batch], batch * quality.rays_per_probe)
    raw_wall = raw_wall_rate(ctx, positions[:batch], batch * quality.rays_per_probe)
    trace_probes(ctx, positions[:2], np.arange(2), quality)  # kernels loaded, allocators warm
    sample = np.arange(0, len(positions), 8)
    t0, c0 = time.perf_counter(), time.process_time()
    for start in range(0, len(sample), batch):
        idx = sample[start:start + batch]
        trace_probes(ctx, positions[idx], idx, quality)
    cpu, wall = time.process_time() - c0, time.perf_counter() - t0
    rpp = quality.rays_per_probe
    return {"raw_closest_hit_rays_per_s": raw, "raw_closest_hit_rays_per_s_wall": raw_wall,
            "probes_per_s": len(sample) / cpu, "probes_per_s_wall": len(sample) / wall,
            "camera_rays_per_s": len(sample) * rpp / cpu, "camera_rays_per_s_wall": len(sample) * rpp / wall,
            "sampled_probes": len(sample), "rays_per_probe": rpp}


def figures(bake: dict, rates: dict, workers: int) -> dict:
    report = bake["report"]
    stages = report["stage_seconds"]
    probes = report["probes"]["total"]
    ideal = probes * rates["rays_per_probe"] / (workers * rates["camera_rays_per_s"])
    ideal_wall = probes * rates["rays_per_probe"] / (workers * rates["camera_rays_per_s_wall"])
    rays_per_s = report["rays_traced"] / bake["wall_seconds"]
    irr = report.get("time_breakdown", {}).get("irradiance", {})
    out = {
        "wall_seconds": bake["wall_seconds"],
        "stage_seconds": stages,
        "outside_stages_seconds": bake["wall_seconds"] - sum(stages.values()),
        "rays_traced": report["rays_traced"],
        "rays_per_s": rays_per_s,
        "ratio_to_raw": rays_per_s / rates["raw_closest_hit_rays_per_s"],
        "ratio_to_raw_wall": rays_per_s / rates["raw_closest_hit_rays_per_s_wall"],
        "irradiance_ideal_seconds": ideal,
        "irradiance_over_ideal": stages["irradiance"] / ideal,
        "irradiance_ideal_seconds_wall": ideal_wall,
        "irradiance_over_ideal_wall": stages["irradiance"] / ideal_wall,
        "worker_cpu_share": irr["task_cpu_seconds"] / irr["task_seconds"] if irr.get("task_seconds") else None,
        # load-independent: the CPU the workers' batches took against the bench's for as many probes,
        # and the share of the stage the workers were running batches
        "tracing_cpu_over_bench": irr["task_cpu_seconds"] / (probes / rates["probes_per_s"]) if irr else None,
        "busy_share": irr["task_seconds"] / (workers * irr["wall_seconds"]) if irr else None,
        "time_breakdown": report.get("time_breakdown", {}),
        "load": [round(bake["load_before"], 2), round(bake["load_after"], 2)],
        **{k: bake[k] for k in ("service_start_seconds", "upload_seconds") if k in bake},
    }
    if out["worker_cpu_share"]:
        # what the wall-clock figures would be with each worker on a core of its own: scaled by the
        # share of a core the workers' batches measured they got in this very bake
        share = out["worker_cpu_share"]
        out["ratio_to_raw_load_corrected"] = rays_per_s / share / rates["raw_closest_hit_rays_per_s"]
        out["irradiance_over_ideal_load_corrected"] = stages["irradiance"] * share / ideal
    return out


def print_bake(label: str, f: dict, workers: int) -> None:
    s = f["stage_seconds"]
    print(f"\n{label}: {f['wall_seconds']:.2f} s waited (load {f['load'][0]:.1f} → {f['load'][1]:.1f})")
    if "service_start_seconds" in f:
        print(f"  service start {f['service_start_seconds']:.2f} s, scene upload {f['upload_seconds']:.2f} s "
              "(before the bake)")
    print(f"  rays/s {f['rays_per_s'] / 1e6:.2f} M  = {f['ratio_to_raw']:.2f} × raw embree (CPU time), "
          f"{f['ratio_to_raw_wall']:.2f} × raw embree by the wall clock   (target ≥ 0.6)")
    print(f"  irradiance {s['irradiance']:.2f} s = {f['irradiance_over_ideal']:.2f} × ideal "
          f"{f['irradiance_ideal_seconds']:.2f} s (CPU), {f['irradiance_over_ideal_wall']:.2f} × ideal "
          f"{f['irradiance_ideal_seconds_wall']:.2f} s (wall)   (target ≤ 1.2)")
    if f["worker_cpu_share"] is not None:
        print(f"  the workers' batches got {f['worker_cpu_share']:.0%} of a core each (the rest went to other work);"
              f" load-independent: their CPU time {f['tracing_cpu_over_bench']:.2f} × the bench's for as many"
              f" probes, busy {f['busy_share']:.1%} of the stage")
        print(f"  scaled by that share (each worker on a core of its own): {f['ratio_to_raw_load_corrected']:.2f} ×"
              f" raw embree, irradiance {f['irradiance_over_ideal_load_corrected']:.2f} × ideal")
    parts = ", ".join(f"{k} {v:.2f}" for k, v in s.items())
    print(f"  stages (s): {parts}; outside the stages (queue, events) {f['outside_stages_seconds']:.2f}")
    breakdown = f["time_breakdown"]
    if "prepare" in breakdown:
        p = breakdown["prepare"]
        print(f"  prepare: classification + mesh {p['task_seconds']:.2f} s, scene load {p['context_seconds']:.2f} s,"
              f" waiting for a worker (start, kernels, dispatch) {p['waiting_seconds']:.2f} s")
    for stage in ("irradiance", "depth"):
        if stage not in breakdown:
            continue
        b = breakdown[stage]
        print(f"  {stage} ({b['batches']} batches), worker-seconds of {workers} × {b['wall_seconds']:.2f}: "
              f"tracing {b['task_seconds']:.2f} (slow first batches {b['first_batches_extra_seconds']:.2f}), "
              f"scene load {b['context_seconds']:.2f}, idle: before first {b['idle_start_seconds']:.2f}, "
              f"between {b['idle_between_seconds']:.2f}, tail {b['idle_tail_seconds']:.2f}")


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = list(results["bakes"])
    workers = results["workers"]
    parts = {"prepare": [], "cache stages (interior)": [], "irradiance tracing": [], "irradiance idle + load": [],
             "depth": [], "assemble": [], "outside stages": []}
    for label in labels:
        f = results["bakes"][label]
        s, b = f["stage_seconds"], f["time_breakdown"].get("irradiance", {})
        tracing = b.get("task_seconds", s["irradiance"] * workers) / workers
        parts["prepare"].append(s["prepare"])
        parts["cache stages (interior)"].append(s.get("cache_seed", 0.0) + s.get("cache", 0.0))
        parts["irradiance tracing"].append(min(tracing, s["irradiance"]))
        parts["irradiance idle + load"].append(max(0.0, s["irradiance"] - tracing))
        parts["depth"].append(s["depth"])
        parts["assemble"].append(s["assemble"])
        parts["outside stages"].append(max(0.0, f["outside_stages_seconds"]))
    fig, ax = plt.subplots(figsize=(8.5, 3.4), constrained_layout=True)
    left = np.zeros(len(labels))
    for name, values in parts.items():
        ax.barh(labels, values, left=left, label=name)
        left += np.array(values)
    last = results["bakes"][labels[-1]]
    for x, ls, text in ((last["irradiance_ideal_seconds"], ":", "ideal irradiance (CPU rate)"),
                        (last["irradiance_ideal_seconds_wall"], "--", "ideal at this load (wall rate)")):
        ax.axvline(x, color="k", ls=ls, lw=1, label=text)
    ax.set_xlabel("seconds the client waited")
    ax.set_title(f"{results['probes']}-probe {results.get('scene', 'cornell')} {results.get('preset', 'production')} bake through the service, {workers} workers"
                 f" (load {results['load']:.1f})", fontsize=9)
    ax.invert_yaxis()
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.savefig(path, dpi=80)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--probes-per-axis", type=int, default=10)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--skip-lazy", action="store_true", help="leave out the bake on a lazily started pool")
    parser.add_argument("--preset", default="production", choices=["production", "interior"])
    parser.add_argument("--scene", default="cornell", choices=["cornell", "sponza"])
    parser.add_argument("--quality", type=json.loads, default=None, help="fields overriding the preset's")
    parser.add_argument("--label", default=None, help="names the files of a --quality run")
    args = parser.parse_args()
    if args.quality and not args.label:
        parser.error("--quality: name the run with --label")
    scene = bench_scene(args.scene)  # loaded once: the layout's bounds and the single-core rates
    layout = bench_layout(args.scene, scene, args.probes_per_axis)
    quality = {"preset": args.preset, **args.quality} if args.quality else args.preset

    bakes = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if not args.skip_lazy:
            bakes += run_service(args.workers, False, ["lazy"], tmp, layout, quality, args.scene)
        bakes += run_service(args.workers, True, ["cold", "warm"], tmp, layout, quality, args.scene)
    rates = single_core_rates(bakes[-1]["positions"], scene=scene)
    same = all(np.array_equal(b["sh"], bakes[0]["sh"]) for b in bakes)

    probes = len(bakes[-1]["positions"])
    print(f"{args.scene}, {probes} probes, {args.preset} (path tracer bench rate at "
          f"{rates['rays_per_probe']} rays), {args.workers} workers")
    print(f"raw embree closest-hit, one core : {rates['raw_closest_hit_rays_per_s'] / 1e6:.2f} M rays/s CPU "
          f"({rates['raw_closest_hit_rays_per_s_wall'] / 1e6:.2f} wall)")
    print(f"tracer bench rate, one core      : {rates['probes_per_s']:.1f} probes/s CPU "
          f"({rates['probes_per_s_wall']:.1f} wall), {rates['camera_rays_per_s'] / 1e6:.2f} M camera rays/s")
    print(f"load average {load_average():.1f} on {os.cpu_count()} cores")
    results = {"scene": args.scene, "probes": probes, "workers": args.workers, "preset": args.preset,
               "quality_overrides": args.quality, "load": load_average(),
               "cores": os.cpu_count(), "single_core": rates,
               "same_sh_in_every_bake": bool(same), "bakes": {}}
    for bake in bakes:
        f = figures(bake, rates, args.workers)
        results["bakes"][bake["label"]] = f
        print_bake(bake["label"], f, args.workers)
    print(f"\nevery bake's SH bit-identical: {same}")

    RESULTS.mkdir(exist_ok=True)
    name = "service_throughput" + ("" if args.scene == "cornell" else f"_{args.scene}") \
        + ("" if args.preset == "production" else f"_{args.preset}") + (f"_{args.label}" if args.label else "")
    (RESULTS / f"{name}.json").write_text(json.dumps(results, indent=2) + "\n")
    plot(results, RESULTS / f"{name}.png")
    print(f"wrote {RESULTS / name}.json and .png")


if __name__ == "__main__":
    main()
