"""Sky radiance against closed forms, the lat-long convention, and the Radiance .hdr format."""

from __future__ import annotations

import numpy as np
import pytest

from worker.scene import SceneError, Sky
from worker.sky import (
    float_to_rgbe,
    read_hdr,
    rgbe_to_float,
    sample_sky,
    sky_distribution,
    sky_pdf,
    sky_radiance,
    write_hdr,
)

RNG = np.random.default_rng(7)


def _random_dirs(n: int) -> np.ndarray:
    d = RNG.normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _gradient() -> Sky:
    return Sky(
        "gradient",
        zenith=np.array([0.2, 0.4, 1.0]),
        horizon=np.array([1.0, 0.9, 0.8]),
        ground=np.array([0.1, 0.05, 0.0]),
    )


def test_black_sky_is_zero_everywhere():
    np.testing.assert_array_equal(sky_radiance(Sky(), _random_dirs(100)), np.zeros((100, 3)))


def test_uniform_sky_is_constant_for_every_direction():
    out = sky_radiance(Sky("uniform", radiance=np.array([1.5, 2.0, 0.25])), _random_dirs(1000))
    assert out.dtype == np.float64 and out.shape == (1000, 3)
    np.testing.assert_array_equal(out, np.broadcast_to([1.5, 2.0, 0.25], (1000, 3)))


def test_gradient_sky_is_zenith_up_horizon_level_and_ground_down():
    sky = _gradient()
    dirs = np.array([[0, 1, 0], [1, 0, 0], [0, 0, -1], [0, -1, 0]], float)
    out = sky_radiance(sky, dirs)
    np.testing.assert_array_equal(out[0], sky.zenith)
    np.testing.assert_array_equal(out[1], sky.horizon)
    np.testing.assert_array_equal(out[2], sky.horizon)
    np.testing.assert_array_equal(out[3], sky.ground)


def test_gradient_sky_is_continuous_across_the_horizon():
    eps = 1e-9
    up = sky_radiance(_gradient(), np.array([[np.sqrt(1 - eps**2), eps, 0.0]]))
    down = sky_radiance(_gradient(), np.array([[np.sqrt(1 - eps**2), -eps, 0.0]]))
    np.testing.assert_allclose(up, down, atol=1e-8)


def test_gradient_sky_integrals_match_the_documented_closed_forms():
    # midpoint quadrature in (cos θ, φ): dω = d(cos θ) dφ, exact enough for a piecewise-linear sky
    n = 2000
    y = (np.arange(n) + 0.5) / n * 2 - 1
    dy = 2.0 / n
    dirs = np.stack([np.sqrt(1 - y * y), y, np.zeros(n)], axis=1)  # radiance depends on y only
    radiance = sky_radiance(_gradient(), dirs)
    sky = _gradient()
    total = 2 * np.pi * (radiance * dy).sum(axis=0)
    np.testing.assert_allclose(total, np.pi * (2 * sky.horizon + sky.zenith + sky.ground), rtol=1e-6)
    up = y > 0
    irradiance_up = 2 * np.pi * (radiance[up] * y[up, None] * dy).sum(axis=0)
    np.testing.assert_allclose(irradiance_up, 2 * np.pi * (sky.horizon / 6 + sky.zenith / 3), rtol=1e-6)


def test_equirect_filled_with_a_constant_returns_that_constant_everywhere():
    image = np.full((16, 32, 3), [0.3, 1.7, 5.0], dtype=np.float32)
    out = sky_radiance(Sky("equirect", image=image, scale=1.0), _random_dirs(5000))
    np.testing.assert_allclose(out, np.broadcast_to(image[0, 0], out.shape), rtol=1e-6)
    poles = np.array([[0, 1, 0], [0, -1, 0], [-1, 0, 0]], float)  # the poles and the longitude seam
    np.testing.assert_allclose(sky_radiance(Sky("equirect", image=image), poles), image[:3, 0], rtol=1e-6)


def test_equirect_scale_multiplies_the_image():
    image = np.full((4, 8, 3), 2.0, dtype=np.float32)
    out = sky_radiance(Sky("equirect", image=image, scale=0.25), _random_dirs(10))
    np.testing.assert_allclose(out, 0.5)


def _texel_centre_direction(row: int, col: int, h: int, w: int) -> np.ndarray:
    theta = np.pi * (row + 0.5) / h  # from +Y
    phi = 2 * np.pi * ((col + 0.5) / w - 0.5)  # from +X towards +Z
    return np.array([np.sin(theta) * np.cos(phi), np.cos(theta), np.sin(theta) * np.sin(phi)])


def test_equirect_texel_centres_return_their_texel_exactly():
    h, w = 6, 12
    image = RNG.random((h, w, 3)).astype(np.float32)
    dirs = np.array([_texel_centre_direction(r, c, h, w) for r in range(h) for c in range(w)])
    out = sky_radiance(Sky("equirect", image=image), dirs)
    np.testing.assert_allclose(out, image.reshape(-1, 3), rtol=1e-5, atol=1e-6)


def test_equirect_convention_centre_column_is_plus_x_and_longitude_grows_towards_plus_z():
    h, w = 8, 16
    image = np.zeros((h, w, 3), np.float32)
    image[h // 2 - 1 : h // 2 + 1, w // 2 - 1 : w // 2 + 1] = [1, 0, 0]  # around the centre: +X
    image[h // 2 - 1 : h // 2 + 1, 3 * w // 4 - 1 : 3 * w // 4 + 1] = [0, 1, 0]  # three quarters: +Z
    image[0] = [0, 0, 1]  # the top row: +Y
    out = sky_radiance(
        Sky("equirect", image=image), np.array([[1, 0, 0], [0, 0, 1], [0, 1, 0], [0, 0, -1]], float)
    )
    np.testing.assert_allclose(out[:3], np.eye(3), atol=1e-6)
    np.testing.assert_allclose(out[3], 0, atol=1e-6)


def test_equirect_interpolates_bilinearly_between_texel_centres():
    h, w = 4, 8
    image = np.zeros((h, w, 3), np.float32)
    image[1, 3] = 1.0
    a, b = _texel_centre_direction(1, 3, h, w), _texel_centre_direction(1, 4, h, w)
    # halfway in longitude along the same latitude: the mean of the two texels
    theta = np.arccos(a[1])
    phi = (np.arctan2(a[2], a[0]) + np.arctan2(b[2], b[0])) / 2
    mid = np.array([[np.sin(theta) * np.cos(phi), np.cos(theta), np.sin(theta) * np.sin(phi)]])
    np.testing.assert_allclose(sky_radiance(Sky("equirect", image=image), mid), 0.5, atol=1e-6)


def test_rgbe_decodes_as_radiance_does():
    # (m + 0.5) · 2^(e − 136): e = 129 gives (m + 0.5) / 128
    out = rgbe_to_float(np.array([[127, 63, 0, 129], [0, 0, 0, 0]], np.uint8))
    np.testing.assert_allclose(out, [[127.5 / 128, 63.5 / 128, 0.5 / 128], [0, 0, 0]])


@pytest.mark.parametrize("width", [4, 8, 300])  # flat below 8 texels, run-length framed from 8
def test_hdr_write_then_read_round_trips_within_rgbe_precision(width):
    image = (RNG.random((5, width, 3)) * [[[100.0, 1.0, 0.01]]]).astype(np.float32)
    image[0, 0] = 0.0
    back = read_hdr(write_hdr(image))
    assert back.shape == image.shape and back.dtype == np.float32
    assert (np.abs(back - image) <= image.max(axis=-1, keepdims=True) / 128).all()
    np.testing.assert_array_equal(back[0, 0], 0.0)
    np.testing.assert_array_equal(float_to_rgbe(back), float_to_rgbe(image))


def test_hdr_run_length_runs_decode():
    w = 10
    header = f"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 1 +X {w}\n".encode()
    # each channel one run of 10 equal bytes: 128 + 10, value
    line = bytes([2, 2, 0, w]) + bytes([138, 64, 138, 32, 138, 16, 138, 130])
    out = read_hdr(header + line)
    np.testing.assert_allclose(out, np.broadcast_to([64.5 / 64, 32.5 / 64, 16.5 / 64], (1, w, 3)))


def test_hdr_bottom_up_orientation_is_flipped_to_top_down():
    image = np.arange(2 * 8 * 3, dtype=np.float32).reshape(2, 8, 3) + 1
    data = write_hdr(image).replace(b"-Y 2 +X 8", b"+Y 2 +X 8")
    np.testing.assert_array_equal(read_hdr(data), read_hdr(write_hdr(image))[::-1])


@pytest.mark.parametrize(
    ("data", "reason"),
    [
        (b"P6\n", "not a Radiance"),
        (b"#?RADIANCE\nFORMAT=32-bit_rle_xyze\n\n-Y 1 +X 1\n\0\0\0\0", "FORMAT"),
        (b"#?RADIANCE\n\n+X 1 -Y 1\n\0\0\0\0", "resolution"),
        (b"#?RADIANCE\n\n-Y 2 +X 2\n\0\0\0\0", "truncated"),
        (b"#?RADIANCE\n\n-Y 1 +X 8\n\x02\x02\x00\x09", "corrupt"),
    ],
)
def test_bad_hdr_is_refused_with_the_reason(data, reason):
    with pytest.raises(SceneError) as err:
        read_hdr(data, "settings.sky.image")
    assert err.value.field == "settings.sky.image"
    assert reason in err.value.reason


# --- importance sampling of an equirect sky ------------------------------------------------------------


def _hdr_sky(h=16, w=32) -> Sky:
    image = np.random.default_rng(3).random((h, w, 3)).astype(np.float32) * 0.1  # the same sky in any test order
    image[3, 20] = [500.0, 400.0, 300.0]  # a sun
    return Sky("equirect", image=image)


def test_sky_pdf_integrates_to_one_over_the_sphere():
    dist = sky_distribution(_hdr_sky())
    n = 200_000
    y = (np.arange(n) + 0.5) / n * 2 - 1  # Fibonacci lattice: equal-area points
    phi = np.arange(n) * np.pi * (3 - np.sqrt(5))
    r = np.sqrt(1 - y * y)
    dirs = np.stack([r * np.cos(phi), y, r * np.sin(phi)], axis=1)
    assert sky_pdf(dist, dirs).mean() * 4 * np.pi == pytest.approx(1.0, rel=2e-3)


def test_sampled_directions_carry_the_pdf_that_sky_pdf_gives_them():
    dist = sky_distribution(_hdr_sky())
    dirs, pdf = sample_sky(dist, RNG.random((5000, 2)))
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0, rtol=1e-12)
    np.testing.assert_allclose(sky_pdf(dist, dirs), pdf, rtol=1e-9)


def test_importance_sampled_sky_integral_matches_quadrature_with_low_variance():
    sky = _hdr_sky()
    dist = sky_distribution(sky)
    rng = np.random.default_rng(11)  # its own stream: the module's depends on which tests ran before
    count = 200_000
    dirs, pdf = sample_sky(dist, rng.random((count, 2)))
    lum = sky_radiance(sky, dirs) @ [0.2126, 0.7152, 0.0722] / pdf
    # closed form of ∫ L dω for the piecewise-bilinear lookup is awkward; a fine quadrature stands in
    n = 400_000
    y = (np.arange(n) + 0.5) / n * 2 - 1
    phi = np.arange(n) * np.pi * (3 - np.sqrt(5))
    r = np.sqrt(1 - y * y)
    grid = np.stack([r * np.cos(phi), y, r * np.sin(phi)], axis=1)
    truth = (sky_radiance(sky, grid) @ [0.2126, 0.7152, 0.0722]).mean() * 4 * np.pi
    # unbiased: within four standard errors of the estimate (about 1.5 % here)
    assert lum.mean() == pytest.approx(truth, abs=4 * lum.std() / np.sqrt(count))
    d = rng.normal(size=(count, 3))
    uniform = (sky_radiance(sky, d / np.linalg.norm(d, axis=1, keepdims=True)) @ [0.2126, 0.7152, 0.0722]) * 4 * np.pi
    assert lum.std() < uniform.std() / 4


def test_a_constant_equirect_sky_is_sampled_uniformly_over_the_sphere():
    dist = sky_distribution(Sky("equirect", image=np.ones((8, 16, 3), np.float32)))
    _, pdf = sample_sky(dist, RNG.random((1000, 2)))
    np.testing.assert_allclose(pdf, 1 / (4 * np.pi), rtol=1e-9)


def test_only_equirect_skies_have_a_sampling_distribution():
    assert sky_distribution(Sky()) is None
    assert sky_distribution(Sky("uniform", radiance=np.ones(3))) is None
