"""The local process pool: long-lived workers, one context per worker, faults reported per task."""

from __future__ import annotations

import hashlib
import os
import time
from concurrent.futures import wait

import graph_tasks
import pytest

from worker.executors import ContextSpec, Shared, TaskAborted, TaskFailed, WorkerLost, make_executor
from worker.executors.local import LocalExecutor

pytestmark = pytest.mark.timeout(60)


@pytest.fixture(scope="module")
def pool():
    with LocalExecutor(workers=2) as executor:
        yield executor


def _spec(tmp_path, **knobs) -> ContextSpec:
    path = graph_tasks.write_scene(tmp_path / "scene.json", **knobs)
    return ContextSpec(hashlib.sha256(path.read_bytes()).hexdigest(), path, graph_tasks.build_context)


def _wait_until_busy(pool, count: int, timeout: float = 30.0) -> None:
    """Wait until `count` workers are running a task (a condition, not a guess at how long dispatch takes)."""
    deadline = time.monotonic() + timeout
    while len(pool.busy_pids()) < count:
        assert time.monotonic() < deadline, f"fewer than {count} workers busy after {timeout} s"
        time.sleep(0.02)


def test_each_worker_builds_the_context_once_and_keeps_it_for_all_its_tasks(pool, tmp_path):
    spec = _spec(tmp_path)
    outcomes = [f.result() for f in [pool.submit(spec, graph_tasks.sleep_then_echo, 0.05, i) for i in range(12)]]
    values = [o.value for o in outcomes]
    assert [v["value"] for v in values] == list(range(12))
    assert {v["pid"] for v in values} <= set(pool.worker_pids())
    assert len({v["pid"] for v in values}) == 2  # both workers took part
    assert all(v["builds"] == 1 and v["context_pid"] == v["pid"] for v in values)
    assert all(o.seconds >= 0.05 for o in outcomes)


def test_workers_run_in_separate_processes_from_the_caller(pool, tmp_path):
    value = pool.submit(_spec(tmp_path), graph_tasks.echo, 1).result().value
    assert value["pid"] != os.getpid()


def test_a_task_that_raises_fails_its_future_with_type_message_and_traceback(pool, tmp_path):
    spec = _spec(tmp_path)
    future = pool.submit(spec, graph_tasks.fail, "no such probe")
    with pytest.raises(TaskFailed) as info:
        future.result()
    assert info.value.error_type == "KeyError"
    assert "no such probe" in info.value.message
    assert "graph_tasks.py" in info.value.details
    assert pool.submit(spec, graph_tasks.echo, 2).result().value["value"] == 2  # the worker survives


def test_a_killed_worker_fails_only_its_own_task_and_is_replaced(pool, tmp_path):
    spec = _spec(tmp_path)
    before = set(pool.worker_pids())
    slow = pool.submit(spec, graph_tasks.sleep_then_echo, 1.0, "survivor")
    _wait_until_busy(pool, 1)  # the slow task has a worker of its own before the other one dies
    doomed = pool.submit(spec, graph_tasks.die)
    with pytest.raises(WorkerLost):
        doomed.result()
    assert slow.result().value["value"] == "survivor"
    after = set(pool.worker_pids())
    assert len(after) == 2 and after != before
    assert pool.submit(spec, graph_tasks.echo, 3).result().value["value"] == 3


def test_abort_kills_the_worker_of_a_running_task_and_drops_queued_ones(pool, tmp_path):
    spec = _spec(tmp_path)
    running = [pool.submit(spec, graph_tasks.sleep_then_echo, 60.0, i) for i in range(2)]
    queued = pool.submit(spec, graph_tasks.echo, "queued")
    _wait_until_busy(pool, 2)
    busy = pool.busy_pids()
    pool.abort(running + [queued])
    done, not_done = wait(running + [queued], timeout=10)
    assert not not_done
    for future in running + [queued]:
        with pytest.raises(TaskAborted):
            future.result()
    assert not any(graph_tasks.process_alive(pid) for pid in busy)
    assert pool.submit(spec, graph_tasks.echo, 4).result().value["value"] == 4


def test_abort_asks_running_tasks_to_stop_and_kills_only_those_that_do_not_in_time(pool, tmp_path):
    spec = _spec(tmp_path)
    started = set()
    while len(started) < 2:  # both workers up, with their context, so the tasks below run at once
        started |= {f.result().value["pid"] for f in [pool.submit(spec, graph_tasks.sleep_then_echo, 0.3, i)
                                                      for i in range(2)]}
    cooperative = pool.submit(spec, graph_tasks.sleep_until_stopped, 60.0)
    stubborn = pool.submit(spec, graph_tasks.sleep_then_echo, 60.0, "stubborn")
    _wait_until_busy(pool, 2)
    pids_before = set(pool.worker_pids())
    pool.abort([cooperative, stubborn], grace_s=1.0)
    for future in (cooperative, stubborn):
        with pytest.raises(TaskAborted):
            future.result(timeout=5)
    survivors = pids_before & set(pool.worker_pids())
    assert len(survivors) == 1  # the cooperative worker stayed, with its context
    survivor = survivors.pop()
    values = [pool.submit(spec, graph_tasks.sleep_then_echo, 0.2, i).result().value for i in range(4)]
    assert any(v["pid"] == survivor and v["builds"] == 1 for v in values)


def test_stop_requested_is_false_outside_a_worker():
    from worker.executors import stop_requested

    assert stop_requested() is False


def test_a_payload_whose_content_hash_differs_from_its_key_is_refused(pool, tmp_path):
    spec = _spec(tmp_path)
    forged = ContextSpec("0" * 64, spec.path, spec.build)
    with pytest.raises(TaskFailed, match="does not match"):
        pool.submit(forged, graph_tasks.echo, 5).result()


def test_a_shared_argument_reaches_each_worker_once_and_equals_what_was_written(pool, tmp_path):
    import numpy as np

    obj = {"values": np.arange(100_000, dtype=np.float64), "label": "cache"}
    ref = Shared.write(obj, tmp_path)
    assert Shared.write(obj, tmp_path) == ref  # named by content: the same object, the same file
    assert ref.path.stat().st_size > obj["values"].nbytes
    outcomes = [f.result().value for f in [pool.submit(_spec(tmp_path), graph_tasks.shared_identity, 0.05, ref)
                                            for _ in range(10)]]
    assert all(o["sum"] == float(obj["values"].sum()) and o["label"] == "cache" for o in outcomes)
    assert len({o["pid"] for o in outcomes}) == 2
    # one object per worker, unpickled at its first task and kept for the others
    assert len({(o["pid"], o["object"]) for o in outcomes}) == 2


def test_a_shared_argument_whose_file_no_longer_matches_its_key_is_refused(pool, tmp_path):
    import numpy as np

    ref = Shared.write({"values": np.ones(8), "label": "old"}, tmp_path / "a")
    forged = Shared(ref.key.replace(ref.key[-4:], "0000"), ref.path)
    with pytest.raises(TaskFailed, match="shared argument: content hash"):
        pool.submit(_spec(tmp_path), graph_tasks.shared_identity, 0.0, forged).result()


def test_make_executor_names_the_bad_field():
    with pytest.raises(ValueError, match="executor: must be 'local' or 'ray'"):
        make_executor("threads")
    with pytest.raises(ValueError, match="workers: must be a positive integer"):
        make_executor("local", workers=0)


def test_make_executor_local_defaults_to_one_worker_per_core():
    executor = make_executor("local")
    try:
        assert executor.workers == os.cpu_count()
    finally:
        executor.close()


_ORPHAN_SCRIPT = """
import hashlib, sys, time
from pathlib import Path
import graph_tasks
from worker.executors import ContextSpec
from worker.executors.local import LocalExecutor

if __name__ == "__main__":
    path = graph_tasks.write_scene(Path(sys.argv[1]))
    spec = ContextSpec(hashlib.sha256(path.read_bytes()).hexdigest(), path, graph_tasks.build_context)
    pool = LocalExecutor(workers=2)
    futures = [pool.submit(spec, graph_tasks.sleep_then_echo, 60.0, i) for i in range(2)]
    while len(pool.busy_pids()) < 2:
        time.sleep(0.02)
    print(*pool.busy_pids(), flush=True)
    time.sleep(60)
"""


def test_workers_die_with_the_process_that_owns_the_pool(tmp_path):
    import signal
    import subprocess
    import sys
    from pathlib import Path

    script = tmp_path / "orphans.py"
    script.write_text(_ORPHAN_SCRIPT)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parent)}
    proc = subprocess.Popen([sys.executable, str(script), str(tmp_path / "scene.json")], env=env,
                            stdout=subprocess.PIPE, text=True)
    pids = [int(p) for p in proc.stdout.readline().split()]
    assert len(pids) == 2 and all(graph_tasks.process_alive(pid) for pid in pids)
    proc.send_signal(signal.SIGKILL)  # the owner alone, not its process group
    proc.wait()
    deadline = time.monotonic() + 10
    while any(graph_tasks.process_alive(pid) for pid in pids) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(graph_tasks.process_alive(pid) for pid in pids)
