"""Guided camera rays (`quality.guiding`): a probe's first rounds learn where its light comes from, the
rest sample there.

A probe in an aisle or gallery sees a few bright openings or sunlit patches among dim walls; uniform
directions spend most rays on the walls, and the few that find the openings carry the variance
(docs/estimators.md, "Where the variance is"). So the first `pilot_rounds(traced_rounds)` rounds are traced
as before, and the luminance their rays bring in is binned per probe on an equal-area map of the
sphere (cylindrical: z = 1 − 2u, φ = 2πv, GUIDE_Z × GUIDE_PHI cells of equal solid angle). The later
rounds draw directions from the piecewise-constant density

    p(ω) = (B / 4π) · (α / B + (1 − α) · h_b / Σ h)       (b the bin of ω, B bins, α = GUIDE_UNIFORM)

by inverting its marginal (rows of z) and conditional (φ within a row) on a randomised rank-1 lattice,
so the rounds stay stratified, and each ray is weighted by 1 / (n p(ω)); where the probe also samples
its emitters or the sky, both sides of the balance heuristic use this p (`reweigh_light_samples`,
`density`). The uniform share α bounds every weight by 1/α times a uniform ray's, so a bin the pilot missed costs at most that factor in
variance, never bias. Each round is unbiased given the pilot (which only the probe's own earlier rounds
decide), so the rounds' spread remains the error estimate, and a probe's bits depend on itself alone.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from worker.sampling import lattice_point

GUIDE_Z = 8
GUIDE_PHI = 16
GUIDE_BINS = GUIDE_Z * GUIDE_PHI
#: The uniform share of the guided density (the defensive mixture).
GUIDE_UNIFORM = 0.5
#: Pilot rounds out of the probe's rounds: a quarter (at least 2 guided rounds must remain).
PILOT_FRACTION = 4


def pilot_rounds(traced_rounds: int) -> int:
    """Rounds traced unguided before the guide is built; 0 means no guiding (too few rounds)."""
    p = traced_rounds // PILOT_FRACTION
    return p if p >= 1 and traced_rounds - p >= 2 else 0


@njit(cache=True, inline="always", error_model="numpy")
def _bin(x, y, z, nz, nphi):
    """(row, column) of a unit direction on the nz × nphi equal-area map."""
    iz = min(max(int((1.0 - z) * 0.5 * nz), 0), nz - 1)
    phi = np.arctan2(y, x) / (2.0 * np.pi)
    if phi < 0.0:
        phi += 1.0
    return iz, min(max(int(phi * nphi), 0), nphi - 1)


@njit(cache=True, inline="always", error_model="numpy")
def _bin_density(g, iz, ip, row_cdf, col_cdf):
    """Probe g's guided solid-angle density in bin (iz, ip)."""
    nz, nphi = col_cdf.shape[1], col_cdf.shape[2]
    p_row = row_cdf[g, iz] - (row_cdf[g, iz - 1] if iz > 0 else 0.0)
    p_col = col_cdf[g, iz, ip] - (col_cdf[g, iz, ip - 1] if ip > 0 else 0.0)
    return p_row * p_col * (nz * nphi) / (4.0 * np.pi)


@njit(cache=True, error_model="numpy")
def guide_bins(dirs, nz, nphi):
    """The equal-area bin (of nz × nphi) of each unit direction (N, 3) → int64 (N,)."""
    out = np.empty(dirs.shape[0], np.int64)
    for i in range(dirs.shape[0]):
        iz, ip = _bin(dirs[i, 0], dirs[i, 1], dirs[i, 2], nz, nphi)
        out[i] = iz * nphi + ip
    return out


def accumulate(acc: np.ndarray, probe: np.ndarray, dirs: np.ndarray, luminance: np.ndarray) -> None:
    """acc (P, GUIDE_BINS) += the luminance each ray brought, binned by its direction, per probe."""
    flat = probe.astype(np.int64) * GUIDE_BINS + guide_bins(dirs, GUIDE_Z, GUIDE_PHI)
    acc += np.bincount(flat, weights=luminance, minlength=acc.size).reshape(acc.shape)


def build(acc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The guided densities of probes with binned luminance acc (P, GUIDE_BINS): (row CDF (P, Z), CDF within
    each row (P, Z, PHI)), both ending at exactly 1; a probe whose pilot saw nothing samples uniformly."""
    total = acc.sum(axis=1, keepdims=True)
    h = np.where(total > 0, np.maximum(acc, 0.0) / np.where(total > 0, total, 1.0), 1.0 / GUIDE_BINS)
    prob = (GUIDE_UNIFORM / GUIDE_BINS + (1.0 - GUIDE_UNIFORM) * h).reshape(-1, GUIDE_Z, GUIDE_PHI)
    row = prob.sum(axis=2)
    row_cdf = np.cumsum(row, axis=1)
    row_cdf /= row_cdf[:, -1:]
    col_cdf = np.cumsum(prob, axis=2)
    col_cdf /= col_cdf[:, :, -1:]
    return row_cdf, col_cdf


@njit(cache=True, inline="always", error_model="numpy")
def _invert(u0, u1, g, row_cdf, col_cdf):
    """Direction and solid-angle density of uniforms (u0, u1) through probe g's guide: the row by u0 on
    the marginal, the bin by u1 on its row, each remapped to place the point inside its bin (the
    inversion keeps a stratified u stratified)."""
    nz, nphi = col_cdf.shape[1], col_cdf.shape[2]
    iz = 0
    while iz < nz - 1 and u0 >= row_cdf[g, iz]:
        iz += 1
    lo = row_cdf[g, iz - 1] if iz > 0 else 0.0
    p_row = row_cdf[g, iz] - lo
    f0 = min(max((u0 - lo) / p_row, 0.0), 1.0)
    ip = 0
    while ip < nphi - 1 and u1 >= col_cdf[g, iz, ip]:
        ip += 1
    lo1 = col_cdf[g, iz, ip - 1] if ip > 0 else 0.0
    p_col = col_cdf[g, iz, ip] - lo1
    f1 = min(max((u1 - lo1) / p_col, 0.0), 1.0)
    z = 1.0 - 2.0 * (iz + f0) / nz
    phi = 2.0 * np.pi * (ip + f1) / nphi
    s = np.sqrt(max(0.0, 1.0 - z * z))
    return s * np.cos(phi), s * np.sin(phi), z, p_row * p_col * (nz * nphi) / (4.0 * np.pi)


@njit(cache=True, error_model="numpy")
def sample(u, probe, row_cdf, col_cdf):
    """Directions (N, 3) and solid-angle densities (N,) for uniforms u (N, 2), ray i drawn from the guide of
    probe[i]."""
    n = u.shape[0]
    dirs = np.empty((n, 3))
    pdf = np.empty(n)
    for i in range(n):
        dirs[i, 0], dirs[i, 1], dirs[i, 2], pdf[i] = _invert(u[i, 0], u[i, 1], probe[i], row_cdf, col_cdf)
    return dirs, pdf


@njit(cache=True, error_model="numpy")
def sample_lattice(shifts, n, group_probe, row_cdf, col_cdf):
    """`sample` of n rays a group on the randomised rank-1 lattice of `sampling.lattice_uniforms` (shifts
    (q, 2)), generated in place: (q·n, 3) directions and (q·n,) densities, group-major."""
    q = shifts.shape[0]
    dirs = np.empty((q * n, 3))
    pdf = np.empty(q * n)
    for g in range(q):
        for k in range(n):
            u0, u1 = lattice_point(k, n, shifts[g, 0], shifts[g, 1])
            i = g * n + k
            dirs[i, 0], dirs[i, 1], dirs[i, 2], pdf[i] = _invert(u0, u1, group_probe[g], row_cdf, col_cdf)
    return dirs, pdf


@njit(cache=True, error_model="numpy")
def density(probe, dirs, row_cdf, col_cdf):
    """The solid-angle density (N,) that `sample` draws direction i (N, 3) with for probe[i]: what the
    probe's sky samples weigh themselves against (the balance heuristic)."""
    nz, nphi = col_cdf.shape[1], col_cdf.shape[2]
    out = np.empty(dirs.shape[0])
    for i in range(dirs.shape[0]):
        iz, ip = _bin(dirs[i, 0], dirs[i, 1], dirs[i, 2], nz, nphi)
        out[i] = _bin_density(probe[i], iz, ip, row_cdf, col_cdf)
    return out


@njit(cache=True, error_model="numpy")
def reweigh_light_samples(value, index, dirs, mp_light, n_pdf, n, m, group_probe, row_cdf, col_cdf):
    """value[i] = Le / (n_pdf + m p_light) of the probe's light samples `index` (grouped m a (probe, round)
    group) becomes Le / (n p_guided(dir) + m p_light): the balance heuristic against guided camera rays."""
    nz, nphi = col_cdf.shape[1], col_cdf.shape[2]
    for t in range(index.shape[0]):
        i = index[t]
        iz, ip = _bin(dirs[i, 0], dirs[i, 1], dirs[i, 2], nz, nphi)
        n_p = n * _bin_density(group_probe[i // m], iz, ip, row_cdf, col_cdf)
        scale = (n_pdf + mp_light[i]) / (n_p + mp_light[i])
        for c in range(3):
            value[i, c] *= scale
