"""The speed/accuracy curve the quality presets are read from (DESIGN §5).

For a range of ray counts (and each preset), bakes the Cornell-box probe set and prints, per point:
rays per probe, error against the cached Mitsuba reference (`bench/reference_mitsuba.py`: rms_probe,
the headline figure, and rms_rel_lit), the integrator's own error estimate, and CPU milliseconds per
probe (one core). Writes bench/out/accuracy.png (error vs time, log-log, presets marked).

Usage: .venv/bin/python bench/accuracy.py [--probes 16] [--passes 768]
(renders the reference first if it is not cached; that takes a minute or two with llvm_ad_rgb)
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from cornell import cornell_scene  # noqa: E402
from reference_mitsuba import OUT, errors, load_or_render  # noqa: E402

from worker.integrator import BakeContext, trace_probes  # noqa: E402
from worker.quality import PRESETS  # noqa: E402

RAYS = [256, 512, 1024, 2048, 4096, 8192, 16384, 32768]


def measure(ctx, positions, quality):
    trace_probes(ctx, positions[:1], np.arange(1), quality)  # compiled kernels and caches warm
    t0 = time.process_time()
    sh, est = trace_probes(ctx, positions, np.arange(len(positions)), quality)
    ms = (time.process_time() - t0) / len(positions) * 1e3
    return sh, float(np.sqrt((est**2).mean())), ms


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--probes", type=int, default=16)
    parser.add_argument("--passes", type=int, default=768)
    args = parser.parse_args()
    positions, ref, _ = load_or_render(args.probes, args.passes, fresh=False)
    ctx = BakeContext.from_scene(cornell_scene())

    curve = []
    print(
        f"{'point':14s} {'rays':>6s} {'rms_probe':>10s} {'rms_rel_lit':>12s} {'estimated':>10s} {'ms/probe':>9s}"
    )
    for rays in RAYS:
        quality = replace(PRESETS["production"], rays_per_probe=rays, rounds=16 if rays >= 512 else 8)
        sh, est, ms = measure(ctx, positions, quality)
        rms_probe, rms_lit, _ = errors(sh, ref)
        curve.append((rays, rms_probe, rms_lit, est, ms))
        print(
            f"{'full GI':14s} {rays:6d} {rms_probe:10.4f} {rms_lit:12.4f} {est:10.4f} {ms:9.2f}", flush=True
        )
    presets = []
    for name, quality in PRESETS.items():
        sh, est, ms = measure(ctx, positions, quality)
        rms_probe, rms_lit, _ = errors(sh, ref)
        presets.append((name, quality.rays_per_probe, rms_probe, ms))
        print(
            f"{name:14s} {quality.rays_per_probe:6d} {rms_probe:10.4f} {rms_lit:12.4f} {est:10.4f} {ms:9.2f}"
        )

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    c = np.array(curve)
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.loglog(c[:, 4], c[:, 1], "o-", label="measured (rms_probe vs Mitsuba)")
    ax.loglog(c[:, 4], c[:, 3], "x--", label="integrator's own estimate")
    for rays, x, y in zip(c[:, 0], c[:, 4], c[:, 1], strict=True):
        ax.annotate(f"{int(rays)}", (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7)
    for name, _, err, ms in presets:
        ax.scatter([ms], [err], marker="s", zorder=3)
        ax.annotate(name, (ms, err), textcoords="offset points", xytext=(4, -10), fontsize=8)
    ax.axhline(0.01, color="grey", lw=0.5)
    ax.set_xlabel("CPU ms per probe (one core)")
    ax.set_ylabel("RMS relative irradiance error")
    ax.set_title("Cornell box: speed vs accuracy")
    ax.legend(fontsize=7)
    OUT.mkdir(exist_ok=True)
    fig.tight_layout()
    fig.savefig(OUT / "accuracy.png", dpi=120)
    print(f"plot: {OUT / 'accuracy.png'}")


if __name__ == "__main__":
    main()
