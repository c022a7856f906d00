"""The same graph on a local Ray (started by the test): equal bytes, killed actors, failures, cancel."""

from __future__ import annotations

import hashlib
import os
import threading
import time
from pathlib import Path

import graph_tasks
import pytest

from worker.executors import ContextSpec, TaskFailed
from worker.executors.local import LocalExecutor
from worker.graph import BatchSizing

pytestmark = [pytest.mark.ray, pytest.mark.timeout(180)]
ray = pytest.importorskip("ray")


@pytest.fixture(scope="module")
def local_reference(tmp_path_factory):
    with LocalExecutor(workers=2) as pool:
        result, _ = graph_tasks.bake(tmp_path_factory.mktemp("local"), pool, sizing=BatchSizing(fixed=5))
    return result


def test_a_bake_on_a_two_node_cluster_reached_by_address_equals_the_local_pool(local_reference, tmp_path):
    # first in this module: it needs Ray not yet initialised in this process
    from ray.cluster_utils import Cluster

    from worker.executors.ray_executor import RayExecutor

    assert not ray.is_initialized()
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    try:
        cluster.add_node(num_cpus=1)
        tests_dir = str(Path(__file__).parent)
        with RayExecutor(address=cluster.address, runtime_env={"env_vars": {"PYTHONPATH": tests_dir}}) as executor:
            assert executor.workers == 2  # one actor per CPU of the cluster, across both nodes
            result, _ = graph_tasks.bake(tmp_path, executor)
        assert result.status == "succeeded", result.error
        assert result.volume_path.read_bytes() == local_reference.volume_path.read_bytes()
    finally:
        ray.shutdown()
        cluster.shutdown()


@pytest.fixture(scope="module")
def ray_executor():
    from worker.executors.ray_executor import RayExecutor

    tests_dir = str(Path(__file__).parent)
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": tests_dir}})
    try:
        with RayExecutor(workers=2) as executor:
            yield executor
    finally:
        ray.shutdown()


def test_a_bake_on_ray_gives_the_same_bytes_as_on_the_local_pool(ray_executor, local_reference, tmp_path):
    result, events = graph_tasks.bake(tmp_path, ray_executor)  # adaptive sizing, another split
    assert result.status == "succeeded", result.error
    assert events[-1].kind == "succeeded"
    assert result.volume_path.read_bytes() == local_reference.volume_path.read_bytes()
    assert result.report["workers"] == 2


def test_actors_keep_their_context_and_the_payload_is_put_once(ray_executor, tmp_path):
    path = graph_tasks.write_scene(tmp_path / "scene.json", tag="actors")
    spec = ContextSpec(hashlib.sha256(path.read_bytes()).hexdigest(), path, graph_tasks.build_context)
    values = [f.result().value for f in [ray_executor.submit(spec, graph_tasks.sleep_then_echo, 0.05, i)
                                         for i in range(8)]]
    assert [v["value"] for v in values] == list(range(8))
    assert {v["pid"] for v in values} <= set(ray_executor.worker_pids())
    assert all(v["pid"] != os.getpid() for v in values)
    assert all(v["context_pid"] == v["pid"] for v in values)
    assert len({(v["pid"], v["builds"]) for v in values}) == len({v["pid"] for v in values})  # one build each
    assert sum(key == spec.key for key in ray_executor._payloads) == 1


def test_a_shared_argument_is_put_once_and_each_actor_unpickles_it_once(ray_executor, tmp_path):
    import numpy as np

    from worker.executors import Shared

    path = graph_tasks.write_scene(tmp_path / "scene.json", tag="shared")
    spec = ContextSpec(hashlib.sha256(path.read_bytes()).hexdigest(), path, graph_tasks.build_context)
    obj = {"values": np.arange(50_000, dtype=np.float64), "label": "seed"}
    ref = Shared.write(obj, tmp_path)
    values = [f.result().value for f in [ray_executor.submit(spec, graph_tasks.shared_identity, 0.05, ref)
                                         for _ in range(8)]]
    assert all(v["sum"] == float(obj["values"].sum()) and v["label"] == "seed" for v in values)
    assert len({(v["pid"], v["object"]) for v in values}) == len({v["pid"] for v in values})
    assert list(ray_executor._shared).count(ref.key) == 1


def test_a_killed_actor_has_its_batch_retried_and_the_volume_is_bit_identical(ray_executor, local_reference,
                                                                             tmp_path):
    marker = tmp_path / "killed-once"
    before = set(ray_executor.worker_pids())
    result, events = graph_tasks.bake(tmp_path, ray_executor, sizing=BatchSizing(fixed=4),
                                      kill_once_at_probe=30, marker=str(marker))
    assert marker.exists()
    assert result.status == "succeeded", result.error
    assert result.report["retries"] == 1
    assert any("batch 28-32 retried" in e.message for e in events)
    assert set(ray_executor.worker_pids()) != before  # the dead actor was replaced
    assert graph_tasks.volume_content(result.volume_path) == graph_tasks.volume_content(
        local_reference.volume_path)


def test_a_raising_batch_on_ray_fails_the_bake_with_stage_batch_and_message(ray_executor, tmp_path):
    result, events = graph_tasks.bake(tmp_path, ray_executor, sizing=BatchSizing(fixed=4), raise_at_probe=6)
    assert result.status == "failed"
    assert result.error["stage"] == "irradiance" and result.error["batch"] == [4, 8]
    assert "RuntimeError: probe 6 diverged" in result.error["message"]
    assert events[-1].kind == "failed"


def test_a_task_error_on_ray_keeps_its_type_and_message(ray_executor, tmp_path):
    path = graph_tasks.write_scene(tmp_path / "scene.json", tag="errors")
    spec = ContextSpec(hashlib.sha256(path.read_bytes()).hexdigest(), path, graph_tasks.build_context)
    with pytest.raises(TaskFailed) as info:
        ray_executor.submit(spec, graph_tasks.fail, "lost probe").result()
    assert info.value.error_type == "KeyError" and "lost probe" in info.value.message


def test_cancel_on_ray_kills_running_actors_and_cleans_the_store(ray_executor, tmp_path):
    result, events, busy_at_cancel, after_cancel = graph_tasks.bake_cancelled_mid_batch(tmp_path, ray_executor)
    assert result.status == "cancelled" and events[-1].kind == "cancelled"
    assert after_cancel < 7.5, "the running batches were not cut (an uncut one takes 15 s more)"
    assert not (tmp_path / "bake" / "batches").exists()
    # the toy tasks check stop_requested() between probes: their actors stop without being killed
    assert busy_at_cancel and set(busy_at_cancel) <= set(ray_executor.worker_pids())


@pytest.mark.parametrize("overrides", [{}, {"estimator": "cache", "cache_points_per_probe": 64,
                                           "cache_seed_points_per_probe": 32, "guiding": True}],
                         ids=["path", "seeded-cache-guided"])
def test_a_real_cornell_bake_on_ray_equals_the_local_pool_byte_for_byte(ray_executor, tmp_path, overrides):
    # the seeded cache's stages pass the seed to every cache batch and the cache to every irradiance batch
    from lightprobes.layout import grid
    from worker.graph import BakeRequest, run_bake
    from worker.loaders import load_scene_file
    from worker.quality import Quality

    root = Path(__file__).resolve().parents[1]
    scene = load_scene_file(root / "examples" / "cornell-box" / "CornellBox-Original.obj")
    path = tmp_path / "cornell.scene"
    path.write_bytes(scene.to_bytes())
    lo, hi = scene.bounds
    layout = grid(lo + 0.1 * (hi - lo), hi - 0.1 * (hi - lo), resolution=(2, 2, 2))
    quality = Quality.from_request("preview", **overrides)
    request = BakeRequest(path, layout, quality, metadata={"created": "2026-01-01T00:00:00Z"})
    on_ray = run_bake(request, tmp_path / "ray", ray_executor, lambda e: None, threading.Event())
    with LocalExecutor(workers=2) as pool:
        on_pool = run_bake(request, tmp_path / "local", pool, lambda e: None, threading.Event(),
                           sizing=BatchSizing(fixed=3))
    assert on_ray.status == on_pool.status == "succeeded", (on_ray.error, on_pool.error)
    assert on_ray.volume_path.read_bytes() == on_pool.volume_path.read_bytes()


def test_abort_on_ray_stops_cooperative_tasks_and_kills_actors_that_do_not_stop(ray_executor, tmp_path):
    from worker.executors import TaskAborted

    path = graph_tasks.write_scene(tmp_path / "scene.json", tag="abort")
    spec = ContextSpec(hashlib.sha256(path.read_bytes()).hexdigest(), path, graph_tasks.build_context)
    markers = [tmp_path / "cooperative-started", tmp_path / "stubborn-started"]
    cooperative = ray_executor.submit(spec, graph_tasks.sleep_until_stopped, 60.0, str(markers[0]))
    stubborn = ray_executor.submit(spec, graph_tasks.sleep_then_echo, 60.0, "stubborn", str(markers[1]))
    # both running in their actors: a stop that reaches an actor before its task starts is not kept
    deadline = time.monotonic() + 60
    while not all(m.exists() for m in markers):
        assert time.monotonic() < deadline, "the two tasks never started"
        time.sleep(0.02)
    before = set(ray_executor.worker_pids())
    ray_executor.abort([cooperative, stubborn], grace_s=1.0)
    for future in (cooperative, stubborn):
        with pytest.raises(TaskAborted):
            future.result(timeout=5)
    after = set(ray_executor.worker_pids())
    assert len(before & after) == 1 and len(after) == 2  # one kept, one replaced
    assert ray_executor.submit(spec, graph_tasks.echo, "again").result(timeout=60).value["value"] == "again"
