"""Running the service: `serve` (the `probebake serve` command) and `InProcessServer` (a thread)."""

from __future__ import annotations

import os
import socket
import threading
import time
from pathlib import Path
from types import TracebackType

import uvicorn

from service.app import create_app
from service.config import Settings

# an SSE stream the caller left open would otherwise hold the exit forever
GRACEFUL_SHUTDOWN_S = 2.0


def _settings(data_dir: str | Path | None, workers: int | None, **overrides) -> Settings:
    values = dict(overrides)
    if "PROBEBAKE_WARM_WORKERS" not in os.environ:
        values.setdefault("warm_workers", True)  # a service people bake on: workers ready at start
    if data_dir is not None:
        values["data_dir"] = Path(data_dir)
    if workers is not None:
        values["workers"] = workers
    return Settings(**values)


def serve(host: str = "127.0.0.1", port: int = 8000, data_dir: str | Path | None = None,
          workers: int | None = None) -> None:
    """Run the service in the foreground until interrupted; None keeps the `PROBEBAKE_*` setting."""
    uvicorn.run(create_app(_settings(data_dir, workers)), host=host, port=port, log_level="info")


class InProcessServer:
    """The service on 127.0.0.1 at a free port, in a background thread.

        with InProcessServer(data_dir=tmp) as url:
            httpx.get(url + "/healthz")
    """

    def __init__(self, data_dir: str | Path | None = None, workers: int | None = None,
                 settings: Settings | None = None, startup_timeout: float = 30.0):
        self.settings = settings or _settings(data_dir, workers)
        self.startup_timeout = startup_timeout
        self.url = ""
        self._server: uvicorn.Server | None = None
        self._thread: threading.Thread | None = None

    def __enter__(self) -> str:
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
        config = uvicorn.Config(create_app(self.settings), log_level="warning", lifespan="on",
                                timeout_graceful_shutdown=GRACEFUL_SHUTDOWN_S)
        self._server = uvicorn.Server(config)
        self._thread = threading.Thread(target=self._server.run, kwargs={"sockets": [sock]},
                                        name="probebake-service", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + self.startup_timeout
        while not self._server.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError("the in-process service did not start")
            time.sleep(0.02)
        self.url = f"http://127.0.0.1:{port}"
        return self.url

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if self._server is not None:
            self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(timeout=GRACEFUL_SHUTDOWN_S + 10)
