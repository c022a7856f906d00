"""The local executor: a pool of long-lived worker processes on this machine.

Workers start with ``spawn`` (the service runs threads, and forking a threaded process can copy a held
lock). Each worker owns a duplex pipe, so the pool always knows which task runs in which process: when a
process dies, exactly its task fails with `WorkerLost`, a fresh process takes its slot, and the other
workers' tasks go on. (concurrent.futures' pool instead breaks as a whole when one process dies.)
"""

from __future__ import annotations

import ctypes
import itertools
import multiprocessing
import os
import signal
import sys
import threading
import time
import traceback
from collections import deque
from concurrent.futures import Future
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from pathlib import Path

from worker import executors
from worker.executors import ContextSpec, ExecutorClosed, TaskAborted, TaskFailed, WorkerLost
from worker.executors._context import ContextCache, run_task

_PR_SET_PDEATHSIG = 1  # linux/prctl.h
#: The dispatcher thread wakes at least this often (seconds) to notice `close`.
_POLL_S = 0.5


def _die_with_parent(parent_pid: int) -> None:
    """Ask Linux to kill this process when its parent dies, so a killed bake leaves no worker tracing on."""
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL))
        except (OSError, AttributeError):
            pass  # not fatal: the worker still exits when its pipe closes
    if os.getppid() != parent_pid:
        os._exit(1)  # the parent died while this process started, before the signal was armed


def _warm_step(steps):
    """Advance the warm-up by one step; None once it is done (or failed: not fatal, a task that needs
    what failed raises it again, to the graph)."""
    try:
        next(steps)
        return steps
    except StopIteration:
        return None
    except Exception:
        traceback.print_exc()
        return None


def _worker_main(conn: Connection, parent_pid: int, stop_flag, warm_up=None) -> None:
    """A worker process: run tasks from `conn` until it closes or sends None. `stop_flag` is a shared
    byte the pool sets to ask the running task to stop (`worker.executors.stop_requested`). `warm_up`
    runs first: a plain function whole, a generator step by step, with any task that arrived between
    two steps served before the next."""
    _die_with_parent(parent_pid)
    executors._stop_check = lambda: stop_flag.value != 0
    steps = None
    if warm_up is not None:
        try:
            result = warm_up()
            steps = result if hasattr(result, "__next__") else None
        except Exception:
            traceback.print_exc()
    cache = ContextCache()
    while True:
        if steps is not None and not conn.poll():
            steps = _warm_step(steps)
            continue
        try:
            message = conn.recv()
        except (EOFError, OSError):
            return
        if message is None:
            return
        task_id, spec, fn, args = message
        try:
            outcome = run_task(cache, spec, lambda s=spec: Path(s.path).read_bytes(), fn, args)
            reply = (task_id, True, outcome)
            conn.send(reply)
        except Exception as exc:  # the task's error goes back to the graph, which decides
            error = (type(exc).__name__, str(exc), traceback.format_exc())
            try:
                conn.send((task_id, False, error))
            except (OSError, EOFError):
                return


def warm_bake_worker():
    """The bake engine's warm-up steps (`worker.tasks.warm_up_steps`), imported in the worker, not in
    the pool's process (the service need not load numba and embree itself)."""
    from worker.tasks import warm_up_steps

    return warm_up_steps()


@dataclass(eq=False)
class _Task:
    task_id: int
    spec: ContextSpec
    fn: object
    args: tuple
    future: Future = field(default_factory=Future)


@dataclass(eq=False)
class _Slot:
    process: multiprocessing.process.BaseProcess
    conn: Connection
    stop_flag: object  # multiprocessing.Value("b"), read by the worker's stop_requested()
    task: _Task | None = None
    killed: bool = False  # by abort; replaced once the dispatcher sees it gone


class LocalExecutor:
    """`workers` processes (default: one per core) started with `start_method`, at the first `submit`
    or at `start()`. Each runs `warm_up()` (a module-level function) once, before its first task."""

    def __init__(self, workers: int | None = None, start_method: str = "spawn", warm_up=None):
        self.workers = workers or os.cpu_count() or 1
        self._warm_up = warm_up
        self._mp = multiprocessing.get_context(start_method)
        self._lock = threading.Lock()
        self._pending: deque[_Task] = deque()
        self._slots: list[_Slot] = []
        self._ids = itertools.count()
        self._closed = False
        self._wake_r, self._wake_w = os.pipe()
        self._thread: threading.Thread | None = None
        self._broken: TaskFailed | None = None  # why the processes could not be started

    # -- the graph's side --------------------------------------------------------------------------

    def start(self) -> None:
        """Start the worker processes now, so that they are warm when the first task comes."""
        with self._lock:
            if self._closed:
                raise ExecutorClosed("the executor is closed")
            self._start_dispatcher()

    def submit(self, spec: ContextSpec, fn, *args) -> Future:
        task = _Task(next(self._ids), spec, fn, args)
        with self._lock:
            if self._closed:
                raise ExecutorClosed("the executor is closed")
            if self._broken is not None:
                _fail(task.future, self._broken)
                return task.future
            self._pending.append(task)
            self._start_dispatcher()
        self._wake()
        return task.future

    def _start_dispatcher(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._dispatch, name="probebake-local-pool", daemon=True)
            self._thread.start()

    def abort(self, futures, grace_s: float = 0.0) -> None:
        """Fail `futures` with `TaskAborted` now. Queued ones are dropped; running ones are asked to stop
        (`stop_requested()`), and the processes of those still running after `grace_s` are killed."""
        targets = set(map(id, futures))
        aborted, stopping = [], []
        with self._lock:
            for task in [t for t in self._pending if id(t.future) in targets]:
                self._pending.remove(task)
                aborted.append(task)
            for slot in self._slots:
                if slot.task is not None and id(slot.task.future) in targets:
                    aborted.append(slot.task)
                    slot.stop_flag.value = 1
                    stopping.append((slot, slot.task))
        for task in aborted:
            _fail(task.future, TaskAborted("stopped by abort"))
        deadline = time.monotonic() + grace_s
        while stopping and time.monotonic() < deadline:
            time.sleep(0.01)
            with self._lock:
                stopping = [(slot, task) for slot, task in stopping if slot.task is task]
        killed = []
        with self._lock:
            for slot, task in stopping:
                if slot.task is task:  # did not stop in time
                    slot.task = None
                    slot.killed = True
                    killed.append(slot.process)
        for process in killed:
            process.kill()  # the dispatcher sees it gone and starts a fresh process
            process.join(timeout=5.0)
        self._wake()

    def busy_pids(self) -> list[int]:
        """Process ids of workers running a task now."""
        with self._lock:
            return [s.process.pid for s in self._slots if s.task is not None and not s.killed]

    def worker_pids(self) -> list[int]:
        """Process ids of the workers. One that `abort` killed is left out at once: the dispatcher
        replaces it a moment later, and until then it is not a worker that can take a task."""
        with self._lock:
            return [s.process.pid for s in self._slots if not s.killed]

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            leftovers = list(self._pending) + [s.task for s in self._slots if s.task is not None]
            self._pending.clear()
            slots, self._slots = self._slots, []
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        for task in leftovers:
            _fail(task.future, TaskAborted("executor closed"))
        for slot in slots:
            try:
                slot.conn.send(None)
            except OSError:
                pass
        for slot in slots:
            slot.process.join(timeout=2.0)
            if slot.process.is_alive():
                self._kill(slot)
            slot.conn.close()
        os.close(self._wake_r)
        os.close(self._wake_w)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- the dispatcher thread ---------------------------------------------------------------------

    def _spawn(self) -> _Slot:
        parent, child = self._mp.Pipe(duplex=True)
        stop_flag = self._mp.Value("b", 0, lock=False)
        process = self._mp.Process(target=_worker_main, args=(child, os.getpid(), stop_flag, self._warm_up),
                                   name="probebake-worker", daemon=True)
        process.start()
        child.close()
        return _Slot(process, parent, stop_flag)

    @staticmethod
    def _kill(slot: _Slot) -> None:
        slot.process.kill()
        slot.process.join(timeout=5.0)
        slot.conn.close()

    def _wake(self) -> None:
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass  # closed: the thread is gone or going

    def _dispatch(self) -> None:
        # Workers are started from this thread only: Linux's parent-death signal fires when the
        # *thread* that started a process ends, and this one lives as long as the pool.
        with self._lock:
            try:
                for _ in range(self.workers):
                    self._slots.append(self._spawn())
            except Exception as exc:  # e.g. a script without a __main__ guard: fail its tasks, not hang them
                self._broken = TaskFailed(type(exc).__name__, f"the worker pool could not start: {exc}",
                                          traceback.format_exc())
                started, self._slots = self._slots, []
                failed, self._pending = list(self._pending), deque()
        if self._broken is not None:
            for slot in started:
                self._kill(slot)
            for task in failed:
                _fail(task.future, self._broken)
            return
        while True:
            with self._lock:
                if self._closed:
                    return
                self._assign()
                slots = list(self._slots)
            ready = wait([self._wake_r] + [s.conn for s in slots] + [s.process.sentinel for s in slots], _POLL_S)
            if self._wake_r in ready:
                os.read(self._wake_r, 4096)
            with self._lock:
                if self._closed:
                    return
                for i, slot in enumerate(self._slots):
                    if slot not in slots:
                        continue  # replaced by abort meanwhile
                    if slot.conn in ready:
                        self._receive(slot)
                    if slot.process.sentinel in ready or not slot.process.is_alive():
                        self._replace_dead(i)

    def _assign(self) -> None:
        for slot in self._slots:
            if not self._pending:
                return
            if slot.task is None and not slot.killed and slot.process.is_alive():
                task = self._pending.popleft()
                if not task.future.set_running_or_notify_cancel():
                    continue
                slot.task = task
                slot.stop_flag.value = 0
                try:
                    slot.conn.send((task.task_id, task.spec, task.fn, task.args))
                except (OSError, EOFError):
                    pass  # the process is dying; its sentinel reports it next round
                except Exception as exc:  # the task's arguments do not pickle
                    slot.task = None
                    _fail(task.future, TaskFailed(type(exc).__name__, str(exc), traceback.format_exc()))

    def _receive(self, slot: _Slot) -> None:
        try:
            task_id, ok, payload = slot.conn.recv()
        except (EOFError, OSError):
            return  # died; handled by the sentinel
        task, slot.task = slot.task, None
        if task is None or task.task_id != task_id:
            return
        if task.future.done():
            return  # aborted: the worker stopped or finished, and is free again
        if ok:
            task.future.set_result(payload)
        else:
            _fail(task.future, TaskFailed(*payload))

    def _replace_dead(self, i: int) -> None:
        slot = self._slots[i]
        if slot.task is not None:
            code = slot.process.exitcode
            _fail(slot.task.future, WorkerLost(f"worker process {slot.process.pid} died (exit code {code})"))
            slot.task = None
        slot.conn.close()
        self._slots[i] = self._spawn()


def _fail(future: Future, exc: BaseException) -> None:
    if not future.done():
        future.set_exception(exc)
