"""Direction and point generators as pure functions of their uniforms, each with its pdf.

Every generator takes its random numbers ``u`` (float64 in [0, 1)) as an argument instead of drawing
them, so estimators are reproducible and the generators can be tested by their inverses. Directions are
unit float64 vectors ``(..., 3)``; pdfs are per steradian unless stated (triangle sampling: per area).

The uniforms themselves come from `hash_uniforms`: a counter-based hash of (probe key, ray counter,
dimension), so a ray's numbers depend on which probe and ray it is, never on which batch it ran in.
"""

from __future__ import annotations

import numpy as np

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_MASK21 = np.uint64((1 << 21) - 1)
_INV_2_21 = 1.0 / (1 << 21)
#: The golden angle, the azimuth step of the spherical Fibonacci set.
_GOLDEN_ANGLE = np.pi * (3.0 - np.sqrt(5.0))


# Random numbers -------------------------------------------------------------------------------------


def probe_keys(seed: int, probe_indices: np.ndarray) -> np.ndarray:
    """One 64-bit stream key per probe from (bake seed, probe index). uint64 (B,)."""
    return np.array(
        [np.random.SeedSequence([int(seed), int(i)]).generate_state(1, np.uint64)[0] for i in probe_indices],
        dtype=np.uint64,
    )


def _mix64(z: np.ndarray) -> np.ndarray:
    """splitmix64's finaliser: a bijective avalanche on uint64 arrays (wraps mod 2^64 by design)."""
    z = (z ^ (z >> np.uint64(30))) * _MIX1
    z = (z ^ (z >> np.uint64(27))) * _MIX2
    return z ^ (z >> np.uint64(31))


def hash_uniforms(keys: np.ndarray, counters: np.ndarray, stream: int, dims: int) -> np.ndarray:
    """Uniforms in [0, 1) for each (key, counter): float64 (n, dims), 21 bits each.

    keys     : uint64 (n,) the probe's stream key (`probe_keys`), one per sample
    counters : uint64/int (n,) which sample of the probe (e.g. its ray number)
    stream   : small int naming the use (camera direction, bounce k, light choice...), so uses never share
    One 64-bit hash gives three 21-bit uniforms (resolution 4.8e-7, finer than any pdf here resolves),
    which keeps the hashing a small share of a bounce.
    """
    words = -(-dims // 3)
    with np.errstate(over="ignore"):
        h = _mix64(keys.astype(np.uint64) + np.asarray(counters).astype(np.uint64) * _GOLDEN)
        h = h ^ np.uint64((stream * 0x632BE59BD9B4E019) & 0xFFFFFFFFFFFFFFFF)
        d = (np.arange(words, dtype=np.uint64) + np.uint64(1)) * _GOLDEN
        out = _mix64(h[:, None] + d[None, :])  # (n, words)
    parts = np.stack([out & _MASK21, (out >> np.uint64(21)) & _MASK21, out >> np.uint64(43)], axis=2)
    return parts.reshape(len(h), 3 * words)[:, :dims].astype(np.float64) * _INV_2_21


# Frames and rotations -------------------------------------------------------------------------------


def orthonormal_frame(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents (t, b) with (t, b, n) right-handed, for unit normals (k, 3) (Duff et al. 2017)."""
    sign = np.where(n[:, 2] >= 0.0, 1.0, -1.0)
    a = -1.0 / (sign + n[:, 2])
    b = n[:, 0] * n[:, 1] * a
    t = np.stack([1.0 + sign * n[:, 0] ** 2 * a, sign * b, -sign * n[:, 0]], axis=1)
    bt = np.stack([b, sign + n[:, 1] ** 2 * a, -n[:, 1]], axis=1)
    return t, bt


def to_world(local: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Directions given in the frame whose z is `n` (k, 3), rotated to world (k, 3)."""
    t, b = orthonormal_frame(n)
    return local[:, :1] * t + local[:, 1:2] * b + local[:, 2:3] * n


def random_rotation(u: np.ndarray) -> np.ndarray:
    """Uniformly distributed rotation matrices from u (k, 3): float64 (k, 3, 3) (Shoemake's quaternion)."""
    r1, r2 = np.sqrt(1.0 - u[:, 0]), np.sqrt(u[:, 0])
    t1, t2 = 2.0 * np.pi * u[:, 1], 2.0 * np.pi * u[:, 2]
    w, x, y, z = r2 * np.cos(t2), r1 * np.sin(t1), r1 * np.cos(t1), r2 * np.sin(t2)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


# Sphere ---------------------------------------------------------------------------------------------


def spherical_fibonacci(n: int) -> np.ndarray:
    """n nearly equal-area directions covering the sphere: float64 (n, 3). Each has pdf 1/(4π) once
    the set is randomly rotated (`random_rotation`), which makes the rotated set an unbiased estimator."""
    i = np.arange(n, dtype=np.float64) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = _GOLDEN_ANGLE * np.arange(n)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def sample_uniform_sphere(u: np.ndarray) -> np.ndarray:
    """u (k, 2) → directions (k, 3), uniform on the sphere."""
    z = 1.0 - 2.0 * u[:, 0]
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = 2.0 * np.pi * u[:, 1]
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def uniform_sphere_pdf() -> float:
    return 1.0 / (4.0 * np.pi)


def invert_uniform_sphere_sample(w: np.ndarray) -> np.ndarray:
    """The u (k, 2) that `sample_uniform_sphere` maps to w (k, 3)."""
    phi = np.mod(np.arctan2(w[:, 1], w[:, 0]), 2.0 * np.pi)
    return np.stack([(1.0 - w[:, 2]) / 2.0, phi / (2.0 * np.pi)], axis=1)


# Hemisphere -----------------------------------------------------------------------------------------


def sample_cosine_hemisphere(u: np.ndarray) -> np.ndarray:
    """u (k, 2) → local directions (k, 3) about +z with pdf cosθ/π (Malley's method, polar disc)."""
    r = np.sqrt(u[:, 0])
    phi = 2.0 * np.pi * u[:, 1]
    return np.stack([r * np.cos(phi), r * np.sin(phi), np.sqrt(np.maximum(0.0, 1.0 - u[:, 0]))], axis=1)


def cosine_hemisphere_pdf(cos_theta: np.ndarray) -> np.ndarray:
    return np.maximum(cos_theta, 0.0) / np.pi


def invert_cosine_hemisphere_sample(w: np.ndarray) -> np.ndarray:
    """The u (k, 2) that `sample_cosine_hemisphere` maps to the local direction w (k, 3), w.z > 0."""
    phi = np.mod(np.arctan2(w[:, 1], w[:, 0]), 2.0 * np.pi)
    return np.stack([w[:, 0] ** 2 + w[:, 1] ** 2, phi / (2.0 * np.pi)], axis=1)


# Cone (the sun's disc) ------------------------------------------------------------------------------


def sample_uniform_cone(u: np.ndarray, cos_max: float) -> np.ndarray:
    """u (k, 2) → local directions (k, 3) uniform in the cone about +z with half-angle acos(cos_max)."""
    z = 1.0 - u[:, 0] * (1.0 - cos_max)
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = 2.0 * np.pi * u[:, 1]
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def uniform_cone_pdf(cos_max: float) -> float:
    """Per steradian; infinite for a degenerate cone (cos_max = 1), which callers treat as a delta."""
    return 1.0 / (2.0 * np.pi * (1.0 - cos_max)) if cos_max < 1.0 else np.inf


def invert_uniform_cone_sample(w: np.ndarray, cos_max: float) -> np.ndarray:
    phi = np.mod(np.arctan2(w[:, 1], w[:, 0]), 2.0 * np.pi)
    return np.stack([(1.0 - w[:, 2]) / (1.0 - cos_max), phi / (2.0 * np.pi)], axis=1)


# Triangles ------------------------------------------------------------------------------------------


def sample_triangle(u: np.ndarray, v0: np.ndarray, v1: np.ndarray, v2: np.ndarray) -> np.ndarray:
    """u (k, 2) → points (k, 3) uniform by area on triangles (v0, v1, v2), each (k, 3); pdf 1/area.

    Uses the square-root parametrisation (pbrt's `SampleUniformTriangle` predecessor): b0 = 1 − √u0,
    b1 = √u0 · u1.
    """
    s = np.sqrt(u[:, 0])
    b1 = s * (1.0 - u[:, 1])
    b2 = s * u[:, 1]
    return (1.0 - b1 - b2)[:, None] * v0 + b1[:, None] * v1 + b2[:, None] * v2


def triangle_area_pdf(area: np.ndarray) -> np.ndarray:
    """Per unit area; 0 for degenerate triangles (which then are never chosen)."""
    return np.where(area > 0.0, 1.0 / np.where(area > 0.0, area, 1.0), 0.0)


def invert_triangle_sample(p: np.ndarray, v0: np.ndarray, v1: np.ndarray, v2: np.ndarray) -> np.ndarray:
    """The u (k, 2) that `sample_triangle` maps to points p (k, 3) of the triangles."""
    e1, e2, ep = v1 - v0, v2 - v0, p - v0
    d11, d12, d22 = (e1 * e1).sum(1), (e1 * e2).sum(1), (e2 * e2).sum(1)
    dp1, dp2 = (ep * e1).sum(1), (ep * e2).sum(1)
    den = d11 * d22 - d12 * d12
    b1 = (d22 * dp1 - d12 * dp2) / den
    b2 = (d11 * dp2 - d12 * dp1) / den
    s = b1 + b2
    return np.stack([s * s, np.where(s > 0, b2 / np.where(s > 0, s, 1.0), 0.0)], axis=1)


# Discrete -------------------------------------------------------------------------------------------


def discrete_cdf(weights: np.ndarray) -> np.ndarray:
    """Normalised inclusive CDF (..., n) of non-negative weights (..., n); all-zero rows stay zero."""
    c = np.cumsum(weights, axis=-1)
    total = c[..., -1:]
    return np.where(total > 0, c / np.where(total > 0, total, 1.0), 0.0)


def sample_discrete(u: np.ndarray, cdf: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
    """Index drawn from a CDF for each u (k,): int64 (k,).

    cdf  : (n,) one table, or (R, n) one table per row with `rows` (k,) choosing the row of each u.
    Rows are searched in one pass by offsetting row r into [r, r + 1).
    """
    if rows is None:
        return np.minimum(np.searchsorted(cdf, u, side="right"), cdf.shape[-1] - 1)
    n = cdf.shape[-1]
    flat = (cdf + np.arange(cdf.shape[0])[:, None]).ravel()
    idx = np.searchsorted(flat, u + rows, side="right") - rows * n
    return np.clip(idx, 0, n - 1)


def lattice_uniforms(
    group_keys: np.ndarray, group_counters: np.ndarray, stream: int, n: int, permute: bool
) -> np.ndarray:
    """A randomised rank-1 (Fibonacci) lattice of n points per group: float64 (q, n, 2).

    Point i is (i/n, frac(i·φ)) under a Cranley–Patterson shift per group, so each point alone is
    uniform in [0, 1)² (estimators stay unbiased) while together they cover the square evenly, which
    lowers the variance. `permute` shuffles which sample gets which point (a per-group random
    permutation), for padding: a second lattice used with the same sample index is then not
    correlated with the first.
    """
    q = len(group_keys)
    shift = hash_uniforms(group_keys, group_counters, stream, 2)  # (q, 2)
    k = np.broadcast_to(np.arange(n, dtype=np.float64), (q, n))
    if permute:
        order = hash_uniforms(np.repeat(group_keys, n), np.tile(np.arange(n, dtype=np.uint64), q), stream, 1)
        k = np.argsort(order.reshape(q, n), axis=1).astype(np.float64)
    golden = (np.sqrt(5.0) - 1.0) / 2.0
    out = np.empty((q, n, 2))
    out[..., 0] = np.mod(k / n + shift[:, None, 0], 1.0)
    out[..., 1] = np.mod(np.mod(k * golden, 1.0) + shift[:, None, 1], 1.0)
    return out


def sample_discrete_remapped(u: np.ndarray, cdf: np.ndarray, rows: np.ndarray | None = None):
    """`sample_discrete` that also returns u rescaled into [0, 1) within the chosen bin, so one uniform
    both picks the bin and stays usable (pbrt's `SampleDiscrete` with `uRemapped`). → (index, u')"""
    idx = sample_discrete(u, cdf, rows)
    prev = np.maximum(idx - 1, 0)
    hi = cdf[idx] if rows is None else cdf[rows, idx]
    lo = np.where(idx > 0, cdf[prev] if rows is None else cdf[rows, prev], 0.0)
    width = hi - lo
    u2 = np.where(width > 0, (u - lo) / np.where(width > 0, width, 1.0), 0.0)
    return idx, np.clip(u2, 0.0, np.nextafter(1.0, 0.0))
