"""Octahedral mapping y-up-v1: exact round trips, texel addressing and texel areas (DESIGN §2)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lightprobes import octahedral as oct_


def unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def random_directions(n, seed=0):
    return unit(np.random.default_rng(seed).normal(size=(n, 3)))


def test_formula_on_named_directions():
    # +Y at the centre, ±X and ±Z at the edge midpoints, −Y at the corners (sgn(0) = +1).
    cases = {
        (0, 1, 0): (0, 0),
        (1, 0, 0): (1, 0),
        (-1, 0, 0): (-1, 0),
        (0, 0, 1): (0, 1),
        (0, 0, -1): (0, -1),
        (0, -1, 0): (1, 1),
        (1, 1, 1): (1 / 3, 1 / 3),
        (1, -1, 1): (2 / 3, 2 / 3),
        (-1, -1, 2): (-0.5, 0.75),
    }
    for d, p in cases.items():
        np.testing.assert_allclose(oct_.encode(d), p, atol=1e-15, err_msg=str(d))


def test_decode_inverts_encode_for_random_directions():
    d = random_directions(200_000)
    np.testing.assert_allclose(oct_.decode(oct_.encode(d)), d, atol=1e-15)


def test_round_trip_on_the_fold_and_the_axes():
    # Directions on the equator (y = 0), in the coordinate planes and at the poles.
    t = np.linspace(0, 2 * np.pi, 721)
    special = np.concatenate(
        [
            np.stack([np.cos(t), np.zeros_like(t), np.sin(t)], -1),
            np.stack([np.cos(t), np.sin(t), np.zeros_like(t)], -1),
            np.stack([np.zeros_like(t), np.cos(t), np.sin(t)], -1),
        ]
    )
    np.testing.assert_allclose(oct_.decode(oct_.encode(special)), unit(special), atol=1e-15)


def test_encode_maps_into_the_square_and_ignores_length():
    d = random_directions(10_000, seed=1)
    p = oct_.encode(d)
    assert p.shape == (10_000, 2) and np.all(np.abs(p) <= 1.0)
    np.testing.assert_allclose(oct_.encode(d * 7.5), p, atol=1e-15)
    # Upper hemisphere inside the diamond |p_u| + |p_v| <= 1, lower hemisphere outside.
    inside = np.abs(p).sum(axis=1) <= 1.0 + 1e-15
    np.testing.assert_array_equal(inside[d[:, 1] > 1e-9], True)
    np.testing.assert_array_equal(inside[d[:, 1] < -1e-9], False)


def test_decode_of_encoded_square_points_round_trips():
    u = np.random.default_rng(2).uniform(-1, 1, size=(50_000, 2))
    np.testing.assert_allclose(oct_.encode(oct_.decode(u)), u, atol=1e-14)


@pytest.mark.parametrize("r", [1, 2, 5, 12, 16, 64])
def test_texel_centre_direction_maps_back_to_the_same_texel(r):
    dirs = oct_.texel_directions(r)
    assert dirs.shape == (r, r, 3)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=-1), 1.0, atol=1e-15)
    uv = oct_.texel_of(dirs, r)
    v_idx, u_idx = np.meshgrid(np.arange(r), np.arange(r), indexing="ij")
    np.testing.assert_array_equal(uv[..., 0], u_idx)
    np.testing.assert_array_equal(uv[..., 1], v_idx)


def test_tile_index_order_is_v_then_u_with_u_along_x_and_v_along_z():
    r = 12
    dirs = oct_.texel_directions(r)
    # Along the tile's middle row (v fixed near centre), u grows with x; down the column, v with z.
    assert np.all(np.diff(dirs[r // 2, :, 0]) > 0)
    assert np.all(np.diff(dirs[:, r // 2, 2]) > 0)
    np.testing.assert_allclose(oct_.texel_centres(r)[3, 7], [2 * 7.5 / r - 1, 2 * 3.5 / r - 1])


def test_texel_of_clamps_the_square_border_into_the_tile():
    uv = oct_.texel_of([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [-1.0, 0.0, 0.0]], 8)
    np.testing.assert_array_equal(uv, [[7, 4], [7, 7], [0, 4]])


@pytest.mark.parametrize("r", [4, 12, 32])
def test_texel_solid_angles_cover_the_sphere_with_a_bounded_ratio(r):
    a = oct_.texel_solid_angles(r)
    np.testing.assert_allclose(a.sum(), 4 * np.pi, rtol=1e-9)
    assert np.all(a > 0)
    # Density ranges from 1 (octahedron vertices) to 3√3 (face centres): the ratio stays below it.
    assert 1.0 < a.max() / a.min() < 3 * np.sqrt(3)


def test_texel_solid_angles_agree_with_monte_carlo_counts():
    r = 6
    d = random_directions(2_000_000, seed=3)
    uv = oct_.texel_of(d, r)
    counts = np.zeros((r, r))
    np.add.at(counts, (uv[:, 1], uv[:, 0]), 1)
    # each count is binomial: within 5 of its standard deviations (about 2 % of the texel's area here)
    p = oct_.texel_solid_angles(r) / (4 * np.pi)
    sigma = np.sqrt(len(d) * p * (1 - p))
    assert np.all(np.abs(counts - len(d) * p) < 5 * sigma), np.abs(counts - len(d) * p).max() / sigma.max()


def test_bad_input_is_refused_with_the_field_named():
    with pytest.raises(ValueError, match="directions: expected shape"):
        oct_.encode([[1.0, 0.0]])
    with pytest.raises(ValueError, match="directions: contains NaN"):
        oct_.encode([[np.nan, 0.0, 1.0]])
    with pytest.raises(ValueError, match="zero vector"):
        oct_.encode([[0.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="resolution"):
        oct_.texel_directions(0)
    with pytest.raises(ValueError, match="resolution"):
        oct_.texel_of([[0.0, 1.0, 0.0]], 2.5)


def test_metadata_constant_names_the_formula():
    assert oct_.OCTAHEDRAL == "y-up-v1"
    assert oct_.OCTAHEDRAL_FORMULA.startswith("y-up-v1:")


finite = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)


@settings(max_examples=200, deadline=None)
@given(st.tuples(finite, finite, finite).filter(lambda v: sum(abs(c) for c in v) > 1e-6))
def test_round_trip_property_for_any_non_zero_vector(v):
    d = unit(v)
    np.testing.assert_allclose(oct_.decode(oct_.encode(d)), d, atol=1e-14)
