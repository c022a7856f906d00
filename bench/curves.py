"""Speed versus accuracy, per benchmark scene: error against bake time for each knob, presets marked.

For each scene, a sweep of quality points (one curve per knob, `sweep()`): rays per probe (16 … 65536,
powers of 4, the path tracer with Russian roulette from bounce 5: meep's estimator), the same with
roulette from the first bounce (`min_bounces_rr` 1), max_bounces (0, 1, 2, 4, 8, 64 at 4096 rays),
target_error (adaptive rounds of 64 rays, cap 65536), and, where `Quality` has an `estimator` field,
the surface cache (`estimator: "cache"`: its cache built from all the bake's valid probes, as the
graph's cache stage does, and counted in the cost). Per point:

  probes   error against the scene's reference at its probes: per probe RMS_n |E − E_ref| / RMS_n E_ref
           (luminance irradiance from the SH at 64 normals, `reference_scene.probe_errors`), then the
           RMS and the 95th percentile over probes × seeds; the integrator's own estimate beside it
  surfaces the receiver benchmark's figures (`receivers.figures`: nrms of E(x, n) at visible surface
           points against Mitsuba) for the scene's receiver volume re-traced at this quality (same
           probes, same depth maps: only the SH changes), through the default sampler
  cost     rays cast per probe (every ray: shadow and cache rays included), CPU and wall milliseconds
           per probe on one core, for the benchmark probes and for the receiver volume (its hundreds
           of probes time a bake best); the machine is shared, so CPU time is the figure plotted

What rays cannot fix, measured apart (`decompose`): the reference's own noise; L2 truncation — a
probe's exact L2 irradiance against its exact full irradiance at the same normals (both from the same
65,536 uniform paths per probe plus the delta lights' exact arrival, so the noise cancels to first
order; it is not in the probe error, whose reference is L2 too); on surfaces the floor (a probe 1 cm
off each receiver, `receivers.floor`: truncation + noise) and interpolation (the volume over it).

Scenes and references (own error about 0.2% or under, RMS over probes: cornell 0.10%, mcguire 0.15%,
atrium 0.21%, sponza 0.18%):
  cornell  McGuire's Cornell box as the benches parse it (bench/cornell.py, area light), its 16
           free-air probes; Mitsuba
           (`reference_scene.py cornell --passes 2048`, bench/results/cornell_reference.npz)
  mcguire  the same OBJ through the loader users get (`worker.loaders`), 16 probes 2 cm off walls,
           floor and boxes (where a dense grid's probes sit); Mitsuba, rendered here when missing
  atrium   the sunlit atrium (examples/atrium, sun baked "indirect" as in the receiver bench, gradient
           sky), the valid probes of a 3 × 2 × 3 grid; our own bake at 2^20 rays (Mitsuba's reference
           here has no gradient sky nor sun disc), so this one measures noise, not bias
  sponza   the Dabrovic Sponza (66k triangles, local), its 25 probes by region; Mitsuba (cached); its
           surfaces are the receiver bench's scene, where the sun is baked "indirect"

Usage (one command per figure; heavy: niced, one at a time):
  nice -n 10 .venv/bin/python bench/curves.py --scene cornell [--seeds 2] [--curves rays,bounces]
  .venv/bin/python bench/curves.py --scene cornell --plot-only    # redraw and print from the JSON
  .venv/bin/python bench/curves.py --scene all --plot-only        # the README's four-scene figure
Writes bench/results/curves_<scene>.json and .png (rows of the curves measured are replaced).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import fields, replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import receivers  # noqa: E402
import reference_scene  # noqa: E402
from reference_scene import RESULTS, load_reference, probe_errors, reference_self_error  # noqa: E402

from lightprobes.sh import A_HAT, sh_basis  # noqa: E402
from lightprobes.volume import FLAG_VALID  # noqa: E402
from worker.integrator import BakeContext, _trace_paths, trace_probes  # noqa: E402
from worker.lighting import LUMINANCE  # noqa: E402
from worker.quality import PRESETS, Quality  # noqa: E402
from worker.sampling import probe_keys, spherical_fibonacci  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SCENE_NAMES = ("cornell", "mcguire", "atrium", "sponza")
RAYS = [16, 64, 256, 1024, 4096, 16384, 65536]
BOUNCES = [0, 1, 2, 4, 8, 64]
TARGETS = [0.04, 0.02, 0.01, 0.005, 0.0025]
#: The surface sweep stops here: beyond it the probe side's noise is far under the interpolation floor.
SURFACE_MAX_RAYS = 16384
#: Our own references: this many rays per probe, under a seed no sweep point uses.
OWN_REFERENCE_RAYS = 1 << 20
OWN_REFERENCE_SEED = 977
#: Uniform paths per probe for the L2-truncation figure.
TRUNCATION_PATHS = 65536
#: The receiver volume each scene's surface figures re-trace (a grid of the receiver bench).
SURFACE_GRID = {"cornell": "g10_i0.9", "mcguire": "g10_i0.99", "atrium": "s2", "sponza": "s3"}
MITSUBA_PASSES = 2048


def _quality(**kw) -> Quality:
    """Production with fields overridden; rounds follow the rays (≥ 4 rays a round)."""
    q = replace(PRESETS["production"], **kw)
    if "rounds" not in kw:
        q = replace(q, rounds=max(2, min(16, q.rays_per_probe // 4)))
    q.validate()
    return q


def has_estimator_option() -> bool:
    return "estimator" in {f.name for f in fields(Quality)}


def sweep() -> list[tuple[str, str, Quality]]:
    """(curve, label, quality) of every point; the presets are a curve of their own."""
    points = [("rays", f"{r}", _quality(rays_per_probe=r)) for r in RAYS]
    points += [("rr1", f"{r}", _quality(rays_per_probe=r, min_bounces_rr=1)) for r in RAYS[2:6]]
    points += [("bounces", f"b{b}", _quality(max_bounces=b)) for b in BOUNCES]
    points += [
        ("target_error", f"{t:g}", _quality(rays_per_probe=65536, rounds=1024, target_error=t))
        for t in TARGETS
    ]
    if has_estimator_option():  # the surface-cache estimator, where this checkout has it
        points += [("cache", f"{r}", _quality(rays_per_probe=r, estimator="cache")) for r in RAYS[2:6]]
    # `interior` is measured by bench/estimator_cache.py, whose cache is built over a whole grid as a
    # bake builds it; here it would be built from the benchmark's few probes alone
    points += [("preset", name, q) for name, q in PRESETS.items() if q.estimator != "cache"]
    return points


# --- scenes -----------------------------------------------------------------------------------------


def load_probe_scene(name: str):
    """(scene for the probes, positions (P, 3), region per probe)."""
    if name == "cornell":
        scene, _, _ = reference_scene.cornell_regions_scene()
        positions, regions, *_ = load_reference("cornell")
        return scene, positions, regions
    if name == "mcguire":
        from worker.loaders import load_scene_file

        scene = load_scene_file(ROOT / "examples" / "cornell-box" / "CornellBox-Original.obj")
        truth = np.load(RESULTS / "receivers_cornell_truth.npz")
        # every 128th receiver of the committed set (area-uniform on visible sides), lifted 2 cm off it
        pick = np.arange(0, len(truth["points"]), 128)[:16]
        return scene, truth["points"][pick] + 0.02 * truth["normals"][pick], ["near_surface"] * len(pick)
    if name == "atrium":
        from lightprobes.layout import grid
        from worker.classify import classify_probes
        from worker.tracer import Tracer

        scene, _ = receivers.load_scene("atrium")
        lo, hi = scene.bounds
        layout = grid(lo + 0.1 * (hi - lo), hi - 0.1 * (hi - lo), resolution=(2, 1, 2))
        cls = classify_probes(Tracer(scene.vertices, scene.faces), layout.positions)
        valid = (cls.flags & FLAG_VALID) != 0
        return scene, cls.positions[valid], ["court"] * int(valid.sum())
    if name == "sponza":
        scene, _, _ = reference_scene.sponza_scene()
        positions, regions, *_ = load_reference("sponza")
        return scene, positions, regions
    raise SystemExit(f"--scene: unknown scene {name!r}; choose from {SCENE_NAMES}")


def reference(name: str, scene, positions: np.ndarray, ctx) -> dict:
    """{sh (P, 9, 3), self_error (P,), kind, detail}: cached under bench/results, made when missing."""
    path = reference_scene.result_path(name)
    if name == "atrium":
        if not path.exists():
            t0 = time.perf_counter()
            q = replace(
                PRESETS["reference"], rays_per_probe=OWN_REFERENCE_RAYS, rounds=256, seed=OWN_REFERENCE_SEED
            )
            sh, err = trace_probes(ctx, positions, np.arange(len(positions)), q)
            np.savez_compressed(
                path,
                positions=positions,
                sh=sh,
                error=err,
                rays=OWN_REFERENCE_RAYS,
                seconds=time.perf_counter() - t0,
            )
        data = np.load(path)
        if not np.allclose(data["positions"], positions):
            raise SystemExit(f"{path}: made at other probes; delete it to redo")
        return {
            "sh": data["sh"],
            "self_error": data["error"],
            "kind": "probebake",
            "detail": f"{int(data['rays'])} rays per probe, seed {OWN_REFERENCE_SEED}",
        }
    if name == "mcguire" and not path.exists():

        def save(sh, groups, done, variant, seconds):
            np.savez_compressed(
                path,
                positions=positions,
                regions=np.array(["near_surface"] * len(positions)),
                sh=sh,
                groups=groups,
                passes=np.array(done),
                variant=np.array(variant),
                seconds=np.array(seconds),
            )

        reference_scene.render(scene, name, positions, MITSUBA_PASSES, 16, save)
    ref_positions, _, sh, groups, passes = load_reference(name)
    if not np.allclose(ref_positions, positions):
        raise SystemExit(f"{path}: made at other probes; delete it to redo")
    paths = passes * reference_scene.H * reference_scene.W
    return {
        "sh": sh,
        "self_error": reference_self_error(groups),
        "kind": "mitsuba",
        "detail": f"{passes} passes, {paths} paths per probe",
    }


def surface_bench(name: str):
    """(scene, volume, truth dict: points, normals, irradiance, stderr and the production floor's
    irradiance at its admissible receivers) of the receiver benchmark, or None without its truth."""
    base = "cornell" if name == "mcguire" else name
    if not (RESULTS / f"receivers_{base}_truth.npz").exists():
        return None
    scene, grids = receivers.load_scene(base)
    tag = SURFACE_GRID[name]
    from lightprobes.layout import grid

    for g_tag, low, high, spacing, per_axis in grids:
        if g_tag == tag:
            layout = (
                grid(low, high, resolution=[per_axis - 1] * 3)
                if spacing is None
                else grid(low, high, spacing=spacing)
            )
            spec = {"min": low.tolist(), "max": high.tolist(), "resolution": list(layout.grid_shape)}
            volume = receivers.baked(base, scene, layout, tag, PRESETS["production"], spec)
            break
    else:
        raise SystemExit(f"receiver grid {tag!r} not in bench/receivers.py")
    data = dict(np.load(RESULTS / f"receivers_{base}_truth.npz"))
    # the receiver bench's own admissible set (no crevices, nothing inside a closed mesh)
    keep = receivers.admissible(scene, data["points"], data["normals"])
    floor_e = receivers.floor(base, scene, data["points"], data["normals"], PRESETS["production"])[keep]
    return scene, volume, {**{k: v[keep] for k, v in data.items()}, "floor": floor_e}


# --- measurement ------------------------------------------------------------------------------------


def bake_sh(ctx, positions: np.ndarray, valid: np.ndarray, quality: Quality):
    """(sh (V, 9, 3), error (V,)) of the valid probes as a bake traces them: probe i keeps its layout
    index (its random numbers), and the cache estimator first builds its cache from every valid probe
    (what the graph's cache stage does)."""
    idx = np.flatnonzero(valid)
    cache = None
    if getattr(quality, "estimator", "path") == "cache":
        from worker.cache import build_cache

        cache = build_cache(ctx, positions, valid, quality)
    return trace_probes(ctx, positions[idx], idx, quality, cache)


def estimate(ctx, positions: np.ndarray, quality: Quality):
    """(sh (P, 9, 3), error (P,), rays cast, cpu s, wall s) of one bake of these probes at `quality`."""
    r0, c0, w0 = ctx.tracer.rays_traced, time.process_time(), time.perf_counter()
    sh, err = bake_sh(ctx, positions, np.ones(len(positions), bool), quality)
    return sh, err, ctx.tracer.rays_traced - r0, time.process_time() - c0, time.perf_counter() - w0


def probe_figures(shs, ests, ref: dict) -> dict:
    err = np.array([probe_errors(s, ref["sh"]) for s in shs])  # (S, P)
    true2 = np.maximum(err**2 - ref["self_error"][None] ** 2, 0.0)
    return {
        "rms": float(np.sqrt((err**2).mean())),
        "p95": float(np.percentile(err, 95)),
        "rms_less_reference_noise": float(np.sqrt(true2.mean())),
        "estimated_rms": float(np.sqrt((np.asarray(ests) ** 2).mean())),
    }


def surface_figures(ctx_s, surf, quality: Quality) -> tuple[dict, float, float, float]:
    """(figures, rays cast, cpu s, wall s) of the receiver volume re-traced at `quality`."""
    _, volume, truth = surf
    valid = np.flatnonzero((volume.probe_flags & FLAG_VALID) != 0)
    r0, c0, w0 = ctx_s.tracer.rays_traced, time.process_time(), time.perf_counter()
    sh, _ = bake_sh(
        ctx_s, volume.probe_positions.astype(np.float64), (volume.probe_flags & FLAG_VALID) != 0, quality
    )
    cost = (ctx_s.tracer.rays_traced - r0, time.process_time() - c0, time.perf_counter() - w0)
    probe_sh = volume.probe_sh.copy()
    probe_sh[valid] = sh.astype(np.float32)
    traced = replace(volume, probe_sh=probe_sh)
    s = receivers.sample(traced, truth["points"], truth["normals"], **receivers.VARIANTS["default"])
    f = receivers.figures(
        s.irradiance, truth["irradiance"], np.zeros(len(truth["points"]), int), [], truth["stderr"]
    )
    f.pop("parts")
    return f, *cost


def l2_truncation(ctx, positions: np.ndarray, paths: int = TRUNCATION_PATHS) -> np.ndarray:
    """Per probe RMS_n |E_L2 − E| / RMS_n E (luminance, the 64 error normals): what no ray count fixes.

    Both from the same uniform paths (a spherical Fibonacci set, p = 1/4π, no light sampling at the
    probe) plus the exact arrival of delta lights baked "all"; a sun's disc is taken as its centre."""
    normals = reference_scene.NORMALS
    p = len(positions)
    dirs = spherical_fibonacci(paths)
    out = np.zeros(p)
    quality = PRESETS["production"]
    for i in range(p):
        origins = np.repeat(positions[i : i + 1], paths, axis=0)
        keys = np.repeat(probe_keys(OWN_REFERENCE_SEED + 1, np.array([i])), paths)
        radiance = (
            _trace_paths(
                ctx,
                origins,
                dirs,
                keys,
                np.arange(paths, dtype=np.uint64),
                np.zeros(paths, np.int64),
                None,
                np.ones(1),  # n p_dir: unused without light samples at the probe
                0,
                0,
                quality,
            )
            @ LUMINANCE
        )
        w = 4 * np.pi / paths
        sh = w * (sh_basis(dirs) * radiance[:, None]).sum(0)  # (9,)
        full = w * (np.maximum(normals @ dirs.T, 0.0) * radiance[None]).sum(1)  # (M,)
        for to, e in _delta_arrivals(ctx, positions[i]):
            sh = sh + sh_basis(to) * e
            full = full + np.maximum(normals @ to, 0.0) * e
        l2 = (sh_basis(normals) * A_HAT) @ sh
        out[i] = np.sqrt(((l2 - full) ** 2).mean() / max((full**2).mean(), 1e-300))
    return out


def _delta_arrivals(ctx, position: np.ndarray):
    """(unit direction to the light, luminance irradiance it brings at normal incidence) of each delta
    light baked "all" that the probe sees."""
    tracer, pl, dl = ctx.tracer, ctx.punctual, ctx.directional
    o = position[None]
    for s in np.flatnonzero(dl.direct).tolist():
        w = dl.to_light[s][None]
        if not tracer.occluded(o, w, np.array([np.inf]))[0]:
            yield w[0], float(dl.irradiance[s] @ LUMINANCE)
    for light in np.flatnonzero(pl.direct).tolist():
        to = pl.position[light] - position
        dist = float(np.linalg.norm(to))
        if dist <= 0:
            continue
        w = (to / dist)[None]
        if not tracer.occluded(o, w, np.array([max(dist - tracer.shadow_shorten, 0.0)]))[0]:
            yield w[0], float(pl.radiant_intensity(light, -w, np.array([dist]))[0] @ LUMINANCE) / dist**2


def slope(rows: list[dict], key: str = "probes") -> float | None:
    """Least-squares slope of log error against log rays per probe along the `rays` curve, from 256 rays
    on (fewer rays are not yet in the asymptotic regime). At the probes the reference's own noise is
    taken out in quadrature first; on surfaces the error is the nrms, floor and all (so a slope near 0
    says rays no longer help)."""
    figure = "nrms" if key == "surfaces" else "rms_less_reference_noise"
    pts = [
        (r["quality"]["rays_per_probe"], r[key][figure])
        for r in rows
        if r["curve"] == "rays" and r.get(key) and r["quality"]["rays_per_probe"] >= 256
    ]
    if len(pts) < 2:
        return None
    x, y = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
    return float(np.polyfit(x, y, 1)[0])


# --- the run ----------------------------------------------------------------------------------------


def result_path(name: str) -> Path:
    return RESULTS / f"curves_{name}.json"


def run(name: str, seeds: int, curves: set[str] | None, surfaces: bool) -> dict:
    scene, positions, regions = load_probe_scene(name)
    ctx = BakeContext.from_scene(scene)
    trace_probes(ctx, positions[:1], np.arange(1), _quality(rays_per_probe=64))  # compiled kernels warm
    ref = reference(name, scene, positions, ctx)
    print(
        f"{name}: {scene.triangle_count} triangles, {len(positions)} probes; reference {ref['kind']} "
        f"({ref['detail']}), own error RMS {np.sqrt((ref['self_error'] ** 2).mean()):.3%}, "
        f"max {ref['self_error'].max():.3%}",
        flush=True,
    )
    old = json.loads(result_path(name).read_text()) if result_path(name).exists() else {}
    surf = surface_bench(name) if surfaces else None
    ctx_s = None
    if surf is not None:
        ctx_s = ctx if surf[0].sha256 == scene.sha256 else BakeContext.from_scene(surf[0])
        trace_probes(ctx_s, positions[:1], np.arange(1), _quality(rays_per_probe=64))

    # the curves measured now; other rows of the JSON are kept
    measuring = curves if curves is not None else {c for c, _, _ in sweep()}
    rows = [r for r in old.get("rows", []) if r["curve"] not in measuring]
    done: dict[str, dict] = {}
    for curve, label, quality in sweep():
        if curve not in measuring:
            continue
        key = json.dumps(quality.to_dict(), sort_keys=True)
        if key in done:  # a preset that is also a sweep point: measured once
            rows.append({**done[key], "curve": curve, "label": label})
            continue
        shs, ests, rays, cpu, wall = [], [], 0, 0.0, 0.0
        for seed in range(seeds):
            sh, err, r, c, w = estimate(ctx, positions, replace(quality, seed=seed))
            shs.append(sh)
            ests.append(err)
            rays, cpu, wall = rays + r, cpu + c, wall + w
        per = seeds * len(positions)
        row = {
            "curve": curve,
            "label": label,
            "quality": quality.to_dict(),
            "rays_cast_per_probe": round(rays / per),
            "cpu_ms_per_probe": 1e3 * cpu / per,
            "wall_ms_per_probe": 1e3 * wall / per,
            "probes": probe_figures(shs, ests, ref),
            "surfaces": None,
        }
        if surf is not None and quality.rays_per_probe <= SURFACE_MAX_RAYS and curve != "target_error":
            f, s_rays, s_cpu, s_wall = surface_figures(ctx_s, surf, quality)
            n_valid = int(((surf[1].probe_flags & FLAG_VALID) != 0).sum())
            row["surfaces"] = f
            row["surface_cost"] = {
                "probes": n_valid,
                "rays_cast_per_probe": round(s_rays / n_valid),
                "cpu_ms_per_probe": 1e3 * s_cpu / n_valid,
                "wall_ms_per_probe": 1e3 * s_wall / n_valid,
            }
        done[key] = row
        rows.append(row)
        print_row(row)

    result = {
        "scene": name,
        "triangles": int(scene.triangle_count),
        "probes": len(positions),
        "regions": sorted(set(regions)),
        "seeds": seeds,
        "reference": {
            "kind": ref["kind"],
            "detail": ref["detail"],
            "self_error_rms": float(np.sqrt((ref["self_error"] ** 2).mean())),
            "self_error_max": float(ref["self_error"].max()),
        },
        "surface_grid": SURFACE_GRID[name] if surf is not None else None,
        "decomposition": old.get("decomposition", {}),
        "rows": rows,
        "machine": f"{os.cpu_count()} cores shared, one thread (OMP/NUMBA_NUM_THREADS=1), niced",
    }
    if curves is None or "decomposition" in curves or not result["decomposition"]:
        result["decomposition"] = decompose(ctx, positions, surf)
    return result


def decompose(ctx, positions, surf) -> dict:
    """What rays cannot fix: L2 truncation at the probes; on surfaces the floor and the volume."""
    t = l2_truncation(ctx, positions)
    out = {
        "l2_truncation_at_probes": {
            "rms": float(np.sqrt((t**2).mean())),
            "p95": float(np.percentile(t, 95)),
            "max": float(t.max()),
            "paths_per_probe": TRUNCATION_PATHS,
        }
    }
    print(f"L2 truncation at the probes: RMS {out['l2_truncation_at_probes']['rms']:.2%}, max {t.max():.2%}")
    if surf is not None:
        _, volume, truth = surf
        e = truth["floor"]
        f = receivers.figures(e, truth["irradiance"], np.zeros(len(e), int), [], truth["stderr"])
        f.pop("parts")
        v = receivers.sample(volume, truth["points"], truth["normals"], **receivers.VARIANTS["default"])
        g = receivers.figures(v.irradiance, truth["irradiance"], np.zeros(len(e), int), [], truth["stderr"])
        g.pop("parts")
        out["surfaces"] = {
            "receivers": len(e),
            "floor_production": f,
            "volume_production": g,
            # in quadrature: what the volume adds over a probe at each receiver
            "interpolation_nrms": float(np.sqrt(max(g["nrms"] ** 2 - f["nrms"] ** 2, 0.0))),
        }
        print(
            f"surfaces: floor (probe 1 cm off) nrms {f['nrms']:.3f}, volume {g['nrms']:.3f}, "
            f"interpolation {out['surfaces']['interpolation_nrms']:.3f}"
        )
    return out


def print_row(row: dict) -> None:
    p = row["probes"]
    s = row["surfaces"]
    surf = f"  surfaces nrms {s['nrms']:.3f}" if s else ""
    print(
        f"{row['curve']:12s} {row['label']:>10s}  rays cast {row['rays_cast_per_probe']:8d}  "
        f"{row['cpu_ms_per_probe']:8.2f} ms  probes RMS {p['rms']:.2%} p95 {p['p95']:.2%} "
        f"(est {p['estimated_rms']:.2%}){surf}",
        flush=True,
    )


# --- plots ------------------------------------------------------------------------------------------

STYLE = {
    "rays": ("o-", "C0", "rays per probe (path tracer, roulette from bounce 5)"),
    "rr1": ("s--", "C1", "rays, roulette from bounce 1"),
    "bounces": ("^-", "C2", "max_bounces at 4096 rays"),
    "target_error": ("d-", "C3", "target_error (cap 65536)"),
    "cache": ("*-", "C4", "surface cache estimator"),
}


def _axes(ax, result: dict, key: str, legend: bool) -> None:
    from matplotlib.ticker import FuncFormatter

    rows = result["rows"]
    for curve, (fmt, colour, label) in STYLE.items():
        sel = [r for r in rows if r["curve"] == curve and r.get(key)]
        if not sel:
            continue
        cost = "surface_cost" if key == "surfaces" else None
        xs = [(r[cost] if cost else r)["cpu_ms_per_probe"] for r in sel]
        ys = [100 * r[key]["nrms" if key == "surfaces" else "rms"] for r in sel]
        ax.loglog(xs, ys, fmt, color=colour, ms=4, lw=1, label=label)
        if curve in ("rays", "bounces", "target_error"):
            for x, y, r in zip(xs, ys, sel, strict=True):
                ax.annotate(
                    r["label"], (x, y), textcoords="offset points", xytext=(3, 3), fontsize=6, color=colour
                )
    for r in rows:
        if r["curve"] == "preset" and r.get(key):
            x = (r["surface_cost"] if key == "surfaces" else r)["cpu_ms_per_probe"]
            y = 100 * r[key]["nrms" if key == "surfaces" else "rms"]
            ax.scatter([x], [y], marker="*", s=90, color="k", zorder=5)
            ax.annotate(
                r["label"], (x, y), textcoords="offset points", xytext=(4, -10), fontsize=7, weight="bold"
            )
    dec = result.get("decomposition", {})
    limits = []  # (fraction, colour, line style, label) of what rays cannot fix
    if key == "probes":
        limits.append((result["reference"]["self_error_rms"], "grey", ":", "reference's own error"))
        if "l2_truncation_at_probes" in dec:
            limits.append(
                (dec["l2_truncation_at_probes"]["rms"], "C5", "--", "L2 truncation (not in this error)")
            )
        ax.set_ylabel("RMS error at probes vs reference (%)")
    else:
        if "surfaces" in dec:
            floor = dec["surfaces"]["floor_production"]["nrms"]
            limits.append((floor, "k", "--", "floor: a probe 1 cm off each receiver"))
        ax.set_ylabel("surface nrms vs Mitsuba (%)")
    for value, colour, style, label in limits:
        ax.axhline(100 * value, color=colour, ls=style, lw=1, label=label)
    ax.set_xlabel("CPU ms per probe (one core)")
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    ax.yaxis.set_minor_formatter(FuncFormatter(lambda v, _: f"{v:g}" if str(v)[0] in "25" else ""))
    ax.grid(True, which="major", lw=0.3)
    if legend:
        ax.legend(fontsize=6, loc="lower left")


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    has_surfaces = any(r.get("surfaces") for r in result["rows"])
    fig, axes = plt.subplots(
        1,
        2 if has_surfaces else 1,
        figsize=(11 if has_surfaces else 6, 4.4),
        constrained_layout=True,
        squeeze=False,
    )
    _axes(axes[0, 0], result, "probes", True)
    axes[0, 0].set_title(
        f"{result['scene']}: at {result['probes']} probes ({result['reference']['kind']} reference)",
        fontsize=9,
    )
    if has_surfaces:
        _axes(axes[0, 1], result, "surfaces", True)
        axes[0, 1].set_title(
            f"{result['scene']}: on surfaces (receiver grid {result['surface_grid']})", fontsize=9
        )
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_all(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(
        2, len(results), figsize=(3.6 * len(results), 6.6), constrained_layout=True, squeeze=False
    )
    for k, result in enumerate(results):
        _axes(axes[0, k], result, "probes", False)
        axes[0, k].set_title(f"{result['scene']} ({result['triangles']} triangles): at probes", fontsize=8)
        _axes(axes[1, k], result, "surfaces", False)
        axes[1, k].set_title(f"{result['scene']}: on surfaces", fontsize=8)
    legend: dict = {}
    for ax in axes.ravel():
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            legend.setdefault(label, handle)
    fig.legend(
        legend.values(),
        legend.keys(),
        loc="outside lower center",
        ncol=4 if len(results) > 2 else 2,
        fontsize=7,
    )
    fig.savefig(path, dpi=80)
    plt.close(fig)


def markdown(result: dict) -> str:
    """The presets' rows as the Markdown table docs/quality.md quotes."""
    lines = [
        f"**{result['scene']}** ({result['triangles']} triangles, {result['probes']} probes, reference "
        f"{result['reference']['kind']}: {result['reference']['detail']}, own error "
        f"{result['reference']['self_error_rms']:.2%})",
        "",
        "| preset | rays / probe | rays cast / probe | CPU ms / probe | probes RMS | probes p95 | surfaces nrms |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        if r["curve"] != "preset":
            continue
        s = r.get("surfaces")
        lines.append(
            f"| {r['label']} | {r['quality']['rays_per_probe']} | {r['rays_cast_per_probe']:,} | "
            f"{r['cpu_ms_per_probe']:.2f} | {r['probes']['rms']:.2%} | {r['probes']['p95']:.2%} | "
            f"{'%.1f%%' % (100 * s['nrms']) if s else '—'} |"
        )
    return "\n".join(lines)


def summary(results: list[dict]) -> str:
    """One row per scene: what rays fix (the slope, production's noise) and what they cannot."""
    lines = [
        "| scene | reference (own error) | slope of error vs rays | production at probes | L2 truncation at probes "
        "| surface floor (probe 1 cm off) | volume on surfaces (production) | interpolation |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        prod = next(x for x in r["rows"] if x["curve"] == "preset" and x["label"] == "production")
        dec = r.get("decomposition", {})
        t = dec.get("l2_truncation_at_probes", {})
        srf = dec.get("surfaces")
        s = slope(r["rows"])
        slope_text = f"{s:.2f}" if s is not None else "—"
        lines.append(
            f"| {r['scene']} | {r['reference']['kind']} ({r['reference']['self_error_rms']:.2%}) | "
            f"{slope_text} | {prod['probes']['rms']:.2%} | "
            f"{t['rms']:.1%} (max {t['max']:.1%}) | "
            + (
                f"{srf['floor_production']['nrms']:.1%} | {srf['volume_production']['nrms']:.1%} | "
                f"{srf['interpolation_nrms']:.1%} |"
                if srf
                else "— | — | — |"
            )
        )
    return "\n".join(lines)


def report(result: dict) -> None:
    for r in result["rows"]:
        print_row(r)
    s = slope(result["rows"])
    print(f"slope of probe error against rays: {s:.3f}" if s is not None else "slope: too few points")
    s2 = slope(result["rows"], "surfaces")
    if s2 is not None:
        print(f"slope of surface error against rays: {s2:.3f}")
    print(markdown(result))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", required=True, choices=(*SCENE_NAMES, "all"))
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument(
        "--curves",
        default=None,
        help="comma-separated curves to (re)measure: rays, rr1, bounces, target_error, cache, "
        "preset, decomposition (default: all); other rows of the JSON are kept",
    )
    parser.add_argument("--no-surfaces", action="store_true", help="skip the receiver benchmark")
    parser.add_argument("--plot-only", action="store_true", help="redraw and print from the committed JSON")
    args = parser.parse_args()
    if args.scene == "all":
        if not args.plot_only:
            sys.exit("--scene all draws the combined figure from the four JSONs: add --plot-only")
        results = [json.loads(result_path(n).read_text()) for n in SCENE_NAMES if result_path(n).exists()]
        plot_all(results, RESULTS / "curves_all.png")
        for result in results:
            print(markdown(result) + "\n")
        print(summary(results))
        print(f"wrote {RESULTS / 'curves_all.png'}")
        return
    if args.plot_only:
        result = json.loads(result_path(args.scene).read_text())
    else:
        curves = set(args.curves.split(",")) if args.curves else None
        result = run(args.scene, args.seeds, curves, not args.no_surfaces)
        result["slope_probe_error_vs_rays"] = slope(result["rows"])
        result["slope_surface_error_vs_rays"] = slope(result["rows"], "surfaces")
        result_path(args.scene).write_text(json.dumps(result, indent=1) + "\n")
    report(result)
    plot(result, RESULTS / f"curves_{args.scene}.png")
    print(f"wrote {result_path(args.scene)} and curves_{args.scene}.png")


if __name__ == "__main__":
    main()
