"""A service in this process, on a free port of 127.0.0.1, for `probebake bake` without `--url` and
`probebake demo`. Imports the service (FastAPI, the bake engine) only when called."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

# Seconds to wait for uvicorn to bind its socket.
_START_TIMEOUT = 60.0


@contextmanager
def running_service(data_dir: Path | None = None, workers: int | None = None) -> Iterator[str]:
    """The base URL of a service that runs while the block runs, on the embedded defaults
    (SQLite and files under `data_dir`, default `./.probebake`; a local pool of `workers`)."""
    import uvicorn

    from service.app import create_app
    from service.config import Settings

    overrides: dict[str, object] = {}
    if data_dir is not None:
        overrides["data_dir"] = Path(data_dir)
    if workers is not None:
        overrides["workers"] = workers
    app = create_app(Settings(**overrides))
    config = uvicorn.Config(app, host="127.0.0.1", port=0, log_level="warning", lifespan="on")
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, name="probebake-service", daemon=True)
    thread.start()
    deadline = time.monotonic() + _START_TIMEOUT
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError("the in-process service did not start")
        time.sleep(0.02)
    port = server.servers[0].sockets[0].getsockname()[1]
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout=30)
