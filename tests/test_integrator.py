"""The path tracer against scenes whose answer is known exactly (DESIGN §2 conventions)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from lightprobes.sh import A_HAT, sh_basis
from worker.integrator import BakeContext, trace_probes
from worker.quality import PRESETS, Quality
from worker.sampling import spherical_fibonacci
from worker.scene import DirectionalLight, Material, PointLight, Scene, Sky

SCALES = [1.0, 1e-3, 1e4]
NORMALS = spherical_fibonacci(64)


def irradiance(sh: np.ndarray, normals: np.ndarray = NORMALS) -> np.ndarray:
    """(B, 9, 3) radiance SH → (B, M, 3) irradiance at unit normals."""
    return np.einsum("mi,bic->bmc", sh_basis(normals) * A_HAT, sh)


def empty_scene(sky: Sky | None = None, lights=()) -> Scene:
    return Scene(
        vertices=np.zeros((0, 3)),
        faces=np.zeros((0, 3), np.int32),
        face_material=np.zeros(0, np.int32),
        materials=[],
        lights=list(lights),
        sky=sky or Sky(),
    )


def closed_box(
    half: float, albedo: float, emission: float, light: tuple[float, float] | None = None
) -> Scene:
    """A closed cube [-half, half]³ with inward-facing walls. With `light` = (size, radiance), a small
    single-sided square light hangs just below the ceiling, facing down, and the walls do not emit."""
    v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * half
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    faces = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])
    tri = v[faces]
    outward = (np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]) * tri.mean(1)).sum(1) > 0
    faces[outward] = faces[outward][:, ::-1]
    materials = [Material("wall", np.full(3, albedo), np.full(3, emission), double_sided=False)]
    face_material = np.zeros(len(faces), np.int32)
    if light is not None:
        size, radiance = light
        s, y = size * half / 2, 0.98 * half
        lv = np.array([[-s, y, -s], [s, y, -s], [s, y, s], [-s, y, s]])
        v = np.concatenate([v, lv])
        faces = np.concatenate([faces, np.array([[8, 9, 10], [8, 10, 11]])])  # normal −y: facing down
        materials.append(Material("light", np.zeros(3), np.full(3, radiance), double_sided=False))
        face_material = np.concatenate([face_material, [1, 1]]).astype(np.int32)
    return Scene(vertices=v, faces=faces.astype(np.int32), face_material=face_material, materials=materials)


def bake(scene: Scene, positions, quality: Quality, indices=None):
    positions = np.atleast_2d(np.asarray(positions, np.float64))
    indices = np.arange(len(positions)) if indices is None else np.asarray(indices)
    return trace_probes(BakeContext.from_scene(scene), positions, indices, quality)


@pytest.mark.parametrize("offset", [0.0, 1e4])
def test_uniform_sky_gives_pi_irradiance_for_every_normal(offset):
    radiance = np.array([1.0, 2.0, 0.5])
    sh, error = bake(empty_scene(Sky(type="uniform", radiance=radiance)), [[offset, -offset, 3.0]], Quality())
    np.testing.assert_allclose(sh[0, 0], 2.0 * np.sqrt(np.pi) * radiance, rtol=1e-12)
    assert np.abs(sh[0, 1:]).max() < 2e-3 * radiance.max()
    np.testing.assert_allclose(irradiance(sh)[0], np.pi * np.broadcast_to(radiance, (64, 3)), rtol=2e-3)
    assert error[0] < 2e-3


def test_directional_light_alone_gives_exact_delta_coefficients():
    direction = np.array([0.3, -0.8, 0.2])
    e = np.array([3.0, 2.0, 1.0])
    scene = empty_scene(lights=[DirectionalLight(direction=direction, irradiance=e)])
    sh, error = bake(scene, [[0.0, 0.0, 0.0], [5.0, 1.0, -2.0]], Quality(rays_per_probe=64, rounds=8))
    s = -direction / np.linalg.norm(direction)
    expected = sh_basis(s)[:, None] * e[None, :]
    np.testing.assert_allclose(sh, np.broadcast_to(expected, sh.shape), rtol=1e-12, atol=1e-15)
    assert (error < 1e-12).all()


@pytest.mark.parametrize("scale", SCALES)
def test_point_light_alone_gives_inverse_square_delta(scale):
    position = np.array([1.0, 2.0, -0.5]) * scale
    intensity = np.array([2.0, 1.0, 4.0])
    scene = empty_scene(lights=[PointLight(position=position, intensity=intensity)])
    sh, _ = bake(scene, [[0.0, 0.0, 0.0]], Quality(rays_per_probe=64, rounds=8))
    d = np.linalg.norm(position)
    expected = sh_basis(position / d)[:, None] * (intensity / d**2)[None, :]
    np.testing.assert_allclose(sh[0], expected, rtol=1e-12, atol=1e-15)


def plane(size: float, albedo: float) -> Scene:
    v = np.array([[-size, 0, -size], [size, 0, -size], [size, 0, size], [-size, 0, size]], float)
    faces = np.array([[0, 2, 1], [0, 3, 2]], np.int32)  # normal +y
    mat = Material("ground", np.full(3, albedo), np.zeros(3), double_sided=False)
    return Scene(vertices=v, faces=faces, face_material=np.zeros(2, np.int32), materials=[mat])


@pytest.mark.parametrize("scale", SCALES)
def test_diffuse_plane_under_uniform_sky_gives_analytic_irradiance(scale):
    a, radiance = 0.4, 1.5
    scene = plane(1e4 * scale, a)
    scene.sky = Sky(type="uniform", radiance=np.full(3, radiance))
    sh, error = bake(scene, [[0.0, scale, 0.0]], Quality(rays_per_probe=2048))
    e = irradiance(sh, np.array([[0, 1.0, 0], [0, -1.0, 0], [1.0, 0, 0], [0, 0, 1.0]]))[0, :, 0]
    # Tolerance: the estimate's own error; the plane's finite size hides a 1e-4 band of sky.
    tol = 4 * error[0] + 1e-3
    np.testing.assert_allclose(e, np.pi * radiance * np.array([1, a, (1 + a) / 2, (1 + a) / 2]), rtol=tol)


@pytest.mark.parametrize("scale", SCALES)
@pytest.mark.parametrize("bounces", [0, 1, 3])
def test_white_furnace_radiance_is_geometric_sum_up_to_max_bounces(scale, bounces):
    a, le = 0.5, 1.0
    scene = closed_box(scale, a, le)
    sh, error = bake(
        scene, [[0.1 * scale, 0.2 * scale, -0.3 * scale]], Quality(rays_per_probe=1024, max_bounces=bounces)
    )
    radiance = sh[0, 0] / (2 * np.sqrt(np.pi))
    expected = le * sum(a**k for k in range(bounces + 1))
    np.testing.assert_allclose(radiance, expected, rtol=4 * error[0] + 1e-3)


@pytest.mark.parametrize("scale", SCALES)
def test_white_furnace_with_russian_roulette_converges_to_le_over_one_minus_albedo(scale):
    a, le = 0.5, 1.0
    scene = closed_box(scale, a, le)
    positions = np.array([[0.1, 0.2, -0.3], [-0.5, 0.5, 0.5]]) * scale
    sh, error = bake(scene, positions, Quality(rays_per_probe=2048, max_bounces=200))
    radiance = sh[:, 0, 0] / (2 * np.sqrt(np.pi))
    np.testing.assert_allclose(radiance, le / (1 - a), rtol=4 * error.max() + 1e-3)


@pytest.mark.slow
def test_production_is_unbiased_within_half_a_percent_in_the_white_furnace():
    a, le = 0.5, 1.0
    scene = closed_box(1.0, a, le)
    positions = np.random.default_rng(3).uniform(-0.8, 0.8, (32, 3))
    sh, _ = bake(scene, positions, PRESETS["production"])
    radiance = sh[:, 0, :] / (2 * np.sqrt(np.pi))
    assert abs(radiance.mean() / (le / (1 - a)) - 1) < 5e-3


def test_one_bounce_is_direct_light_only_on_the_same_code_path():
    # max_bounces 1: meep's direct-only cube-map mode, kept as an option
    a, le = 0.5, 1.0
    sh, error = bake(closed_box(1.0, a, le), [[0.0, 0.1, 0.0]], replace(PRESETS["preview"], max_bounces=1))
    np.testing.assert_allclose(sh[0, 0, 0] / (2 * np.sqrt(np.pi)), le * (1 + a), rtol=4 * error[0] + 2e-3)


def test_preview_includes_every_bounce_of_a_white_furnace():
    # albedo a, emission Le everywhere: Le·Σ_{k=0..64} a^k = Le / (1 − a) to 2^-65
    a, le = 0.5, 1.0
    sh, error = bake(closed_box(1.0, a, le), [[0.0, 0.1, 0.0]], PRESETS["preview"])
    np.testing.assert_allclose(sh[0, 0, 0] / (2 * np.sqrt(np.pi)), le / (1 - a), rtol=4 * error[0] + 2e-3)


@pytest.mark.parametrize("scale", SCALES)
def test_small_emitter_seen_from_afar_gives_radiance_times_solid_angle(scale):
    # A tiny square light facing the probe at distance d: c_i = Le·Ω·Y_i(s) up to (size/d)² terms.
    size, d, le = 0.01, 1.0, 50.0
    s = size / 2
    v = np.array([[-s, d, -s], [s, d, -s], [s, d, s], [-s, d, s]]) * scale
    scene = Scene(
        vertices=v,
        faces=np.array([[0, 1, 2], [0, 2, 3]], np.int32),
        face_material=np.zeros(2, np.int32),
        materials=[Material("light", np.zeros(3), np.full(3, le), double_sided=False)],
    )
    sh, error = bake(scene, [[0.0, 0.0, 0.0]], Quality(rays_per_probe=256, rounds=8))
    omega = size**2 / d**2
    expected = le * omega * sh_basis(np.array([0.0, 1.0, 0.0]))
    np.testing.assert_allclose(sh[0, :, 1], expected, rtol=2e-3, atol=2e-3 * abs(expected).max())
    assert error[0] < 2e-3


def test_same_seed_is_bit_identical_and_batch_split_changes_nothing():
    scene = closed_box(1.0, 0.6, 0.0, light=(0.2, 20.0))
    ctx = BakeContext.from_scene(scene)
    positions = np.random.default_rng(1).uniform(-0.7, 0.7, (6, 3))
    quality = Quality(rays_per_probe=256, rounds=8, seed=11)
    sh1, e1 = trace_probes(ctx, positions, np.arange(6), quality)
    sh2, e2 = trace_probes(ctx, positions, np.arange(6), quality)
    parts = [
        trace_probes(ctx, positions[i : i + k], np.arange(i, i + k), quality)
        for i, k in ((0, 1), (1, 3), (4, 2))
    ]
    sh3 = np.concatenate([p[0] for p in parts])
    e3 = np.concatenate([p[1] for p in parts])
    assert sh1.tobytes() == sh2.tobytes() and e1.tobytes() == e2.tobytes()
    assert sh1.tobytes() == sh3.tobytes() and e1.tobytes() == e3.tobytes()
    other, _ = trace_probes(ctx, positions, np.arange(6), Quality(rays_per_probe=256, rounds=8, seed=12))
    assert not np.array_equal(other, sh1)


@pytest.mark.parametrize("scale", [1e-3, 1e4])
def test_scene_scale_does_not_change_the_result(scale):
    quality = Quality(rays_per_probe=512, rounds=8)
    positions = np.array([[0.2, -0.3, 0.1], [-0.6, 0.5, 0.4]])
    ref, error = bake(closed_box(1.0, 0.6, 0.0, light=(0.2, 20.0)), positions, quality)
    sh, _ = bake(closed_box(scale, 0.6, 0.0, light=(0.2, 20.0)), positions * scale, quality)
    # Same random numbers: only float32 hit rounding differs, far below the Monte-Carlo error.
    e_ref, e = irradiance(ref)[..., 1], irradiance(sh)[..., 1]
    rel = np.sqrt(((e - e_ref) ** 2).mean(1) / (e_ref**2).mean(1))
    assert (rel < 0.5 * error).all()


def test_degenerate_geometry_and_probes_on_surfaces_give_finite_results():
    scene = closed_box(1.0, 0.7, 0.0, light=(0.2, 20.0))
    # A zero-area emissive triangle and a sliver.
    v = np.concatenate(
        [scene.vertices, [[0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0.5, 0], [1e-12, 0.5, 0], [0, 0.5, 1e-12]]]
    )
    faces = np.concatenate([scene.faces, [[12, 13, 14], [15, 16, 17]]]).astype(np.int32)
    scene = Scene(
        vertices=v,
        faces=faces,
        face_material=np.concatenate([scene.face_material, [1, 1]]).astype(np.int32),
        materials=scene.materials,
        sky=Sky(type="uniform", radiance=np.ones(3)),
    )
    positions = np.array([[0.0, -1.0, 0.0], [1.0, 1.0, 1.0], [0.0, 0.5, 0.0], [0.0, 0.98, 0.0]])
    sh, error = bake(scene, positions, Quality(rays_per_probe=256, rounds=8))
    assert np.isfinite(sh).all() and np.isfinite(error).all()


def test_adaptive_sampling_stops_at_the_target_and_spends_fewer_rays():
    scene = closed_box(1.0, 0.6, 0.0, light=(0.2, 20.0))
    ctx = BakeContext.from_scene(scene)
    positions = np.array([[0.0, -0.5, 0.0], [0.3, 0.2, -0.4]])
    full = Quality(rays_per_probe=4096, rounds=64)
    before = ctx.tracer.rays_traced
    _, error_full = trace_probes(ctx, positions, np.arange(2), full)
    rays_full = ctx.tracer.rays_traced - before
    target = float(error_full.max()) * 2.0
    before = ctx.tracer.rays_traced
    _, error = trace_probes(
        ctx, positions, np.arange(2), Quality(rays_per_probe=4096, rounds=64, target_error=target)
    )
    rays_adaptive = ctx.tracer.rays_traced - before
    assert (error <= target).all()
    assert rays_adaptive < 0.6 * rays_full


def test_adaptive_sampling_spends_everything_on_an_unreachable_target():
    scene = closed_box(1.0, 0.6, 0.0, light=(0.2, 20.0))
    quality = Quality(rays_per_probe=512, rounds=8)
    sh_full, e_full = bake(scene, [[0.1, 0.1, 0.1]], quality)
    sh, e = bake(scene, [[0.1, 0.1, 0.1]], Quality(rays_per_probe=512, rounds=8, target_error=1e-9))
    assert sh.tobytes() == sh_full.tobytes() and e.tobytes() == e_full.tobytes()


def honesty_ratios(seeds: int, rays: int):
    """True RMS irradiance error / estimated error per seed, against a bake with 32× the rays."""
    scene = closed_box(1.0, 0.6, 0.0, light=(0.15, 40.0))
    ctx = BakeContext.from_scene(scene)
    position = np.array([[0.35, -0.2, 0.25]])
    ref, _ = trace_probes(ctx, position, [0], Quality(rays_per_probe=rays * 32, rounds=64, seed=10_000))
    e_ref = irradiance(ref)[0] @ np.array([0.2126, 0.7152, 0.0722])
    true, est = [], []
    for seed in range(seeds):
        sh, error = trace_probes(ctx, position, [0], Quality(rays_per_probe=rays, rounds=8, seed=seed))
        e = irradiance(sh)[0] @ np.array([0.2126, 0.7152, 0.0722])
        true.append(np.sqrt(((e - e_ref) ** 2).mean() / (e_ref**2).mean()))
        est.append(error[0])
    return np.array(true), np.array(est)


def test_error_estimate_is_honest_across_seeds():
    true, est = honesty_ratios(seeds=24, rays=256)
    # E[true²] = σ² and the estimate is unbiased for σ², so the ratio of means is near 1 (24 seeds, 8
    # rounds each: a few tens of percent of spread), and true error rarely exceeds twice the estimate.
    ratio = (true**2).mean() / (est**2).mean()
    assert 0.5 < ratio < 1.6, ratio
    assert (true < 2 * est).mean() >= 0.8


@pytest.mark.slow
def test_error_estimate_is_honest_across_many_seeds():
    true, est = honesty_ratios(seeds=200, rays=512)
    ratio = (true**2).mean() / (est**2).mean()
    assert 0.8 < ratio < 1.25, ratio
    assert (true < 2 * est).mean() >= 0.88


def test_rejects_malformed_positions():
    ctx = BakeContext.from_scene(empty_scene())
    with pytest.raises(ValueError, match="positions"):
        trace_probes(ctx, np.zeros((2, 2)), np.arange(2), Quality())
    with pytest.raises(ValueError, match="positions"):
        trace_probes(ctx, np.array([[np.nan, 0, 0]]), np.arange(1), Quality())
    with pytest.raises(ValueError, match="probe_indices"):
        trace_probes(ctx, np.zeros((2, 3)), np.arange(3), Quality())


def lower_hemisphere_sh(radiance: float) -> np.ndarray:
    """SH (9,) of a uniform radiance from every direction with y < 0: only Y_0 and Y_1 survive."""
    out = np.zeros(9)
    out[0] = radiance * 2 * np.pi * sh_basis(np.array([0.0, 0.0, 1.0]))[0]
    out[1] = radiance * np.pi * 0.4886025119029199  # ∫_{y<0} −Y1·y dω = Y1·π
    return out


@pytest.mark.parametrize("scale", SCALES)
def test_directional_light_over_a_diffuse_plane_adds_the_lit_ground(scale):
    a, e = 0.5, 2.0
    direction = np.array([0.6, -0.8, 0.0])  # sun 53° above the horizon
    scene = plane(1e4 * scale, a)
    scene.lights = [DirectionalLight(direction=direction, irradiance=np.full(3, e))]
    sh, error = bake(scene, [[0.0, scale, 0.0]], Quality(rays_per_probe=1024, rounds=8))
    s = -direction / np.linalg.norm(direction)
    expected = e * sh_basis(s) + lower_hemisphere_sh(a * e * s[1] / np.pi)
    np.testing.assert_allclose(sh[0, :, 0], expected, atol=4 * error[0] * abs(expected[0]) + 1e-4)


def test_sun_disc_is_sampled_as_a_cone_at_the_probe_and_on_surfaces():
    a, e, diameter = 0.5, 2.0, 10.0
    direction = np.array([0.0, -1.0, 0.0])
    scene = plane(1e4, a)
    scene.lights = [
        DirectionalLight(direction=direction, irradiance=np.full(3, e), angular_diameter_deg=diameter)
    ]
    sh, error = bake(scene, [[0.0, 1.0, 0.0]], Quality(rays_per_probe=4096, rounds=16))
    c = np.cos(np.radians(diameter / 2))
    # The mean of Y_l over a uniform cone about s is Y_l(s) times (1, (1+c)/2, c(1+c)/2) per band.
    band = np.array([1.0, (1 + c) / 2, c * (1 + c) / 2])[[0, 1, 1, 1, 2, 2, 2, 2, 2]]
    expected = e * sh_basis(-direction) * band + lower_hemisphere_sh(a * e * (1 + c) / 2 / np.pi)
    np.testing.assert_allclose(sh[0, :, 0], expected, atol=4 * error[0] * e + 1e-4)


@pytest.mark.parametrize("scale", [1.0, 1e-3, 1e4])
def test_point_light_over_a_diffuse_plane_matches_quadrature(scale):
    from scipy.integrate import quad

    a, intensity, height, h = 0.5, 3.0, 2.0, 1.0
    scene = plane(1e4, a)
    scene.vertices = scene.vertices * scale
    scene.lights = [
        PointLight(position=np.array([0.0, height, 0.0]) * scale, intensity=np.full(3, intensity))
    ]
    sh, error = bake(scene, [[0.0, h * scale, 0.0]], Quality(rays_per_probe=2048, rounds=16))

    def ground(rho):  # radiance of the plane at distance rho from the light's foot (in units of scale)
        return a / np.pi * intensity * height / (rho * rho + height * height) ** 1.5 / scale**2

    def seen(f):
        return quad(
            lambda rho: f(rho) * ground(rho) * h / (rho * rho + h * h) ** 1.5 * 2 * np.pi * rho, 0, np.inf
        )[0]

    c0 = sh_basis(np.array([0.0, 1.0, 0.0]))[0] * seen(lambda rho: 1.0)
    c1 = 0.4886025119029199 * seen(lambda rho: h / np.sqrt(rho * rho + h * h))
    direct = intensity / ((height - h) * scale) ** 2 * sh_basis(np.array([0.0, 1.0, 0.0]))
    np.testing.assert_allclose(sh[0, 0, 0], direct[0] + c0, rtol=4 * error[0] + 1e-3)
    np.testing.assert_allclose(sh[0, 1, 0], direct[1] + c1, rtol=4 * error[0] + 1e-3)


def test_wide_spot_light_lights_the_ground_like_a_point_light_and_a_reversed_one_not_at_all():
    from worker.scene import SpotLight

    scene = plane(1e4, 0.5)
    position, intensity = np.array([0.0, 2.0, 0.0]), np.full(3, 3.0)
    quality = Quality(rays_per_probe=1024, rounds=8)
    scene.lights = [PointLight(position=position, intensity=intensity)]
    point, error = bake(scene, [[0.3, 1.0, 0.0]], quality)
    scene.lights = [
        SpotLight(position, np.array([0, -1.0, 0]), intensity, inner_cone_deg=89.9, outer_cone_deg=90.0)
    ]
    spot, _ = bake(scene, [[0.3, 1.0, 0.0]], quality)
    np.testing.assert_allclose(spot, point, rtol=1e-3, atol=1e-3 * abs(point).max())
    scene.lights = [
        SpotLight(position, np.array([0, 1.0, 0]), intensity, inner_cone_deg=30.0, outer_cone_deg=45.0)
    ]
    away, _ = bake(scene, [[0.3, 1.0, 0.0]], quality)
    assert np.abs(away).max() == 0.0


def sunny_equirect_sky() -> Sky:
    """A dim equirect sky with a small, very bright patch: the case importance sampling is for."""
    image = np.full((32, 64, 3), 0.2, np.float32)
    image[8:10, 20:22] = [3000.0, 2500.0, 2000.0]
    return Sky(type="equirect", image=image, scale=1.0)


def brute_force_sky_sh(sky: Sky, upper_only: bool = False, count: int = 1 << 20) -> np.ndarray:
    """∫ L Y_i dω (9, 3) by a dense Fibonacci quadrature of `sky_radiance`."""
    from worker.sky import sky_radiance

    dirs = spherical_fibonacci(count)
    radiance = sky_radiance(sky, dirs)
    if upper_only:
        radiance = radiance * (dirs[:, 1:2] > 0)
    return sh_basis(dirs).T @ radiance * (4 * np.pi / count)


def test_equirect_sky_with_a_bright_patch_is_importance_sampled_to_low_error():
    sky = sunny_equirect_sky()
    sh, error = bake(empty_scene(sky), [[0.0, 0.0, 0.0]], Quality(rays_per_probe=1024, rounds=8))
    truth = brute_force_sky_sh(sky)
    e, e_true = irradiance(sh)[0], irradiance(truth[None])[0]
    rel = np.sqrt(((e - e_true) ** 2).mean() / (e_true**2).mean())
    assert error[0] < 0.01  # 1024 uniform directions would miss the patch most of the time
    assert rel < 4 * error[0] + 1e-3


def test_diffuse_plane_under_an_equirect_sky_sees_the_sky_above_and_the_lit_ground_below():
    a = 0.5
    sky = sunny_equirect_sky()
    scene = plane(1e4, a)
    scene.sky = sky
    sh, error = bake(scene, [[0.0, 1.0, 0.0]], Quality(rays_per_probe=2048, rounds=16))
    upper = brute_force_sky_sh(sky, upper_only=True)
    dirs = spherical_fibonacci(1 << 20)
    from worker.sky import sky_radiance

    e_up = (sky_radiance(sky, dirs) * np.maximum(dirs[:, 1:2], 0)).sum(0) * (4 * np.pi / len(dirs))
    expected = upper + lower_hemisphere_sh(1.0)[:, None] * (a * e_up / np.pi)[None, :]
    e, e_true = irradiance(sh)[0], irradiance(expected[None])[0]
    rel = np.sqrt(((e - e_true) ** 2).mean() / (e_true**2).mean())
    assert rel < 4 * error[0] + 2e-3, (rel, error[0])


def test_scenes_with_many_emitters_sample_them_by_power_without_bias(monkeypatch):
    import worker.integrator as integrator

    scene = closed_box(1.0, 0.6, 0.0, light=(0.3, 20.0))
    positions = np.array([[0.2, 0.3, -0.1], [-0.5, -0.6, 0.4]])
    quality = Quality(rays_per_probe=2048, rounds=16)
    table, error = bake(scene, positions, quality)
    monkeypatch.setattr(integrator, "MAX_PROBE_EMITTERS", 1)  # the 2 light triangles now count as many
    power, error_power = bake(scene, positions, quality)
    e_table, e_power = irradiance(table)[..., 1], irradiance(power)[..., 1]
    rel = np.sqrt(((e_table - e_power) ** 2).mean(1) / (e_table**2).mean(1))
    assert (rel < 4 * np.hypot(error, error_power)).all()


def test_wavefront_size_cap_splits_the_batch_without_changing_bits(monkeypatch):
    import worker.integrator as integrator

    scene = closed_box(1.0, 0.6, 0.0, light=(0.2, 20.0))
    ctx = BakeContext.from_scene(scene)
    positions = np.random.default_rng(4).uniform(-0.7, 0.7, (5, 3))
    quality = Quality(rays_per_probe=512, rounds=8, seed=3)
    whole = trace_probes(ctx, positions, np.arange(5), quality)
    monkeypatch.setattr(integrator, "MAX_WAVEFRONT_RAYS", 600)  # one probe per wavefront
    split = trace_probes(ctx, positions, np.arange(5), quality)
    assert whole[0].tobytes() == split[0].tobytes() and whole[1].tobytes() == split[1].tobytes()


def test_many_lights_are_shaded_in_slices_without_changing_bits(monkeypatch):
    import worker.integrator as integrator

    scene = closed_box(1.0, 0.6, 0.0)
    rng = np.random.default_rng(8)
    scene.lights = [
        PointLight(position=rng.uniform(-0.8, 0.8, 3), intensity=np.full(3, 0.5)) for _ in range(40)
    ]
    positions = rng.uniform(-0.7, 0.7, (3, 3))
    quality = Quality(rays_per_probe=256, rounds=8)
    whole = bake(scene, positions, quality)
    monkeypatch.setattr(integrator, "MAX_SHADOW_RAYS", 1000)
    sliced = bake(scene, positions, quality)
    assert whole[0].tobytes() == sliced[0].tobytes()
    assert np.isfinite(whole[0]).all() and whole[0][:, 0].min() > 0


def test_adaptive_bakes_are_bit_identical_whatever_the_batch_split():
    scene = closed_box(1.0, 0.6, 0.0, light=(0.2, 20.0))
    ctx = BakeContext.from_scene(scene)
    positions = np.random.default_rng(1).uniform(-0.7, 0.7, (40, 3))
    quality = Quality(rays_per_probe=256, rounds=32, seed=2, target_error=0.05)
    whole = trace_probes(ctx, positions, np.arange(40), quality)
    parts = [
        trace_probes(ctx, positions[i:j], np.arange(i, j), quality) for i, j in ((0, 1), (1, 23), (23, 40))
    ]
    assert whole[0].tobytes() == np.concatenate([p[0] for p in parts]).tobytes()
    assert whole[1].tobytes() == np.concatenate([p[1] for p in parts]).tobytes()
