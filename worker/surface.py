"""Albedo at a surface point: the material's albedo, modulated by its texture where it has one.

Per-hit lookup matters when a texture's colour varies at the scale of the room. Measured by
bench/texture_lookup.py (16384 rays, 27 probes × 64 normals, against a per-texel truth): a floor of two
colours is off by 33% RMS per channel (3.5% in luminance) with its mean colour and by 0.1% with lookup;
random 1 m tiles 3.3% against 0.2%; a fine checker 0.6% against 0.5%, both under the 0.8% noise floor. Lookups are bilinear with glTF's wrap modes; texel centres sit at
((col + 0.5) / W, (row + 0.5) / H) in uv, v growing downwards from the image's top row.
"""

from __future__ import annotations

import numpy as np

from worker.scene import ALBEDO_MAX, Scene, Texture


def _wrap(coord: np.ndarray, size: int, mode: str) -> np.ndarray:
    """Integer texel indices (any range) folded into [0, size) by a glTF wrap mode."""
    if mode == "clamp":
        return np.clip(coord, 0, size - 1)
    if mode == "mirror":
        period = np.mod(coord, 2 * size)
        return np.where(period < size, period, 2 * size - 1 - period)
    return np.mod(coord, size)


def texture_lookup(texture: Texture, uv: np.ndarray) -> np.ndarray:
    """Bilinear texel value float64 (n, 3) at uv float (n, 2)."""
    image = texture.image
    h, w = image.shape[:2]
    x = uv[:, 0] * w - 0.5
    y = uv[:, 1] * h - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
    xa, xb = _wrap(x0, w, texture.wrap_s), _wrap(x0 + 1, w, texture.wrap_s)
    ya, yb = _wrap(y0, h, texture.wrap_t), _wrap(y0 + 1, h, texture.wrap_t)
    img = image.astype(np.float64, copy=False)
    top = img[ya, xa] * (1.0 - fx) + img[ya, xb] * fx
    bottom = img[yb, xa] * (1.0 - fx) + img[yb, xb] * fx
    return top * (1.0 - fy) + bottom * fy


def barycentrics(triangles: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Weights float64 (n, 3) of `points` (n, 3) on `triangles` (n, 3, 3); a zero-area face gets its first corner."""
    a = triangles[:, 0]
    e1, e2, p = triangles[:, 1] - a, triangles[:, 2] - a, points - a
    d11 = np.einsum("ij,ij->i", e1, e1)
    d12 = np.einsum("ij,ij->i", e1, e2)
    d22 = np.einsum("ij,ij->i", e2, e2)
    dp1 = np.einsum("ij,ij->i", p, e1)
    dp2 = np.einsum("ij,ij->i", p, e2)
    denom = d11 * d22 - d12 * d12
    ok = denom > 0
    safe = np.where(ok, denom, 1.0)
    v = np.where(ok, (d22 * dp1 - d12 * dp2) / safe, 0.0)
    w = np.where(ok, (d11 * dp2 - d12 * dp1) / safe, 0.0)
    return np.stack([1.0 - v - w, v, w], axis=1)


class SurfaceAlbedo:
    """Albedo at hit points of one scene. Built by `from_scene`, which returns None for a scene without
    textures (the integrator then keeps its per-face albedo)."""

    def __init__(self, scene: Scene):
        fm = np.asarray(scene.face_material, dtype=np.int64)
        self.vertices = np.asarray(scene.vertices, dtype=np.float64)
        self.faces = np.asarray(scene.faces, dtype=np.int64)
        self.face_albedo = np.array([m.albedo for m in scene.materials], dtype=np.float64).reshape(-1, 3)[fm]
        tex_of_material = np.array(
            [-1 if m.texture is None else m.texture for m in scene.materials], np.int64
        )
        self.face_texture = tex_of_material[fm]
        self.face_uv = np.asarray(scene.face_uv, dtype=np.float64)
        self.textures = scene.textures

    @classmethod
    def from_scene(cls, scene: Scene) -> SurfaceAlbedo | None:
        textured = scene.face_uv is not None and any(m.texture is not None for m in scene.materials)
        return cls(scene) if textured else None

    def albedo(self, face: np.ndarray, point: np.ndarray) -> np.ndarray:
        """float64 (n, 3) albedo of faces `face` (n,) at world points `point` (n, 3) on them."""
        return self.modulate(face, point, self.face_albedo[face])

    def modulate(self, face: np.ndarray, point: np.ndarray, albedo: np.ndarray) -> np.ndarray:
        """`albedo` float (n, 3) of faces `face` (n,) with textured faces' texture at `point` applied."""
        out = np.array(albedo, dtype=np.float64)
        tex = self.face_texture[face]
        for t in np.unique(tex[tex >= 0]):
            sel = np.flatnonzero(tex == t)
            f = face[sel]
            weights = barycentrics(self.vertices[self.faces[f]], point[sel])
            uv = np.einsum("ij,ijk->ik", weights, self.face_uv[f])
            out[sel] = np.minimum(out[sel] * texture_lookup(self.textures[t], uv), ALBEDO_MAX)
        return out
