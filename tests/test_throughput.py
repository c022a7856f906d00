"""Throughput machinery: workers warmed before their first task, the pool started with the service, and
the report's account of where each stage's worker time went (docs/job-graph.md, "Throughput")."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import graph_tasks
import pytest

from worker.executors import ContextSpec, TaskFailed
from worker.executors.local import LocalExecutor

pytestmark = pytest.mark.timeout(120)

ROOT = Path(__file__).resolve().parent.parent


WARM_STEPS, WARM_STEP_S = 3, 0.5


def _marking_warm_up_steps():
    """A warm-up of `WARM_STEPS` slow steps, each leaving a file ``<pid>.<step>`` holding when it ended."""
    marks = Path(os.environ["PROBEBAKE_TEST_WARM_DIR"])
    for step in range(WARM_STEPS):
        time.sleep(WARM_STEP_S)
        (marks / f"{os.getpid()}.{step}").write_text(repr(time.time()))
        yield step


@pytest.fixture(scope="module")
def warm_pool(tmp_path_factory):
    """A started two-worker pool with the marking warm-up; (pool, marks folder)."""
    marks = tmp_path_factory.mktemp("marks")
    previous = os.environ.get("PROBEBAKE_TEST_WARM_DIR")
    os.environ["PROBEBAKE_TEST_WARM_DIR"] = str(marks)  # spawned workers inherit it
    try:
        with LocalExecutor(workers=2, warm_up=_marking_warm_up_steps) as pool:
            pool.start()
            yield pool, marks
    finally:
        if previous is None:
            os.environ.pop("PROBEBAKE_TEST_WARM_DIR", None)
        else:
            os.environ["PROBEBAKE_TEST_WARM_DIR"] = previous


def test_a_task_sent_while_a_worker_warms_up_runs_between_steps_and_the_warm_up_then_finishes(warm_pool, tmp_path):
    pool, marks = warm_pool
    path = graph_tasks.write_scene(tmp_path / "scene.json")
    spec = ContextSpec(hashlib.sha256(path.read_bytes()).hexdigest(), path, graph_tasks.build_context)
    outcomes = [f.result() for f in [pool.submit(spec, graph_tasks.sleep_then_echo, 0.05, i) for i in range(4)]]
    deadline = time.monotonic() + 60
    while len(list(marks.iterdir())) < 2 * WARM_STEPS:  # every step of both workers, once
        assert time.monotonic() < deadline, f"the warm-ups did not finish: {sorted(p.name for p in marks.iterdir())}"
        time.sleep(0.05)
    steps: dict[int, list[float]] = {}
    for mark in marks.iterdir():
        pid, _ = mark.name.split(".")
        steps.setdefault(int(pid), []).append(float(mark.read_text()))
    assert set(steps) == set(pool.worker_pids()) and all(len(v) == WARM_STEPS for v in steps.values())
    for outcome in outcomes:
        assert outcome.worker == outcome.value["pid"]
        # sent at once, the tasks did not wait for the whole warm-up (WARM_STEPS × 0.5 s) of their worker
        assert outcome.started < max(steps[outcome.worker])
        assert 0 <= outcome.cpu_seconds < 0.5 * outcome.seconds  # a sleeping task uses little CPU


def test_the_time_breakdown_accounts_for_every_worker_second_of_a_stage(warm_pool, tmp_path):
    pool, _ = warm_pool
    result, _ = graph_tasks.bake(tmp_path, pool, seconds_per_probe=0.004)
    assert result.status == "succeeded"
    report = result.report
    breakdown = report["time_breakdown"]
    assert set(breakdown["prepare"]) == {"task_seconds", "context_seconds", "waiting_seconds"}
    for stage in ("irradiance", "depth"):
        b = breakdown[stage]
        assert b["batches"] >= 2
        assert b["task_seconds"] == pytest.approx(report["task_seconds"][stage], abs=1e-5)
        parts = [b[k] for k in ("task_seconds", "context_seconds", "idle_start_seconds", "idle_between_seconds",
                                "idle_tail_seconds", "first_batches_extra_seconds", "task_cpu_seconds")]
        assert all(p >= 0 for p in parts)
        # the parts but the first-batch extra (which is inside task_seconds) add up to workers × wall
        assert sum(parts[:5]) == pytest.approx(2 * b["wall_seconds"], abs=0.01)
        assert b["wall_seconds"] <= report["stage_seconds"][stage] + 1e-3
    # 64 probes at 4 ms in irradiance: at least that much tracing is accounted for
    assert breakdown["irradiance"]["task_seconds"] >= 64 * 0.004


@pytest.mark.slow
def test_warm_up_loads_every_compiled_kernel_a_cornell_bake_then_uses():
    """After `warm_up`, a real bake's tasks, the surface cache's included, add no compiled signature to
    any kernel: nothing is compiled (or loaded from numba's cache) while a bake waits."""
    script = textwrap.dedent("""
        import sys
        import numpy as np
        sys.path.insert(0, "bench")
        from numba.core.registry import CPUDispatcher
        import worker.pathkernels, worker.sampling, worker.classify, worker.depth, worker.integrator, worker.cache
        import worker.guide
        from worker import tasks
        from worker.integrator import BakeContext
        from worker.quality import Quality
        from lightprobes.layout import grid
        from cornell import cornell_scene

        def signatures():
            out = {}
            for module in (worker.pathkernels, worker.sampling, worker.classify, worker.depth, worker.integrator,
                           worker.cache, worker.guide):
                for name, obj in vars(module).items():
                    if isinstance(obj, CPUDispatcher):
                        out[f"{module.__name__}.{name}"] = len(obj.signatures)
            return out

        tasks.warm_up()  # every step
        before = signatures()
        ctx = BakeContext.from_scene(cornell_scene())
        layout = grid([-0.9, 0.1, -0.9], [0.9, 1.9, 0.9], resolution=(2, 2, 2))
        quality = Quality(rays_per_probe=64, rounds=8, depth_resolution=8)
        setup = tasks.prepare_probes(ctx, layout, quality)
        idx = np.arange(len(setup.positions))
        tasks.irradiance_batch(ctx, setup.positions, idx, quality)
        tasks.depth_batch(ctx, setup.positions, idx, setup.depth_max, quality)
        # and the interior preset's cache stages and gathers (worker.graph runs the same calls)
        from dataclasses import replace
        from worker.cache import build_cache
        cached = replace(quality, estimator="cache", cache_points_per_probe=256, cache_seed_points_per_probe=64,
                         guiding=True)
        valid = np.ones(len(idx), bool)
        tasks.irradiance_batch(ctx, setup.positions, idx, cached, build_cache(ctx, setup.positions, valid, cached))
        after = signatures()
        grown = {k: (before.get(k, 0), v) for k, v in after.items() if v != before.get(k, 0)}
        assert sum(before.values()) > 0, before
        print("grown", grown)
        sys.exit(1 if grown else 0)
    """)
    run = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=110,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert run.returncode == 0, run.stdout + run.stderr


def test_a_pool_whose_processes_cannot_start_fails_its_tasks_instead_of_hanging(tmp_path, monkeypatch):
    path = graph_tasks.write_scene(tmp_path / "scene.json")
    spec = ContextSpec(hashlib.sha256(path.read_bytes()).hexdigest(), path, graph_tasks.build_context)
    pool = LocalExecutor(workers=2)

    def no_process():
        raise OSError("fork: resource temporarily unavailable")

    monkeypatch.setattr(pool, "_spawn", no_process)  # what the OS answers when it has no processes left
    try:
        for future in (pool.submit(spec, graph_tasks.echo, 1), pool.submit(spec, graph_tasks.echo, 2)):
            with pytest.raises(TaskFailed, match="could not start: fork: resource"):
                future.result(timeout=10)
        with pytest.raises(TaskFailed, match="could not start"):  # later tasks fail at once too
            pool.submit(spec, graph_tasks.echo, 3).result(timeout=1)
    finally:
        pool.close()
