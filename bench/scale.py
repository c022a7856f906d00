"""Memory and scale of a bake through the job graph (issue 14): probes/s and peak resident memory per
worker and of the process that runs the graph, for bakes of about 1k, 10k and 100k probes in a scene of
over a million triangles.

    nice -n 10 .venv/bin/python bench/scale.py [--probes 1000 10000 100000] [--rays 128] [--plot-only]

Scene: the Dabrovic Sponza (examples/sponza, when its model is there) with every triangle split into
16 (two midpoint subdivisions: the same surfaces, 16× the triangles), lit by its sun and sky; without
the model, bench/scaling.py's 1.3M-triangle sphere. Layouts: grids over the scene's bounds (inset 2%),
cells close to cubes, so many probes land in walls and columns and are relocated or invalidated, as in
a user's first grid. Quality: the draft preset at a fixed `--rays` (128) rays per probe (draft's
bounces and Russian roulette, depth maps at R = 12), so that the 100k bake takes minutes on 2 cores.

Each size runs in a fresh child process, so each peak is that bake's alone: the child calls
`worker.graph.run_bake` with a `LocalExecutor` of 2 workers, as the service does, and reads /proc
VmHWM (peak resident set) of each worker at the end of the bake, and its own (the graph, the assembly,
the files). Also recorded: stage seconds, the mesh and lookup build times (rebuilt in the child after the
bake from the bake's own probes.npz), volume and texture bytes, the depth atlas size against the 4096
texel limit. Writes bench/results/scale.json and scale.png; --plot-only redraws the figure from the JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
SPONZA = ROOT / "examples" / "sponza"
WORKERS = 2
#: Bakes up to this size run a second time on the same pool (context built, code compiled).
WARM_REPEAT_PROBES = 20_000
MIB = 2**20


def subdivide(vertices: np.ndarray, faces: np.ndarray, corner_uv: np.ndarray | None = None):
    """Split each triangle into four at its edge midpoints: (vertices, faces, parent face of each new
    face, corner uv or None). Vertices are shared again afterwards (a midpoint is computed from the
    same two endpoints on both sides of an edge, so equal bits), so the mesh stays watertight."""
    c = vertices[faces]  # (F, 3, 3)
    m01, m12, m20 = (c[:, 0] + c[:, 1]) / 2, (c[:, 1] + c[:, 2]) / 2, (c[:, 2] + c[:, 0]) / 2
    quads = [(c[:, 0], m01, m20), (m01, c[:, 1], m12), (m20, m12, c[:, 2]), (m01, m12, m20)]
    corners = np.stack([np.stack(t, axis=1) for t in quads], axis=1).reshape(-1, 3, 3)
    uv = None
    if corner_uv is not None:
        u = corner_uv
        h01, h12, h20 = (u[:, 0] + u[:, 1]) / 2, (u[:, 1] + u[:, 2]) / 2, (u[:, 2] + u[:, 0]) / 2
        tris = [(u[:, 0], h01, h20), (h01, u[:, 1], h12), (h20, h12, u[:, 2]), (h01, h12, h20)]
        uv = np.stack([np.stack(t, axis=1) for t in tris], axis=1).reshape(-1, 3, 2).astype(np.float32)
    unique, inverse = np.unique(corners.reshape(-1, 3), axis=0, return_inverse=True)
    parent = np.repeat(np.arange(len(faces)), 4)
    return unique, inverse.reshape(-1, 3).astype(np.int32), parent, uv


def big_scene(levels: int = 2):
    """(scene, name, seconds to build it): Sponza subdivided `levels` times, or the 1.3M sphere."""
    from worker.loaders import load_scene_file

    t0 = time.perf_counter()
    obj = SPONZA / "model" / "sponza.obj"
    if not obj.is_file():
        from scaling import sphere_scene

        print(f"{obj} is missing (examples/sponza/README.md): using the subdivided sphere")
        return sphere_scene(), "icosphere (8 subdivisions)", time.perf_counter() - t0
    scene = load_scene_file(obj, json.loads((SPONZA / "settings.json").read_text()))
    loaded = time.perf_counter() - t0
    vertices, faces, parent, uv = scene.vertices, scene.faces, np.arange(scene.triangle_count), scene.face_uv
    for _ in range(levels):
        vertices, faces, step, uv = subdivide(vertices, faces, uv)
        parent = parent[step]
    scene = dataclasses.replace(scene, vertices=vertices, faces=faces, face_material=scene.face_material[parent],
                                face_uv=uv)
    print(f"Sponza read in {loaded:.2f} s, subdivided {levels}x to {scene.triangle_count:,} triangles "
          f"in {time.perf_counter() - t0 - loaded:.2f} s")
    return scene, f"Dabrovic Sponza, each triangle split into {4 ** levels}", time.perf_counter() - t0


def scale_grid(bounds: np.ndarray, probes: int):
    """A grid of about `probes` probes over `bounds` inset by 2%, cells close to cubes."""
    from lightprobes.layout import grid

    lo, hi = bounds[0], bounds[1]
    inset = 0.02 * (hi - lo)
    lo, hi = lo + inset, hi - inset
    extent = hi - lo
    h = (np.prod(extent) / probes) ** (1 / 3)
    per_axis = np.maximum(2, np.round(extent / h).astype(int))
    return grid(lo, hi, resolution=tuple(int(n - 1) for n in per_axis))


def peak_kib(pid: int | str, key: str = "VmHWM") -> int:
    """A /proc/PID/status figure in KiB (VmHWM: peak resident set; VmRSS: now); 0 once it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


class WorkerPeaks:
    """Samples each worker's VmHWM while a bake runs (a replaced worker keeps its own entry)."""

    def __init__(self, executor, every_s: float = 0.25):
        self.executor, self.every_s = executor, every_s
        self.peaks: dict[int, int] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.sample()

    def sample(self) -> None:
        for pid in self.executor.worker_pids():
            self.peaks[pid] = max(self.peaks.get(pid, 0), peak_kib(pid))

    def _run(self) -> None:
        while not self._stop.wait(self.every_s):
            self.sample()


class StagePeaks:
    """This process's peak resident set per stage: the kernel's high-water mark is read and reset
    (/proc/self/clear_refs, 5) as each stage starts; empty where the kernel does not allow the reset."""

    def __init__(self):
        self.peaks: dict[str, float] = {}
        self.stage = None
        self._reset()

    def _reset(self) -> None:
        try:
            Path("/proc/self/clear_refs").write_text("5")
        except OSError:
            self.stage = False

    def on_event(self, event) -> None:
        if event.kind == "stage_started" and self.stage is not False:
            self.close()
            self.stage = event.stage
            self._reset()

    def close(self) -> None:
        if self.stage:
            self.peaks[self.stage] = round(peak_kib("self") / 1024, 1)


def bake_one(scene_path: Path, bounds: np.ndarray, probes: int, rays: int, workdir: Path) -> dict:
    """One bake through the job graph on 2 local workers, measured (runs in the child process)."""
    from lightprobes.lookup import build_lookup
    from lightprobes.textures import MAX_WIDTH
    from lightprobes.volume import FLAG_VALID
    from worker.executors.local import LocalExecutor
    from worker.graph import BakeRequest
    from worker.quality import Quality
    from worker.tasks import _mesh

    layout = scale_grid(bounds, probes)
    quality = Quality.from_request("draft", rays_per_probe=rays)
    request = BakeRequest(scene_path, layout, quality, metadata={"created": "2026-01-01T00:00:00Z"})
    before = peak_kib("self", "VmRSS")
    events, warm = [], None
    stage_peaks = StagePeaks()
    with LocalExecutor(workers=WORKERS) as executor, WorkerPeaks(executor) as workers:
        wall, result = timed_bake(request, workdir, executor, lambda e: (events.append(e), stage_peaks.on_event(e)))
        stage_peaks.close()
        if layout.probe_count <= WARM_REPEAT_PROBES:
            # the same bake again on the pool that now holds the scene: a kept service's time
            warm_wall, again = timed_bake(request, workdir.with_name(workdir.name + "-warm"), executor, None)
            warm = {"wall_seconds": round(warm_wall, 3), "stage_seconds": again.report["stage_seconds"],
                    "probes_per_second": round(layout.probe_count / warm_wall, 1),
                    "same_volume_sha256": again.volume_sha256 == result.volume_sha256}
    parent_peak = max([peak_kib("self") / 1024, *stage_peaks.peaks.values()]) * 1024
    report = result.report

    with np.load(workdir / "probes.npz") as z:
        positions, flags = z["positions"], z["flags"]
    valid = (flags & FLAG_VALID) != 0
    t0 = time.perf_counter()
    mesh = _mesh(layout, positions, valid)
    mesh_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    lookup, _, _ = build_lookup(mesh)
    lookup_s = time.perf_counter() - t0

    manifest = json.loads((workdir / "textures" / "manifest.json").read_text())
    atlas = manifest["lpv_t_probe_depth"]
    n, stages = layout.probe_count, report["stage_seconds"]
    r = quality.depth_resolution
    return {
        "probes": n,
        "valid": int(valid.sum()),
        "grid": [int(d) for d in layout.grid_shape],
        "tets": report["tets"],
        "wall_seconds": round(wall, 3),
        "stage_seconds": stages,
        "task_seconds": report["task_seconds"],
        "probes_per_second": round(n / wall, 1),
        "irradiance_probes_per_second": round(n / stages["irradiance"], 1),
        "depth_probes_per_second": round(n / stages["depth"], 1),
        "rays_traced": report["rays_traced"],
        "rays_per_second": round(report["rays_traced"] / wall),
        "worker_peak_mib": [round(v / 1024, 1) for v in workers.peaks.values()],
        "parent_before_mib": round(before / 1024, 1),
        "parent_peak_mib": round(parent_peak / 1024, 1),
        "parent_peak_by_stage_mib": stage_peaks.peaks,
        "mesh_seconds": round(mesh_s, 3),
        "lookup_seconds": round(lookup_s, 3),
        "lookup_shape": list(lookup.shape),
        "volume_bytes": (workdir / "volume.lpv").stat().st_size,
        "texture_bytes": sum(t["byte_length"] for t in manifest.values()),
        "depth_atlas": [atlas["width"], atlas["height"]],
        "depth_atlas_max_probes": (MAX_WIDTH // r) ** 2,
        "batches": sum(e.kind == "progress" for e in events),
        "warm": warm,
    }


def timed_bake(request, workdir: Path, executor, on_event):
    from worker.graph import run_bake

    t0 = time.perf_counter()
    result = run_bake(request, workdir, executor, on_event or (lambda e: None), threading.Event())
    if result.status != "succeeded":
        raise SystemExit(f"bake of {request.layout.probe_count} probes {result.status}: {result.error}")
    return time.perf_counter() - t0, result


def measure(args) -> dict:
    from worker.integrator import BakeContext

    scene, name, build_s = big_scene()
    t0 = time.perf_counter()
    ctx = BakeContext.from_scene(scene)
    context_s = time.perf_counter() - t0
    del ctx
    bounds = scene.bounds
    out = {
        "command": "nice -n 10 .venv/bin/python bench/scale.py " + " ".join(sys.argv[1:]),
        "scene": {"name": name, "triangles": scene.triangle_count, "build_seconds": round(build_s, 2),
                  "context_seconds": round(context_s, 2)},
        "quality": {"preset": "draft", "rays_per_probe": args.rays, "depth_resolution": 12},
        "workers": WORKERS,
        "cpus": os.cpu_count(),
        "runs": [],
    }
    with tempfile.TemporaryDirectory() as tmpdir:
        tmp = Path(tmpdir)
        scene_path = tmp / "scene.bin"
        scene_path.write_bytes(scene.to_bytes())
        out["scene"]["scene_bytes"] = scene_path.stat().st_size
        print(f"scene: {name}, {scene.triangle_count:,} triangles, {scene_path.stat().st_size / MIB:.0f} MiB "
              f"as scene bytes; bake context (embree scene, tables) built in {context_s:.2f} s")
        del scene
        for probes in args.probes:
            load = os.getloadavg()[0]
            workdir = tmp / f"bake-{probes}"
            child = [sys.executable, __file__, "--child", str(scene_path), json.dumps(bounds.tolist()),
                     str(probes), str(args.rays), str(workdir)]
            subprocess.run(child, check=True)
            run = json.loads(workdir.with_suffix(".json").read_text())
            run["load_average_before"] = round(load, 2)
            out["runs"].append(run)
            print_run(run)
    return out


def print_run(r: dict) -> None:
    s = r["stage_seconds"]
    print(f"{r['probes']:7,} probes ({r['valid']:,} valid, {r['tets']:,} tets): {r['wall_seconds']:7.1f} s, "
          f"{r['probes_per_second']:6.0f} probes/s (irradiance {r['irradiance_probes_per_second']:.0f}/s, depth "
          f"{r['depth_probes_per_second']:.0f}/s); prepare {s['prepare']:.1f} s (mesh {r['mesh_seconds']:.2f} s, "
          f"lookup {r['lookup_seconds']:.2f} s), assemble {s['assemble']:.2f} s")
    print(f"         peak RSS: workers {', '.join(f'{m:.0f}' for m in r['worker_peak_mib'])} MiB, graph and "
          f"assembly {r['parent_peak_mib']:.0f} MiB (from {r['parent_before_mib']:.0f}; by stage "
          f"{', '.join(f'{k} {v:.0f}' for k, v in r.get('parent_peak_by_stage_mib', {}).items())}); volume "
          f"{r['volume_bytes'] / MIB:.1f} MiB, textures {r['texture_bytes'] / MIB:.1f} MiB, depth atlas "
          f"{r['depth_atlas'][0]}x{r['depth_atlas'][1]} (4096 rows hold {r['depth_atlas_max_probes']:,} probes)")
    if r.get("warm"):
        w = r["warm"]
        print(f"         again on the warm pool: {w['wall_seconds']:.1f} s, {w['probes_per_second']:.0f} probes/s "
              f"(prepare {w['stage_seconds']['prepare']:.1f} s); same volume bytes: {w['same_volume_sha256']}")


def plot(data: dict) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = data["runs"]
    n = np.array([r["probes"] for r in runs])
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.4))
    for key, label in (("probes_per_second", "whole bake"), ("irradiance_probes_per_second", "irradiance stage"),
                       ("depth_probes_per_second", "depth stage")):
        ax[0].loglog(n, [r[key] for r in runs], "o-", label=label)
    ax[0].set_xlabel("probes")
    ax[0].set_ylabel("probes / s (2 workers)")
    ax[0].legend(fontsize=8)
    workers = np.array([max(r["worker_peak_mib"]) for r in runs])
    ax[1].semilogx(n, workers, "o-", label="largest worker peak")
    ax[1].semilogx(n, [r["parent_peak_mib"] for r in runs], "s-", label="graph + assembly peak")
    ax[1].semilogx(n, [r["volume_bytes"] / MIB for r in runs], "^--", label="volume file")
    ax[1].set_xlabel("probes")
    ax[1].set_ylabel("MiB")
    ax[1].legend(fontsize=8)
    q = data["quality"]
    fig.suptitle(f"{data['scene']['name']}, {data['scene']['triangles']:,} triangles; {q['preset']} at "
                 f"{q['rays_per_probe']} rays/probe", fontsize=9)
    fig.tight_layout()
    path = RESULTS / "scale.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--probes", type=int, nargs="+", default=[1000, 10000, 100000])
    parser.add_argument("--rays", type=int, default=128)
    parser.add_argument("--plot-only", action="store_true", help="redraw scale.png from scale.json")
    parser.add_argument("--child", nargs=5, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        scene_path, bounds, probes, rays, workdir = args.child
        run = bake_one(Path(scene_path), np.array(json.loads(bounds)), int(probes), int(rays), Path(workdir))
        Path(workdir).with_suffix(".json").write_text(json.dumps(run))
        return
    path = RESULTS / "scale.json"
    if args.plot_only:
        data = json.loads(path.read_text())
        for run in data["runs"]:
            print_run(run)
    else:
        data = measure(args)
        RESULTS.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(data, indent=1) + "\n")
        print(f"wrote {path}")
    print(f"wrote {plot(data)}")


if __name__ == "__main__":
    main()
