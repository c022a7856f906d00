"""Streaming multipart upload: the `file` part goes to disk as it arrives, cut at the byte limit.

Starlette's own form parser would spool the whole body before the route sees it; here the limit is
checked on every chunk, so an oversized upload costs at most the limit in disk and one chunk in memory.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from python_multipart.exceptions import FormParserError
from python_multipart.multipart import MultipartParser, parse_options_header
from starlette.requests import ClientDisconnect, Request

from service.problems import ProblemError, field_error, limit_error

MAX_FIELD_BYTES = 1 << 20  # the `settings` part is JSON, never large


@dataclass
class Upload:
    """path: the `file` part on disk (the caller removes it); settings: the raw `settings` part."""

    path: Path | None = None
    filename: str | None = None
    size: int = 0
    sha256: str = ""
    settings: bytes | None = None
    unknown_parts: list[str] = field(default_factory=list)


class _Receiver:
    def __init__(self, max_bytes: int, tmp_dir: Path):
        self.max_bytes = max_bytes
        self.tmp_dir = tmp_dir
        self.upload = Upload()
        self._headers: dict[bytes, bytes] = {}
        self._name = b""
        self._value = b""
        self._part: str | None = None
        self._file = None
        self._digest = hashlib.sha256()
        self._field = bytearray()
        self.error: ProblemError | None = None

    def on_part_begin(self) -> None:
        self._headers = {}
        self._part = None

    def on_header_field(self, data: bytes, start: int, end: int) -> None:
        self._name += data[start:end]

    def on_header_value(self, data: bytes, start: int, end: int) -> None:
        self._value += data[start:end]

    def on_header_end(self) -> None:
        self._headers[self._name.lower()] = self._value
        self._name, self._value = b"", b""

    def on_headers_finished(self) -> None:
        _, options = parse_options_header(self._headers.get(b"content-disposition", b""))
        name = options.get(b"name", b"").decode("utf-8", "replace")
        if name == "file":
            if self._file is not None:
                raise _Stop(field_error(422, "validation", "file", "only one file part is accepted"))
            filename = options.get(b"filename")
            self.upload.filename = filename.decode("utf-8", "replace") if filename else ""
            fd, path = tempfile.mkstemp(dir=self.tmp_dir, suffix=".upload")
            self._file = os.fdopen(fd, "wb")
            self.upload.path = Path(path)
        elif name == "settings":
            self._field = bytearray()
        else:
            self.upload.unknown_parts.append(name)
        self._part = name

    def on_part_data(self, data: bytes, start: int, end: int) -> None:
        chunk = data[start:end]
        if self._part == "file":
            self.upload.size += len(chunk)
            if self.upload.size > self.max_bytes:
                raise _Stop(limit_error(413, "max_upload_bytes", self.max_bytes,
                                        f"file: the upload exceeds the limit of {self.max_bytes} bytes",
                                        field="file", kind="payload-too-large"))
            self._digest.update(chunk)
            self._file.write(chunk)
        elif self._part == "settings":
            self._field += chunk
            if len(self._field) > MAX_FIELD_BYTES:
                raise _Stop(limit_error(413, "max_settings_bytes", MAX_FIELD_BYTES,
                                        f"settings: larger than {MAX_FIELD_BYTES} bytes",
                                        field="settings", kind="payload-too-large"))

    def on_part_end(self) -> None:
        if self._part == "file":
            self._file.close()
        elif self._part == "settings":
            self.upload.settings = bytes(self._field)
        self._part = None

    def on_end(self) -> None:
        pass

    def close(self) -> None:
        if self._file is not None and not self._file.closed:
            self._file.close()
        self.upload.sha256 = self._digest.hexdigest()


class _Stop(Exception):
    def __init__(self, problem: ProblemError):
        self.problem = problem


async def receive_upload(request: Request, max_bytes: int, tmp_dir: Path) -> Upload:
    """Parse a `multipart/form-data` request with parts `file` and optional `settings`.

    Raises ProblemError: 415 (not multipart), 413 (over `max_bytes`, by Content-Length or while
    streaming), 400 (malformed multipart), 422 (no file part, or a part of another name).
    """
    content_type, params = parse_options_header(request.headers.get("content-type", ""))
    if content_type != b"multipart/form-data" or b"boundary" not in params:
        raise ProblemError(415, "unsupported-media-type",
                           "the body must be multipart/form-data with a `file` part", field="file")
    length = request.headers.get("content-length")
    if length is not None and length.isdigit() and int(length) > max_bytes + 2 * MAX_FIELD_BYTES:
        raise limit_error(413, "max_upload_bytes", max_bytes,
                          f"file: the request declares {length} bytes, over the limit of {max_bytes}",
                          field="file", kind="payload-too-large")
    receiver = _Receiver(max_bytes, tmp_dir)
    callbacks = {name: getattr(receiver, name) for name in (
        "on_part_begin", "on_part_data", "on_part_end", "on_header_field", "on_header_value",
        "on_header_end", "on_headers_finished", "on_end")}
    parser = MultipartParser(params[b"boundary"], callbacks)
    try:
        async for chunk in request.stream():
            parser.write(chunk)
        parser.finalize()
    except _Stop as stop:
        receiver.close()
        _discard(receiver.upload)
        raise stop.problem from None
    except (FormParserError, ClientDisconnect) as exc:
        receiver.close()
        _discard(receiver.upload)
        raise ProblemError(400, "malformed-body", f"the multipart body is malformed: {exc}",
                           field="body") from None
    receiver.close()
    if receiver.upload.path is None:
        raise field_error(422, "validation", "file", "a `file` part is required")
    if receiver.upload.unknown_parts:
        _discard(receiver.upload)
        name = receiver.upload.unknown_parts[0]
        raise field_error(422, "validation", name or "body", "unknown part (the parts are `file` and `settings`)")
    return receiver.upload


def _discard(upload: Upload) -> None:
    if upload.path is not None:
        upload.path.unlink(missing_ok=True)
