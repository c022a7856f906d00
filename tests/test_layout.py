"""Probe layouts: DESIGN §2 grid semantics and order, combination, validation with field paths."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lightprobes.layout import (
    DUPLICATE_EPSILON,
    LayoutError,
    ProbeLimitError,
    combine,
    grid,
    layout_from_spec,
    points,
)


def test_meep_example_grid_has_two_unit_spacing_and_corner_probes():
    lay = grid([0, 0, 0], [20, 10, 20], resolution=(10, 5, 10))
    assert lay.probe_count == 11 * 6 * 11
    assert lay.grid_shape == (10, 5, 10)
    xs, ys, zs = (np.unique(lay.positions[:, a]) for a in range(3))
    np.testing.assert_allclose(np.diff(xs), 2.0)
    np.testing.assert_allclose(np.diff(ys), 2.0)
    assert (xs[0], xs[-1], ys[-1], zs[-1]) == (0.0, 20.0, 10.0, 20.0)


def test_grid_order_is_x_fastest_then_y_then_z():
    lay = grid([0, 0, 0], [3, 2, 1], resolution=(3, 2, 1))
    i = np.arange(lay.probe_count)
    expected = np.stack([i % 4, (i // 4) % 3, i // 12], axis=1).astype(float)
    np.testing.assert_array_equal(lay.positions, expected)


def test_spacing_rounds_cells_per_axis_and_keeps_the_box_as_hull():
    lay = grid([0, 0, 0], [1.0, 2.0, 0.1], spacing=0.3)
    assert lay.grid_shape == (3, 7, 1)  # round(3.33), round(6.67), max(1, round(0.33))
    assert lay.positions.min(axis=0).tolist() == [0, 0, 0]
    assert lay.positions.max(axis=0).tolist() == [1.0, 2.0, 0.1]


def test_per_axis_spacing_and_scalar_resolution():
    assert grid([0, 0, 0], [1, 2, 4], spacing=[0.5, 1, 2]).grid_shape == (2, 2, 2)
    assert grid([0, 0, 0], [1, 1, 1], resolution=3).grid_shape == (3, 3, 3)


def test_combined_layout_keeps_grid_then_points_order_then_removes_by_index():
    g = grid([0, 0, 0], [1, 1, 1], resolution=1)
    extra = [[0.5, 0.5, 0.5], [0.25, 0.5, 0.75]]
    lay = combine(g, points(extra), remove=[0, 8])
    expected = np.concatenate([g.positions[1:], [extra[1]]])
    np.testing.assert_array_equal(lay.positions, expected)
    assert lay.grid_shape is None and lay.grid_min is None


def test_pure_grid_keeps_its_shape_through_combine_and_spec():
    lay = layout_from_spec({"grid": {"min": [0, 0, 0], "max": [2, 2, 2], "resolution": [2, 1, 1]}})
    assert lay.grid_shape == (2, 1, 1)
    np.testing.assert_array_equal(lay.grid_max, [2, 2, 2])


def test_duplicate_points_are_merged_keeping_the_first_with_a_warning():
    lay = points([[0, 0, 0], [1, 1, 1], [1, 1, 1 + 1e-12], [0, 0, 0], [2, 0, 0]])
    merged = combine(lay)
    np.testing.assert_array_equal(merged.positions, [[0, 0, 0], [1, 1, 1], [2, 0, 0]])
    assert len(merged.warnings) == 2
    assert "probe 2 duplicates probe 1" in merged.warnings[0]
    assert "probe 3 duplicates probe 0" in merged.warnings[1]


def test_points_a_millionth_of_the_extent_apart_are_not_duplicates():
    rel = 1e-6
    assert rel > DUPLICATE_EPSILON * 1e2
    pts = [[0, 0, 0], [1, 1, 1], [1 + rel, 1, 1]]
    assert combine(points(pts)).probe_count == 3


def test_a_grid_point_repeated_explicitly_is_merged_and_the_grid_is_no_longer_pure():
    lay = layout_from_spec({"grid": {"min": [0, 0, 0], "max": [1, 1, 1], "resolution": 1},
                            "points": [[1, 1, 1], [0.5, 0.5, 0.5]]})
    assert lay.probe_count == 9 and lay.grid_shape is None
    assert "probe 8 duplicates probe 7" in lay.warnings[0]


@pytest.mark.parametrize(
    ("spec", "field"),
    [
        ({"grid": {"min": [0, 0, 0], "max": [1, 1, 1], "resolution": [1, 0, 1]}}, "grid.resolution[1]"),
        ({"grid": {"min": [0, 0, 0], "max": [1, 1, 1], "resolution": [1, 1.5, 1]}}, "grid.resolution[1]"),
        ({"grid": {"min": [0, 0, 0], "max": [1, 1, 1], "resolution": 2, "spacing": 1}}, "grid.resolution"),
        ({"grid": {"min": [0, 0, 0], "max": [1, 1, 1]}}, "grid.resolution"),
        ({"grid": {"min": [0, 0, 0], "max": [1, 1, 1], "spacing": -1}}, "grid.spacing"),
        ({"grid": {"min": [0, 0, 0], "max": [1, 1, 1], "spacing": [1, 0, 1]}}, "grid.spacing[1]"),
        ({"grid": {"min": [0, math.nan, 0], "max": [1, 1, 1], "resolution": 1}}, "grid.min[1]"),
        ({"grid": {"min": [0, 0, 0], "max": [1, 1, math.inf], "resolution": 1}}, "grid.max[2]"),
        ({"grid": {"min": [0, 0, 0], "max": [1, 0, 1], "resolution": 1}}, "grid.max[1]"),
        ({"grid": {"min": [0, 0], "max": [1, 1, 1], "resolution": 1}}, "grid.min"),
        ({"points": [[0, 0, 0], [1, 2, 3], [1, 2, math.nan]]}, "points[2][2]"),
        ({"points": [[0, 0, 0], [1, 2]]}, "points[1]"),
        ({"points": [[0, 0, 0], [1, "a", 3]]}, "points[1][1]"),
        ({"points": [[0, 0, 0]], "remove": [0, 5]}, "remove[1]"),
        ({"points": [[0, 0, 0]], "remove": [-1]}, "remove[0]"),
        ({"points": [[0, 0, 0]], "remove": [0]}, "remove"),
        ({"points": []}, "grid"),
        ({}, "grid"),
        ({"grid": {"min": [0, 0, 0], "max": [1, 1, 1], "resolution": 1}, "extra": 1}, "extra"),
    ],
)
def test_invalid_layouts_are_refused_naming_the_field(spec, field):
    with pytest.raises(LayoutError) as err:
        layout_from_spec(spec)
    assert err.value.field == field
    assert str(err.value).startswith(field + ": ")


def test_probe_counts_over_the_limit_are_refused_before_allocating():
    with pytest.raises(LayoutError) as err:
        grid([0, 0, 0], [1, 1, 1], resolution=100_000, max_probes=1000)
    assert err.value.field == "grid.resolution" and "over the limit of 1000" in err.value.reason
    with pytest.raises(LayoutError) as err:
        grid([0, 0, 0], [1, 1, 1], spacing=1e-9, max_probes=1000)
    assert err.value.field.startswith("grid.spacing")
    with pytest.raises(LayoutError) as err:
        layout_from_spec({"points": [[i, 0, 0] for i in range(11)]}, max_probes=10)
    assert err.value.field == "points"


def test_array_points_with_nan_name_the_component():
    arr = np.zeros((4, 3))
    arr[3, 1] = np.inf
    with pytest.raises(LayoutError) as err:
        points(arr)
    assert err.value.field == "points[3][1]"


@settings(max_examples=40, deadline=None)
@given(lo=st.lists(st.floats(-1e6, 1e6), min_size=3, max_size=3),
       size=st.lists(st.floats(1e-4, 1e5), min_size=3, max_size=3),
       cells=st.lists(st.integers(1, 6), min_size=3, max_size=3))
def test_any_grid_has_its_corners_on_the_box_and_uniform_spacing(lo, size, cells):
    lo = np.array(lo)
    hi = lo + np.array(size)
    if not np.all(hi > lo):  # size lost to rounding at the offset
        return
    planes = [np.linspace(lo[a], hi[a], cells[a] + 1).astype(np.float32) for a in range(3)]
    if any(np.any(np.diff(p) == 0) for p in planes):  # planes the volume's float32 cannot tell apart
        with pytest.raises(LayoutError, match="float32"):
            grid(lo, hi, resolution=cells)
        return
    lay = grid(lo, hi, resolution=cells)
    nx, ny, nz = cells
    assert lay.probe_count == (nx + 1) * (ny + 1) * (nz + 1)
    np.testing.assert_array_equal(lay.positions[0], lo)
    np.testing.assert_array_equal(lay.positions[-1], hi)
    p = lay.positions.reshape(nz + 1, ny + 1, nx + 1, 3)
    spacing = (hi - lo) / cells
    np.testing.assert_allclose(np.diff(p[0, 0, :, 0]), spacing[0], rtol=1e-6, atol=1e-9 * np.abs(lo).max())
    np.testing.assert_allclose(np.diff(p[:, 0, 0, 2]), spacing[2], rtol=1e-6, atol=1e-9 * np.abs(lo).max())


@pytest.mark.parametrize("spec, field", [
    ({"points": [[0, 0, 0], [1e300, 0, 0]]}, "points[1][0]"),
    ({"grid": {"min": [0, 0, -1e13], "max": [1, 1, 1], "resolution": 1}}, "grid.min[2]"),
])
def test_coordinates_beyond_the_bound_are_refused_naming_the_component(spec, field):
    with pytest.raises(LayoutError) as info:
        layout_from_spec(spec)
    assert info.value.field == field
    with pytest.raises(LayoutError) as info:
        points(np.array([[0.0, 0.0, 0.0], [0.0, -1e300, 0.0]]))
    assert info.value.field == "points[1][1]"


def test_too_many_probes_is_a_probe_limit_error_carrying_the_limit():
    with pytest.raises(ProbeLimitError) as info:
        grid([0, 0, 0], [1, 1, 1], resolution=(9, 9, 9), max_probes=999)
    assert info.value.limit == 999 and info.value.field == "grid.resolution"
    with pytest.raises(ProbeLimitError):
        grid([0, 0, 0], [1, 1, 1], spacing=1e-9, max_probes=999)


def test_spacing_rounds_half_cells_up():
    # 2.5 and 0.5 cells: Python's round() would give 2 and 0 (to even); a user expects 3 and 1
    lay = grid([0, 0, 0], [2.5, 0.5, 3.5], spacing=1.0)
    assert lay.grid_shape == (3, 1, 4)
