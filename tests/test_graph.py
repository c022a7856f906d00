"""The job graph on the local pool: stages, events, stored batches, sizing, report, cancellation."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import graph_tasks
import numpy as np
import pytest

from worker.executors.local import LocalExecutor
from worker.graph import STAGES, BakeRequest, BatchSizing, RetryPolicy, run_bake
from worker.quality import Quality
from worker.store import BatchStore

pytestmark = pytest.mark.timeout(90)


@pytest.fixture(scope="module")
def pool():
    with LocalExecutor(workers=2) as executor:
        yield executor


def test_a_bake_runs_the_four_stages_in_order_and_ends_with_one_succeeded_event(pool, tmp_path):
    result, events = graph_tasks.bake(tmp_path, pool)
    assert result.status == "succeeded", result.error
    started = [e.stage for e in events if e.kind == "stage_started"]
    finished = [e.stage for e in events if e.kind == "stage_done"]
    assert started == finished == list(STAGES)
    assert events[-1].kind == "succeeded"
    assert [e.kind for e in events].count("succeeded") == 1
    assert all(e.total == 64 for e in events)
    assert all(isinstance(e.to_dict(), dict) and json.dumps(e.to_dict()) for e in events)


def test_progress_counts_probes_and_rises_to_the_total_within_each_stage(pool, tmp_path):
    _, events = graph_tasks.bake(tmp_path, pool)
    for stage in ("irradiance", "depth"):
        done = [e.done for e in events if e.stage == stage and e.kind == "progress"]
        assert done == sorted(done) and done[-1] == 64 and done[0] > 0


def test_every_batch_is_stored_before_its_progress_is_reported(pool, tmp_path):
    seen = []

    def check(event):
        if event.kind == "progress" and event.stage in ("irradiance", "depth"):
            store = BatchStore(tmp_path / "bake" / "batches", "unused")
            stored = sum(p.name.startswith(event.stage) for p in store.root.glob("*.npz"))
            seen.append((event.done, stored))

    graph_tasks.bake(tmp_path, pool, on_event=check)
    assert seen and all(stored >= 1 for _done, stored in seen)


def test_batch_size_and_worker_count_never_change_the_volume(pool, tmp_path):
    a, _ = graph_tasks.bake(tmp_path, pool, "adaptive")
    b, _ = graph_tasks.bake(tmp_path, pool, "ones", sizing=BatchSizing(fixed=1))
    with LocalExecutor(workers=1) as single:
        c, _ = graph_tasks.bake(tmp_path, single, "single", sizing=BatchSizing(fixed=13))
    data = {r.volume_path.read_bytes() for r in (a, b, c)}
    assert len(data) == 1
    assert a.volume_sha256 == b.volume_sha256 == c.volume_sha256


def test_batches_grow_from_measurement_towards_the_target_duration(pool, tmp_path):
    # 10 ms per probe and a 0.2 s target: batches grow from 2 probes to about 20
    sizing = BatchSizing(target_seconds=0.2, first_batch=2, max_growth=4)
    result, _ = graph_tasks.bake(tmp_path, pool, layout=graph_tasks.grid_layout(5), sizing=sizing, seconds_per_probe=0.01)
    assert result.status == "succeeded", result.error
    sizes = sorted((int(p.name.split("-")[1]), int(p.name.split("-")[2]))
                   for p in (tmp_path / "bake" / "batches").glob("irradiance-*.npz"))
    lengths = [b - a for a, b in sizes]
    assert lengths[0] == 2
    assert max(lengths) >= 12 and max(lengths) <= 40


def test_the_workdir_holds_the_volume_textures_manifest_and_report(pool, tmp_path):
    result, _ = graph_tasks.bake(tmp_path, pool)
    work = tmp_path / "bake"
    assert result.volume_path == work / "volume.lpv" and result.volume_path.is_file()
    manifest = json.loads((work / "textures" / "manifest.json").read_text())
    assert manifest
    for name, entry in manifest.items():
        data = (work / "textures" / f"{name}.bin").read_bytes()
        assert len(data) == entry["byte_length"]


def test_the_report_counts_probes_rays_stage_times_and_workers(pool, tmp_path):
    result, _ = graph_tasks.bake(tmp_path, pool, quality=Quality(depth_resolution=4))
    report = json.loads((tmp_path / "bake" / "report.json").read_text())
    assert report == result.report
    assert report["probes"]["total"] == 64 and report["probes"]["valid"] == 64
    # the toy tasks cast 10 rays per probe in prepare, 100 in irradiance, R² in depth
    assert report["rays_traced"] == 64 * (10 + 100 + 16)
    assert set(report["stage_seconds"]) == set(STAGES)
    assert all(s >= 0 for s in report["stage_seconds"].values())
    assert report["workers"] == 2
    err = report["error"]
    assert 0.001 <= err["min"] <= err["p50"] <= err["p95"] <= err["max"] <= 0.1


def test_cancel_drops_pending_batches_stops_running_ones_and_cleans_the_store(pool, tmp_path):
    result, events, busy_at_cancel, after_cancel = graph_tasks.bake_cancelled_mid_batch(tmp_path, pool)
    assert result.status == "cancelled"
    assert events[-1].kind == "cancelled" and events[-1].stage == "irradiance"
    assert not any(e.kind == "succeeded" for e in events)
    assert not (tmp_path / "bake" / "batches").exists()
    assert not (tmp_path / "bake" / "volume.lpv").exists()
    # the toy tasks check stop_requested() between probes: their workers stop without being killed
    assert busy_at_cancel and set(busy_at_cancel) <= set(pool.worker_pids())
    # from the cancel, not the start, so a slow start under load does not count: the running batches are
    # cut (0.5 s grace and the stop checks) where an uncut one would take 15 s more
    assert after_cancel < 7.5
    again, _ = graph_tasks.bake(tmp_path, pool, "after-cancel")
    assert again.status == "succeeded"


def test_retry_policy_refuses_a_bound_below_one():
    with pytest.raises(ValueError, match="max_attempts"):
        RetryPolicy(max_attempts=0)


def test_batch_sizing_refuses_a_non_positive_target():
    with pytest.raises(ValueError, match="target_seconds"):
        BatchSizing(target_seconds=0)


@pytest.fixture(scope="module")
def cornell(tmp_path_factory):
    """The bundled Cornell box as scene bytes on disk, a 27-probe grid inside it, preview quality."""
    from lightprobes.layout import grid
    from worker.loaders import load_scene_file

    root = Path(__file__).resolve().parents[1]
    scene = load_scene_file(root / "examples" / "cornell-box" / "CornellBox-Original.obj")
    path = tmp_path_factory.mktemp("cornell") / "cornell.scene"
    path.write_bytes(scene.to_bytes())
    lo, hi = scene.bounds
    layout = grid(lo + 0.1 * (hi - lo), hi - 0.1 * (hi - lo), resolution=(2, 2, 2))
    quality = Quality.from_request("preview")
    return scene, BakeRequest(path, layout, quality, metadata={"created": "2026-01-01T00:00:00Z"})


def test_a_real_bake_through_the_graph_matches_the_in_process_bake_byte_for_byte(pool, cornell, tmp_path):
    from lightprobes.volume import write_volume
    from worker.api import bake as serial_bake

    scene, request = cornell
    result = run_bake(request, tmp_path / "graph", pool, lambda e: None, threading.Event())
    assert result.status == "succeeded", result.error
    with LocalExecutor(workers=1) as single:
        one = run_bake(request, tmp_path / "one", single, lambda e: None, threading.Event(),
                       sizing=BatchSizing(fixed=5))
    serial = serial_bake(scene, request.layout, request.quality, created=request.metadata["created"])
    write_volume(tmp_path / "serial.lpv", serial)
    assert result.volume_path.read_bytes() == one.volume_path.read_bytes()
    assert result.volume_path.read_bytes() == (tmp_path / "serial.lpv").read_bytes()
    assert result.report["rays_traced"] > 0 and result.report["probes"]["total"] == 27


def test_the_python_bake_with_workers_or_an_executor_runs_the_graph_and_equals_the_serial_bake(pool, cornell,
                                                                                              tmp_path):
    from lightprobes.volume import write_volume
    from worker.api import bake as python_bake

    scene, request = cornell
    created = request.metadata["created"]
    stages = []
    volumes = {
        "serial": python_bake(scene, request.layout, request.quality, created=created),
        "two workers": python_bake(scene, request.layout, request.quality, workers=2, created=created,
                                   on_progress=lambda stage, done, total: stages.append(stage)),
        "executor": python_bake(scene, request.layout, request.quality, executor=pool, created=created),
    }
    data = {name: (write_volume(tmp_path / f"{name}.lpv", v), (tmp_path / f"{name}.lpv").read_bytes())[1]
            for name, v in volumes.items()}
    assert data["two workers"] == data["serial"] == data["executor"]
    assert list(dict.fromkeys(stages)) == list(STAGES)


def test_cancelling_one_of_two_bakes_sharing_a_pool_leaves_the_other_to_succeed(pool, tmp_path):
    reference, _ = graph_tasks.bake(tmp_path, pool, "reference", sizing=BatchSizing(fixed=4))
    cancel = threading.Event()
    doomed_stored = threading.Event()
    results = {}

    def run(name, **kwargs):
        results[name] = graph_tasks.bake(tmp_path, pool, name, sizing=BatchSizing(fixed=4), **kwargs)

    def on_doomed(event):
        if event.kind == "progress" and event.stage == "irradiance":
            doomed_stored.set()

    def on_survivor(event):
        # both bakes have batches in the pool now: cancel the one while the other is mid-stage
        if event.kind == "progress" and event.stage == "irradiance":
            cancel.set()

    # uncut, the doomed bake takes 64 probes × 2 stages × 0.1 s / 2 workers ≈ 6 s
    doomed = threading.Thread(target=run, args=("doomed",),
                              kwargs={"cancel": cancel, "on_event": on_doomed, "seconds_per_probe": 0.1})
    doomed.start()
    assert doomed_stored.wait(30)
    survivor = threading.Thread(target=run, args=("survivor",),
                                kwargs={"on_event": on_survivor, "seconds_per_probe": 0.01})
    survivor.start()
    doomed.join(60)
    survivor.join(60)
    assert cancel.is_set()
    assert results["doomed"][0].status == "cancelled"
    result, events = results["survivor"]
    assert result.status == "succeeded", result.error
    assert graph_tasks.volume_content(result.volume_path) == graph_tasks.volume_content(reference.volume_path)


def test_cancelling_a_real_bake_stops_its_workers_without_killing_them(cornell, tmp_path):
    import dataclasses

    from lightprobes.layout import grid

    scene, request = cornell
    lo, hi = scene.bounds
    request = dataclasses.replace(request, layout=grid(lo + 0.1 * (hi - lo), hi - 0.1 * (hi - lo), resolution=7),
                                  quality=Quality.from_request("production"))
    cancel = threading.Event()
    busy = []

    def cancel_mid_batch():
        busy.extend(executor.busy_pids())
        cancel.set()

    def on_event(event):
        if event.kind == "stage_done" and event.stage == "prepare":
            threading.Timer(1.0, cancel_mid_batch).start()

    # each worker starts a batch of 250 probes (about 2 s of tracing); a second in, the bake is
    # cancelled with 0.3 s of grace: only the stop checks between pieces of the batch can meet that
    with LocalExecutor(workers=2) as executor:
        warm = dataclasses.replace(request, layout=cornell[1].layout)  # start both workers, compile kernels
        assert run_bake(warm, tmp_path / "warm", executor, lambda e: None, threading.Event(),
                        sizing=BatchSizing(fixed=1)).status == "succeeded"
        result = run_bake(request, tmp_path / "bake", executor, on_event, cancel, sizing=BatchSizing(fixed=250),
                          cancel_grace_s=0.3)
        assert result.status == "cancelled"
        assert len(busy) == 2 and set(busy) <= set(executor.worker_pids())
    assert not (tmp_path / "bake" / "batches").exists()


def test_invalid_probes_cost_no_ray_and_progress_counts_the_traced_ones(pool, tmp_path):
    """Probes left invalid by classification are stored as zeros: the irradiance and depth stages trace
    only the valid ones, so the report's rays are classification's plus what the valid probes alone cast."""
    from probe_scenes import room_scene

    from lightprobes.layout import layout_from_spec
    from lightprobes.volume import FLAG_VALID, read_volume
    from worker.integrator import BakeContext
    from worker.tasks import depth_batch, irradiance_batch, prepare_probes

    scene = room_scene(sky_radiance=None, emission_top=[2.0, 2.0, 2.0])
    # a 3-unit grid with a slot deep in the block (5, 2, 5): too far inside to move, left invalid
    layout = layout_from_spec({"grid": {"min": [2] * 3, "max": [8] * 3, "resolution": 2}})
    path = tmp_path / "room.scene"
    path.write_bytes(scene.to_bytes())
    quality = Quality(rays_per_probe=256, rounds=8, max_bounces=4, depth_resolution=4)
    events = []
    result = run_bake(BakeRequest(path, layout, quality), tmp_path / "bake", pool, events.append, threading.Event())
    assert result.status == "succeeded", result.error

    ctx = BakeContext.from_scene(scene)
    setup = prepare_probes(ctx, layout, quality)
    valid = np.flatnonzero((setup.flags & FLAG_VALID) != 0)
    assert 0 < len(valid) < layout.probe_count
    own = irradiance_batch(ctx, setup.positions[valid], valid, quality).rays_traced + depth_batch(
        ctx, setup.positions[valid], valid, setup.depth_max[valid], quality).rays_traced
    assert result.report["rays_traced"] == setup.rays_traced + own
    volume = read_volume(result.volume_path)
    invalid = (volume.probe_flags & FLAG_VALID) == 0
    assert np.all(volume.probe_sh[invalid] == 0) and np.all(volume.probe_sh[~invalid][:, 0] > 0)
    for stage in ("irradiance", "depth"):
        totals = {e.total for e in events if e.stage == stage}
        done = [e.done for e in events if e.stage == stage and e.kind == "progress"]
        assert totals == {len(valid)} and done[-1] == len(valid)
