"""Tetrahedral mesh and point location, checked against brute force and geometry."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial import ConvexHull

from lightprobes import layout
from lightprobes.tetmesh import MeshError, TetMesh, build_mesh, locate
from lightprobes.volume import NO_NEIGHBOUR


def volumes(mesh):
    p = mesh.positions[mesh.vertices.astype(np.int64)]
    return np.einsum("ij,ij->i", np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), p[:, 3] - p[:, 0]) / 6.0


def reconstruct(mesh, tet, weights):
    return np.einsum("...k,...kj->...j", weights, mesh.positions[mesh.probe_indices(tet)])


def brute_force_barycentric(mesh, q):
    """Weights of every query in every tet, by solving each 4×4 system independently."""
    p = mesh.positions[mesh.vertices.astype(np.int64)]  # (T, 4, 3)
    a = np.concatenate([np.swapaxes(p, 1, 2), np.ones((len(p), 1, 4))], axis=1)  # (T, 4, 4)
    rhs = np.concatenate([q, np.ones((len(q), 1))], axis=1)  # (M, 4)
    return np.linalg.solve(a[None], rhs[:, None, :, None])[..., 0]  # (M, T, 4)


def check_conforming(mesh):
    """Neighbour links are symmetric and share exactly the face opposite the vertex."""
    v = mesh.vertices.astype(np.int64)
    nb = mesh.neighbours.astype(np.int64)
    for t in range(len(v)):
        for k in range(4):
            if nb[t, k] == NO_NEIGHBOUR:
                continue
            u = nb[t, k]
            face = set(np.delete(v[t], k))
            assert face <= set(v[u])
            back = list(nb[u]).index(t)
            assert set(np.delete(v[u], back)) == face


GRID = layout.grid([0, 0, 0], [3, 2, 2], resolution=(3, 2, 2))


def test_pure_grid_is_split_into_six_positive_tets_per_cell_filling_the_box():
    mesh = build_mesh(GRID)
    assert mesh.tet_count == 6 * 12
    vol = volumes(mesh)
    assert np.all(vol > 0)
    np.testing.assert_allclose(vol.sum(), 12.0)
    np.testing.assert_allclose(vol, 1.0 / 6.0)
    check_conforming(mesh)
    hull_faces = int((mesh.neighbours == NO_NEIGHBOUR).sum())
    assert hull_faces == 2 * 2 * (3 * 2 + 3 * 2 + 2 * 2)  # two triangles per boundary square


@pytest.mark.parametrize("removed", [[], [5], [5, 17, 20]])
def test_grid_with_points_added_or_removed_meshes_without_slivers_and_fills_the_hull(removed):
    rng = np.random.default_rng(3)
    lay = layout.combine(GRID, layout.points(rng.uniform(0.2, 1.8, (6, 3))), remove=removed)
    mesh = build_mesh(lay)
    vol = volumes(mesh)
    assert np.all(vol > 1e-9)
    np.testing.assert_allclose(vol.sum(), 12.0)
    check_conforming(mesh)
    assert set(np.unique(mesh.vertices)) == set(range(lay.probe_count))


def test_invalid_probes_keep_their_indices_and_are_in_no_tet():
    valid = np.ones(GRID.probe_count, dtype=bool)
    valid[[0, 13]] = False
    mesh = build_mesh(GRID, valid=valid)
    used = set(np.unique(mesh.vertices).tolist())
    assert 0 not in used and 13 not in used and len(used) == GRID.probe_count - 2
    assert mesh.positions.shape == (GRID.probe_count, 3)
    assert np.all(volumes(mesh) > 0)


def test_locate_agrees_with_brute_force_barycentrics_inside_the_hull():
    rng = np.random.default_rng(5)
    mesh = build_mesh(rng.uniform(0, 1, (60, 3)))
    q = rng.uniform(0.3, 0.7, (300, 3))
    tet, w = locate(mesh, q)
    bary = brute_force_barycentric(mesh, q)
    containing = np.all(bary >= -1e-12, axis=2)
    assert np.all(containing[np.arange(len(q)), tet])
    np.testing.assert_allclose(w, bary[np.arange(len(q)), tet], atol=1e-12)
    np.testing.assert_allclose(reconstruct(mesh, tet, w), q, atol=1e-12)


def test_outside_points_take_the_weights_of_the_nearest_hull_point():
    mesh = build_mesh(GRID)
    q = np.array([[-1.0, 1.0, 1.0], [4.0, 3.0, 5.0], [1.5, -0.5, 1.0], [10.0, 1.0, -7.0]])
    tet, w = locate(mesh, q)
    np.testing.assert_allclose(reconstruct(mesh, tet, w), np.clip(q, [0, 0, 0], [3, 2, 2]), atol=1e-12)
    assert np.all(w >= 0)
    np.testing.assert_allclose(w.sum(axis=1), 1.0)


def test_nearest_hull_point_on_a_random_hull_is_the_closest_of_all_hull_triangles():
    rng = np.random.default_rng(8)
    mesh = build_mesh(rng.normal(size=(80, 3)))
    q = rng.normal(size=(60, 3)) * 4
    tet, w = locate(mesh, q)
    got = np.linalg.norm(reconstruct(mesh, tet, w) - q, axis=1)
    # truth by dense sampling of every hull triangle: locate's point is never farther than any sample
    t, k = np.nonzero(mesh.neighbours == NO_NEIGHBOUR)
    faces = np.array([np.delete(mesh.vertices[i], j) for i, j in zip(t, k, strict=True)]).astype(np.int64)
    uv = rng.dirichlet([1, 1, 1], size=1500)
    pts = np.einsum("sk,fkj->fsj", uv, mesh.positions[faces]).reshape(-1, 3)
    corners = mesh.positions[np.unique(faces)]
    cloud = np.concatenate([pts, corners])
    dense = np.min(np.linalg.norm(q[:, None] - cloud[None], axis=2), axis=1)
    inside = got < 1e-12
    assert np.all(got[~inside] <= dense[~inside] + 1e-12)
    assert np.all(got[~inside] >= dense[~inside] - 0.05)


def test_points_exactly_on_vertices_edges_and_faces_are_located_exactly():
    mesh = build_mesh(GRID)
    v = mesh.vertices.astype(np.int64)[:40]
    p = mesh.positions
    q = np.concatenate([p[v[:, 0]], 0.5 * (p[v[:, 0]] + p[v[:, 1]]), (p[v[:, 0]] + p[v[:, 1]] + p[v[:, 2]]) / 3])
    tet, w = locate(mesh, q)
    np.testing.assert_allclose(reconstruct(mesh, tet, w), q, atol=1e-14)
    assert np.all(w >= 0)
    at_vertex = w[:40].max(axis=1)
    np.testing.assert_allclose(at_vertex, 1.0, atol=1e-12)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nan_and_infinite_queries_are_refused_naming_the_point(bad):
    mesh = build_mesh(GRID)
    q = np.zeros((3, 3))
    q[2, 1] = bad
    with pytest.raises(ValueError, match=r"points\[2\]: must be finite"):
        locate(mesh, q)


def test_locate_keeps_the_leading_shape():
    mesh = build_mesh(GRID)
    tet, w = locate(mesh, np.full((2, 5, 3), 0.5))
    assert tet.shape == (2, 5) and tet.dtype == np.int64
    assert w.shape == (2, 5, 4) and w.dtype == np.float64


def test_coplanar_probes_give_a_triangulated_plane_and_project_points_onto_it():
    rng = np.random.default_rng(2)
    uv = rng.uniform(0, 1, (40, 2))
    pts = np.column_stack([uv[:, 0], np.full(40, 0.5), uv[:, 1]])  # a floor at y = 0.5
    mesh = build_mesh(pts)
    assert mesh.dimension == 2 and mesh.tet_count == 0 and mesh.vertices.shape == (0, 4)
    q = np.column_stack([rng.uniform(0.3, 0.6, 100), rng.uniform(-3, 3, 100), rng.uniform(0.3, 0.6, 100)])
    tet, w = locate(mesh, q)
    assert np.all(np.isfinite(w)) and np.all(w >= 0)
    np.testing.assert_allclose(w.sum(axis=1), 1.0)
    rec = reconstruct(mesh, tet, w)
    inside = np.ones(100, dtype=bool)
    np.testing.assert_allclose(rec[inside][:, [0, 2]], q[inside][:, [0, 2]], atol=1e-12)
    np.testing.assert_allclose(rec[:, 1], 0.5, atol=1e-12)


def test_collinear_probes_interpolate_along_the_segment_and_clamp_at_its_ends():
    pts = np.outer([0.0, 1.0, 3.0, 4.0], [1.0, 2.0, 2.0])
    mesh = build_mesh(pts)
    assert mesh.dimension == 1
    q = np.array([[2.0, 4.0, 4.0], [-5.0, 0.0, 0.0], [100.0, 0.0, 0.0]])
    tet, w = locate(mesh, q)
    rec = reconstruct(mesh, tet, w)
    np.testing.assert_allclose(rec[0], [2.0, 4.0, 4.0], atol=1e-12)
    np.testing.assert_allclose(rec[1], [0.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(rec[2], [4.0, 8.0, 8.0], atol=1e-12)


def test_single_probe_and_coincident_probes_give_constant_weights():
    for pts in ([[1.0, 2.0, 3.0]], [[1.0, 2.0, 3.0]] * 3):
        mesh = build_mesh(np.array(pts))
        assert mesh.dimension == 0
        tet, w = locate(mesh, np.array([[5.0, 5.0, 5.0], [1.0, 2.0, 3.0]]))
        np.testing.assert_array_equal(w, [[1, 0, 0, 0]] * 2)
        assert np.all(mesh.probe_indices(tet) == 0)


def test_three_probes_and_two_probes_are_lower_dimensional_not_errors():
    assert build_mesh(np.eye(3)).dimension == 2
    assert build_mesh(np.eye(3)[:2]).dimension == 1


def test_no_valid_probe_is_refused():
    with pytest.raises(MeshError, match="no valid probe"):
        build_mesh(GRID, valid=np.zeros(GRID.probe_count, dtype=bool))


def test_four_coplanar_probes_plus_one_above_make_positive_tets():
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 0, 1], [1, 0, 1], [0.5, 1, 0.5]], dtype=float)
    mesh = build_mesh(pts)
    assert mesh.dimension == 3 and mesh.tet_count == 2
    np.testing.assert_allclose(volumes(mesh).sum(), 1.0 / 3.0)


def test_build_is_deterministic():
    rng = np.random.default_rng(11)
    pts = np.concatenate([GRID.positions, rng.uniform(0, 2, (10, 3))])
    a, b = build_mesh(pts), build_mesh(pts.copy())
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.neighbours, b.neighbours)


# --- numerical extremes ---------------------------------------------------------------------------


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scale=st.sampled_from([1e-4, 1.0, 1e5]), offset=st.sampled_from([0.0, 1e6, -1e6]),
       seed=st.integers(0, 2**16), extra=st.integers(0, 6))
def test_scaled_and_offset_layouts_mesh_and_locate_like_the_unit_one(scale, offset, seed, extra):
    rng = np.random.default_rng(seed)
    unit = np.concatenate([GRID.positions, rng.uniform(0, 2, (extra, 3))])
    pts = unit * scale + offset
    mesh = build_mesh(pts, grid_shape=GRID.grid_shape if extra == 0 else None)
    vol = volumes(mesh)
    assert np.all(vol > 0)
    np.testing.assert_allclose(vol.sum(), 12.0 * scale**3, rtol=1e-6)
    q_unit = rng.uniform(-0.5, 3.5, (200, 3))
    tet, w = locate(mesh, q_unit * scale + offset)
    assert np.all(w >= 0)
    np.testing.assert_allclose(w.sum(axis=1), 1.0)
    rec_unit = (reconstruct(mesh, tet, w) - offset) / scale
    # the queries themselves are only representable to float64 spacing at the offset
    resolution = np.spacing(abs(offset) + 4 * scale) / scale
    np.testing.assert_allclose(rec_unit, np.clip(q_unit, 0, [3, 2, 2]), atol=1e-9 + 64 * resolution)


def test_probes_a_millionth_of_the_extent_apart_are_all_mesh_vertices():
    rng = np.random.default_rng(4)
    cluster = np.array([0.5, 0.5, 0.5]) + 1e-6 * rng.uniform(0, 1, (20, 3))
    pts = np.concatenate([GRID.positions / 3.0, cluster])
    mesh = build_mesh(pts)
    assert set(np.unique(mesh.vertices)) == set(range(len(pts)))
    assert np.all(volumes(mesh) > 0)
    q = 0.5 + 1e-6 * rng.uniform(0.2, 0.8, (50, 3))
    tet, w = locate(mesh, q)
    np.testing.assert_allclose(reconstruct(mesh, tet, w), q, atol=1e-15)


def test_a_million_queries_are_located():
    mesh = build_mesh(GRID)
    rng = np.random.default_rng(0)
    q = rng.uniform(-0.1, 3.1, (1_000_000, 3)) * [1, 2 / 3, 2 / 3]  # mostly inside, some outside
    tet, w = locate(mesh, q)
    assert tet.shape == (1_000_000,)
    assert np.all(w >= 0) and np.all(np.isfinite(w))
    np.testing.assert_allclose(w.sum(axis=1), 1.0)
    np.testing.assert_allclose(reconstruct(mesh, tet, w), np.clip(q, 0, [3, 2, 2]), atol=1e-12)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(5, 80), grid_part=st.booleans())
def test_any_layout_is_partitioned_into_positive_tets_filling_its_convex_hull(seed, n, grid_part):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(0, 2, (n, 3))
    if grid_part:
        pts = np.concatenate([GRID.positions, pts])
    mesh = build_mesh(pts)
    vol = volumes(mesh)
    assert np.all(vol > 0)
    # conforming + total volume equal to the hull's: every hull point lies in exactly one tet
    np.testing.assert_allclose(vol.sum(), ConvexHull(pts).volume, rtol=1e-9)
    check_conforming(mesh)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), kind=st.sampled_from(["vertex", "edge", "face", "inside"]))
def test_points_on_tet_vertices_edges_and_faces_of_random_meshes_locate_exactly(seed, kind):
    rng = np.random.default_rng(seed)
    mesh = build_mesh(rng.uniform(0, 1, (40, 3)))
    tets = mesh.vertices.astype(np.int64)[rng.integers(0, mesh.tet_count, 50)]
    count = {"vertex": 1, "edge": 2, "face": 3, "inside": 4}[kind]
    corners = mesh.positions[tets[:, :count]]
    q = corners.mean(axis=1)
    tet, w = locate(mesh, q)
    assert np.all(w >= 0)
    np.testing.assert_allclose(w.sum(axis=1), 1.0)
    np.testing.assert_allclose(reconstruct(mesh, tet, w), q, atol=1e-13)


def test_a_grid_shape_that_does_not_match_the_positions_falls_back_to_delaunay():
    moved = GRID.positions.copy()
    moved[7] += [0.3, -0.2, 0.1]  # one probe relocated off its corner
    mesh = build_mesh(moved, grid_shape=GRID.grid_shape)
    vol = volumes(mesh)
    assert np.all(vol > 0)
    np.testing.assert_allclose(vol.sum(), ConvexHull(moved).volume)
    check_conforming(mesh)


def test_corrupt_neighbour_links_still_give_valid_weights_never_nan():
    good = build_mesh(GRID)
    looping = np.roll(good.neighbours, 1, axis=0)  # every link points at the wrong tet
    looping[good.neighbours == NO_NEIGHBOUR] = NO_NEIGHBOUR
    mesh = TetMesh(good.positions, good.vertices, looping.astype(np.uint32))
    q = np.random.default_rng(9).uniform(0, 1, (300, 3)) * [3, 2, 2]
    tet, w = locate(mesh, q)
    assert np.all(np.isfinite(w)) and np.all(w >= 0)
    np.testing.assert_allclose(w.sum(axis=1), 1.0)


def test_a_square_floor_of_probes_clamps_points_beyond_its_edges_to_the_nearest_edge_point():
    u, v = np.meshgrid(np.linspace(0, 1, 5), np.linspace(0, 1, 5))
    floor = np.column_stack([u.ravel(), np.zeros(25), v.ravel()])  # cocircular: ties everywhere
    mesh = build_mesh(floor)
    assert mesh.dimension == 2
    tri = floor[mesh.lower_simplices][:, :, [0, 2]]
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    assert len(tri) == 32 and np.all(area > 1e-3)  # two per square, no zero-area fillers
    np.testing.assert_allclose(area.sum(), 1.0)
    q = np.array([[2.0, 5.0, 0.3], [-1.0, -2.0, -1.0], [0.5, 3.0, 1.5], [0.25, -1.0, 0.75]])
    tet, w = locate(mesh, q)
    expected = np.array([[1.0, 0.0, 0.3], [0.0, 0.0, 0.0], [0.5, 0.0, 1.0], [0.25, 0.0, 0.75]])
    np.testing.assert_allclose(reconstruct(mesh, tet, w), expected, atol=1e-12)


def test_a_pickled_mesh_leaves_its_search_structure_behind_and_locates_the_same():
    import pickle

    rng = np.random.default_rng(3)
    mesh = build_mesh(rng.uniform(-1, 1, size=(300, 3)))
    before = len(pickle.dumps(mesh))
    q = rng.uniform(-1.2, 1.2, size=(500, 3))
    tet, weights = locate(mesh, q)  # builds the search structure
    data = pickle.dumps(mesh)
    assert len(data) == before
    copy = pickle.loads(data)
    again_tet, again_weights = locate(copy, q)
    np.testing.assert_array_equal(again_tet, tet)
    np.testing.assert_array_equal(again_weights, weights)
    assert mesh._cache is not None  # pickling did not drop the original's
