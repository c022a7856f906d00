"""End to end through `worker.api`: the bundled Cornell box baked at preview quality into a `.lpv`."""

from pathlib import Path

import numpy as np
import pytest

from lightprobes.layout import grid
from lightprobes.sh import irradiance
from lightprobes.volume import FLAG_VALID, NO_NEIGHBOUR, read_volume
from worker.api import bake, bake_file
from worker.loaders import load_scene_file
from worker.quality import Quality, QualityError

ROOT = Path(__file__).resolve().parents[1]
CORNELL = ROOT / "examples" / "cornell-box" / "CornellBox-Original.obj"
CREATED = "2026-01-01T00:00:00+00:00"
# x, z in {-0.8, 0, 0.8}, y in {0.2, 1.0, 1.8}: the centre column runs under the ceiling light
CORNELL_GRID = grid([-0.8, 0.2, -0.8], [0.8, 1.8, 0.8], resolution=(2, 2, 2))
PREVIEW = Quality.from_request("preview")


@pytest.fixture(scope="module")
def cornell():
    return load_scene_file(CORNELL)


@pytest.fixture(scope="module")
def baked(cornell, tmp_path_factory):
    path = tmp_path_factory.mktemp("bake") / "cornell.lpv"
    progress = []
    volume = bake_file(
        CORNELL, CORNELL_GRID, PREVIEW, path, created=CREATED, on_progress=lambda *e: progress.append(e)
    )
    return volume, path, progress


def probe_at(volume, x, y, z):
    i = np.flatnonzero(np.all(np.isclose(CORNELL_GRID.positions, [x, y, z]), axis=1))
    assert len(i) == 1
    return int(i[0])


def test_bake_file_writes_a_volume_that_reads_back_identical(baked):
    volume, path, _ = baked
    back = read_volume(path)
    n, r = CORNELL_GRID.probe_count, PREVIEW.depth_resolution
    assert back.probe_positions.shape == (n, 3) and back.probe_sh.shape == (n, 9, 3)
    assert back.probe_depth.shape == (n, r, r, 2) and back.probe_flags.shape == (n,)
    assert back.probe_error.shape == (n,) and back.tet_vertices.shape[1] == 4
    for name in ("probe_positions", "probe_sh", "probe_depth", "probe_flags", "probe_error",
                 "tet_vertices", "tet_neighbours", "lookup"):  # fmt: skip
        assert np.array_equal(getattr(back, name), getattr(volume, name)), name
    assert back.metadata["created"] == CREATED
    assert back.metadata["scene_sha256"] == load_scene_file(CORNELL).sha256


def test_baked_volume_is_finite_and_consistent(baked):
    volume, _, _ = baked
    for name in ("probe_positions", "probe_sh", "probe_depth", "probe_error"):
        assert np.isfinite(getattr(volume, name)).all(), name
    valid = (volume.probe_flags & FLAG_VALID) != 0
    assert valid.sum() >= 20
    assert set(np.unique(volume.tet_vertices)) == set(np.flatnonzero(valid))
    nb = volume.tet_neighbours
    assert np.all((nb == NO_NEIGHBOUR) | (nb < len(volume.tet_vertices)))
    assert volume.lookup.max() < len(volume.tet_vertices)
    assert np.all(volume.probe_error[valid] > 0)
    assert np.all(volume.probe_depth[valid, ..., 1] >= volume.probe_depth[valid, ..., 0] ** 2 * (1 - 1e-5))


def test_light_overhead_makes_upward_irradiance_fall_with_distance_from_it(baked):
    volume, _, _ = baked
    up, down = np.array([[0.0, 1.0, 0.0]]), np.array([[0.0, -1.0, 0.0]])
    column = [probe_at(volume, 0.0, y, 0.0) for y in (1.8, 1.0, 0.2)]
    e_up = irradiance(volume.probe_sh[column].astype(float), up)[:, 0].sum(axis=-1)
    e_down = irradiance(volume.probe_sh[column].astype(float), down)[:, 0].sum(axis=-1)
    assert e_up[0] > e_up[1] > e_up[2] > 0
    # facing the light beats facing the lit floor (albedo below 0.8) at every height
    assert np.all(e_up > e_down)


def test_red_and_green_walls_tint_the_probes_beside_them(baked):
    volume, _, _ = baked
    c0 = volume.probe_sh[:, 0, :].astype(float)
    left = [probe_at(volume, -0.8, 1.0, z) for z in (-0.8, 0.0, 0.8)]  # near the red wall (x = -1)
    right = [probe_at(volume, 0.8, 1.0, z) for z in (-0.8, 0.0, 0.8)]  # near the green wall (x = +1)
    red_over_green = c0[:, 0] / c0[:, 1]
    assert red_over_green[left].mean() > red_over_green[right].mean()


def test_progress_reports_every_stage_to_completion(baked):
    _, _, progress = baked
    n = CORNELL_GRID.probe_count
    stages = [s for s, _, _ in progress]
    assert [s for i, s in enumerate(stages) if i == 0 or stages[i - 1] != s] == [
        "prepare", "irradiance", "depth", "assemble"
    ]  # fmt: skip
    last = {s: (done, total) for s, done, total in progress}
    assert all(v == (n, n) for v in last.values())


def test_same_seed_gives_identical_bytes_whatever_the_batch_split(cornell, baked, tmp_path):
    from lightprobes.volume import write_volume

    _, path, _ = baked
    small = grid([-0.8, 0.2, -0.8], [0.8, 1.8, 0.8], resolution=(2, 2, 2))
    again = bake(cornell, small, PREVIEW, created=CREATED, batch_probes=5)
    write_volume(tmp_path / "again.lpv", again)
    assert (tmp_path / "again.lpv").read_bytes() == path.read_bytes()


def test_a_different_seed_changes_the_sh_but_not_the_geometry(cornell, baked):
    volume, _, _ = baked
    other = bake(cornell, CORNELL_GRID, Quality.from_request("preview", seed=7), created=CREATED)
    assert not np.array_equal(other.probe_sh, volume.probe_sh)
    assert np.array_equal(other.probe_positions, volume.probe_positions)
    assert np.array_equal(other.tet_vertices, volume.tet_vertices)


def test_bad_arguments_are_refused_with_the_field_named(cornell):
    with pytest.raises(ValueError, match="workers"):
        bake(cornell, CORNELL_GRID, PREVIEW, workers=0)
    with pytest.raises(ValueError, match="batch_probes"):
        bake(cornell, CORNELL_GRID, PREVIEW, batch_probes=0)
    with pytest.raises(TypeError, match="layout"):
        bake(cornell, CORNELL_GRID.positions, PREVIEW)
    with pytest.raises(QualityError, match="quality.rays_per_probe"):
        bake(cornell, CORNELL_GRID, Quality(rays_per_probe=0))


def test_white_furnace_bakes_to_emission_times_one_plus_albedo_at_one_bounce():
    # closed box, albedo 0.5, emission 1 everywhere: radiance Le (1 + a) = 1.5 with max_bounces = 1,
    # in every direction, so c_0 = 2√π · 1.5 and E(n) = π · 1.5 for every normal
    scene = load_scene_file(ROOT / "examples" / "furnace" / "furnace.glb")
    lo, hi = scene.bounds
    layout = grid(lo, hi, resolution=(2, 2, 2))  # the hull probes sit on the walls and must move in
    volume = bake(scene, layout, Quality.from_request("preview", rays_per_probe=1024, max_bounces=1))
    assert np.all(volume.probe_flags & FLAG_VALID)
    assert np.all((volume.probe_positions > lo) & (volume.probe_positions < hi))
    radiance = volume.probe_sh[:, 0, :].astype(float) / (2.0 * np.sqrt(np.pi))
    assert radiance.mean() == pytest.approx(1.5, rel=0.005)
    # per probe, within four of its own error estimates (honest by test_integrator; under 1 % at 1024 rays)
    error = volume.probe_error.astype(float)[:, None]
    assert np.all(error < 0.01)
    assert np.all(np.abs(radiance / 1.5 - 1) < 4 * error)
    normals = np.array([[1.0, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]])
    e = irradiance(volume.probe_sh.astype(float), normals)
    assert np.all(np.abs(e / (np.pi * 1.5) - 1) < 4 * error[:, None])


def test_empty_scene_under_a_uniform_sky_bakes_pi_l_irradiance_and_open_depth():
    from worker.scene import Scene, Sky

    radiance = np.array([0.5, 1.0, 2.0])
    scene = Scene(np.zeros((0, 3)), np.zeros((0, 3), np.int32), np.zeros(0, np.int32), [],
                  sky=Sky("uniform", radiance=radiance))  # fmt: skip
    layout = grid([0, 0, 0], [2, 1, 1], resolution=(2, 1, 1))
    volume = bake(scene, layout, PREVIEW)
    assert np.all(volume.probe_flags == FLAG_VALID)
    assert np.allclose(volume.probe_sh[:, 0, :], 2.0 * np.sqrt(np.pi) * radiance, rtol=1e-5)
    # the higher bands are zero up to the direction set's imbalance, well under 1% of c_0
    assert np.all(np.abs(volume.probe_sh[:, 1:, :]) < 0.01 * volume.probe_sh[:, :1, :])
    normals = np.array([[0.0, 1, 0], [0, -1, 0], [1, 0, 0], [0.6, 0, 0.8]])
    assert np.allclose(irradiance(volume.probe_sh.astype(float), normals), np.pi * radiance, rtol=5e-3)
    # nothing is hit, so every texel reads depth_max: 1.5 × the probe's longest incident tet edge
    p, tets = volume.probe_positions.astype(float), volume.tet_vertices.astype(int)
    longest = [max(np.linalg.norm(p[i] - p[b]) for t in tets if i in t for b in t) for i in range(len(p))]
    expected = 1.5 * np.array(longest)[:, None, None]
    assert np.allclose(volume.probe_depth[..., 0], expected, rtol=1e-6)
    assert np.allclose(volume.probe_depth[..., 1], expected**2, rtol=1e-6)
