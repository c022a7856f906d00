"""The light on surfaces: how close the volume's E(x, n) at visible surface points is to the truth.

Receivers are points sampled by area on the visible surfaces of a scene (a side of a face is visible
when a free-air viewpoint, a valid probe of a coarse classified grid, sees it unoccluded), with that
side's normal. Their truth is path-traced by Mitsuba 3 (bench/receiver_truth.py); the volume's answer
comes through the public sampler (`lightprobes.sampler.sample`, what `POST /sample` runs). Figures per
volume and sampler variant, in luminance over receivers (area-weighted by construction):

  nrms     sqrt(mean (E − E_ref)²) / sqrt(mean E_ref²)
  bias     mean E / mean E_ref − 1
  leaks    share of receivers with E > 2 E_ref or E < E_ref / 2, over the receivers whose truth is
           resolved (relative standard error under RESOLVED); `leaks_all` over every receiver
  per part nrms and mean ratio E / E_ref for each material

The floor is a probe 1 cm off each receiver along its normal, baked alone with the same quality: L2
truncation plus the bake's noise, what no interpolation can beat. Receivers where that probe cannot
stand for the surface are left out (`admissible`): a face nearer than 2 cm along the normal (a
crevice: the probe would land behind it) or a front side that sees mostly back faces (inside a
closed mesh). Grids: on the Cornell box n probes
per axis over the inner 90% of the room (the issue's 10 × 10 × 10 among them); on the atriums a
spacing over the bounds less 1% a side. Each volume is measured with every sampler variant of
VARIANTS (the file's mesh or the layout's lattice, with and without each visibility technique).

Usage: .venv/bin/python bench/receivers.py [--scene cornell|atrium|sponza] [--receivers 2048]
Truth is cached in bench/results/receivers_<scene>_truth.npz (committed); bakes in bench/out/.
Writes bench/results/receivers_<scene>.json and receivers_<scene>.png.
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
from cornell import cornell_scene  # noqa: E402

from lightprobes.layout import grid  # noqa: E402
from lightprobes.sampler import DEFAULT_BLEND, Blend, sample  # noqa: E402
from lightprobes.sh import irradiance_paired  # noqa: E402
from lightprobes.volume import FLAG_VALID, read_volume, write_volume  # noqa: E402
from worker.lighting import LUMINANCE  # noqa: E402
from worker.quality import PRESETS  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
OUT = ROOT / "bench" / "out"
#: The floor's probe sits this far (scene units: 1 cm in the metre-scaled scenes) off its receiver.
FLOOR_OFFSET = 0.01
#: Free-air viewpoints per axis of the coarse grid that decides which sides of faces are visible.
VIEW_GRID = 6
#: Leaks are counted where the truth's relative standard error is below this: a ratio beyond 2× of a
#: truth known to ±30% (the unlit corners of Sponza's upper gallery, 1% of the mean) measures noise.
RESOLVED = 0.1
#: A receiver with a face this near along its normal (2 × the floor's offset) is in a crevice.
CREVICE = 2 * FLOOR_OFFSET
#: Rays of the inside test, and the share of its front-hemisphere rays that may meet back faces.
INSIDE_RAYS, INSIDE_SHARE = 128, 0.5


def load_scene(name: str):
    """(Scene, grids) of a benchmark scene. grids: (tag, min, max, spacing or None, per-axis probe count
    or None) for each layout measured. The atriums' sun is baked "indirect" (the engine draws it): the
    truth then leaves out its direct arrival too (bench/receiver_truth.py)."""
    if name == "cornell":
        scene = cornell_scene()
        lo, hi = scene.bounds
        margin = 0.05 * (hi - lo)  # the inner 90% of the room
        # and probes almost on the walls (0.5% of the room in): what probes just off a surface give
        on_walls = 0.005 * (hi - lo)
        return scene, [(f"g{n}_i0.9", lo + margin, hi - margin, None, n) for n in (5, 7, 10, 14, 17)] + [
            (f"g{n}_i0.99", lo + on_walls, hi - on_walls, None, n) for n in (10, 14)]
    from worker.loaders import load_scene_file

    if name == "atrium":
        folder = ROOT / "examples" / "atrium"
        settings = json.loads((folder / "settings.json").read_text())
        settings["sun"]["bake"] = "indirect"
        scene = load_scene_file(folder / "atrium.glb", settings)
        spacings = (4.0, 2.0, 1.5, 1.0)
    elif name == "sponza":
        folder = ROOT / "examples" / "sponza"
        settings = json.loads((folder / "settings-indirect.json").read_text())
        scene = load_scene_file(folder / "model" / "sponza.obj", settings)
        spacings = (3.0, 1.5, 1.0)
    else:
        raise SystemExit(f"--scene: unknown scene {name!r}")
    lo, hi = scene.bounds
    margin = 0.01 * (hi - lo)
    return scene, [(f"s{s:g}", lo + margin, hi - margin, s, None) for s in spacings]


def sample_receivers(scene, count: int, seed: int = 3):
    """Points (M, 3), unit normals (M, 3) and face indices (M,) on visible, non-emissive sides."""
    from worker.classify import classify_probes
    from worker.tracer import Tracer

    tracer = Tracer(scene.vertices, scene.faces)
    lo, hi = scene.bounds
    inset = 0.05 * (hi - lo)
    view = grid(lo + inset, hi - inset, resolution=[VIEW_GRID - 1] * 3).positions
    cls = classify_probes(tracer, view)
    viewpoints = cls.positions[(cls.flags & FLAG_VALID) != 0]
    emissive = np.array([np.any(m.emission > 0) for m in scene.materials])[scene.face_material]
    area = np.where(emissive, 0.0, tracer.face_areas)
    rng = np.random.default_rng(seed)
    points, normals, faces = [], [], []
    for _round in range(20):  # each round keeps the visible share of its candidates
        f = rng.choice(len(area), size=4 * count, p=area / area.sum())
        u = rng.random((len(f), 2))
        flip = u.sum(1) > 1
        u[flip] = 1 - u[flip]
        tri = scene.vertices[scene.faces[f]]
        p = tri[:, 0] + u[:, :1] * (tri[:, 1] - tri[:, 0]) + u[:, 1:] * (tri[:, 2] - tri[:, 0])
        side = rng.choice([-1.0, 1.0], size=len(f))
        n = tracer.face_normals[f] * side[:, None]
        seen = np.zeros(len(f), bool)
        for v in viewpoints[rng.permutation(len(viewpoints))[:48]]:
            d = v - p
            dist = np.linalg.norm(d, axis=1)
            d /= np.maximum(dist, 1e-12)[:, None]
            front = (np.einsum("ij,ij->i", d, n) > 1e-3) & (dist > 1e-9)
            o = p + tracer.epsilon * n
            hidden = tracer.occluded(o[front], d[front], dist[front] - tracer.shadow_shorten)
            seen[np.flatnonzero(front)[~hidden]] = True
        points.append(p[seen])
        normals.append(n[seen])
        faces.append(f[seen])
        if sum(len(x) for x in points) >= count:
            break
    return (np.concatenate(points)[:count], np.concatenate(normals)[:count], np.concatenate(faces)[:count])


def admissible(scene, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """bool (M,): receivers a probe 1 cm off can stand for. Not in a crevice (no face within CREVICE
    along the normal: the floor's probe would sit behind it, and Sponza's one such receiver carried
    92% of the floor's squared error), and not inside a closed mesh (over INSIDE_SHARE of the front
    hemisphere's rays meet back faces: the truth is 0 there by construction)."""
    from worker.sampling import spherical_fibonacci
    from worker.tracer import Tracer

    tracer = Tracer(scene.vertices, scene.faces)
    origins = points + tracer.epsilon * normals
    crevice = tracer.intersect(origins, normals).t < CREVICE
    dirs = spherical_fibonacci(INSIDE_RAYS)
    m = len(points)
    hits = tracer.intersect(np.repeat(origins, len(dirs), axis=0), np.tile(dirs, (m, 1)))
    front = normals @ dirs.T > 0
    prim = hits.prim.reshape(m, -1)
    back = (prim >= 0) & (np.einsum("mkj,kj->mk", tracer.face_normals[np.maximum(prim, 0)], dirs) > 0)
    inside = (back & front).sum(axis=1) > INSIDE_SHARE * front.sum(axis=1)
    return ~crevice & ~inside


def truth(name: str, scene, count: int, fresh: bool = False, indirect_samples: int = 4096):
    from receiver_truth import receiver_irradiance

    path = RESULTS / f"receivers_{name}_truth.npz"
    if path.exists() and not fresh:
        data = np.load(path)
        if len(data["points"]) == count:
            return {k: data[k] for k in data.files}
    points, normals, faces = sample_receivers(scene, count)
    print(f"{name}: {len(points)} receivers; Mitsuba ...", flush=True)
    e, se, info = receiver_irradiance(scene, points, normals, direct_samples=256, indirect_samples=indirect_samples,
                                      folder=OUT / f"mitsuba_{name}")
    print(f"{name}: truth in {info['seconds']:.0f} s ({info['variant']}), mean relative standard error "
          f"{float(np.mean(se @ LUMINANCE / np.maximum(e @ LUMINANCE, 1e-12))):.4f}", flush=True)
    RESULTS.mkdir(parents=True, exist_ok=True)
    data = {"points": points, "normals": normals, "faces": faces, "irradiance": e, "stderr": se}
    np.savez_compressed(path, **data)
    return data


def baked(name: str, scene, layout, tag: str, quality, grid_spec: dict):
    from worker.api import bake

    path = OUT / f"receivers_{name}_{tag}.lpv"
    if path.exists():
        volume = read_volume(path)
        volume.metadata.setdefault("layout_grid", json.dumps(grid_spec))
        return volume
    t0 = time.perf_counter()
    volume = bake(scene, layout, quality, created="2026-01-01T00:00:00Z")
    volume.metadata.setdefault("layout_grid", json.dumps(grid_spec))
    OUT.mkdir(parents=True, exist_ok=True)
    write_volume(path, volume)
    print(f"  baked {tag}: {layout.probe_count} probes in {time.perf_counter() - t0:.0f} s", flush=True)
    return volume


def floor(name: str, scene, points, normals, quality):
    from worker.integrator import BakeContext, trace_probes

    path = OUT / f"receivers_{name}_floor.npy"
    if path.exists():
        sh = np.load(path)
        if len(sh) == len(points):
            return irradiance_paired(sh, normals)
    ctx = BakeContext.from_scene(scene)
    sh, _ = trace_probes(ctx, points + FLOOR_OFFSET * normals, np.arange(len(points)), quality)
    OUT.mkdir(parents=True, exist_ok=True)
    np.save(path, sh)
    return irradiance_paired(sh, normals)


#: Resamples of the receivers for the bootstrap standard errors of `resampled_nrms`.
BOOTSTRAP = 2000


def bootstrap_draws(count: int, seed: int = 0) -> np.ndarray:
    """int64 (BOOTSTRAP, count): the receivers of each resample, with replacement; one set serves every
    layout compared, so their differences are paired."""
    return np.random.default_rng(seed).integers(0, count, (BOOTSTRAP, count))


def resampled_nrms(e: np.ndarray, t: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """The nrms of luminance `e` against `t` (M,) over the receivers `rows`: (M,) indices give one
    figure, (B, M) one per resample."""
    return np.sqrt(np.mean((e[rows] - t[rows]) ** 2, axis=-1) / np.mean(t[rows] ** 2, axis=-1))


def figures(e: np.ndarray, ref: np.ndarray, parts: np.ndarray, part_names: list[str],
            stderr: np.ndarray | None = None) -> dict:
    """Luminance figures of irradiance e (M, 3) against ref (M, 3) (module docstring). With the truth's
    standard error (M, 3), `nrms_denoised` also takes its noise out: E(e − ref)² = (e − E ref)² + σ²,
    so mean σ² comes off the squared error and off the mean square of the truth."""
    y, r = e @ LUMINANCE, ref @ LUMINANCE
    out = {
        "nrms": float(np.sqrt(np.mean((y - r) ** 2) / np.mean(r**2))),
        "bias": float(y.mean() / r.mean() - 1),
        "leaks": float(np.mean((y > 2 * r) | (y < 0.5 * r))),
        "parts": {},
    }
    if stderr is not None:
        out["leaks_all"] = out["leaks"]
        resolved = stderr @ LUMINANCE < RESOLVED * r
        out["leaks"] = float(np.mean(((y > 2 * r) | (y < 0.5 * r))[resolved]))
        out["resolved"] = float(resolved.mean())
        noise = np.mean((stderr @ LUMINANCE) ** 2)  # the channels share their paths: errors add linearly
        out["nrms_denoised"] = float(np.sqrt(max(0.0, np.mean((y - r) ** 2) - noise) / (np.mean(r**2) - noise)))
    for k, part in enumerate(part_names):
        sel = parts == k
        if sel.sum() >= 8:
            out["parts"][part] = {
                "n": int(sel.sum()),
                "nrms": float(np.sqrt(np.mean((y[sel] - r[sel]) ** 2) / np.mean(r[sel] ** 2))),
                "ratio": float(y[sel].mean() / r[sel].mean()),
            }
    return out


#: The sampler variants measured on every volume. "before" is what `/sample` did before issue 10,
#: "default" what it does now (`DEFAULT_BLEND`: on a volume that names its grid, the lattice with two
#: taps), "mesh_default" what it does on a volume that names none (the file's mesh, one tap: the default
#: of the first round, with the directional gain since round 3); each default_* undoes or changes one
#: part of the default ("default_slots" without round 4's moved corners, "default_unlimited" without
#: round 5's limit on the second tap's darkening: round 4's default).
MESH_DEFAULT = Blend(normal_bias=0.5, depth_filter="bilinear", directional_gain=DEFAULT_BLEND.directional_gain)
VARIANTS = {
    "mesh": dict(use_depth=False, blend=Blend.plain()),
    "before": dict(use_depth=True, blend=Blend.plain()),
    "mesh_default": dict(use_depth=True, blend=MESH_DEFAULT),
    "mesh_two_taps": dict(use_depth=True, blend=replace(MESH_DEFAULT, normal_extrapolate=0.5)),
    "default": dict(use_depth=True, blend=DEFAULT_BLEND),
    "default_one_tap": dict(use_depth=True, blend=replace(DEFAULT_BLEND, normal_extrapolate=0.0)),
    "default_full_extrapolation": dict(use_depth=True, blend=replace(DEFAULT_BLEND, normal_extrapolate=1.0)),
    "default_no_depth": dict(use_depth=False, blend=DEFAULT_BLEND),
    "default_nearest_depth": dict(use_depth=True, blend=replace(DEFAULT_BLEND, depth_filter="nearest")),
    "default_no_normal_bias": dict(use_depth=True, blend=replace(DEFAULT_BLEND, normal_bias=0.0)),
    "default_normal_bias_0.25": dict(use_depth=True, blend=replace(DEFAULT_BLEND, normal_bias=0.25)),
    "default_backface": dict(use_depth=True, blend=replace(DEFAULT_BLEND, backface=True)),
    "ddgi": dict(use_depth=True, blend=replace(DEFAULT_BLEND, backface=True, chebyshev_power=3.0, crush=0.2)),
    "default_relocated_zero": dict(use_depth=True, blend=replace(DEFAULT_BLEND, relocated_weight=0.0)),
    "default_no_gain": dict(use_depth=True, blend=replace(DEFAULT_BLEND, directional_gain=1.0)),
    "default_gain_0.9": dict(use_depth=True, blend=replace(DEFAULT_BLEND, directional_gain=0.9)),
    "mesh_default_no_gain": dict(use_depth=True, blend=replace(MESH_DEFAULT, directional_gain=1.0)),
    "default_slots": dict(use_depth=True, blend=replace(DEFAULT_BLEND, moved_corners=0.0)),
    "default_unlimited": dict(use_depth=True, blend=replace(DEFAULT_BLEND, max_darkening=float("inf"))),
}


#: Views of each scene for the before/after pictures: eye, at, vertical fov.
VIEWS = {
    "cornell": [((0.0, 1.0, 3.9), (0.0, 1.0, 0.0), 37.0)],
    "atrium": [((-8.5, 1.7, -8.5), (6.0, 2.5, 6.0), 70.0)],
    "sponza": [((-13.0, 2.0, 0.3), (10.0, 4.0, 0.0), 70.0), ((-11.0, 1.8, -5.6), (10.0, 1.8, -4.6), 65.0)],
}


def write_views(name: str, scene, volume, tag: str) -> list[str]:
    """Views of a volume, side by side at one exposure, one PNG per view: before issue 10 (the file's
    mesh, nearest-texel Chebyshev), the mesh default (the first round's, and what a volume naming no
    grid gets) and the default; returns their paths."""
    from worker.render import auto_exposure, check_camera, radiance_image, tonemap, write_png

    paths = []
    for k, (eye, at, fov) in enumerate(VIEWS.get(name, [])):
        camera = check_camera(eye, at, fov, 480, 320)
        images = [radiance_image(scene, volume, camera, blend=b)[0] for b in (Blend.plain(), MESH_DEFAULT, DEFAULT_BLEND)]
        exposure = auto_exposure(images[-1])
        path = RESULTS / f"receivers_{name}_view{k}_{tag}.png"
        write_png(path, np.concatenate([tonemap(image, exposure) for image in images], axis=1))
        paths.append(path.name)
    return paths


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="cornell")
    parser.add_argument("--receivers", type=int, default=2048)
    parser.add_argument("--fresh", action="store_true", help="recompute the truth")
    parser.add_argument("--indirect-samples", type=int, default=4096,
                        help="cosine rays per receiver of the truth (16384 for the sunlit atriums)")
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--views", default="", help="grid tag whose volume the before/after views use")
    parser.add_argument("--table", action="store_true",
                        help="print the committed result as Markdown, redraw its plot, and stop")
    args = parser.parse_args()
    if args.table:
        result = json.loads((RESULTS / f"receivers_{args.scene}.json").read_text())
        plot(result, RESULTS / f"receivers_{args.scene}.png")
        print(markdown_table(result))
        return
    scene, grids = load_scene(args.scene)
    quality = PRESETS["production"]
    data = truth(args.scene, scene, args.receivers, args.fresh, args.indirect_samples)
    floor_e = floor(args.scene, scene, data["points"], data["normals"], quality)
    keep = admissible(scene, data["points"], data["normals"])
    data = {k: v[keep] for k, v in data.items()}
    points, normals, ref = data["points"], data["normals"], data["irradiance"]
    parts = np.asarray(scene.face_material)[data["faces"]]
    part_names = [m.name for m in scene.materials]
    result = {"scene": args.scene, "receivers": len(points), "rejected": int((~keep).sum()), "quality": "production",
              # the truth's own noise as an nrms: what it adds (in quadrature) to every figure
              "truth_noise_nrms": float(np.sqrt(np.mean((data["stderr"] @ LUMINANCE) ** 2) / np.mean((ref @ LUMINANCE) ** 2))),
              "floor": figures(floor_e[keep], ref, parts, part_names, data["stderr"]),
              "grids": []}
    print(f"floor: nrms {result['floor']['nrms']:.4f} (denoised {result['floor']['nrms_denoised']:.4f})  "
          f"leaks {result['floor']['leaks']:.4f}")
    for tag, low, high, spacing, per_axis in grids:
        if spacing is None:
            layout = grid(low, high, resolution=[per_axis - 1] * 3)
        else:
            layout = grid(low, high, spacing=spacing)
        spec = {"min": low.tolist(), "max": high.tolist(), "resolution": list(layout.grid_shape)}
        volume = baked(args.scene, scene, layout, tag, quality, spec)
        spacing = float(np.max((high - low) / np.array(layout.grid_shape)))
        n = tag
        row = {"grid": tag, "resolution": spec["resolution"], "probes": layout.probe_count, "spacing": spacing,
               "valid": int(((volume.probe_flags & FLAG_VALID) != 0).sum()), "variants": {}}
        for v in args.variants.split(","):
            s = sample(volume, points, normals, **VARIANTS[v])
            row["variants"][v] = figures(s.irradiance, ref, parts, part_names, data["stderr"])
        result["grids"].append(row)
        print(f"{n:>8s} ({layout.probe_count:5d} probes, {spacing:.3f}): " + "  ".join(
            f"{v} {f['nrms']:.4f}({f['nrms_denoised']:.4f})/{f['bias']:+.3f}/{f['leaks']:.3f}"
            for v, f in row["variants"].items()), flush=True)
        if tag == args.views:
            result["views"] = write_views(args.scene, scene, volume, tag)
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"receivers_{args.scene}.json").write_text(json.dumps(result, indent=1) + "\n")
    plot(result, RESULTS / f"receivers_{args.scene}.png")
    print(markdown_table(result))


def markdown_table(result: dict, variants: tuple[str, ...] | None = None) -> str:
    """The result as a Markdown table: nrms / leaks per grid (rows) and variant (columns)."""
    grids = result["grids"]
    names = variants or (tuple(grids[0]["variants"]) if grids else ())
    head = "| grid | probes | spacing | " + " | ".join(names) + " |"
    rows = [head, "|" + "---|" * (3 + len(names))]
    floor = result["floor"]
    rows.append(f"| floor: a probe 1 cm off each receiver | {result['receivers']} | | "
                + f"{floor['nrms']:.3f} / {floor['leaks']:.3f} |" + " |" * (len(names) - 1))
    for g in grids:
        rows.append(f"| {g['grid']} | {g['probes']} | {g['spacing']:.3g} | " + " | ".join(
            f"{g['variants'][v]['nrms']:.3f} / {g['variants'][v]['leaks']:.3f}" for v in names) + " |")
    return "\n".join(rows)


#: The variants the plot draws (the JSON holds them all).
PLOTTED = ("before", "mesh_default", "default", "default_one_tap", "default_no_depth", "ddgi")


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5), constrained_layout=True)
    # one line per layout family (the Cornell box's "i0.9" and "i0.99" grids), solid, dashed, ...
    families = list(dict.fromkeys(g["grid"].partition("_")[2] for g in result["grids"]))
    for k, v in enumerate(PLOTTED):
        if not (result["grids"] and v in result["grids"][0]["variants"]):
            continue
        for j, family in enumerate(families):
            rows = [g for g in result["grids"] if g["grid"].partition("_")[2] == family]
            ax.plot([g["spacing"] for g in rows], [g["variants"][v]["nrms"] for g in rows], "o" + ("-", "--", ":")[j % 3],
                    color=f"C{k}", label=v if j == 0 else None)
    ax.axhline(result["floor"]["nrms"], color="k", ls="--", label="floor (a probe at each receiver)")
    ax.axhline(1.5 * result["floor"]["nrms"], color="grey", ls=":", label="1.5 × floor")
    ax.set_xlabel("probe spacing (scene units)" + (f"; dashed: {families[1]}" if len(families) > 1 else ""))
    ax.set_ylabel("normalised RMS luminance error")
    ax.set_title(f"{result['scene']}: {result['receivers']} receivers against Mitsuba")
    ax.set_ylim(bottom=0)
    ax.legend()
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    main()
