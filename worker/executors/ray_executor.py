"""The Ray executor: the same batches on long-lived actors of a Ray cluster.

Each actor takes one CPU and keeps its contexts (embree scenes) between tasks, like a local worker
process. A context's payload is put in the object store once per executor and handed to actors as a
reference inside a list, so Ray does not fetch it for every task: an actor reads it only the first time
it sees the key. Actors are created with ``max_restarts=0``: when one dies its task fails with
`WorkerLost` and the executor starts a fresh actor in its place; the graph decides whether to retry.

Clusters of Ray 2.61 and later authenticate with one shared token (Ray's token authentication). A
process joining or reaching one finds it where Ray looks: `RAY_AUTH_TOKEN`, the file named by
`RAY_AUTH_TOKEN_PATH`, or ``~/.ray/auth_token``. Both entry points check for it before Ray connects,
because without one Ray aborts inside its C++ client with a stack trace instead of a message.
"""

from __future__ import annotations

import itertools
import os
import sys
import threading
from collections import OrderedDict
from concurrent.futures import Future, ThreadPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path

from worker import executors
from worker.executors import (
    ClusterAuthError,
    ContextSpec,
    ExecutorClosed,
    Shared,
    TaskAborted,
    TaskFailed,
    WorkerLost,
)
from worker.executors._context import ContextCache, run_task

#: `Shared` arguments the driver keeps in the object store (a bake's seed and cache, and the next bake's).
KEEP_PUT_SHARED = 4

TOKEN_ENV = "RAY_AUTH_TOKEN"
TOKEN_PATH_ENV = "RAY_AUTH_TOKEN_PATH"
DEFAULT_TOKEN_PATH = "~/.ray/auth_token"


def token_source() -> str:
    """Where this process's Ray takes its token from, in Ray's order of precedence."""
    if os.environ.get(TOKEN_ENV):
        return TOKEN_ENV
    if os.environ.get(TOKEN_PATH_ENV):
        return f"{TOKEN_PATH_ENV}={os.environ[TOKEN_PATH_ENV]}"
    return DEFAULT_TOKEN_PATH


def missing_token(address: str, option: str | None = None) -> str | None:
    """Why this process cannot authenticate to the cluster at `address` (one line), or None when it has
    a token or token authentication is off (``RAY_AUTH_MODE=disabled``, or a Ray older than 2.52).
    `option` names a command-line option that also gives the token, for the hint."""
    try:
        from ray._raylet import AuthenticationMode, AuthenticationTokenLoader, get_authentication_mode
    except ImportError:  # a Ray without token authentication
        return None
    from ray.exceptions import AuthenticationError

    if get_authentication_mode() != AuthenticationMode.TOKEN:
        return None
    try:
        if AuthenticationTokenLoader.instance().has_token(ignore_auth_mode=True):
            return None
    except AuthenticationError:  # Ray's answer when RAY_AUTH_TOKEN_PATH names a missing or empty file
        return (f"{TOKEN_PATH_ENV}={os.environ.get(TOKEN_PATH_ENV)}: the file is missing or empty; it should "
                f"hold the Ray cluster's token (`ray get-auth-token` on the head prints it)")
    hint = f"pass {option} FILE or set" if option else "set"
    return (f"the Ray cluster at {address} needs its token (Ray's token authentication) and none was found: "
            f"{hint} {TOKEN_PATH_ENV} to a file holding the head's token (`ray get-auth-token` on the head "
            f"prints it), or copy it to {DEFAULT_TOKEN_PATH}")


def require_token(address: str, option: str | None = None) -> None:
    """Raise `ClusterAuthError` with `missing_token`'s line when there is no token to give the cluster."""
    problem = missing_token(address, option)
    if problem is not None:
        raise ClusterAuthError(problem)


class _BakeActor:
    """One CPU's worth of batch work; keeps its contexts for all the tasks it runs.

    `run` calls go one at a time (the default concurrency group); `stop` runs on a thread of its own
    (the "control" group) so it can reach a task while it runs."""

    def __init__(self):
        self._cache = ContextCache()
        self._lock = threading.Lock()
        self._running: int | None = None
        self._stop = threading.Event()
        executors._stop_check = self._stop.is_set

    def pid(self) -> int:
        return os.getpid()

    def stop(self, task_id: int) -> None:
        with self._lock:
            if self._running == task_id:  # not a later task that took its place
                self._stop.set()

    def run(self, task_id: int, spec: ContextSpec, payload_ref: list, fn, args, shared: dict | None = None):
        import ray

        with self._lock:
            self._running = task_id
            self._stop.clear()
        try:
            return run_task(self._cache, spec, lambda: ray.get(payload_ref[0]), fn, args,
                            lambda ref: ray.get(shared[ref.key][0]))
        finally:
            with self._lock:
                self._running = None


def _actor_with_control_group(ray) -> type:
    """`_BakeActor` with `stop` in the "control" concurrency group. Declared on the class rather than
    per call, because Ray Client (``ray://``) refuses a per-call ``concurrency_group`` option; and here
    rather than at import, so this module imports without Ray."""

    class BakeActor(_BakeActor):
        @ray.method(concurrency_group="control")
        def stop(self, task_id: int) -> None:
            super().stop(task_id)

    return BakeActor


@dataclass(eq=False)
class _RayTask:
    task_id: int
    actor: object
    outer: Future
    inner: Future


class RayExecutor:
    """`workers` actors (default: the cluster's CPUs) on the Ray cluster at `address`.

    address: ``"auto"`` (a cluster this machine belongs to), ``"ray://host:10001"`` (a remote one through
    Ray Client) or None (connect to a running local Ray if initialised, else start one). When this executor
    started Ray, `close` shuts it down. An existing cluster with token authentication needs its token
    here (see the module docstring): without it, or with another, this raises `ClusterAuthError`.
    """

    def __init__(self, workers: int | None = None, address: str | None = None, **init_kwargs):
        import ray

        self._ray = ray
        self._owns_ray = False
        if not ray.is_initialized():
            if address not in (None, "local"):  # a Ray started here makes its own token
                require_token(address)
            try:
                ray.init(address=address, **init_kwargs)
            except ray.exceptions.AuthenticationError as exc:
                raise ClusterAuthError(
                    f"the Ray cluster at {address} refused the token from {token_source()}: it is not the "
                    f"token the head was started with, or the head runs without token authentication "
                    f"(then set RAY_AUTH_MODE=disabled here too)") from exc
            self._owns_ray = True
        self.workers = workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
        self._actor_class = ray.remote(num_cpus=1, max_restarts=0, concurrency_groups={"control": 1})(
            _actor_with_control_group(ray))
        self._ids = itertools.count()
        self._closed = False
        self._lock = threading.Lock()
        # Ray runs a finished task's callbacks on its own thread, under Ray Client the one that also
        # answers every call made under `_lock` (`.remote()`, `ray.put`, `ref.future()`): settling there,
        # which takes `_lock`, would deadlock with a submit waiting for that thread. They settle here.
        self._settler = ThreadPoolExecutor(max_workers=1, thread_name_prefix="ray-settle")
        self._payloads: dict[str, object] = {}
        self._shared: OrderedDict[str, object] = OrderedDict()
        self._actors = [self._new_actor() for _ in range(self.workers)]
        self._running: dict[int, list[_RayTask]] = {i: [] for i in range(self.workers)}

    def _new_actor(self):
        actor = self._actor_class.remote()
        return actor, actor.pid.remote()  # resolved when asked: this may run on Ray's callback thread

    def _payload(self, spec: ContextSpec):
        ref = self._payloads.get(spec.key)
        if ref is None:
            ref = self._payloads[spec.key] = self._ray.put(Path(spec.path).read_bytes())
        return ref

    def _shared_refs(self, args) -> dict:
        """{key: [object ref]} of the `Shared` arguments, each put in the object store once (the last
        KEEP_PUT_SHARED kept)."""
        out = {}
        for a in args:
            if isinstance(a, Shared):
                ref = self._shared.pop(a.key, None)
                if ref is None:
                    ref = self._ray.put(Path(a.path).read_bytes())
                self._shared[a.key] = out[a.key] = ref
                while len(self._shared) > KEEP_PUT_SHARED:
                    self._shared.popitem(last=False)
        return {k: [v] for k, v in out.items()}  # in a list: Ray leaves a nested ref for the actor to get

    def submit(self, spec: ContextSpec, fn, *args) -> Future:
        outer: Future = Future()
        outer.set_running_or_notify_cancel()
        with self._lock:
            if self._closed:
                raise ExecutorClosed("the executor is closed")
            slot = min(self._running, key=lambda i: len(self._running[i]))
            actor, _pid = self._actors[slot]
            task_id = next(self._ids)
            ref = actor.run.remote(task_id, spec, [self._payload(spec)], fn, args, self._shared_refs(args))
            task = _RayTask(task_id, actor, outer, ref.future())
            self._running[slot].append(task)
        task.inner.add_done_callback(lambda _inner: self._hand_over(slot, task))
        return outer

    def _hand_over(self, slot: int, task: _RayTask) -> None:
        try:
            self._settler.submit(self._settle, slot, task)
        except RuntimeError:
            pass  # closed: close() has failed every task already

    def _settle(self, slot: int, task: _RayTask) -> None:
        ray_exc = self._ray.exceptions
        with self._lock:
            if task in self._running[slot]:
                self._running[slot].remove(task)
        outer = task.outer
        if outer.done():
            return  # aborted
        try:
            outer.set_result(task.inner.result())
        except ray_exc.RayTaskError as exc:
            cause = exc.cause if isinstance(exc.cause, BaseException) else exc
            outer.set_exception(TaskFailed(type(cause).__name__, str(cause), str(exc)))
        except (ray_exc.RayActorError, ray_exc.WorkerCrashedError, ray_exc.ObjectLostError) as exc:
            self._replace(slot, task.actor)
            outer.set_exception(WorkerLost(f"ray actor died: {type(exc).__name__}: {exc}"))
        except ray_exc.RayError as exc:
            outer.set_exception(WorkerLost(f"{type(exc).__name__}: {exc}"))

    def _replace(self, slot: int, actor) -> None:
        with self._lock:
            if self._closed or self._actors[slot][0] is not actor:
                return  # closed, or already replaced
            self._actors[slot] = self._new_actor()

    def abort(self, futures, grace_s: float = 0.0) -> None:
        """Fail `futures` with `TaskAborted` now; their actors are asked to stop them, and actors still
        running one after `grace_s` are killed and replaced."""
        targets = set(map(id, futures))
        with self._lock:
            if self._closed:
                return  # close() failed every task and took the actors down
            hit = [(slot, t) for slot, ts in self._running.items() for t in ts if id(t.outer) in targets]
        for _slot, task in hit:
            if not task.outer.done():
                task.outer.set_exception(TaskAborted("stopped by abort"))
            task.actor.stop.remote(task.task_id)
        wait([task.inner for _slot, task in hit], timeout=grace_s)
        for slot, task in hit:
            if not task.inner.done():
                self._ray.kill(task.actor, no_restart=True)
                self._replace(slot, task.actor)

    def busy_pids(self) -> list[int]:
        with self._lock:
            refs = [] if self._closed else [self._actors[i][1] for i, fs in self._running.items() if fs]
        return self._ray.get(refs)

    def worker_pids(self) -> list[int]:
        with self._lock:
            refs = [pid for _actor, pid in self._actors]
        return self._ray.get(refs)

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            actors, self._actors = self._actors, []
            pending = [t.outer for ts in self._running.values() for t in ts]
        for f in pending:
            if not f.done():
                f.set_exception(TaskAborted("executor closed"))
        for actor, _pid in actors:
            self._ray.kill(actor, no_restart=True)
        self._settler.shutdown(wait=False)
        if self._owns_ray:
            self._ray.shutdown()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def run_worker(address: str, num_cpus: int | None = None, token_file: Path | None = None) -> None:
    """Join this machine to the Ray cluster at `address` (``host:6379``) and block: `probebake worker`.

    token_file: the cluster's token (`probebake worker --token-file`); it wins over `RAY_AUTH_TOKEN` and
    `RAY_AUTH_TOKEN_PATH` and turns token authentication on. Without it Ray's own lookup applies. With no
    token to be found this raises `ClusterAuthError` before anything starts.

    Replaces the current process with ``ray start --block``, so the container's signals reach Ray."""
    if token_file is not None:
        os.environ.pop(TOKEN_ENV, None)
        os.environ[TOKEN_PATH_ENV] = str(Path(token_file).resolve())
        os.environ.setdefault("RAY_AUTH_MODE", "token")
    require_token(address, option="--token-file")
    argv = [sys.executable, "-m", "ray.scripts.scripts", "start", f"--address={address}", "--block"]
    if num_cpus is not None:
        argv.append(f"--num-cpus={num_cpus}")
    os.execv(sys.executable, argv)
