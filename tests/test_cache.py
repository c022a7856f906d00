"""The surface-cache estimator (`quality.estimator = "cache"`, worker.cache): validation, analytic
scenes, its error estimate counting the cache's own noise, determinism in and out of the job graph."""

from __future__ import annotations

import threading
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from probe_scenes import room_scene
from test_integrator import closed_box, plane

from lightprobes.layout import grid
from lightprobes.sh import Y00, irradiance
from worker.cache import build_cache, cache_grid
from worker.integrator import ERROR_NORMALS, BakeContext, trace_probes
from worker.quality import Quality, QualityError
from worker.sampling import spherical_fibonacci
from worker.scene import DirectionalLight

CACHE = Quality(rays_per_probe=512, rounds=8, estimator="cache", cache_points_per_probe=64)


@pytest.mark.parametrize(
    "fields, field",
    [
        ({"estimator": "photons"}, "quality.estimator"),
        ({"estimator": 1}, "quality.estimator"),
        ({"cache_cell": 0}, "quality.cache_cell"),
        ({"cache_cell": float("nan")}, "quality.cache_cell"),
        ({"cache_cell": "0.3"}, "quality.cache_cell"),
        ({"cache_points_per_probe": 0}, "quality.cache_points_per_probe"),
        ({"cache_seed_points_per_probe": -1}, "quality.cache_seed_points_per_probe"),
        ({"cache_seed_points_per_probe": 1.5}, "quality.cache_seed_points_per_probe"),
    ],
)
def test_estimator_fields_are_validated_with_the_field_named(fields, field):
    with pytest.raises(QualityError) as info:
        Quality.from_request(**fields)
    assert info.value.field == field


def test_the_path_tracer_stays_the_default_and_the_cache_estimator_needs_a_cache():
    assert Quality().estimator == "path"
    ctx = BakeContext.from_scene(closed_box(1.0, 0.5, 1.0))
    with pytest.raises(ValueError, match="cache"):
        trace_probes(ctx, np.zeros((1, 3)), np.arange(1), CACHE)


def _bake(ctx, positions, quality, batch_probes=64):
    valid = np.ones(len(positions), bool)
    cache = build_cache(ctx, positions, valid, quality, batch_probes)
    return trace_probes(ctx, positions, np.arange(len(positions)), quality, cache), cache


def test_white_furnace_gives_le_over_one_minus_albedo_and_counts_the_cache_noise():
    a, le = 0.5, 1.0
    ctx = BakeContext.from_scene(closed_box(1.0, a, le))
    positions = np.random.default_rng(4).uniform(-0.7, 0.7, (24, 3))
    quality = replace(CACHE, max_bounces=200, cache_points_per_probe=48, cache_cell=1.5)
    (sh, error), cache = _bake(ctx, positions, quality)
    assert cache.summary()["cells_used"] > 0.5 * cache.summary()["cells"]
    # the error estimate is of irradiance over normals (worker.integrator.ERROR_NORMALS): compare it with that
    e = irradiance(sh, spherical_fibonacci(ERROR_NORMALS))[:, :, 0]
    truth = np.pi * le / (1 - a)
    true_error = np.sqrt(((e - truth) ** 2).mean(1)) / truth
    # most hits end on cached cells, whose noise the rounds share: without it the estimate would be far too low
    ratio = float(np.mean((true_error / error) ** 2))
    assert 0.4 < ratio < 2.0, (true_error, error)


def test_the_seed_pass_ends_the_cache_paths_and_its_noise_is_counted():
    # white furnace again: the cache's own paths end on the seed at their second vertex (about 3 rays a
    # point, not a whole walk), the value stays Le/(1 − a), and the seed's noise, shared by every cache
    # cell its points ended on, is in the estimate: without it the estimate would be too low
    from worker import cache as cache_module

    a, le = 0.5, 1.0
    ctx = BakeContext.from_scene(closed_box(1.0, a, le))
    positions = np.random.default_rng(4).uniform(-0.7, 0.7, (24, 3))
    one = replace(CACHE, max_bounces=200, cache_points_per_probe=48, cache_cell=1.5, cache_seed_points_per_probe=0)
    two = replace(one, cache_seed_points_per_probe=48)
    truth = np.pi * le / (1 - a)
    caches = {}
    for name, quality in (("one", one), ("two", two)):
        (sh, error), caches[name] = _bake(ctx, positions, quality)
        e = irradiance(sh, spherical_fibonacci(ERROR_NORMALS))[:, :, 0]
        true_error = np.sqrt(((e - truth) ** 2).mean(1)) / truth
        assert 0.4 < float(np.mean((true_error / error) ** 2)) < 2.0, (name, true_error, error)
    assert caches["two"].summary()["seed"]["points"] == 48 * len(positions)
    assert caches["two"].rays_traced < 0.6 * caches["one"].rays_traced
    idx = np.arange(len(positions))
    _, with_seed = trace_probes(ctx, positions, idx, two, caches["two"])
    original = cache_module._seed_error_sq
    try:
        cache_module._seed_error_sq = lambda *args: np.zeros(len(positions))
        _, without = trace_probes(ctx, positions, idx, two, caches["two"])
    finally:
        cache_module._seed_error_sq = original
    assert np.all(with_seed > without)


def test_a_sunlit_plane_seen_from_above_takes_the_sun_at_each_hit_never_from_the_cache():
    # black sky, one sun baked "indirect": the plane's radiance is ρ E cosθ / π everywhere, the lower
    # hemisphere's c_0 = 2 Y00 ρ E cosθ; the cache holds zeros, and each hit's shadow ray is the path
    # tracer's own (whose continuation finds nothing more here): the same bits
    a, e = 0.6, np.array([3.0, 2.0, 1.0])
    direction = np.array([0.3, -1.0, 0.2])
    scene = plane(1e4, a)
    scene.lights = [DirectionalLight(direction=direction, irradiance=e, bake="indirect")]
    ctx = BakeContext.from_scene(scene)
    positions = np.array([[0.0, 1.0, 0.0], [2.0, 0.5, -1.0], [-3.0, 2.0, 1.0], [1.0, 1.5, 2.0]])
    quality = replace(CACHE, rays_per_probe=4096)
    (sh, _), cache = _bake(ctx, positions, quality)
    assert cache.summary()["cells_used"] > 0 and np.abs(cache.mean).max() == 0.0
    path, _ = trace_probes(ctx, positions, np.arange(4), replace(quality, estimator="path"))
    assert np.array_equal(sh, path)
    cos = -direction[1] / np.linalg.norm(direction)
    # tolerance: the Fibonacci set's count of rays below the horizon
    np.testing.assert_allclose(sh[:, 0], np.broadcast_to(2 * Y00 * a * e * cos, (4, 3)), rtol=1e-2)


def test_cache_and_estimates_have_the_same_bits_for_any_split():
    ctx = BakeContext.from_scene(room_scene(emission_top=[4.0, 4.0, 4.0]))
    positions = np.random.default_rng(1).uniform(1.0, 9.0, (12, 3))
    positions = positions[(np.abs(positions - 5) > 1.8).any(axis=1)]  # out of the block
    valid = np.ones(len(positions), bool)
    whole = build_cache(ctx, positions, valid, CACHE, batch_probes=64)
    split = build_cache(ctx, positions, valid, CACHE, batch_probes=3)
    for name in ("keys", "mean", "cov", "count", "seed_draws"):
        assert np.array_equal(getattr(whole, name), getattr(split, name)), name
    idx = np.arange(len(positions))
    sh, err = trace_probes(ctx, positions, idx, CACHE, whole)
    parts = [trace_probes(ctx, positions[i : i + 2], idx[i : i + 2], CACHE, whole) for i in range(0, len(idx), 2)]
    assert np.array_equal(sh, np.concatenate([p[0] for p in parts]))
    assert np.array_equal(err, np.concatenate([p[1] for p in parts]))


def test_cells_follow_the_probe_spacing():
    positions = np.array(grid([0, 0, 0], [4, 2, 4], resolution=(4, 2, 4)).positions)
    assert cache_grid(positions, 0.25).cell == pytest.approx(0.25)
    with pytest.raises(ValueError, match="valid_positions"):
        cache_grid(np.zeros((0, 3)), 0.25)


def test_a_cache_bake_lists_its_stage_in_the_service_status(tmp_path):
    from service.store import Store

    store = Store(tmp_path / "store.sqlite3")
    bake, _ = store.create_bake("b1", "t", "s", "l", Quality(estimator="cache").to_dict(), None, "h", 10)
    path, _ = store.create_bake("b2", "t", "s", "l", Quality().to_dict(), None, "h2", 10)
    one = Quality(estimator="cache", cache_seed_points_per_probe=0).to_dict()
    one_pass, _ = store.create_bake("b3", "t", "s", "l", one, None, "h3", 10)
    assert [s["name"] for s in bake.stages] == ["prepare", "cache_seed", "cache", "irradiance", "depth", "assemble"]
    assert [s["name"] for s in one_pass.stages] == ["prepare", "cache", "irradiance", "depth", "assemble"]
    assert [s["name"] for s in path.stages] == ["prepare", "irradiance", "depth", "assemble"]


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_a_cache_bake_is_bit_identical_for_one_or_two_workers_and_any_batch_size(tmp_path):
    from worker.executors.local import LocalExecutor
    from worker.graph import BakeRequest, BatchSizing, run_bake

    scene_path = Path(tmp_path / "scene.bin")
    scene_path.write_bytes(room_scene(sky_radiance=[0.2, 0.3, 0.4], emission_top=[4.0, 4.0, 4.0]).to_bytes())
    layout = grid([1, 1, 1], [9, 9, 9], resolution=(3, 3, 3))
    # guided and stopping at a target (0.015 stops some of these probes), as `interior` does: the pilot's bins,
    # the guided rounds and where a probe stops are its own, whatever its batch
    request = BakeRequest(scene_path, layout, replace(CACHE, seed=3, guiding=True, rays_per_probe=1024, rounds=16,
                                                      target_error=0.015),
                          {"created": "2026-01-01T00:00:00Z"})
    results = {}
    for workers, sizing in ((1, BatchSizing(fixed=64)), (2, BatchSizing(fixed=3))):
        events = []
        with LocalExecutor(workers=workers) as pool:
            result = run_bake(request, tmp_path / f"bake-{workers}-{sizing.fixed}", pool, events.append,
                              threading.Event(), sizing=sizing)
        assert result.status == "succeeded", result.error
        started = [e.stage for e in events if e.kind == "stage_started"]
        assert started == ["prepare", "cache_seed", "cache", "irradiance", "depth", "assemble"]
        assert result.report["cache"]["points"] > 0 and result.report["cache"]["seed"]["points"] > 0
        assert result.report["stage_seconds"]["cache"] > 0 and result.report["stage_seconds"]["cache_seed"] > 0
        results[(workers, sizing.fixed)] = result.volume_path.read_bytes()
    assert len(set(results.values())) == 1


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_the_command_line_bakes_the_cornell_box_with_the_cache_estimator_through_the_service(tmp_path):
    import json
    import os
    import subprocess
    import sys

    from lightprobes.volume import read_volume

    root = Path(__file__).resolve().parent.parent
    example = root / "examples" / "cornell-box" / "CornellBox-Original.obj"
    run = subprocess.run(
        [sys.executable, "-m", "client.cli", "bake", str(example), "--spacing", "0.5", "--preset", "draft",
         "--rays", "256", "--estimator", "cache", "--workers", "2", "-o", "cornell.lpv"],
        cwd=tmp_path, capture_output=True, text=True, timeout=280, env={**os.environ, "PYTHONPATH": str(root)})
    assert run.returncode == 0, run.stderr
    assert "cache" in run.stderr, "the cache stage's progress is shown"
    volume = read_volume(tmp_path / "cornell.lpv")
    assert json.loads(volume.metadata["bake_params"])["estimator"] == "cache"
    valid = (np.asarray(volume.probe_flags) & 1) != 0
    error = np.asarray(volume.probe_error)[valid]
    # probes outside the box see no light at all (error 0); those inside carry the cache's noise too
    assert np.isfinite(volume.probe_sh).all() and (error >= 0).all() and (error > 0).mean() > 0.5


@pytest.mark.parametrize("distinct", [0, 1, 7, 5000, 200_000])
def test_grouping_gives_np_uniques_answer(distinct):
    # 200k distinct among 200k keys outgrows the first table several times
    from worker.cache import _group

    rng = np.random.default_rng(distinct)
    n = 0 if distinct == 0 else 200_000
    keys = (rng.integers(0, max(distinct, 1), n) * 0x9E3779B1 + (1 << 45)).astype(np.int64)
    uniq, inv = _group(keys)
    want_uniq, want_inv = np.unique(keys, return_inverse=True)
    assert np.array_equal(uniq, want_uniq) and np.array_equal(inv, want_inv.reshape(-1))
    assert np.array_equal(uniq[inv], keys)


def test_cell_moments_and_lookup_match_a_plain_reduction_and_survive_pickling():
    import pickle

    from worker.cache import MIN_CELL_POINTS, CacheGrid, reduce_cache

    rng = np.random.default_rng(3)
    grid_ = CacheGrid((0.0, 0.0, 0.0), 0.25)
    points = rng.uniform(0, 2, (20_000, 3))
    normals = rng.normal(size=(20_000, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    keys = grid_.keys(points, normals)
    values = rng.exponential(size=(20_000, 3))
    parts = [{"keys": keys[a : a + 3000], "radiance": values[a : a + 3000], "rays_traced": 1}
             for a in range(0, 20_000, 3000)]
    cache = reduce_cache(grid_, parts)
    for j in rng.choice(len(cache.keys), 50, replace=False):
        sel = keys == cache.keys[j]
        v = values[sel]
        assert cache.count[j] == sel.sum()
        np.testing.assert_allclose(cache.mean[j], v.mean(0), rtol=1e-12)
        if len(v) > 1:
            np.testing.assert_allclose(cache.cov[j], np.cov(v.T) / len(v), rtol=1e-9, atol=1e-15)
    usable = {int(k): j for j, k in enumerate(cache.keys) if cache.count[j] >= MIN_CELL_POINTS}
    queries = np.concatenate([points[:500], rng.uniform(-1, 3, (500, 3))])
    qn = np.concatenate([normals[:500], normals[500:1000]])
    want = np.array([usable.get(int(k), -1) for k in grid_.keys(queries, qn)])
    assert (want >= 0).any() and (want < 0).any()
    assert np.array_equal(cache.find(queries, qn), want)
    again = pickle.loads(pickle.dumps(cache))  # the lookup table is not carried, and is rebuilt
    assert not any(k.startswith("_") for k in again.__dict__) and np.array_equal(again.find(queries, qn), want)


def test_error_propagation_matches_its_written_out_sums():
    import types

    from worker.cache import _propagated, _seed_error_sq
    from worker.lighting import LUMINANCE

    rng = np.random.default_rng(5)
    k, b, cells = 400, 6, 50
    probe, cell = np.sort(rng.integers(0, b, k)), rng.integers(0, cells, k)
    g = rng.normal(size=(k, 9, 3))
    s = rng.normal(size=(9, 9))
    s = s @ s.T
    a = rng.normal(size=(cells, 3, 3))
    cov = a @ a.transpose(0, 2, 1)
    lum = np.asarray(LUMINANCE)
    want = np.zeros(b)
    for i in range(k):  # Σ_ab LUM_a LUM_b Cov_ab (gᵀ S g)_ab
        want[probe[i]] += np.sum(np.outer(lum, lum) * cov[cell[i]] * (g[i].T @ s @ g[i]))
    np.testing.assert_allclose(_propagated(types.SimpleNamespace(cov=cov), probe, cell, g, s, b), want, rtol=1e-12)
    draws = rng.normal(size=(cells, 16, 3)).astype(np.float32)
    shift = np.zeros((b, 9, 16))
    for i in range(k):
        shift[probe[i]] += np.einsum("ic,dc->id", g[i] * lum, draws[cell[i]].astype(np.float64))
    want = np.einsum("pid,ij,pjd->p", shift, s, shift) / 16
    got = _seed_error_sq(types.SimpleNamespace(seed_draws=draws), probe, cell, g, s, b)
    np.testing.assert_allclose(got, want, rtol=1e-10)


def test_sensitivities_are_summed_per_probe_and_cell_as_written_out_and_across_traces():
    from lightprobes.sh import sh_basis
    from worker.cache import cache_sensitivity, group_sensitivities

    rng = np.random.default_rng(8)
    rays, probes, cells = 3000, 7, 40
    dirs = rng.normal(size=(rays, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    ray_probe = np.sort(rng.integers(0, probes, rays))  # camera rays come probe by probe
    hit = np.sort(rng.choice(rays, 2000, replace=False))
    cell, weight = rng.integers(0, cells, len(hit)), rng.exponential(size=(len(hit), 3))
    n_pdf = rng.uniform(0.5, 2.0, rays)  # guided rays: one density a ray
    want = {}
    for r, c, w in zip(hit, cell, weight, strict=True):
        key = (int(ray_probe[r]), int(c))
        want[key] = want.get(key, 0.0) + sh_basis(dirs[r])[:, None] * w[None, :] / n_pdf[r]
    part = cache_sensitivity(dirs, ray_probe, [(hit, cell, weight.copy())], n_pdf)
    probe, got_cell, g = group_sensitivities([part], probes, cells)
    assert len(probe) == len(want) and np.all(np.diff(probe) >= 0)  # distinct pairs, grouped by probe
    for p, c, gk in zip(probe, got_cell, g, strict=True):
        np.testing.assert_allclose(gk, want[(int(p), int(c))], rtol=1e-12)
    # two traces of the same probes (pilot and guided rounds) add into the same pairs
    twice = cache_sensitivity(dirs, ray_probe, [(hit, cell, 2 * weight)], n_pdf)
    merged_probe, merged_cell, merged = group_sensitivities([part, twice], probes, cells)
    assert np.array_equal(merged_probe, probe) and np.array_equal(merged_cell, got_cell)
    np.testing.assert_allclose(merged, 3 * g, rtol=1e-12)
    # one n p_dir for every ray (unguided rounds) is the same as that value a ray
    flat = cache_sensitivity(dirs, ray_probe, [(hit, cell, weight.copy())], np.full(1, 1.5))
    each = cache_sensitivity(dirs, ray_probe, [(hit, cell, weight.copy())], np.full(rays, 1.5))
    np.testing.assert_array_equal(group_sensitivities([flat], probes, cells)[2],
                                  group_sensitivities([each], probes, cells)[2])
