"""Worker-side half shared by both executors: the context cache and the call of one task."""

from __future__ import annotations

import hashlib
import os
import pickle
import time
from collections import OrderedDict
from collections.abc import Callable

from worker.executors import ContextSpec, Outcome, Shared

#: Contexts a worker keeps. A service runs one bake per scene at a time per worker, so two lets a
#: second bake start while the last batch of the first finishes, without holding many embree scenes.
KEEP_CONTEXTS = 2
#: Shared arguments a worker keeps (a bake's seed and cache are two, each used by a stage of its own).
KEEP_SHARED = 2


class _Kept:
    """Objects built from payloads checked against their content hash, least recently used dropped first."""

    def __init__(self, keep: int, what: str):
        self.keep, self.what = keep, what
        self._items: OrderedDict[str, object] = OrderedDict()

    def get(self, key: str, read: Callable[[], bytes], build: Callable[[bytes], object]):
        if key in self._items:
            self._items.move_to_end(key)
            return self._items[key]
        payload = read()
        digest = hashlib.sha256(payload).hexdigest()
        if digest != key.removeprefix("sha256:"):
            raise ValueError(f"{self.what}: content hash {digest} does not match key {key}")
        while len(self._items) >= self.keep:
            self._items.popitem(last=False)
        value = self._items[key] = build(payload)
        return value


class ContextCache:
    """Contexts built in this worker, and the objects of `Shared` arguments, by content hash."""

    def __init__(self, keep: int = KEEP_CONTEXTS, keep_shared: int = KEEP_SHARED):
        self._contexts = _Kept(keep, "context payload")
        self._shared = _Kept(keep_shared, "shared argument")

    def get(self, spec: ContextSpec, read_payload: Callable[[], bytes]):
        return self._contexts.get(spec.key, read_payload, spec.build)

    def shared(self, ref: Shared, read: Callable[[Shared], bytes]):
        """The object behind a `Shared` argument, unpickled once."""
        return self._shared.get(ref.key, lambda: read(ref), pickle.loads)


def run_task(cache: ContextCache, spec: ContextSpec, read_payload: Callable[[], bytes], fn, args,
             read_shared: Callable[[Shared], bytes] | None = None) -> Outcome:
    """`fn(context, *args)` with each `Shared` argument replaced by its object (`read_shared` gives a
    reference's bytes; by default its file)."""
    t0 = time.perf_counter()
    context = cache.get(spec, read_payload)
    read_shared = read_shared or (lambda ref: ref.path.read_bytes())
    args = tuple(cache.shared(a, read_shared) if isinstance(a, Shared) else a for a in args)
    t1, started, c1 = time.perf_counter(), time.time(), time.process_time()
    value = fn(context, *args)
    return Outcome(value, time.perf_counter() - t1, t1 - t0, started, os.getpid(), time.process_time() - c1)
