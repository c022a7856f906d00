"""The CPU sampler: interpolation invariants, depth visibility, lower-dimensional volumes."""

import json
from dataclasses import replace

import numpy as np
import pytest

from lightprobes import layout
from lightprobes.lookup import build_lookup
from lightprobes.sampler import DEFAULT_BLEND, Blend, lattice_weights, layout_grid, moved_weights, sample
from lightprobes.sh import A_HAT, Y00, Y1, Y2_ABS, Y20, Y22
from lightprobes.tetmesh import build_mesh
from lightprobes.volume import FLAG_RELOCATED, FLAG_VALID, Volume

R = 4


def make_volume(positions, sh, depth=None, valid=None, grid_shape=None):
    """A Volume built by hand the way the bake assembles one (float32 storage)."""
    positions = np.asarray(positions, dtype=np.float64)
    n = len(positions)
    flags = np.full(n, FLAG_VALID, dtype=np.uint8) if valid is None else np.where(valid, FLAG_VALID, 0).astype(np.uint8)
    mesh = build_mesh(positions, grid_shape=grid_shape, valid=flags == FLAG_VALID)
    lookup, lmin, lmax = build_lookup(mesh)
    if depth is None:
        depth = np.zeros((n, R, R, 2), np.float32)
        depth[..., 0], depth[..., 1] = 1e6, 1e12  # nothing occludes
    return Volume(positions.astype(np.float32), np.asarray(sh, np.float32), np.asarray(depth, np.float32),
                  flags, np.zeros(n, np.float32), mesh.vertices, mesh.neighbours, lookup, lmin, lmax,
                  {"mesh_dimension": str(mesh.dimension)})


def linear_sh(positions, a=(1.0, -2.0, 0.5), b=3.0):
    """SH whose every coefficient is an affine function of the probe position (a different one each)."""
    base = positions @ np.asarray(a) + b
    scale = np.arange(1, 28).reshape(9, 3)
    return base[:, None, None] * scale[None] + scale[None] * 0.1


GRID = layout.grid([0, 0, 0], [2, 1, 1], resolution=(4, 2, 2))
#: GRID as a volume names it (metadata ``layout_grid``)
GRID_SPEC = {"min": [0, 0, 0], "max": [2, 1, 1], "resolution": [4, 2, 2]}
#: The default blend without its normal bias and directional gain: the invariants of location and
#: blending hold at the point itself.
UNBIASED = replace(DEFAULT_BLEND, normal_bias=0.0, directional_gain=1.0)
UP = np.array([[0.0, 1.0, 0.0]])


def gained(sh) -> np.ndarray:
    """SH as the default blend returns them: bands 1 and 2 times its directional gain."""
    out = np.array(sh, dtype=np.float64)
    out[..., 1:, :] *= DEFAULT_BLEND.directional_gain
    return out


def random_volume(seed=0, n=60):
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0, 1, (n, 3))
    return make_volume(pos, linear_sh(pos)), rng


def test_weights_are_non_negative_and_sum_to_one_everywhere():
    vol, rng = random_volume()
    q = rng.uniform(-1, 2, (2000, 3))
    s = sample(vol, q, np.repeat(UP, len(q), axis=0))
    assert np.all(s.weights >= 0)
    np.testing.assert_allclose(s.weights.sum(axis=1), 1.0, atol=1e-12)
    assert np.all(np.isfinite(s.irradiance))


def test_inside_tells_points_in_the_hull_from_those_that_took_the_nearest_hull_point():
    vol = make_volume(GRID.positions, linear_sh(GRID.positions), grid_shape=GRID.grid_shape)
    q = np.array([[1.0, 0.5, 0.5], [0.0, 0.0, 0.0], [2.0, 1.0, 1.0], [1.0, 0.5, 1.5], [-1e-3, 0.5, 0.5]])
    s = sample(vol, q, np.repeat(UP, len(q), axis=0), blend=UNBIASED)
    np.testing.assert_array_equal(s.inside, [True, True, True, False, False])


def test_a_field_linear_in_position_is_reproduced_exactly_inside_the_hull():
    vol, rng = random_volume(1)
    q = rng.uniform(0.35, 0.65, (500, 3))
    s = sample(vol, q, np.repeat(UP, len(q), axis=0), use_depth=False, blend=UNBIASED)
    pos = vol.probe_positions.astype(np.float64)
    expected = linear_sh(q)
    np.testing.assert_allclose(s.sh, expected, rtol=1e-5)  # float32 storage of the probe SH
    np.testing.assert_allclose(np.einsum("mk,mkj->mj", s.weights, pos[s.probes]), q, atol=1e-6)


def test_sampling_at_a_probe_returns_that_probe():
    vol = make_volume(GRID.positions, linear_sh(GRID.positions), grid_shape=GRID.grid_shape)
    idx = np.array([0, 7, 22, GRID.probe_count - 1])
    s = sample(vol, GRID.positions[idx], np.repeat(UP, len(idx), axis=0), blend=UNBIASED)
    np.testing.assert_allclose(s.sh, vol.probe_sh[idx].astype(np.float64), rtol=1e-6)
    for row, i in enumerate(idx):
        assert s.weights[row, s.probes[row] == i].sum() == pytest.approx(1.0)


def test_uniform_sky_gives_pi_times_radiance_for_every_normal_with_intensity_scale():
    sh = np.zeros((GRID.probe_count, 9, 3))
    sh[:, 0, :] = 2 * np.sqrt(np.pi) * np.array([1.0, 0.5, 0.25])
    vol = make_volume(GRID.positions, sh, grid_shape=GRID.grid_shape)
    rng = np.random.default_rng(2)
    normals = rng.normal(size=(100, 3))
    q = rng.uniform(0, 1, (100, 3)) * [2, 1, 1]
    s = sample(vol, q, normals, intensity=2.0)
    np.testing.assert_allclose(s.irradiance, np.tile(2.0 * np.pi * np.array([1.0, 0.5, 0.25]), (100, 1)), rtol=1e-6)


def test_irradiance_is_the_convolved_sh_at_the_normal():
    vol, rng = random_volume(3)
    q = rng.uniform(0.4, 0.6, (10, 3))
    n = rng.normal(size=(10, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    s = sample(vol, q, n * 5.0, use_depth=False)
    x, y, z = n.T
    basis = np.stack([np.full_like(x, Y00), -Y1 * y, Y1 * z, -Y1 * x, Y2_ABS * x * y, -Y2_ABS * y * z,
                      Y20 * (3 * z * z - 1), -Y2_ABS * x * z, Y22 * (x * x - y * y)], axis=1)
    expected = np.einsum("mi,i,mic->mc", basis, A_HAT, s.sh)
    assert np.any(expected < 0)  # this linear field rings below 0 for some normals: no negative light
    np.testing.assert_allclose(s.irradiance, np.maximum(expected, 0.0), rtol=1e-5)


def test_an_occluded_probe_loses_its_weight_and_the_others_are_renormalised():
    pos = GRID.positions
    depth = np.zeros((len(pos), R, R, 2), np.float32)
    depth[..., 0], depth[..., 1] = 100.0, 100.0**2
    blocked = 0
    depth[blocked, ..., 0], depth[blocked, ..., 1] = 0.01, 0.01**2  # a wall right next to probe 0
    vol = make_volume(pos, linear_sh(pos), depth=depth, grid_shape=GRID.grid_shape)
    q = np.array([[0.2, 0.1, 0.15]])
    plain = sample(vol, q, UP, use_depth=False)
    seen = sample(vol, q, UP, use_depth=True)
    k = list(plain.probes[0]).index(blocked)
    assert plain.weights[0, k] > 0.1
    assert seen.weights[0, k] < 1e-3
    others = np.arange(4) != k
    np.testing.assert_allclose(seen.weights[0, others] / seen.weights[0, others].sum(),
                               plain.weights[0, others] / plain.weights[0, others].sum(), rtol=1e-3)
    np.testing.assert_allclose(seen.weights.sum(), 1.0)


def test_visible_probes_keep_plain_barycentric_weights():
    vol, rng = random_volume(4)
    q = rng.uniform(0.3, 0.7, (50, 3))
    a = sample(vol, q, np.repeat(UP, 50, axis=0), use_depth=True)
    b = sample(vol, q, np.repeat(UP, 50, axis=0), use_depth=False)
    np.testing.assert_allclose(a.weights, b.weights)


def test_coplanar_volume_has_no_tets_and_samples_the_triangulated_floor():
    rng = np.random.default_rng(5)
    pos = np.column_stack([rng.uniform(0, 1, 30), np.zeros(30), rng.uniform(0, 1, 30)])
    vol = make_volume(pos, linear_sh(pos))
    assert vol.tet_vertices.shape == (0, 4) and vol.metadata["mesh_dimension"] == "2"
    q = np.column_stack([rng.uniform(0.4, 0.6, 20), rng.uniform(-1, 1, 20), rng.uniform(0.4, 0.6, 20)])
    s = sample(vol, q, np.repeat(UP, 20, axis=0), use_depth=False)
    on_floor = q * [1, 0, 1]
    np.testing.assert_allclose(s.sh, gained(linear_sh(on_floor)), rtol=1e-5)


def test_invalid_probes_are_never_blended():
    valid = np.ones(GRID.probe_count, dtype=bool)
    valid[[3, 10, 30]] = False
    vol = make_volume(GRID.positions, linear_sh(GRID.positions), valid=valid)
    q = np.random.default_rng(6).uniform(0, 1, (500, 3)) * [2, 1, 1]
    s = sample(vol, q, np.repeat(UP, 500, axis=0))
    used = s.probes[s.weights > 0]
    assert not np.isin(used, [3, 10, 30]).any()


def test_single_probe_volume_is_constant():
    vol = make_volume([[1.0, 2.0, 3.0]], linear_sh(np.array([[1.0, 2.0, 3.0]])))
    s = sample(vol, np.array([[0.0, 0.0, 0.0], [9.0, 9.0, 9.0]]), np.repeat(UP, 2, axis=0))
    np.testing.assert_allclose(s.sh, gained(np.repeat(vol.probe_sh.astype(np.float64), 2, axis=0)))


@pytest.mark.parametrize(("field", "points", "normals"), [
    ("points", [[0.0, np.nan, 0.0]], [[0, 1, 0]]),
    ("normals", [[0.0, 0.0, 0.0]], [[0, np.inf, 0]]),
    ("normals", [[0.0, 0.0, 0.0]], [[0, 0, 0]]),
    ("normals", [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], [[0, 1, 0]]),
])
def test_bad_queries_are_refused_naming_the_field(field, points, normals):
    vol, _ = random_volume(7, n=10)
    with pytest.raises(ValueError, match=rf"^{field}"):
        sample(vol, np.array(points), np.array(normals))


def test_small_volume_far_from_the_origin_samples_without_nan():
    pos = GRID.positions * 1e-2 + 1e5  # float32 keeps ~1e-2 here: the stored probes are coarse
    vol = make_volume(pos, linear_sh(GRID.positions))
    q = 1e5 + np.random.default_rng(8).uniform(0, 0.02, (100, 3))
    s = sample(vol, q, np.repeat(UP, 100, axis=0))
    assert np.all(np.isfinite(s.irradiance)) and np.all(s.weights >= 0)
    np.testing.assert_allclose(s.weights.sum(axis=1), 1.0)


@pytest.mark.parametrize(("wall_towards_point", "occluded"), [(True, True), (False, False)])
def test_occlusion_reads_the_depth_texel_in_the_direction_from_probe_to_point(wall_towards_point, occluded):
    from lightprobes.octahedral import texel_of

    pos = GRID.positions
    q = np.array([[0.2, 0.1, 0.15]])
    direction = q[0] - pos[0]
    texel = texel_of(direction if wall_towards_point else -direction, R)
    depth = np.zeros((len(pos), R, R, 2), np.float32)
    depth[..., 0], depth[..., 1] = 100.0, 100.0**2
    depth[0, texel[1], texel[0]] = (0.01, 0.01**2)  # a wall 0.01 from probe 0, in one texel only
    vol = make_volume(pos, linear_sh(pos), depth=depth, grid_shape=GRID.grid_shape)
    s = sample(vol, q, UP, blend=Blend.plain())  # the nearest texel: the wall is in that texel alone
    k = list(s.probes[0]).index(0)
    assert (s.weights[0, k] < 1e-3) == occluded


def test_bilinear_depth_follows_a_smooth_depth_field_across_the_octahedral_edges():
    """Depth moments that vary smoothly with direction read back bilinearly within the texel-scale
    interpolation error everywhere, the folded edges and corners of the tile included (a wrong fold
    reads the far side of the sphere there)."""
    from lightprobes.octahedral import encode, texel_directions
    from lightprobes.sampler import depth_moments

    res = 16
    field = lambda d: 2.0 + d[..., 0] + 0.5 * d[..., 2] - 0.7 * d[..., 1]  # noqa: E731
    tile = np.zeros((1, res, res, 2))
    tile[0, ..., 0] = field(texel_directions(res))
    dirs = np.random.default_rng(3).normal(size=(4000, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    probes = np.zeros(len(dirs), np.int64)
    bilinear = depth_moments(tile, probes, dirs, "bilinear")[..., 0]
    nearest = depth_moments(tile, probes, dirs, "nearest")[..., 0]
    error = np.abs(bilinear - field(dirs))
    # nearest errs by up to about half a texel's change of the field (0.3 here); bilinear by the map's
    # creases (p_u = 0 or p_v = 0), a quarter of that, and no worse beside the folded edges
    edge = np.abs(encode(dirs)).max(axis=1) > 1.0 - 1.0 / res
    assert edge.sum() > 50
    assert error.max() < 0.1 and error[edge].max() < 0.1
    assert np.abs(nearest - field(dirs)).max() > 3 * error.max()


def _grid_volume_with_layout(valid=None):
    pos = GRID.positions
    volume = make_volume(pos, linear_sh(pos), valid=valid, grid_shape=GRID.grid_shape if valid is None else None)
    volume.metadata["layout_grid"] = json.dumps(GRID_SPEC)
    return volume


def trilinear_sh(positions):
    """SH whose every coefficient is a trilinear function of the probe position: 1 + xyz + 2xy − z."""
    x, y, z = np.asarray(positions, np.float64).T
    base = 1.0 + x * y * z + 2.0 * x * y - z
    return base[:, None, None] * np.arange(1, 28).reshape(9, 3)[None]


def test_the_lattice_is_trilinear_in_a_cell_and_the_mesh_of_a_pure_grid_is_not():
    pos = GRID.positions
    volume = make_volume(pos, trilinear_sh(pos), grid_shape=GRID.grid_shape)
    volume.metadata["layout_grid"] = json.dumps(GRID_SPEC)
    pts = np.random.default_rng(4).random((300, 3)) * [2, 1, 1]
    normals = np.tile(UP, (300, 1))
    lattice_sample = sample(volume, pts, normals, use_depth=False, blend=Blend(lattice=True))
    np.testing.assert_allclose(lattice_sample.sh, trilinear_sh(pts), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(lattice_sample.weights.sum(1), 1.0)
    assert lattice_sample.weights.shape == (300, 8) and np.all(lattice_sample.weights >= 0)
    # the grid's tets (its Kuhn split) reproduce only the linear part: off by the cross terms inside a cell
    mesh_sample = sample(volume, pts, normals, use_depth=False, blend=Blend.plain())
    assert np.abs(mesh_sample.sh - trilinear_sh(pts)).max() > 1.0


def test_lattice_weights_are_the_eight_corners_of_the_cell_with_trilinear_weights():
    grid = (np.zeros(3), np.array([2.0, 1.0, 1.0]), np.array([4, 2, 2]))
    probes, weights = lattice_weights(grid, np.array([[0.6, 0.3, 0.9]]))  # cell (1, 0, 1), f (0.2, 0.6, 0.8)
    corners = GRID.positions[probes[0]]
    np.testing.assert_allclose(corners.min(0), [0.5, 0.0, 0.5])
    np.testing.assert_allclose(corners.max(0), [1.0, 0.5, 1.0])
    f = np.array([0.2, 0.6, 0.8])
    expected = [np.prod(np.where((c - corners.min(0)) > 0, f, 1.0 - f)) for c in corners]
    np.testing.assert_allclose(weights[0], expected, rtol=1e-12)


def test_lattice_extrapolation_continues_a_linear_field_beyond_the_box():
    volume = _grid_volume_with_layout()
    # 0.1 beyond the box's faces: a fifth of a 0.5 cell, within a quarter-cell reach
    pts = np.array([[-0.1, 0.5, 0.5], [1.0, 1.1, 0.4], [2.1, 0.3, -0.1]])
    got = sample(volume, pts, np.tile(UP, (3, 1)), use_depth=False, blend=Blend(lattice=True, extrapolate=0.25))
    np.testing.assert_allclose(got.sh, linear_sh(pts), rtol=1e-5)
    np.testing.assert_allclose(got.weights.sum(1), 1.0)


def test_lattice_gives_an_invalid_probe_zero_weight_and_the_rest_their_ratios():
    valid = np.ones(GRID.probe_count, bool)
    valid[7] = False
    volume = _grid_volume_with_layout(valid)
    pts = GRID.positions[7] + np.array([[0.1, 0.05, 0.02], [-0.2, 0.1, 0.1]])
    got = sample(volume, pts, np.tile(UP, (2, 1)), use_depth=False, blend=Blend(lattice=True))
    plain = lattice_weights(layout_grid(volume), pts)
    for m in range(2):
        keep = plain[0][m] != 7
        assert not np.any(got.weights[m][~keep] != 0)
        np.testing.assert_allclose(got.weights[m][keep], plain[1][m][keep] / plain[1][m][keep].sum())


def _nudged_grid_volume(offset, index=7):
    """The layout-grid volume with probe `index` baked `offset` away from its slot (a linear field
    sampled where the probe is), flagged relocated as classification would."""
    pos = GRID.positions.copy()
    pos[index] += offset
    volume = make_volume(pos, linear_sh(pos))
    volume.probe_flags[index] |= FLAG_RELOCATED
    volume.metadata["layout_grid"] = json.dumps(GRID_SPEC)
    return volume


def test_the_lattice_reads_a_probe_nudged_off_its_slot_where_it_is_and_stays_exact_for_a_linear_field():
    # a cell is 0.5: the probe moved 0.05 (a tenth of it), within the default reach of 0.15 cells
    volume = _nudged_grid_volume([0.03, -0.02, 0.0346])
    rng = np.random.default_rng(9)
    pts = GRID.positions[7] + rng.uniform(-0.45, 0.45, (200, 3))
    pts = np.clip(pts, [0, 0, 0], [2, 1, 1])
    normals = np.tile(UP, (len(pts), 1))
    moved = sample(volume, pts, normals, use_depth=False, blend=replace(Blend(lattice=True), moved_corners=0.15))
    np.testing.assert_allclose(moved.sh, linear_sh(pts), rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(moved.weights.sum(1), 1.0)
    # at its slots the lattice reads the probe's value as if it were baked there: not exact
    slots = sample(volume, pts, normals, use_depth=False, blend=Blend(lattice=True))
    assert np.abs(slots.sh - linear_sh(pts)).max() > 100 * np.abs(moved.sh - linear_sh(pts)).max()
    assert DEFAULT_BLEND.moved_corners == 0.15


def test_beyond_the_box_the_lattice_extrapolates_linearly_and_reads_a_nudged_corner_exactly():
    # the box's corner probe (index 0) nudged a tenth of a cell; points up to half a cell beyond the box
    # along all three axes, where the extrapolation and the moved corner's Newton inverse meet
    volume = _nudged_grid_volume([0.03, 0.02, -0.04], index=0)
    pts = np.random.default_rng(15).uniform(-0.25, 0.1, (100, 3))
    normals = np.tile(UP, (len(pts), 1))
    got = sample(volume, pts, normals, use_depth=False, blend=replace(Blend(lattice=True, extrapolate=0.5),
                                                                      moved_corners=0.15))
    np.testing.assert_allclose(got.sh, linear_sh(pts), rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(got.weights.sum(1), 1.0)
    # half a cell out along every axis: the nearest corner's value carried on along the cell's three
    # edges, weights (2.5, −½, −½, −½), not the product of three extrapolations (1.5³ = 3.375 and
    # seven more), whose squares sum to 15.6 against 7: the probes' noise grows 4× there, not 2.6×
    grid = (np.zeros(3), np.array([2.0, 1.0, 1.0]), np.array([4, 2, 2]))
    probes, weights = lattice_weights(grid, np.array([[-0.25, -0.25, -0.25]]), reach=0.5)
    np.testing.assert_allclose(np.sort(weights[0]), [-0.5, -0.5, -0.5, 0, 0, 0, 0, 2.5], atol=1e-12)
    assert probes[0][np.argmax(weights[0])] == 0


def test_an_extrapolation_whose_positive_weight_falls_on_an_invalid_probe_reads_its_valid_neighbours():
    # a uniform field, the box's corner probe invalid (stored as zeros), a point half a cell beyond that
    # corner: the lattice gives the invalid corner 2.5 and its three valid neighbours −½ each
    valid = np.ones(GRID.probe_count, bool)
    valid[0] = False
    sh = np.zeros((GRID.probe_count, 9, 3))
    sh[:, 0, :] = 1.0
    sh[~valid] = 0.0
    volume = make_volume(GRID.positions, sh, valid=valid)
    volume.metadata["layout_grid"] = json.dumps(GRID_SPEC)
    got = sample(volume, np.array([[-0.25, -0.25, -0.25]]), UP, use_depth=False,
                 blend=Blend(lattice=True, extrapolate=0.5))
    np.testing.assert_allclose(got.sh[0, 0], 1.0, rtol=1e-12)  # not −1.5: the invalid probe's zeros
    assert got.weights[0][got.probes[0] == 0].item() == 0.0
    np.testing.assert_allclose(np.sort(got.weights[0])[-3:], 1.0 / 3.0)


def test_the_moved_cells_jacobian_is_the_derivative_of_its_map_inside_and_beyond_the_cell():
    from lightprobes.sampler import CELL_CORNERS, _cell_map_jacobian, cell_weights

    rng = np.random.default_rng(16)
    f = rng.uniform(-0.5, 1.5, (500, 3))
    f = f[np.all(np.abs(f - np.round(f)) > 1e-3, axis=1)]  # off the faces, where the map has kinks
    corners = CELL_CORNERS[None] + rng.normal(0.0, 0.1, (len(f), 8, 3))
    jacobian = _cell_map_jacobian(f, corners)
    step = 1e-6
    for a in range(3):
        e = np.zeros(3)
        e[a] = step
        moved = (np.einsum("mk,mkj->mj", cell_weights(f + e), corners)
                 - np.einsum("mk,mkj->mj", cell_weights(f - e), corners)) / (2 * step)
        np.testing.assert_allclose(jacobian[:, :, a], moved, atol=1e-7)
    assert np.mean(np.any((f < 0) | (f > 1), axis=1)) > 0.5  # most rows extrapolate


def test_a_probe_moved_farther_than_the_reach_keeps_its_slot_in_the_lattice():
    volume = _nudged_grid_volume([0.2, 0.1, 0.0])  # 0.45 of a cell: out of a solid, not a nudge
    pts = GRID.positions[7] + np.random.default_rng(10).uniform(-0.3, 0.3, (50, 3))
    normals = np.tile(UP, (len(pts), 1))
    a = sample(volume, pts, normals, use_depth=False, blend=replace(Blend(lattice=True), moved_corners=0.15))
    b = sample(volume, pts, normals, use_depth=False, blend=Blend(lattice=True))
    np.testing.assert_array_equal(a.weights, b.weights)


def test_moved_corners_leave_a_cell_they_would_fold_on_its_slot_weights():
    grid = (np.zeros(3), np.array([2.0, 1.0, 1.0]), np.array([4, 2, 2]))
    pos = GRID.positions.copy()
    pts = np.array([[0.6, 0.1, 0.1]])  # near corner 0 of cell (1, 0, 0)
    probes, weights = lattice_weights(grid, pts)
    a, b = probes[0, 0], probes[0, 7]
    pos[a] = pos[a] + 0.9 * (pos[b] - pos[a])  # corner 0 pushed most of the way to the opposite one
    out = moved_weights(grid, pos, probes, weights, reach=2.0)
    np.testing.assert_array_equal(out, weights)
    pos[a] = GRID.positions[a] + [0.01, 0.0, 0.0]  # a small move is taken
    small = moved_weights(grid, pos, probes, weights, reach=2.0)
    assert not np.array_equal(small, weights)
    np.testing.assert_allclose(small[0] @ pos[probes[0]], pts[0], atol=1e-12)  # the point itself


def test_a_volume_without_layout_grid_samples_as_its_mesh_with_one_tap_even_with_the_lattice_asked_for():
    pos = GRID.positions
    volume = make_volume(pos, linear_sh(pos), grid_shape=GRID.grid_shape)
    pts = np.random.default_rng(5).random((50, 3)) * [2, 1, 1]
    asked = Blend(normal_bias=0.25, lattice=True, extrapolate=0.5, normal_extrapolate=0.5)
    a = sample(volume, pts, np.tile(UP, (50, 1)), blend=asked)
    b = sample(volume, pts, np.tile(UP, (50, 1)), blend=Blend(normal_bias=0.25))
    np.testing.assert_array_equal(a.irradiance, b.irradiance)


def test_layout_grid_metadata_names_a_whole_grid_and_nothing_else():
    from lightprobes.sampler import layout_grid_metadata

    volume = make_volume(GRID.positions, linear_sh(GRID.positions), grid_shape=GRID.grid_shape)
    volume.metadata.update(layout_grid_metadata(GRID))
    lo, hi, res = layout_grid(volume)
    np.testing.assert_array_equal(lo, [0, 0, 0])
    np.testing.assert_array_equal(hi, [2, 1, 1])
    np.testing.assert_array_equal(res, [4, 2, 2])
    assert layout_grid_metadata(layout.combine(GRID, layout.points([[0.5, 0.5, 0.7]]))) == {}
    assert layout_grid_metadata(layout.Layout(GRID.positions)) == {}


def test_the_default_normal_bias_samples_the_point_moved_along_its_normal():
    from lightprobes.sampler import DEFAULT_BLEND, volume_spacing

    pos = GRID.positions
    volume = make_volume(pos, linear_sh(pos), grid_shape=GRID.grid_shape)
    assert volume_spacing(volume) == pytest.approx(0.5)  # the grid's cells are 0.5 on a side
    rng = np.random.default_rng(9)
    pts = rng.random((40, 3)) * [1.2, 0.2, 0.2] + 0.4  # a half-spacing bias keeps them inside
    normals = rng.normal(size=(40, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    biased = sample(volume, pts, normals)
    moved = sample(volume, pts + DEFAULT_BLEND.normal_bias * 0.5 * normals, normals, blend=UNBIASED)
    np.testing.assert_allclose(biased.sh, gained(moved.sh), rtol=1e-12)
    np.testing.assert_allclose(biased.sh, gained(linear_sh(pts + DEFAULT_BLEND.normal_bias * 0.5 * normals)), rtol=1e-5)


def test_normal_extrapolation_blends_two_taps_and_reproduces_a_linear_field_at_the_surface():
    pos = GRID.positions
    volume = make_volume(pos, linear_sh(pos), grid_shape=GRID.grid_shape)
    rng = np.random.default_rng(11)
    pts = rng.random((30, 3)) * [1.0, 0.0, 0.5] + [0.5, 0.0, 0.25]  # on the floor, y = 0
    normals = np.tile(UP, (30, 1))
    # taps 0.125 and 0.25 above the floor (spacing 0.5), both in the hull
    one = Blend(normal_bias=0.25)  # the mesh, where the second tap is not tied to a lattice
    q1 = sample(volume, pts, normals, use_depth=False, blend=one)
    q2 = sample(volume, pts, normals, use_depth=False, blend=replace(one, normal_bias=0.5))
    half = sample(volume, pts, normals, use_depth=False, blend=replace(one, normal_extrapolate=0.5))
    np.testing.assert_allclose(half.sh, 1.5 * q1.sh - 0.5 * q2.sh, rtol=1e-12)
    np.testing.assert_array_equal(half.weights, q1.weights)  # the first tap's
    full = sample(volume, pts, normals, use_depth=False, blend=replace(one, normal_extrapolate=1.0))
    np.testing.assert_allclose(full.sh, linear_sh(pts), rtol=1e-5)  # extrapolated back to the floor itself


def test_the_default_on_a_named_grid_extrapolates_a_linear_field_to_a_quarter_spacing_off_the_surface():
    volume = _grid_volume_with_layout()
    rng = np.random.default_rng(12)
    pts = rng.random((30, 3)) * [1.6, 0.0, 0.6] + [0.2, 0.0, 0.2]  # on the box's floor, y = 0
    # this field's irradiance at UP is below 0, where the limiter (tested below) keeps the first tap
    unlimited = replace(DEFAULT_BLEND, max_darkening=float("inf"))
    got = sample(volume, pts, np.tile(UP, (30, 1)), use_depth=False, blend=unlimited)
    # taps at ½ and 1 spacing (0.5) above, extrapolated half-way back: the field 0.125 above the floor
    np.testing.assert_allclose(got.sh, gained(linear_sh(pts + [0.0, 0.125, 0.0])), rtol=1e-5)


def test_the_second_tap_may_darken_the_first_by_at_most_max_darkening_and_may_brighten_freely():
    rng = np.random.default_rng(14)
    pts = rng.random((20, 3)) * [1.6, 0.0, 0.6] + [0.2, 0.0, 0.2]  # on the box's floor, y = 0
    up = np.tile(UP, (20, 1))

    def floor_irradiance(c0_at):  # a band-0 field c_0(y); the default's taps at y = 0.25 and 0.5
        sh = np.zeros((GRID.probe_count, 9, 3))
        sh[:, 0, :] = c0_at(GRID.positions[:, 1])[:, None]
        volume = make_volume(GRID.positions, sh, grid_shape=GRID.grid_shape)
        volume.metadata["layout_grid"] = json.dumps(GRID_SPEC)
        return sample(volume, pts, up, use_depth=False).irradiance[:, 1] / (A_HAT[0] * Y00)

    limit = DEFAULT_BLEND.max_darkening
    assert 0 < limit < 1
    # light rising steeply off the floor: the line through 3 and 5 would take a third off the first
    # tap's 3; the limiter stops it at (1 - limit) × 3
    np.testing.assert_allclose(floor_irradiance(lambda y: 1.0 + 8.0 * y), (1.0 - limit) * 3.0, rtol=1e-5)
    # gently rising (1.2 and 1.4, a twelfth off): the field itself 0.125 above the floor
    np.testing.assert_allclose(floor_irradiance(lambda y: 1.0 + 0.8 * y), 1.1, rtol=1e-5)
    # falling: the extrapolation brightens, unlimited (3 and 1 give the field's 4)
    np.testing.assert_allclose(floor_irradiance(lambda y: 5.0 - 8.0 * y), 4.0, rtol=1e-5)


def test_the_directional_gain_scales_bands_1_and_2_and_leaves_the_mean_and_a_uniform_sky_alone():
    from lightprobes.sh import A_HAT, irradiance_paired

    volume = _grid_volume_with_layout()
    rng = np.random.default_rng(13)
    pts = rng.random((25, 3)) * [1.6, 0.6, 0.6] + [0.2, 0.2, 0.2]
    normals = rng.normal(size=(25, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    plain = sample(volume, pts, normals, use_depth=False, blend=replace(DEFAULT_BLEND, directional_gain=1.0))
    got = sample(volume, pts, normals, use_depth=False)
    assert 0 < DEFAULT_BLEND.directional_gain < 1
    np.testing.assert_allclose(got.sh, gained(plain.sh), rtol=1e-12)
    np.testing.assert_allclose(got.irradiance, np.maximum(irradiance_paired(gained(plain.sh), normals), 0), rtol=1e-12)
    # a uniform sky of radiance L (c_0 = 2√π L, the other coefficients 0): E = π L whatever the gain
    sh = np.zeros((GRID.probe_count, 9, 3))
    sh[:, 0, :] = 2.0 * np.sqrt(np.pi) * 0.7
    sky = make_volume(GRID.positions, sh, grid_shape=GRID.grid_shape)
    np.testing.assert_allclose(sample(sky, pts, normals, use_depth=False).irradiance, np.pi * 0.7, rtol=1e-6)
    assert A_HAT[0] == pytest.approx(np.pi)
