"""Probe layouts: grids, explicit points, removals, merging, validation (DESIGN §2 "Grid layout").

A layout is an ordered list of probe positions. Order is part of the contract: grid probes first
(x fastest, then y, then z), then explicit points in the order given, then removals applied by index
into that combined list; probe i of the volume is probe i of the layout.

Errors are `LayoutError(field, reason)` with the field path of the HTTP body (DESIGN §4):
``grid.min[0]``, ``grid.resolution[1]``, ``grid.spacing``, ``points[3][2]``, ``remove[0]``.

Duplicates: after removals, a probe closer than ``DUPLICATE_EPSILON`` × (the layout's bounding-box
diagonal) to an earlier probe is dropped (the first is kept) and a warning says which. Exact
duplicates are always merged, whatever the extent.

Float32: the volume stores positions as float32, so probes that are distinct but round to the same
float32 point (a small layout far from the origin: 1 mm apart at 1e6) are refused, naming the pair.
"""

from __future__ import annotations

import builtins
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial import cKDTree

from lightprobes.errors import FieldError

#: Default limit on the number of probes in one layout (the service passes its own setting).
MAX_PROBES = 1_000_000
#: Probes closer than this fraction of the layout's bounding-box diagonal are duplicates. Far below
#: any useful probe spacing (1e-6 relative spacing still counts as distinct), far above float64
#: rounding of coordinates (~1e-16 relative).
DUPLICATE_EPSILON = 1e-9
#: Coordinates beyond this are refused: volumes store float32 positions, and squared distances of
#: larger ones overflow float64 in the duplicate search. Matches the scene loader's bound.
MAX_COORDINATE = 1e12


class LayoutError(FieldError):
    """A layout field is invalid. `field` names it (e.g. ``"grid.resolution[1]"``, ``"points[3][2]"``)."""


class ProbeLimitError(LayoutError):
    """The layout has (or a spacing would make) more probes than `limit` allows."""

    def __init__(self, field: str, reason: str, limit: int):
        super().__init__(field, reason)
        self.limit = limit


@dataclass
class Layout:
    """Probe positions in layout order (grid probes first, x fastest, then explicit points).

    positions  : float64 (N, 3)
    grid_shape : (nx, ny, nz) cell counts when the layout is exactly one grid with nothing added or
                 removed (the mesh then splits cells explicitly instead of running Delaunay), else None
    grid_min, grid_max : float64 (3,) of that grid, else None
    warnings   : human-readable notes (merged duplicates, ...)
    grid_refined : cells of that grid split in two along each axis (`refine`), as linear cell
                 indices (x fastest), ascending; their new probes follow the grid's
    """

    positions: np.ndarray
    grid_shape: tuple[int, int, int] | None = None
    grid_min: np.ndarray | None = None
    grid_max: np.ndarray | None = None
    warnings: list[str] = field(default_factory=list)
    grid_refined: tuple[int, ...] = ()

    @property
    def probe_count(self) -> int:
        return int(self.positions.shape[0])

    @property
    def is_grid(self) -> bool:
        return self.grid_shape is not None


def _finite_vector(value, name: str, length: int = 3) -> np.ndarray:
    """A length-`length` float64 vector, or LayoutError naming the bad component."""
    if isinstance(value, (str, bytes)) or not isinstance(value, (Sequence, np.ndarray)):
        raise LayoutError(name, f"expected {length} numbers, got {type(value).__name__}")
    if len(value) != length:
        raise LayoutError(name, f"expected {length} numbers, got {len(value)}")
    out = np.empty(length, dtype=np.float64)
    for i, v in enumerate(value):
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
            raise LayoutError(f"{name}[{i}]", f"expected a number, got {type(v).__name__}")
        if not math.isfinite(float(v)):
            raise LayoutError(f"{name}[{i}]", f"must be finite, got {v}")
        if abs(float(v)) > MAX_COORDINATE:
            raise LayoutError(f"{name}[{i}]", f"must be within ±{MAX_COORDINATE:g}, got {v}")
        out[i] = float(v)
    return out


def _per_axis(value, name: str) -> list:
    """A scalar or a 3-sequence as a list of 3 (scalars apply to every axis)."""
    if isinstance(value, (Sequence, np.ndarray)) and not isinstance(value, (str, bytes)):
        if len(value) != 3:
            raise LayoutError(name, f"expected a number or 3 numbers, got {len(value)}")
        return [(v, f"{name}[{i}]") for i, v in enumerate(value)]
    return [(value, name)] * 3


def _check_count(count: int, max_probes: int, name: str) -> None:
    if count > max_probes:
        raise ProbeLimitError(name, f"{count} probes, over the limit of {max_probes}", max_probes)


def grid(min, max, resolution=None, spacing=None, max_probes: int = MAX_PROBES) -> Layout:
    """Probes on the corners of a box split into cells (DESIGN §2).

    min, max   : 3 finite numbers each, min < max on every axis
    resolution : cells per axis, an int or (nx, ny, nz), each ≥ 1
    spacing    : instead of resolution, the wanted distance between probes, a number or 3, each > 0;
                 the resolution is then ``max(1, floor((max - min) / spacing + 0.5))`` per axis (halves round up), so the
                 box stays the hull and the actual spacing is (max - min) / resolution
    Returns a Layout of (nx+1)(ny+1)(nz+1) probes, x fastest, then y, then z, with grid_shape set.
    """
    lo = _finite_vector(min, "grid.min")
    hi = _finite_vector(max, "grid.max")
    for axis in range(3):
        if not lo[axis] < hi[axis]:
            raise LayoutError(f"grid.max[{axis}]", f"must be greater than grid.min[{axis}] ({lo[axis]} ≥ {hi[axis]})")
    if (resolution is None) == (spacing is None):
        raise LayoutError("grid.resolution", "give exactly one of resolution and spacing")
    cells = []
    if resolution is not None:
        for v, name in _per_axis(resolution, "grid.resolution"):
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
                raise LayoutError(name, f"expected a positive integer, got {type(v).__name__}")
            if not math.isfinite(float(v)) or float(v) != int(v) or int(v) < 1:
                raise LayoutError(name, f"expected a positive integer, got {v}")
            cells.append(int(v))
    else:
        for axis, (v, name) in enumerate(_per_axis(spacing, "grid.spacing")):
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
                raise LayoutError(name, f"expected a positive number, got {type(v).__name__}")
            if not math.isfinite(float(v)) or float(v) <= 0.0:
                raise LayoutError(name, f"expected a positive finite number, got {v}")
            n = (hi[axis] - lo[axis]) / float(v)
            if not math.isfinite(n) or n > max_probes:
                raise ProbeLimitError(name, f"spacing {v} gives over {max_probes} cells on axis {axis}", max_probes)
            cells.append(builtins.max(1, math.floor(n + 0.5)))  # halves up, not Python's to-even
    cells_field = "grid.resolution" if resolution is not None else "grid.spacing"
    _check_count(math.prod(c + 1 for c in cells), max_probes, cells_field)
    axes = [np.linspace(lo[a], hi[a], cells[a] + 1) for a in range(3)]
    # Exact bounds at the ends, whatever linspace rounds to in between.
    for a in range(3):
        axes[a][0], axes[a][-1] = lo[a], hi[a]
        _check_float32_axis(axes[a], a, cells_field)
    z, y, x = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
    positions = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    return Layout(positions, grid_shape=(cells[0], cells[1], cells[2]), grid_min=lo, grid_max=hi)



def points(pts, max_probes: int = MAX_PROBES) -> Layout:
    """Explicit probes in the order given.

    pts : a sequence of [x, y, z] (or float array (N, 3)), finite, N ≥ 1
    """
    if isinstance(pts, np.ndarray):
        arr = np.asarray(pts, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[1] != 3:
            raise LayoutError("points", f"expected shape (N, 3), got {arr.shape}")
        bad = np.argwhere(~np.isfinite(arr))
        if len(bad):
            i, j = bad[0]
            raise LayoutError(f"points[{i}][{j}]", f"must be finite, got {arr[i, j]}")
        far = np.argwhere(np.abs(arr) > MAX_COORDINATE)
        if len(far):
            i, j = far[0]
            raise LayoutError(f"points[{i}][{j}]", f"must be within ±{MAX_COORDINATE:g}, got {arr[i, j]}")
    else:
        if isinstance(pts, (str, bytes)) or not isinstance(pts, Sequence):
            raise LayoutError("points", f"expected a list of [x, y, z], got {type(pts).__name__}")
        _check_count(len(pts), max_probes, "points")
        arr = np.array([_finite_vector(p, f"points[{i}]") for i, p in enumerate(pts)], dtype=np.float64)
    if arr.shape[0] == 0:
        raise LayoutError("points", "a layout needs at least one probe")
    _check_count(arr.shape[0], max_probes, "points")
    arr = arr.reshape(-1, 3)
    clash = float32_collision(arr)
    if clash is not None:
        raise LayoutError(f"points[{clash[1]}]", _float32_reason(arr[list(clash)], clash))
    return Layout(arr)


def combine(*layouts: Layout, remove: Sequence[int] = (), max_probes: int = MAX_PROBES) -> Layout:
    """Concatenate layouts in order, drop probes by index, merge duplicates.

    remove : indices into the concatenated list (before duplicates are merged), each in [0, N)
    The result keeps grid_shape/min/max only when it is a single grid with nothing removed or merged.
    """
    if not layouts:
        raise LayoutError("grid", "a layout needs a grid or points")
    positions = np.concatenate([lay.positions for lay in layouts], axis=0)
    warnings = [w for lay in layouts for w in lay.warnings]
    n = positions.shape[0]
    _check_count(n, max_probes, "points")
    keep = np.ones(n, dtype=bool)
    for k, idx in enumerate(remove):
        if isinstance(idx, bool) or not isinstance(idx, (int, np.integer)):
            raise LayoutError(f"remove[{k}]", f"expected an integer index, got {type(idx).__name__}")
        if not 0 <= idx < n:
            raise LayoutError(f"remove[{k}]", f"index {idx} is out of range for {n} probes")
        keep[idx] = False
    if not keep.any():
        raise LayoutError("remove", "removes every probe; a layout needs at least one")
    kept = np.flatnonzero(keep)
    merged, dropped = merge_duplicates(positions[kept])
    for j, first in dropped:
        warnings.append(f"probe {kept[j]} duplicates probe {kept[first]} and was merged into it")
    clash = float32_collision(merged)
    if clash is not None:  # across parts (a point onto a grid probe); each part was checked alone
        raise LayoutError("points", _float32_reason(merged[list(clash)], clash))
    pure = len(layouts) == 1 and layouts[0].is_grid and len(kept) == n and not dropped
    if pure:
        only = layouts[0]
        return Layout(positions, only.grid_shape, only.grid_min, only.grid_max, warnings, only.grid_refined)
    return Layout(merged, warnings=warnings)


def cell_nodes(shape, cells) -> np.ndarray:
    """int64 (len(cells), 27): the nodes of each of `cells` (linear cell indices, x fastest) on the fine
    lattice of a grid of `shape` cells split once along each axis, as linear indices of that lattice
    ((2nx+1)(2ny+1)(2nz+1) nodes, x fastest); the cell's eight corners, grid probes, among them."""
    nx, ny, nz = (int(c) for c in shape)
    cells = np.asarray(cells, np.int64).reshape(-1)
    step = np.arange(3)
    x = 2 * (cells % nx)[:, None] + step
    y = 2 * ((cells // nx) % ny)[:, None] + step
    z = 2 * (cells // (nx * ny))[:, None] + step
    nodes = x[:, None, None, :] + (2 * nx + 1) * (y[:, None, :, None] + (2 * ny + 1) * z[:, :, None, None])
    return nodes.reshape(len(cells), 27)


def refined_nodes(shape, cells) -> np.ndarray:
    """bool (2nz+1, 2ny+1, 2nx+1) over the lattice of a grid of `shape` cells split once along each
    axis: the nodes a refinement of `cells` (linear cell indices, x fastest) adds. A node is added when
    it is not a grid probe and lies on a split cell (inside it, or on its faces or edges); every other
    node of the fine lattice is the grid's trilinear value there (docs/refined-lattice.md)."""
    nx, ny, nz = (int(c) for c in shape)
    touched = np.zeros((2 * nz + 1, 2 * ny + 1, 2 * nx + 1), bool)
    touched.ravel()[cell_nodes(shape, cells).ravel()] = True
    touched[::2, ::2, ::2] = False
    return touched


def refine(layout: Layout, cells: Sequence[int]) -> Layout:
    """A whole-grid layout with `cells` (linear cell indices, x fastest) split in two along each axis:
    the grid's probes, then the nodes `refined_nodes` adds, in the fine lattice's order (x fastest)."""
    if not layout.is_grid or layout.grid_refined:
        raise LayoutError("grid", "only a whole grid, not yet refined, can be refined")
    shape = np.asarray(layout.grid_shape, np.int64)
    ids = np.unique(np.asarray(list(cells), np.int64))
    if len(ids) and (ids[0] < 0 or ids[-1] >= np.prod(shape)):
        raise LayoutError("refined", f"cell indices must lie in [0, {int(np.prod(shape))})")
    step = (layout.grid_max - layout.grid_min) / (2 * shape)
    for a in range(3) if len(ids) else ():  # the half cells' planes, as `grid` checks its own
        _check_float32_axis(layout.grid_min[a] + np.arange(2 * shape[a] + 1) * step[a], a, "refined")
    added = refined_nodes(shape, ids)
    z, y, x = np.nonzero(added)
    fine = layout.grid_min + np.stack([x, y, z], axis=1) * step
    positions = np.concatenate([layout.positions, fine], axis=0)
    return Layout(positions, layout.grid_shape, layout.grid_min, layout.grid_max, list(layout.warnings),
                  tuple(int(i) for i in ids))


def _check_float32_axis(values: np.ndarray, axis: int, field: str) -> None:
    """Refuse (LayoutError naming `field`) a grid's planes along `axis` that float32 cannot tell apart."""
    same = np.flatnonzero(np.diff(values.astype(np.float32)) == 0)
    if len(same):
        raise LayoutError(field, _float32_reason(values[same[0] : same[0] + 2], axis=axis))


def float32_collision(positions: np.ndarray) -> tuple[int, int] | None:
    """A pair (i, j), i < j, of probes that differ in float64 but are one float32 point (the volume's
    positions), or None. Duplicates (within DUPLICATE_EPSILON × the diagonal, which `combine` merges) are
    not a collision. positions: float64 (N, 3)."""
    p64 = np.asarray(positions, np.float64).reshape(-1, 3)
    if len(p64) < 2:
        return None
    p32 = p64.astype(np.float32)
    # One 64-bit key per float32 point (a lexsort of three keys is several times slower): equal points
    # share it, so a point holding two float64 positions has two of them next to each other in key order.
    bits = p32.view(np.uint32).astype(np.uint64)
    key = ((bits[:, 0] << np.uint64(32)) | bits[:, 1]) ^ (bits[:, 2] * np.uint64(0x9E3779B97F4A7C15))
    order = np.argsort(key, kind="stable")
    s32, s64 = p32[order], p64[order]
    diagonal = float(np.linalg.norm(p64.max(axis=0) - p64.min(axis=0)))
    gap = np.linalg.norm(s64[1:] - s64[:-1], axis=1)
    clash = np.flatnonzero(np.all(s32[1:] == s32[:-1], axis=1) & (gap > DUPLICATE_EPSILON * diagonal))
    if len(clash) == 0:
        return None
    i, j = int(order[clash[0]]), int(order[clash[0] + 1])
    return min(i, j), max(i, j)


def _float32_reason(pair: np.ndarray, indices=None, axis=None) -> str:
    """Why two positions (2, 3) or axis values (2,) that float32 cannot tell apart are refused."""
    a, b = np.asarray(pair, np.float64)
    gap, far = float(np.max(np.abs(b - a))), float(np.max(np.abs(np.stack([a, b]))))
    what = f"grid planes on axis {axis}" if axis is not None else f"probes {indices[0]} and {indices[1]}"
    return (f"{what} are {gap:.3g} apart at {far:.3g} from the origin, closer than the volume's float32 "
            f"positions resolve there (step {float(np.spacing(np.float32(far))):.3g}); move the scene "
            f"nearer the origin or space the probes wider")


def merge_duplicates(positions: np.ndarray) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """Drop every probe within DUPLICATE_EPSILON × diagonal of an earlier one.

    Returns the kept positions and (dropped index, earlier index) pairs, both into `positions`.
    """
    if len(positions) < 2:
        return positions, []
    diagonal = float(np.linalg.norm(positions.max(axis=0) - positions.min(axis=0)))
    pairs = cKDTree(positions).query_pairs(DUPLICATE_EPSILON * diagonal, output_type="ndarray")
    if len(pairs) == 0:
        return positions, []
    pairs = np.sort(pairs, axis=1)
    # Per later probe, its earliest partner.
    order = np.lexsort((pairs[:, 0], pairs[:, 1]))
    pairs = pairs[order]
    later, first_idx = np.unique(pairs[:, 1], return_index=True)
    earlier = pairs[first_idx, 0]
    drop = np.zeros(len(positions), dtype=bool)
    drop[later] = True
    return positions[~drop], [(int(j), int(i)) for j, i in zip(later, earlier, strict=True)]


def grid_spec(layout: Layout) -> dict:
    """A whole-grid layout as `grid`'s min, max and resolution, with ``refined`` its split cells where
    it has any: what `placed_grid` builds again, and a volume's ``layout_grid`` metadata."""
    spec = {"min": [float(x) for x in layout.grid_min], "max": [float(x) for x in layout.grid_max],
            "resolution": [int(x) for x in layout.grid_shape]}
    if layout.grid_refined:
        spec["refined"] = [int(c) for c in layout.grid_refined]
    return spec


def placed_grid(spec: dict, max_probes: int = MAX_PROBES) -> Layout:
    """The whole grid a placement returned (`grid_spec`): `grid`'s min, max and resolution, with the
    cells it names in ``refined`` split (`refine`)."""
    part = grid(spec["min"], spec["max"], spec["resolution"], max_probes=max_probes)
    return refine(part, spec["refined"]) if spec.get("refined") else part


def layout_from_spec(spec: dict, max_probes: int = MAX_PROBES, place=None) -> Layout:
    """A Layout from the HTTP body ``{grid: {min, max, resolution | spacing}, auto, scene, points, remove}``.

    Every part is optional, but the result needs at least one probe. Unknown keys are refused.
    `auto` needs `place(auto: dict, hand_points (P, 3), alone: bool) -> (positions (M, 3), warnings[,
    grid])`, which knows the scene (`worker.placement`); its probes follow the grid's and precede the
    points, and `remove` indexes the whole list, as with grids. `alone` is true when no grid part and no
    removals join the placed probes (hand points are passed as such): only then may `place` return a
    grid (`grid`'s min, max and resolution: the positions are that whole grid), and the part is that
    grid, so that the layout is a whole grid. `scene` names the scene `place` reads; it is not read here.
    """
    if not isinstance(spec, dict):
        raise LayoutError("layout", f"expected an object, got {type(spec).__name__}")
    unknown = sorted(set(spec) - {"grid", "auto", "scene", "points", "remove"})
    if unknown:
        raise LayoutError(unknown[0], "unknown field (expected grid, auto, scene, points, remove)")
    parts = []
    g = spec.get("grid")
    if g is not None:
        if not isinstance(g, dict):
            raise LayoutError("grid", f"expected an object, got {type(g).__name__}")
        unknown = sorted(set(g) - {"min", "max", "resolution", "spacing"})
        if unknown:
            raise LayoutError(f"grid.{unknown[0]}", "unknown field (expected min, max, resolution, spacing)")
        for key in ("min", "max"):
            if key not in g:
                raise LayoutError(f"grid.{key}", "required")
        parts.append(grid(g["min"], g["max"], g.get("resolution"), g.get("spacing"), max_probes=max_probes))
    pts = spec.get("points")
    hand = points(pts, max_probes=max_probes) if pts is not None and len(pts) > 0 else None
    if spec.get("auto") is not None:
        if place is None:
            raise LayoutError("auto", "automatic placement needs the scene: give `scene` with the layout, "
                                      "or post the layout inline with a bake")
        alone = g is None and not spec.get("remove")
        generated, notes, *whole = place(spec["auto"], hand.positions if hand is not None else np.zeros((0, 3)),
                                         alone)
        if len(generated):
            _check_count(len(generated), max_probes, "auto.max_probes")
            if whole and whole[0] is not None:
                parts.append(replace(placed_grid(whole[0], max_probes), warnings=list(notes)))
            else:
                parts.append(Layout(np.asarray(generated, np.float64).reshape(-1, 3), warnings=list(notes)))
        elif hand is None and not parts:
            raise LayoutError("auto", "placed no probes: no geometry within the bounds")
    if hand is not None:
        parts.append(hand)
    if not parts:
        raise LayoutError("grid", "a layout needs a grid or points")
    remove = spec.get("remove") or []
    if isinstance(remove, (str, bytes)) or not isinstance(remove, Sequence):
        raise LayoutError("remove", f"expected a list of indices, got {type(remove).__name__}")
    return combine(*parts, remove=remove, max_probes=max_probes)
