"""Cost of probe classification and depth maps on the bundled Cornell box, against raw embree.

Prints rays per second of classification (`worker.classify`) and of depth maps (`worker.depth`), each as
a ratio of embreex's own closest-hit rate for the same scene and the same number of rays from the same
probes, measured in this run; and the depth stage's time against a preview-quality irradiance stage on
the same probes. Writes bench/out/prepare_depth.png.

    .venv/bin/python bench/prepare_depth.py [--cells 9]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh

from lightprobes.layout import grid
from worker.classify import classify_probes
from worker.depth import depth_maps
from worker.integrator import BakeContext
from worker.loaders import load_scene_file
from worker.quality import Quality
from worker.tasks import irradiance_batch, prepare_probes

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "bench" / "out"


def best_of(fn, repeats=3):
    """Shortest wall time of `repeats` calls (seconds) and the last result."""
    best, result = np.inf, None
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - t0)
    return best, result


def raw_embree_rate(scene, origins: np.ndarray, count: int) -> float:
    """Closest-hit rays per second of a bare embreex scene: `count` uniform random rays from `origins`."""
    tri = (scene.vertices[scene.faces]).astype(np.float32)
    emb = rtcore_scene.EmbreeScene()
    TriangleMesh(emb, tri)
    rng = np.random.default_rng(0)
    d = rng.normal(size=(count, 3))
    d = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)
    o = np.ascontiguousarray(origins[rng.integers(0, len(origins), count)], dtype=np.float32)
    seconds, _ = best_of(lambda: emb.run(o, d, output=1))
    return count / seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cells", type=int, default=9, help="grid cells per axis ((cells+1)^3 probes)")
    args = parser.parse_args()

    scene = load_scene_file(ROOT / "examples" / "cornell-box" / "CornellBox-Original.obj")
    ctx = BakeContext.from_scene(scene)
    lo, hi = scene.bounds
    layout = grid(lo, hi, resolution=(args.cells,) * 3)
    n = layout.probe_count
    quality = Quality.from_request("preview")

    tracer = ctx.tracer
    start = tracer.rays_traced
    t_classify, classified = best_of(lambda: classify_probes(tracer, layout.positions))
    classify_rays = classified.rays_traced
    t_prepare, setup = best_of(lambda: prepare_probes(ctx, layout, quality))

    start = tracer.rays_traced
    indices = np.arange(n)
    t_depth, _ = best_of(
        lambda: depth_maps(tracer, setup.positions, indices, setup.depth_max, quality.depth_resolution, 0)
    )
    depth_rays = (tracer.rays_traced - start) // 3

    raw = raw_embree_rate(scene, setup.positions, depth_rays)
    subset = indices[: min(n, 200)]
    t_irr, irr = best_of(lambda: irradiance_batch(ctx, setup.positions[subset], subset, quality), repeats=1)
    t_irr_all = t_irr * n / len(subset)

    rows = [
        ("raw embreex closest hit", raw, 1.0),
        ("classification", classify_rays / t_classify, classify_rays / t_classify / raw),
        ("depth maps", depth_rays / t_depth, depth_rays / t_depth / raw),
    ]
    print(f"Cornell box, {n} probes ({args.cells}^3 cells), {scene.triangle_count} triangles, one process")
    print(f"{'':28s} {'Mrays/s':>9s} {'x raw':>7s}")
    for name, rate, ratio in rows:
        print(f"{name:28s} {rate / 1e6:9.2f} {ratio:7.2f}")
    print(f"classification: {classify_rays // n} rays/probe, {n / t_classify:,.0f} probes/s; "
          f"counts {classified.counts}")  # fmt: skip
    print(
        f"prepare (classify + mesh + lookup + depth_max): {t_prepare * 1e3:.1f} ms, {n / t_prepare:,.0f} probes/s"
    )
    print(f"depth maps: {depth_rays // n} rays/probe, {n / t_depth:,.0f} probes/s, {t_depth * 1e3:.1f} ms")
    print(f"preview irradiance ({quality.rays_per_probe} rays, {quality.max_bounces} bounce): "
          f"{len(subset) / t_irr:,.0f} probes/s; depth is {t_depth / t_irr_all:.2f}x its time, "
          f"prepare {t_prepare / t_irr_all:.2f}x")  # fmt: skip
    del irr

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    OUT.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(6, 3))
    ax.barh([r[0] for r in rows], [r[1] / 1e6 for r in rows], color=["grey", "tab:blue", "tab:orange"])
    ax.set_xlabel("million rays per second (one core)")
    ax.set_title(f"Cornell box, {n} probes")
    fig.tight_layout()
    fig.savefig(OUT / "prepare_depth.png", dpi=120)
    print(f"wrote {OUT / 'prepare_depth.png'}")


if __name__ == "__main__":
    main()
