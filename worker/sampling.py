"""Direction and point generators as pure functions of their uniforms, each with its pdf.

Every generator takes its random numbers ``u`` (float64 in [0, 1)) as an argument instead of drawing
them, so estimators are reproducible and the generators can be tested by their inverses. Directions are
unit float64 vectors ``(..., 3)``; pdfs are per steradian unless stated (triangle sampling: per area).

The uniforms themselves come from `hash_uniforms`: a counter-based hash of (probe key, ray counter,
dimension), so a ray's numbers depend on which probe and ray it is, never on which batch it ran in.

Each generator exists once, as a scalar compiled function (`cosine_hemisphere`, `uniform_cone`,
`triangle_barycentrics`, `frame_to_world`, `discrete_remapped`, `uniforms_into`) that the path
kernels (`worker.pathkernels`) call per ray; the array forms (`sample_*`, `to_world`) loop over it.
"""

from __future__ import annotations

import numpy as np
from numba import njit

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_MASK21 = np.uint64((1 << 21) - 1)
_INV_2_21 = 1.0 / (1 << 21)
_GOLDEN_FRACTION = (np.sqrt(5.0) - 1.0) / 2.0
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


_STREAM = np.uint64(0x632BE59BD9B4E019)


@njit(cache=True, inline="always", error_model="numpy")
def _mix64_scalar(z):
    z = (z ^ (z >> np.uint64(30))) * _MIX1
    z = (z ^ (z >> np.uint64(27))) * _MIX2
    return z ^ (z >> np.uint64(31))


@njit(cache=True, error_model="numpy")
def uniforms_into(key, counter, stream, out):
    """Fill out (d,) with `hash_uniforms([key], [counter], stream, d)[0]`, for compiled callers."""
    h = _mix64_scalar(key + np.uint64(counter) * _GOLDEN) ^ (np.uint64(stream) * _STREAM)
    for w in range((out.shape[0] + 2) // 3):
        word = _mix64_scalar(h + np.uint64(w + 1) * _GOLDEN)
        for part in range(3):
            i = 3 * w + part
            if i < out.shape[0]:
                shift = 43 if part == 2 else 21 * part  # the bits `hash_uniforms` takes
                out[i] = np.float64((word >> np.uint64(shift)) & _MASK21) * _INV_2_21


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


@njit(cache=True, inline="always", error_model="numpy")
def frame(nx, ny, nz):
    """Tangents (tx, ty, tz, bx, by, bz) with (t, b, n) right-handed for a unit normal (Duff et al. 2017)."""
    sign = 1.0 if nz >= 0.0 else -1.0
    a = -1.0 / (sign + nz)
    b = nx * ny * a
    return 1.0 + sign * nx * nx * a, sign * b, -sign * nx, b, sign + ny * ny * a, -ny


@njit(cache=True, inline="always", error_model="numpy")
def frame_to_world(lx, ly, lz, nx, ny, nz):
    """A direction given in the frame whose z is the unit normal n, in world coordinates."""
    tx, ty, tz, bx, by, bz = frame(nx, ny, nz)
    return lx * tx + ly * bx + lz * nx, lx * ty + ly * by + lz * ny, lx * tz + ly * bz + lz * nz


@njit(cache=True, error_model="numpy")
def _frames(n):
    t = np.empty_like(n)
    b = np.empty_like(n)
    for i in range(n.shape[0]):
        t[i, 0], t[i, 1], t[i, 2], b[i, 0], b[i, 1], b[i, 2] = frame(n[i, 0], n[i, 1], n[i, 2])
    return t, b


@njit(cache=True, error_model="numpy")
def _to_world(local, n):
    out = np.empty_like(local)
    for i in range(local.shape[0]):
        out[i, 0], out[i, 1], out[i, 2] = frame_to_world(
            local[i, 0], local[i, 1], local[i, 2], n[i, 0], n[i, 1], n[i, 2]
        )
    return out


def orthonormal_frame(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents (t, b) with (t, b, n) right-handed, for unit normals (k, 3)."""
    return _frames(np.ascontiguousarray(n, dtype=np.float64))


def to_world(local: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Directions given in the frame whose z is `n` (k, 3), rotated to world (k, 3)."""
    n = np.ascontiguousarray(np.broadcast_to(n, np.shape(local)), dtype=np.float64)
    return _to_world(np.ascontiguousarray(local, dtype=np.float64), n)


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


@njit(cache=True, inline="always", error_model="numpy")
def cosine_hemisphere(u0, u1):
    """(u0, u1) → local direction (x, y, z) about +z with pdf cosθ/π (Malley's method, polar disc)."""
    r = np.sqrt(u0)
    phi = 2.0 * np.pi * u1
    return r * np.cos(phi), r * np.sin(phi), np.sqrt(max(0.0, 1.0 - u0))


@njit(cache=True, error_model="numpy")
def _cosine_many(u):
    out = np.empty((u.shape[0], 3))
    for i in range(u.shape[0]):
        out[i, 0], out[i, 1], out[i, 2] = cosine_hemisphere(u[i, 0], u[i, 1])
    return out


def sample_cosine_hemisphere(u: np.ndarray) -> np.ndarray:
    """u (k, 2) → local directions (k, 3) about +z with pdf cosθ/π."""
    return _cosine_many(np.ascontiguousarray(u, dtype=np.float64))


def cosine_hemisphere_pdf(cos_theta: np.ndarray) -> np.ndarray:
    return np.maximum(cos_theta, 0.0) / np.pi


def invert_cosine_hemisphere_sample(w: np.ndarray) -> np.ndarray:
    """The u (k, 2) that `sample_cosine_hemisphere` maps to the local direction w (k, 3), w.z > 0."""
    phi = np.mod(np.arctan2(w[:, 1], w[:, 0]), 2.0 * np.pi)
    return np.stack([w[:, 0] ** 2 + w[:, 1] ** 2, phi / (2.0 * np.pi)], axis=1)


# Cone (the sun's disc) ------------------------------------------------------------------------------


@njit(cache=True, inline="always", error_model="numpy")
def uniform_cone(u0, u1, cos_max):
    """(u0, u1) → local direction (x, y, z) uniform in the cone about +z of half-angle acos(cos_max)."""
    z = 1.0 - u0 * (1.0 - cos_max)
    r = np.sqrt(max(0.0, 1.0 - z * z))
    phi = 2.0 * np.pi * u1
    return r * np.cos(phi), r * np.sin(phi), z


@njit(cache=True, error_model="numpy")
def _cone_many(u, cos_max):
    out = np.empty((u.shape[0], 3))
    for i in range(u.shape[0]):
        out[i, 0], out[i, 1], out[i, 2] = uniform_cone(u[i, 0], u[i, 1], cos_max)
    return out


def sample_uniform_cone(u: np.ndarray, cos_max: float) -> np.ndarray:
    """u (k, 2) → local directions (k, 3) uniform in the cone about +z with half-angle acos(cos_max)."""
    return _cone_many(np.ascontiguousarray(u, dtype=np.float64), float(cos_max))


def uniform_cone_pdf(cos_max: float) -> float:
    """Per steradian; infinite for a degenerate cone (cos_max = 1), which callers treat as a delta."""
    return 1.0 / (2.0 * np.pi * (1.0 - cos_max)) if cos_max < 1.0 else np.inf


def invert_uniform_cone_sample(w: np.ndarray, cos_max: float) -> np.ndarray:
    phi = np.mod(np.arctan2(w[:, 1], w[:, 0]), 2.0 * np.pi)
    return np.stack([(1.0 - w[:, 2]) / (1.0 - cos_max), phi / (2.0 * np.pi)], axis=1)


# Triangles ------------------------------------------------------------------------------------------


@njit(cache=True, inline="always", error_model="numpy")
def triangle_barycentrics(u0, u1):
    """(u0, u1) → barycentrics (b1, b2) uniform by area: point = v0 + b1 (v1 − v0) + b2 (v2 − v0).

    The square-root parametrisation: b1 = √u0 (1 − u1), b2 = √u0 · u1.
    """
    s = np.sqrt(u0)
    return s * (1.0 - u1), s * u1


@njit(cache=True, error_model="numpy")
def _triangle_many(u, v0, v1, v2):
    out = np.empty((u.shape[0], 3))
    for i in range(u.shape[0]):
        b1, b2 = triangle_barycentrics(u[i, 0], u[i, 1])
        for c in range(3):
            out[i, c] = v0[i, c] + b1 * (v1[i, c] - v0[i, c]) + b2 * (v2[i, c] - v0[i, c])
    return out


def sample_triangle(u: np.ndarray, v0: np.ndarray, v1: np.ndarray, v2: np.ndarray) -> np.ndarray:
    """u (k, 2) → points (k, 3) uniform by area on triangles (v0, v1, v2), each (k, 3); pdf 1/area."""
    c = lambda a: np.ascontiguousarray(a, dtype=np.float64)  # noqa: E731
    return _triangle_many(c(u), c(v0), c(v1), c(v2))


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


@njit(cache=True, inline="always", error_model="numpy")
def discrete_remapped(cdf, u):
    """Index drawn from the inclusive CDF (n,) by u, and u rescaled into [0, 1) within the chosen bin,
    so one uniform both picks the bin and stays usable (pbrt's `SampleDiscrete` with `uRemapped`)."""
    n = cdf.shape[0]
    j = min(np.searchsorted(cdf, u, side="right"), n - 1)
    lo = cdf[j - 1] if j > 0 else 0.0
    width = cdf[j] - lo
    ur = (u - lo) / width if width > 0 else 0.0
    return j, min(max(ur, 0.0), 0.9999999999999999)


@njit(cache=True, error_model="numpy")
def _discrete_many(u, cdf, rows):
    idx = np.empty(u.shape[0], np.int64)
    ur = np.empty(u.shape[0])
    for i in range(u.shape[0]):
        idx[i], ur[i] = discrete_remapped(cdf[rows[i]], u[i])
    return idx, ur


def sample_discrete_remapped(u: np.ndarray, cdf: np.ndarray, rows: np.ndarray | None = None):
    """Index (k,) int64 drawn for each u (k,) and u remapped into its bin (k,).

    cdf  : (n,) one table, or (R, n) one table per row with `rows` (k,) choosing the row of each u.
    """
    u = np.ascontiguousarray(u, dtype=np.float64)
    table = np.ascontiguousarray(np.atleast_2d(cdf), dtype=np.float64)
    rows = np.zeros(len(u), np.int64) if rows is None else np.ascontiguousarray(rows, dtype=np.int64)
    return _discrete_many(u, table, rows)


def sample_discrete(u: np.ndarray, cdf: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
    """Index drawn from a CDF for each u (k,): int64 (k,) (see `sample_discrete_remapped`)."""
    return sample_discrete_remapped(u, cdf, rows)[0]


@njit(cache=True, inline="always", error_model="numpy")
def lattice_point(k, n, shift0, shift1):
    """Point k of the n-point Fibonacci lattice (k/n, frac(kφ)) under a Cranley–Patterson shift."""
    return (k / n + shift0) % 1.0, ((k * _GOLDEN_FRACTION) % 1.0 + shift1) % 1.0


def lattice_uniforms(
    group_keys: np.ndarray, group_counters: np.ndarray, stream: int, n: int, permute: bool
) -> np.ndarray:
    """A randomised rank-1 (Fibonacci) lattice of n points per group: float64 (q, n, 2).

    Point i is `lattice_point(i, n, shift)` with a shift per group, so each point alone is uniform in
    [0, 1)² (estimators stay unbiased) while together they cover the square evenly, which lowers the
    variance. `permute` shuffles which sample gets which point (a per-group random permutation), for
    padding: a second lattice used with the same sample index is then not correlated with the first.
    """
    q = len(group_keys)
    shift = hash_uniforms(group_keys, group_counters, stream, 2)  # (q, 2)
    k = np.broadcast_to(np.arange(n, dtype=np.float64), (q, n))
    if permute:
        order = hash_uniforms(np.repeat(group_keys, n), np.tile(np.arange(n, dtype=np.uint64), q), stream, 1)
        k = np.argsort(order.reshape(q, n), axis=1).astype(np.float64)
    out = np.empty((q, n, 2))
    out[..., 0] = np.mod(k / n + shift[:, None, 0], 1.0)
    out[..., 1] = np.mod(np.mod(k * _GOLDEN_FRACTION, 1.0) + shift[:, None, 1], 1.0)
    return out
