"""The pure, deterministic functions a bake is made of (DESIGN §6; contracts in docs/architecture.md).

    setup  = prepare_probes(ctx, layout, quality)
    pts    = cache_batch(ctx, positions, probe_indices, quality, grid, seed, seed_pass)  # estimator "cache" only
    irr    = irradiance_batch(ctx, positions, probe_indices, quality, cache=None)
    dep    = depth_batch(ctx, positions, probe_indices, depth_max, quality)
    volume = assemble_volume(setup, sh, error, depth, metadata)

Each is a function of its arguments alone (randomness is keyed by bake seed and probe index), so any
batch split, worker count or retry gives the same bits. `ctx` is a `worker.integrator.BakeContext`; the
tasks use its `tracer`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from importlib import metadata as _metadata

import numpy as np

from lightprobes.layout import Layout, LayoutError
from lightprobes.lookup import build_lookup
from lightprobes.octahedral import OCTAHEDRAL
from lightprobes.tetmesh import TetMesh, build_mesh, signed_volumes
from lightprobes.volume import FLAG_VALID, FORMAT, FORMAT_VERSION, SH_BASIS, Volume
from worker.classify import classify_probes
from worker.depth import DEPTH_MAX_RULE, depth_maps, depth_max_per_probe
from worker.quality import Quality


@dataclass
class ProbeSetup:
    """What `prepare_probes` decides, for the batches and for assembly.

    positions   : float64 (N, 3) after relocation, layout order
    flags       : uint8 (N,) FLAG_VALID | FLAG_INSIDE | FLAG_RELOCATED
    depth_max   : float64 (N,) distance at which each probe's depth map is clamped
    mesh        : TetMesh over the valid probes (indices are into all N probes)
    lookup      : uint32 (Dz, Dy, Dx); lookup_min, lookup_max : float64 (3,)
    counts      : classification counts for the report (valid, inside, relocated, invalid, too_close)
    rays_traced : rays the classification cast
    """

    positions: np.ndarray
    flags: np.ndarray
    depth_max: np.ndarray
    mesh: TetMesh
    lookup: np.ndarray
    lookup_min: np.ndarray
    lookup_max: np.ndarray
    counts: dict[str, int]
    rays_traced: int

    @property
    def probe_count(self) -> int:
        return int(self.positions.shape[0])


@dataclass
class IrradianceBatch:
    """sh : float64 (B, 9, 3) radiance SH; error : float64 (B,) relative standard error; rays_traced."""

    sh: np.ndarray
    error: np.ndarray
    rays_traced: int


@dataclass
class DepthBatch:
    """depth : float32 (B, R, R, 2) mean and mean² distance; rays_traced."""

    depth: np.ndarray
    rays_traced: int


def prepare_probes(ctx, layout: Layout, quality: Quality) -> ProbeSetup:
    """Classify and relocate the layout's probes, then mesh the valid ones and build the lookup grid.

    Raises LayoutError("layout", ...) when no probe is valid. Fewer than four valid probes, or valid
    probes on one plane, give a mesh with no tetrahedra (the mesh's warnings say so).
    """
    classified = classify_probes(ctx.tracer, layout.positions)
    valid = (classified.flags & FLAG_VALID) != 0
    if not valid.any():
        raise LayoutError(
            "layout", f"all {len(valid)} probes are inside geometry and none could be moved out of it"
        )
    mesh = _mesh(layout, classified.positions, valid)
    lookup, lookup_min, lookup_max = build_lookup(mesh)
    # simplices: the tets, or the triangles / segments of a lower-dimensional mesh
    depth_max = depth_max_per_probe(classified.positions, mesh.simplices, classified.spacing)
    return ProbeSetup(
        positions=classified.positions,
        flags=classified.flags,
        depth_max=depth_max,
        mesh=mesh,
        lookup=lookup,
        lookup_min=np.asarray(lookup_min, dtype=np.float64),
        lookup_max=np.asarray(lookup_max, dtype=np.float64),
        counts=classified.counts,
        rays_traced=classified.rays_traced,
    )


#: A relocated grid keeps its regular split while no tet shrinks below this share of its volume in the
#: layout (nor turns over); beyond it, Delaunay on the moved probes makes better-shaped tets.
MIN_GRID_TET_VOLUME_RATIO = 0.25


def _mesh(layout: Layout, positions: np.ndarray, valid: np.ndarray) -> TetMesh:
    """The tetrahedral mesh of the valid probes: the grid's own split when the layout is one full grid
    whose probes moved little enough to keep every tet's shape, else Delaunay."""
    if layout.grid_shape is not None and valid.all():
        mesh = build_mesh(positions, grid_shape=layout.grid_shape, valid=valid)
        if np.array_equal(positions, layout.positions):
            return mesh
        tets = mesh.vertices.astype(np.int64)
        # build_mesh oriented each tet positively on the moved positions; the same vertex order must be
        # positive, and not much larger, on the layout's, or the move folded or flattened that tet
        before, after = signed_volumes(layout.positions, tets), signed_volumes(positions, tets)
        if np.all(before > 0) and np.all(after >= MIN_GRID_TET_VOLUME_RATIO * before):
            return mesh
    return build_mesh(positions, grid_shape=None, valid=valid)


def irradiance_batch(
    ctx, positions: np.ndarray, probe_indices: np.ndarray, quality: Quality, cache=None
) -> IrradianceBatch:
    """Path-trace a batch of probes into radiance SH and their error estimates (with the bake's surface
    cache for the `cache` estimator: `worker.cache`)."""
    from worker.integrator import trace_probes

    start = ctx.tracer.rays_traced
    sh, error = trace_probes(ctx, np.asarray(positions, np.float64), np.asarray(probe_indices), quality, cache)
    return IrradianceBatch(
        np.asarray(sh, np.float64), np.asarray(error, np.float64), ctx.tracer.rays_traced - start
    )


def cache_batch(ctx, positions: np.ndarray, probe_indices: np.ndarray, quality: Quality, grid, seed=None,
                seed_pass: bool = False) -> dict:
    """One batch of the `cache_seed` or `cache` stage: the surface points these probes see and their
    irradiance estimates (`worker.cache.cache_points`: keys, radiance, rays_traced, and links to the seed)."""
    from worker.cache import cache_points

    return cache_points(ctx, np.asarray(positions, np.float64), np.asarray(probe_indices), quality, grid, seed,
                        seed_pass)


def depth_batch(
    ctx, positions: np.ndarray, probe_indices: np.ndarray, depth_max: np.ndarray, quality: Quality
) -> DepthBatch:
    """Octahedral depth moments of a batch of probes (`worker.depth`)."""
    start = ctx.tracer.rays_traced
    depth = depth_maps(
        ctx.tracer, positions, probe_indices, depth_max, quality.depth_resolution, quality.seed
    )
    return DepthBatch(depth, ctx.tracer.rays_traced - start)


def warm_up_steps():
    """Load every compiled kernel a bake uses (numba's on-disk cache, or a compile the first time) by
    baking four probes of a small lit box, one stage per step (a generator; the last, the surface
    cache's): a worker runs it when it
    starts and serves a task that arrives between two steps first, so prepare does not wait for the
    path tracer's kernels. `warm_up()` runs every step."""
    from worker.integrator import BakeContext
    from worker.scene import Material, Scene

    corners = np.array([[x, y, z] for x in (0.0, 1.0) for y in (0.0, 1.0) for z in (0.0, 1.0)])
    box = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                    [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    lamp = np.array([[0.4, 0.99, 0.4], [0.6, 0.99, 0.4], [0.5, 0.99, 0.6]])
    scene = Scene(
        vertices=np.concatenate([corners, lamp]),
        faces=np.concatenate([box[:, ::-1], [[8, 9, 10]]]).astype(np.int32),  # walls face inwards
        face_material=np.array([0] * 12 + [1], np.int32),
        materials=[Material("wall", np.full(3, 0.5), np.zeros(3)),
                   Material("lamp", np.zeros(3), np.full(3, 10.0), double_sided=False)],
    )
    ctx = BakeContext.from_scene(scene)
    layout = Layout(positions=np.array([[0.3, 0.3, 0.3], [0.7, 0.3, 0.3], [0.3, 0.7, 0.3], [0.3, 0.3, 0.7]]))
    quality = Quality(rays_per_probe=64, rounds=8, depth_resolution=4)
    yield "imports"
    setup = prepare_probes(ctx, layout, quality)
    yield "prepare"
    indices = np.arange(4, dtype=np.int64)
    irradiance_batch(ctx, setup.positions, indices, quality)
    yield "irradiance"
    depth_batch(ctx, setup.positions, indices, setup.depth_max, quality)
    yield "depth"
    # the surface cache's kernels (`interior`), built and gathered on a seed as its stages do, guided
    from worker.cache import build_cache

    cached = replace(quality, estimator="cache", cache_points_per_probe=1024, cache_seed_points_per_probe=256,
                     guiding=True)
    cache = build_cache(ctx, setup.positions, np.ones(4, bool), cached)
    irradiance_batch(ctx, setup.positions, indices, cached, cache)
    # the guide's density at sky samples (an equirect sky's, which the box has not)
    from worker import guide

    row_cdf, col_cdf = guide.build(np.ones((1, guide.GUIDE_BINS)))
    guide.density(np.zeros(1, np.int64), np.array([[0.0, 0.0, 1.0]]), row_cdf, col_cdf)
    yield "cache"


def warm_up() -> float:
    """Every step of `warm_up_steps`; the seconds they took."""
    import time

    t0 = time.perf_counter()
    for _ in warm_up_steps():
        pass
    return time.perf_counter() - t0


def bake_metadata(scene_sha256: str, quality: Quality, created: str | None = None) -> dict[str, str]:
    """The bake's part of the volume metadata: scene hash, quality as JSON, seed, creation time (UTC)."""
    if created is None:
        created = datetime.now(UTC).replace(microsecond=0).isoformat().replace("+00:00", "Z")
    return {
        "scene_sha256": scene_sha256,
        "bake_params": json.dumps(quality.to_dict(), sort_keys=True),
        "seed": str(quality.seed),
        "created": created,
    }


def assemble_volume(
    setup: ProbeSetup, sh: np.ndarray, error: np.ndarray, depth: np.ndarray, metadata: dict[str, str]
) -> Volume:
    """The volume of DESIGN §3 from the setup and every probe's results (all N, layout order).

    sh : (N, 9, 3); error : (N,); depth : (N, R, R, 2); metadata : the bake's keys (`bake_metadata`),
    to which the format keys are added. Invalid probes are in no tetrahedron, so no shader reads them:
    they are stored with zero SH, zero depth and zero error, and only their flags speak for them.
    Raises ValueError if any result is not finite (a bug upstream; a file must never hold NaN/Inf).
    """
    n = setup.probe_count
    sh = np.asarray(sh, dtype=np.float64)
    error = np.asarray(error, dtype=np.float64)
    # depth arrives as float32 and is stored so: a float64 copy would be the largest array of assembly
    # (230 MiB at 100k probes, R = 12, twice over), for the same bits
    depth = np.asarray(depth)
    for name, arr, shape in (("sh", sh, (n, 9, 3)), ("error", error, (n,)), ("depth", depth, (n,))):
        if arr.shape[: len(shape)] != shape:
            raise ValueError(f"{name}: expected leading shape {shape}, got {arr.shape}")
    invalid = (setup.flags & FLAG_VALID) == 0
    with np.errstate(over="ignore", invalid="ignore"):  # caught just below, with the array named
        sh = np.where(invalid[:, None, None], 0.0, sh).astype(np.float32)
        error = np.where(invalid, 0.0, error).astype(np.float32)
        depth = depth.astype(np.float32)  # a copy, also when it is float32 already
        depth[invalid] = 0.0
    # checked after rounding to float32, which turns a huge finite value into inf
    for name, arr in (("sh", sh), ("error", error), ("depth", depth)):
        if not np.isfinite(arr).all():
            raise ValueError(f"{name}: {int((~np.isfinite(arr)).sum())} non-finite values")
    meta = {
        **{k: str(v) for k, v in metadata.items()},
        "format": FORMAT,
        "format_version": str(FORMAT_VERSION),
        "sh_basis": SH_BASIS,
        "octahedral": OCTAHEDRAL,
        "lookup_min": json.dumps([float(x) for x in setup.lookup_min]),
        "lookup_max": json.dumps([float(x) for x in setup.lookup_max]),
        "depth_max": DEPTH_MAX_RULE,
        # a coplanar, collinear or single-probe layout has no tets; readers rebuild its lower mesh
        "mesh_dimension": str(setup.mesh.dimension),
        "probebake_version": _version(),
    }
    return Volume(
        probe_positions=setup.positions.astype(np.float32),
        probe_sh=sh,
        probe_depth=depth,
        probe_flags=setup.flags.astype(np.uint8),
        probe_error=error,
        tet_vertices=np.ascontiguousarray(setup.mesh.vertices, dtype=np.uint32),
        tet_neighbours=np.ascontiguousarray(setup.mesh.neighbours, dtype=np.uint32),
        lookup=np.ascontiguousarray(setup.lookup, dtype=np.uint32),
        lookup_min=setup.lookup_min.astype(np.float64),
        lookup_max=setup.lookup_max.astype(np.float64),
        metadata=meta,
    )


def _version() -> str:
    try:
        return _metadata.version("probebake")
    except _metadata.PackageNotFoundError:
        return "0+unknown"
