"""Wake-ups for SSE streams: bake threads append to the store, then `notify()` every waiting stream.

The store is the only source of events; a wake-up just says "read again", so none can be lost.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Iterator
from contextlib import contextmanager


class Subscription:
    def __init__(self, loop: asyncio.AbstractEventLoop):
        self.loop = loop
        self.flag = asyncio.Event()

    async def wait(self, timeout: float) -> bool:
        """True when woken, False on timeout. Clears the flag, so a wake-up before the wait still counts."""
        try:
            await asyncio.wait_for(self.flag.wait(), timeout)
        except TimeoutError:
            return False
        self.flag.clear()
        return True


class EventHub:
    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._subs: set[Subscription] = set()

    @contextmanager
    def subscribe(self) -> Iterator[Subscription]:
        sub = Subscription(asyncio.get_running_loop())
        with self._lock:
            self._subs.add(sub)
        try:
            yield sub
        finally:
            with self._lock:
                self._subs.discard(sub)

    def notify(self) -> None:
        """Callable from any thread. One hand-over per event loop (a self-pipe write each), not per stream."""
        with self._lock:
            loops = {sub.loop for sub in self._subs}
        for loop in loops:
            try:
                loop.call_soon_threadsafe(self._wake, loop)
            except RuntimeError:  # that loop is closed
                pass

    def _wake(self, loop: asyncio.AbstractEventLoop) -> None:
        with self._lock:
            subs = [sub for sub in self._subs if sub.loop is loop]
        for sub in subs:
            sub.flag.set()
