"""Rays per second of the whole bake against embree's own closest-hit rate, and Cornell-box probes/s.

Figures printed, all from this process's CPU time (one core: embree's ray streams run on the caller):

  raw closest-hit rate   embreex `run` on float32 arrays prepared in advance, rays shaped like the
                         bake's (from probes, spherical directions), same scene, same process
  bake rate              every ray the bake casts (camera, continuation and shadow rays) / bake wall time
  ratio                  bake rate / raw rate (target ≥ 0.5)
  breakdown              wall time inside embree (closest hit, occlusion) vs the rest (sampling, shading,
                         SH projection in numpy), from the tracer's own counters
  probes/s               production preset (4096 rays) on a Cornell-box probe set; the 1000-probe figure
                         is measured on 1000 probes by default (extrapolated when `--probes` is smaller, as the output says)

Usage: OMP_NUM_THREADS=1 .venv/bin/python bench/ray_rate.py [--probes 1000] [--batch 64]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from cornell import cornell_probes, cornell_scene  # noqa: E402

from worker.integrator import BakeContext, trace_probes  # noqa: E402
from worker.quality import PRESETS  # noqa: E402
from worker.sampling import sample_uniform_sphere  # noqa: E402
from worker.scene import Scene  # noqa: E402


def raw_closest_hit_rate(ctx: BakeContext, positions: np.ndarray, rays: int, repeats: int = 5) -> float:
    """Rays/s of embree alone on rays prepared in float32 beforehand (best of `repeats`)."""
    rng = np.random.default_rng(0)
    tracer = ctx.tracer
    o = np.repeat(positions, rays // len(positions), axis=0) - tracer.shift
    d = sample_uniform_sphere(rng.random((len(o), 2)))
    o32, d32 = np.ascontiguousarray(o, np.float32), np.ascontiguousarray(d, np.float32)
    best = np.inf
    for _ in range(repeats):
        t0 = time.process_time()
        tracer._scene.run(o32, d32, output=1)
        best = min(best, time.process_time() - t0)
    return len(o) / best


def dense_cornell(subdivisions: int = 6) -> tuple[Scene, np.ndarray, float]:
    """The Cornell box with a finely tessellated sphere on the floor (81 920 triangles at 6)."""
    import trimesh

    scene = cornell_scene()
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=0.3)
    centre = np.array([0.45, 1.0, 0.45])
    offset = len(scene.vertices)
    scene.vertices = np.concatenate([scene.vertices, sphere.vertices + centre])
    scene.faces = np.concatenate([scene.faces, sphere.faces + offset]).astype(np.int32)
    scene.face_material = np.concatenate([scene.face_material, np.full(len(sphere.faces), 0)]).astype(
        np.int32
    )
    return scene, centre, 0.3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--probes", type=int, default=1000)
    parser.add_argument("--batch", type=int, default=64)
    args = parser.parse_args()
    positions = cornell_probes(args.probes)
    measure("Cornell box", BakeContext.from_scene(cornell_scene()), positions, args)
    scene, centre, radius = dense_cornell()
    outside = positions[np.linalg.norm(positions - centre, axis=1) > radius + 0.02]
    measure("Cornell box + tessellated sphere", BakeContext.from_scene(scene), outside, args)


def measure(label: str, ctx: BakeContext, positions: np.ndarray, args) -> None:
    quality = PRESETS["production"]
    raw = raw_closest_hit_rate(ctx, positions[: args.batch], args.batch * quality.rays_per_probe)
    trace_probes(ctx, positions[:2], np.arange(2), quality)  # warm caches, allocators

    tracer = ctx.tracer
    rays0, emb0 = tracer.rays_traced, dict(tracer.embree_seconds)
    t0, c0 = time.perf_counter(), time.process_time()
    count = len(positions)
    for start in range(0, count, args.batch):
        stop = min(count, start + args.batch)
        trace_probes(ctx, positions[start:stop], np.arange(start, stop), quality)
    # Rates use this process's CPU time: the machine may be shared, and the bake is one thread.
    wall, cpu = time.process_time() - c0, time.perf_counter() - t0
    rays = tracer.rays_traced - rays0
    inside = {k: tracer.embree_seconds[k] - emb0[k] for k in emb0}
    bake_rate = rays / wall

    print(f"\nscene: {label}, {len(tracer.faces)} triangles; production ({quality.rays_per_probe} rays)")
    print(f"raw embree closest-hit rate : {raw / 1e6:7.2f} M rays/s")
    print(f"bake rate (all rays)        : {bake_rate / 1e6:7.2f} M rays/s  ({rays / count:.0f} rays/probe)")
    print(f"ratio bake / raw            : {bake_rate / raw:7.2f}   (target ≥ 0.5)")
    rest = wall - sum(inside.values())
    print("where the bake's time goes  :")
    for name, seconds in [
        ("embree closest hit", inside["intersect"]),
        ("embree occlusion", inside["occluded"]),
        ("everything else (below)", rest),
    ]:
        print(f"  {name:30s} {seconds:7.2f} s  {100 * seconds / wall:5.1f} %")
    print(f"  embree-only rate during the bake: {rays / sum(inside.values()) / 1e6:.2f} M rays/s")
    print("  everything else, by function (one batch under cProfile, own time):")
    for name, share in _profile_rest(ctx, positions[: args.batch], quality):
        print(f"    {name:44s} {100 * share:5.1f} % of the batch")
    probes_per_s = count / wall
    print(f"probes/s (production, one core, CPU time; wall was {cpu:.1f} s): {probes_per_s:.1f}")
    how = "measured" if count >= 1000 else f"extrapolated from {count} probes"
    print(f"1000-probe bake (irradiance) : {1000 / probes_per_s:.1f} s CPU on one core ({how})")


def _profile_rest(ctx, positions, quality, top: int = 8):
    """(function, share of the batch's time) for the largest non-embree costs."""
    import cProfile
    import pstats

    profiler = cProfile.Profile(time.process_time)
    profiler.runcall(trace_probes, ctx, positions, np.arange(len(positions)), quality)
    stats = pstats.Stats(profiler).stats
    total = sum(v[2] for v in stats.values())
    rows = []
    for (filename, _line, func), (_cc, _nc, tottime, _ct, _callers) in stats.items():
        if (
            func in ("intersect_prepared", "occluded_prepared", "intersect", "occluded")
            or "rtcore" in filename
        ):
            continue  # embree itself (its Cython calls are timed inside these), reported above
        short = f"{Path(filename).stem}.{func}" if filename.startswith("/") else func
        rows.append((short, tottime / total))
    return sorted(rows, key=lambda r: -r[1])[:top]


if __name__ == "__main__":
    main()
