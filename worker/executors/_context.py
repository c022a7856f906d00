"""Worker-side half shared by both executors: the context cache and the call of one task."""

from __future__ import annotations

import hashlib
import os
import time
from collections import OrderedDict
from collections.abc import Callable

from worker.executors import ContextSpec, Outcome

#: Contexts a worker keeps. A service runs one bake per scene at a time per worker, so two lets a
#: second bake start while the last batch of the first finishes, without holding many embree scenes.
KEEP_CONTEXTS = 2


class ContextCache:
    """Contexts built in this worker, by payload content hash, least recently used dropped first."""

    def __init__(self, keep: int = KEEP_CONTEXTS):
        self.keep = keep
        self._contexts: OrderedDict[str, object] = OrderedDict()

    def get(self, spec: ContextSpec, read_payload: Callable[[], bytes]):
        if spec.key in self._contexts:
            self._contexts.move_to_end(spec.key)
            return self._contexts[spec.key]
        payload = read_payload()
        digest = hashlib.sha256(payload).hexdigest()
        if digest != spec.key.removeprefix("sha256:"):
            raise ValueError(f"context payload: content hash {digest} does not match key {spec.key}")
        while len(self._contexts) >= self.keep:
            self._contexts.popitem(last=False)
        context = spec.build(payload)
        self._contexts[spec.key] = context
        return context


def run_task(cache: ContextCache, spec: ContextSpec, read_payload: Callable[[], bytes], fn, args) -> Outcome:
    t0 = time.perf_counter()
    context = cache.get(spec, read_payload)
    t1, started, c1 = time.perf_counter(), time.time(), time.process_time()
    value = fn(context, *args)
    return Outcome(value, time.perf_counter() - t1, t1 - t0, started, os.getpid(), time.process_time() - c1)
