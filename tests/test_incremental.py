"""Incremental rebake (docs/incremental.md): kept probes are the base's bits, traced ones a full bake's,
and the whole equals a full rebake of the edited scene within the Monte-Carlo error estimate."""

import threading
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from lightprobes.layout import combine, grid, points, refine
from lightprobes.sh import irradiance
from lightprobes.volume import FLAG_VALID, read_volume
from tests.probe_scenes import box, merge
from worker.executors import make_executor
from worker.graph import BakeRequest, BaseBake, run_bake
from worker.incremental import closed_shells, scene_change, unaffected, winding_numbers
from worker.quality import Quality
from worker.scene import DirectionalLight, Material, PointLight, Scene, Sky

QUALITY = Quality(rays_per_probe=256, max_bounces=3, depth_resolution=4, seed=7)
NORMALS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
# probes inside room A (x in 0..4), inside room B (x in 6..10), and in the open air between them
LAYOUT = grid([0.8, 0.8, 0.8], [9.2, 3.2, 3.2], resolution=(6, 2, 2))


def two_rooms(block_at=(1.0, 0.5, 1.0), block_albedo=0.5, block_emission=0.0, light_b=(8.0, 3.0, 2.0)):
    """Two closed 4-unit rooms (normals inward) 2 units apart, each lit by a point light; room A holds a
    closed block that the edits move or repaint."""
    lo = np.asarray(block_at, float)
    v, f = merge(box([0, 0, 0], [4, 4, 4], inward=True), box([6, 0, 0], [10, 4, 4], inward=True),
                 box(lo, lo + [1.0, 1.0, 1.0]))
    face_material = np.zeros(len(f), np.int32)
    face_material[24:] = 1
    materials = [Material("wall", np.full(3, 0.6), np.zeros(3)),
                 Material("block", np.array([block_albedo, 0.2, 0.1]), np.full(3, block_emission))]
    lights = [PointLight(np.array([2.0, 3.0, 2.0]), np.full(3, 4.0)),
              PointLight(np.asarray(light_b, float), np.full(3, 4.0))]
    return Scene(v, f.astype(np.int32), face_material, materials, lights=lights, sky=Sky())


@pytest.fixture(scope="module")
def pool():
    executor = make_executor("local", workers=1)
    yield executor
    executor.close()


def bake(pool, tmp: Path, name: str, scene: Scene, layout=LAYOUT, base=None, quality=QUALITY):
    scene_path = tmp / f"{name}.scene"
    scene_path.write_bytes(scene.to_bytes())
    events = []
    request = BakeRequest(scene_path, layout, quality, {"created": "2026-01-01T00:00:00Z"}, base=base)
    result = run_bake(request, tmp / name, pool, events.append, threading.Event())
    assert result.status == "succeeded", result.error
    return result, read_volume(result.volume_path), events, BaseBake(name, scene_path, tmp / name)


def test_a_shell_encloses_its_inside_and_not_its_outside():
    v, f = box([0, 0, 0], [4, 4, 4], inward=True)
    shells = closed_shells(v[f])
    assert len(shells) == 1
    w = winding_numbers(shells[0].triangles, np.array([[2.0, 2, 2], [0.1, 3.9, 0.2], [5.0, 2, 2], [2, -0.1, 2]]))
    np.testing.assert_allclose(np.abs(w), [1, 1, 0, 0], atol=1e-9)
    # an open box (one face gone) encloses nothing
    assert closed_shells(v[f[2:]]) == []


def test_a_change_sealed_in_one_room_leaves_every_probe_outside_that_room_unaffected():
    change = scene_change(two_rooms(), two_rooms(block_at=(2.5, 0.5, 2.5)))
    assert change.everywhere is None and change.counts["changed_triangles"] == 24
    keep = unaffected(change, LAYOUT.positions)
    x = LAYOUT.positions[:, 0]
    # room B's probes (enclosed by its shell) and those in the air between the rooms (outside room A's)
    np.testing.assert_array_equal(keep, x > 4)


def test_a_changed_triangle_through_a_wall_or_a_badly_wound_room_separates_nothing():
    # a block straddling room A's wall at x = 4 meets room A's shell: that shell separates nothing from
    # it, so only room B's shell still keeps probes (its own); the air between the rooms is reached
    change = scene_change(two_rooms(), two_rooms(block_at=(3.5, 0.5, 2.5)))
    keep = unaffected(change, LAYOUT.positions)
    x = LAYOUT.positions[:, 0]
    np.testing.assert_array_equal(keep, x > 6)
    # a closed box with one face wound the wrong way has no integer winding number: not a shell
    v, f = box([0, 0, 0], [4, 4, 4], inward=True)
    f = f.copy()
    f[0] = f[0, ::-1]
    assert closed_shells(v[f]) == []


@pytest.mark.parametrize("edit, reason", [
    (lambda s: replace(s, sky=Sky("uniform", radiance=np.ones(3))), "sky"),
    (lambda s: replace(s, lights=s.lights + [DirectionalLight(np.array([0.0, -1, 0]), np.ones(3))]),
     "directional"),
    (lambda s: replace(s, exposure=1.0), "exposure"),
])
def test_edits_that_reach_everywhere_rebake_every_probe(edit, reason):
    change = scene_change(two_rooms(), edit(two_rooms()))
    assert reason in change.everywhere
    assert not unaffected(change, LAYOUT.positions).any()


def test_a_moved_light_rebakes_its_room_and_an_unchanged_scene_keeps_everything():
    x = LAYOUT.positions[:, 0]
    keep = unaffected(scene_change(two_rooms(), two_rooms(light_b=(8.0, 2.0, 2.0))), LAYOUT.positions)
    np.testing.assert_array_equal(keep, x < 6)
    assert unaffected(scene_change(two_rooms(), two_rooms()), LAYOUT.positions).all()


def irradiance_of(volume):
    return irradiance(np.asarray(volume.probe_sh, np.float64), NORMALS)  # (N, 6, 3)


#: LAYOUT with a cell split in room A and one in room B (docs/refined-lattice.md)
REFINED = refine(LAYOUT, [0, 16])


@pytest.mark.parametrize("layout", [LAYOUT, REFINED], ids=["grid", "refined-grid"])
@pytest.mark.parametrize("edited", [two_rooms(block_at=(2.5, 0.5, 2.5)), two_rooms(block_albedo=0.95, block_emission=1.0)],
                         ids=["moved-object", "changed-material"])
def test_incremental_equals_full_rebake_within_the_error_estimate(pool, tmp_path, edited, layout):
    _, base_volume, _, base = bake(pool, tmp_path, "base", two_rooms(), layout=layout)
    full_result, full, _, _ = bake(pool, tmp_path, "full", edited, layout=layout)
    inc_result, inc, events, _ = bake(pool, tmp_path, "inc", edited, layout=layout, base=base)
    assert inc.metadata["layout_grid"] == full.metadata["layout_grid"]  # a refined grid stays one

    x = np.asarray(inc.probe_positions)[:, 0]
    kept = x > 4  # room B and the air between the rooms: the edit is sealed off in room A
    report = inc_result.report["incremental"]
    assert report["base"] == "base"
    inside = (np.asarray(full.probe_flags) & FLAG_VALID) == 0  # in geometry: neither reused nor traced
    assert report["reused"]["irradiance"] == int(kept.sum())
    assert report["traced"]["irradiance"] == len(x) - int(kept.sum()) - int(inside[~kept].sum())

    # kept probes are the base's bits, traced ones the full bake's (randomness is per probe index)
    for name in ("probe_sh", "probe_error", "probe_depth"):
        a, b, c = (np.asarray(getattr(v, name)) for v in (inc, base_volume, full))
        np.testing.assert_array_equal(a[~kept], c[~kept])
        if name != "probe_depth" or layout is LAYOUT:
            np.testing.assert_array_equal(a[kept], b[kept])
    # a refined grid's mesh is Delaunay's, which the moved probes of room A change: a kept probe whose
    # depth range changed with it is traced again (the full bake's bits), the others keep the base's
    a, b, c = (np.asarray(v.probe_depth).reshape(len(x), -1) for v in (inc, base_volume, full))
    as_base = np.all(a == b, axis=1)
    assert np.all((as_base | np.all(a == c, axis=1))[kept])
    assert report["reused"]["depth"] == int(as_base[kept].sum())
    if layout is LAYOUT:  # the grid's own split does not move: every kept probe keeps its depth
        assert report["reused"]["depth"] == int(kept.sum())
    for name in ("probe_positions", "probe_flags", "tet_vertices", "lookup"):
        np.testing.assert_array_equal(np.asarray(getattr(inc, name)), np.asarray(getattr(full, name)))

    # the whole equals the full rebake within the error estimate (relative, per probe, both bakes')
    valid = (np.asarray(full.probe_flags) & FLAG_VALID) != 0
    e_inc, e_full, e_base = irradiance_of(inc), irradiance_of(full), irradiance_of(base_volume)
    mean = np.abs(e_full).mean(axis=(1, 2))
    sigma = np.hypot(np.asarray(inc.probe_error), np.asarray(full.probe_error)) * mean
    diff = np.abs(e_inc - e_full).mean(axis=(1, 2))
    assert np.all(diff[valid] <= 4 * sigma[valid] + 1e-12)
    # ... while the edit itself is visible in room A: the test could fail if kept probes were wrong
    room_a = valid & (x < 4)
    assert np.any(np.abs(e_full - e_base).mean(axis=(1, 2))[room_a] > 4 * sigma[room_a])

    # progress counts only the traced probes
    totals = {e.stage: e.total for e in events if e.kind == "stage_started"}
    assert totals["irradiance"] == report["traced"]["irradiance"]
    assert totals["depth"] == report["traced"]["depth"] <= len(x) - report["reused"]["depth"]
    assert totals["prepare"] == len(x)
    done = [e.done for e in events if e.kind == "progress" and e.stage == "irradiance"]
    assert done and max(done) == totals["irradiance"]


def test_layout_edits_trace_added_probes_drop_removed_ones_and_rebuild_the_mesh(pool, tmp_path):
    _, base_volume, _, base = bake(pool, tmp_path, "base", two_rooms())
    added = np.array([[7.0, 1.5, 1.5], [8.5, 2.5, 2.5]])
    layout = combine(LAYOUT, points(added), remove=[0, 1])
    result, inc, _, _ = bake(pool, tmp_path, "inc", two_rooms(), layout=layout, base=base)
    _, full, _, _ = bake(pool, tmp_path, "full", two_rooms(), layout=layout)

    n = layout.probe_count
    assert n == LAYOUT.probe_count
    report = result.report["incremental"]
    # the scene did not change: every probe the layout kept keeps its bits; the two added are traced
    assert report["reused"]["irradiance"] == n - 2 and report["traced"]["irradiance"] == 2
    np.testing.assert_array_equal(np.asarray(inc.probe_sh)[:-2], np.asarray(base_volume.probe_sh)[2:])
    np.testing.assert_array_equal(np.asarray(inc.probe_sh)[-2:], np.asarray(full.probe_sh)[-2:])
    np.testing.assert_array_equal(np.asarray(inc.tet_vertices), np.asarray(full.tet_vertices))
    np.testing.assert_allclose(np.asarray(inc.probe_positions)[-2:], added)


def test_other_quality_settings_rebake_everything(pool, tmp_path):
    _, _, _, base = bake(pool, tmp_path, "base", two_rooms())
    result, _, _, _ = bake(pool, tmp_path, "inc", two_rooms(), base=base, quality=replace(QUALITY, seed=8))
    assert result.report["incremental"]["reused"] == {"irradiance": 0, "depth": 0}
    assert "quality" in result.report["incremental"]["reason"]
