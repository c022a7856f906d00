"""Stability at the extremes (docs/extremes.md): one test per row of the table, each against a closed form.

Every row bakes through the public path (`worker.api.bake`, `bake_file`), writes the `.lpv`, reads it back
with `read_volume` and checks that every tensor is finite. Each row's measurement is a function that
returns its figures, so the numbers in the doc come from the same code as the assertions:

    .venv/bin/python tests/test_extremes.py      # prints the table's measured column
"""

from __future__ import annotations

import math
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from probe_scenes import box, merge

from lightprobes.layout import combine, grid, layout_from_spec, points
from lightprobes.sampler import sample
from lightprobes.sh import sh_basis
from lightprobes.volume import FLAG_INSIDE, FLAG_VALID, Volume, read_volume, write_volume
from worker.api import bake, bake_file
from worker.quality import UNKNOWN_ERROR, Quality
from worker.scene import DirectionalLight, Material, Scene, Sky

SQRT_PI = math.sqrt(math.pi)
#: float32 storage: a stored coefficient is within this relative distance of the float64 estimate.
F32 = 2.0**-23
#: A Monte-Carlo estimate within this many of its own standard errors of the truth (a fixed seed, so
#: not flaky; a biased estimator fails it).
Z = 4.0
#: Few depth texels: the rows are about irradiance, and depth maps cost rays.
DEPTH_R = 4


def bake_to_file(scene: Scene, layout, quality: Quality, folder: Path) -> Volume:
    """Bake, write the `.lpv`, read it back, and hold that no NaN or Inf reached any tensor of the file."""
    path = Path(folder) / "extreme.lpv"
    write_volume(path, bake(scene, layout, quality, created="2026-01-01T00:00:00Z"))
    volume = read_volume(path)
    assert_finite(volume)
    return volume


def assert_finite(volume: Volume) -> None:
    """No NaN or Inf in any float tensor of a volume read back from its file."""
    for name in ("probe_positions", "probe_sh", "probe_depth", "probe_error"):
        assert np.isfinite(getattr(volume, name)).all(), f"{name} holds a NaN or Inf"


def furnace_value(albedo: float, emission: float, max_bounces: int) -> float:
    """White furnace: radiance Le · Σ_{k=0..max_bounces} a^k in every direction."""
    return emission * sum(albedo**k for k in range(max_bounces + 1))


def furnace(rooms, block=None) -> Scene:
    """Closed rooms [(lo, hi, albedo, emission)], walls facing in, every surface emitting and reflecting
    alike, single-sided (a back face is black). `block` = (lo, hi) adds a closed block (faces out) of the
    first room's material. Inside a room the radiance is the furnace value everywhere."""
    meshes, face_material, materials = [], [], []
    for k, (lo, hi, albedo, emission) in enumerate(rooms):
        meshes.append(box(lo, hi, inward=True))
        face_material += [k] * 12
        materials.append(Material(f"room{k}", np.full(3, albedo), np.full(3, emission), double_sided=False))
    if block is not None:
        meshes.append(box(*block))
        face_material += [0] * 12
    v, f = merge(*meshes)
    return Scene(v, f.astype(np.int32), np.array(face_material, np.int32), materials)


def radiance_c0(volume: Volume) -> np.ndarray:
    """(N, 3) float64: c_0 / (2√π), the radiance of a uniform surround."""
    return volume.probe_sh[:, 0, :].astype(np.float64) / (2.0 * SQRT_PI)


def relative_error(measured: np.ndarray, truth: float) -> np.ndarray:
    return np.abs(np.asarray(measured, np.float64) / truth - 1.0)


def empty_scene(sky: Sky, lights=()) -> Scene:
    return Scene(np.zeros((0, 3)), np.zeros((0, 3), np.int32), np.zeros(0, np.int32), [], list(lights), sky)


# --- Row: 1 ray per probe --------------------------------------------------------------------------------


def one_ray(folder) -> dict:
    """343 probes in a furnace (a = 0.5, Le = 1, 64 bounces) and 2 under a uniform sky, one ray each."""
    q = Quality.from_request("production", rays_per_probe=1, depth_resolution=DEPTH_R)
    box_volume = bake_to_file(
        furnace([([-1] * 3, [1] * 3, 0.5, 1.0)]), grid([-0.5] * 3, [0.5] * 3, resolution=6), q, folder
    )
    truth = furnace_value(0.5, 1.0, q.max_bounces)
    c0 = radiance_c0(box_volume)[:, 0]
    sky_l = np.array([1.0, 2.0, 0.5])
    sky_volume = bake_to_file(
        empty_scene(Sky("uniform", radiance=sky_l)), points([[0, 0, 0], [3, 1, 2]]), q, folder
    )
    return {
        "furnace_mean_error": float(abs(c0.mean() / truth - 1.0)),
        "furnace_standard_error": float(c0.std(ddof=1) / math.sqrt(len(c0)) / truth),
        "furnace_probe_spread": float(c0.std(ddof=1) / truth),
        "sky_c0_error": float(relative_error(radiance_c0(sky_volume), sky_l[None, :]).max()),
        "errors": np.concatenate([box_volume.probe_error, sky_volume.probe_error]),
        "valid": bool(np.all(box_volume.probe_flags & FLAG_VALID)),
    }


def test_one_ray_per_probe_bakes_unbiased_sh_with_an_unknown_error(tmp_path):
    m = one_ray(tmp_path)
    assert m["valid"]
    # the mean over probes of one-ray estimates is the furnace value: each probe's estimate is unbiased
    assert m["furnace_mean_error"] < Z * m["furnace_standard_error"]
    # a uniform sky's c_0 is exact from any one direction (Y_0 is a constant)
    assert m["sky_c0_error"] < 4 * F32
    # one round has no spread: the error is "unknown", stored as the documented finite marker
    assert np.all(m["errors"] == UNKNOWN_ERROR)


@pytest.mark.slow  # a service and its worker process: several seconds
def test_one_ray_per_probe_through_the_http_api_reports_the_error_as_unknown(client):
    """The user's path: POST /v1/bakes with rays_per_probe 1; the volume reads back finite and the report's
    error statistics hold the marker, not NaN."""
    from conftest import FLOOR_OBJ, SMALL_GRID, UNIFORM_SKY, wait_for_terminal

    scene = client.post("/v1/scenes", files={"file": ("floor.obj", FLOOR_OBJ)}, data={"settings": UNIFORM_SKY})
    assert scene.status_code == 201, scene.text
    quality = {"preset": "preview", "rays_per_probe": 1, "depth_resolution": DEPTH_R}
    bake_id = client.post("/v1/bakes", json={"scene": scene.json()["id"], "layout": SMALL_GRID,
                                             "quality": quality}).json()["id"]
    assert wait_for_terminal(client, bake_id, timeout=120.0)["status"] == "succeeded"
    volume = read_volume(client.get(f"/v1/bakes/{bake_id}/volume").content)
    assert_finite(volume)
    assert np.all(volume.probe_error == UNKNOWN_ERROR)
    report = client.get(f"/v1/bakes/{bake_id}/report").json()
    assert report["error"]["max"] == UNKNOWN_ERROR == report["error"]["min"]


# --- Row: 10^6 rays per probe ------------------------------------------------------------------------------

GROUND_HALF = 1e4  # the ground square's half side; the closed form integrates over its exact extent


def ground_scene(albedo: float, sky: float) -> Scene:
    v = np.array([[-1, 0, -1], [1, 0, -1], [1, 0, 1], [-1, 0, 1]], float) * GROUND_HALF
    f = np.array([[0, 2, 1], [0, 3, 2]], np.int32)  # facing +y
    ground = Material("ground", np.full(3, albedo), np.zeros(3))
    return Scene(v, f, np.zeros(2, np.int32), [ground], sky=Sky("uniform", radiance=np.full(3, sky)))


def ground_truth_sh(height: float, albedo: float, sky: float, nodes: int = 400) -> np.ndarray:
    """(9,) radiance SH at (0, height, 0) above the ground square under a uniform sky, with at least one
    bounce: the ground sees only sky, so its radiance is a·L; directions that miss it see L.
    c_i = L ∫ Y_i dω − (1 − a) L ∫_square Y_i dω, the second by Gauss–Legendre in x = h tan u, z = h tan v
    (dω = h³ sec²u sec²v / r³ du dv, smooth and bounded)."""
    t, w = np.polynomial.legendre.leggauss(nodes)
    u_max = math.atan(GROUND_HALF / height)
    u, wu = t * u_max, w * u_max
    tu = np.tan(u)
    x, z = np.meshgrid(height * tu, height * tu, indexing="ij")
    r = np.sqrt(height**2 + x**2 + z**2)
    sec2 = 1.0 + tu**2
    d_omega = height**3 * np.outer(sec2 * wu, sec2 * wu) / r**3
    dirs = np.stack([x / r, -height / r, z / r], axis=-1)
    on_ground = np.einsum("uvi,uv->i", sh_basis(dirs), d_omega)
    truth = -(1.0 - albedo) * sky * on_ground
    truth[0] += 2.0 * SQRT_PI * sky
    return truth


def million_rays(folder, rays: int = 10**6) -> dict:
    """Two probes 1 and 2 units above a 2·10⁴-wide ground (a = 0.5) under a uniform sky, one bounce."""
    heights = [1.0, 2.0]
    q = Quality(rays_per_probe=rays, max_bounces=1, depth_resolution=DEPTH_R)
    start = time.perf_counter()
    volume = bake_to_file(ground_scene(0.5, 1.0), points([[0, h, 0] for h in heights]), q, folder)
    seconds = time.perf_counter() - start
    truth = np.array([ground_truth_sh(h, 0.5, 1.0) for h in heights])
    # error relative to c_0 (the largest coefficient), over all nine coefficients
    err = np.abs(volume.probe_sh[:, :, 0].astype(np.float64) - truth).max(axis=1) / truth[:, 0]
    return {"error": err, "estimate": volume.probe_error.astype(np.float64), "flags": volume.probe_flags,
            "seconds": seconds}


@pytest.mark.slow  # 2·10⁶ camera rays: a few seconds
def test_a_million_rays_per_probe_agree_with_the_ground_and_sky_closed_form(tmp_path):
    m = million_rays(tmp_path)
    assert np.all(m["flags"] == FLAG_VALID)
    assert np.all(m["error"] < 2e-4)
    assert np.all(m["estimate"] < 1e-4)


def test_rays_beyond_one_wavefront_are_traced_in_slices_of_rounds_with_the_same_bits(tmp_path, monkeypatch):
    """10⁶ rays on one probe exceed a wavefront (2^19 camera rays): the rounds go in slices, so memory
    stays bounded; the rounds are independent, so the bits are those of one wavefront."""
    import worker.integrator

    q = Quality(rays_per_probe=4096, max_bounces=2, depth_resolution=DEPTH_R)
    layout = points([[0, 1, 0], [0, 2, 0]])
    whole = bake(ground_scene(0.5, 1.0), layout, q).probe_sh
    monkeypatch.setattr(worker.integrator, "MAX_WAVEFRONT_RAYS", 600)  # 2 rounds of 256 rays a slice
    wavefronts, trace = [], worker.integrator._trace_rounds

    def recording(ctx, positions, keys, rounds, n, *args, **kwargs):
        wavefronts.append(len(positions) * len(rounds) * n)
        return trace(ctx, positions, keys, rounds, n, *args, **kwargs)

    monkeypatch.setattr(worker.integrator, "_trace_rounds", recording)
    sliced = bake(ground_scene(0.5, 1.0), layout, q).probe_sh
    assert sliced.tobytes() == whole.tobytes()
    assert max(wavefronts) <= 600 and sum(wavefronts) == 2 * 4096


# --- Rows: bounces 0 and 64; albedo 0 and 0.999 -----------------------------------------------------------


def furnace_row(folder, albedo: float, max_bounces: int, rays: int = 4096) -> dict:
    q = Quality(rays_per_probe=rays, max_bounces=max_bounces, depth_resolution=DEPTH_R)
    scene = furnace([([-1] * 3, [1] * 3, albedo, 1.0)])
    volume = bake_to_file(scene, points([[0, 0, 0], [0.3, 0.2, -0.4], [-0.6, -0.5, 0.5]]), q, folder)
    truth = furnace_value(albedo, 1.0, max_bounces)
    err = relative_error(radiance_c0(volume), truth).max(axis=1)
    return {"truth": truth, "error": err, "estimate": volume.probe_error.astype(np.float64)}


@pytest.mark.parametrize("max_bounces", [0, 64])
def test_bounces_zero_and_sixty_four_give_the_furnace_sum(tmp_path, max_bounces):
    m = furnace_row(tmp_path, 0.9, max_bounces)
    assert np.all(m["error"] < Z * m["estimate"] + 4 * F32)
    assert np.all(m["estimate"] < 0.05)


@pytest.mark.parametrize(("albedo", "max_bounces"), [(0.0, 64), (0.999, 64), (0.999, 256)])
def test_albedo_zero_and_0999_give_the_furnace_sum(tmp_path, albedo, max_bounces):
    m = furnace_row(tmp_path, albedo, max_bounces, rays=1024)
    assert np.all(m["error"] < Z * m["estimate"] + 4 * F32)
    assert np.all(m["estimate"] < 0.05)


# --- Row: emission 1e-6 and 1e6 in one scene --------------------------------------------------------------


def emission_range(folder) -> dict:
    """Two closed rooms side by side, a = 0.5: walls emitting 1e6 in one and 1e-6 in the other."""
    bright, dim = 1e6, 1e-6
    scene = furnace([([0, 0, 0], [2, 2, 2], 0.5, bright), ([3, 0, 0], [5, 2, 2], 0.5, dim)])
    layout = points([[0.7, 1.0, 1.0], [1.3, 1.0, 1.0], [3.7, 1.0, 1.0], [4.3, 1.0, 1.0]])
    q = Quality(rays_per_probe=4096, max_bounces=64, depth_resolution=DEPTH_R)
    volume = bake_to_file(scene, layout, q, folder)
    c0 = radiance_c0(volume)
    truth = np.array([furnace_value(0.5, e, 64) for e in (bright, bright, dim, dim)])
    return {
        "error": relative_error(c0 / truth[:, None], 1.0).max(axis=1),
        "estimate": volume.probe_error.astype(np.float64),
    }


def test_emission_of_1e6_beside_1e_minus_6_keeps_both_rooms_at_their_furnace_values(tmp_path):
    m = emission_range(tmp_path)
    assert np.all(m["error"] < Z * m["estimate"] + 4 * F32)
    assert np.all(m["estimate"] < 0.02)  # relative: the dim room is as well resolved as the bright one


# --- Row: scale 1e-3 and 1e5, offset 1e6 ------------------------------------------------------------------


def room_scene() -> Scene:
    """A 10-unit grey room (a = 0.5) with a closed block, lit by its emissive ceiling."""
    v, f = merge(box([0, 0, 0], [10, 10, 10], inward=True), box([3.5, 0.5, 3.5], [6.5, 3.5, 6.5]))
    fm = np.zeros(len(f), np.int32)
    fm[6:8] = 1  # the room's y = 10 face
    grey = Material("grey", np.full(3, 0.5), np.zeros(3))
    light = Material("light", np.full(3, 0.5), np.full(3, 4.0))
    return Scene(v, f.astype(np.int32), fm, [grey, light])


def transformed(scale: float, offset: float) -> tuple[Scene, object]:
    scene = room_scene()
    scene.vertices = scene.vertices * scale + offset
    # the extra probe lies 0.1 inside the block's top: classification must move it out at every scale
    lattice = grid(np.full(3, 1.0 * scale + offset), np.full(3, 9.0 * scale + offset), resolution=2)
    return scene, combine(lattice, points(np.array([[5.0, 3.4, 4.0]]) * scale + offset))


SCALE_CASES = [(1e-3, 0.0), (1e5, 0.0), (1.0, 1e6)]


def scale_row(folder, scale: float, offset: float) -> dict:
    q = Quality(rays_per_probe=256, max_bounces=4, depth_resolution=DEPTH_R)
    unit = bake_to_file(*transformed(1.0, 0.0), q, folder)
    other = bake_to_file(*transformed(scale, offset), q, folder)
    c_unit, c_other = unit.probe_sh.astype(np.float64), other.probe_sh.astype(np.float64)
    valid = (unit.probe_flags & FLAG_VALID) != 0
    # each probe's SH difference, relative to its c_0, against the two bakes' combined standard error
    diff = np.abs(c_other - c_unit).max(axis=(1, 2)) / np.abs(c_unit[:, 0]).max(axis=1).clip(1e-300)
    moved = (other.probe_positions.astype(np.float64) - offset) / scale - unit.probe_positions
    mid = np.full((1, 3), 5.0 * scale + offset)
    e = sample(other, mid, [[0.0, 1.0, 0.0]]).irradiance
    return {
        "flags_equal": bool(np.array_equal(unit.probe_flags, other.probe_flags)),
        "diff": diff[valid],
        "estimate": np.hypot(unit.probe_error, other.probe_error)[valid].astype(np.float64),
        "position_shift": float(np.abs(moved).max()),
        "sample_finite": bool(np.isfinite(e).all()),
        "relocated": int(((unit.probe_flags & 4) != 0).sum()),
    }


@pytest.mark.parametrize(("scale", "offset"), SCALE_CASES)
def test_scaled_and_offset_scenes_give_the_unit_scene_sh(tmp_path, scale, offset):
    m = scale_row(tmp_path, scale, offset)
    assert m["flags_equal"] and m["relocated"] >= 1
    # the same seed draws the same numbers: paths part only where float32 rounding in embree differs
    assert np.all(m["diff"] < 1e-4)
    # positions come back in the scene's units; float32 at 1e6 holds 1/16 of a unit
    assert m["position_shift"] < 1e-5 + (0.0625 if offset else 0.0)
    assert m["sample_finite"]


def test_a_layout_finer_than_float32_resolves_at_its_offset_is_refused_naming_the_field():
    """Scale 1e-3 at an offset of 1e6 (a 1 cm room at 1000 km): float32, the volume's positions, steps
    1/16 there, so the probes would collapse onto one point of the file and the sampler would return one
    probe everywhere. The layout is refused instead, as a grid, as points and as an HTTP layout body
    (whose LayoutError the service answers with 422 naming the field)."""
    from lightprobes.layout import LayoutError

    with pytest.raises(LayoutError) as info:
        transformed(1e-3, 1e6)
    assert info.value.field == "grid.resolution" and "float32" in info.value.reason
    with pytest.raises(LayoutError) as info:
        points([[1e6, 0, 0], [1e6 + 0.01, 0, 0]])
    assert info.value.field == "points[1]"
    body = {"grid": {"min": [1e6, 0, 0], "max": [1e6 + 1, 1, 1], "resolution": 2}, "points": [[1e6 + 0.51, 0, 0]]}
    with pytest.raises(LayoutError) as info:
        layout_from_spec(body)  # the point rounds onto a grid probe: caught across the parts
    assert info.value.field == "points"
    transformed(1.0, 1e6)  # 4 units apart at 1e6 is fine


# --- Row: probes inside walls, on a wall, 1e-6 from one ---------------------------------------------------

WALL_PROBES = {
    "deep inside the block": [5.0, 2.0, 5.0],
    "0.1 inside the block": [5.0, 3.4, 6.0],
    "on the floor": [2.0, 0.0, 2.0],
    "on the block's top": [5.0, 3.5, 4.0],
    "1e-6 above the floor": [8.0, 1e-6, 2.0],
    "1e-6 off the block's side": [6.5 + 1e-6, 2.0, 5.0],
    "1e-6 under the block's top": [4.0, 3.5 - 1e-6, 6.0],
    "on a room corner": [0.0, 0.0, 0.0],
    "outside the room": [5.0, 5.0, -1.0],
}


def wall_row(folder) -> dict:
    """A furnace room (a = 0.5, Le = 1) with a block, on a 2-unit grid plus the probes above."""
    scene = furnace([([0] * 3, [10] * 3, 0.5, 1.0)], block=([3.5, 0.5, 3.5], [6.5, 3.5, 6.5]))
    lattice = grid([1.0] * 3, [9.0] * 3, resolution=4)
    layout = layout_from_spec({"grid": {"min": [1] * 3, "max": [9] * 3, "resolution": 4},
                               "points": list(WALL_PROBES.values())})
    q = Quality(rays_per_probe=512, max_bounces=8, depth_resolution=DEPTH_R)
    volume = bake_to_file(scene, layout, q, folder)
    truth = furnace_value(0.5, 1.0, 8)
    c0 = radiance_c0(volume)
    flags = volume.probe_flags
    valid = (flags & FLAG_VALID) != 0
    extra = np.arange(lattice.probe_count, layout.probe_count)
    return {
        "flags": dict(zip(WALL_PROBES, flags[extra].tolist(), strict=True)),
        "error": relative_error(c0[valid], truth).max(axis=1),
        "estimate": volume.probe_error[valid].astype(np.float64),
        "invalid_sh_zero": bool(np.all(volume.probe_sh[~valid] == 0)),
        "valid_inside_room": bool(np.all((volume.probe_positions[valid] > 0) & (volume.probe_positions[valid] < 10))),
    }


def test_probes_in_on_and_next_to_walls_are_moved_into_the_furnace_value_or_left_out(tmp_path):
    m = wall_row(tmp_path)
    flags = m["flags"]
    # every valid probe ends in the room's air and reads the furnace value; none reads a wall's back
    assert m["valid_inside_room"]
    assert np.all(m["error"] < Z * m["estimate"] + 4 * F32)
    assert m["invalid_sh_zero"]
    # too far inside to move within half its spacing: left out, flagged inside
    for name in ("deep inside the block", "outside the room"):
        assert flags[name] & FLAG_INSIDE and not flags[name] & FLAG_VALID, name
    for name in set(WALL_PROBES) - {"deep inside the block", "outside the room"}:
        assert flags[name] & FLAG_VALID, name


# --- Row: coplanar, collinear and duplicate probes --------------------------------------------------------

DEGENERATE_LAYOUTS = {
    # exactly flat and 1e-6 thick (two layers of slivers)
    "coplanar": lambda: points(np.array([[x, 1.0, z] for z in (0, 2, 4) for x in (0, 2, 4)], float)),
    "nearly coplanar": lambda: layout_from_spec(
        {"grid": {"min": [0, 1, 0], "max": [4, 1 + 1e-6, 4], "resolution": [2, 1, 2]}}
    ),
    "collinear": lambda: points(np.array([[t, 2 * t, -t] for t in (0.0, 0.5, 1.0, 3.0)])),
    # the HTTP body's path merges duplicates (with a warning each); a raw Layout keeps them
    "duplicates merged": lambda: layout_from_spec({"points": DUPLICATES.tolist()}),
    "duplicates kept": lambda: points(DUPLICATES),
    "one probe": lambda: points(np.array([[0.5, 0.5, 0.5]])),
}
DUPLICATES = np.array(
    [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 0, 0], [1, 1e-12, 0], [1 + 1e-12, 0, 0], [0.3, 0.3, 0.3]]
)


def degenerate_layout_row(folder, name: str) -> dict:
    """The layout under a uniform sky (no geometry: no probe moves), sampled at 64 points around it."""
    sky_l = np.array([1.0, 2.0, 0.5])
    layout = DEGENERATE_LAYOUTS[name]()
    q = Quality(rays_per_probe=1024, max_bounces=1, depth_resolution=DEPTH_R)
    volume = bake_to_file(empty_scene(Sky("uniform", radiance=sky_l)), layout, q, folder)
    rng = np.random.default_rng(0)
    at = volume.probe_positions.astype(np.float64).mean(axis=0) + rng.normal(size=(64, 3))
    s = sample(volume, at, np.tile([[0.3, 1.0, -0.2]], (64, 1)))
    return {
        "probes": volume.probe_positions.shape[0],
        "tets": volume.tet_vertices.shape[0],
        "warnings": list(layout.warnings),
        "c0_error": float(relative_error(radiance_c0(volume), sky_l[None, :]).max()),
        "sample_error": float(np.abs(s.irradiance / (math.pi * sky_l) - 1.0).max()),
        "weights_finite": bool(np.isfinite(s.weights).all()),
    }


@pytest.mark.parametrize("name", list(DEGENERATE_LAYOUTS))
def test_flat_collinear_and_duplicate_layouts_bake_and_sample_the_uniform_sky(tmp_path, name):
    m = degenerate_layout_row(tmp_path, name)
    assert m["c0_error"] < 4 * F32
    assert m["weights_finite"] and m["sample_error"] < 0.01
    if name == "duplicates merged":
        assert m["probes"] == 5 and len(m["warnings"]) == 3
    if name == "duplicates kept":
        assert m["probes"] == len(DUPLICATES) and m["tets"] >= 1
    if name in ("coplanar", "collinear", "one probe"):
        assert m["tets"] == 0  # a lower-dimensional mesh: the sampler blends along it (docs/interpolation.md)


# --- Row: a sun of 1e5 beside a sky of 1e-2 ---------------------------------------------------------------


def sun_and_sky(folder, angular_diameter_deg: float) -> dict:
    e_sun, l_sky = 1e5, 1e-2
    travel = np.array([0.3, -0.8, 0.2]) / np.linalg.norm([0.3, -0.8, 0.2])
    sun = DirectionalLight(travel, np.full(3, e_sun), angular_diameter_deg)
    scene = empty_scene(Sky("uniform", radiance=np.full(3, l_sky)), [sun])
    q = Quality(rays_per_probe=1024, max_bounces=1, depth_resolution=DEPTH_R)
    volume = bake_to_file(scene, points([[0, 0, 0], [4, 1, -3]]), q, folder)
    # sum of the two closed forms: the sun's c_i = E·Y_i(s), the sky's c_0 = 2√π·L
    truth = e_sun * sh_basis(-travel)
    truth[0] += 2.0 * SQRT_PI * l_sky
    sh = volume.probe_sh[:, :, 0].astype(np.float64)
    sky_seen = sh[:, 0] - e_sun * sh_basis(-travel)[0]
    return {
        "error": np.abs(sh - truth).max(axis=1) / np.abs(truth).max(),
        "sky_c0_error": relative_error(sky_seen, 2.0 * SQRT_PI * l_sky),
        "estimate": volume.probe_error.astype(np.float64),
    }


@pytest.mark.parametrize("angular_diameter_deg", [0.0, 0.53])
def test_a_sun_of_1e5_beside_a_sky_of_1e_minus_2_is_the_sum_of_both_closed_forms(tmp_path, angular_diameter_deg):
    m = sun_and_sky(tmp_path, angular_diameter_deg)
    # a delta sun is exact; a disc of half-angle θ is sampled (16 lattice points a round) and smears
    # l = 2 by 1 − cos θ ≈ 1e-5 at 0.53°
    assert np.all(m["error"] < (4 * F32 if angular_diameter_deg == 0 else 3e-4))
    # the sky's 1e-2 is resolved in c_0 down to half the float32 step of the sun's part (0.001 of 0.035)
    assert np.all(m["sky_c0_error"] < 0.06)
    assert np.all(m["estimate"] < 1e-3)


# --- Row: degenerate triangles ----------------------------------------------------------------------------

DEGENERATE_TRIANGLES = np.array(
    [
        [[2, 2, 2], [2, 2, 2], [2, 2, 2]],  # a point
        [[1, 1, 1], [3, 3, 3], [5, 5, 5]],  # collinear
        [[4, 6, 4], [6, 6, 4], [4, 6, 4]],  # a repeated corner
        [[7, 3, 3], [8, 3, 3], [7.5, 3, 3 + 1e-30]],  # a sliver whose area underflows float64's square
    ],
    float,
)


def degenerate_triangles(folder, via_file: bool) -> dict:
    """A furnace room (a = 0.5, Le = 1) holding zero-area triangles, as a Scene or through an OBJ file."""
    q = Quality(rays_per_probe=1024, max_bounces=8, depth_resolution=DEPTH_R)
    layout = grid([1.5] * 3, [8.5] * 3, resolution=2)
    truth = furnace_value(0.5, 1.0, 8)
    folder = Path(folder)
    v, f = box([0] * 3, [10] * 3, inward=True)
    bad_v = DEGENERATE_TRIANGLES.reshape(-1, 3)
    bad_f = len(v) + np.arange(len(bad_v)).reshape(-1, 3)
    vertices, faces = np.concatenate([v, bad_v]), np.concatenate([f, bad_f])
    warnings = []
    if via_file:
        obj = ["mtllib room.mtl", "usemtl wall"]
        obj += [f"v {x!r} {y!r} {z!r}" for x, y, z in vertices.tolist()]
        obj += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
        (folder / "room.obj").write_text("\n".join(obj) + "\n")
        (folder / "room.mtl").write_text("newmtl wall\nKd 0.5 0.5 0.5\nKe 1 1 1\n")
        from worker.loaders import load_scene_file

        warnings = load_scene_file(folder / "room.obj").warnings
        bake_file(folder / "room.obj", layout, q, folder / "room.lpv", created="2026-01-01T00:00:00Z")
        volume = read_volume(folder / "room.lpv")
        assert_finite(volume)
    else:
        wall = Material("wall", np.full(3, 0.5), np.full(3, 1.0), double_sided=False)
        scene = Scene(vertices, faces.astype(np.int32), np.zeros(len(faces), np.int32), [wall])
        volume = bake_to_file(scene, layout, q, folder)
    return {
        "error": relative_error(radiance_c0(volume), truth).max(axis=1),
        "estimate": volume.probe_error.astype(np.float64),
        "valid": bool(np.all(volume.probe_flags & FLAG_VALID)),
        "warnings": warnings,
    }


@pytest.mark.parametrize("via_file", [False, True], ids=["scene", "obj-file"])
def test_degenerate_triangles_neither_scatter_nor_emit_nor_poison_the_file(tmp_path, via_file):
    m = degenerate_triangles(tmp_path, via_file)
    assert m["valid"]
    assert np.all(m["error"] < Z * m["estimate"] + 4 * F32)
    if via_file:
        assert any("zero-area" in w for w in m["warnings"])


# --- The table's measured column --------------------------------------------------------------------------


def fmt_list(x) -> str:
    return "/".join(f"{v:.2g}" for v in np.atleast_1d(x))


def _print_table() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        m = one_ray(tmp)
        print(f"1 ray: furnace mean over 343 probes off by {m['furnace_mean_error']:.2g} "
              f"(standard error {m['furnace_standard_error']:.2g}, one probe's spread {m['furnace_probe_spread']:.2g}); "
              f"sky c0 {m['sky_c0_error']:.2g}; probe_error {fmt_list(np.unique(m['errors']))}")
        m = million_rays(tmp)
        print(f"1e6 rays: error {fmt_list(m['error'])} of c0, estimate {fmt_list(m['estimate'])}, "
              f"{m['seconds']:.1f} s for both probes")
        for b in (0, 64):
            m = furnace_row(tmp, 0.9, b)
            print(f"bounces {b}: truth {m['truth']:.6g}, error {fmt_list(m['error'])}, estimate {fmt_list(m['estimate'])}")
        for a, b in ((0.0, 64), (0.999, 64), (0.999, 256)):
            m = furnace_row(tmp, a, b, rays=1024)
            print(f"albedo {a} bounces {b}: truth {m['truth']:.6g}, error {fmt_list(m['error'])}, "
                  f"estimate {fmt_list(m['estimate'])}")
        m = emission_range(tmp)
        print(f"emission 1e6 | 1e-6: error {fmt_list(m['error'])}, estimate {fmt_list(m['estimate'])}")
        for s, o in SCALE_CASES:
            m = scale_row(tmp, s, o)
            print(f"scale {s:g} offset {o:g}: flags equal {m['flags_equal']}, max SH diff {m['diff'].max():.2g} "
                  f"(combined estimate {m['estimate'].max():.2g}), position shift {m['position_shift']:.2g}")
        m = wall_row(tmp)
        print(f"walls: flags {m['flags']}, error max {m['error'].max():.2g}, estimate max {m['estimate'].max():.2g}")
        for name in DEGENERATE_LAYOUTS:
            m = degenerate_layout_row(tmp, name)
            print(f"{name}: {m['probes']} probes, {m['tets']} tets, c0 {m['c0_error']:.2g}, "
                  f"sample {m['sample_error']:.2g}, warnings {len(m['warnings'])}")
        for d in (0.0, 0.53):
            m = sun_and_sky(tmp, d)
            print(f"sun {d}°: error {fmt_list(m['error'])}, sky c0 {fmt_list(m['sky_c0_error'])}, estimate {fmt_list(m['estimate'])}")
        for via in (False, True):
            m = degenerate_triangles(tmp, via)
            print(f"degenerate triangles ({'obj' if via else 'scene'}): {len(m['error'])} probes, error max "
                  f"{m['error'].max():.2g} (estimate max {m['estimate'].max():.2g}), warnings {m['warnings']}")


def _print_rays(rays: int) -> None:
    """`rays N`: seconds and this process's peak memory for the two ground probes at N rays each."""
    import resource

    with tempfile.TemporaryDirectory() as tmp:
        m = million_rays(tmp, rays)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"{rays} rays per probe: {m['seconds']:.1f} s for 2 probes, peak {peak:.0f} MB, "
          f"error {fmt_list(m['error'])} of c0")


if __name__ == "__main__":
    import sys

    if sys.argv[1:2] == ["rays"]:
        _print_rays(int(sys.argv[2]))
    else:
        _print_table()
