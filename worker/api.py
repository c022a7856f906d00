"""Bake from Python: a scene and a layout in, a `lightprobes.volume.Volume` out.

    volume = bake(scene, layout, Quality.from_request("preview"))
    bake_file("room.glb", layout, quality, "room.lpv")

`bake` runs the task functions of `worker.tasks` in this process, one batch after another: the same
functions, keyed by the same (seed, probe index), as the job graph runs on its workers, so the volume
is bit-identical to one the service bakes.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from lightprobes.layout import Layout
from lightprobes.sampler import layout_grid_metadata
from lightprobes.volume import FLAG_VALID, Volume, write_volume
from worker.quality import Quality
from worker.scene import Scene
from worker.tasks import assemble_volume, bake_metadata, depth_batch, irradiance_batch, prepare_probes

#: Probes per batch: large enough that embree calls are long, small enough for prompt progress.
BATCH_PROBES = 64

ProgressCallback = Callable[[str, int, int], None]


def bake(
    scene: Scene,
    layout: Layout,
    quality: Quality | None = None,
    workers: int = 1,
    on_progress: ProgressCallback | None = None,
    *,
    batch_probes: int = BATCH_PROBES,
    created: str | None = None,
    executor=None,
) -> Volume:
    """Bake `scene` at the probes of `layout`.

    quality     : default `production`; validated here
    workers     : processes to bake with: 1 runs here, in this process; more run the job graph
                  (`worker.graph.run_bake`) on a local pool of that many processes
    on_progress : called as ``on_progress(stage, done, total)`` with stage in prepare, (cache_seed and
                  cache, for the cache estimator,) irradiance, depth, assemble and done/total in probes
    batch_probes: probes per irradiance and depth batch (never changes the result)
    created     : the volume's ``created`` metadata (ISO 8601 UTC); default now. Pin it for byte-identical
                  files.
    executor    : run the job graph on this executor (`worker.executors.make_executor`) instead
    """
    from worker.integrator import BakeContext

    if not isinstance(scene, Scene):
        raise TypeError(f"scene: expected a worker.scene.Scene, got {type(scene).__name__}")
    if not isinstance(layout, Layout):
        raise TypeError(f"layout: expected a lightprobes.layout.Layout, got {type(layout).__name__}")
    quality = Quality.from_request() if quality is None else quality
    if not isinstance(quality, Quality):
        raise TypeError(f"quality: expected a worker.quality.Quality, got {type(quality).__name__}")
    quality.validate()
    if not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers: must be a positive integer, got {workers!r}")
    if not isinstance(batch_probes, int) or batch_probes < 1:
        raise ValueError(f"batch_probes: must be a positive integer, got {batch_probes!r}")
    progress = on_progress or (lambda stage, done, total: None)
    if workers != 1 or executor is not None:
        return _bake_on_graph(scene, layout, quality, workers, executor, progress, created)
    n = layout.probe_count

    progress("prepare", 0, n)
    ctx = BakeContext.from_scene(scene)
    setup = prepare_probes(ctx, layout, quality)
    progress("prepare", n, n)

    # invalid probes are stored as zeros (`assemble_volume`): nothing is traced for them
    is_valid = (setup.flags & FLAG_VALID) != 0
    valid = np.flatnonzero(is_valid)
    cache = None
    if quality.estimator == "cache":  # the graph's cache stages, in one call (worker.cache)
        from worker.cache import build_cache

        cache = build_cache(ctx, setup.positions, is_valid, quality, batch_probes, progress)

    sh, error = np.zeros((n, 9, 3)), np.zeros(n)
    progress("irradiance", 0, len(valid))
    for a in range(0, len(valid), batch_probes):
        sel = valid[a : a + batch_probes]
        irr = irradiance_batch(ctx, setup.positions[sel], sel, quality, cache)
        sh[sel], error[sel] = irr.sh, irr.error
        progress("irradiance", a + len(sel), len(valid))

    r = quality.depth_resolution
    depth = np.zeros((n, r, r, 2), dtype=np.float32)
    progress("depth", 0, len(valid))
    for a in range(0, len(valid), batch_probes):
        sel = valid[a : a + batch_probes]
        depth[sel] = depth_batch(ctx, setup.positions[sel], sel, setup.depth_max[sel], quality).depth
        progress("depth", a + len(sel), len(valid))

    progress("assemble", 0, n)
    metadata = {**bake_metadata(scene.sha256, quality, created), **layout_grid_metadata(layout)}
    volume = assemble_volume(setup, sh, error, depth, metadata)
    progress("assemble", n, n)
    return volume


def _bake_on_graph(scene, layout, quality, workers, executor, progress, created) -> Volume:
    """`bake` through the job graph, in a temporary workdir; raises `worker.graph.BakeFailed`."""
    import tempfile
    import threading

    from lightprobes.volume import read_volume
    from worker.executors import make_executor
    from worker.graph import BakeFailed, BakeRequest, run_bake

    def on_event(event):
        if event.kind in ("stage_started", "progress", "stage_done"):
            progress(event.stage, event.done, event.total)

    with tempfile.TemporaryDirectory(prefix="probebake-") as tmp:
        scene_path = Path(tmp) / "scene.bin"
        scene_path.write_bytes(scene.to_bytes())
        request = BakeRequest(scene_path, layout, quality, {"created": created} if created else {})
        pool = executor or make_executor("local", workers=workers)
        try:
            result = run_bake(request, Path(tmp) / "bake", pool, on_event, threading.Event())
        finally:
            if executor is None:
                pool.close()
        if result.status != "succeeded":
            error = result.error
            raise BakeFailed(
                error["stage"], tuple(error["batch"]) if error["batch"] else None, error["message"]
            )
        return read_volume(result.volume_path)


def bake_file(
    scene_path: str | Path,
    layout: Layout,
    quality: Quality | None,
    out_path: str | Path,
    settings: dict | None = None,
    **options,
) -> Volume:
    """Load the scene file (glb, gltf, obj, zip of obj+mtl, ply; `settings` as DESIGN §4), bake it and
    write the `.lpv` to `out_path`. `options` go to `bake`. Returns the volume written."""
    from worker.loaders import load_scene_file

    volume = bake(load_scene_file(scene_path, settings), layout, quality, **options)
    write_volume(out_path, volume)
    return volume
