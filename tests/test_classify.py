"""Probe classification against geometry whose inside and outside are known by construction."""

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from probe_scenes import box, room_with_block

from lightprobes.volume import FLAG_INSIDE, FLAG_RELOCATED, FLAG_VALID
from worker.classify import classify_probes, local_spacing
from worker.tracer import Tracer


def test_probe_inside_a_closed_box_is_inside_and_invalid():
    tracer = room_with_block()
    result = classify_probes(tracer, np.array([[5.0, 2.0, 5.0]]), spacing=np.array([1.0]))
    assert result.flags[0] == FLAG_INSIDE
    assert result.counts == {"valid": 0, "inside": 1, "relocated": 0, "invalid": 1, "too_close": 0}
    assert np.array_equal(result.positions, [[5.0, 2.0, 5.0]])


def test_probe_in_open_room_is_valid_and_untouched():
    tracer = room_with_block()
    p = np.array([[2.0, 5.0, 2.0], [8.0, 3.0, 7.0]])
    result = classify_probes(tracer, p, spacing=np.full(2, 1.0))
    assert list(result.flags) == [FLAG_VALID, FLAG_VALID]
    assert np.array_equal(result.positions, p)


def test_probe_1e4_from_a_wall_is_not_inside():
    tracer = room_with_block()
    p = np.array([[1e-4, 5.0, 5.0], [3.5 - 1e-4, 2.0, 5.0]])  # room wall; block face from outside
    result = classify_probes(tracer, p, spacing=np.full(2, 1.0))
    assert result.counts["inside"] == 0 and result.counts["too_close"] == 2
    assert all(f & FLAG_VALID for f in result.flags)


def test_too_close_probe_is_moved_off_the_surface_to_twice_the_clearance():
    tracer = room_with_block()
    result = classify_probes(tracer, np.array([[1e-4, 5.0, 5.0]]), spacing=np.array([1.0]), clearance=0.05)
    assert result.flags[0] == FLAG_VALID | FLAG_RELOCATED
    assert result.positions[0] == pytest.approx([0.1, 5.0, 5.0], abs=1e-6)


def test_probe_exactly_on_a_wall_ends_on_the_open_side():
    tracer = room_with_block()
    result = classify_probes(tracer, np.array([[3.5, 2.0, 5.0]]), spacing=np.array([1.0]))
    assert result.flags[0] == FLAG_VALID | FLAG_RELOCATED
    assert result.positions[0, 0] < 3.5


def test_probe_slightly_inside_a_wall_is_relocated_out_and_then_outside():
    tracer = room_with_block()
    start = np.array([[3.55, 2.0, 5.0]])  # 0.05 inside the block's x = 3.5 face
    result = classify_probes(tracer, start, spacing=np.array([1.0]))
    assert result.flags[0] == FLAG_VALID | FLAG_RELOCATED
    assert result.counts == {"valid": 1, "inside": 1, "relocated": 1, "invalid": 0, "too_close": 0}
    moved = result.positions[0]
    assert moved[0] < 3.5 and np.linalg.norm(moved - start[0]) <= 0.5
    again = classify_probes(tracer, result.positions, spacing=np.array([1.0]))
    assert again.flags[0] == FLAG_VALID and again.counts["too_close"] == 0


def test_relocation_is_limited_by_the_local_spacing():
    tracer = room_with_block()
    start = np.array([[3.8, 2.0, 5.0]])  # 0.3 inside: farther than half of a 0.4 spacing
    result = classify_probes(tracer, start, spacing=np.array([0.4]))
    assert result.flags[0] == FLAG_INSIDE
    assert np.array_equal(result.positions, start)
    wide = classify_probes(tracer, start, spacing=np.array([1.0]))
    assert wide.flags[0] == FLAG_VALID | FLAG_RELOCATED


def test_corner_probe_is_moved_off_all_three_walls():
    tracer = room_with_block()
    result = classify_probes(tracer, np.array([[0.0, 0.0, 0.0]]), spacing=np.array([1.0]))
    assert result.flags[0] & FLAG_VALID and result.flags[0] & FLAG_RELOCATED
    assert np.all(result.positions[0] >= 0.05 - 1e-9)


def test_probe_outside_a_room_sees_the_back_of_its_walls():
    tracer = room_with_block()
    result = classify_probes(tracer, np.array([[5.0, 5.0, -3.0]]), spacing=np.array([1.0]))
    assert result.counts["inside"] == 1


def test_probe_just_beyond_a_rooms_edge_sees_only_back_faces_and_moves_into_the_room():
    # outside both the wall x = 0 and the floor y = 0: a quarter of its rays meet their backs and the
    # rest leave into the void, under the inside share, but nothing is seen from the front
    tracer = room_with_block()
    result = classify_probes(tracer, np.array([[-0.01, -0.01, 5.0]]), spacing=np.array([1.0]))
    assert result.counts["inside"] == 1
    assert result.flags[0] == FLAG_VALID | FLAG_RELOCATED
    assert np.all(result.positions[0, :2] >= 0.1 - 1e-6)  # twice the clearance off wall and floor


def _slab_column(slab_bottom, probe_y):
    """A ground slab (a closed box, top at y = 0) and a column of probes 1 apart, the lowest in it."""
    tracer = Tracer(*box([-5.0, slab_bottom, -5.0], [5.0, 0.0, 5.0]))
    column = np.array([[0.0, probe_y + k, 0.0] for k in range(3)])
    return tracer, column


def test_probe_in_a_slab_leaves_through_the_face_towards_its_free_neighbours():
    # the slab's bottom is nearer (0.2) than its top (0.3), but the free probes are above it
    tracer, column = _slab_column(-0.5, -0.3)
    result = classify_probes(tracer, column, spacing=np.ones(3))
    assert result.flags[0] == FLAG_VALID | FLAG_RELOCATED
    assert result.positions[0, 1] == pytest.approx(0.1, abs=1e-6)  # twice the clearance above the top
    assert list(result.flags[1:]) == [FLAG_VALID, FLAG_VALID]


def test_lone_probe_in_a_slab_leaves_through_the_nearest_face():
    tracer, column = _slab_column(-0.5, -0.3)
    result = classify_probes(tracer, column[:1], spacing=np.ones(1))
    assert result.positions[0, 1] == pytest.approx(-0.6, abs=1e-6)  # below the slab


def test_probe_whose_exit_towards_its_free_neighbours_is_out_of_reach_is_invalid():
    # the bottom face (0.3 away) is within reach, the top (0.7, and 0.1 of clearance) is not
    tracer, column = _slab_column(-1.0, -0.7)
    result = classify_probes(tracer, column, spacing=np.ones(3))
    assert result.flags[0] == FLAG_INSIDE
    assert np.array_equal(result.positions[0], column[0])


def test_no_geometry_leaves_every_probe_valid():
    tracer = Tracer(np.zeros((0, 3)), np.zeros((0, 3), int))
    result = classify_probes(tracer, np.array([[0.0, 0, 0], [1, 0, 0]]))
    assert list(result.flags) == [FLAG_VALID, FLAG_VALID]


@pytest.mark.parametrize("scale", [1e-3, 1e4])
def test_classification_is_scale_invariant(scale):
    grid = np.stack(np.meshgrid(*[np.linspace(0.0, 10.0, 6)] * 3, indexing="ij"), -1).reshape(-1, 3)
    extra = np.array([[3.55, 2.0, 5.0], [5.0, 2.0, 5.0], [1e-4, 5.0, 5.0]])
    p = np.concatenate([grid, extra])
    base = classify_probes(room_with_block(), p)
    scaled = classify_probes(room_with_block(scale), p * scale)
    assert np.array_equal(base.flags, scaled.flags)
    # (whether a probe exactly on a room corner first reads as inside or as too close is up to float32
    # rounding at the vertex; either way it ends at the same place, which is what is checked)
    for key in ("valid", "relocated", "invalid"):
        assert base.counts[key] == scaled.counts[key]
    assert np.allclose(scaled.positions / scale, base.positions, rtol=0, atol=1e-5 * 10)


def test_local_spacing_is_the_nearest_neighbour_distance():
    p = np.array([[0.0, 0, 0], [1, 0, 0], [3, 0, 0]])
    assert np.allclose(local_spacing(p, fallback=7.0), [1, 1, 2])
    assert np.allclose(local_spacing(p[:1], fallback=7.0), [7.0])


def test_bad_positions_are_refused_with_the_field_named():
    tracer = room_with_block()
    with pytest.raises(ValueError, match="positions"):
        classify_probes(tracer, np.array([[np.nan, 0, 0]]))
    with pytest.raises(ValueError, match="positions"):
        classify_probes(tracer, np.zeros((2, 2)))


def test_splitting_the_rays_into_smaller_embree_calls_changes_nothing(monkeypatch):
    import worker.classify as classify

    tracer = room_with_block()
    p = np.random.default_rng(1).uniform(0.0, 10.0, (600, 3))
    whole = classify_probes(tracer, p)
    monkeypatch.setattr(classify, "MAX_RAYS_PER_CALL", 1000)
    split = classify_probes(tracer, p)
    assert np.array_equal(whole.flags, split.flags) and np.array_equal(whole.positions, split.positions)
    assert whole.counts == split.counts and whole.counts["invalid"] > 0 and whole.counts["relocated"] > 0


@settings(max_examples=25, deadline=None)
# a shallow probe whose free neighbours hold it to an exit out of reach (it stays, invalid)
@example(angles=(0.0, 0.0, 0.0), log_scale=0.0, offset=(0.0, 0.0, 0.0), seed=8102)
@given(
    angles=st.tuples(*[st.floats(0.0, 2.0 * np.pi)] * 3),
    log_scale=st.floats(-3.0, 4.0),
    offset=st.tuples(*[st.floats(-1e3, 1e3)] * 3),
    seed=st.integers(0, 2**32 - 1),
)
def test_any_rotated_scaled_box_keeps_deep_probes_inside_and_clear_ones_untouched(
    angles, log_scale, offset, seed
):
    from scipy.spatial.transform import Rotation

    scale = 10.0**log_scale
    rot = Rotation.from_euler("xyz", angles).as_matrix()
    v, f = box([-1, -1, -1], [1, 1, 1])
    centre = np.asarray(offset) * scale
    tracer = Tracer(v @ rot.T * scale + centre, f)
    rng = np.random.default_rng(seed)
    local = rng.uniform(-3, 3, (200, 3))
    depth_inside = 1.0 - np.abs(local).max(axis=1)  # > 0 inside the box, in box units
    outside_gap = np.linalg.norm(np.maximum(np.abs(local) - 1.0, 0.0), axis=1)
    spacing = np.full(len(local), 0.4 * scale)  # moves reach 0.2, clearance 0.02 (box units)
    result = classify_probes(tracer, local @ rot.T * scale + centre, spacing)
    deep = depth_inside > 0.25
    clear = outside_gap > 0.05
    assert np.all(result.flags[deep] == FLAG_INSIDE)
    assert np.all(result.flags[clear] == FLAG_VALID)
    assert np.array_equal(result.positions[clear], (local @ rot.T * scale + centre)[clear])
    # a probe just inside a face ends outside the box, within the allowed move, or (where its free
    # neighbours hold it to an exit on their side that is out of reach) stays where it was, invalid
    world = local @ rot.T * scale + centre
    shallow = (depth_inside > 0.0) & (depth_inside < 0.1)
    moved = (result.flags & FLAG_RELOCATED) != 0
    assert np.all(moved[shallow] | (result.flags[shallow] == FLAG_INSIDE))
    moved_local = (result.positions[shallow & moved] - centre) @ rot / scale
    assert np.all(np.abs(moved_local).max(axis=1) > 1.0)
    assert np.all(np.linalg.norm(result.positions - world, axis=1)[shallow] <= 0.2 * scale * (1 + 1e-9))
    assert np.array_equal(result.positions[shallow & ~moved], world[shallow & ~moved])
    # alone, with no neighbours to hold it, each leaves through its nearest face
    for i in np.flatnonzero(shallow):
        alone = classify_probes(tracer, world[i : i + 1], spacing[i : i + 1])
        assert alone.flags[0] & FLAG_RELOCATED
        assert np.abs((alone.positions[0] - centre) @ rot / scale).max() > 1.0
