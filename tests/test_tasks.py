"""The task functions: prepare (classify, mesh, lookup, depth_max), the batches, and assembly."""

import json

import numpy as np
import pytest
from probe_scenes import box, room_scene

from lightprobes.layout import LayoutError, grid, points
from lightprobes.volume import FLAG_INSIDE, FLAG_RELOCATED, FLAG_VALID, NO_NEIGHBOUR
from worker.integrator import BakeContext
from worker.quality import Quality
from worker.scene import Material, Scene
from worker.tasks import (
    assemble_volume,
    bake_metadata,
    depth_batch,
    irradiance_batch,
    prepare_probes,
)

PREVIEW = Quality.from_request("preview", rays_per_probe=64, depth_resolution=4)
ROOM_GRID = grid([0, 0, 0], [10, 10, 10], resolution=(4, 5, 4))


@pytest.fixture(scope="module")
def room():
    return BakeContext.from_scene(room_scene(emission_top=[4.0, 4.0, 4.0]))


@pytest.fixture(scope="module")
def room_setup(room):
    # 2.5 × 2 × 2.5 spacing over the 10-unit room: probes on the walls, and (5, 2, 5) at the centre of
    # the block, 1.5 from its faces: farther than half the probe's spacing, so it cannot be moved out
    return prepare_probes(room, ROOM_GRID, PREVIEW)


def test_prepare_leaves_invalid_probes_out_of_the_mesh(room_setup):
    s = room_setup
    assert s.positions.shape == (150, 3) and s.flags.shape == (150,) and s.depth_max.shape == (150,)
    valid = (s.flags & FLAG_VALID) != 0
    inside_block = np.flatnonzero(np.all(ROOM_GRID.positions == [5.0, 2.0, 5.0], axis=1))
    assert list(np.flatnonzero(~valid)) == list(inside_block)
    assert s.flags[inside_block[0]] == FLAG_INSIDE
    used = np.unique(s.mesh.vertices)
    assert set(used) == set(np.flatnonzero(valid))
    assert s.counts["invalid"] == 1 and s.counts["valid"] == 149
    assert s.rays_traced >= 150 * 128


def test_prepare_moves_wall_probes_into_the_room_and_never_reorders(room_setup):
    s = room_setup
    layout = ROOM_GRID.positions
    on_wall = np.any((layout == 0.0) | (layout == 10.0), axis=1)
    assert np.all(s.flags[on_wall] & FLAG_RELOCATED)
    assert np.all((s.positions[on_wall] > 0.0) & (s.positions[on_wall] < 10.0))
    # each moved probe stays within half its spacing of where the layout put it
    assert np.all(np.linalg.norm(s.positions - layout, axis=1) <= 0.5 * 2.0 + 1e-9)
    untouched = ~on_wall & ((s.flags & FLAG_RELOCATED) == 0)
    assert np.array_equal(s.positions[untouched], layout[untouched])


def test_depth_max_is_finite_positive_and_covers_the_tet_edges(room_setup):
    s = room_setup
    assert np.all(np.isfinite(s.depth_max)) and np.all(s.depth_max > 0)
    tets = s.mesh.vertices.astype(np.int64)
    for a in range(4):
        for b in range(a + 1, 4):
            edge = np.linalg.norm(s.positions[tets[:, a]] - s.positions[tets[:, b]], axis=1)
            assert np.all(s.depth_max[tets[:, a]] >= 1.5 * edge - 1e-12)


def test_irradiance_batches_are_bit_identical_whatever_the_split(room, room_setup):
    idx = np.arange(10, 16)
    pos = room_setup.positions[idx]
    whole = irradiance_batch(room, pos, idx, PREVIEW)
    parts = [irradiance_batch(room, pos[a:b], idx[a:b], PREVIEW) for a, b in ((0, 2), (2, 3), (3, 6))]
    assert np.concatenate([p.sh for p in parts]).tobytes() == whole.sh.tobytes()
    assert np.concatenate([p.error for p in parts]).tobytes() == whole.error.tobytes()
    assert whole.sh.shape == (6, 9, 3) and whole.rays_traced >= 6 * PREVIEW.rays_per_probe
    assert sum(p.rays_traced for p in parts) == whole.rays_traced


def test_depth_batch_gives_float32_moments_and_counts_its_rays(room, room_setup):
    idx = np.arange(0, 5)
    dep = depth_batch(room, room_setup.positions[idx], idx, room_setup.depth_max[idx], PREVIEW)
    r = PREVIEW.depth_resolution
    assert dep.depth.shape == (5, r, r, 2) and dep.depth.dtype == np.float32
    assert dep.rays_traced == 5 * r * r * 9
    assert np.all(dep.depth[..., 0] <= room_setup.depth_max[idx, None, None] * (1 + 1e-6))


def fake_results(setup, r=4, fill=1.0):
    n = setup.probe_count
    return np.full((n, 9, 3), fill), np.full(n, 0.02), np.full((n, r, r, 2), 2.0, np.float32)


def test_assemble_stores_design_dtypes_and_zero_for_invalid_probes(room_setup):
    sh, error, depth = fake_results(room_setup)
    meta = bake_metadata("ab" * 32, PREVIEW, created="2026-01-01T00:00:00+00:00")
    v = assemble_volume(room_setup, sh, error, depth, meta)
    assert v.probe_positions.dtype == np.float32 and v.probe_sh.dtype == np.float32
    assert v.probe_depth.dtype == np.float32 and v.probe_error.dtype == np.float32
    assert v.probe_flags.dtype == np.uint8 and v.tet_vertices.dtype == np.uint32
    assert v.tet_neighbours.dtype == np.uint32 and v.lookup.dtype == np.uint32
    invalid = (v.probe_flags & FLAG_VALID) == 0
    assert invalid.sum() == 1
    assert np.all(v.probe_sh[invalid] == 0) and np.all(v.probe_depth[invalid] == 0)
    assert np.all(v.probe_error[invalid] == 0)
    assert np.all(v.probe_sh[~invalid] == 1.0) and np.all(v.probe_error[~invalid] == np.float32(0.02))
    assert np.array_equal(v.probe_positions, room_setup.positions.astype(np.float32))
    hull = v.tet_neighbours == NO_NEIGHBOUR
    assert hull.any() and np.all(v.tet_neighbours[~hull] < len(v.tet_vertices))


def test_assemble_writes_the_metadata_of_design_section_3(room_setup):
    meta = bake_metadata("cd" * 32, PREVIEW, created="2026-01-01T00:00:00+00:00")
    v = assemble_volume(room_setup, *fake_results(room_setup), meta)
    m = v.metadata
    for key in ("format", "format_version", "sh_basis", "octahedral", "lookup_min", "lookup_max",
                "depth_max", "scene_sha256", "bake_params", "seed", "created", "probebake_version"):  # fmt: skip
        assert isinstance(m[key], str) and m[key], key
    assert m["format"] == "probebake.lpv" and m["format_version"] == "1"
    assert m["sh_basis"] == "meep-l2-cs" and m["octahedral"] == "y-up-v1"
    assert m["scene_sha256"] == "cd" * 32 and m["seed"] == str(PREVIEW.seed)
    assert json.loads(m["bake_params"]) == PREVIEW.to_dict()
    assert np.allclose(json.loads(m["lookup_min"]), room_setup.lookup_min)
    assert "1.5" in m["depth_max"] and m["mesh_dimension"] == "3"


@pytest.mark.parametrize("bad", [np.nan, np.inf, 1e39])
def test_assemble_refuses_values_that_are_not_finite_in_float32(room_setup, bad):
    sh, error, depth = fake_results(room_setup)
    sh[3, 0, 0] = bad
    with pytest.raises(ValueError, match="sh"):
        assemble_volume(room_setup, sh, error, depth, {})


def test_assemble_refuses_results_of_the_wrong_probe_count(room_setup):
    sh, error, depth = fake_results(room_setup)
    with pytest.raises(ValueError, match="error"):
        assemble_volume(room_setup, sh, error[:-1], depth, {})


def test_prepare_on_explicit_points_without_a_grid(room):
    p = points([[2.0, 5, 2], [8, 5, 2], [2, 5, 8], [8, 5, 8], [5, 8, 5], [5, 5, 5]])
    s = prepare_probes(room, p, PREVIEW)
    assert np.all(s.flags == FLAG_VALID) and len(s.mesh.vertices) >= 1
    assert s.lookup.ndim == 3


def test_prepare_refuses_a_layout_whose_probes_are_all_inside_geometry(room):
    inside_block = points([[5.0, 2.0, 5.0], [5.1, 2.0, 5.0], [5.0, 2.1, 5.0], [5.0, 2.0, 5.1]])
    with pytest.raises(LayoutError, match="inside geometry"):
        prepare_probes(room, inside_block, PREVIEW)


def test_prepare_on_too_few_probes_for_a_tetrahedron_gives_a_flat_mesh(room):
    s = prepare_probes(room, points([[2.0, 5, 2], [8, 5, 2], [2, 5, 8]]), PREVIEW)
    assert s.mesh.vertices.shape == (0, 4) and np.all(s.flags == FLAG_VALID)
    assert np.all(np.isfinite(s.depth_max)) and np.all(s.depth_max > 0)
    # the triangle's edges set depth_max: 1.5 × the hypotenuse for the two acute corners
    assert s.depth_max[1] == pytest.approx(1.5 * np.sqrt(72.0)) and s.depth_max[2] == s.depth_max[1]
    v = assemble_volume(s, *fake_results(s), bake_metadata("ef" * 32, PREVIEW))
    assert v.metadata["mesh_dimension"] == "2" and v.tet_vertices.shape == (0, 4)


@pytest.mark.parametrize("scale", [1e-3, 1e4])
def test_prepare_and_depth_scale_with_the_scene(room_setup, scale):
    scene = room_scene(emission_top=[4.0, 4.0, 4.0])
    scene.vertices = scene.vertices * scale
    ctx = BakeContext.from_scene(scene)
    layout = grid([0, 0, 0], [10 * scale] * 3, resolution=(4, 5, 4))
    s = prepare_probes(ctx, layout, PREVIEW)
    assert np.array_equal(s.flags, room_setup.flags)
    assert np.allclose(s.positions / scale, room_setup.positions, rtol=1e-9, atol=1e-9)
    assert np.allclose(s.depth_max / scale, room_setup.depth_max, rtol=1e-9)
    idx = np.arange(0, 150, 7)
    base = depth_batch(BakeContext.from_scene(room_scene()), room_setup.positions[idx], idx,
                       room_setup.depth_max[idx], PREVIEW).depth  # fmt: skip
    scaled = depth_batch(ctx, s.positions[idx], idx, s.depth_max[idx], PREVIEW).depth
    assert np.allclose(scaled[..., 0] / scale, base[..., 0], rtol=1e-4)
    assert np.allclose(scaled[..., 1] / scale**2, base[..., 1], rtol=2e-4)


def test_a_grid_whose_wall_probes_moved_in_keeps_its_regular_split():
    v, f = box([0, 0, 0], [4, 2, 2], inward=True)
    scene = Scene(
        v, f.astype(np.int32), np.zeros(len(f), np.int32), [Material("m", np.full(3, 0.5), np.ones(3))]
    )
    layout = grid([0, 0, 0], [4, 2, 2], resolution=(4, 2, 2))
    s = prepare_probes(BakeContext.from_scene(scene), layout, PREVIEW)
    interior = np.all((layout.positions > 0) & (layout.positions < [4, 2, 2]), axis=1)
    assert np.all(s.flags[interior] == FLAG_VALID)
    assert np.all(s.flags[~interior] == FLAG_VALID | FLAG_RELOCATED) and interior.sum() == 3
    assert s.mesh.vertices.shape == (6 * 16, 4)  # the grid's split: six tets per cell
    p, t = s.positions, s.mesh.vertices.astype(np.int64)
    vol = np.einsum(
        "ij,ij->i", np.cross(p[t[:, 1]] - p[t[:, 0]], p[t[:, 2]] - p[t[:, 0]]), p[t[:, 3]] - p[t[:, 0]]
    )
    # every wall probe moved in by the same 0.1, so the tets still fill a box exactly
    assert np.all(vol > 0) and vol.sum() / 6 == pytest.approx(3.8 * 1.8 * 1.8)
