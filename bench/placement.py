"""Automatic placement by geometry and by lighting against uniform grids, on the receiver benchmark
(bench/receivers.py).

For each probe budget, `layout: {"auto": {"max_probes": N}}` is placed by geometry (the "auto" rows:
what a layout of the placed probes alone gets, a whole grid; the "octree" rows: what a layout joined by
hand points gets) and `{"auto": {"max_probes": N, "target_error": --target}}` by lighting error
(worker/placement.py; the target is small enough that the budget is spent), baked at the receiver
benchmark's quality and scored at its receivers against its Mitsuba truth (independent of the
placement's own validation points, which the engine traces); the uniform grids are the benchmark's own (cached volumes in bench/out/ are
reused). Figures: nrms of luminance (bench/receivers.py `figures`) with the sampler variants that apply
to any layout ("mesh_default": the mesh with its depth test, what a layout without a lattice gets;
"default": what `/sample` does, a whole grid's lattice), the probes placed, placement
and bake seconds, the placement's own error estimate, and for each kind of layout the probes it needs
for the best grid's error (log-log interpolation along its measured curve).

Usage: .venv/bin/python bench/placement.py [--scene cornell|atrium|sponza] [--budgets 125,343,1000]
  [--target 0.001] [--no-lighting] [--grids s3,s1.5] [--receivers 1024 (Sponza's truth)]
Writes bench/results/placement_<scene>.json and placement_<scene>.png; prints a Markdown table.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from receivers import OUT, RESULTS, VARIANTS, admissible, baked, figures, load_scene, truth  # noqa: E402

from lightprobes.layout import grid, placed_grid, points  # noqa: E402
from lightprobes.sampler import sample  # noqa: E402
from lightprobes.volume import FLAG_VALID, read_volume, write_volume  # noqa: E402
from worker.placement import AutoParams, place, place_by_geometry, place_by_lighting  # noqa: E402
from worker.quality import PRESETS  # noqa: E402

#: "mesh_default": the mesh with its depth test, what every layout without a lattice gets (auto layouts
#: always); "default": what `/sample` does, which for a whole grid is its lattice (docs/interpolation.md).
MEASURED = ("mesh_default", "default")


def score(volume, data, parts, part_names) -> dict:
    out = {}
    for v in MEASURED:
        s = sample(volume, data["points"], data["normals"], **VARIANTS[v])
        f = figures(s.irradiance, data["irradiance"], parts, part_names, data["stderr"])
        out[v] = {k: f[k] for k in ("nrms", "nrms_denoised", "bias", "leaks")}
    return out


def auto_volume(name, scene, budget, quality, kind="auto", target=None):
    """kind: "auto" (`place`, the placed probes alone), "octree" (`place_by_geometry`) or "lighting"."""
    from worker.api import bake

    t0 = time.perf_counter()
    if kind == "lighting":
        placement = place_by_lighting(scene, AutoParams(max_probes=budget, target_error=target, seed=quality.seed))
    elif kind == "octree":
        placement = place_by_geometry(scene, AutoParams(max_probes=budget))
    else:
        placement = place(scene, AutoParams(max_probes=budget))
    place_s = time.perf_counter() - t0
    # cached by the positions themselves: a change of the placement rules bakes again
    digest = hashlib.sha256(placement.positions.tobytes()).hexdigest()[:12]
    if kind == "lighting":
        kind = "lightgrid" if placement.grid else "light"
    elif placement.grid:
        kind = "geogrid"
    else:
        kind = "auto"  # the octree's (its cache's name from before whole grids)
    path = OUT / f"placement_{name}_{kind}{budget}_{digest}.lpv"
    seconds = path.with_suffix(".seconds")
    if path.exists() and seconds.exists():
        return read_volume(path), placement, place_s, float(seconds.read_text())
    t0 = time.perf_counter()
    # a kept budget grid is baked as the whole grid it is, which names it (read on its lattice)
    layout = placed_grid(placement.grid) if placement.grid else points(placement.positions)
    volume = bake(scene, layout, quality, created="2026-01-01T00:00:00Z")
    bake_s = time.perf_counter() - t0
    OUT.mkdir(parents=True, exist_ok=True)
    write_volume(path, volume)
    seconds.write_text(f"{bake_s:.3f}")
    return volume, placement, place_s, bake_s


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="cornell")
    parser.add_argument("--budgets", default="64,125,343,1000")
    parser.add_argument("--receivers", type=int, default=2048)
    parser.add_argument("--target", type=float, default=0.001, help="auto.target_error of the lighting rows")
    parser.add_argument("--no-lighting", action="store_true", help="placement by geometry only")
    parser.add_argument("--grids", help="comma-separated grid tags to measure (default: all of the scene's)")
    args = parser.parse_args()
    scene, grids = load_scene(args.scene)
    if args.grids:
        grids = [g for g in grids if g[0] in args.grids.split(",")]
    quality = PRESETS["production"]
    data = truth(args.scene, scene, args.receivers)
    keep = admissible(scene, data["points"], data["normals"])  # the receivers bench/receivers.py scores
    data = {k: v[keep] for k, v in data.items()}
    parts = np.asarray(scene.face_material)[data["faces"]]
    part_names = [m.name for m in scene.materials]
    result = {"scene": args.scene, "receivers": len(data["points"]), "quality": "production", "rows": []}
    for tag, low, high, spacing, per_axis in grids:
        layout = grid(low, high, resolution=[per_axis - 1] * 3) if spacing is None else grid(low, high, spacing=spacing)
        spec = {"min": low.tolist(), "max": high.tolist(), "resolution": list(layout.grid_shape)}
        volume = baked(args.scene, scene, layout, tag, quality, spec)
        row = {"layout": f"grid {tag}", "probes": layout.probe_count,
               "valid": int(((volume.probe_flags & FLAG_VALID) != 0).sum()), "figures": score(volume, data, parts,
                                                                                                part_names)}
        result["rows"].append(row)
        print(_line(row), flush=True)
    kinds = ["auto", "octree"] if args.no_lighting else ["auto", "octree", "lighting"]
    for kind in kinds:
        for budget in (int(b) for b in args.budgets.split(",")):
            volume, placement, place_s, bake_s = auto_volume(args.scene, scene, budget, quality, kind, args.target)
            row = {"layout": f"{kind} max_probes={budget}", "probes": len(placement.positions),
                   "valid": int(((volume.probe_flags & FLAG_VALID) != 0).sum()), "place_seconds": round(place_s, 3),
                   "bake_seconds": None if bake_s is None else round(bake_s, 1), "placement": placement.counts,
                   "figures": score(volume, data, parts, part_names)}
            if placement.lighting is not None:
                row["lighting"] = placement.lighting
            result["rows"].append(row)
            print(_line(row), flush=True)
    result["probes_for_best_grid_error"] = {v: probes_for_best_grid(result, v) for v in MEASURED}
    print(json.dumps(result["probes_for_best_grid_error"]))
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"placement_{args.scene}.json").write_text(json.dumps(result, indent=1) + "\n")
    plot(result, RESULTS / f"placement_{args.scene}.png")
    print(markdown_table(result))


KINDS = (("grid", "o-"), ("auto", "s-"), ("octree", "v:"), ("lighting", "^-"))


def probes_for_best_grid(result: dict, variant: str) -> dict:
    """The best grid's error and, for each kind of layout, the probes its measured curve needs for that
    error (log-log interpolation between the two budgets around it; None where the curve never gets
    there), beside the best grid's own count."""
    grids = [r for r in result["rows"] if r["layout"].startswith("grid")]
    best = min(grids, key=lambda r: r["figures"][variant]["nrms"])
    # the same error, to the last bits: a kept budget grid is the best grid baked from positions that
    # differ in the last bit
    target = best["figures"][variant]["nrms"] * (1 + 1e-9)
    out = {"variant": variant, "best_grid": best["layout"], "error": round(target, 4), "probes": {}}
    for kind, _ in KINDS:
        rows = sorted((r for r in result["rows"] if r["layout"].startswith(kind)), key=lambda r: r["probes"])
        need = None
        for a, b in zip(rows, rows[1:], strict=False):
            ea, eb = a["figures"][variant]["nrms"], b["figures"][variant]["nrms"]
            if ea > target >= eb:
                f = np.log(ea / target) / np.log(ea / eb)
                need = int(round(np.exp(np.log(a["probes"]) + f * np.log(b["probes"] / a["probes"]))))
                break
        if rows and rows[0]["figures"][variant]["nrms"] <= target:
            need = rows[0]["probes"]  # at most this many
        out["probes"][kind] = need
    return out


def _line(row) -> str:
    f = row["figures"]
    return f"{row['layout']:>24s} {row['probes']:6d} probes: " + "  ".join(
        f"{v} nrms {f[v]['nrms']:.4f} leaks {f[v]['leaks']:.3f}" for v in MEASURED)


def markdown_table(result: dict) -> str:
    rows = ["| layout | probes | " + " | ".join(f"{v} nrms / leaks" for v in MEASURED)
            + " | own estimate before → after | place s | bake s |",
            "|---|---|" + "---|" * len(MEASURED) + "---|---|---|"]
    for r in result["rows"]:
        light = r.get("lighting")
        own = f"{light['error_before']} → {light['error_after']}" if light and light["error_before"] is not None else ""
        if light and light.get("kept", "lighting") != "lighting":
            own += f" (kept {light['kept']})"
        rows.append(f"| {r['layout']} | {r['probes']} | " + " | ".join(
            f"{r['figures'][v]['nrms']:.3f} / {r['figures'][v]['leaks']:.3f}" for v in MEASURED)
            + f" | {own} | {r.get('place_seconds', '')} | {r.get('bake_seconds') or ''} |")
    return "\n".join(rows)


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5), constrained_layout=True)
    for kind, marker in KINDS:
        rows = sorted((r for r in result["rows"] if r["layout"].startswith(kind)), key=lambda r: r["probes"])
        # placed layouts with what /sample does: the mesh, or a kept grid's lattice (refined or not)
        for v in MEASURED if kind == "grid" else MEASURED[-1:]:
            ax.plot([r["probes"] for r in rows], [r["figures"][v]["nrms"] for r in rows], marker,
                    label=f"{kind} ({v} sampler)")
    ax.set_xscale("log")
    ax.set_xlabel("probes")
    ax.set_ylabel("normalised RMS luminance error at receivers")
    ax.set_title(f"{result['scene']}: placement by geometry and by lighting vs uniform grid")
    ax.legend()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    main()
