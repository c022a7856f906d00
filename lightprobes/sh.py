"""Real L2 spherical harmonics in meep's order with Condon–Shortley signs (DESIGN §2).

Coefficient arrays are ``(..., 9)`` per channel or ``(..., 9, 3)`` for RGB, index ``i`` as in the table
of DESIGN §2. Directions are unit vectors ``(..., 3)`` in a right-handed, +Y-up frame.
"""

from __future__ import annotations

import numpy as np

_SQRT_PI = np.sqrt(np.pi)
Y00 = 1.0 / (2.0 * _SQRT_PI)  # 0.282095
Y1 = np.sqrt(3.0) / (2.0 * _SQRT_PI)  # 0.488603
Y2_ABS = np.sqrt(15.0) / (2.0 * _SQRT_PI)  # 1.092548
Y20 = np.sqrt(5.0) / (4.0 * _SQRT_PI)  # 0.315392
Y22 = np.sqrt(15.0) / (4.0 * _SQRT_PI)  # 0.546274

#: Band of each coefficient index.
BAND = np.array([0, 1, 1, 1, 2, 2, 2, 2, 2])
#: Clamped-cosine convolution constants Â_l (Ramamoorthi & Hanrahan 2001), per band.
A_HAT_BAND = np.array([np.pi, 2.0 * np.pi / 3.0, np.pi / 4.0])
#: Â per coefficient index, so irradiance is ``sum_i A_HAT[i] * c_i * Y_i(n)``.
A_HAT = A_HAT_BAND[BAND]
#: Rec. 709 luminance weights, to rank RGB light with one number.
LUMINANCE = np.array([0.2126, 0.7152, 0.0722])


def sh_basis(directions: np.ndarray) -> np.ndarray:
    """Evaluate the 9 basis functions.

    directions : float array, shape (..., 3), unit length (not renormalised here).
    Returns float64, shape (..., 9).
    """
    d = np.asarray(directions, dtype=np.float64)
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    out = np.empty(d.shape[:-1] + (9,), dtype=np.float64)
    out[..., 0] = Y00
    out[..., 1] = -Y1 * y
    out[..., 2] = Y1 * z
    out[..., 3] = -Y1 * x
    out[..., 4] = Y2_ABS * x * y
    out[..., 5] = -Y2_ABS * y * z
    out[..., 6] = Y20 * (3.0 * z * z - 1.0)
    out[..., 7] = -Y2_ABS * x * z
    out[..., 8] = Y22 * (x * x - y * y)
    return out


def _as_array(name: str, value, axis: int, size: int, expected: str) -> np.ndarray:
    """float64 array whose `axis` has `size` entries and whose values are all finite."""
    a = np.asarray(value, dtype=np.float64)
    if a.ndim < -axis or a.shape[axis] != size:
        raise ValueError(f"{name}: expected shape {expected}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains NaN or Inf")
    return a


def _as_directions(name: str, directions) -> np.ndarray:
    return _as_array(name, directions, -1, 3, "(..., 3)")


def _as_coeffs(name: str, coeffs) -> np.ndarray:
    return _as_array(name, coeffs, -2, 9, "(..., 9, C)")


def project(directions, values, weights) -> np.ndarray:
    """Project sampled radiance into SH coefficients: ``c_i = sum_k w_k L_k Y_i(d_k)``.

    The weights are the samples' quadrature weights (``1 / (n pdf)`` for Monte Carlo, ``4π / n`` for
    uniform sphere samples), so the sum estimates ``∫ L(ω) Y_i(ω) dω``. Leading batch shapes (one per
    probe, say) broadcast.

    directions : float (..., n, 3) unit vectors
    values     : float (..., n, C) radiance per sample and channel
    weights    : float (..., n)
    Returns float64 (..., 9, C), accumulated in float64.
    """
    d = _as_directions("directions", directions)
    v = np.asarray(values, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    if d.ndim < 2:
        raise ValueError(f"directions: expected shape (..., n, 3), got {d.shape}")
    n = d.shape[-2]
    if v.ndim < 2 or v.shape[-2] != n:
        raise ValueError(f"values: expected shape (..., {n}, C), got {v.shape}")
    if w.ndim < 1 or w.shape[-1] != n:
        raise ValueError(f"weights: expected shape (..., {n}), got {w.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError("values: contains NaN or Inf")
    if not np.all(np.isfinite(w)):
        raise ValueError("weights: contains NaN or Inf")
    return np.einsum("...ni,...nc,...n->...ic", sh_basis(d), v, w)


def _evaluate(c: np.ndarray, d: np.ndarray) -> np.ndarray:
    """sum_i c_i Y_i(d) for every leading index of c and of d: (*P, 9, C) x (*M, 3) -> (*P, *M, C)."""
    flat_c = c.reshape((-1, 9, c.shape[-1]))
    basis = sh_basis(d.reshape((-1, 3)))
    out = np.einsum("pic,mi->pmc", flat_c, basis)
    return out.reshape(c.shape[:-2] + d.shape[:-1] + c.shape[-1:])


def radiance(coeffs, directions) -> np.ndarray:
    """Radiance ``L(d) = sum_i c_i Y_i(d)`` of every probe in every direction.

    coeffs     : float (*P, 9, C) radiance SH, e.g. (P, 9, 3); (9, C) for one probe
    directions : float (*M, 3) unit vectors, e.g. (M, 3)
    Returns float64 (*P, *M, C).
    """
    return _evaluate(_as_coeffs("coeffs", coeffs), _as_directions("directions", directions))


def irradiance(coeffs, normals) -> np.ndarray:
    """Irradiance ``E(n) = sum_i Â_l(i) c_i Y_i(n)`` of every probe for every normal.

    coeffs  : float (*P, 9, C) radiance SH, e.g. (P, 9, 3); (9, C) for one probe
    normals : float (*M, 3) unit normals, e.g. (M, 3)
    Returns float64 (*P, *M, C).
    """
    c = _as_coeffs("coeffs", coeffs)
    return _evaluate(c * A_HAT[:, None], _as_directions("normals", normals))


def irradiance_paired(coeffs, normals) -> np.ndarray:
    """Irradiance of probe k for normal k (one normal per coefficient set, as a sampler needs).

    coeffs  : float (..., 9, C)
    normals : float (..., 3), the same leading shape as coeffs
    Returns float64 (..., C).
    """
    c = _as_coeffs("coeffs", coeffs)
    d = _as_directions("normals", normals)
    if c.shape[:-2] != d.shape[:-1]:
        raise ValueError(f"normals: leading shape {d.shape[:-1]} does not match coeffs {c.shape[:-2]}")
    return np.einsum("...ic,...i->...c", c * A_HAT[:, None], sh_basis(d))


# --- Minimum irradiance and deringing --------------------------------------------------------------
#
# On the unit sphere the L2 irradiance of one channel is a quadratic polynomial,
# E(n) = a + b·n + nᵀ Q n with Q symmetric and traceless (band 0 → a, band 1 → b, band 2 → Q), so its
# minimum over all normals is a trust-region subproblem with a closed dual: for every μ ≤ λ_min(Q),
# g(μ) = a + μ − ¼ Σ_k β_k² / (λ_k − μ) (β = b in Q's eigenbasis) is a lower bound of min E, and the
# maximum of g is min E itself (strong duality of the S-lemma). Newton on the secular equation gives
# the exact minimum, every iterate a certified lower bound: no sampling of normals can miss a dip.
#
# Sloan, "Deringing Spherical Harmonics" (SIGGRAPH Asia 2017): multiplying band l by a window h_l
# shrinks the ringing lobes that make L2 irradiance negative, without any rotation. We use the
# Hanning window h_l(σ) = (1 + cos(π l σ)) / 2 for l σ < 1, else 0 (window width 1/σ). σ = 0 is the
# identity; σ = 1 keeps band 0 only (a constant, non-negative when c_0 ≥ 0). Every h_l decreases
# monotonically in σ, so the L2 change grows with σ and the smallest σ that makes the irradiance
# non-negative is the least change the window family allows; it is found per probe by bisection.

_MU_ITERATIONS = 12  # Newton steps: 10 reach float64 precision on 100k random and near-hard-case probes
DERING_ITERATIONS = 32  # σ to 2e-10: far below float32 storage precision


def fibonacci_sphere(n: int) -> np.ndarray:
    """n nearly uniform unit directions (spherical Fibonacci lattice), float64 (n, 3), deterministic."""
    k = np.arange(n, dtype=np.float64) + 0.5
    y = 1.0 - 2.0 * k / n
    r = np.sqrt(np.maximum(0.0, 1.0 - y * y))
    phi = k * np.pi * (3.0 - np.sqrt(5.0))
    return np.stack([r * np.cos(phi), y, r * np.sin(phi)], axis=-1)


def window(sigma) -> np.ndarray:
    """Hanning window factors per coefficient.

    sigma : float (...,) in [0, 1]; 0 = no change, 1 = band 0 only.
    Returns float64 (..., 9), the factor of each coefficient index.
    """
    s = np.asarray(sigma, dtype=np.float64)[..., None]
    ls = BAND * s
    return np.where(ls < 1.0, 0.5 * (1.0 + np.cos(np.pi * ls)), 0.0)


def _quadratic_form(c: np.ndarray):
    """Irradiance of (..., 9, C) coefficients as E(n) = a + b·n + nᵀQn on the unit sphere.

    Returns a (..., C), b (..., C, 3), Q (..., C, 3, 3).
    """
    k = np.moveaxis(c, -2, -1) * A_HAT  # (..., C, 9)
    a = Y00 * k[..., 0]
    b = Y1 * np.stack([-k[..., 3], -k[..., 1], k[..., 2]], axis=-1)
    # 3z² − 1 = 2z² − x² − y² on the sphere, which makes Q traceless.
    xx = Y22 * k[..., 8] - Y20 * k[..., 6]
    yy = -Y22 * k[..., 8] - Y20 * k[..., 6]
    zz = 2.0 * Y20 * k[..., 6]
    xy = 0.5 * Y2_ABS * k[..., 4]
    yz = -0.5 * Y2_ABS * k[..., 5]
    xz = -0.5 * Y2_ABS * k[..., 7]
    q = np.stack(
        [np.stack([xx, xy, xz], -1), np.stack([xy, yy, yz], -1), np.stack([xz, yz, zz], -1)], axis=-2
    )
    return a, b, q


def _sphere_min(lam: np.ndarray, beta: np.ndarray) -> np.ndarray:
    """min over |y| = 1 of Σ λ_k y_k² + β_k y_k, λ ascending (..., 3), β (..., 3).

    Newton on ψ(μ) = 1/‖y(μ)‖ − 1, ‖y(μ)‖² = Σ β_k² / (4(λ_k − μ)²) (Moré & Sorensen 1983): ψ is
    concave and decreasing for μ < λ_min, so after the first step the iterates approach the root
    from the right, quadratically. Every μ < λ_min gives the lower bound
    g(μ) = μ − Σ β_k² / (4(λ_k − μ)), equal to the minimum at the root. In the hard case (no root
    below λ_min) μ is held just below λ_min, where g is the exact minimum.
    """
    lam_min = lam[..., 0]
    b2 = 0.25 * beta * beta
    # μ must stay strictly below λ_min for the bound to hold, unless β = 0 (then min = λ_min exactly).
    top = np.where(np.any(b2 > 0.0, axis=-1), np.nextafter(lam_min, -np.inf), lam_min)
    mu = np.minimum(lam_min - np.sqrt(np.sum(b2, axis=-1)), top)  # ‖y(μ)‖ ≤ 1: left of the root
    for _ in range(_MU_ITERATIONS):
        gap = lam - mu[..., None]
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):  # β = 0: no step
            s = np.sum(b2 / (gap * gap), axis=-1)
            ds = np.sum(2.0 * b2 / (gap * gap * gap), axis=-1)
            step = (1.0 - np.sqrt(s)) * 2.0 * s / ds  # −ψ/ψ', ψ' = −½ s^-3/2 ds
        mu = np.minimum(np.where(np.isfinite(step), mu + step, mu), top)
    gap = lam - mu[..., None]
    with np.errstate(divide="ignore", invalid="ignore"):
        terms = np.where(b2 > 0.0, b2 / gap, 0.0)
    return mu - np.sum(terms, axis=-1)


def min_irradiance(coeffs) -> np.ndarray:
    """The exact minimum over all normals of each probe's L2 irradiance, per channel.

    coeffs : float (*P, 9, C) radiance SH. Returns float64 (*P, C) (a lower bound tight to ~1e-15
    relative; negative where the SH rings below zero).
    """
    c = _as_coeffs("coeffs", coeffs)
    a, b, q = _quadratic_form(c)
    lam, vec = np.linalg.eigh(q)
    beta = np.einsum("...ji,...j->...i", vec, b)
    return a + _sphere_min(lam, beta)


def _dering_strength(a, lam, beta, per_channel: bool) -> np.ndarray:
    """Bisection on σ; a (P, C), lam and beta (P, C, 3) of the unwindowed irradiance."""

    def feasible(sigma):  # sigma (P,) or (P, C)
        h = window(sigma if per_channel else sigma[:, None])  # (P, C, 9)
        e = h[..., 0] * a + _sphere_min(h[..., 4:5] * lam, h[..., 1:2] * beta)
        return e >= 0.0 if per_channel else np.all(e >= 0.0, axis=-1)

    shape = a.shape if per_channel else a.shape[:1]
    lo, hi = np.zeros(shape), np.ones(shape)
    for _ in range(DERING_ITERATIONS):
        mid = 0.5 * (lo + hi)
        ok = feasible(mid)
        hi = np.where(ok, mid, hi)
        lo = np.where(ok, lo, mid)
    return hi


def dering_strength(coeffs, per_channel: bool = False) -> np.ndarray:
    """The smallest window strength σ that makes each probe's irradiance non-negative for all normals.

    coeffs      : float (*P, 9, C) radiance SH
    per_channel : False (default) finds one σ per probe for all its channels, so each band keeps its
                  colour; True finds one per channel (a smaller change, may shift hue)
    Returns float64 (*P,) or (*P, C) in [0, 1]; exactly 0 where the irradiance is already
    non-negative. Channels with a negative band-0 coefficient cannot be fixed by a window and do not
    count here (``dering`` sets them to zero).
    """
    c = _as_coeffs("coeffs", coeffs)
    flat = c.reshape((-1,) + c.shape[-2:])
    flat = np.where(flat[:, :1, :] < 0.0, 0.0, flat)
    a, b, q = _quadratic_form(flat)
    lam, vec = np.linalg.eigh(q)
    beta = np.einsum("...ji,...j->...i", vec, b)
    ok = a + _sphere_min(lam, beta) >= 0.0  # (P, C)
    if not per_channel:
        ok = np.all(ok, axis=-1)
    sigma = np.zeros(ok.shape)
    need = np.flatnonzero(~ok.reshape(ok.shape[0], -1).all(axis=-1))
    if need.size:
        s = _dering_strength(a[need], lam[need], beta[need], per_channel)
        sigma[need] = np.where(ok[need], 0.0, s)
    return sigma.reshape(c.shape[:-2] + sigma.shape[1:])


def dering(coeffs, per_channel: bool = False) -> np.ndarray:
    """Window each probe just enough that its irradiance is non-negative for every normal.

    coeffs : float (*P, 9, C) radiance SH. Returns float64 (*P, 9, C): probes whose irradiance is
    already non-negative come back unchanged, bit for bit; channels whose band-0 coefficient is
    negative (an everywhere-negative mean, unphysical) come back as zero. See ``dering_strength``.
    """
    c = _as_coeffs("coeffs", coeffs)
    sigma = dering_strength(c, per_channel=per_channel)
    if per_channel:
        h = np.swapaxes(window(sigma), -1, -2)  # (*P, 9, C)
        untouched = sigma[..., None, :] == 0.0
    else:
        h = window(sigma)[..., None]  # (*P, 9, 1)
        untouched = sigma[..., None, None] == 0.0
    out = np.where(untouched, c, c * h)
    return np.where(c[..., :1, :] < 0.0, 0.0, out)
