"""The synchronous client and its `Bake` handle. `_async.py` mirrors this file method for method."""

from __future__ import annotations

import time
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx

from . import _base
from ._base import ClientConfig, EventCursor, PartialFile, backoff_delay, is_idempotent, parse
from ._errors import TransportError, problem_error
from ._models import (
    BakeEvent,
    BakeState,
    BakeStatus,
    Layout,
    SampleResult,
    Scene,
    TextureInfo,
    parse_manifest,
)
from ._progress import ProgressDisplay
from ._sse import SSEParser


@dataclass(frozen=True)
class Download:
    """Where `Bake.download` put the files: the volume, each texture by name, the manifest, the report."""

    volume: Path
    textures: dict[str, Path]
    manifest: Path
    report: Path


class Client:
    """A probebake service at `base_url` (e.g. ``"http://127.0.0.1:8000"``).

    token   : bearer token when the service has tenants (DESIGN §7)
    timeout : seconds per request (or an `httpx.Timeout`)
    retries : extra attempts after a timeout or connection failure, for idempotent requests only
    reconnect_timeout : seconds an event stream keeps reconnecting without receiving anything
    """

    def __init__(self, base_url: str, token: str | None = None, timeout: float | httpx.Timeout =
                 _base.DEFAULT_TIMEOUT, *, retries: int = _base.DEFAULT_RETRIES,
                 reconnect_timeout: float = _base.DEFAULT_RECONNECT_TIMEOUT,
                 transport: httpx.BaseTransport | None = None):
        self._config = ClientConfig(base_url, token, timeout, retries, reconnect_timeout)
        self._http = httpx.Client(base_url=self._config.base_url, headers=self._config.headers(),
                                  timeout=self._config.timeout, transport=transport)

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    # Resources

    def upload_scene(self, scene: str | Path | bytes, settings: Mapping[str, Any] | str | Path | None = None,
                     filename: str | None = None) -> Scene:
        """Upload a scene file or folder (an .obj goes zipped with its MTL and textures)."""
        response = self._request("POST", "/v1/scenes", **self._config.upload_parts(scene, settings, filename))
        return parse(response, Scene)

    def get_scene(self, scene: Scene | str) -> Scene:
        return parse(self._request("GET", f"/v1/scenes/{_base.scene_id(scene)}"), Scene)

    def delete_scene(self, scene: Scene | str) -> None:
        _base.raise_for_problem(self._request("DELETE", f"/v1/scenes/{_base.scene_id(scene)}"))

    def create_layout(self, grid: Mapping[str, Any] | None = None,
                      points: Sequence[Sequence[float]] | None = None,
                      remove: Sequence[int] | None = None, auto: Mapping[str, Any] | None = None,
                      scene: Scene | str | None = None) -> Layout:
        """A probe layout: `grid={"min", "max", "resolution" or "spacing"}`, explicit points, removals, and
        `auto={"bounds", "min_spacing", "max_spacing", "max_probes", "target_error", "seed"}` (placement by
        geometry in `scene`, and by lighting error with `target_error`: `Layout.placement` reports it;
        docs/placement.md)."""
        response = self._request("POST", "/v1/layouts", json=_base.layout_body(grid, points, remove, auto, scene))
        return parse(response, Layout)

    def bake(self, scene: Scene | str, layout: Layout | str | Mapping[str, Any],
             quality: str | Mapping[str, Any] | None = None, *, rays_per_probe: int | None = None,
             max_bounces: int | None = None, depth_resolution: int | None = None,
             target_error: float | None = None, seed: int | None = None,
             idempotency_key: str | None = None, base: Bake | str | None = None) -> Bake:
        """Start a bake; `quality` is a preset name or a mapping, the keywords override its fields.
        `base`: a succeeded bake (or its id) of an earlier version of the scene, whose probes the edit
        cannot reach keep their results (docs/incremental.md)."""
        overrides = {"rays_per_probe": rays_per_probe, "max_bounces": max_bounces,
                     "depth_resolution": depth_resolution, "target_error": target_error, "seed": seed}
        request = self._config.bake_request(scene, layout, quality, overrides, idempotency_key, base)
        return Bake(self, parse(self._request("POST", "/v1/bakes", **request), BakeState))

    def get_bake(self, bake: Bake | str) -> Bake:
        return Bake(self, self._bake_state(bake))

    def list_bakes(self, status: BakeStatus | str | None = None, limit: int = 100) -> list[Bake]:
        """The caller's bakes, newest first; `status` keeps those in that state."""
        response = self._request("GET", "/v1/bakes", params=_base.list_params(status, limit))
        _base.raise_for_problem(response)
        body = response.json()
        items = body.get("bakes", body.get("items", [])) if isinstance(body, dict) else body
        return [Bake(self, BakeState.model_validate(item)) for item in items]

    def cancel(self, bake: Bake | str) -> Bake:
        """Ask the service to stop a bake (idempotent: cancelling a finished bake changes nothing)."""
        bake_id = _bake_id(bake)
        # DESIGN §4 makes cancel idempotent, so it is retried like a GET.
        response = self._request("POST", f"/v1/bakes/{bake_id}/cancel", idempotent=True)
        return Bake(self, parse(response, BakeState))

    def events(self, last_event_id: int | None = None) -> Iterator[BakeEvent]:
        """Every event of every bake of the caller, as they happen (`GET /v1/events`); never ends by itself.

        `event.id` is the stream's cursor and `event.bake_id` / `event.seq` say whose event it is. Without
        `last_event_id` the stream starts with the next event after the first connection opened (the
        service names that cursor in a header); `last_event_id=0` replays all that are stored. A dropped
        connection is survived as in `Bake.events`, resuming after the last id seen.
        """
        return self._follow("/v1/events", EventCursor(last_id=last_event_id, ends_at_done=False),
                            "the event stream")

    # Transport

    def _bake_state(self, bake: Bake | str) -> BakeState:
        return parse(self._request("GET", f"/v1/bakes/{_bake_id(bake)}"), BakeState)

    def _request(self, method: str, url: str, idempotent: bool = False, **kwargs: Any) -> httpx.Response:
        request = self._http.build_request(method, url, **kwargs)
        attempts = 1 + (self._config.retries if idempotent or is_idempotent(request) else 0)
        for attempt in range(1, attempts + 1):
            try:
                return self._http.send(request)
            except _base.RETRYABLE_ERRORS as exc:
                if attempt == attempts:
                    raise TransportError(f"{method} {url}: {exc!r}") from exc
                time.sleep(backoff_delay(attempt))
        raise AssertionError("unreachable")

    def _follow(self, url: str, cursor: EventCursor, what: str) -> Iterator[BakeEvent]:
        """The events of the SSE stream at `url` through `cursor`, reconnecting with `Last-Event-ID`
        until the cursor is finished (or the service stays silent for `reconnect_timeout`)."""
        config = self._config
        timeout = httpx.Timeout(config.timeout.connect or _base.DEFAULT_TIMEOUT, read=_base.STREAM_READ_TIMEOUT)
        attempt = 0
        quiet_since = time.monotonic()
        while not cursor.finished:
            try:
                with self._stream("GET", url, cursor.headers(), timeout) as response:
                    if response.status_code >= 400:
                        response.read()
                        if response.status_code < 500:
                            raise problem_error(response)
                    else:
                        cursor.opened(response.headers)
                        parser = SSEParser()
                        for chunk in response.iter_bytes():
                            # Pings count as signs of life: only a silent service makes the reader give up.
                            quiet_since = time.monotonic()
                            for sse in parser.feed(chunk):
                                event = cursor.accept(sse)
                                if event is not None:
                                    attempt = 0
                                    yield event
                                if cursor.finished:
                                    return
            except _base.RETRYABLE_ERRORS:
                pass
            if time.monotonic() - quiet_since > config.reconnect_timeout:
                raise TransportError(f"{what}: no answer for {config.reconnect_timeout:.0f} s "
                                     f"(last id {cursor.last_id})")
            attempt += 1
            time.sleep(backoff_delay(attempt, cursor.retry_ms))

    @contextmanager
    def _stream(self, method: str, url: str, headers: dict[str, str],
                timeout: httpx.Timeout | None = None) -> Iterator[httpx.Response]:
        request = self._http.build_request(method, url, headers=headers, timeout=timeout or self._config.timeout)
        response = self._http.send(request, stream=True)
        try:
            yield response
        finally:
            response.close()


class Bake:
    """A bake on the service. `state` is the status last seen; `refresh()` fetches it again."""

    def __init__(self, client: Client, state: BakeState):
        self._client = client
        self.state = state

    def __repr__(self) -> str:
        return f"Bake({self.id!r}, status={self.state.status.value!r})"

    @property
    def id(self) -> str:
        return self.state.id

    def refresh(self) -> BakeState:
        self.state = self._client._bake_state(self.id)
        return self.state

    def cancel(self) -> BakeState:
        self.state = self._client.cancel(self.id).state
        return self.state

    def events(self, last_event_id: int | None = None) -> Iterator[BakeEvent]:
        """The bake's events from the start (or after `last_event_id`) until `done`, each id once.

        A dropped connection or a restarting service is survived: the stream is reopened with
        `Last-Event-ID` and continues where it stopped.
        """
        return self._client._follow(f"/v1/bakes/{self.id}/events", EventCursor(last_id=last_event_id),
                                    f"events of bake {self.id}")

    def wait(self, progress: bool = True, stream: Any = None) -> BakeState:
        """Follow the events until the bake ends; its final state, or BakeFailedError/BakeCancelledError.

        With `progress`, a bar per stage (a terminal) or plain lines (otherwise) go to `stream`
        (standard error by default).
        """
        display = ProgressDisplay(stream) if progress else None
        try:
            for event in self.events():
                if display is not None:
                    display.update(event)
        finally:
            if display is not None:
                display.close()
        return _base.outcome(self.refresh())

    def sample(self, points: Sequence[Sequence[float]], normals: Sequence[Sequence[float]]) -> SampleResult:
        """Irradiance at `points` for surface `normals`, from the baked volume on the service."""
        body = {"points": _base._plain(points), "normals": _base._plain(normals)}
        return parse(self._client._request("POST", f"/v1/bakes/{self.id}/sample", json=body), SampleResult)

    def report(self) -> dict[str, Any]:
        response = self._client._request("GET", f"/v1/bakes/{self.id}/report")
        _base.raise_for_problem(response)
        return response.json()

    def textures(self) -> list[TextureInfo]:
        response = self._client._request("GET", f"/v1/bakes/{self.id}/textures")
        _base.raise_for_problem(response)
        return parse_manifest(response.json())

    def download_volume(self, path: str | Path) -> Path:
        """The `.lpv` file to `path`, resuming a `path.part` left by an interrupted download."""
        return self._fetch(f"/v1/bakes/{self.id}/volume", PartialFile(Path(path)))

    def download(self, directory: str | Path, volume_name: str = "volume.lpv") -> Download:
        """The volume, every texture (`textures/<name>.bin` + `manifest.json`) and `report.json`,
        each verified against its sha256."""
        directory = Path(directory)
        volume = self.download_volume(directory / volume_name)
        textures = self.download_textures(directory / "textures")
        report = self.report()
        return Download(volume, textures, directory / "textures" / _base.MANIFEST_NAME,
                        _base.write_json(directory / "report.json", report))

    def download_textures(self, directory: str | Path) -> dict[str, Path]:
        """Every GPU texture to `<directory>/<name>.bin`, each verified against the manifest's sha256,
        and the manifest itself to `<directory>/manifest.json`; the texture files by name."""
        directory = Path(directory)
        manifest = self.textures()
        textures = {
            info.name: self._fetch(f"/v1/bakes/{self.id}/textures/{info.name}",
                                   PartialFile(directory / f"{info.name}.bin", info.sha256))
            for info in manifest
        }
        _base.write_json(directory / _base.MANIFEST_NAME, [info.model_dump() for info in manifest])
        return textures

    def _fetch(self, url: str, target: PartialFile) -> Path:
        if target.already_complete():
            return target.path
        attempts = 1 + self._client._config.retries
        for attempt in range(1, attempts + 1):
            try:
                with self._client._stream("GET", url, target.request_headers()) as response:
                    if response.status_code == 416:
                        # The part is longer than the file: it is not a prefix of it, start over.
                        response.read()
                        target.part.unlink(missing_ok=True)
                        target = PartialFile(target.path, target.expected_sha256)
                        continue
                    if response.status_code >= 400:
                        response.read()
                    target.start(response)
                    try:
                        for chunk in response.iter_raw():
                            target.write(chunk)
                    finally:
                        target.abort()
                return target.finish()
            except _base.RETRYABLE_ERRORS as exc:
                if attempt == attempts:
                    raise TransportError(f"GET {url}: {exc!r} (kept {target.offset} bytes in {target.part})") \
                        from exc
                # A fresh PartialFile re-reads the part, so the next attempt asks for the rest only.
                target = PartialFile(target.path, target.expected_sha256)
                time.sleep(backoff_delay(attempt))
        raise AssertionError("unreachable")


def _bake_id(bake: Bake | str) -> str:
    return bake.id if isinstance(bake, Bake) else str(bake)
