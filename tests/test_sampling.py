"""Direction and point generators: forward-then-inverse round trips, pdfs that integrate to one,
moments that match their distribution, and uniforms that do not depend on the batch."""

from __future__ import annotations

import numpy as np
import pytest

from worker import sampling as s

U = np.random.default_rng(0).random((20000, 2))


def test_uniform_sphere_round_trips_and_has_zero_mean():
    w = s.sample_uniform_sphere(U)
    np.testing.assert_allclose(np.linalg.norm(w, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(s.invert_uniform_sphere_sample(w), U, atol=1e-9)
    assert np.abs(w.mean(0)).max() < 0.02
    assert s.uniform_sphere_pdf() * 4 * np.pi == pytest.approx(1.0)


def test_cosine_hemisphere_round_trips_and_matches_its_pdf():
    w = s.sample_cosine_hemisphere(U)
    np.testing.assert_allclose(np.linalg.norm(w, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(s.invert_cosine_hemisphere_sample(w), U, atol=1e-9)
    # E[cosθ] under pdf cosθ/π is 2/3; the pdf integrates to one over the hemisphere.
    assert w[:, 2].mean() == pytest.approx(2 / 3, abs=0.01)
    v = s.sample_uniform_sphere(U)
    up = v[:, 2] > 0
    assert (s.cosine_hemisphere_pdf(v[:, 2]) * up).mean() * 4 * np.pi == pytest.approx(1.0, abs=0.02)


def test_cone_samples_stay_in_the_cone_and_round_trip():
    cos_max = np.cos(np.radians(0.27))
    w = s.sample_uniform_cone(U, cos_max)
    assert (w[:, 2] >= cos_max - 1e-15).all()
    np.testing.assert_allclose(s.invert_uniform_cone_sample(w, cos_max), U, atol=1e-6)
    assert s.uniform_cone_pdf(cos_max) == pytest.approx(1 / (2 * np.pi * (1 - cos_max)))
    assert s.uniform_cone_pdf(1.0) == np.inf


def test_triangle_samples_are_uniform_by_area_and_round_trip():
    v0, v1, v2 = (np.broadcast_to(np.array(p, float), (len(U), 3)) for p in ([0, 0, 0], [2, 0, 0], [0, 1, 0]))
    p = s.sample_triangle(U, v0, v1, v2)
    np.testing.assert_allclose(s.invert_triangle_sample(p, v0, v1, v2), U, atol=1e-9)
    # The centroid of a uniform density is the vertex mean.
    np.testing.assert_allclose(p.mean(0), [2 / 3, 1 / 3, 0], atol=0.01)
    assert s.triangle_area_pdf(np.array([0.0, 2.0])).tolist() == [0.0, 0.5]


def test_spherical_fibonacci_integrates_low_order_harmonics_exactly_enough():
    w = s.spherical_fibonacci(4096)
    np.testing.assert_allclose(np.linalg.norm(w, axis=1), 1.0, atol=1e-12)
    assert np.abs(w.mean(0)).max() < 1e-3
    assert (w[:, 1] ** 2).mean() == pytest.approx(1 / 3, abs=1e-3)


def test_random_rotations_are_orthonormal_and_uniform():
    r = s.random_rotation(np.random.default_rng(1).random((5000, 3)))
    np.testing.assert_allclose(
        np.einsum("kij,kil->kjl", r, r), np.broadcast_to(np.eye(3), r.shape), atol=1e-12
    )
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-12)
    # A uniform rotation sends a fixed axis to a uniform direction.
    assert np.abs(r[:, :, 2].mean(0)).max() < 0.05


def test_orthonormal_frame_is_right_handed_for_any_normal():
    n = s.sample_uniform_sphere(U[:1000])
    n = np.concatenate([n, [[0, 0, 1.0], [0, 0, -1.0]]])
    t, b = s.orthonormal_frame(n)
    np.testing.assert_allclose(np.cross(t, b), n, atol=1e-12)
    np.testing.assert_allclose((t * n).sum(1), 0.0, atol=1e-12)


def test_hash_uniforms_depend_only_on_key_and_counter():
    keys = s.probe_keys(5, np.array([0, 1, 2, 3]))
    counters = np.array([7, 7, 8, 9])
    all_at_once = s.hash_uniforms(keys, counters, stream=3, dims=4)
    one_by_one = np.concatenate(
        [s.hash_uniforms(keys[i : i + 1], counters[i : i + 1], 3, 4) for i in range(4)]
    )
    assert all_at_once.tobytes() == one_by_one.tobytes()
    assert ((all_at_once >= 0) & (all_at_once < 1)).all()
    big = s.hash_uniforms(np.repeat(keys[:1], 100000), np.arange(100000), stream=1, dims=2)
    assert big.mean() == pytest.approx(0.5, abs=0.005)
    assert abs(np.corrcoef(big[:, 0], big[:, 1])[0, 1]) < 0.01
    assert not np.array_equal(s.hash_uniforms(keys, counters, 4, 4), all_at_once)


def test_lattice_points_cover_the_square_evenly_and_each_is_uniform():
    keys = s.probe_keys(0, np.arange(4000))
    lat = s.lattice_uniforms(keys, np.zeros(4000), stream=9, n=64, permute=True)
    assert ((lat >= 0) & (lat < 1)).all()
    # Each group covers every 1/8 × 1/8 cell exactly once per row stratum (64 points, rank-1 lattice).
    first = lat[0]
    assert len(np.unique(np.floor(first[:, 0] * 64))) == 64
    # Across groups, any one sample position is uniform (the shift randomises it).
    assert lat[:, 5].mean(0) == pytest.approx([0.5, 0.5], abs=0.02)


def test_discrete_sampling_follows_its_weights_per_row_and_remaps():
    weights = np.array([[1.0, 0.0, 3.0], [0.0, 2.0, 2.0]])
    cdf = s.discrete_cdf(weights)
    u = np.random.default_rng(2).random(40000)
    rows = np.repeat([0, 1], 20000)
    idx, u2 = s.sample_discrete_remapped(u, cdf, rows)
    np.testing.assert_allclose(np.bincount(idx[:20000], minlength=3) / 20000, [0.25, 0, 0.75], atol=0.01)
    np.testing.assert_allclose(np.bincount(idx[20000:], minlength=3) / 20000, [0, 0.5, 0.5], atol=0.01)
    assert ((u2 >= 0) & (u2 < 1)).all() and u2.mean() == pytest.approx(0.5, abs=0.01)
    single = s.sample_discrete(u, cdf[0])
    assert set(np.unique(single)) == {0, 2}


@pytest.mark.parametrize("dims", [1, 2, 3, 4, 7, 9])
def test_compiled_scalar_hash_gives_the_same_uniforms_as_the_array_form(dims):
    keys = s.probe_keys(3, np.arange(50))
    counters = np.arange(50, dtype=np.uint64) * 977
    expected = s.hash_uniforms(keys, counters, stream=21, dims=dims)
    out = np.empty(dims)
    for i in range(50):
        s.uniforms_into(keys[i], counters[i], 21, out)
        assert out.tobytes() == expected[i].tobytes()


def test_compiled_lattice_point_is_the_array_lattice():
    keys = s.probe_keys(0, np.arange(3))
    lat = s.lattice_uniforms(keys, np.zeros(3), stream=4, n=32, permute=False)
    shift = s.hash_uniforms(keys, np.zeros(3), 4, 2)
    for g in range(3):
        for k in range(32):
            np.testing.assert_allclose(
                s.lattice_point(k, 32, shift[g, 0], shift[g, 1]), lat[g, k], atol=1e-15
            )
