"""How much a uniform grid's per-axis probe counts change the light at the receivers, and whether
geometry or placement's own estimate can tell which counts are better (docs/placement.md, round 8).

For a budget, the cell-centre grids over the scene's bounds with 90-100% of the budget's probes and
spacings within 1.5x of each other are enumerated (`budget_grid`'s isotropic one among them). For each
one it prints:

  share      the probes the bake's classification finds in or on geometry (inside a solid, or moved
             off a surface): what placement by geometry can see
  estimate   placement by lighting's held-out estimate of it (its 256-ray deciding bake, the validation
             points `place_by_lighting` draws for this budget)
  receivers  the receiver benchmark's nrms of it baked at production (bench/receivers.py), with the
             bootstrap standard error over the receivers, and its paired difference from the isotropic
             grid with that difference's bootstrap standard error (same receivers, so most of their
             sampling noise cancels)

Only the shapes named by --bake are baked at production (cached in bench/out/shape_*.lpv); the others
get share and estimate. Usage:

  .venv/bin/python bench/grid_shapes.py --scene sponza --budget 1500 --receivers 1024 \\
      --bake 19x9x8,18x9x9,16x10x9,22x7x9,20x8x9,18x10x8,18x11x7

Writes bench/results/grid_shapes_<scene>_<budget>.json and .png (the baked grids' receivers against
their share and their estimate); `--replot` draws the plot again from the JSON.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from receivers import OUT, RESULTS, admissible, bootstrap_draws, figures, load_scene, resampled_nrms, truth  # noqa: E402

from lightprobes.layout import grid  # noqa: E402
from lightprobes.sampler import layout_grid_metadata, sample  # noqa: E402
from lightprobes.volume import FLAG_RELOCATED, FLAG_VALID, read_volume, write_volume  # noqa: E402
from worker.lighting import LUMINANCE  # noqa: E402

#: Shapes compared: probes within [FILL, 1] x the budget, spacings within ANISOTROPY of each other.
FILL, ANISOTROPY = 0.9, 1.5


def shapes(lo, hi, budget: int) -> list[tuple[int, int, int]]:
    extent = hi - lo
    side = (float(np.prod(extent)) / budget) ** (1.0 / 3.0)
    axes = [range(max(2, int(e / side / 1.6)), int(e / side * 1.6) + 2) for e in extent]
    found = []
    for m in itertools.product(*axes):
        step = extent / np.asarray(m)
        if FILL * budget <= np.prod(m) <= budget and step.max() / step.min() <= ANISOTROPY:
            found.append(tuple(int(c) for c in m))
    return found


def centres_grid(lo, hi, m):
    step = (hi - lo) / np.asarray(m)
    return grid(lo + step / 2, hi - step / 2, resolution=[c - 1 for c in m])


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in result["rows"] if "receivers" in r]
    fig, axes = plt.subplots(1, 2, figsize=(9, 4), sharey=True, constrained_layout=True)
    for ax, key, label in ((axes[0], "share_in_or_on", "share of probes in or on geometry"),
                           (axes[1], "estimate", "placement's estimate (256-ray deciding bake)")):
        for r in rows:
            ax.errorbar(r[key], r["receivers"], yerr=r["minus_isotropic_se"], fmt="s" if r["isotropic"] else "o",
                        color="C3" if r["isotropic"] else "C0")
            ax.annotate("x".join(map(str, r["shape"])), (r[key], r["receivers"]), fontsize=7,
                        xytext=(3, 3), textcoords="offset points")
        ax.set_xlabel(label)
    axes[0].set_ylabel("receiver nrms")
    fig.suptitle(f"{result['scene']}, {result['budget']} probes: cell-centre grids (red: isotropic; bars: s.e. paired with it)")
    fig.savefig(path, dpi=120)


def main() -> None:
    from worker.api import bake
    from worker.classify import classify_probes
    from worker.integrator import BakeContext
    from worker.placement import (
        GEOMETRY_SHARE,
        _DecisionBake,
        _disagreement,
        _estimate,
        _extent,
        _traced_irradiance,
        budget_grid,
        decision_quality,
        lighting_validation,
        params_from_spec,
        place_by_geometry,
    )
    from worker.quality import PRESETS

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="cornell")
    parser.add_argument("--budget", type=int, default=1000)
    parser.add_argument("--receivers", type=int, default=2048)
    parser.add_argument("--bake", default="", help="comma-separated shapes (AxBxC) to bake at production")
    parser.add_argument("--replot", action="store_true", help="only draw the plot again from the JSON")
    args = parser.parse_args()
    out = RESULTS / f"grid_shapes_{args.scene}_{args.budget}.json"
    if args.replot:
        plot(json.loads(out.read_text()), out.with_suffix(".png"))
        return
    scene, _ = load_scene(args.scene)
    params = params_from_spec({"max_probes": args.budget, "target_error": 0.001})
    ctx = BakeContext.from_scene(scene)
    lo, hi, _, min_spacing = _extent(scene, params)
    iso = tuple(int(c) + 1 for c in budget_grid(lo, hi, args.budget, min_spacing, "centres").grid_shape)
    found = shapes(lo, hi, args.budget)
    if iso not in found:
        found.append(iso)

    # placement by lighting's validation points and truth for this budget, as place_by_lighting draws them
    quality = decision_quality(params)
    start = place_by_geometry(scene, replace(params, max_probes=max(1, int(args.budget * GEOMETRY_SHARE))), None,
                              ctx.tracer)
    points, normals, _ = lighting_validation(ctx, scene, params, args.budget, start.positions)
    reference, reference_sigma = _traced_irradiance(ctx, points, normals, quality)
    held = np.arange(len(points)) % 2 == 1
    baker = _DecisionBake(ctx, quality, scene.sha256)

    data = truth(args.scene, scene, args.receivers)
    keep = admissible(scene, data["points"], data["normals"])
    data = {k: v[keep] for k, v in data.items()}
    parts = np.asarray(scene.face_material)[data["faces"]]
    names = [m.name for m in scene.materials]
    t = data["irradiance"] @ LUMINANCE
    draws = bootstrap_draws(len(t))

    def nrms(e, rows):
        return resampled_nrms(e, t, rows)

    baked = {}
    for m in [tuple(int(c) for c in s.split("x")) for s in args.bake.split(",") if s] + [iso]:
        layout = centres_grid(lo, hi, m)
        path = OUT / f"shape_{args.scene}_centres_{'x'.join(map(str, m))}.lpv"
        if path.exists():
            volume = read_volume(path)
        else:
            volume = bake(scene, layout, PRESETS["production"], created="2026-01-01T00:00:00Z")
            write_volume(path, volume)
        volume.metadata.update(layout_grid_metadata(layout))
        baked[m] = sample(volume, data["points"], data["normals"]).irradiance

    rows = []
    for m in found:
        layout = centres_grid(lo, hi, m)
        flags = classify_probes(ctx.tracer, layout.positions).flags
        valid = (flags & FLAG_VALID) != 0
        share = float(((~valid) | ((flags & FLAG_RELOCATED) != 0)).mean())
        d2, noise = _disagreement(baker.volume(layout), points, normals, reference)
        estimate = _estimate(d2[held], noise[held] + reference_sigma[held] ** 2, reference[held], reference_sigma[held])
        row = {"shape": list(m), "probes": layout.probe_count, "isotropic": m == iso, "share_in_or_on": round(share, 4),
               "estimate": round(estimate, 4)}
        if m in baked:
            e, e0 = baked[m] @ LUMINANCE, baked[iso] @ LUMINANCE
            f = figures(baked[m], data["irradiance"], parts, names, data["stderr"])
            diff = nrms(e, draws) - nrms(e0, draws)
            row.update(receivers=round(f["nrms"], 4), receivers_se=round(float(nrms(e, draws).std()), 4),
                       minus_isotropic=round(float(nrms(e, np.arange(len(t))) - nrms(e0, np.arange(len(t)))), 4),
                       minus_isotropic_se=round(float(diff.std()), 4))
        rows.append(row)
        print(f"{'x'.join(map(str, m)):>9s} {row['probes']:5d} probes{' (isotropic)' if row['isotropic'] else ''}: "
              f"share {share:.3f}  estimate {estimate:.4f}" + (
                  f"  receivers {row['receivers']:.4f} ± {row['receivers_se']:.4f}, minus isotropic "
                  f"{row['minus_isotropic']:+.4f} ± {row['minus_isotropic_se']:.4f}" if "receivers" in row else ""),
              flush=True)
    RESULTS.mkdir(parents=True, exist_ok=True)
    result = {"scene": args.scene, "budget": args.budget, "receivers": len(t), "rows": rows}
    out.write_text(json.dumps(result, indent=1) + "\n")
    plot(result, out.with_suffix(".png"))


if __name__ == "__main__":
    main()
