"""The surface-cache estimator (`quality.estimator = "cache"`, worker.cache) measured as a bake pays it:
one cache built from every valid probe of a realistic layout, the benchmark probes among them, scored
against an independent reference per region, with the cost counted per probe of the bake.

Per scene and configuration, for each seed: prepare a layout (a grid over the scene's bounds less 1% a
side, plus the reference probes as points, as a user would bake it), build the cache from all valid
probes (`worker.cache.build_cache`, what the graph's cache stage and reduction do), trace the reference
probes with it, and score them (`sponza_presets.summarise`: per-region RMS, worst probe, signed bias,
honesty = mean true²/estimated²). Rays per probe are counted as the bake pays them: the cache's rays
divided by the layout's valid probes, plus the probe's own rays; CPU seconds the same way.

Scenes and references:
  sponza   examples/sponza (settings.json: sun and sky baked "all"), 1.5 m grid (3168 probes), the
           Mitsuba reference of bench/reference_scene.py at its 25 probes (bench/results/sponza_reference.npz)
  cornell  the Cornell box (its area light cached), a 10×10×10 grid, the Mitsuba reference at 16 probes
           (bench/results/cornell_reference.npz, `reference_scene.py cornell --passes 2048`)
  mcguire  the Cornell box OBJ through the loader users get, a 10×10×10 grid, the Mitsuba reference at 16
           probes 2 cm off its surfaces (bench/results/mcguire_reference.npz, made by bench/curves.py)
  atrium   examples/atrium (sun disc, gradient sky, ranged point lights: outside what the Mitsuba
           reference reproduces), 1.5 spacing, 16 probes against the path tracer at 8 × 32768 rays
           (unbiased, kept in bench/out)
Configurations: `path-*` are the path tracer at the same probes (for the scenes without a presets
table), `cache-*` the estimator; names list rays per probe, points per probe and the cell fraction;
`-srr1` marks the seed's paths on roulette from their first bounce (worker.cache.SEED_MIN_BOUNCES_RR;
the rows without it are run as they were measured, from the fifth) and `-tX` a target_error of X%.
--path-truth S also scores each row's bias against our own path tracer at 65536 rays per probe over S
seeds (unbiased, kept in bench/out): the cache's own bias, apart from how Mitsuba and we differ.

Usage: nice -n 10 .venv/bin/python bench/estimator_cache.py --scene sponza [--seeds 8] [--configs a,b] [--path-truth 16]
       .venv/bin/python bench/estimator_cache.py --scene sponza --evaluate-only
Writes bench/results/<scene>_cache_bake.json (sponza: and redraws sponza_cache_bake.png).
The prototype measured before this stage existed (cache per run of 25 probes) is at commit 2ab4083.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from reference_scene import (  # noqa: E402
    OUT,
    RESULTS,
    ROOT,
    SCENES,
    irradiance_lum,
    load_reference,
    reference_self_error,
)
from sponza_presets import summarise  # noqa: E402

import worker.cache  # noqa: E402
from lightprobes.layout import combine, grid, points  # noqa: E402
from lightprobes.volume import FLAG_VALID  # noqa: E402
from worker.cache import build_cache  # noqa: E402
from worker.integrator import BakeContext, trace_probes  # noqa: E402
from worker.quality import PRESETS, Quality  # noqa: E402

PRODUCTION = PRESETS["production"]
#: round 3's `interior`, spelled out
INTERIOR_R3 = Quality(rays_per_probe=10240, rounds=20, max_bounces=64, estimator="cache", cache_points_per_probe=2560,
                      cache_cell=1 / 3, cache_seed_points_per_probe=1536, guiding=True)


def configs() -> dict[str, Quality]:
    # spelled out, so a name keeps meaning what it measured when defaults or presets move
    cache = Quality(rays_per_probe=4096, rounds=16, max_bounces=64, estimator="cache", cache_points_per_probe=256,
                    cache_cell=1 / 3, cache_seed_points_per_probe=0)
    # the cache's paths ending on a seed cache at their second vertex: seedS-pP-rR-roundsN
    seeded = replace(cache, cache_seed_points_per_probe=512, cache_points_per_probe=4096, rays_per_probe=12288)
    return {
        "path-production": PRODUCTION,
        "cache-1024-p256-c1/3": replace(cache, rays_per_probe=1024, rounds=8),
        "cache-4096-p256-c1/3": cache,
        "cache-4096-p1024-c1/3": replace(cache, cache_points_per_probe=1024),
        "cache-4096-p1024-c1/6": replace(cache, cache_points_per_probe=1024, cache_cell=1 / 6),
        "cache-8192-p1024-c1/3": replace(cache, rays_per_probe=8192, rounds=32, cache_points_per_probe=1024),
        "cache-8192-p1024-c1/2": replace(cache, rays_per_probe=8192, rounds=32, cache_points_per_probe=1024,
                                         cache_cell=1 / 2),
        "cache-16384-p1024-c1/3": replace(cache, rays_per_probe=16384, rounds=32, cache_points_per_probe=1024),
        "seed256-p1024-r4096-16": replace(seeded, cache_seed_points_per_probe=256, cache_points_per_probe=1024,
                                          rays_per_probe=4096),
        "seed512-p4096-r12288-16": seeded,
        "seed512-p4096-r14336-16": replace(seeded, rays_per_probe=14336),
        "seed512-p4096-r12288-16-c1/6": replace(seeded, cache_cell=1 / 6),
        # rebalanced by the measured split of the aisles' and galleries' variance (seed, cache, rounds)
        "seed1024-p6144-r6144-16": replace(seeded, cache_seed_points_per_probe=1024, cache_points_per_probe=6144,
                                           rays_per_probe=6144),
        "seed1024-p4096-r8192-16": replace(seeded, cache_seed_points_per_probe=1024, rays_per_probe=8192),
        # camera rays guided by the probe's first rounds (worker.guide)
        "seed1024-p4096-r8192-16-guided": replace(seeded, cache_seed_points_per_probe=1024, rays_per_probe=8192,
                                                  guiding=True),
        "seed1536-p2560-r8192-16-guided": replace(seeded, cache_seed_points_per_probe=1536, cache_points_per_probe=2560,
                                                  rays_per_probe=8192, guiding=True),
        "seed1024-p4096-r10240-20-guided": replace(seeded, cache_seed_points_per_probe=1024, rays_per_probe=10240,
                                                   rounds=20, guiding=True),
        "seed1536-p2560-r10240-20-guided": replace(seeded, cache_seed_points_per_probe=1536,
                                                   cache_points_per_probe=2560, rays_per_probe=10240, rounds=20,
                                                   guiding=True),
        "path-production-guided": replace(PRODUCTION, guiding=True),
        # at about production's cost on Sponza through the service (issue 11's "at production cost")
        "seed1024-p2048-r7168-16-guided": replace(seeded, cache_seed_points_per_probe=1024, cache_points_per_probe=2048,
                                                  rays_per_probe=7168, guiding=True),
        "seed768-p1536-r6144-16-guided": replace(seeded, cache_seed_points_per_probe=768, cache_points_per_probe=1536,
                                                 rays_per_probe=6144, guiding=True),
        # round 5: the seed's paths on roulette from their first bounce ("-srr1", see seed_rr), and camera
        # rounds that stop once a probe's own estimate is under the target ("-tX": target_error X%)
        "seed1536-p2560-r10240-20-guided-srr1": INTERIOR_R3,
        "seed1536-p2560-r10240-20-guided-srr1-t0.5": replace(INTERIOR_R3, target_error=0.005),
        "seed1536-p2560-r10240-20-guided-srr1-t0.7": replace(INTERIOR_R3, target_error=0.007),
    }


def seed_rr(name: str) -> int:
    """`worker.cache.SEED_MIN_BOUNCES_RR` a configuration was measured with: rows before round 5 played
    roulette in the seed's paths from the camera paths' fifth bounce, as every path did."""
    return 1 if "-srr1" in name else 5


def atrium_scene():
    from worker.loaders import load_scene_file

    folder = ROOT / "examples" / "atrium"
    return load_scene_file(folder / "atrium.glb", json.loads((folder / "settings.json").read_text()))


def atrium_probes(ctx, count: int = 16, seed: int = 5) -> np.ndarray:
    """Probes in the atrium's free air (valid and not moved by classification), in a fixed order."""
    from worker.classify import classify_probes

    rng = np.random.default_rng(seed)
    candidates = rng.uniform([-9.5, 0.5, -9.5], [9.5, 7.5, 9.5], (8 * count, 3))
    c = classify_probes(ctx.tracer, candidates, spacing=np.full(len(candidates), 1.5))
    keep = ((c.flags & FLAG_VALID) != 0) & (c.flags == FLAG_VALID) & np.all(c.positions == candidates, axis=1)
    return candidates[keep][:count]


def atrium_reference(ctx, positions: np.ndarray, groups: int = 8, rays: int = 32768):
    """(sh, groups) of the path tracer: `groups` independent seeds of `rays` each, kept in bench/out."""
    path = OUT / "atrium_path_reference.npz"
    if path.exists():
        data = np.load(path)
        if np.array_equal(data["positions"], positions):
            return data["sh"], data["groups"]
    runs = np.array([
        trace_probes(ctx, positions, np.arange(len(positions)),
                     replace(PRODUCTION, rays_per_probe=rays, rounds=32, seed=10_000 + g))[0]
        for g in range(groups)
    ])  # fmt: skip
    OUT.mkdir(exist_ok=True)
    np.savez(path, positions=positions, sh=runs.mean(0), groups=runs)
    return runs.mean(0), runs


def benchmark(name: str):
    """(scene, layout, reference probes (P, 3), their layout indices, regions, ref sh, ref self-error,
    reference description)."""
    if name == "atrium":
        scene = atrium_scene()
        ctx = BakeContext.from_scene(scene)
        positions = atrium_probes(ctx)
        ref, groups = atrium_reference(ctx, positions)
        regions, spacing, described = ["atrium"] * len(positions), 1.5, "path tracer, 8 x 32768 rays"
    else:
        if name == "mcguire":  # the same OBJ through the loader users get (bench/curves.py), probes 2 cm off surfaces
            from worker.loaders import load_scene_file

            scene = load_scene_file(ROOT / "examples" / "cornell-box" / "CornellBox-Original.obj")
        else:
            scene, _, _ = SCENES[name]()
        ctx = BakeContext.from_scene(scene)
        positions, regions, ref, groups, passes = load_reference(name)
        spacing, described = (1.5 if name == "sponza" else None), f"Mitsuba, {passes} passes"
    lo, hi = (np.asarray(b, np.float64) for b in scene.bounds)
    margin = 0.01 * (hi - lo)
    if spacing is None:
        base = grid(lo + margin, hi - margin, resolution=(10, 10, 10))
    else:
        base = grid(lo + margin, hi - margin, spacing=spacing)
    layout = combine(base, points(positions))
    indices = base.probe_count + np.arange(len(positions))
    return ctx, layout, positions, indices, list(regions), ref, reference_self_error(groups), described


def path_truth(ctx, scene: str, positions: np.ndarray, seeds: int) -> np.ndarray:
    """The path tracer at 65536 rays per probe, `seeds` independent runs (S, P, 9, 3), kept in bench/out:
    unbiased, so the cache's own bias is its mean against these (the Mitsuba reference differs from our
    path tracer by up to 0.3% per region on Sponza, within their joint noise)."""
    path = OUT / f"{scene}_path_65536.npy"
    runs = list(np.load(path)) if path.exists() else []
    quality = replace(PRODUCTION, rays_per_probe=65536, rounds=64)
    for s in range(len(runs), seeds):
        runs.append(trace_probes(ctx, positions, np.arange(len(positions)), replace(quality, seed=1000 + s))[0])
        np.save(path, np.array(runs))
        print(f"  path truth seed {s}", flush=True)
    return np.array(runs)


def bias_against(sh: np.ndarray, truth: np.ndarray, regions: list[str]) -> dict:
    """Per region: the mean over probes of mean-irradiance ratio − 1 against `truth` (S', P, 9, 3), and
    its standard error from both sides' spread over seeds."""
    m, t = irradiance_lum(sh).mean(-1), irradiance_lum(truth).mean(-1)  # (S, P)
    out = {}
    for r in dict.fromkeys(regions):
        sel = np.array([x == r for x in regions])
        scale = t[:, sel].mean(0)
        se2 = (m[:, sel] / scale).var(0, ddof=1) / len(m) + (t[:, sel] / scale).var(0, ddof=1) / len(t)
        out[r] = {"bias": float((m[:, sel].mean(0) / scale - 1).mean()), "sigma": float(np.sqrt(se2.sum()) / sel.sum())}
    return out


def run(ctx, setup, positions, indices, quality: Quality, seeds: int) -> dict:
    valid = (setup.flags & FLAG_VALID) != 0
    n_valid = int(valid.sum())
    shs, ests, rays, cpu, summaries = [], [], 0.0, 0.0, []
    for seed in range(seeds):
        q = replace(quality, seed=seed)
        cache = None
        t0 = time.process_time()
        if q.estimator == "cache":
            cache = build_cache(ctx, setup.positions, valid, q, batch_probes=256)
            rays += cache.total_rays / n_valid  # the seed's too
            cpu += (time.process_time() - t0) / n_valid
            summaries.append(cache.summary())
        r0, t0 = ctx.tracer.rays_traced, time.process_time()
        sh, est = trace_probes(ctx, positions, indices, q, cache)
        rays += (ctx.tracer.rays_traced - r0) / len(positions)
        cpu += (time.process_time() - t0) / len(positions)
        shs.append(sh)
        ests.append(est)
        print(f"  seed {seed}: {rays / (seed + 1):.0f} rays/probe", flush=True)
    return {"sh": np.array(shs), "est": np.array(ests), "rays": rays / seeds, "cpu": cpu / seeds,
            "cache": summaries[0] if summaries else None, "valid": n_valid}


def print_row(row: dict) -> None:
    regions = "  ".join(
        f"{r} {v['rms']:.2%} (worst {v['worst']:.2%}, bias {v['mean_bias']:+.2%})" for r, v in row["regions"].items()
    )
    print(f"{row['config']:24s} rays {row['rays_per_probe_cast']:7d}  {row['cpu_ms_per_probe']:7.2f} ms  all "
          f"{row['rms_all']:.2%}  worst {row['worst_probe']:.2%}  honesty {row['honesty_true2_over_est2']:.2f}\n"
          f"    {regions}", flush=True)


def plot(rows: list[dict], presets: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    for k, region in enumerate(rows[0]["regions"]):
        colour = f"C{k}"
        if presets:
            ax.loglog([r["rays_per_probe_cast"] for r in presets], [r["regions"][region]["rms"] * 100 for r in presets],
                      "o-", color=colour, label=f"{region}: path tracer presets")
        for prefix, marker, what in (("cache", "*", "cache, one pass"), ("seed", "D", "cache on a seed")):
            cache = [r for r in rows if r["config"].startswith(prefix)]
            ax.loglog([r["rays_per_probe_cast"] for r in cache], [r["regions"][region]["rms"] * 100 for r in cache],
                      marker, color=colour, ms=8 if marker == "*" else 5, label=f"{region}: {what}")
    interior = [name for name, q in configs().items() if q == PRESETS["interior"] and seed_rr(name) == 1]
    for r in rows:
        # the one-pass rows are spread out; the seeded ones crowd near 1%, so only the preset is named
        if r["config"].startswith("cache"):
            ax.annotate(r["config"].removeprefix("cache-"), (r["rays_per_probe_cast"], r["rms_all"] * 100), fontsize=6)
        elif r["config"] in interior:
            ax.plot(r["rays_per_probe_cast"], r["rms_all"] * 100, "ko", mfc="none", ms=11)
            ax.annotate("interior (all probes)", (r["rays_per_probe_cast"] * 1.1, r["rms_all"] * 100), fontsize=7)
    ax.axhline(1.0, color="k", lw=0.5, ls="--")
    ax.set_xlabel("rays cast per probe, as the bake pays them (cache rays / valid probes + probe rays)")
    ax.set_ylabel("RMS irradiance error vs reference (%)")
    ax.set_title("Sponza atrium, 1.5 m grid (3168 probes): surface cache vs path tracer")
    ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="sponza", choices=["sponza", "cornell", "atrium", "mcguire"])
    parser.add_argument("--seeds", type=int, default=8)
    parser.add_argument("--configs", default=None, help="comma-separated names (default: all)")
    parser.add_argument("--evaluate-only", action="store_true", help="re-score the estimates kept in bench/out")
    parser.add_argument("--path-truth", type=int, default=0, metavar="SEEDS",
                        help="also measure each row's bias against the path tracer at 65536 rays (this many seeds)")
    args = parser.parse_args()

    ctx, layout, positions, indices, regions, ref, ref_self, described = benchmark(args.scene)
    kept = OUT / f"{args.scene}_cache_bake"
    kept.mkdir(parents=True, exist_ok=True)
    table = configs()
    names = args.configs.split(",") if args.configs else list(table)
    if not args.evaluate_only:
        from worker.tasks import prepare_probes

        setup = prepare_probes(ctx, layout, PRODUCTION)
        moved = np.abs(setup.positions[indices] - positions).max()
        print(f"{args.scene}: {layout.probe_count} probes, {int(((setup.flags & FLAG_VALID) != 0).sum())} valid; "
              f"reference probes moved by {moved:.3g}", flush=True)
        trace_probes(ctx, positions[:1], indices[:1], replace(PRODUCTION, rays_per_probe=64, rounds=2))  # compile
        for name in names:
            print(name, flush=True)
            worker.cache.SEED_MIN_BOUNCES_RR = seed_rr(name)
            raw = run(ctx, setup, positions, indices, table[name], args.seeds)
            np.savez(kept / f"{name.replace('/', '_')}.npz", sh=raw["sh"], est=raw["est"], rays=raw["rays"],
                     cpu=raw["cpu"], cache=json.dumps(raw["cache"]), valid=raw["valid"], seeds=args.seeds)
    truth = path_truth(ctx, args.scene, positions, args.path_truth) if args.path_truth else None
    rows = []
    for name in table:
        path = kept / f"{name.replace('/', '_')}.npz"
        if not path.exists():
            continue
        d = np.load(path)
        row = summarise(name, d["sh"], d["est"], ref, ref_self, regions, float(d["rays"]), float(d["cpu"]))
        row.update(seeds=int(d["seeds"]), valid_probes=int(d["valid"]), cache=json.loads(str(d["cache"])))
        if truth is not None:
            row["bias_vs_path"] = bias_against(d["sh"], truth, regions)
            row["path_truth_seeds"] = len(truth)
        rows.append(row)
        print_row(row)
    out = RESULTS / f"{args.scene}_cache_bake.json"
    # rows whose estimates are not kept here (a fresh clone keeps none) stay as committed
    scored = {r["config"] for r in rows}
    if out.exists():
        order = list(table)
        rows += [r for r in json.loads(out.read_text())["rows"] if r["config"] not in scored]
        rows.sort(key=lambda r: order.index(r["config"]) if r["config"] in order else len(order))
    out.write_text(json.dumps({"scene": args.scene, "reference": described, "layout_probes": layout.probe_count,
                               "reference_self_error_rms": float(np.sqrt((ref_self**2).mean())), "rows": rows},
                              indent=1) + "\n")
    if args.scene == "sponza":
        presets_path = RESULTS / "sponza_presets.json"
        presets = [r for r in json.loads(presets_path.read_text())["rows"] if r["config"] in PRESETS] \
            if presets_path.exists() else []
        plot(rows, presets, RESULTS / "sponza_cache_bake.png")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
