"""The batch result store: one directory of atomic, content-addressed files per bake.

A batch result is an ``.npz`` named ``<stage>-<start>-<stop>-<digest>.npz``, where ``digest`` hashes
(bake key, stage, start, stop): a file of another bake's inputs can never be taken for this one, and the
name alone says which probes it covers, so a restarted bake finds its finished batches by listing the
directory. Files are written to a temporary name, flushed and renamed, so a reader sees a whole file or
none, whatever kills the writer.
"""

from __future__ import annotations

import hashlib
import io
import pickle
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lightprobes.atomic import write_atomic

_BATCH_NAME = re.compile(r"^(?P<stage>[a-z_]+)-(?P<start>\d+)-(?P<stop>\d+)-(?P<digest>[0-9a-f]{20})\.npz$")


@dataclass(frozen=True)
class StoredBatch:
    """A batch result on disk: probes [start, stop) of `stage`."""

    stage: str
    start: int
    stop: int
    path: Path


class BatchStore:
    """Batch results and the prepared probe setup of one bake, under `root`.

    `bake_key` is a hash of everything the results depend on (scene bytes, layout, quality): results
    stored under another key are never read.
    """

    def __init__(self, root: Path, bake_key: str):
        self.root = Path(root)
        self.bake_key = bake_key

    def _digest(self, stage: str, start: int, stop: int) -> str:
        text = f"{self.bake_key}\0{stage}\0{start}\0{stop}"
        return hashlib.sha256(text.encode()).hexdigest()[:20]

    def batch_path(self, stage: str, start: int, stop: int) -> Path:
        return self.root / f"{stage}-{start:08d}-{stop:08d}-{self._digest(stage, start, stop)}.npz"

    def put_batch(self, stage: str, start: int, stop: int, arrays: dict[str, np.ndarray]) -> Path:
        """Store the result of probes [start, stop) of `stage`; returns its path."""
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        path = self.batch_path(stage, start, stop)
        write_atomic(path, buf.getvalue())
        return path

    def load_batch(self, batch: StoredBatch) -> dict[str, np.ndarray]:
        with np.load(batch.path, allow_pickle=False) as z:
            return {name: z[name] for name in z.files}

    def batches(self, stage: str) -> list[StoredBatch]:
        """This bake's stored batches of `stage` that open as a whole npz, ordered by start.

        A file that does not open is removed (it cannot come from a finished rename, but a disk can
        still fail), so that its probes are traced again rather than lost."""
        if not self.root.is_dir():
            return []
        found = []
        for path in self.root.iterdir():
            m = _BATCH_NAME.match(path.name)
            if not m or m["stage"] != stage:
                continue
            start, stop = int(m["start"]), int(m["stop"])
            if m["digest"] != self._digest(stage, start, stop):
                continue
            try:
                with np.load(path, allow_pickle=False) as z:
                    z.files  # noqa: B018  (opening reads the zip directory)
            except (OSError, ValueError):
                path.unlink(missing_ok=True)
                continue
            found.append(StoredBatch(stage, start, stop, path))
        return sorted(found, key=lambda b: (b.start, b.stop))

    def covered(self, stage: str, total: int) -> tuple[np.ndarray, list[StoredBatch]]:
        """Boolean mask (total,) of probes with a stored result, and the batches that cover them
        without overlap (the first found wins where two overlap)."""
        mask = np.zeros(total, dtype=bool)
        chosen = []
        for b in self.batches(stage):
            if b.stop > total or mask[b.start : b.stop].any():
                continue
            mask[b.start : b.stop] = True
            chosen.append(b)
        return mask, chosen

    def object_path(self, name: str) -> Path:
        return self.root / f"{name}-{self._digest(name, 0, 0)}.pkl"

    def put_object(self, name: str, obj) -> None:
        """Store a picklable object (the prepared probe setup, stage timings) under `name`."""
        write_atomic(self.object_path(name), pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL))

    def get_object(self, name: str, default=None):
        path = self.object_path(name)
        try:
            return pickle.loads(path.read_bytes())
        except FileNotFoundError:
            return default
        except (pickle.UnpicklingError, EOFError, AttributeError, ImportError):
            path.unlink(missing_ok=True)  # written by another code version: compute it again
            return default

    def clear(self) -> None:
        """Remove the store's directory and everything in it."""
        shutil.rmtree(self.root, ignore_errors=True)


def gaps(mask: np.ndarray) -> list[tuple[int, int]]:
    """Half-open ranges [start, stop) where `mask` (bool, (n,)) is False, in order."""
    padded = np.concatenate([[True], mask, [True]]).astype(np.int8)
    edges = np.flatnonzero(np.diff(padded))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)]
