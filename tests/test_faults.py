"""Faults: killed workers, raising batches and preparation, a killed bake process resumed."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import graph_tasks
import pytest

from worker.executors.local import LocalExecutor
from worker.graph import BakeRequest, BatchSizing, RetryPolicy, run_bake
from worker.quality import Quality

pytestmark = pytest.mark.timeout(90)


@pytest.fixture(scope="module")
def pool():
    with LocalExecutor(workers=2) as executor:
        yield executor


@pytest.fixture(scope="module")
def reference(pool, tmp_path_factory):
    """An undisturbed bake to compare against."""
    result, _ = graph_tasks.bake(tmp_path_factory.mktemp("reference"), pool, sizing=BatchSizing(fixed=4))
    assert result.status == "succeeded", result.error
    return graph_tasks.volume_content(result.volume_path)


def test_a_worker_killed_mid_batch_has_its_batch_retried_and_the_volume_is_bit_identical(pool, tmp_path,
                                                                                            reference):
    marker = tmp_path / "killed-once"
    result, events = graph_tasks.bake(tmp_path, pool, sizing=BatchSizing(fixed=4), kill_once_at_probe=21, marker=str(marker))
    assert marker.exists()  # a worker really died
    assert result.status == "succeeded", result.error
    assert result.report["retries"] == 1
    assert any("batch 20-24 retried" in e.message for e in events)
    assert graph_tasks.volume_content(result.volume_path) == reference


def test_a_batch_whose_worker_always_dies_fails_the_bake_after_the_bounded_attempts(pool, tmp_path):
    scene = graph_tasks.write_scene(tmp_path / "scene.json", kill_at_probe=9)
    events = []
    request = BakeRequest(scene, graph_tasks.grid_layout(), Quality(depth_resolution=4))
    result = run_bake(request, tmp_path / "bake", pool, events.append, threading.Event(), tasks=graph_tasks.TASKS,
                      sizing=BatchSizing(fixed=4), retry=RetryPolicy(max_attempts=2))
    assert result.status == "failed"
    assert result.error["stage"] == "irradiance" and result.error["batch"] == [8, 12]
    assert "worker lost 2 times" in result.error["message"]
    assert events[-1].kind == "failed" and "irradiance batch 8-12" in events[-1].message


def test_a_batch_that_raises_fails_the_bake_with_stage_batch_and_message(pool, tmp_path):
    result, events = graph_tasks.bake(tmp_path, pool, sizing=BatchSizing(fixed=4), raise_at_probe=13)
    assert result.status == "failed"
    assert result.error == {"stage": "irradiance", "batch": [12, 16],
                            "message": "RuntimeError: probe 13 diverged"}
    assert [e.kind for e in events].count("failed") == 1 and events[-1].kind == "failed"
    assert not (tmp_path / "bake" / "volume.lpv").exists()


def test_an_exception_in_prepare_fails_the_bake_instead_of_hanging(pool, tmp_path):
    result, events = graph_tasks.bake(tmp_path, pool, prepare_raises=True)
    assert result.status == "failed"
    assert result.error["stage"] == "prepare"
    assert "ValueError: scene has no triangles" in result.error["message"]
    assert events[-1].kind == "failed" and events[-1].stage == "prepare"
    assert [e.stage for e in events if e.kind == "stage_started"] == ["prepare"]


_BAKE_SCRIPT = textwrap.dedent("""
    import sys, threading
    from pathlib import Path
    import graph_tasks
    from worker.executors.local import LocalExecutor
    from worker.graph import BakeRequest, BatchSizing, run_bake
    from worker.quality import Quality

    if __name__ == "__main__":
        scene, workdir = Path(sys.argv[1]), Path(sys.argv[2])
        request = BakeRequest(scene, graph_tasks.grid_layout(), Quality(depth_resolution=4),
                              metadata={"created": "2026-01-01T00:00:00"})
        with LocalExecutor(workers=2) as pool:
            run_bake(request, workdir, pool, print, threading.Event(), tasks=graph_tasks.TASKS,
                     sizing=BatchSizing(fixed=4))
""")


def test_a_bake_process_killed_mid_bake_resumes_from_its_stored_batches(pool, tmp_path, reference):
    scene = graph_tasks.write_scene(tmp_path / "bake-scene.json", seconds_per_probe=0.05)
    script = tmp_path / "bake_script.py"
    script.write_text(_BAKE_SCRIPT)
    tests_dir = str(Path(__file__).parent)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([tests_dir, os.environ.get("PYTHONPATH", "")])}
    workdir = tmp_path / "bake"
    proc = subprocess.Popen([sys.executable, str(script), str(scene), str(workdir)], env=env,
                            start_new_session=True, stdout=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and len(list(workdir.glob("batches/irradiance-*.npz"))) < 4:
            assert proc.poll() is None, "the bake ended before it could be killed"
            time.sleep(0.02)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the bake process and its workers, all at once
        proc.wait()
    stored = len(list(workdir.glob("batches/irradiance-*.npz")))
    assert 4 <= stored < 16
    assert not (workdir / "volume.lpv").exists()

    result, events = graph_tasks.bake(tmp_path, pool, sizing=BatchSizing(fixed=4), seconds_per_probe=0.05)
    assert result.status == "succeeded", result.error
    resumed = [e for e in events if e.stage == "irradiance" and e.kind == "progress"][0]
    assert resumed.message.startswith("resumed:") and resumed.done >= 4 * stored
    assert [e.stage for e in events if e.kind == "stage_started"][0] == "prepare"
    assert graph_tasks.volume_content(result.volume_path) == reference


def test_an_unreadable_scene_file_fails_the_bake_at_prepare(pool, tmp_path):
    events = []
    request = BakeRequest(tmp_path / "missing.scene", graph_tasks.grid_layout(), Quality())
    result = run_bake(request, tmp_path / "bake", pool, events.append, threading.Event(), tasks=graph_tasks.TASKS)
    assert result.status == "failed" and result.error["stage"] == "prepare"
    assert "FileNotFoundError" in result.error["message"]
    assert [e.kind for e in events] == ["failed"]


def test_an_interrupted_bake_keeps_its_batches_sends_no_final_event_and_resumes(pool, tmp_path, reference):
    scene = graph_tasks.write_scene(tmp_path / "scene.json", seconds_per_probe=0.02)
    request = BakeRequest(scene, graph_tasks.grid_layout(), Quality(depth_resolution=4),
                          metadata={"created": "2026-01-01T00:00:00"})
    interrupt = threading.Event()
    events = []

    def on_event(event):
        events.append(event)
        if event.kind == "progress" and event.stage == "irradiance" and event.done >= 8:
            interrupt.set()

    first = run_bake(request, tmp_path / "bake", pool, on_event, threading.Event(), tasks=graph_tasks.TASKS,
                     sizing=BatchSizing(fixed=4), interrupt=interrupt)
    assert first.status == "interrupted"
    assert events[-1].kind == "progress"  # no succeeded, failed or cancelled
    assert len(list((tmp_path / "bake" / "batches").glob("irradiance-*.npz"))) >= 2
    again = []
    second = run_bake(request, tmp_path / "bake", pool, again.append, threading.Event(), tasks=graph_tasks.TASKS,
                      sizing=BatchSizing(fixed=4))
    assert second.status == "succeeded", second.error
    assert [e for e in again if e.stage == "irradiance" and e.kind == "progress"][0].done >= 8
    assert graph_tasks.volume_content(second.volume_path) == reference


def test_a_worker_killed_in_prepare_has_prepare_retried(pool, tmp_path, reference):
    marker = tmp_path / "killed-in-prepare"
    result, events = graph_tasks.bake(tmp_path, pool, sizing=BatchSizing(fixed=4), kill_once_in_prepare=True,
                                      marker=str(marker))
    assert marker.exists()
    assert result.status == "succeeded", result.error
    assert result.report["retries"] == 1
    assert any(e.stage == "prepare" and "prepare retried" in e.message for e in events)
    assert graph_tasks.volume_content(result.volume_path) == reference


def test_closing_the_executor_under_a_bake_interrupts_it_and_a_new_pool_resumes(tmp_path, pool, reference):
    scene = graph_tasks.write_scene(tmp_path / "scene.json", seconds_per_probe=0.02)
    request = BakeRequest(scene, graph_tasks.grid_layout(), Quality(depth_resolution=4),
                          metadata={"created": "2026-01-01T00:00:00"})
    doomed_pool = LocalExecutor(workers=2)
    events = []

    def on_event(event):
        events.append(event)
        if event.kind == "progress" and event.stage == "irradiance" and event.done >= 8:
            threading.Thread(target=doomed_pool.close).start()  # as a service shutting down does

    first = run_bake(request, tmp_path / "bake", doomed_pool, on_event, threading.Event(), tasks=graph_tasks.TASKS,
                     sizing=BatchSizing(fixed=4))
    assert first.status == "interrupted"
    assert events[-1].kind == "progress"
    again = run_bake(request, tmp_path / "bake", pool, lambda e: None, threading.Event(), tasks=graph_tasks.TASKS,
                     sizing=BatchSizing(fixed=4))
    assert again.status == "succeeded", again.error
    assert graph_tasks.volume_content(again.volume_path) == reference
