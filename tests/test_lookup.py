"""Lookup grid and the shader's walk: seeds are valid, and the walk finds what locate finds."""

import numpy as np
import pytest

from lightprobes import layout
from lightprobes.lookup import MAX_AXIS, MAX_CELLS, build_lookup, lookup_resolution, walk
from lightprobes.tetmesh import build_mesh, locate
from lightprobes.volume import NO_NEIGHBOUR


def reconstruct(mesh, tet, weights):
    return np.einsum("...k,...kj->...j", weights, mesh.positions[mesh.probe_indices(tet)])


def random_mesh(n=400, seed=0):
    return build_mesh(np.random.default_rng(seed).uniform(0, 1, (n, 3)) * [4, 1, 2])


def test_resolution_is_about_one_cell_per_vertex_and_follows_the_aspect():
    dims = lookup_resolution(np.array([4.0, 1.0, 2.0]), 8000)
    assert dims == (40, 10, 20)
    capped = lookup_resolution(np.array([1.0, 1.0, 1.0]), 10**9)
    assert max(capped) <= MAX_AXIS and np.prod(capped) <= MAX_CELLS
    assert lookup_resolution(np.array([1000.0, 1.0, 1.0]), 10**6)[0] == MAX_AXIS
    assert lookup_resolution(np.array([1.0, 1e-6, 1.0]), 100) == (10, 1, 10)


def test_lookup_cells_hold_the_tet_containing_their_centre():
    from scipy.spatial import ConvexHull

    mesh = random_mesh()
    lookup, lmin, lmax = build_lookup(mesh)
    assert lookup.dtype == np.uint32 and lookup.ndim == 3
    dz, dy, dx = lookup.shape
    np.testing.assert_allclose(lmin, mesh.positions.min(axis=0))
    np.testing.assert_allclose(lmax, mesh.positions.max(axis=0))
    assert np.all(lookup < mesh.tet_count)
    k, j, i = np.meshgrid(np.arange(dz), np.arange(dy), np.arange(dx), indexing="ij")
    centres = (lmin + (np.stack([i, j, k], axis=-1) + 0.5) * (lmax - lmin) / [dx, dy, dz]).reshape(-1, 3)
    tets = lookup.reshape(-1).astype(np.int64)
    # barycentrics of each centre in its cell's tet, solved here rather than by `locate`
    corners = mesh.positions[mesh.vertices[tets].astype(np.int64)]
    edges = (corners[:, 1:] - corners[:, :1]).transpose(0, 2, 1)
    w123 = np.linalg.solve(edges, (centres - corners[:, 0])[..., None])[..., 0]
    weights = np.concatenate([1.0 - w123.sum(axis=1, keepdims=True), w123], axis=1)
    hull = ConvexHull(mesh.positions)
    inside = (centres @ hull.equations[:, :3].T + hull.equations[:, 3] < -1e-9).all(axis=1)
    assert 0.3 < inside.mean() < 1.0
    assert np.all(weights[inside] >= -1e-9)
    # a centre outside the hull is seeded in a tet on the hull (where its nearest hull point lies)
    assert np.all((mesh.neighbours[tets[~inside]] == NO_NEIGHBOUR).any(axis=1))


def test_resolution_can_be_overridden_x_first():
    lookup, _, _ = build_lookup(random_mesh(), resolution=(5, 3, 2))
    assert lookup.shape == (2, 3, 5)
    with pytest.raises(ValueError, match="resolution"):
        build_lookup(random_mesh(), resolution=0)


def test_walk_and_locate_agree_inside_the_hull():
    mesh = random_mesh(600, seed=1)
    lookup, lmin, lmax = build_lookup(mesh)
    q = np.random.default_rng(2).uniform(0, 1, (5000, 3)) * [4, 1, 2]
    t_loc, w_loc = locate(mesh, q)
    inside = np.linalg.norm(reconstruct(mesh, t_loc, w_loc) - q, axis=1) < 1e-12
    assert inside.mean() > 0.8
    t_walk, w_walk = walk(mesh, lookup, lmin, lmax, q)
    np.testing.assert_array_equal(t_walk[inside], t_loc[inside])
    np.testing.assert_allclose(w_walk[inside], w_loc[inside], atol=1e-12)


def test_walk_from_a_coarse_lookup_still_arrives_within_its_step_bound():
    mesh = build_mesh(layout.grid([0, 0, 0], [1, 1, 1], resolution=8))
    lookup, lmin, lmax = build_lookup(mesh, resolution=1)
    q = np.random.default_rng(3).uniform(0, 1, (5000, 3))
    t_walk, w_walk = walk(mesh, lookup, lmin, lmax, q, max_steps=200)
    np.testing.assert_allclose(reconstruct(mesh, t_walk, w_walk), q, atol=1e-12)


def test_walk_outside_returns_valid_weights_never_nearer_than_the_true_nearest_hull_point():
    mesh = random_mesh(300, seed=4)
    lookup, lmin, lmax = build_lookup(mesh)
    q = np.random.default_rng(5).normal(size=(500, 3)) * 3 + [2, 0.5, 1]
    t_walk, w_walk = walk(mesh, lookup, lmin, lmax, q)
    t_loc, w_loc = locate(mesh, q)
    assert np.all(w_walk >= 0)
    np.testing.assert_allclose(w_walk.sum(axis=1), 1.0)
    d_walk = np.linalg.norm(reconstruct(mesh, t_walk, w_walk) - q, axis=1)
    d_loc = np.linalg.norm(reconstruct(mesh, t_loc, w_loc) - q, axis=1)
    assert np.all(d_walk >= d_loc - 1e-12)


def test_walk_handles_points_on_shared_faces_edges_and_vertices():
    mesh = build_mesh(layout.grid([0, 0, 0], [2, 2, 2], resolution=2))
    lookup, lmin, lmax = build_lookup(mesh)
    g = np.stack(np.meshgrid(*[np.linspace(0, 2, 9)] * 3, indexing="ij"), -1).reshape(-1, 3)
    t, w = walk(mesh, lookup, lmin, lmax, g)
    np.testing.assert_allclose(reconstruct(mesh, t, w), g, atol=1e-14)
    assert np.all(w >= 0)


def test_lower_dimensional_meshes_get_an_empty_lookup_and_refuse_the_walk():
    flat = build_mesh(np.random.default_rng(6).uniform(0, 1, (20, 3)) * [1, 0, 1])
    lookup, lmin, lmax = build_lookup(flat)
    assert lookup.shape == (1, 1, 1) and lookup[0, 0, 0] == NO_NEIGHBOUR
    with pytest.raises(ValueError, match="dimension 2"):
        walk(flat, lookup, lmin, lmax, np.zeros((1, 3)))


def test_walk_refuses_nan_queries():
    mesh = random_mesh(50)
    lookup, lmin, lmax = build_lookup(mesh)
    with pytest.raises(ValueError, match=r"points\[1\]: must be finite"):
        walk(mesh, lookup, lmin, lmax, np.array([[0.5, 0.5, 0.5], [np.nan, 0, 0]]))
