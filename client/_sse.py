"""Server-sent events: an incremental parser for `text/event-stream` bytes (WHATWG HTML §9.2.6).

The parser is fed byte chunks as they arrive, split anywhere (mid-line, mid-UTF-8 sequence, between
CR and LF), and yields each event once its terminating blank line is seen. An event cut off by a
dropped connection is never yielded: the reconnect with `Last-Event-ID` replays it whole.
"""

from __future__ import annotations

import codecs
from collections.abc import Iterator
from dataclasses import dataclass


@dataclass(frozen=True)
class ServerSentEvent:
    """One dispatched event. `id` is the stream's last event id at dispatch ("" when none was sent);
    `retry` the reconnection delay in milliseconds the server asked for, or None."""

    event: str = "message"
    data: str = ""
    id: str = ""
    retry: int | None = None


class SSEParser:
    """Feed bytes with `feed(chunk)`; it yields the events those bytes complete."""

    def __init__(self) -> None:
        self._decoder = codecs.getincrementaldecoder("utf-8")(errors="replace")
        self._buffer = ""
        self._seen_bytes = False
        self._skip_lf = False
        self._event = ""
        self._data: list[str] = []
        self._last_id = ""
        self._retry: int | None = None

    @property
    def last_event_id(self) -> str:
        return self._last_id

    def feed(self, chunk: bytes) -> Iterator[ServerSentEvent]:
        text = self._decoder.decode(chunk)
        if not self._seen_bytes and text:
            self._seen_bytes = True
            text = text.removeprefix("\ufeff")
        self._buffer += text
        yield from self._drain_lines()

    def _drain_lines(self) -> Iterator[ServerSentEvent]:
        buffer = self._buffer
        start = 0
        if self._skip_lf and buffer:
            # The previous chunk ended in CR; an LF opening this one is the second half of that CRLF.
            self._skip_lf = False
            if buffer[0] == "\n":
                start = 1
        while True:
            cr = buffer.find("\r", start)
            lf = buffer.find("\n", start)
            if cr == -1 and lf == -1:
                break
            if cr != -1 and (lf == -1 or cr < lf):
                end = cr
                if cr == len(buffer) - 1:
                    nxt, self._skip_lf = cr + 1, True
                else:
                    nxt = cr + 2 if buffer[cr + 1] == "\n" else cr + 1
            else:
                end, nxt = lf, lf + 1
            event = self._process_line(buffer[start:end])
            start = nxt
            if event is not None:
                yield event
        self._buffer = buffer[start:]

    def _process_line(self, line: str) -> ServerSentEvent | None:
        if line == "":
            return self._dispatch()
        if line.startswith(":"):
            return None
        name, sep, value = line.partition(":")
        if sep and value.startswith(" "):
            value = value[1:]
        if name == "event":
            self._event = value
        elif name == "data":
            self._data.append(value)
        elif name == "id":
            if "\0" not in value:
                self._last_id = value
        elif name == "retry":
            if value.isascii() and value.isdigit():
                self._retry = int(value)
        return None

    def _dispatch(self) -> ServerSentEvent | None:
        event, data = self._event, self._data
        self._event, self._data = "", []
        if not data:
            return None
        return ServerSentEvent(
            event=event or "message", data="\n".join(data), id=self._last_id, retry=self._retry
        )
