"""Does per-hit texture lookup change probe irradiance enough to matter, against mean-of-texture albedo?

Three models of one textured floor, baked with the same seed (the paths share their directions, so
differences are the models', not noise; the noise floor, mean model with two seeds, is printed too):
- per-texel: the floor split into one quad per texel, each with its texel's colour (the truth);
- mean: the same quads, all with the texture's mean colour (one albedo per material);
- lookup: two triangles with texture coordinates, the texture looked up per hit (`worker.surface`;
  bilinear, so it blurs the per-texel truth by half a texel).

Room: 4 × 3 × 4, grey walls (albedo 0.7), a 1 × 1 emitter under the ceiling, the textured floor.
Probes: a 3 × 3 × 3 grid from 0.3 to 2.5 above the floor. Irradiance: 64 normals rebuilt from the SH,
compared per RGB channel and on luminance.

    .venv/bin/python bench/texture_lookup.py [--rays 8192] [--texels 32]

Writes bench/out/texture_lookup.png (relative difference against probe height, per texture).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from lightprobes.sh import LUMINANCE, fibonacci_sphere, irradiance
from worker.integrator import BakeContext, trace_probes
from worker.loaders import albedo_texture
from worker.quality import Quality
from worker.scene import Material, Scene

OUT = Path(__file__).resolve().parent / "out"


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def textures(n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Linear RGB (n, n, 3) floor textures, from fine detail to one colour split across the floor."""
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    checker = np.where(((i + j) % 2 == 0)[..., None], 0.9, 0.05) * np.ones(3)
    tile = max(1, n // 8)
    palette = srgb_to_linear(rng.uniform(0.2, 0.9, size=(n // tile + 1, n // tile + 1, 3)))
    tiles = palette[i // tile, j // tile]
    tiles[(i % tile == 0) | (j % tile == 0)] = srgb_to_linear(np.array([0.85, 0.85, 0.8]))  # grout
    halves = np.where((i < n // 2)[..., None], [0.8, 0.1, 0.05], [0.05, 0.15, 0.8])
    return {"fine checker": checker, "random tiles": tiles, "two halves": halves}


def _quad(a, b, c, d):
    return [a, b, c], [a, c, d]


def room(texture: np.ndarray, model: str) -> Scene:
    """The room. model "per-texel": n × n floor quads, quad (i, j) with texel (i, j)'s albedo; "mean":
    the same quads with the texture's mean; "lookup": two floor triangles carrying the texture."""
    n = texture.shape[0]
    size = np.array([4.0, 3.0, 4.0])
    verts: list[list[float]] = []
    faces: list[list[int]] = []
    face_material: list[int] = []
    materials = [
        Material("walls", np.full(3, 0.7), np.zeros(3), double_sided=True),
        Material("light", np.full(3, 0.7), np.full(3, 12.0), double_sided=False),
    ]

    def add(points, material):
        base = len(verts)
        verts.extend(points)
        for tri in _quad(base, base + 1, base + 2, base + 3):
            faces.append(tri)
            face_material.append(material)

    x, y, z = size
    add([[0, y, 0], [x, y, 0], [x, y, z], [0, y, z]], 0)  # ceiling, facing down
    add([[0, 0, 0], [0, y, 0], [0, y, z], [0, 0, z]], 0)  # x = 0, facing +x
    add([[x, 0, 0], [x, 0, z], [x, y, z], [x, y, 0]], 0)
    add([[0, 0, 0], [x, 0, 0], [x, y, 0], [0, y, 0]], 0)  # z = 0, facing +z
    add([[0, 0, z], [0, y, z], [x, y, z], [x, 0, z]], 0)
    ly = y - 0.01
    add([[1.5, ly, 1.5], [2.5, ly, 1.5], [2.5, ly, 2.5], [1.5, ly, 2.5]], 1)  # light, facing down
    mean = texture.reshape(-1, 3).mean(axis=0)
    textures, face_uv = [], None
    if model == "lookup":
        # texel (i, j) covers x ∈ [i, i+1)·x/n, z ∈ [j, j+1)·z/n; u runs along x (columns), v along z (rows)
        textures = [albedo_texture(texture.transpose(1, 0, 2), "clamp", "clamp")]
        materials.append(Material("floor", mean, np.zeros(3), texture=0))
        add([[0, 0, 0], [0, 0, z], [x, 0, z], [x, 0, 0]], 2)  # facing up
        face_uv = np.zeros((len(faces), 3, 2), np.float32)
        face_uv[-2:] = [[[0, 0], [0, 1], [1, 1]], [[0, 0], [1, 1], [1, 0]]]
    else:
        if model == "mean":
            materials.append(Material("floor", mean, np.zeros(3)))
        for i in range(n):
            for j in range(n):
                x0, x1 = x * i / n, x * (i + 1) / n
                z0, z1 = z * j / n, z * (j + 1) / n
                if model == "per-texel":
                    materials.append(Material(f"texel{i},{j}", texture[i, j], np.zeros(3)))
                add([[x0, 0, z0], [x0, 0, z1], [x1, 0, z1], [x1, 0, z0]], len(materials) - 1)  # facing up
    return Scene(
        np.array(verts, float),
        np.array(faces, np.int32),
        np.array(face_material, np.int32),
        materials,
        textures=textures,
        face_uv=face_uv,
    )


def bake(scene: Scene, positions: np.ndarray, quality: Quality) -> np.ndarray:
    ctx = BakeContext.from_scene(scene)
    sh, _ = trace_probes(ctx, positions, np.arange(len(positions)), quality)
    return sh


def rel_rms(a: np.ndarray, b: np.ndarray) -> float:
    """RMS over probes, normals and channels of (a − b) / b."""
    return float(np.sqrt(np.mean(((a - b) / b) ** 2)))


def lum_rms(a: np.ndarray, b: np.ndarray) -> float:
    """The same on luminance (the brightness error, with colour shifts left out)."""
    return rel_rms(a @ LUMINANCE, b @ LUMINANCE)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rays", type=int, default=8192)
    parser.add_argument("--texels", type=int, default=32)
    args = parser.parse_args()
    rng = np.random.default_rng(1)
    g = np.linspace(0, 1, 3)
    px, py, pz = np.meshgrid(0.6 + 2.8 * g, 0.3 + 2.2 * g, 0.6 + 2.8 * g, indexing="ij")
    positions = np.stack([px.ravel(), py.ravel(), pz.ravel()], axis=1)
    normals = fibonacci_sphere(64)
    quality = Quality(rays_per_probe=args.rays, max_bounces=8, seed=0)
    other_seed = Quality(rays_per_probe=args.rays, max_bounces=8, seed=1)
    print(f"{len(positions)} probes, {args.rays} rays, {args.texels}x{args.texels} texels, 64 normals")
    print("relative irradiance difference to per-texel, RMS over probes x normals (x channels for RGB):")
    print(
        f"{'texture':>14} | {'mean RGB':>8} {'max':>8} {'lum':>6} | {'lookup RGB':>10} {'max':>8} {'lum':>6} |"
        f" {'noise RGB':>9} {'lum':>6} | {'seconds':>7}"
    )
    by_height = {}
    heights = positions[:, 1]
    for name, tex in textures(args.texels, rng).items():
        start = time.perf_counter()
        e_texel = irradiance(bake(room(tex, "per-texel"), positions, quality), normals)
        e_mean = irradiance(bake(room(tex, "mean"), positions, quality), normals)
        e_lookup = irradiance(bake(room(tex, "lookup"), positions, quality), normals)
        e_noise = irradiance(bake(room(tex, "mean"), positions, other_seed), normals)
        seconds = time.perf_counter() - start
        rel_mean = np.abs(e_mean - e_texel) / e_texel
        rel_lookup = np.abs(e_lookup - e_texel) / e_texel
        print(
            f"{name:>14} | {rel_rms(e_mean, e_texel):>8.2%} {rel_mean.max():>8.2%} {lum_rms(e_mean, e_texel):>6.2%} |"
            f" {rel_rms(e_lookup, e_texel):>10.2%} {rel_lookup.max():>8.2%} {lum_rms(e_lookup, e_texel):>6.2%} |"
            f" {rel_rms(e_noise, e_mean):>9.2%} {lum_rms(e_noise, e_mean):>6.2%} | {seconds:>7.1f}"
        )
        for label, rel in (("mean", rel_mean), ("lookup", rel_lookup)):
            by_height[f"{name}, {label}"] = [
                float(np.sqrt(np.mean(rel[heights == h] ** 2))) for h in np.unique(heights)
            ]
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    OUT.mkdir(exist_ok=True)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for name, values in by_height.items():
        style = "-" if name.endswith("mean") else "--"
        ax.plot(np.unique(heights), np.array(values) * 100, style, marker="o", label=name)
    ax.set_xlabel("probe height above the textured floor")
    ax.set_ylabel("RMS relative irradiance difference (%)")
    ax.set_yscale("log")
    ax.set_title("mean-of-texture (solid) and per-hit lookup (dashed) vs per-texel")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(OUT / "texture_lookup.png", dpi=120)
    print(f"plot: {OUT / 'texture_lookup.png'}")


if __name__ == "__main__":
    main()
