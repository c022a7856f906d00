"""A refined grid (docs/refined-lattice.md): cells split in two along each axis, read on the fine
lattice where they or their neighbours have added probes, the grid's trilinear value everywhere else."""

import json
from dataclasses import replace

import numpy as np
import pytest
from test_sampler import UNBIASED, linear_sh, make_volume

from lightprobes import layout
from lightprobes.sampler import (
    DEFAULT_BLEND,
    Blend,
    lattice_nodes,
    layout_grid,
    layout_grid_metadata,
    sample,
    volume_spacing,
)
from lightprobes.volume import read_volume, write_volume
from worker.quality import PRESETS
from worker.tasks import bake_metadata

SPEC = {"min": [-1.0, 0.0, -1.0], "max": [3.0, 3.0, 2.0], "resolution": [4, 3, 3]}
#: Two cells that share a face (0 and 1), and the one in the far corner (35: x 3, y 2, z 2).
REFINED = (0, 1, 35)
GRID_PROBES = 5 * 4 * 4
#: No depth test, no bias, no second tap: what is tested is the weights themselves.
PLAIN = replace(UNBIASED, normal_extrapolate=0.0)


def refined_volume(sh_of=linear_sh, seed=5, nudge=True):
    """A 5x4x4-probe grid with REFINED split, its probes' SH from `sh_of(positions)`; with `nudge`, one
    added probe and one grid probe moved off their slots within the lattice's reach."""
    base = layout.grid(SPEC["min"], SPEC["max"], resolution=SPEC["resolution"])
    lay = layout.refine(base, REFINED)
    positions = lay.positions.copy()
    if nudge:
        positions[6] += [0.05, -0.04, 0.03]  # a grid probe at a corner of cells 0 and 1
        positions[GRID_PROBES + 5] += [-0.03, 0.04, 0.02]  # an added one
    volume = make_volume(positions, sh_of(positions))
    volume.metadata.update(layout_grid_metadata(lay))
    return volume, lay


def test_refine_adds_each_split_cells_nodes_once():
    base = layout.grid([0, 0, 0], [3, 3, 3], resolution=3)
    one = layout.refine(base, [13])  # the middle cell: 27 nodes of its halves, 8 of them grid probes
    assert one.probe_count == 64 + 19
    # two cells sharing a face share its 9 fine nodes, 4 of them grid probes
    two = layout.refine(base, [13, 14])
    assert two.probe_count == 64 + 19 + 19 - 5
    assert two.grid_refined == (13, 14)
    added = two.positions[64:]
    assert len(np.unique(added, axis=0)) == len(added)
    assert np.all((added >= [1, 1, 1]) & (added <= [3, 2, 2]))  # cells 13 and 14 span x 1..3, y and z 1..2
    # every added node is on the half-cell lattice and no grid probe
    half = added / 0.5
    assert np.allclose(half, np.round(half)) and not np.any(np.all(np.round(half) % 2 == 0, axis=1))


def test_refine_refuses_a_cell_outside_the_grid_and_a_layout_that_is_no_grid():
    base = layout.grid([0, 0, 0], [1, 1, 1], resolution=2)
    with pytest.raises(layout.LayoutError, match="refined"):
        layout.refine(base, [8])
    with pytest.raises(layout.LayoutError, match="whole grid"):
        layout.refine(layout.points([[0, 0, 0], [1, 1, 1]]), [0])


def test_a_linear_field_is_exact_in_split_cells_their_neighbours_and_beyond_the_box():
    volume, _ = refined_volume()
    rng = np.random.default_rng(1)
    points = rng.uniform([-1.4, -0.4, -1.4], [3.4, 3.4, 2.4], (4000, 3))
    got = sample(volume, points, np.tile([0.0, 1.0, 0.0], (len(points), 1)), use_depth=False, blend=PLAIN)
    assert np.allclose(got.sh, linear_sh(points), rtol=1e-5, atol=1e-5)  # float32 storage
    w = np.asarray(got.weights)
    assert w.shape == (len(points), 16)
    assert np.allclose(w.sum(axis=1), 1.0)
    # the added probes carry weight where the split cells are
    assert np.any(w[:, 8:] > 0.1)


def test_nodes_that_are_the_grids_value_give_back_the_grid():
    """Added probes holding the grid's own trilinear SH: the refined grid reads as the grid did, and
    the second tap and extrapolation too (a field that is not linear, so this is not exactness)."""
    rng = np.random.default_rng(2)
    base = layout.grid(SPEC["min"], SPEC["max"], resolution=SPEC["resolution"])
    coarse = make_volume(base.positions, rng.normal(size=(base.probe_count, 9, 3)))
    coarse.metadata.update(layout_grid_metadata(base))
    lay = layout.refine(base, REFINED)
    added = lay.positions[base.probe_count:]
    at_added = sample(coarse, added, np.tile([0.0, 1.0, 0.0], (len(added), 1)), use_depth=False, blend=PLAIN).sh
    volume = make_volume(lay.positions, np.concatenate([coarse.probe_sh, at_added]))
    volume.metadata.update(layout_grid_metadata(lay))
    points = rng.uniform([-1.4, -0.4, -1.4], [3.4, 3.4, 2.4], (3000, 3))
    normals = rng.normal(size=points.shape)
    blend = replace(DEFAULT_BLEND, moved_corners=0.0)
    # the refined grid's bias scales with its fine lattice's spacing, half the grid's
    assert volume_spacing(volume) == pytest.approx(0.5 * volume_spacing(coarse))
    want = sample(coarse, points, normals, use_depth=False, blend=replace(blend, normal_bias=0.5 * blend.normal_bias))
    got = sample(volume, points, normals, use_depth=False, blend=blend)
    assert np.allclose(got.irradiance, want.irradiance, rtol=1e-5, atol=1e-5)


def test_the_light_has_no_seam_where_a_read_fine_cell_meets_a_coarse_one():
    volume, _ = refined_volume(sh_of=lambda p: np.random.default_rng(3).normal(size=(len(p), 9, 3)), nudge=False)
    nodes = lattice_nodes(volume)
    # read fine: the split cells and those sharing a face or edge with them (2 shares cell 1's face);
    # 3 shares nothing with them, nor does (x 0, y 2, z 0)
    assert nodes.fine[0, 0, 0] and nodes.fine[0, 0, 1] and nodes.fine[0, 0, 2] and nodes.fine[2, 2, 3]
    assert not nodes.fine[0, 0, 3] and not nodes.fine[0, 2, 0]
    rng = np.random.default_rng(4)
    up = np.tile([0.0, 1.0, 0.0], (500, 1))
    # every inner face plane (cells are 1 wide), either side of it
    for axis, at in [(0, -1.0 + k) for k in (1, 2, 3)] + [(1, 1.0), (1, 2.0), (2, 0.0), (2, 1.0)]:
        plane = rng.uniform([-1, 0, -1], [3, 3, 2], (500, 3))
        plane[:, axis] = at
        step = np.zeros(3)
        step[axis] = 1e-7
        below = sample(volume, plane - step, up, use_depth=False, blend=PLAIN).sh
        above = sample(volume, plane + step, up, use_depth=False, blend=PLAIN).sh
        assert np.max(np.abs(below - above)) < 1e-5 * np.max(np.abs(volume.probe_sh)), (axis, at)


def test_an_added_probe_is_read_at_its_own_position():
    volume, lay = refined_volume(sh_of=lambda p: np.random.default_rng(6).normal(size=(len(p), 9, 3)))
    probe = GRID_PROBES + 5  # the nudged added probe: the moved cell's map is inverted there
    got = sample(volume, volume.probe_positions[probe:probe + 1].astype(np.float64), np.array([[0.0, 1.0, 0.0]]),
                 use_depth=False, blend=PLAIN)
    assert np.allclose(got.sh[0], volume.probe_sh[probe], rtol=1e-5, atol=1e-5)


def test_a_file_whose_probes_are_not_the_refined_grid_is_read_on_its_mesh():
    volume, _ = refined_volume()
    assert layout_grid(volume) is not None and lattice_nodes(volume) is not None
    spec = json.loads(volume.metadata["layout_grid"])
    spec["refined"] = [0]  # fewer added nodes than the file has probes after the grid's
    volume.metadata["layout_grid"] = json.dumps(spec)
    fresh = replace(volume, metadata=dict(volume.metadata))
    assert layout_grid(fresh) is None
    got = sample(fresh, np.array([[0.5, 1.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    assert np.asarray(got.weights).shape == (1, 4)


def test_a_refined_volume_reads_the_same_after_a_round_trip(tmp_path):
    volume, _ = refined_volume()
    volume.metadata.update(bake_metadata("ab" * 32, PRESETS["preview"], created="2026-01-01T00:00:00+00:00"),
                           depth_max="10.0")
    write_volume(tmp_path / "v.lpv", volume)
    again = read_volume(tmp_path / "v.lpv")
    rng = np.random.default_rng(7)
    points = rng.uniform([-1, 0, -1], [3, 3, 2], (200, 3))
    normals = rng.normal(size=points.shape)
    assert np.array_equal(sample(again, points, normals).irradiance, sample(volume, points, normals).irradiance)


def test_a_refined_layout_comes_back_from_an_auto_part_that_names_its_split_cells():
    base = layout.grid(SPEC["min"], SPEC["max"], resolution=SPEC["resolution"])
    lay = layout.refine(base, REFINED)

    def place(auto, hand, alone):
        return lay.positions, ["placed"], {**SPEC, "refined": list(REFINED)}

    got = layout.layout_from_spec({"auto": {}}, place=place)
    assert got.grid_refined == REFINED and np.array_equal(got.positions, lay.positions)
    assert json.loads(layout_grid_metadata(got)["layout_grid"])["refined"] == list(REFINED)


def test_blend_without_lattice_ignores_the_refinement():
    volume, _ = refined_volume()
    got = sample(volume, np.array([[0.5, 1.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]), blend=Blend())
    assert np.asarray(got.weights).shape == (1, 4)


def test_the_positions_texture_holds_the_fine_lattice_after_the_probes():
    from lightprobes.textures import volume_textures

    volume, _ = refined_volume()
    n = volume.probe_count
    texels = volume_textures(volume, half_float=False)["lpv_t_probe_positions"].array().reshape(-1, 4)
    np.testing.assert_array_equal(texels[:n, :3], volume.probe_positions)
    nodes = lattice_nodes(volume)
    want = nodes.probe.astype(np.float64)
    centre = want[1::2, 1::2, 1::2]
    centre[(centre < 0) & nodes.fine] = -2.0  # a cell read fine whose centre is the grid's value
    got = texels[n:].ravel()[: want.size]
    np.testing.assert_array_equal(got, want.ravel())
    assert set(np.unique(got)) >= {-2.0, -1.0} and got.max() == n - 1
    # a grid that is not refined keeps one texel a probe
    plain = make_volume(layout.grid(SPEC["min"], SPEC["max"], resolution=SPEC["resolution"]).positions,
                        np.ones((GRID_PROBES, 9, 3)))
    plain.metadata["layout_grid"] = json.dumps(SPEC)
    assert volume_textures(plain, half_float=False)["lpv_t_probe_positions"].width == GRID_PROBES


def test_refine_refuses_half_cells_that_float32_cannot_tell_apart():
    # a grid far from the origin whose planes float32 tells apart, one float32 step (1/128 at 1e5)
    # apart, but not its half cells'
    base = layout.grid([1e5, 0, 0], [1e5 + 3 / 128, 1, 1], resolution=(3, 1, 1))
    with pytest.raises(layout.LayoutError, match="refined.*float32|closer than the volume's float32"):
        layout.refine(base, [0])


def test_sample_lists_the_cells_eight_probes_then_the_added_ones_that_weigh():
    from lightprobes.sampler import blended_probes

    volume, _ = refined_volume()
    points = np.array([[-0.7, 0.3, -0.6],   # in split cell 0, by its added nodes
                       [2.5, 0.5, -0.5]])   # in cell 3, read on the grid
    got = sample(volume, points, np.tile([0.0, 1.0, 0.0], (2, 1)), use_depth=False, blend=PLAIN)
    probes, weights = blended_probes(got)
    assert len(probes[0]) > 8 and all(k >= GRID_PROBES for k in probes[0][8:])
    assert len(probes[1]) == 8 and all(k < GRID_PROBES for k in probes[1])
    assert [len(p) for p in probes] == [len(w) for w in weights]
    assert np.allclose([sum(w) for w in weights], 1.0) and all(w != 0.0 for w in weights[0][8:])
