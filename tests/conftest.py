"""Shared fixtures: the service in-process (TestClient) and live (uvicorn in a subprocess)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import pytest

ROOT = Path(__file__).resolve().parent.parent

# A 1 × 1 floor quad under the sky: two triangles, enough for the loader and a fast bake.
FLOOR_OBJ = b"""o floor
v -1 0 -1
v 1 0 -1
v 1 0 1
v -1 0 1
f 1 3 2
f 1 4 3
"""
UNIFORM_SKY = '{"sky": {"type": "uniform", "radiance": [1, 1, 1]}}'
SMALL_GRID = {"grid": {"min": [-0.5, 0.1, -0.5], "max": [0.5, 0.6, 0.5], "resolution": [1, 1, 1]}}
FAST_QUALITY = {"preset": "preview", "rays_per_probe": 64, "depth_resolution": 4}


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """Under .ci/run (which installs Ray, Chromium and glslang first) a test skipped for want of a tool
    fails instead: a skip there means an install step broke, and it would otherwise pass unseen."""
    outcome = yield
    report = outcome.get_result()
    if report.skipped and os.environ.get("PROBEBAKE_CI_ALONE") and not hasattr(report, "wasxfail"):
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
        report.outcome = "failed"
        report.longrepr = f"skipped under .ci/run, where nothing may be: {reason}"


def service_settings(data_dir: Path, **overrides):
    from service.config import Settings

    values = {"data_dir": data_dir, "workers": 1, "sse_ping_seconds": 0.5, "tokens": {}}
    values.update(overrides)
    return Settings(**values)


@pytest.fixture
def make_client(tmp_path: Path) -> Iterator[Callable[..., object]]:
    """make_client(**settings) -> a started TestClient on a fresh data dir (settings as `Settings` fields)."""
    from fastapi.testclient import TestClient

    from service.app import create_app

    clients = []

    def make(**overrides):
        data_dir = overrides.pop("data_dir", tmp_path / f"data{len(clients)}")
        client = TestClient(create_app(service_settings(data_dir, **overrides)), raise_server_exceptions=False)
        client.__enter__()
        clients.append(client)
        return client

    yield make
    for client in clients:
        client.__exit__(None, None, None)


@pytest.fixture
def client(make_client):
    return make_client()


TERMINAL = ("succeeded", "failed", "cancelled")


def wait_for_terminal(client, bake_id: str, timeout: float = 60.0, poll: float = 0.05) -> dict:
    """Poll `GET /v1/bakes/{id}` on `client` (a TestClient or an httpx.Client with a base_url) until the
    bake ends; its final status."""
    deadline = time.monotonic() + timeout
    status = None
    while time.monotonic() < deadline:
        status = client.get(f"/v1/bakes/{bake_id}").json()
        if status["status"] in TERMINAL:
            return status
        time.sleep(poll)
    raise AssertionError(f"bake {bake_id} did not finish in {timeout} s: {status}")


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class LiveService:
    """`python -m uvicorn` on 127.0.0.1 at a free port, its data dir kept across `kill` + `start`."""

    def __init__(self, data_dir: Path, env: dict[str, str]):
        self.data_dir = data_dir
        self.env = env
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.process: subprocess.Popen | None = None
        self.log = data_dir.parent / "service.log"

    def start(self, timeout: float = 60.0) -> None:
        env = {**os.environ, **self.env, "PROBEBAKE_DATA_DIR": str(self.data_dir)}
        with open(self.log, "ab") as log:
            self.process = subprocess.Popen(
                [sys.executable, "-m", "uvicorn", "service.app:create_app", "--factory", "--host", "127.0.0.1",
                 "--port", str(self.port), "--log-level", "warning"],
                cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"the service exited with {self.process.returncode}:\n{self.log.read_text()}")
            try:
                if httpx.get(self.url + "/healthz", timeout=1).status_code == 200:
                    return
            except httpx.TransportError:
                time.sleep(0.1)
        raise RuntimeError("the service did not become healthy")

    def kill(self) -> None:
        """SIGKILL: no shutdown code runs, as in a crash."""
        if self.process is not None and self.process.poll() is None:
            os.kill(self.process.pid, signal.SIGKILL)
            self.process.wait(10)

    def stop(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(15)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(10)


@pytest.fixture
def live_service(tmp_path: Path) -> Iterator[Callable[..., LiveService]]:
    """live_service(**env) -> a started LiveService; env holds `PROBEBAKE_*` values."""
    services: list[LiveService] = []

    def start(**env: str) -> LiveService:
        base = {"PROBEBAKE_WORKERS": "1", "PROBEBAKE_SSE_PING_SECONDS": "0.5", "PROBEBAKE_TOKENS": ""}
        service = LiveService(tmp_path / f"live{len(services)}", {**base, **env})
        services.append(service)
        service.start()
        return service

    yield start
    for service in services:
        service.stop()


def sse_events(lines: Iterator[str]) -> Iterator[dict]:
    """Parse `text/event-stream` lines into {event, id, data, comment} (the WHATWG rules the tests need)."""
    event: dict = {}
    for line in lines:
        if line == "":
            if event:
                yield event
            event = {}
            continue
        name, _, value = line.partition(":")
        value = value.removeprefix(" ")
        if name == "":
            event["comment"] = value
        elif name == "data":
            event["data"] = event["data"] + "\n" + value if "data" in event else value
        else:
            event[name] = value
    if event:
        yield event


# ---- the browser tiers' shared fixtures (browser_support imports playwright only when a test asks) ----


@pytest.fixture
def browser():
    from browser_support import open_browser

    yield from open_browser()


@pytest.fixture
def cornell_zip(tmp_path):
    from browser_support import cornell_zip_in

    return cornell_zip_in(tmp_path)
