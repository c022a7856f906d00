"""Executors run the job graph's batches: a local process pool (the default) or a Ray cluster.

The graph sees one interface and never knows which executor it talks to:

    future = executor.submit(spec, fn, *args)   # concurrent.futures.Future of an Outcome
    executor.abort(futures, grace_s)             # ask those tasks to stop; kill the workers of any
                                                 # still running after grace_s (they are replaced)
    executor.busy_pids()                         # process ids of workers running a task now
    executor.workers                             # how many tasks run at once
    executor.close()

A worker calls ``fn(context, *args)``, where ``context = spec.build(payload)`` is built once per worker
from the bytes of ``spec.path`` and kept, keyed by ``spec.key`` (the payload's content hash), for all
later tasks of that key: the embree scene is built once per worker, not once per batch.

A long task calls `stop_requested()` between rounds of work and raises `TaskStopped` when it is True:
the worker then stays, with its context, for the next task. A task that does not check is killed
after the grace period.

A future fails with `WorkerLost` when the process or actor running the task died (the task may be
retried elsewhere), with `TaskFailed` when the task itself raised (retrying would raise again), and
with `TaskAborted` after `abort`.

Exceptions::

    ExecutorError
     ├── WorkerLost
     ├── TaskFailed
     ├── TaskAborted
     ├── ExecutorClosed  (raised by submit, not a future)
     └── ClusterAuthError  (raised when joining or reaching a Ray cluster: no token, or a refused one)
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any


class ExecutorError(RuntimeError):
    """Base of the errors a task's future can fail with."""


class WorkerLost(ExecutorError):
    """The worker running the task died (killed, crashed, out of memory) before it answered."""


class TaskFailed(ExecutorError):
    """The task raised. `error_type` is the exception's class name, `details` its traceback text."""

    def __init__(self, error_type: str, message: str, details: str = ""):
        super().__init__(f"{error_type}: {message}")
        self.error_type = error_type
        self.message = message
        self.details = details


class TaskAborted(ExecutorError):
    """The task was stopped by `abort`, or by `close` while it ran."""


class ExecutorClosed(ExecutorError):
    """`submit` after `close`."""


class ClusterAuthError(ExecutorError):
    """A Ray cluster that wants a token (Ray's token authentication) was given none, or refused the one
    given. The message is one line naming what is missing and where it is looked for."""


class TaskStopped(Exception):
    """Raised by a task, inside a worker, that saw `stop_requested()`."""


#: Set in each worker process by its executor: a function telling whether the running task should stop.
_stop_check: Callable[[], bool] | None = None


def stop_requested() -> bool:
    """True when the executor asked the task running in this worker to stop (its bake was cancelled).

    Cheap (a shared-memory read): call it between rounds of rays and raise `TaskStopped`. Always False
    outside a worker."""
    return _stop_check is not None and _stop_check()


@dataclass(frozen=True)
class ContextSpec:
    """How a worker gets the context its tasks run in.

    key   : content hash of the payload (the prepared scene's sha256)
    path  : a file holding the payload bytes, readable by local workers
    build : a module-level function ``build(payload: bytes) -> context``
    """

    key: str
    path: Path
    build: Callable[[bytes], Any]


@dataclass(frozen=True)
class Shared:
    """A large read-only argument that many tasks take (the surface cache): its pickle lies in a file,
    tasks carry only this reference, and each worker unpickles it once, checked against `key`, and
    keeps it (`worker.executors._context.KEEP_SHARED`), as it keeps contexts. Sent with every task, a
    real interior's cache (40 MB) held the pool's dispatch thread longer than the workers' batches.

    key  : content hash of the pickle's bytes ("sha256:…")
    path : the file, readable where the executor runs (local workers read it; Ray puts it once)
    """

    key: str
    path: Path

    @classmethod
    def write(cls, obj, folder: Path) -> Shared:
        """Pickle `obj` into `folder` under its content hash (once: an equal file is kept)."""
        import hashlib
        import pickle

        from lightprobes.atomic import write_atomic

        data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
        digest = hashlib.sha256(data).hexdigest()
        path = Path(folder) / f"shared-{digest}.pkl"
        if not path.exists():
            write_atomic(path, data)
        return cls(f"sha256:{digest}", path)

    @classmethod
    def of_file(cls, path: Path) -> Shared:
        """A reference to a pickle already written (a bake's stored stage object), by its bytes' hash."""
        import hashlib

        return cls(f"sha256:{hashlib.sha256(Path(path).read_bytes()).hexdigest()}", Path(path))


@dataclass(frozen=True)
class Outcome:
    """A task's return value and the seconds `fn` itself ran (context building excluded).

    context_seconds: what building the context cost this task (0 when the worker had it); started:
    wall-clock time (``time.time()``) at which `fn` began; worker: the process id that ran it;
    cpu_seconds: the worker's CPU time in `fn` (below `seconds` when other work shares the cores). The
    graph uses these to say where a stage's time went (docs/job-graph.md, "Throughput").
    """

    value: Any
    seconds: float
    context_seconds: float = 0.0
    started: float = 0.0
    worker: int = 0
    cpu_seconds: float = 0.0


def make_executor(kind: str = "local", workers: int | None = None, address: str | None = None,
                  warm: bool = False):
    """The executor named by configuration: ``"local"`` (process pool, `workers` processes, default one
    per core) or ``"ray"`` (actors on the cluster at `address`: ``"auto"``, ``"ray://host:10001"``, or
    None to start a local Ray; `workers` defaults to the cluster's CPUs). With `warm`, local workers start
    now and each loads the bake's compiled kernels (`worker.tasks.warm_up`) before its first task."""
    if workers is not None and (not isinstance(workers, int) or workers < 1):
        raise ValueError(f"workers: must be a positive integer, got {workers!r}")
    if kind == "local":
        from worker.executors.local import LocalExecutor

        if not warm:
            return LocalExecutor(workers=workers)
        from worker.executors.local import warm_bake_worker

        executor = LocalExecutor(workers=workers, warm_up=warm_bake_worker)
        executor.start()
        return executor
    if kind == "ray":
        from worker.executors.ray_executor import RayExecutor

        return RayExecutor(workers=workers, address=address)
    raise ValueError(f"executor: must be 'local' or 'ray', got {kind!r}")


__all__ = [
    "ClusterAuthError",
    "ContextSpec",
    "ExecutorClosed",
    "ExecutorError",
    "Outcome",
    "Shared",
    "TaskAborted",
    "TaskFailed",
    "TaskStopped",
    "WorkerLost",
    "make_executor",
    "stop_requested",
]
