"""Guided camera rays (`quality.guiding`): a probe's first rounds learn where its light comes from, the
rest sample there.

A probe in an aisle or gallery sees a few bright openings or sunlit patches among dim walls; uniform
directions spend most rays on the walls, and the few that find the openings carry the variance
(docs/estimators.md, "Where the variance is"). So the first `pilot_rounds(quality)` rounds are traced
as before, and the luminance their rays bring in is binned per probe on an equal-area map of the
sphere (cylindrical: z = 1 − 2u, φ = 2πv, GUIDE_Z × GUIDE_PHI cells of equal solid angle). The later
rounds draw directions from the piecewise-constant density

    p(ω) = (B / 4π) · (α / B + (1 − α) · h_b / Σ h)       (b the bin of ω, B bins, α = GUIDE_UNIFORM)

by inverting its marginal (rows of z) and conditional (φ within a row) on a randomised rank-1 lattice,
so the rounds stay stratified, and each ray is weighted by 1 / (n p(ω)). The uniform share α bounds
every weight by 1/α times a uniform ray's, so a bin the pilot missed costs at most that factor in
variance, never bias. Each round is unbiased given the pilot (which only the probe's own earlier rounds
decide), so the rounds' spread remains the error estimate, and a probe's bits depend on itself alone.
"""

from __future__ import annotations

import numpy as np
from numba import njit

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


@njit(cache=True, error_model="numpy")
def guide_bins(dirs, nz, nphi):
    """The equal-area bin (of nz × nphi) of each unit direction (N, 3) → int64 (N,)."""
    out = np.empty(dirs.shape[0], np.int64)
    for i in range(dirs.shape[0]):
        z = dirs[i, 2]
        iz = min(max(int((1.0 - z) * 0.5 * nz), 0), nz - 1)
        phi = np.arctan2(dirs[i, 1], dirs[i, 0]) / (2.0 * np.pi)
        if phi < 0.0:
            phi += 1.0
        ip = min(max(int(phi * nphi), 0), nphi - 1)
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


@njit(cache=True, error_model="numpy")
def sample(u, probe, row_cdf, col_cdf):
    """Directions (N, 3) and solid-angle densities (N,) for uniforms u (N, 2), ray i drawn from the guide of
    probe[i]: the row by u0 on the marginal, the bin by u1 on its row, each remapped to place the point
    inside its bin (the inversion keeps a stratified u stratified)."""
    n, nz, nphi = u.shape[0], col_cdf.shape[1], col_cdf.shape[2]
    dirs = np.empty((n, 3))
    pdf = np.empty(n)
    for i in range(n):
        g = probe[i]
        u0, u1 = u[i, 0], u[i, 1]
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
        dirs[i, 0] = s * np.cos(phi)
        dirs[i, 1] = s * np.sin(phi)
        dirs[i, 2] = z
        pdf[i] = p_row * p_col * (nz * nphi) / (4.0 * np.pi)
    return dirs, pdf
