"""Octahedral mapping of directions to a square tile, +Y up (DESIGN §2, Cigolle et al. 2014).

Encoding of a unit direction d = (x, y, z) to p = (p_u, p_v) in [-1, 1]²::

    s = |x| + |y| + |z|
    p = (x / s, z / s)                                      if y ≥ 0   (upper hemisphere, centre)
    p = ((1 − |z/s|) · sgn(x), (1 − |x/s|) · sgn(z))        if y < 0   (folded into the corners)

with sgn(t) = +1 for t ≥ 0 and −1 otherwise. Decoding inverts it::

    q = (p_u, 1 − |p_u| − |p_v|, p_v)
    if q.y < 0: (q.x, q.z) = ((1 − |p_v|) · sgn(p_u), (1 − |p_u|) · sgn(p_v))
    d = q / |q|

An R×R tile has texel (u, v) covering p_u ∈ [2u/R − 1, 2(u+1)/R − 1] (likewise v), so texel centres
sit at p = 2 (k + 0.5) / R − 1, i.e. texture coordinate (k + 0.5) / R. Tile arrays are indexed
``[v][u]``: the first index follows p_v (world z), the second p_u (world x). +Y is the tile centre,
−Y the four corners.
"""

from __future__ import annotations

import numpy as np

#: Value of the volume metadata key ``octahedral``: names the formula above.
OCTAHEDRAL = "y-up-v1"
#: The formula, spelled out for documentation and tools.
OCTAHEDRAL_FORMULA = (
    "y-up-v1: s=|x|+|y|+|z|; p=(x/s, z/s) if y>=0 else ((1-|z/s|)*sgn(x), (1-|x/s|)*sgn(z)), "
    "sgn(0)=+1; texel (u,v) = floor((p+1)/2*R) clamped to [0,R-1], centres at (k+0.5)/R; "
    "tile arrays indexed [v][u], u along x, v along z"
)


def _sgn(t: np.ndarray) -> np.ndarray:
    return np.where(t >= 0.0, 1.0, -1.0)


def _as_array(name: str, a, last: int) -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim < 1 or arr.shape[-1] != last:
        raise ValueError(f"{name}: expected shape (..., {last}), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains NaN or Inf")
    return arr


def _check_resolution(resolution) -> int:
    r = int(resolution)
    if r != resolution or r < 1:
        raise ValueError(f"resolution: expected a positive integer, got {resolution!r}")
    return r


def encode(directions) -> np.ndarray:
    """Map directions to the octahedral square.

    directions : float (..., 3), any non-zero length (only the direction matters)
    Returns float64 (..., 2) in [-1, 1]², (p_u, p_v).
    """
    d = _as_array("directions", directions, 3)
    s = np.sum(np.abs(d), axis=-1)
    if np.any(s == 0.0):
        raise ValueError("directions: contains a zero vector")
    pu, pv = d[..., 0] / s, d[..., 2] / s
    lower = d[..., 1] < 0.0
    fu = (1.0 - np.abs(pv)) * _sgn(pu)
    fv = (1.0 - np.abs(pu)) * _sgn(pv)
    return np.stack([np.where(lower, fu, pu), np.where(lower, fv, pv)], axis=-1)


def _octahedron_point(pu: np.ndarray, pv: np.ndarray) -> np.ndarray:
    """The point of the octahedron |x|+|y|+|z| = 1 that p unfolds to, (..., 3)."""
    y = 1.0 - np.abs(pu) - np.abs(pv)
    lower = y < 0.0
    x = np.where(lower, (1.0 - np.abs(pv)) * _sgn(pu), pu)
    z = np.where(lower, (1.0 - np.abs(pu)) * _sgn(pv), pv)
    return np.stack([x, y, z], axis=-1)


def decode(p) -> np.ndarray:
    """Map points of the octahedral square back to unit directions.

    p : float (..., 2) in [-1, 1]² (values outside are clamped)
    Returns float64 (..., 3), unit length.
    """
    p = np.clip(_as_array("p", p, 2), -1.0, 1.0)
    q = _octahedron_point(p[..., 0], p[..., 1])
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def texel_of(directions, resolution: int) -> np.ndarray:
    """The texel of an R×R tile that each direction falls in.

    directions : float (..., 3); resolution : R ≥ 1
    Returns int64 (..., 2) = (u, v), each in [0, R-1]; index a tile array as ``tile[v, u]``.
    """
    r = _check_resolution(resolution)
    p = encode(directions)
    return np.clip(np.floor((p + 1.0) * (0.5 * r)), 0, r - 1).astype(np.int64)


def texel_centres(resolution: int) -> np.ndarray:
    """Octahedral coordinates of the texel centres, float64 (R, R, 2) indexed [v][u], (p_u, p_v)."""
    r = _check_resolution(resolution)
    k = 2.0 * (np.arange(r) + 0.5) / r - 1.0
    pv, pu = np.meshgrid(k, k, indexing="ij")
    return np.stack([pu, pv], axis=-1)


def texel_directions(resolution: int) -> np.ndarray:
    """Unit directions through the texel centres, float64 (R, R, 3) indexed [v][u]."""
    return decode(texel_centres(resolution))


def texel_solid_angles(resolution: int, subsamples: int = 32) -> np.ndarray:
    """Solid angle (sr) of each texel of an R×R tile, float64 (R, R) indexed [v][u]; sums to 4π.

    On every face of the octahedron |x|+|y|+|z| = 1 the map from p to the face is affine with unit
    Jacobian, so dω = dp / |q(p)|³ with q the point on the octahedron; integrated here by the
    midpoint rule on subsamples² points per texel.
    """
    r = _check_resolution(resolution)
    n = r * subsamples
    k = 2.0 * (np.arange(n) + 0.5) / n - 1.0
    pv, pu = np.meshgrid(k, k, indexing="ij")
    q = _octahedron_point(pu, pv)
    density = np.sum(q * q, axis=-1) ** -1.5 * (2.0 / n) ** 2
    return density.reshape(r, subsamples, r, subsamples).sum(axis=(1, 3))
