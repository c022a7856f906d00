"""Bake progress for people: one tqdm bar per stage in a terminal, plain lines otherwise."""

from __future__ import annotations

import sys
from typing import TextIO

from ._models import BakeEvent

# Outside a terminal a line per batch would flood logs; print each stage at these fractions.
_PLAIN_STEPS = 10


class ProgressDisplay:
    """Feed it a bake's events with `update`; `close` when the stream ends."""

    def __init__(self, stream: TextIO | None = None, tty: bool | None = None):
        self._stream = stream if stream is not None else sys.stderr
        self._tty = self._stream.isatty() if tty is None else tty
        self._bars: dict[str, object] = {}
        self._printed: dict[str, int] = {}
        self._finished = False

    def update(self, event: BakeEvent) -> None:
        if event.event == "progress" and event.stage is not None:
            self._stage(event.stage, event.done or 0, event.total or 0)
        for stage in event.data.get("stages") or []:
            if isinstance(stage, dict) and "name" in stage:
                self._stage(stage["name"], stage.get("done") or 0, stage.get("total") or 0)
        status = event.status
        if status is not None and status.terminal and not self._finished:
            self._finished = True
            self.close()
            self._line(f"bake {status.value}" + (f": {event.data['error']}" if event.data.get("error") else ""))

    def _stage(self, name: str, done: int, total: int) -> None:
        if total <= 0:
            return
        if self._tty:
            self._bar_update(name, done, total)
            return
        step = min(_PLAIN_STEPS, done * _PLAIN_STEPS // total)
        if step > self._printed.get(name, -1) and (done > 0 or name not in self._printed):
            self._printed[name] = step
            self._line(f"{name}: {done}/{total}")

    def _bar_update(self, name: str, done: int, total: int) -> None:
        from tqdm import tqdm

        bar = self._bars.get(name)
        if bar is None:
            bar = tqdm(total=total, desc=name, unit="probe", file=self._stream, position=len(self._bars),
                       leave=True, dynamic_ncols=True)
            self._bars[name] = bar
        bar.total = total
        bar.n = min(done, total)
        bar.refresh()

    def _line(self, text: str) -> None:
        print(text, file=self._stream, flush=True)

    def close(self) -> None:
        for bar in self._bars.values():
            bar.close()
        self._bars.clear()
