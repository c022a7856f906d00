"""Automatic probe placement by geometry and by lighting error (docs/placement.md).

    placement = place(scene, AutoParams(...), hand_points)   # either, by `target_error`
    placement = grid_by_geometry(scene, AutoParams(...))
    placement = place_by_geometry(scene, AutoParams(...), hand_points)
    placement = place_by_lighting(scene, AutoParams(..., target_error=e, seed=s), hand_points)

By geometry, where the placed probes are the whole layout (`grid_by_geometry`): the uniform grid the
budget allows, in the alignment whose probes land least in or on geometry, read on its lattice (a
uniform grid read so has less surface error than the octree below on every benchmark scene and
budget: docs/placement.md, round 8). Its slots inside solids stay slots, untraced and of weight 0.

By geometry, joined by hand points or other parts of a layout (`place_by_geometry`):

1. A coarse grid of cells no larger than `max_spacing` covers the bounds.
2. Octree refinement: a cell that a triangle overlaps (exact separating-axis test) is split in eight,
   level by level, while its children stay at least `min_spacing` wide and the probe budget allows;
   when a whole level does not fit, the cells holding the most triangles are split first.
3. Probes sit on the corners of the leaf cells that hold geometry: every surface point lies in such a
   cell, so inside the probes' hull. Corners of empty cells only are far from every surface and are
   not placed (open air above a roof, outside a building).
4. The bake's classification (`worker.classify`) runs on them: a corner just behind a surface moves
   through it to its front side, one deep inside a solid (it cannot move out) is dropped.
5. Generated probes within half a leaf cell of a hand-placed point are dropped; hand points are kept.

Everything is integer lattice arithmetic plus fixed rays, so the same scene and parameters give the
same positions, in the same order (lattice z, then y, then x fastest, as grids are).

By lighting (`place_by_lighting`, when `target_error` is given): the geometric layout, on a share of
the budget, is baked cheaply; validation points on (and just off) the visible surfaces get irradiance
traced directly by the bake's integrator; where the volume's E(x, n) (`lightprobes.sampler.sample`)
disagrees with it by more than both estimates' Monte-Carlo noise, probes are inserted just off the
surface, pass by pass, until the estimated surface error is under the target or the budget is spent.
Short of the target, layouts on the whole budget are then measured on the same held-out points:
geometry alone, the uniform grids the budget allows (`budget_grid`: two alignments, each read on its
lattice as a whole grid and as points on the mesh), and refined grids (`refined_grid`: a smaller grid
with the cells split where the light changes, docs/refined-lattice.md); the one estimated lowest is
kept. Its random numbers come from `seed` (the bake's), so the same inputs give the same positions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from lightprobes.layout import LayoutError

#: Default budget of generated probes when `max_probes` is not given.
DEFAULT_MAX_PROBES = 4096
#: Default coarse spacing: the largest extent of the bounds over this many cells.
DEFAULT_COARSE_CELLS = 8
#: Default finest spacing: the coarse spacing over 2**this.
DEFAULT_LEVELS = 2
#: Empty coarse cells this many cells from geometry still get probes on their corners (the air between
#: surfaces, where light changes too); beyond it the air is "far from every surface".
NEAR_CELLS = 1
#: With target_error, the geometric layout gets this share of the budget; lighting passes spend the rest.
GEOMETRY_SHARE = 0.5
#: Rays per probe and per validation point of the deciding bake (its noise is accounted for).
DECISION_RAYS = 256
#: Validation points: this many per probe of the budget, within [MIN, MAX].
VALIDATION_PER_PROBE = 4
MIN_VALIDATION_POINTS, MAX_VALIDATION_POINTS = 256, 8192
#: Share of the validation points lifted off their surface (uniformly up to min_spacing): the air a
#: moving object is lit in, not only the walls.
LIFTED_SHARE = 0.25
#: Lighting passes after the geometric one; each inserts at most PASS_GROWTH × the probes it has
#: (at least MIN_PER_PASS), so the error is re-measured before the budget is spent in one place.
MAX_PASSES = 8
PASS_GROWTH = 0.25
MIN_PER_PASS = 8
#: A validation point asks for a probe only when the volume misses the traced value by more than this
#: many standard errors of the two estimates together (else it is chasing noise).
SIGNIFICANCE = 2.0
#: An inserted probe keeps this share of min_spacing from every other probe.
SEPARATION = 0.5
#: Viewpoints (nearest probes) that may see a validation point's side for it to count as visible.
VIEWPOINTS = 8
#: Validation rays start this share of the scene's diagonal off their surface.
SURFACE_OFFSET = 1e-3
#: Validation points' stream keys start here, so that they never share random numbers with a probe.
VALIDATION_KEY_BASE = 1 << 40

#: The separating-axis test widens each cell by this share of its size: a triangle lying exactly on a
#: cell face counts for both cells (kept probes, never lost ones).
_OVERLAP_SLACK = 1e-9


@dataclass(frozen=True)
class AutoParams:
    """bounds_min/max: float64 (3,) or None (the scene's bounds); spacings in scene units or None;
    max_probes: budget of generated probes or None; target_error: placement by lighting error until
    the estimated surface error (relative, luminance) is under it; seed: its random numbers (the
    bake's seed); validation_points (default from the budget) and decision_rays: its cost; whole_grid:
    placement may return a whole grid (False where other parts of the layout join the placed probes,
    which would leave no whole grid to read on its lattice)."""

    bounds_min: np.ndarray | None = None
    bounds_max: np.ndarray | None = None
    min_spacing: float | None = None
    max_spacing: float | None = None
    max_probes: int | None = None
    target_error: float | None = None
    seed: int = 0
    validation_points: int | None = None
    decision_rays: int = DECISION_RAYS
    whole_grid: bool = True


@dataclass
class Placement:
    """positions float64 (P, 3) generated probes in lattice order; cell float64 (P,) the size of the
    smallest leaf cell each is a corner of; counts and warnings for the layout's answer; grid the
    `lightprobes.layout.grid` arguments (min, max, resolution) when the positions are that whole grid
    (a `budget_grid` read on its lattice), else None; summary the answer's first warning where the
    placement words its own (`grid_by_geometry`)."""

    positions: np.ndarray
    cell: np.ndarray
    counts: dict[str, int]
    warnings: list[str]
    lighting: dict | None = field(default=None)
    grid: dict | None = field(default=None)
    summary: str | None = field(default=None)


def params_from_spec(auto: dict) -> AutoParams:
    """AutoParams from the HTTP body's `auto` object; LayoutError names the field (``auto.…``)."""
    if not isinstance(auto, dict):
        raise LayoutError("auto", f"expected an object, got {type(auto).__name__}")
    known = {"bounds", "min_spacing", "max_spacing", "max_probes", "target_error", "seed"}
    unknown = sorted(set(auto) - known)
    if unknown:
        raise LayoutError(f"auto.{unknown[0]}", f"unknown field (expected {', '.join(sorted(known))})")
    lo = hi = None
    bounds = auto.get("bounds")
    if bounds is not None:
        if not isinstance(bounds, dict) or set(bounds) != {"min", "max"}:
            raise LayoutError("auto.bounds", "expected {\"min\": [x, y, z], \"max\": [x, y, z]}")
        lo, hi = (np.asarray(_vector(bounds[k], f"auto.bounds.{k}")) for k in ("min", "max"))
        for a in range(3):
            if not lo[a] < hi[a]:
                raise LayoutError(f"auto.bounds.max[{a}]", f"must be greater than auto.bounds.min[{a}]")
    values = {}
    for name in ("min_spacing", "max_spacing", "target_error"):
        v = auto.get(name)
        if v is None:
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
            raise LayoutError(f"auto.{name}", f"expected a positive number, got {v!r}")
        values[name] = float(v)
    n = auto.get("max_probes")
    if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 1):
        raise LayoutError("auto.max_probes", f"expected a positive integer, got {n!r}")
    if "min_spacing" in values and "max_spacing" in values and values["min_spacing"] > values["max_spacing"]:
        raise LayoutError("auto.min_spacing", "must not be greater than auto.max_spacing")
    seed = auto.get("seed")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**63):
        raise LayoutError("auto.seed", f"expected an integer in [0, 2**63), got {seed!r}")
    return AutoParams(lo, hi, values.get("min_spacing"), values.get("max_spacing"), n, values.get("target_error"),
                      seed or 0)


def _vector(value, name: str) -> list[float]:
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise LayoutError(name, "expected 3 numbers")
    for i, v in enumerate(value):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise LayoutError(f"{name}[{i}]", f"expected a finite number, got {v!r}")
    return [float(v) for v in value]


def triangles_overlap_boxes(tri: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """bool (K,): does triangle k (K, 3, 3) meet box k [lo_k, hi_k] (K, 3)? The separating-axis test
    of Akenine-Möller (box axes, the triangle's normal, the nine edge × axis crosses)."""
    centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo) * (1 + _OVERLAP_SLACK) + 1e-12
    v = tri - centre[:, None, :]
    ok = np.all(v.min(axis=1) <= half, axis=1) & np.all(v.max(axis=1) >= -half, axis=1)
    edges = np.stack([v[:, 1] - v[:, 0], v[:, 2] - v[:, 1], v[:, 0] - v[:, 2]], axis=1)
    normal = np.cross(edges[:, 0], edges[:, 1])
    r = np.einsum("ki,ki->k", np.abs(normal), half)
    ok &= np.abs(np.einsum("ki,ki->k", normal, v[:, 0])) <= r
    for e in range(3):
        for a in range(3):
            axis = np.cross(edges[:, e], np.eye(3)[a])
            p = np.einsum("kji,ki->kj", v, axis)
            r = np.einsum("ki,ki->k", np.abs(axis), half)
            ok &= (p.min(axis=1) <= r) & (p.max(axis=1) >= -r)
    return ok


def place_by_geometry(scene, params: AutoParams, hand_points: np.ndarray | None = None,
                      tracer=None) -> Placement:
    """Generated probe positions for `scene` (worker.scene.Scene); see the module docstring.

    The budget counts placed probes: where refinement stopped at the budget and the classification
    then dropped corners inside solids (or near hand points), refinement runs again on a budget larger
    by what they left, up to FILL_TRIES times, and the fullest placement within the budget is kept.
    """
    tracer = _tracer(scene, tracer)
    budget = params.max_probes or DEFAULT_MAX_PROBES
    best, trial = None, budget
    for _try in range(FILL_TRIES):
        placement = _place_once(scene, params, trial, budget, hand_points, tracer)
        placed = len(placement.positions)
        if placed <= budget and (best is None or placed > len(best.positions)):
            best = placement
        if not placement.counts["budget_limited"] or budget - FILL_SLACK * budget <= placed <= budget:
            break
        trial = max(1, trial + budget - placed)  # more where corners were dropped, less where over
    if best is None:  # every larger trial overshot: the budget as given, which never does
        best = _place_once(scene, params, budget, budget, hand_points, tracer)
    return best


def _meets_bounds(tri: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """bool (K,): whether triangles (K, 3, 3) have a bounding box that meets [lo, hi]."""
    return np.all(tri.max(axis=1) >= lo, axis=1) & np.all(tri.min(axis=1) <= hi, axis=1)


def _whole_grid(layout, counts: dict, warnings: list[str], report: dict | None = None,
                summary: str | None = None) -> Placement:
    """The Placement that is `layout`, a whole grid (refined or not): its spec for `placed_grid`."""
    from lightprobes.layout import grid_spec

    n = len(layout.positions)
    cell = float(np.max((layout.grid_max - layout.grid_min) / np.asarray(layout.grid_shape)))
    return Placement(layout.positions, np.full(n, cell), {"generated": n, "placed": n, **counts}, warnings, report,
                     grid_spec(layout), summary)


def _tracer(scene, tracer=None):
    if tracer is None:
        from worker.tracer import Tracer

        tracer = Tracer(np.asarray(scene.vertices, np.float64), np.asarray(scene.faces))
    return tracer


def grid_by_geometry(scene, params: AutoParams, tracer=None) -> Placement | None:
    """Placement by geometry of a layout that is the placed probes alone: the uniform `budget_grid` of
    `max_probes` (at least a given `min_spacing` apart) in the alignment (GRID_ALIGNS) whose probes
    the bake's classification finds least in or on geometry (inside a solid, or moved off a surface;
    ties: the first), as a whole grid read on its lattice. None when no triangle meets the bounds or no grid fits
    (the octree's placement then answers). The grid's slots inside solids stay in it, untraced and of
    weight 0 (a lattice has no holes); its slots far from every surface light what moves through the
    air there."""
    from lightprobes.volume import FLAG_RELOCATED, FLAG_VALID
    from worker.classify import classify_probes

    tracer = _tracer(scene, tracer)
    lo, hi, max_spacing, _ = _extent(scene, params)
    tri = tracer.vertices[tracer.faces]
    if not _meets_bounds(tri, lo, hi).any():
        return None
    budget = params.max_probes or DEFAULT_MAX_PROBES
    # the default min_spacing is the octree's finest level; a grid is limited by a spacing the user gave
    floor = params.min_spacing if params.min_spacing is not None else 1e-6 * float(np.max(hi - lo))
    best = None
    for align in GRID_ALIGNS:
        layout = budget_grid(lo, hi, budget, floor, align)
        if layout is None:
            continue
        flags = classify_probes(tracer, layout.positions).flags  # as the bake classifies them
        valid = (flags & FLAG_VALID) != 0
        inside, moved = int((~valid).sum()), int(((flags & FLAG_RELOCATED) != 0)[valid].sum())
        if valid.any() and (best is None or inside + moved < best[0]):
            best = (inside + moved, align, layout, inside, moved)
    if best is None:
        return None
    _, align, layout, inside, moved = best
    entry = {"align": align, "read": "lattice", "resolution": [int(c) for c in layout.grid_shape]}
    summary = (f"auto: placed {len(layout.positions)} probes by geometry as {describe_grid(entry)}: {inside} of "
               f"them inside geometry (not traced, weight 0), {moved} moved off a surface")
    placement = _whole_grid(layout, {"levels": 0, "inside": inside, "relocated": moved}, [], None, summary)
    cell = float(placement.cell[0])
    if params.max_spacing is not None and cell > max_spacing * (1 + 1e-9):  # the default has no say in a grid
        placement.warnings.append(f"auto.max_probes: a budget of {budget} probes needs a spacing of {cell:.4g}, "
                                  f"over max_spacing {max_spacing:.4g}")
    return placement


#: Refinement runs at most this many times to fill the budget that dropped corners left, and stops
#: once the placed probes are within FILL_SLACK of the budget.
FILL_TRIES = 4
FILL_SLACK = 0.05


def _place_once(scene, params: AutoParams, budget: int, stated: int, hand_points, tracer) -> Placement:
    """One refinement on `budget` corners (`stated`: the caller's budget, for the warnings)."""
    tri = np.asarray(scene.vertices, np.float64)[np.asarray(scene.faces)]
    if not len(tri):
        raise LayoutError("auto", "the scene has no triangles to place probes around")
    lo, hi, max_spacing, min_spacing = _extent(scene, params)
    extent = hi - lo
    warnings = []

    # triangles whose box meets the bounds; cells at level L are integer triples at scale 2**L
    tri = tri[_meets_bounds(tri, lo, hi)]
    coarse = np.maximum(1, np.ceil(extent / max_spacing - 1e-9)).astype(np.int64)
    while True:
        size0 = extent / coarse
        cz, cy, cx = np.meshgrid(*(np.arange(c) for c in coarse[::-1]), indexing="ij")
        cells = np.stack([cx.ravel(), cy.ravel(), cz.ravel()], axis=1)
        pairs_cell, pairs_tri = _overlaps(cells, 0, None, tri, lo, size0, None, coarse)
        near = _near_empty(cells, np.unique(pairs_cell), coarse)
        if coarse.max() == 1 or _corner_count([(0, cells[np.unique(pairs_cell)]), (0, near)]) <= budget:
            break
        # the coarse grid alone is over budget: coarser cells, whatever max_spacing asked for
        coarse = np.maximum(1, np.floor(coarse * 0.8)).astype(np.int64)
    if float(size0.max()) > max_spacing * (1 + 1e-9):
        warnings.append(f"auto.max_probes: a budget of {stated} probes needs cells of {float(size0.max()):.4g}, "
                        f"over max_spacing {max_spacing:.4g}")
    levels = max(0, int(math.floor(math.log2(float(size0.max()) / min_spacing) + 1e-9)))
    leaves = [(0, near)]  # (level, cells (k, 3)): leaf cells holding geometry, and empty ones near it
    level = 0
    stopped_by_budget = False
    while True:
        occupied = np.unique(pairs_cell)
        if level == levels or not len(occupied):
            leaves.append((level, cells[occupied]))
            break
        # split the occupied cells in order of triangle count (ties by cell order) while the budget lasts
        counts = np.bincount(pairs_cell, minlength=len(cells))[occupied]
        order = occupied[np.lexsort((occupied, -counts))]
        k = _largest_split(leaves, level, cells, order, budget)
        if k < len(order):
            stopped_by_budget = True
        split, keep = order[:k], np.setdiff1d(occupied, order[:k])
        leaves.append((level, cells[keep]))
        if not k:
            break
        children = (cells[split][:, None, :] * 2 + _OCTANTS[None]).reshape(-1, 3)
        # pairs of the next level: children of split cells against their parent's triangles
        rank = np.full(len(cells), -1, np.int64)
        rank[split] = np.arange(k)
        sel = rank[pairs_cell] >= 0
        child_cell = (rank[pairs_cell[sel]][:, None] * 8 + np.arange(8)[None]).ravel()
        child_tri = np.repeat(pairs_tri[sel], 8)
        level += 1
        pairs_cell, pairs_tri = _overlaps(children, level, child_cell, tri, lo, size0, child_tri)
        cells = children
        if stopped_by_budget:
            leaves.append((level, cells[np.unique(pairs_cell)]))
            break
    positions, cell = _corners(leaves, lo, size0)
    counts = {"generated": len(positions), "levels": level, "budget_limited": stopped_by_budget}
    if stopped_by_budget:
        warnings.append(f"auto.max_probes: the budget of {stated} probes stopped refinement at level {level}")

    if len(positions):
        # the bake's own classification: a corner just behind a wall moves through it to the front side
        # (so the wall stays inside the hull); one deep inside a solid cannot move and is dropped
        from lightprobes.volume import FLAG_RELOCATED, FLAG_VALID
        from worker.classify import classify_probes

        classified = classify_probes(tracer, positions, spacing=cell)
        valid = (classified.flags & FLAG_VALID) != 0
        counts["inside"] = int((~valid).sum())
        counts["relocated"] = int(((classified.flags & FLAG_RELOCATED) != 0)[valid].sum())
        positions, cell = classified.positions[valid], cell[valid]
        # flat bounds (a scene of one plane) give two corner layers a hair apart, which classification
        # moves off the plane to the same place: one probe each, in lattice order
        from lightprobes.layout import merge_duplicates

        _, dropped = merge_duplicates(positions)  # the layout's own rule for a duplicate
        keep = np.ones(len(positions), bool)
        keep[[j for j, _ in dropped]] = False
        counts["merged"] = int((~keep).sum())
        positions, cell = positions[keep], cell[keep]
    if hand_points is not None and len(hand_points) and len(positions):
        from scipy.spatial import cKDTree

        distance, _ = cKDTree(np.asarray(hand_points, np.float64)).query(positions)
        near = distance < 0.5 * cell
        counts["near_hand_points"] = int(near.sum())
        positions, cell = positions[~near], cell[~near]
    counts["placed"] = len(positions)
    return Placement(positions, cell, counts, warnings)


def _extent(scene, params: AutoParams):
    """(lo, hi, max_spacing, min_spacing) of the placement: the bounds (never flat) and the defaults."""
    lo = params.bounds_min if params.bounds_min is not None else np.asarray(scene.bounds[0], np.float64)
    hi = params.bounds_max if params.bounds_max is not None else np.asarray(scene.bounds[1], np.float64)
    extent = np.maximum(hi - lo, 1e-9 * max(1.0, float(np.abs(hi - lo).max())))
    max_spacing = params.max_spacing or float(extent.max()) / DEFAULT_COARSE_CELLS
    min_spacing = params.min_spacing or max_spacing / 2**DEFAULT_LEVELS
    return lo, lo + extent, max_spacing, min(min_spacing, max_spacing)


def _near_empty(cells, occupied, coarse) -> np.ndarray:
    """Empty coarse cells within NEAR_CELLS cells (26-neighbourhood steps) of one holding geometry."""
    if NEAR_CELLS <= 0 or not len(occupied):
        return np.zeros((0, 3), np.int64)
    from scipy.ndimage import binary_dilation

    grid = np.zeros(tuple(coarse[::-1]), bool)  # [z, y, x], as cells are ordered
    grid.ravel()[occupied] = True
    near = binary_dilation(grid, np.ones((3, 3, 3), bool), iterations=NEAR_CELLS) & ~grid
    return cells[np.flatnonzero(near.ravel())]


_OCTANTS = np.array([[x, y, z] for z in (0, 1) for y in (0, 1) for x in (0, 1)], np.int64)


def _overlaps(cells, level, cell_index, tri, lo, size0, tri_index, coarse=None):
    """Pairs (cell, triangle) that overlap at `level`: the given candidate pairs, or at level 0 the
    coarse cells each triangle's box covers (`coarse`: cells per axis, cells ordered x fastest)."""
    size = size0 / 2**level
    if tri_index is None:
        a = np.clip(np.floor((tri.min(axis=1) - lo) / size).astype(np.int64), 0, coarse - 1)
        b = np.clip(np.floor((tri.max(axis=1) - lo) / size).astype(np.int64), 0, coarse - 1)
        span = b - a + 1
        count = span.prod(axis=1)
        tri_index = np.repeat(np.arange(len(tri)), count)
        local = np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count, count)
        s, first = span[tri_index], a[tri_index]
        ix = first[:, 0] + local % s[:, 0]
        iy = first[:, 1] + (local // s[:, 0]) % s[:, 1]
        iz = first[:, 2] + local // (s[:, 0] * s[:, 1])
        cell_index = ix + coarse[0] * (iy + coarse[1] * iz)
    if not len(cell_index):
        return cell_index, tri_index
    box_lo = lo + cells[cell_index] * size
    hit = triangles_overlap_boxes(tri[tri_index], box_lo, box_lo + size)
    return cell_index[hit], tri_index[hit]


def _largest_split(leaves, level, cells, order, budget) -> int:
    """How many cells of `order` can be split (into 8) with the corners of all leaves within budget."""
    def corners_if(k):
        trial = leaves + [(level, cells[np.setdiff1d(order, order[:k])])]
        if k:
            children = (cells[order[:k]][:, None, :] * 2 + _OCTANTS[None]).reshape(-1, 3)
            trial.append((level + 1, children))  # an upper bound: every child as if it held geometry
        return _corner_count(trial)

    if corners_if(len(order)) <= budget:
        return len(order)
    a, b = 0, len(order)  # corners_if(a) fits (or a == 0), corners_if(b) does not
    while b - a > 1:
        m = (a + b) // 2
        if corners_if(m) <= budget:
            a = m
        else:
            b = m
    return a


def _lattice(leaves):
    """Corner lattice coordinates at the finest level of `leaves`, with each corner's cell size level."""
    finest = max(level for level, _ in leaves)
    keys, lev = [], []
    for level, cells in leaves:
        if not len(cells):
            continue
        scale = 2 ** (finest - level)
        c = (cells[:, None, :] + _OCTANTS[None]).reshape(-1, 3) * scale
        keys.append(c)
        lev.append(np.full(len(c), level))
    if not keys:
        return np.zeros((0, 3), np.int64), np.zeros(0, np.int64), finest
    return np.concatenate(keys), np.concatenate(lev), finest


def _corner_count(leaves) -> int:
    keys, _, _ = _lattice(leaves)
    return len(np.unique(keys, axis=0)) if len(keys) else 0


def _corners(leaves, lo, size0):
    keys, lev, finest = _lattice(leaves)
    if not len(keys):
        return np.zeros((0, 3)), np.zeros(0)
    # order: z, then y, then x fastest (np.unique sorts rows lexicographically: flip the columns)
    uniq, inverse = np.unique(keys[:, ::-1], axis=0, return_inverse=True)
    finest_level = np.full(len(uniq), -1, np.int64)
    np.maximum.at(finest_level, inverse.ravel(), lev)
    positions = lo + uniq[:, ::-1] * (size0 / 2**finest)
    cell = float(size0.max()) / 2.0**finest_level
    return positions, cell


def place_by_lighting(scene, params: AutoParams, hand_points: np.ndarray | None = None, ctx=None) -> Placement:
    """Placement by geometry on GEOMETRY_SHARE of the budget, then probes inserted where the volume's
    surface irradiance disagrees with irradiance traced there (module docstring, docs/placement.md).

    ctx: a `worker.integrator.BakeContext` of `scene` (built here when None). Returns the generated
    probes, the geometric ones in lattice order then the inserted ones in insertion order, with
    `lighting` = the report of the passes (estimated error before and after, probes per pass, where
    they went). The same scene, parameters (seed included) and hand points give the same bits.
    """
    from lightprobes.sampler import volume_spacing
    from worker.integrator import BakeContext

    if params.target_error is None:
        raise ValueError("params.target_error: placement by lighting needs a target")
    ctx = BakeContext.from_scene(scene) if ctx is None else ctx
    budget = params.max_probes or DEFAULT_MAX_PROBES
    share = replace(params, max_probes=max(1, int(budget * GEOMETRY_SHARE)))
    geometric = place_by_geometry(scene, share, hand_points, ctx.tracer)
    lo, hi, _, min_spacing = _extent(scene, params)
    hand = np.zeros((0, 3)) if hand_points is None else np.asarray(hand_points, np.float64).reshape(-1, 3)
    quality = decision_quality(params)
    known = np.concatenate([hand, geometric.positions])  # decision layouts: hand points first, indices stay
    points, normals, faces = lighting_validation(ctx, scene, params, budget, known)
    report = {"target_error": params.target_error, "validation_points": len(points),
              "decision_rays": params.decision_rays, "geometry_probes": len(geometric.positions), "passes": []}
    if not len(points) or not len(known):
        report.update(error_before=None, error_after=None, inserted=0, met=False, kept="geometry")
        note = "auto.target_error: no visible surface to validate the lighting on; probes were placed by geometry only"
        return replace(geometric, lighting=report, counts={**geometric.counts, "inserted": 0},
                       warnings=[*geometric.warnings, note])
    truth, truth_sigma = _traced_irradiance(ctx, points, normals, quality)
    guide = np.arange(len(points)) % 2 == 0  # choose probes on half the points, estimate on the other half
    baker = _DecisionBake(ctx, quality, scene.sha256)
    names = [m.name for m in scene.materials]
    material = np.asarray(scene.face_material)
    inserted = np.zeros((0, 3))
    served: list[str] = []  # the material of the point each inserted probe serves, in insertion order
    best = (math.inf, 0)  # (estimated error, probes inserted before that pass)
    for pass_index in range(MAX_PASSES + 1):
        volume = baker.volume(np.concatenate([known, inserted]))
        d2, noise = _disagreement(volume, points, normals, truth)
        noise = noise + truth_sigma**2
        error = _estimate(d2[~guide], noise[~guide], truth[~guide], truth_sigma[~guide])
        step = {"probes": len(geometric.positions) + len(inserted), "error": round(error, 5), "inserted": 0}
        report["passes"].append(step)
        best = min(best, (error, len(inserted)))
        room = budget - step["probes"]
        if error <= params.target_error or pass_index == MAX_PASSES or room <= 0:
            break
        k = min(room, max(MIN_PER_PASS, math.ceil(PASS_GROWTH * step["probes"])))
        offset = max(DEFAULT_NORMAL_OFFSET, _bias_of_sampler()) * volume_spacing(volume)
        chosen, at = _insertions(ctx.tracer, np.concatenate([known, inserted]), points[guide], normals[guide],
                                 d2[guide], noise[guide], k, offset, SEPARATION * min_spacing)
        if not len(chosen):
            break
        step["inserted"] = len(chosen)
        served += [names[material[f]] if names else "default" for f in faces[guide][at]]
        inserted = np.concatenate([inserted, chosen])
    # a pass can make things worse (a probe that splits tetrahedra badly): keep the best one measured
    inserted, served = inserted[: best[1]], served[: best[1]]
    before, after = report["passes"][0]["error"], round(best[0], 5)
    kept_error = best[0]  # the choices below compare unrounded estimates
    by_material = {name: served.count(name) for name in sorted(set(served))}
    report.update(error_before=before, error_after=after, inserted=len(inserted), inserted_by_material=by_material,
                  met=after <= params.target_error, kept="lighting")
    counts = {**geometric.counts, "inserted": len(inserted), "placed": len(geometric.positions) + len(inserted)}
    result = Placement(np.concatenate([geometric.positions, inserted]),
                       np.concatenate([geometric.cell, np.full(len(inserted), min_spacing)]), counts,
                       geometric.warnings, report)

    def held_out_error(volume) -> float:
        """A whole-budget layout's estimate on the held-out points, as the passes' are measured."""
        d2, noise = _disagreement(volume, points, normals, truth)
        return _estimate(d2[~guide], noise[~guide] + truth_sigma[~guide] ** 2, truth[~guide], truth_sigma[~guide])

    def keep(error: float, kept: str, **more) -> None:
        report.update(error_after=round(error, 5), inserted=0, inserted_by_material={}, kept=kept,
                      met=round(error, 5) <= params.target_error, **more)

    if not report["met"] and budget > share.max_probes:
        # short of the target: geometry alone on the whole budget may do better where the lighting
        # passes found little to fix (small budgets); the held-out points decide
        whole = place_by_geometry(scene, replace(params, max_probes=budget), hand_points, ctx.tracer)
        error = held_out_error(baker.volume(np.concatenate([hand, whole.positions])))
        report["geometry_only_error"] = round(error, 5)
        if error < kept_error:
            kept_error = error
            keep(error, "geometry")
            result = Placement(whole.positions, whole.cell, {**whole.counts, "inserted": 0}, whole.warnings, report)
    # short of the target, and alone in its layout with no hand points (else no whole grid)
    alone = params.whole_grid and not len(hand)
    grids: list[dict] = []

    def candidate(layout, align: str, read: str) -> None:
        """Measure a whole-budget grid, read on its lattice or (`read` "mesh") as points; keep it where
        it estimates lowest of all so far."""
        nonlocal kept_error, result
        as_grid = read != "mesh"
        try:
            volume = baker.volume(layout if as_grid else layout.positions)
        except LayoutError:  # every probe inside geometry: no candidate
            return
        error = held_out_error(volume)
        entry = {"align": align, "read": read, "resolution": [int(c) for c in layout.grid_shape],
                 **({"refined": len(layout.grid_refined)} if layout.grid_refined else {}),
                 "probes": len(layout.positions), "error": round(error, 5)}
        grids.append(entry)
        if error < kept_error:
            kept_error = error
            keep(error, "grid" if as_grid else "grid points", kept_grid=entry)
            result = _whole_grid(layout, {"inserted": 0, "levels": 1 if layout.grid_refined else 0}, [], report)
            if not as_grid:  # its probes as points: no grid for the layout to name
                result.grid = None

    for align in GRID_ALIGNS if alone and not report["met"] else ():
        uniform = budget_grid(lo, hi, budget, min_spacing, align)
        # a whole grid is read on its lattice (docs/interpolation.md §5), which an irregular layout
        # cannot be; its probes as points, on the mesh: which reads better depends on the scene
        for read in ("lattice", "mesh") if uniform is not None else ():
            candidate(uniform, align, read)
    for align in GRID_ALIGNS if alone and not report["met"] else ():
        # a grid with the cells split where the light needs them, read on its lattice (docs/refined-lattice.md)
        refined = refined_grid(baker, lo, hi, budget, min_spacing, align, points[guide], normals[guide])
        if refined is not None:
            candidate(refined, align, "refined lattice")
    if grids:
        report["grids"] = grids
    why = ["met"] if report["met"] else []
    if report["kept"] in ("grid", "grid points"):
        why.append(f"kept {describe_grid(report['kept_grid'])}: it estimated lower")
    else:
        if not report["met"]:
            why.append("budget spent" if len(result.positions) >= budget else "no more places it helps")
        if report["kept"] == "geometry":
            why.append("kept geometry alone on the whole budget: it estimated lower")
    note = (f"auto: by lighting error, estimated surface error {before:.3g} -> {report['error_after']:.3g} (target "
            f"{params.target_error:.3g}, {', '.join(why)}), {report['inserted']} probes inserted in "
            f"{sum(1 for s in report['passes'] if s['inserted'])} passes over {len(points)} validation points")
    return replace(result, warnings=[note, *result.warnings])


def decision_quality(params: AutoParams):
    """The deciding bake's `Quality`: `decision_rays` a probe, production's bounces and depth maps."""
    from worker.quality import PRESETS, Quality

    production = PRESETS["production"]
    return Quality(rays_per_probe=params.decision_rays, max_bounces=production.max_bounces,
                   depth_resolution=production.depth_resolution, seed=params.seed)


def lighting_validation(ctx, scene, params: AutoParams, budget: int, viewpoints: np.ndarray):
    """Placement by lighting's validation points for `budget` probes (`validation_points` seen from
    `viewpoints`, their count from the budget, its own stream of the bake seed): points, normals, faces."""
    lo, hi, _, min_spacing = _extent(scene, params)
    rng = np.random.default_rng([params.seed, 0x706C6163])
    count = params.validation_points or int(np.clip(VALIDATION_PER_PROBE * budget, MIN_VALIDATION_POINTS,
                                                    MAX_VALIDATION_POINTS))
    return validation_points(ctx.tracer, scene, viewpoints, count, lo, hi, min_spacing, rng)


#: The budget grids placement by lighting measures: probes at the centres of cells that tile the bounds
#: (half a cell off their walls, as the Cornell box's best benchmark grid), or on the corners of cells
#: that tile the bounds less 1% a side (the atriums' benchmark grids: their layers start in the walls,
#: and classification moves those probes into the rooms). Neither is better everywhere (docs/placement.md).
GRID_ALIGNS = ("centres", "bounds")
#: The "bounds" grid's margin, a share of the extent on each side.
GRID_MARGIN = 0.01


def budget_grid(lo: np.ndarray, hi: np.ndarray, budget: int, min_spacing: float, align: str = "centres"):
    """The uniform grid over [lo, hi] with the most probes within `budget`, spacings near equal and no
    smaller than `min_spacing` (but on an axis shorter than that, where two probes are the least a grid
    has): a `lightprobes.layout.Layout` (grid_shape set), or None when fewer than two probes an axis fit
    (or float32 cannot tell them apart, on flat bounds). `align` (GRID_ALIGNS): "centres" puts the
    probes at the centres of cells tiling the bounds, "bounds" on the corners of cells tiling the
    bounds less GRID_MARGIN a side."""
    from lightprobes.layout import grid

    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    if align == "bounds":
        lo, hi = lo + GRID_MARGIN * (hi - lo), hi - GRID_MARGIN * (hi - lo)
    extent = hi - lo
    gaps = 0 if align == "centres" else 1  # probes per axis = spans + gaps: spacing = extent / spans

    def spacing(m):
        return extent / np.maximum(m - gaps, 1)

    side = max((float(np.prod(extent)) / budget) ** (1.0 / 3.0), min_spacing)
    m = np.maximum(2, np.floor(extent / side + 0.5).astype(np.int64) + gaps)
    m = np.minimum(m, np.maximum(2, np.floor(extent / min_spacing).astype(np.int64) + gaps))
    while np.prod(m) > budget and m.max() > 2:
        m[int(np.argmin(np.where(m > 2, spacing(m), np.inf)))] -= 1  # the axis with the finest spacing first
    if np.prod(m) > budget:
        return None
    step = spacing(m)
    first, last = (lo + step / 2, hi - step / 2) if align == "centres" else (lo, hi)
    try:
        return grid(first, last, resolution=[int(c) for c in m - 1])
    except LayoutError:
        return None


#: A refined grid's base takes this share of the budget; its cells where the light changes most are
#: then split until the budget is spent (docs/refined-lattice.md).
REFINED_BASE_SHARE = 0.35


def refined_grid(baker, lo, hi, budget: int, min_spacing: float, align: str, points, normals):
    """A `budget_grid` on REFINED_BASE_SHARE of the budget with the cells split (`refine`) where its
    lattice and the lattice of the grid split everywhere disagree most at the surface points (M, 3)
    with normals, their squared luminance differences summed per cell, until the budget is spent; or
    None: no base, nothing split, or the base split everywhere fits the budget (the uniform grid then
    is a candidate as such). Both layouts are traced by `baker` (a `_DecisionBake`)."""
    from lightprobes.layout import cell_nodes, refine, refined_nodes
    from lightprobes.sampler import grid_cells, sample
    from worker.lighting import LUMINANCE

    base = budget_grid(lo, hi, int(budget * REFINED_BASE_SHARE), 2.0 * min_spacing, align)
    if base is None or not len(points):
        return None
    shape = np.asarray(base.grid_shape, np.int64)
    cells = int(np.prod(shape))
    if base.probe_count + refined_nodes(shape, np.arange(cells)).sum() <= budget:
        return None
    try:
        coarse, fine = baker.volume(base), baker.volume(refine(base, range(cells)))
    except LayoutError:
        return None
    d2 = (sample(coarse, points, normals).irradiance @ LUMINANCE - sample(fine, points, normals).irradiance @ LUMINANCE) ** 2
    ijk = grid_cells((base.grid_min, base.grid_max, shape), points)[1]
    score = np.bincount(ijk[:, 0] + shape[0] * (ijk[:, 1] + shape[1] * ijk[:, 2]), d2, minlength=cells)
    room = budget - base.probe_count
    order = np.argsort(-score, kind="stable")
    taken = np.zeros((2 * shape[2] + 1, 2 * shape[1] + 1, 2 * shape[0] + 1), bool)
    taken[::2, ::2, ::2] = True  # the grid's probes: a split adds none of them
    taken = taken.ravel()
    chosen, count = [], 0
    for c, nodes in zip(order, cell_nodes(shape, order), strict=True):
        if score[c] <= 0.0:
            break
        new = nodes[~taken[nodes]]
        if count + len(new) > room:
            break
        taken[new] = True
        count += len(new)
        chosen.append(int(c))
    return refine(base, chosen) if chosen else None


def describe_grid(entry: dict) -> str:
    """'a uniform 10x10x10 grid of cell centres, read on its lattice' for a `report["grids"]` entry."""
    shape = "x".join(str(c + 1) for c in entry["resolution"])
    where = "of cell centres" if entry["align"] == "centres" else "over the bounds"
    if entry["read"] == "refined lattice":
        return f"a {shape} grid {where} with {entry['refined']} cells split in two, read on its lattice"
    read = "read on its lattice" if entry["read"] == "lattice" else "its probes read on the mesh"
    return f"a uniform {shape} grid {where}, {read}"


#: Inserted probes sit at least this × the volume's spacing off their surface (the sampler's normal bias
#: moves a surface point that far before it looks probes up: a probe there answers for the point).
DEFAULT_NORMAL_OFFSET = 0.25


def _bias_of_sampler() -> float:
    from lightprobes.sampler import DEFAULT_BLEND

    return float(DEFAULT_BLEND.normal_bias)


def validation_points(tracer, scene, viewpoints: np.ndarray, count: int, lo: np.ndarray, hi: np.ndarray,
                      lift: float, rng: np.random.Generator):
    """Points on and just off the visible sides of the non-emissive faces within [lo, hi], by area.

    A side is visible when one of its VIEWPOINTS nearest `viewpoints` (probes, in free air) inside the
    bounds sees it unoccluded: a probe moved out through a wall on the bounds (the outside of a building)
    sees surfaces no one inside does. LIFTED_SHARE of the points move off their side by up to `lift` (half the free distance at
    most). Returns points float64 (M, 3), that side's unit normals (M, 3) and faces int64 (M,), M ≤ count.
    """
    from scipy.spatial import cKDTree

    empty = np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.int64)
    emission = [np.any(np.asarray(m.emission) > 0) for m in scene.materials]
    emissive = np.asarray(emission, bool)[np.asarray(scene.face_material)] if emission else np.zeros(
        len(tracer.faces), bool)
    tri = tracer.vertices[tracer.faces]
    area = np.where(emissive | ~_meets_bounds(tri, lo, hi), 0.0, tracer.face_areas)
    viewpoints = viewpoints[np.all((viewpoints > lo) & (viewpoints < hi), axis=1)]
    if area.sum() <= 0 or not len(viewpoints) or count < 1:
        return empty
    tree = cKDTree(viewpoints)
    k = min(VIEWPOINTS, len(viewpoints))
    found = []
    for _round in range(8):  # each round keeps the visible share of its candidates; bounded for closed scenes
        f = rng.choice(len(area), size=4 * count, p=area / area.sum())
        u = rng.random((len(f), 2))
        flip = u.sum(axis=1) > 1
        u[flip] = 1 - u[flip]
        t = tri[f]
        p = t[:, 0] + u[:, :1] * (t[:, 1] - t[:, 0]) + u[:, 1:] * (t[:, 2] - t[:, 0])
        n = tracer.face_normals[f] * rng.choice([-1.0, 1.0], size=len(f))[:, None]
        candidate = np.all((p >= lo) & (p <= hi), axis=1)
        near = tree.query(p, k=k)[1].reshape(len(p), k)
        seen = np.zeros(len(f), bool)
        for j in range(k):
            d = viewpoints[near[:, j]] - p
            dist = np.linalg.norm(d, axis=1)
            d /= np.maximum(dist, 1e-300)[:, None]
            ask = candidate & ~seen & (np.einsum("ij,ij->i", d, n) > 1e-3) & (dist > tracer.epsilon)
            hidden = tracer.occluded(p[ask] + tracer.epsilon * n[ask], d[ask], dist[ask] - tracer.shadow_shorten)
            seen[np.flatnonzero(ask)[~hidden]] = True
        found.append((p[seen], n[seen], f[seen]))
        if sum(len(x[0]) for x in found) >= count:
            break
    points, normals, faces = (np.concatenate(x)[:count] for x in zip(*found, strict=True))
    if not len(points):
        return empty
    height = np.where(rng.random(len(points)) < LIFTED_SHARE, rng.random(len(points)) * lift, 0.0)
    lifted = np.flatnonzero(height > 0)
    if len(lifted):
        free = tracer.intersect(points[lifted] + tracer.epsilon * normals[lifted], normals[lifted]).t
        height[lifted] = np.minimum(height[lifted], 0.5 * free)
    return points + height[:, None] * normals, normals, faces.astype(np.int64)


def _rms_luminance(sh: np.ndarray) -> np.ndarray:
    """RMS over the integrator's error normals of the luminance irradiance of radiance SH (P, 9, 3) ->
    (P,): the scale that turns `trace_probes`' relative error into an absolute one."""
    from lightprobes.sh import irradiance
    from worker.integrator import ERROR_NORMALS
    from worker.lighting import LUMINANCE
    from worker.sampling import spherical_fibonacci

    e = irradiance(np.asarray(sh, np.float64), spherical_fibonacci(ERROR_NORMALS)) @ LUMINANCE
    return np.sqrt(np.mean(e**2, axis=1))


def _traced_irradiance(ctx, points, normals, quality):
    """Luminance irradiance E(x, n) traced at the validation points by the bake's integrator and its
    standard error, float64 (M,) each; each point draws its own random numbers."""
    from lightprobes.sh import irradiance_paired
    from worker.integrator import trace_probes
    from worker.lighting import LUMINANCE

    origin = points + (SURFACE_OFFSET * ctx.tracer.extent) * normals
    sh, error = trace_probes(ctx, origin, VALIDATION_KEY_BASE + np.arange(len(points)), quality)
    return irradiance_paired(sh, normals) @ LUMINANCE, error * _rms_luminance(sh)


def _disagreement(volume, points, normals, truth):
    """Squared difference of the volume's luminance E(x, n) from `truth` and the variance of the volume's
    side of it (its probes' own error, blended with the sampler's weights), (M,) each."""
    from lightprobes.sampler import sample
    from worker.lighting import LUMINANCE

    s = sample(volume, points, normals)
    probe_sigma = np.asarray(volume.probe_error, np.float64) * _rms_luminance(volume.probe_sh)
    variance = ((s.weights * probe_sigma[s.probes]) ** 2).sum(axis=1)
    return (s.irradiance @ LUMINANCE - truth) ** 2, variance


def _estimate(d2, noise, truth, truth_sigma) -> float:
    """Surface error with the noise taken out: E(e − t)² = bias² + σ², so mean σ² comes off the mean
    squared difference, and the truth's own σ² off its mean square (as bench/receivers.py does)."""
    if not len(d2):
        return 0.0
    scale = max(float(np.mean(truth**2) - np.mean(truth_sigma**2)), 1e-300)
    return float(np.sqrt(max(0.0, float(np.mean(d2) - np.mean(noise))) / scale))


def _insertions(tracer, probes, points, normals, d2, noise, k, offset, separation):
    """Up to k new probes, offset along the normal from the validation points the volume misses most
    (significantly: beyond SIGNIFICANCE standard errors), each at least `separation` from every probe.
    Returns positions (K, 3) and the index of the point each serves (K,)."""
    from scipy.spatial import cKDTree

    from lightprobes.volume import FLAG_VALID
    from worker.classify import classify_probes

    worth = d2 - SIGNIFICANCE**2 * noise
    candidate = np.flatnonzero(worth > 0)
    if not len(candidate):
        return np.zeros((0, 3)), np.zeros(0, np.int64)
    order = candidate[np.lexsort((candidate, -(d2 - noise)[candidate]))][: 8 * k]
    p, n = points[order], normals[order]
    free = tracer.intersect(p + tracer.epsilon * n, n).t  # never through the wall in front
    target = p + np.minimum(offset, 0.5 * free)[:, None] * n
    classified = classify_probes(tracer, target, spacing=np.full(len(target), 2.0 * offset))
    valid = (classified.flags & FLAG_VALID) != 0
    target = classified.positions
    clear = cKDTree(probes).query(target)[0] >= separation
    chosen: list[int] = []
    for i in np.flatnonzero(valid & clear):
        if chosen and np.min(np.linalg.norm(target[chosen] - target[i], axis=1)) < separation:
            continue
        chosen.append(int(i))
        if len(chosen) == k:
            break
    return target[chosen].reshape(-1, 3), order[chosen]


class _DecisionBake:
    """The deciding bake of layouts that grow by appending probes: each probe is traced once for its
    index and position (a probe's result depends on nothing else); depth maps again when their range
    changes."""

    def __init__(self, ctx, quality, scene_sha256: str):
        self.ctx, self.quality, self.scene_sha256 = ctx, quality, scene_sha256
        self.irradiance: dict[tuple, tuple[np.ndarray, float]] = {}
        self.depth: dict[tuple, np.ndarray] = {}

    def volume(self, positions):
        """The volume of probes at `positions` (P, 3), or of a `Layout`: a whole grid's is classified
        and meshed as that grid, and the volume names it, as a bake of it does."""
        from lightprobes.layout import Layout
        from lightprobes.sampler import layout_grid_metadata
        from lightprobes.volume import FLAG_VALID
        from worker.tasks import assemble_volume, bake_metadata, depth_batch, irradiance_batch, prepare_probes

        layout = positions if isinstance(positions, Layout) else Layout(np.asarray(positions, np.float64))
        positions = layout.positions
        setup = prepare_probes(self.ctx, layout, self.quality)
        n, r = len(positions), self.quality.depth_resolution
        sh, error, depth = np.zeros((n, 9, 3)), np.zeros(n), np.zeros((n, r, r, 2), np.float32)
        valid = np.flatnonzero((setup.flags & FLAG_VALID) != 0)
        keys = [(int(i), setup.positions[i].tobytes()) for i in valid]
        todo = np.array([i for i, key in zip(valid, keys, strict=True) if key not in self.irradiance], np.int64)
        if len(todo):
            batch = irradiance_batch(self.ctx, setup.positions[todo], todo, self.quality)
            for j, i in enumerate(todo):
                self.irradiance[(int(i), setup.positions[i].tobytes())] = (batch.sh[j], float(batch.error[j]))
        depth_keys = [(*key, float(setup.depth_max[i])) for i, key in zip(valid, keys, strict=True)]
        todo = np.array([i for i, key in zip(valid, depth_keys, strict=True) if key not in self.depth], np.int64)
        if len(todo):
            maps = depth_batch(self.ctx, setup.positions[todo], todo, setup.depth_max[todo], self.quality).depth
            for j, i in enumerate(todo):
                self.depth[(int(i), setup.positions[i].tobytes(), float(setup.depth_max[i]))] = maps[j]
        for i, key, depth_key in zip(valid, keys, depth_keys, strict=True):
            sh[i], error[i] = self.irradiance[key]
            depth[i] = self.depth[depth_key]
        metadata = {**bake_metadata(self.scene_sha256, self.quality, created="1970-01-01T00:00:00Z"),
                    **layout_grid_metadata(layout)}
        return assemble_volume(setup, sh, error, depth, metadata)


#: Placements by lighting already made in this process (the service places a layout when it is created
#: and again when its bake starts): (scene sha256, parameters, hand points) -> Placement.
_LIGHTING_CACHE: dict[tuple, Placement] = {}
_LIGHTING_CACHE_SIZE = 8


def place(scene, params: AutoParams, hand_points: np.ndarray | None = None, tracer=None) -> Placement:
    """Placement by lighting when `params.target_error` is set, else by geometry: a whole grid where the
    placed probes are the layout (`params.whole_grid`, no hand points), else the octree's."""
    if params.target_error is None:
        if params.whole_grid and (hand_points is None or not len(hand_points)):
            whole = grid_by_geometry(scene, params, tracer)
            if whole is not None:
                return whole
        return place_by_geometry(scene, params, hand_points, tracer)
    hand = b"" if hand_points is None else np.asarray(hand_points, np.float64).tobytes()
    key = (scene.sha256, tuple(v.tobytes() if isinstance(v, np.ndarray) else v for v in vars(params).values()),
           hand)
    known = _LIGHTING_CACHE.get(key)
    if known is None:
        known = place_by_lighting(scene, params, hand_points)
        while len(_LIGHTING_CACHE) >= _LIGHTING_CACHE_SIZE:
            _LIGHTING_CACHE.pop(next(iter(_LIGHTING_CACHE)))
        _LIGHTING_CACHE[key] = known
    return replace(known, positions=known.positions.copy(), cell=known.cell.copy())


class Placer:
    """The `place` callable `lightprobes.layout.layout_from_spec` takes, for `scene`: (positions,
    warnings, grid), grid the whole grid the positions are (`Placement.grid`) or None; `alone` says
    whether the placed probes are the whole layout (no grid part, no removals). After a call,
    `lighting` holds the report of placement by lighting (None for placement by geometry)."""

    def __init__(self, scene, tracer=None):
        self.scene, self.tracer = scene, tracer
        self.lighting: dict | None = None

    def __call__(self, auto: dict, hand_points: np.ndarray, alone: bool = True):
        params = replace(params_from_spec(auto), whole_grid=alone)
        placement = place(self.scene, params, hand_points, self.tracer)
        self.lighting = placement.lighting
        c = placement.counts
        octree = (f"{c['generated']} octree corners to level {c['levels']}, {c.get('relocated', 0)} moved out of "
                  f"geometry, {c.get('inside', 0)} dropped inside it, {c.get('near_hand_points', 0)} dropped near "
                  f"hand-placed points" + (f", {c['merged']} merged onto others" if c.get("merged") else ""))
        if placement.summary is not None:
            summary = placement.summary
        elif placement.lighting is None:
            summary = f"auto: placed {c['placed']} probes by geometry ({octree})"
        elif "kept_grid" in placement.lighting:
            summary = f"auto: placed {c['placed']} probes as {describe_grid(placement.lighting['kept_grid'])}"
        else:
            summary = (f"auto: placed {c['placed']} probes, {c['placed'] - c['inserted']} by geometry ({octree}) "
                       f"and {c['inserted']} by lighting error")
        return placement.positions, [summary, *placement.warnings], placement.grid


def placer(scene, tracer=None) -> Placer:
    """The `place` callable for `scene` (see `Placer`)."""
    return Placer(scene, tracer)
