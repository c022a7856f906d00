"""Where a bake's CPU goes: inside embree, and everything else, per stage and preset.

    OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1 .venv/bin/python bench/embree_share.py [--scene sponza|cornell]
        [--presets production,interior]

The whole-bake rays/s ratio to raw embree (bench/service_throughput.py) mixes two things: how fast
embree traces the bake's own rays, and how much CPU the bake spends outside embree per ray. This bench
separates them. It bakes the layout of bench/service_throughput.py in this process, one core (the
serial `worker.api.bake`: the same task functions as the service's workers), and reads the tracer's
own clock of its embree calls (`Tracer.embree_seconds`). Printed per preset and stage:

  rays          every ray the stage cast (the tracer's count, as the bake report counts them)
  in embree     rays / the CPU seconds inside embree's calls: embree's rate on this mix of rays
  share         the stage's CPU inside embree
  outside / ray the stage's CPU outside embree, per ray (ns)

and per preset the rays per CPU second of the whole bake against raw embree (rays prepared in advance
from the first 64 probes, `bench/ray_rate.py`), measured in the same process. Writes
bench/results/embree_share_<scene>.json and .png.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from ray_rate import raw_closest_hit_rate  # noqa: E402
from service_throughput import bench_layout, bench_scene  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def profile_bake(scene, layout, preset: str) -> dict:
    """Bake once on this core; CPU, rays and embree seconds per stage, and raw embree on the scene."""
    import worker.integrator as integrator
    from worker.api import bake
    from worker.quality import Quality

    made = []
    original = integrator.BakeContext.from_scene

    def keep(scene, *args, **kwargs):
        made.append(original(scene, *args, **kwargs))
        return made[-1]

    stages: dict[str, dict] = {}
    current: list = [None, 0.0, 0, 0.0]  # stage, CPU, rays and embree seconds at its start

    def tracer_now():
        if not made:  # `prepare` starts before the context exists
            return 0, 0.0
        tracer = made[-1].tracer
        return tracer.rays_traced, sum(tracer.embree_seconds.values())

    def on_progress(stage, done, total):
        if stage == current[0]:
            return
        now = time.process_time()
        rays, embree = tracer_now()
        if current[0] is not None:
            row = stages.setdefault(current[0], {"cpu_s": 0.0, "rays": 0, "embree_s": 0.0})
            row["cpu_s"] += now - current[1]
            row["rays"] += rays - current[2]
            row["embree_s"] += embree - current[3]
        current[:] = [stage, now, rays, embree]

    integrator.BakeContext.from_scene = keep
    try:
        t0 = time.process_time()
        bake(scene, layout, Quality.from_request(preset), on_progress=on_progress)
        on_progress("end", 0, 0)
        cpu = time.process_time() - t0
    finally:
        integrator.BakeContext.from_scene = original
    rays, embree = tracer_now()
    raw = raw_closest_hit_rate(made[-1], np.asarray(layout.positions[:64], np.float64), 64 * 4096)
    return {"preset": preset, "cpu_s": cpu, "rays": int(rays), "embree_s": embree, "raw_rays_per_s": raw,
            "stages": stages}


def print_profile(p: dict, base: dict | None) -> None:
    rate = p["rays"] / p["cpu_s"]
    line = (f"{p['preset']}: {p['cpu_s']:.1f} s CPU, {p['rays'] / 1e6:.1f} M rays, {rate / 1e6:.2f} M rays per CPU s"
            f" = {rate / p['raw_rays_per_s']:.2f} × raw embree ({p['raw_rays_per_s'] / 1e6:.2f} M/s); "
            f"{p['embree_s'] / p['cpu_s']:.0%} in embree at {p['rays'] / p['embree_s'] / 1e6:.2f} M/s, "
            f"{(p['cpu_s'] - p['embree_s']) / p['rays'] * 1e9:.0f} ns a ray outside it")
    if base is not None:
        line += (f"  [against {base['preset']}: time {p['cpu_s'] / base['cpu_s']:.2f}×, rays per CPU s "
                 f"{rate / (base['rays'] / base['cpu_s']):.2f}×]")
    print(line)
    for name, s in p["stages"].items():
        if s["rays"] == 0:
            continue
        print(f"  {name:>10s}: {s['cpu_s']:6.1f} s, {s['rays'] / 1e6:6.1f} M rays, in embree "
              f"{s['rays'] / max(s['embree_s'], 1e-9) / 1e6:5.2f} M/s, share {s['embree_s'] / max(s['cpu_s'], 1e-9):4.0%}, "
              f"outside {(s['cpu_s'] - s['embree_s']) / s['rays'] * 1e9:4.0f} ns a ray")


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4), constrained_layout=True)
    labels, embree, other = [], [], []
    for p in result["profiles"]:
        for name, s in p["stages"].items():
            if s["rays"]:
                labels.append(f"{p['preset']}\n{name}")
                embree.append(s["embree_s"])
                other.append(s["cpu_s"] - s["embree_s"])
    x = np.arange(len(labels))
    ax.bar(x, embree, label="inside embree")
    ax.bar(x, other, bottom=embree, label="outside embree")
    ax.set_xticks(x, labels, fontsize=7)
    ax.set_ylabel("CPU seconds (one core)")
    ax.set_title(f"{result['scene']}: where each stage's CPU goes")
    ax.legend()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main() -> None:
    from lightprobes.layout import layout_from_spec

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="sponza", choices=["cornell", "sponza"])
    parser.add_argument("--presets", default="production,interior")
    args = parser.parse_args()
    scene = bench_scene(args.scene)
    layout = layout_from_spec(bench_layout(args.scene, scene, 10))
    print(f"{args.scene}, {layout.probe_count} probes, one core")
    profiles = []
    for preset in args.presets.split(","):
        profiles.append(profile_bake(scene, layout, preset))
        print_profile(profiles[-1], profiles[0] if len(profiles) > 1 else None)
    result = {"scene": args.scene, "probes": layout.probe_count, "profiles": profiles}
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / f"embree_share_{args.scene}.json").write_text(json.dumps(result, indent=1) + "\n")
    plot(result, RESULTS / f"embree_share_{args.scene}.png")
    print(f"wrote {RESULTS / f'embree_share_{args.scene}.json'} and .png")


if __name__ == "__main__":
    main()
