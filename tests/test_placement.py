"""Automatic placement by geometry (worker/placement.py, docs/placement.md)."""

import numpy as np
import pytest
from scipy.spatial import Delaunay, cKDTree

from lightprobes.layout import LayoutError, layout_from_spec
from tests.probe_scenes import box, merge
from worker.placement import AutoParams, params_from_spec, place_by_geometry, placer, triangles_overlap_boxes
from worker.scene import Material, Scene

BLOCK_LO, BLOCK_HI = np.array([3.5, 0.5, 3.5]), np.array([6.5, 3.5, 6.5])


def grey_scene(v, f):
    """A scene of triangles f over vertices v, all of one grey material."""
    return Scene(v, f.astype(np.int32), np.zeros(len(f), np.int32), [Material("grey", np.full(3, 0.5), np.zeros(3))])


def room_scene():
    """A 10-unit room (normals inward) with a closed block (normals outward) standing clear of the floor."""
    v, f = merge(box([0, 0, 0], [10, 10, 10], inward=True), box(BLOCK_LO, BLOCK_HI))
    return grey_scene(v, f)


def surface_samples(scene, per_triangle=400, seed=0):
    """Points on every triangle with their (front) normals."""
    rng = np.random.default_rng(seed)
    tri = scene.vertices[scene.faces]
    u, v = rng.random((2, len(tri), per_triangle))
    flip = u + v > 1
    u, v = np.where(flip, 1 - u, u), np.where(flip, 1 - v, v)
    p = tri[:, None, 0] + u[..., None] * (tri[:, None, 1] - tri[:, None, 0]) + v[..., None] * (tri[:, None, 2] - tri[:, None, 0])
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return p.reshape(-1, 3), np.repeat(n, per_triangle, axis=0)


def test_triangle_box_overlap_agrees_with_points_of_the_triangle_and_analytic_cases():
    rng = np.random.default_rng(1)
    tri = rng.uniform(-2, 2, (400, 3, 3))
    lo = rng.uniform(-1, 0.5, (400, 3))
    hi = lo + rng.uniform(0.2, 1.0, (400, 3))
    overlap = triangles_overlap_boxes(tri, lo, hi)
    # any point of the triangle inside the box proves an overlap
    w = rng.dirichlet(np.ones(3), 2000)
    pts = np.einsum("sj,kji->ksi", w, tri)
    some_inside = np.any(np.all((pts >= lo[:, None]) & (pts <= hi[:, None]), axis=2), axis=1)
    assert np.all(overlap[some_inside])
    assert some_inside.any()
    # a triangle through the middle of a box with every corner outside it; one beside the box
    big = np.array([[[-5.0, -5, 0.5], [5, -5, 0.5], [0, 5, 0.5]], [[2.0, 0, 0], [3, 0, 0], [2, 1, 0]]])
    unit_lo, unit_hi = np.zeros((2, 3)), np.ones((2, 3))
    np.testing.assert_array_equal(triangles_overlap_boxes(big, unit_lo, unit_hi), [True, False])
    # a triangle near the box's corner whose bounding box overlaps it, yet its plane passes the corner by
    corner = np.array([[[1.2, 0.9, 0.9], [0.9, 1.2, 0.9], [0.9, 0.9, 1.2]]]) + 0.2
    assert not triangles_overlap_boxes(corner, unit_lo[:1], unit_hi[:1])[0]


@pytest.fixture(scope="module")
def placed():
    return place_by_geometry(room_scene(), AutoParams(max_spacing=2.5, min_spacing=0.625, max_probes=100_000))


def test_the_same_scene_and_parameters_give_the_same_positions_bit_for_bit(placed):
    again = place_by_geometry(room_scene(), AutoParams(max_spacing=2.5, min_spacing=0.625, max_probes=100_000))
    assert again.positions.tobytes() == placed.positions.tobytes()


def test_no_probe_is_inside_the_block_or_outside_the_room(placed):
    p = placed.positions
    assert len(p) > 0
    assert not np.any(np.all((p > BLOCK_LO) & (p < BLOCK_HI), axis=1))
    assert np.all((p > 0) & (p < 10))


def test_probes_are_dense_near_geometry_and_absent_far_from_it(placed):
    surface, _ = surface_samples(room_scene())
    distance, _ = cKDTree(surface).query(placed.positions)
    # every probe is a corner of a cell that holds geometry: within one coarse cell diagonal of a surface
    assert distance.max() <= 2.5 * np.sqrt(3) + 1e-6
    nearest = cKDTree(placed.positions).query(surface)[0]
    assert nearest.max() < 0.625 * np.sqrt(3)  # every surface point has a probe within a fine cell
    spacing = cKDTree(placed.positions).query(placed.positions, k=2)[0][:, 1]
    assert spacing.min() < 0.7 and placed.counts["levels"] == 2


def test_every_visible_surface_is_inside_the_hull_of_the_probes(placed):
    points, normals = surface_samples(room_scene(), per_triangle=100)
    # off the surface on its front side by a quarter of the finest cell; probes on a wall are moved off
    # it by the classification's clearance (2 × 0.05 × their spacing), so the hull of the room's probes
    # starts that far inside its walls: keep the test points at least that far from every wall
    clearance = 2 * 0.05 * 0.625
    test_points = np.clip(points + 0.25 * 0.625 * normals, clearance * 1.01, 10 - clearance * 1.01)
    hull = Delaunay(placed.positions)
    assert np.all(hull.find_simplex(test_points) >= 0)


def test_hand_placed_points_are_kept_and_generated_ones_near_them_dropped():
    scene = room_scene()
    hand = np.array([[0.7, 0.7, 0.7], [5.0, 3.8, 5.0]])
    spec = {"auto": {"max_spacing": 2.5, "min_spacing": 0.625}, "points": hand.tolist()}
    layout = layout_from_spec(spec, place=placer(scene))
    np.testing.assert_array_equal(layout.positions[-2:], hand)
    generated = layout.positions[:-2]
    alone = place_by_geometry(scene, AutoParams(max_spacing=2.5, min_spacing=0.625))
    distance = cKDTree(hand).query(generated)[0]
    dropped = len(alone.positions) - len(generated)
    assert dropped > 0 and np.all(distance >= 0.5 * 0.625)
    assert any("auto: placed" in w for w in layout.warnings)


def test_the_budget_bounds_the_generated_probes_and_says_it_stopped_refinement():
    few = place_by_geometry(room_scene(), AutoParams(max_spacing=2.5, min_spacing=0.3125, max_probes=300))
    assert 0 < len(few.positions) <= 300
    assert any("auto.max_probes" in w for w in few.warnings)


def test_auto_without_the_scene_and_bad_fields_are_refused_naming_the_field():
    with pytest.raises(LayoutError) as e:
        layout_from_spec({"auto": {}})
    assert e.value.field == "auto"
    for auto, field in [({"min_spacing": -1}, "auto.min_spacing"), ({"max_probes": 0}, "auto.max_probes"),
                        ({"min_spacing": 2, "max_spacing": 1}, "auto.min_spacing"), ({"spacing": 1}, "auto.spacing"),
                        ({"bounds": {"min": [0, 0, 0], "max": [1, 0, 1]}}, "auto.bounds.max[1]")]:
        with pytest.raises(LayoutError) as e:
            params_from_spec(auto)
        assert e.value.field == field


def slab_scene(y_lo, y_hi):
    """A closed slab across a 10-unit square at heights [y_lo, y_hi]: the bounds below are the user's."""
    v, f = box([0, y_lo, 0], [10, y_hi, 10])
    return grey_scene(v, f)


@pytest.mark.parametrize("slab, align, first", [((3.6, 4.0), "over the bounds", 0.1), ((6.5, 6.9), "of cell centres", 1.25)])
def test_alone_placement_by_geometry_is_the_budget_grid_whose_layers_miss_the_geometry(slab, align, first):
    # 64 probes over [0, 10]^3: cell centres put layers at 1.25, 3.75, 6.25, 8.75; the grid over the
    # bounds less 1% at 0.1, 3.37, 6.63, 9.9. Each slab holds one layer of one alignment (16 probes)
    scene = slab_scene(*slab)
    spec = {"auto": {"max_probes": 64, "bounds": {"min": [0, 0, 0], "max": [10, 10, 10]}}}
    layout = layout_from_spec(spec, place=placer(scene))
    assert layout.grid_shape == (3, 3, 3) and layout.probe_count == 64
    np.testing.assert_allclose(layout.grid_min, first)
    assert align in layout.warnings[0] and "read on its lattice" in layout.warnings[0]
    assert "0 of them inside geometry" in layout.warnings[0]
    assert not np.any((layout.positions[:, 1] >= slab[0]) & (layout.positions[:, 1] <= slab[1]))


def test_placement_by_geometry_joined_by_hand_points_or_parts_is_the_octree():
    scene = room_scene()
    auto = {"max_spacing": 2.5, "min_spacing": 0.625, "max_probes": 500}
    alone = layout_from_spec({"auto": auto}, place=placer(scene))
    assert alone.grid_shape is not None and alone.probe_count <= 500
    with_points = layout_from_spec({"auto": auto, "points": [[5.0, 8.0, 5.0]]}, place=placer(scene))
    with_removal = layout_from_spec({"auto": auto, "remove": [0]}, place=placer(scene))
    octree = place_by_geometry(scene, params_from_spec(auto))
    assert with_points.grid_shape is None and with_removal.grid_shape is None
    np.testing.assert_array_equal(with_removal.positions, octree.positions[1:])
    assert "octree" in with_points.warnings[0]


def test_auto_with_no_geometry_within_its_bounds_is_refused_naming_auto():
    spec = {"auto": {"bounds": {"min": [20, 20, 20], "max": [30, 30, 30]}}}
    with pytest.raises(LayoutError) as e:
        layout_from_spec(spec, place=placer(room_scene()))
    assert e.value.field == "auto"


def test_a_flat_scene_gets_one_probe_where_its_two_corner_layers_land_together():
    # one quad: the bounds are flat, the octree's two corner layers a hair apart, and classification
    # moves both off the quad's front to the same places
    quad = grey_scene(np.array([[0, 0, 0], [1, 0, 0], [1, 0, 1], [0, 0, 1]], float), np.array([[0, 1, 2], [0, 2, 3]]))
    layout = layout_from_spec({"auto": {"max_probes": 100}}, place=placer(quad))
    assert 0 < layout.probe_count <= 100
    assert f"placed {layout.probe_count} probes" in layout.warnings[0] and "merged onto others" in layout.warnings[0]
    assert not any("duplicates" in w for w in layout.warnings)
    assert np.all(layout.positions[:, 1] < 0)  # the quad faces down: its front side


def test_a_whole_grid_warns_of_max_spacing_only_where_the_user_gave_it():
    scene = room_scene()
    plain = layout_from_spec({"auto": {"max_probes": 27}}, place=placer(scene))
    asked = layout_from_spec({"auto": {"max_probes": 27, "max_spacing": 2.0}}, place=placer(scene))
    assert plain.grid_shape is not None and not any("max_spacing" in w for w in plain.warnings)
    assert any("auto.max_probes" in w and "over max_spacing 2" in w for w in asked.warnings)


def test_a_long_corridor_spends_the_budget_unless_the_user_limits_the_spacing():
    # 100 x 2 x 2: the octree's default finest spacing (100 / 32) would allow 32 x 2 x 2 probes
    v, f = box([0, 0, 0], [100, 2, 2], inward=True)
    scene = grey_scene(v, f)
    spent = layout_from_spec({"auto": {"max_probes": 1000}}, place=placer(scene))
    assert spent.grid_shape is not None and 800 <= spent.probe_count <= 1000
    limited = layout_from_spec({"auto": {"max_probes": 1000, "min_spacing": 1.0}}, place=placer(scene))
    spacing = (limited.grid_max - limited.grid_min) / np.asarray(limited.grid_shape)
    assert limited.probe_count < spent.probe_count and spacing.min() >= 1.0 - 1e-9
