"""An independent reference for the Cornell box with Mitsuba 3, and how far each preset is from it.

Mitsuba path-traces the same triangles (`bench/cornell.py` parses the shipped OBJ itself). For each
probe, a latitude-longitude map of incoming radiance (H × W texels, one jittered direction per texel per
pass, uniform in solid angle within the texel) is projected to SH: c_i = Σ L(ω) Y_i(ω) Ω_texel / passes,
with Y evaluated at the sampled direction, so the projection has no discretisation error. The
reference's own standard error is estimated from the spread between groups of passes.

Compared on SH, as irradiance rebuilt from it over 64 normals (not against the true E(n): L2
truncation alone is far off for normals facing away from a small light). Figures printed:

  rms_probe    RMS over probes of (RMS_n |E − E_ref| / RMS_n E_ref), luminance: the headline figure
  rms_rel_lit  RMS over probes × normals of (E − E_ref)/E_ref where E_ref ≥ 10% of the probe's mean
  rms_rel      the same over every normal; dominated by normals facing away from the light, where the
               L2 reconstruction of the reference itself is near zero or negative

Usage: .venv/bin/python bench/reference_mitsuba.py [--probes 16] [--passes 768] [--fresh]
Needs `pip install -e .[bench]` (Mitsuba 3); uses `llvm_ad_rgb` when an LLVM library is found (DRJIT_LIBLLVM_PATH or a
system libLLVM), else `scalar_rgb` (slow). The reference is cached in bench/out/.
"""

from __future__ import annotations

import argparse
import glob
import os
import re
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from cornell import cornell_probes, cornell_scene  # noqa: E402

from lightprobes.sh import A_HAT, sh_basis  # noqa: E402
from worker.integrator import BakeContext, trace_probes  # noqa: E402
from worker.lighting import LUMINANCE  # noqa: E402
from worker.quality import PRESETS  # noqa: E402
from worker.sampling import spherical_fibonacci  # noqa: E402

OUT = Path(__file__).resolve().parent / "out"
NORMALS = spherical_fibonacci(64)
GROUPS = 8


def _pick_variant(mi) -> str:
    if "DRJIT_LIBLLVM_PATH" not in os.environ:
        # drjit needs a recent LLVM (19 works here; 14 and 15 fail to select AVX-512 code).
        found = glob.glob("/usr/lib/x86_64-linux-gnu/libLLVM*.so*") + glob.glob(
            "/usr/lib/llvm-*/lib/libLLVM*.so*"
        )
        versions = [(int(m.group(1)), f) for f in found if (m := re.search(r"LLVM[-.]?(?:so\.)?(\d+)", f))]
        if versions and max(versions)[0] >= 16:
            os.environ["DRJIT_LIBLLVM_PATH"] = max(versions)[1]
    try:
        mi.set_variant("llvm_ad_rgb")
        return "llvm_ad_rgb"
    except Exception:  # no usable LLVM: the scalar variant needs nothing else
        mi.set_variant("scalar_rgb")
        return "scalar_rgb"


def mitsuba_scene(mi, scene):
    """The same triangles and materials as a Mitsuba scene dict (one PLY per material)."""
    folder = OUT / "mitsuba_cornell"
    folder.mkdir(parents=True, exist_ok=True)
    d = {"type": "scene", "integrator": {"type": "path", "max_depth": -1}}
    for k, m in enumerate(scene.materials):
        f = scene.faces[scene.face_material == k]
        used, inverse = np.unique(f, return_inverse=True)
        v, ff = scene.vertices[used], inverse.reshape(-1, 3)
        path = folder / f"{m.name}.ply"
        lines = [
            "ply",
            "format ascii 1.0",
            f"element vertex {len(v)}",
            "property float x",
            "property float y",
            "property float z",
            f"element face {len(ff)}",
            "property list uchar int vertex_indices",
            "end_header",
        ]
        lines += [f"{x[0]:.9g} {x[1]:.9g} {x[2]:.9g}" for x in v] + [f"3 {t[0]} {t[1]} {t[2]}" for t in ff]
        path.write_text("\n".join(lines) + "\n")
        diffuse = {"type": "diffuse", "reflectance": {"type": "rgb", "value": m.albedo.tolist()}}
        shape = {
            "type": "ply",
            "filename": str(path),
            "face_normals": True,
            "bsdf": {"type": "twosided", "b": diffuse} if m.double_sided else diffuse,
        }
        if np.any(m.emission > 0):
            shape["emitter"] = {"type": "area", "radiance": {"type": "rgb", "value": m.emission.tolist()}}
        d[m.name] = shape
    return mi.load_dict(d)


def latlong_samples(rng, h: int, w: int):
    """One direction per texel, uniform in solid angle within it: dirs (h·w, 3), texel solid angle (h·w,)."""
    i, j = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    c0, c1 = np.cos(np.pi * i / h), np.cos(np.pi * (i + 1) / h)
    u = rng.random((2, h, w))
    z = c0 + (c1 - c0) * u[0]
    phi = 2 * np.pi * (j + u[1]) / w
    r = np.sqrt(np.maximum(0, 1 - z * z))
    dirs = np.stack([r * np.cos(phi), z, r * np.sin(phi)], -1).reshape(-1, 3)  # +Y is the pole
    omega = ((c0 - c1) * 2 * np.pi / w).reshape(-1)
    return dirs, omega


def render_reference(probes: np.ndarray, passes: int, h: int = 48, w: int = 96, seed: int = 1):
    import mitsuba as mi

    variant = _pick_variant(mi)
    scene = mitsuba_scene(mi, cornell_scene())
    integrator = scene.integrator()
    rng = np.random.default_rng(seed)
    p = len(probes)
    groups = np.zeros((GROUPS, p, 9, 3))
    t0 = time.perf_counter()
    for k in range(passes):
        dirs, omega = latlong_samples(rng, h, w)
        n = len(dirs)
        o = np.repeat(probes, n, axis=0).astype(np.float32)
        d = np.tile(dirs, (p, 1)).astype(np.float32)
        sampler = mi.load_dict({"type": "independent", "sample_count": 1})
        sampler.seed(seed * 100003 + k, len(o))
        ray = mi.Ray3f(o=mi.Point3f(o[:, 0], o[:, 1], o[:, 2]), d=mi.Vector3f(d[:, 0], d[:, 1], d[:, 2]))
        radiance, _, _ = integrator.sample(scene, sampler, ray)
        radiance = np.array(radiance, dtype=np.float64)
        radiance = radiance.T if radiance.shape[0] == 3 and radiance.shape[-1] != 3 else radiance
        radiance = radiance.reshape(p, n, 3)
        basis = sh_basis(dirs) * omega[:, None]  # (n, 9)
        groups[k % GROUPS] += np.einsum("ni,pnc->pic", basis, radiance)
        if k % 32 == 31:
            print(f"  pass {k + 1}/{passes}  {time.perf_counter() - t0:.0f} s", flush=True)
    per_group = passes / GROUPS
    sh = groups.sum(0) / passes
    group_mean = groups / per_group
    return sh, group_mean, variant, time.perf_counter() - t0, p * h * w * passes


def irradiance_lum(sh: np.ndarray) -> np.ndarray:
    """(P, 9, 3) → (P, 64) luminance irradiance at the fixed normals."""
    return np.einsum("mi,pic,c->pm", sh_basis(NORMALS) * A_HAT, sh, LUMINANCE)


def errors(sh: np.ndarray, ref: np.ndarray) -> tuple[float, float, float]:
    """(rms_probe, rms_rel_lit, rms_rel) of SH (P, 9, 3) against the reference (P, 9, 3); see the
    module docstring. rms_rel_lit leaves out normals whose reference irradiance is under 10% of the
    probe's mean: L2 ringing takes those to zero or below, where a ratio means nothing."""
    e, r = irradiance_lum(sh), irradiance_lum(ref)
    per_probe = np.sqrt(((e - r) ** 2).mean(1) / (r**2).mean(1))
    rel = (e - r) / r
    lit = r >= 0.1 * r.mean(axis=1, keepdims=True)
    return (
        float(np.sqrt((per_probe**2).mean())),
        float(np.sqrt((rel[lit] ** 2).mean())),
        float(np.sqrt((rel**2).mean())),
    )


def uniform_baseline(probes: np.ndarray, rays: int, seed: int = 5) -> np.ndarray:
    """The plain estimator: `rays` uniform random directions per probe, radiance by Mitsuba."""
    import mitsuba as mi

    _pick_variant(mi)
    scene = mitsuba_scene(mi, cornell_scene())
    rng = np.random.default_rng(seed)
    p = len(probes)
    z = 1 - 2 * rng.random((p, rays))
    phi = 2 * np.pi * rng.random((p, rays))
    r = np.sqrt(1 - z * z)
    dirs = np.stack([r * np.cos(phi), r * np.sin(phi), z], -1).reshape(-1, 3)
    o = np.repeat(probes, rays, axis=0).astype(np.float32)
    d = dirs.astype(np.float32)
    sampler = mi.load_dict({"type": "independent", "sample_count": 1})
    sampler.seed(seed, len(o))
    ray = mi.Ray3f(o=mi.Point3f(o[:, 0], o[:, 1], o[:, 2]), d=mi.Vector3f(d[:, 0], d[:, 1], d[:, 2]))
    radiance, _, _ = scene.integrator().sample(scene, sampler, ray)
    radiance = np.array(radiance, dtype=np.float64)
    radiance = radiance.T if radiance.shape[0] == 3 and radiance.shape[-1] != 3 else radiance
    basis = sh_basis(dirs) * (4 * np.pi / rays)
    return np.einsum("ni,nc->ni c".replace(" ", ""), basis, radiance).reshape(p, rays, 9, 3).sum(1)


def load_or_render(probes: int, passes: int, fresh: bool):
    path = OUT / f"reference_cornell_p{probes}_n{passes}.npz"
    if path.exists() and not fresh:
        data = np.load(path)
        print(f"reference: cached {path.name}")
        return data["positions"], data["sh"], data["groups"]
    positions = cornell_probes(probes)
    print(f"reference: rendering {probes} probes × {passes} passes with Mitsuba ...", flush=True)
    sh, groups, variant, seconds, samples = render_reference(positions, passes)
    print(f"reference: {variant}, {samples / 1e6:.1f} M paths in {seconds:.0f} s")
    OUT.mkdir(exist_ok=True)
    np.savez(path, positions=positions, sh=sh, groups=groups)
    return positions, sh, groups


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--probes", type=int, default=16)
    parser.add_argument("--passes", type=int, default=768)
    parser.add_argument("--fresh", action="store_true")
    parser.add_argument("--presets", default="preview,draft,production,reference")
    args = parser.parse_args()

    positions, ref, groups = load_or_render(args.probes, args.passes, args.fresh)
    # The reference's own error: spread of its pass groups around their mean, over √GROUPS.
    spread = np.array([errors(g, ref)[0] for g in groups])
    ref_err = float(np.sqrt((spread**2).mean() / (GROUPS - 1)))
    print(f"reference own error (rms_probe): {ref_err:.5f}")

    def row(name: str, rays: int, figures, extra: str = "") -> None:
        print(
            f"{name:24s} rays {rays:6d}  rms_probe {figures[0]:.4f}  rms_rel_lit {figures[1]:.4f}  "
            f"rms_rel {figures[2]:.4f}{extra}",
            flush=True,
        )

    row("uniform (Mitsuba L)", 4096, errors(uniform_baseline(positions, 4096), ref))
    ctx = BakeContext.from_scene(cornell_scene())
    rows = []
    for name in args.presets.split(","):
        quality = PRESETS[name]
        trace_probes(ctx, positions[:1], np.arange(1), quality)  # compiled kernels warm
        t0 = time.process_time()
        sh, est = trace_probes(ctx, positions, np.arange(len(positions)), quality)
        seconds = time.process_time() - t0
        figures = errors(sh, ref)
        estimated = float(np.sqrt((est**2).mean()))
        rows.append((name, quality.rays_per_probe, *figures, estimated, seconds / len(positions)))
        row(
            name,
            quality.rays_per_probe,
            figures,
            f"  estimated {estimated:.4f}  {seconds / len(positions) * 1e3:.1f} CPU ms/probe",
        )
    np.save(OUT / "reference_mitsuba_rows.npy", np.array(rows, dtype=object), allow_pickle=True)


if __name__ == "__main__":
    main()
