"""SH3 basis, projection, irradiance and deringing against analytic truth (DESIGN §2)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.special import eval_legendre

from lightprobes import sh

SQRT_PI = np.sqrt(np.pi)


def gauss_sphere(n_polar: int, axis=(0.0, 0.0, 1.0), hemisphere: bool = False):
    """Product Gauss–Legendre × uniform-azimuth quadrature about `axis`.

    Exact for polynomials of degree < 2·n_polar on the sphere (or, with `hemisphere`, on the cap
    axis·ω ≥ 0). Returns directions (n, 3) and weights (n,).
    """
    t, wt = np.polynomial.legendre.leggauss(n_polar)
    if hemisphere:
        t, wt = 0.5 * (t + 1.0), 0.5 * wt
    n_az = 2 * n_polar + 2
    phi = 2.0 * np.pi * np.arange(n_az) / n_az
    ct, ph = np.meshgrid(t, phi, indexing="ij")
    st_ = np.sqrt(1.0 - ct**2)
    local = np.stack([st_ * np.cos(ph), st_ * np.sin(ph), ct], axis=-1).reshape(-1, 3)
    weights = (wt[:, None] * np.full(n_az, 2.0 * np.pi / n_az)).reshape(-1)
    # Rotate local z onto `axis` (rotation keeps the quadrature exact).
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(helper, a)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    return local @ np.stack([e1, e2, a]), weights


def l2_clamped_cosine_irradiance(t):
    """L2 irradiance of the radiance max(0, ω·s) at n·s = t: sum_l Â_l² (2l+1)/(4π) P_l(t)."""
    bands = range(3)
    return sum(sh.A_HAT_BAND[b] ** 2 * (2 * b + 1) / (4 * np.pi) * eval_legendre(b, t) for b in bands)


def random_directions(n, seed=0):
    d = np.random.default_rng(seed).normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def test_basis_constants_are_the_exact_values_of_the_design_table():
    x, y, z = 0.48, -0.6, 0.64
    y_expected = [
        1 / (2 * SQRT_PI),
        -np.sqrt(3) / (2 * SQRT_PI) * y,
        np.sqrt(3) / (2 * SQRT_PI) * z,
        -np.sqrt(3) / (2 * SQRT_PI) * x,
        np.sqrt(15) / (2 * SQRT_PI) * x * y,
        -np.sqrt(15) / (2 * SQRT_PI) * y * z,
        np.sqrt(5) / (4 * SQRT_PI) * (3 * z * z - 1),
        -np.sqrt(15) / (2 * SQRT_PI) * x * z,
        np.sqrt(15) / (4 * SQRT_PI) * (x * x - y * y),
    ]
    np.testing.assert_allclose(sh.sh_basis([x, y, z]), y_expected, rtol=0, atol=1e-15)
    np.testing.assert_allclose(
        [sh.Y00, sh.Y1, sh.Y2_ABS, sh.Y20, sh.Y22],
        [0.282095, 0.488603, 1.092548, 0.315392, 0.546274],
        atol=5e-7,
    )


def test_basis_is_orthonormal_under_exact_quadrature():
    dirs, w = gauss_sphere(8)
    y = sh.sh_basis(dirs)
    gram = np.einsum("ni,nj,n->ij", y, y, w)
    np.testing.assert_allclose(gram, np.eye(9), atol=1e-13)


def test_basis_accepts_any_leading_shape():
    d = random_directions(24).reshape(2, 3, 4, 3)
    assert sh.sh_basis(d).shape == (2, 3, 4, 9)
    np.testing.assert_array_equal(sh.sh_basis(d).reshape(-1, 9), sh.sh_basis(d.reshape(-1, 3)))


def test_uniform_sky_gives_pi_irradiance_for_every_normal():
    dirs, w = gauss_sphere(6)
    radiance = np.array([0.25, 1.0, 3.5])
    c = sh.project(dirs, np.broadcast_to(radiance, (len(dirs), 3)), w)
    np.testing.assert_allclose(c[0], 2 * SQRT_PI * radiance, rtol=1e-13)
    np.testing.assert_allclose(c[1:], 0.0, atol=1e-13)
    e = sh.irradiance(c[None], random_directions(500))
    assert e.shape == (1, 500, 3)
    np.testing.assert_allclose(e[0], np.broadcast_to(np.pi * radiance, (500, 3)), rtol=1e-12)


def test_single_direction_of_weight_e_projects_to_e_times_basis():
    s = np.array([[0.3, -0.5, 0.812403840463596]])
    s /= np.linalg.norm(s)
    c = sh.project(s, [[2.5]], [1.0])
    np.testing.assert_allclose(c[:, 0], 2.5 * sh.sh_basis(s[0]), rtol=1e-15)


@pytest.mark.parametrize("axis", [(0, 0, 1), (0, 1, 0), (0.3, -0.7, 0.2), (-1, -1, -1)])
def test_clamped_cosine_lobe_projects_to_a_hat_times_basis_and_gives_the_known_l2_irradiance(axis):
    s = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    # L(ω) = max(0, ω·s) is a polynomial on the hemisphere about s and zero elsewhere: exact quadrature.
    dirs, w = gauss_sphere(6, axis=s, hemisphere=True)
    c = sh.project(dirs, (dirs @ s)[:, None], w)
    np.testing.assert_allclose(c[:, 0], sh.A_HAT * sh.sh_basis(s), atol=1e-13)
    # Its L2 irradiance, written without the basis.
    normals = random_directions(300, seed=1)
    expected = l2_clamped_cosine_irradiance(normals @ s)
    np.testing.assert_allclose(sh.irradiance(c, normals)[:, 0], expected, atol=1e-12)


def test_project_accumulates_in_float64_and_supports_batches():
    dirs = random_directions(4000, seed=2).astype(np.float32)
    values = np.random.default_rng(3).random((4000, 3)).astype(np.float32)
    w = np.full(4000, 4 * np.pi / 4000, dtype=np.float32)
    c = sh.project(dirs, values, w)
    assert c.dtype == np.float64 and c.shape == (9, 3)
    batched = sh.project(np.stack([dirs, dirs[::-1]]), np.stack([values, values[::-1]]), np.stack([w, w]))
    assert batched.shape == (2, 9, 3)
    np.testing.assert_allclose(batched[0], c, rtol=1e-12)
    np.testing.assert_allclose(batched[1], c, rtol=1e-12)


def test_radiance_reproduces_a_band_limited_function():
    rng = np.random.default_rng(4)
    c = rng.normal(size=(5, 9, 3))
    d = random_directions(50, seed=5)
    expected = np.einsum("pic,mi->pmc", c, sh.sh_basis(d))
    np.testing.assert_allclose(sh.radiance(c, d), expected, rtol=1e-13)
    # Projecting the evaluated function back recovers the coefficients exactly.
    q, w = gauss_sphere(6)
    back = sh.project(q, sh.radiance(c[0], q), w)
    np.testing.assert_allclose(back, c[0], atol=1e-12)


def test_irradiance_paired_matches_the_diagonal_of_the_full_product():
    rng = np.random.default_rng(6)
    c = rng.normal(size=(7, 9, 3))
    n = random_directions(7, seed=7)
    full = sh.irradiance(c, n)
    np.testing.assert_allclose(sh.irradiance_paired(c, n), full[np.arange(7), np.arange(7)], rtol=1e-13)


def test_irradiance_refuses_bad_shapes_and_non_finite_input():
    with pytest.raises(ValueError, match="coeffs"):
        sh.irradiance(np.zeros((2, 8, 3)), [[0, 1, 0]])
    with pytest.raises(ValueError, match="normals"):
        sh.irradiance(np.zeros((2, 9, 3)), [[0, 1]])
    with pytest.raises(ValueError, match="normals: contains NaN"):
        sh.irradiance(np.zeros((2, 9, 3)), [[0, np.nan, 0]])
    with pytest.raises(ValueError, match="values"):
        sh.project(random_directions(4), np.zeros((3, 1)), np.ones(4))


# --- minimum irradiance and deringing ---------------------------------------------------------------


def ringing_coeffs(n, seed):
    """Random RGB probes with a positive mean, most of which ring below zero."""
    c = np.random.default_rng(seed).normal(size=(n, 9, 3))
    c[:, 0] = np.abs(c[:, 0]) + 2.0
    return c


def test_min_irradiance_is_a_tight_lower_bound_of_sampled_irradiance():
    c = ringing_coeffs(40, seed=8)
    dense = sh.fibonacci_sphere(100_000)
    sampled = sh.irradiance(c, dense).min(axis=1)
    exact = sh.min_irradiance(c)
    assert np.all(exact <= sampled + 1e-12)
    # The lattice's spacing (~0.01 rad) bounds how far above the true minimum its samples can sit.
    np.testing.assert_allclose(exact, sampled, atol=2e-3 * np.abs(c[:, 0]).max())


def test_min_irradiance_of_a_clamped_cosine_lobe_is_its_analytic_value():
    # E depends on t = n·s only: a fine 1-D grid finds its minimum.
    t = np.linspace(-1, 1, 2_000_001)
    s = np.array([0.0, 1.0, 0.0])
    c = (sh.A_HAT * sh.sh_basis(s))[:, None]
    np.testing.assert_allclose(sh.min_irradiance(c)[0], l2_clamped_cosine_irradiance(t).min(), atol=1e-10)


def test_dering_leaves_a_non_negative_function_unchanged_bit_for_bit():
    q, w = gauss_sphere(6)
    sky = 1.0 + 0.5 * q[:, 1:2] + 0.2 * q[:, 0:1] * q[:, 2:3]  # positive radiance
    c = np.stack([sh.project(q, np.repeat(sky, 3, axis=1), w)] * 2)
    assert np.all(sh.min_irradiance(c) > 0)
    np.testing.assert_array_equal(sh.dering(c), c)
    np.testing.assert_array_equal(sh.dering_strength(c), 0.0)


def test_dering_makes_irradiance_non_negative_for_every_normal():
    c = ringing_coeffs(120, seed=9)
    assert np.mean(sh.min_irradiance(c).min(axis=-1) < 0) > 0.3
    for per_channel in (False, True):
        d = sh.dering(c, per_channel=per_channel)
        assert sh.min_irradiance(d).min() >= -1e-12
        assert sh.irradiance(d, sh.fibonacci_sphere(10_000)).min() >= -1e-12


def test_dering_window_is_the_smallest_that_works_so_the_l2_change_is_the_least_needed():
    c = ringing_coeffs(60, seed=10)
    sigma = sh.dering_strength(c)
    fixed = sigma > 0
    assert fixed.sum() > 10
    # A slightly weaker window leaves negative irradiance: σ is minimal.
    weaker = c[fixed] * sh.window(sigma[fixed] - 1e-6)[..., None]
    assert np.all(sh.min_irradiance(weaker).min(axis=-1) < 0)
    # The L2 change grows with σ (orthonormal basis: coefficient distance = function distance), so
    # every stronger window moves the function further.
    dist = np.linalg.norm(sh.dering(c)[fixed] - c[fixed], axis=(1, 2))
    stronger = c[fixed] * sh.window(np.minimum(sigma[fixed] + 0.05, 1.0))[..., None]
    assert np.all(np.linalg.norm(stronger - c[fixed], axis=(1, 2)) >= dist)
    # Per channel never changes more than one shared window.
    per = np.linalg.norm(sh.dering(c, per_channel=True)[fixed] - c[fixed], axis=(1, 2))
    assert np.all(per <= dist + 1e-12)


def test_window_is_identity_at_zero_and_keeps_only_band_zero_at_one():
    np.testing.assert_array_equal(sh.window(0.0), np.ones(9))
    np.testing.assert_array_equal(sh.window(1.0), [1, 0, 0, 0, 0, 0, 0, 0, 0])
    h = sh.window(np.linspace(0, 1, 101))
    assert np.all(np.diff(h, axis=0) <= 0)


def test_dering_zeroes_a_channel_with_negative_mean_and_keeps_shape():
    c = ringing_coeffs(4, seed=11).reshape(2, 2, 9, 3)
    c[0, 1, :, 2] = -np.abs(c[0, 1, :, 2])
    d = sh.dering(c)
    assert d.shape == c.shape and sh.dering_strength(c).shape == (2, 2)
    np.testing.assert_array_equal(d[0, 1, :, 2], 0.0)


coefficient_sets = arrays(
    np.float64, (3, 9, 3), elements=st.floats(-10, 10, allow_nan=False, allow_infinity=False, width=32)
)


@settings(max_examples=40, deadline=None)
@given(coefficient_sets)
def test_dering_property_result_is_non_negative_and_idempotent(c):
    d = sh.dering(c)
    assert np.all(sh.min_irradiance(d) >= -1e-9 * (1 + np.abs(c).max()))
    np.testing.assert_allclose(sh.dering(d), d, atol=1e-9 * (1 + np.abs(c).max()))


@settings(max_examples=60, deadline=None)
@given(coefficient_sets, arrays(np.float64, (5, 3), elements=st.floats(-1, 1, width=32)))
def test_irradiance_property_is_linear_in_the_coefficients(c, n):
    norms = np.linalg.norm(n, axis=1)
    n = np.where(norms[:, None] > 1e-3, n / np.maximum(norms[:, None], 1e-3), [0.0, 1.0, 0.0])
    e = sh.irradiance(c, n)
    np.testing.assert_allclose(sh.irradiance(2.0 * c - c[::-1], n), 2.0 * e - e[::-1], atol=1e-9)


def test_the_shader_constants_in_the_docs_are_a_hat_times_the_basis_constants():
    from pathlib import Path

    docs = Path(__file__).resolve().parents[1] / "docs"
    folded = {
        "0.886226925": np.pi * sh.Y00,
        "1.023326708": 2 * np.pi / 3 * sh.Y1,
        "0.858085531": np.pi / 4 * sh.Y2_ABS,
        "0.247707956": np.pi / 4 * sh.Y20,
        "0.429042765": np.pi / 4 * sh.Y22,
    }
    for page in ("sh-convention.md", "volume-format.md"):
        text = (docs / page).read_text()
        for digits, value in folded.items():
            assert digits in text, (page, digits)
            assert abs(float(digits) - value) < 5e-10


@pytest.mark.parametrize("bz", [0.0, 0.3, 1.0, -2.5, 12.0])
def test_min_irradiance_in_the_degenerate_hard_case_matches_the_closed_form(bz):
    # E(n) = a + bz·z + q·(3z² − 1): Q's smallest eigenvalue is double and b is orthogonal to its
    # eigenvectors (the trust-region "hard case" for small bz). On the sphere the minimum is over z alone.
    a, q = 2.0, 0.4
    c = np.zeros((9, 1))
    c[0, 0] = a / (np.pi * sh.Y00)
    c[2, 0] = bz / (2 * np.pi / 3 * sh.Y1)
    c[6, 0] = q / (np.pi / 4 * sh.Y20)
    z = np.clip(-bz / (6 * q), -1.0, 1.0)
    expected = min(a + bz * z + q * (3 * z * z - 1), a + abs(bz) * -1 + 2 * q)
    np.testing.assert_allclose(sh.min_irradiance(c)[0], expected, rtol=0, atol=1e-12)
