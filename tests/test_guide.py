"""Guided camera rays (`quality.guiding`, worker.guide): the density drawn from is the one reported, a
guided bake agrees with a closed form, has less spread than an unguided one where the light comes from
a small part of the sphere, and stays deterministic."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from lightprobes.sh import A_HAT, sh_basis
from worker import guide
from worker.cache import build_cache
from worker.integrator import BakeContext, trace_probes
from worker.lighting import LUMINANCE
from worker.quality import Quality, QualityError
from worker.sampling import hash_uniforms, lattice_uniforms, spherical_fibonacci
from worker.scene import Material, Scene, Sky

HOLE = 0.25
NORMALS = spherical_fibonacci(64)  # half side of the skylight in the box's ceiling


def test_sampling_draws_each_bin_with_its_probability_and_reports_that_density():
    rng = np.random.default_rng(3)
    acc = rng.exponential(size=(2, guide.GUIDE_BINS)) ** 3  # peaked, as a view of a few openings is
    acc[1, :40] = 0.0  # bins the pilot saw nothing in keep the uniform share
    row_cdf, col_cdf = guide.build(acc)
    n = 200_000
    u = lattice_uniforms(np.array([7, 8], np.uint64), np.zeros(2, np.uint64), 1, n, permute=False).reshape(-1, 2)
    probe = np.repeat(np.arange(2), n)
    dirs, pdf = guide.sample(u, probe, row_cdf, col_cdf)
    # the integrator's form, the lattice made in place, gives the same bits
    shifts = hash_uniforms(np.array([7, 8], np.uint64), np.zeros(2, np.uint64), 1, 2)
    in_place = guide.sample_lattice(shifts, n, np.arange(2), row_cdf, col_cdf)
    assert np.array_equal(in_place[0], dirs) and np.array_equal(in_place[1], pdf)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0, rtol=1e-12)
    bins = guide.guide_bins(dirs, guide.GUIDE_Z, guide.GUIDE_PHI)
    h = acc / acc.sum(axis=1, keepdims=True)
    prob = guide.GUIDE_UNIFORM / guide.GUIDE_BINS + (1 - guide.GUIDE_UNIFORM) * h  # the module docstring's p
    for g in range(2):
        freq = np.bincount(bins[probe == g], minlength=guide.GUIDE_BINS) / n
        np.testing.assert_allclose(freq, prob[g], atol=2e-4)  # a stratified set hits each bin's share closely
        # the density is the drawn bin's probability over its solid angle
        np.testing.assert_allclose(pdf[probe == g], prob[g][bins[probe == g]] * guide.GUIDE_BINS / (4 * np.pi),
                                   rtol=1e-9)
        # and integrates to one: E[1/p] is the sphere's solid angle
        np.testing.assert_allclose(np.mean(1.0 / pdf[probe == g]), 4 * np.pi, rtol=1e-3)


def skylight_scene(albedo: float = 0.0) -> Scene:
    """A closed box [-1, 1]³ (black by default) with a square skylight |x|, |z| < HOLE in its ceiling,
    under a uniform sky: the probe at the centre sees the sky through 1.9% of its sphere."""
    quads = [  # the ceiling (y = 1) around the hole, then the other five walls, normals inward
        ([-1, 1, -1], [-HOLE, 1, -1], [-HOLE, 1, 1], [-1, 1, 1]),
        ([HOLE, 1, -1], [1, 1, -1], [1, 1, 1], [HOLE, 1, 1]),
        ([-HOLE, 1, -1], [HOLE, 1, -1], [HOLE, 1, -HOLE], [-HOLE, 1, -HOLE]),
        ([-HOLE, 1, HOLE], [HOLE, 1, HOLE], [HOLE, 1, 1], [-HOLE, 1, 1]),
        ([-1, -1, -1], [-1, -1, 1], [1, -1, 1], [1, -1, -1]),
        ([-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1]),
        ([-1, -1, 1], [-1, 1, 1], [1, 1, 1], [1, -1, 1]),
        ([-1, -1, -1], [-1, 1, -1], [-1, 1, 1], [-1, -1, 1]),
        ([1, -1, -1], [1, -1, 1], [1, 1, 1], [1, 1, -1]),
    ]
    v = np.array([p for q in quads for p in q], float)
    f = np.array([[4 * k, 4 * k + 1, 4 * k + 2] for k in range(len(quads))]
                 + [[4 * k, 4 * k + 2, 4 * k + 3] for k in range(len(quads))], np.int32)
    wall = Material("wall", np.full(3, albedo), np.zeros(3))
    return Scene(v, f, np.zeros(len(f), np.int32), [wall], sky=Sky("uniform", radiance=np.ones(3)))


def skylight_truth(nodes: int = 200) -> np.ndarray:
    """c_i = ∫_hole Y_i dω from the centre, dω = dx dz / r³ on the plane y = 1 (Gauss–Legendre)."""
    t, w = np.polynomial.legendre.leggauss(nodes)
    x, z = np.meshgrid(t * HOLE, t * HOLE, indexing="ij")
    r = np.sqrt(1 + x**2 + z**2)
    weight = np.outer(w, w) * HOLE**2 / r**3
    return np.einsum("uvi,uv->i", sh_basis(np.stack([x / r, 1 / r, z / r], -1)), weight)


def irradiance_lum(sh: np.ndarray) -> np.ndarray:
    """(B, 9, 3) radiance SH → (B, 64) luminance irradiance at fixed normals."""
    return np.einsum("mi,bi->bm", sh_basis(NORMALS) * A_HAT, sh @ LUMINANCE)


@pytest.fixture(scope="module")
def skylight():
    return BakeContext.from_scene(skylight_scene())


def test_guided_rounds_agree_with_the_skylight_closed_form_with_less_spread_than_uniform_rays(skylight):
    truth = skylight_truth()
    quality = Quality(rays_per_probe=4096, rounds=16, max_bounces=0)
    errors = {}
    for guiding in (False, True):
        runs = np.array([trace_probes(skylight, np.zeros((1, 3)), np.array([0]), replace(quality, seed=s,
                                                                                           guiding=guiding))[0][0, :, 0]
                         for s in range(24)])
        errors[guiding] = np.sqrt(((runs - truth) ** 2).sum(1).mean()) / truth[0]
        # unbiased: the mean over seeds is within a few of its standard errors of the closed form
        se = runs.std(0, ddof=1) / np.sqrt(len(runs))
        assert np.all(np.abs(runs.mean(0) - truth) <= 4 * se + 1e-6 * truth[0]), (guiding, runs.mean(0), truth)
    # 0.58 over 64 seeds (the uniform half of the density and the bins straddling the hole's edge bound it)
    assert errors[True] < 0.75 * errors[False], errors


def test_guided_rays_beside_the_probes_light_samples_stay_unbiased():
    """A lit box whose probes sample its lamp: the lamp's light found by guided camera rays keeps the
    uniform rays' MIS weight (a partition of one with the light samples'), so guided and uniform bakes
    agree within their spread over seeds."""
    from test_integrator import closed_box

    ctx = BakeContext.from_scene(closed_box(1.0, 0.5, 0.0, light=(0.3, 40.0)))
    assert ctx.emitters.direct.any()
    positions = np.array([[0.0, 0.0, 0.0], [0.5, 0.6, -0.4], [-0.6, -0.7, 0.5]])
    quality = Quality(rays_per_probe=2048, rounds=16)
    runs = {g: np.array([irradiance_lum(trace_probes(ctx, positions, np.arange(3), replace(quality, seed=s,
                                                                                         guiding=g))[0])
                         for s in range(12)]) for g in (False, True)}
    diff = runs[True].mean(0) - runs[False].mean(0)
    se = np.sqrt(runs[True].var(0, ddof=1) / 12 + runs[False].var(0, ddof=1) / 12)
    assert np.all(np.abs(diff) <= 4.5 * se + 1e-9 * np.abs(runs[False].mean(0))), np.abs(diff / se).max()


def test_guided_bits_do_not_depend_on_the_batch_or_the_adaptive_schedule(skylight):
    quality = Quality(rays_per_probe=2048, rounds=16, max_bounces=0, guiding=True)
    positions = np.array([[0.0, 0.0, 0.0], [0.3, -0.2, 0.1], [-0.5, 0.4, 0.2]])
    sh, err = trace_probes(skylight, positions, np.arange(3), quality)
    for k in range(3):
        one, one_err = trace_probes(skylight, positions[k : k + 1], np.array([k]), quality)
        np.testing.assert_array_equal(one[0], sh[k])
        np.testing.assert_array_equal(one_err[0], err[k])
    # with a target the pilot rounds are the same, so a probe that runs all its rounds has the same bits
    adaptive, _ = trace_probes(skylight, positions, np.arange(3), replace(quality, target_error=1e-6))
    np.testing.assert_array_equal(adaptive, sh)


def test_guided_rays_on_the_surface_cache_agree_with_uniform_rays_on_the_same_cache():
    """Guided camera rays weight each cached hit by their own density (the cache's sensitivities too):
    on one cache, the guided and the uniform estimates agree within their errors, for any split."""
    ctx = BakeContext.from_scene(skylight_scene(albedo=0.6))
    positions = np.array([[0.0, 0.0, 0.0], [0.4, -0.5, 0.3], [-0.5, 0.3, -0.4], [0.5, 0.5, 0.5]])
    quality = Quality(rays_per_probe=4096, rounds=16, estimator="cache", cache_points_per_probe=512,
                      cache_seed_points_per_probe=128, cache_cell=0.5)
    cache = build_cache(ctx, positions, np.ones(4, bool), quality)
    uniform, u_err = trace_probes(ctx, positions, np.arange(4), quality, cache)
    guided, g_err = trace_probes(ctx, positions, np.arange(4), replace(quality, guiding=True), cache)
    e_u, e_g = (irradiance_lum(x) for x in (uniform, guided))
    rel = np.sqrt(((e_g - e_u) ** 2).mean(1) / (e_u**2).mean(1))
    assert np.all(rel <= 4 * np.hypot(u_err, g_err)), (rel, u_err, g_err)
    assert np.all(g_err > 0) and not np.array_equal(uniform, guided)
    one, _ = trace_probes(ctx, positions[2:3], np.array([2]), replace(quality, guiding=True), cache)
    np.testing.assert_array_equal(one[0], guided[2])


def test_guiding_must_be_a_boolean():
    with pytest.raises(QualityError) as info:
        Quality.from_request(guiding="yes")
    assert info.value.field == "quality.guiding"
