"""Runs bakes: one thread each (bounded), the job graph of `worker.graph`, events into the store.

A bake's working directory holds the graph's stored batches, so running it again after a restart
resumes it. Bake threads are daemons and shutting the service down writes nothing for them: a bake
interrupted by a shutdown (or a SIGKILL) keeps its status and stored batches, and the next start
resumes it. Cancelling is the only thing that discards stored batches.
"""

from __future__ import annotations

import json
import logging
import shutil
import threading
from pathlib import Path
from typing import Any

from lightprobes.atomic import write_atomic
from service.artifacts import Artifacts, sha256_file
from service.config import Settings
from service.events import EventHub
from service.layouts import build_layout
from service.models import LayoutSpec
from service.store import BakeRow, BakeStatus, Store

log = logging.getLogger("probebake.service")

STAGE_EVENTS = ("stage_started", "progress", "stage_done")


def _import_bake_modules() -> None:
    """What the first bake's thread would import (the graph, the tasks' metadata and assembly): done
    while the service waits for it instead."""
    import worker.graph  # noqa: F401
    import worker.tasks  # noqa: F401


class BakeRunner:
    def __init__(self, settings: Settings, store: Store, artifacts: Artifacts, hub: EventHub):
        self.settings = settings
        self.store = store
        self.artifacts = artifacts
        self.hub = hub
        self.bakes_dir = Path(settings.data_dir) / "bakes"
        self.bakes_dir.mkdir(parents=True, exist_ok=True)
        self._slots = threading.BoundedSemaphore(settings.bake_threads)
        self._lock = threading.Lock()
        self._stop: dict[str, threading.Event] = {}
        self._cancelled: set[str] = set()
        self._shutting_down = False
        self._executor: Any = None
        if settings.warm_workers:
            if settings.executor == "local":
                self.executor()  # the pool starts now and loads its kernels before the first bake comes
            threading.Thread(target=_import_bake_modules, name="probebake-preload", daemon=True).start()

    def workdir(self, bake_id: str) -> Path:
        return self.bakes_dir / bake_id

    def set_base(self, bake_id: str, base_id: str) -> None:
        """Record the base of an incremental bake in its workdir (read when it runs, or resumes)."""
        write_atomic(self.workdir(bake_id) / "base.json", json.dumps({"base": base_id}).encode())

    def base_of(self, bake_id: str) -> str | None:
        try:
            return json.loads((self.workdir(bake_id) / "base.json").read_bytes())["base"]
        except FileNotFoundError:
            return None

    def executor(self) -> Any:
        with self._lock:
            if self._shutting_down:
                raise RuntimeError("the service is shutting down")
            if self._executor is None:
                from worker.executors import make_executor

                self._executor = make_executor(self.settings.executor, self.settings.workers,
                                               self.settings.ray_address, warm=self.settings.warm_workers)
            return self._executor

    def submit(self, bake_id: str) -> None:
        with self._lock:
            if bake_id in self._stop or self._shutting_down:
                return
            self._stop[bake_id] = threading.Event()
        threading.Thread(target=self._run_guarded, args=(bake_id,), name=f"bake-{bake_id}",
                         daemon=True).start()

    def resume_unfinished(self) -> list[str]:
        """Restart every bake a previous process left queued or running; finish cancelling ones."""
        resumed = []
        for bake in self.store.unfinished_bakes():
            if bake.status is BakeStatus.CANCELLING:
                self._finish(bake.id, BakeStatus.CANCELLED)
            else:
                self.submit(bake.id)
                resumed.append(bake.id)
        return resumed

    def cancel(self, bake: BakeRow) -> BakeRow:
        """Idempotent: a terminal bake is returned unchanged."""
        if bake.status.terminal:
            return bake
        with self._lock:
            self._cancelled.add(bake.id)
            stop = self._stop.get(bake.id)
        if bake.status is BakeStatus.QUEUED:
            self._finish(bake.id, BakeStatus.CANCELLED)
        elif self.store.set_status(bake.id, BakeStatus.CANCELLING) is not None:
            self.hub.notify()
        if stop is not None:
            stop.set()
        return self.store.bake(bake.id)

    def shutdown(self) -> None:
        """Stop recording anything for running bakes, then stop the workers (they resume next start)."""
        with self._lock:
            self._shutting_down = True
            executor, self._executor = self._executor, None
        if executor is not None:
            executor.close()

    # ---- one bake, on its thread ---------------------------------------------------------------------

    def _run_guarded(self, bake_id: str) -> None:
        try:
            with self._slots:
                self._run(bake_id)
        except Exception as exc:  # the bake fails, the service goes on
            log.exception("bake %s failed", bake_id)
            if not self._shutting_down:
                self._finish(bake_id, BakeStatus.FAILED, error=f"{type(exc).__name__}: {exc}")
        finally:
            with self._lock:
                self._stop.pop(bake_id, None)

    def _run(self, bake_id: str) -> None:
        from worker.graph import BakeRequest, BaseBake, run_bake
        from worker.quality import Quality

        stop = self._stop[bake_id]
        bake = self.store.bake(bake_id)
        if bake is None or bake.status.terminal:
            return
        if stop.is_set():
            self._after_stop(bake_id)
            return
        if self.store.set_status(bake_id, BakeStatus.RUNNING) is not None:
            self.hub.notify()
        elif self.store.bake(bake_id).status.terminal:
            return  # cancelled while it waited for a slot
        layout = build_layout(LayoutSpec.model_validate(self.store.layout_body(bake.layout)),
                              self.settings.max_probes,
                              scene_path=lambda sid: self.artifacts.path(sid.removeprefix("sha256:")))
        base = None
        base_id = self.base_of(bake_id)
        if base_id is not None and (base_row := self.store.bake(base_id)) is not None:
            base = BaseBake(base_id, self.artifacts.path(base_row.scene.removeprefix("sha256:")),
                            self.workdir(base_id))
        request = BakeRequest(scene_path=self.artifacts.path(bake.scene.removeprefix("sha256:")),
                              layout=layout, quality=Quality(**bake.quality), base=base)
        workdir = self.workdir(bake_id)
        workdir.mkdir(parents=True, exist_ok=True)

        def on_event(event: Any) -> None:
            if event.kind in STAGE_EVENTS and event.stage and not self._shutting_down:
                self.store.record_progress(bake_id, event.stage, event.done, event.total, event.message)
                self.hub.notify()

        result = run_bake(request, workdir, self.executor(), on_event, stop)
        if result.status == "cancelled":
            self._after_stop(bake_id)
        elif result.status == "interrupted":
            return  # the executor closed under it (shutdown): batches are kept and the next start resumes it
        elif result.status == "succeeded":
            sha = result.volume_sha256 or sha256_file(result.volume_path)
            self._finish(bake_id, BakeStatus.SUCCEEDED, volume_sha256=sha)
        else:
            error = result.error or {}
            self._finish(bake_id, BakeStatus.FAILED, error=str(error.get("message") or "the bake failed"),
                         event={"stage": error.get("stage"), "batch": error.get("batch")})

    def _after_stop(self, bake_id: str) -> None:
        with self._lock:
            cancelled = bake_id in self._cancelled
        if cancelled:
            self._finish(bake_id, BakeStatus.CANCELLED)
        # else: interrupted by shutdown; the status stays and the next start resumes it

    def _finish(self, bake_id: str, status: BakeStatus, error: str | None = None,
                volume_sha256: str | None = None, event: dict[str, Any] | None = None) -> None:
        if self._shutting_down and status is not BakeStatus.CANCELLED:
            return  # the workers were stopped under the bake: it resumes at the next start
        if self.store.set_status(bake_id, status, error=error, volume_sha256=volume_sha256,
                                 event=event) is not None:
            self.hub.notify()
        if status is BakeStatus.CANCELLED:
            shutil.rmtree(self.workdir(bake_id), ignore_errors=True)

