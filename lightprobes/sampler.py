"""The CPU reference of what a shader does with a volume: locate, blend the probes, evaluate.

For a point p with normal n (docs/interpolation.md §5 has the derivation, the shader version and
why each step is there; `Blend` names the steps, `DEFAULT_BLEND` is what `sample` does):

0. The point moves to q = p + normal_bias · s · n, s the volume's probe spacing (`volume_spacing`).
1. ``locate_by_walk`` gives the tet and barycentric weights w_k of its four probes: q clamped into
   the lookup bounds, the shader's walk from its lookup cell, and for points outside the hull the
   point of the last tet nearest (for a grid, the nearest hull point); lower-dimensional volumes use
   ``locate`` (the triangle / segment / single probe). With `Blend.lattice`, a volume that names the
   grid it was laid out on (metadata ``layout_grid``) takes trilinear weights over the eight probes of
   q's cell of that grid instead (`lattice_weights`): invalid probes keep their place with weight 0,
   points up to `Blend.extrapolate` cells beyond the box extrapolate the boundary cell, and corners
   within `Blend.moved_corners` of a cell of their slots are taken where they are (`moved_weights`).
2. With ``use_depth``, each probe's weight is scaled by its visibility of q, a Chebyshev test on the
   probe's octahedral depth moments in the direction from the probe to q (as in DDGI), filtered
   bilinearly over the tile with its edges folded (`depth_moments`): r = |q − x_k|, (μ, μ2) the
   moments, σ² = max(μ2 − μ², VARIANCE_FLOOR·s²) with s the volume's extent; v_k = 1 if r ≤ μ else
   σ² / (σ² + (r − μ)²). Optional DDGI shaping: a backface weight, a power, a crush. The positive
   weights are scaled and renormalised to what the negative ones leave (w_k·v_k / Σ w_j·v_j without
   extrapolation); where no positive weight is left, the valid probes' plain weights renormalised.
3. SH: c(p) = Σ_k w_k c_k (radiance SH, (9, 3)); E(p, n) = max(0, intensity · Σ_i Â_i c_i(p) Y_i(n)).
4. With `Blend.normal_extrapolate` α (the default's ½, on a volume that names its grid), steps 1–3
   run again at q2 = p + 2 · normal_bias · s · n and c = (1 + α) c(q) − α c(q2): the field carried
   back from q towards the surface, the step limited by `Blend.max_darkening`: it may take at most that
   share off the first tap's luminance at n (a slope limiter). `Sample.weights` and `probes` are those
   of the first tap.
"""

from __future__ import annotations

import json
import weakref
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from lightprobes.layout import cell_nodes, grid_spec, refined_nodes
from lightprobes.lookup import locate_by_walk
from lightprobes.octahedral import encode, texel_of
from lightprobes.sh import LUMINANCE, irradiance_paired
from lightprobes.tetmesh import TetMesh, build_mesh, check_points, locate
from lightprobes.volume import FLAG_RELOCATED, FLAG_VALID, NO_NEIGHBOUR, Volume

#: Variance floor of the Chebyshev test, relative to the squared extent of the volume: keeps a probe
#: whose depth texel saw a flat wall at a single distance from flipping between 0 and 1.
VARIANCE_FLOOR = 1e-6
#: A lattice cell moved by `Blend.moved_corners` keeps its slots' weights unless the Jacobian of its
#: trilinear map at the point is at least this share of the slot cell's volume: a cell the moves fold
#: or flatten would turn small moves into large weights.
MOVED_MIN_VOLUME = 0.25
#: Newton steps that invert a moved cell's trilinear map (moves are under a sixth of a cell: the map is
#: near the identity, and four steps reach float64 rounding; the chunk takes as many). A step whose
#: Jacobian fails the `MOVED_MIN_VOLUME` test is not taken, and such a row keeps its slots' weights.
MOVED_NEWTON_STEPS = 4
#: A point is inside the hull when its nearest hull point is this close (relative to the volume's extent).
INSIDE_DISTANCE = 1e-9


@dataclass(frozen=True)
class Blend:
    """How the probes' weights are shaped before the SH blend (docs/interpolation.md §5).

    normal_bias  : the query point moves this × the volume's probe spacing along n before location and
                   visibility (a fragment on a wall is otherwise at the probes' depth and outside the hull)
    backface     : DDGI's smooth backface weight ((1 + n·d_k)/2)² + backface_floor, d_k the unit direction
                   from the point to probe k
    backface_floor : DDGI's 0.2: a probe behind the surface keeps a little say
    depth_filter : "nearest" texel, or "bilinear" over the octahedral tile (its edges folded)
    chebyshev_power : the Chebyshev bound raised to this power (DDGI: 3)
    crush        : weights below this share are crushed as w³/crush² (0: none)
    lattice      : for a volume baked on a grid (metadata ``layout_grid``), trilinear weights over the
                   eight probes of the point's cell of the layout's grid (the point clamped into the
                   grid's box) instead of the file's mesh of relocated probes; invalid probes keep their
                   place with weight 0
    extrapolate  : with `lattice`, a point beyond the grid's box is clamped to this many cells beyond it
                   (not to the box), and its weights extrapolate the boundary cell linearly (they may be
                   negative, and still sum to 1): a wall a fraction of a cell outside the probes gets the
                   field's trend, not the last layer's value
    relocated_weight : with `lattice`, relocated probes' weights are scaled by this (1: kept as they are)
    moved_corners : with `lattice`, a cell's corners within this × the cell's largest edge of their
                   slots are taken where they are (0: every corner at its slot): the weights are then
                   the trilinear weights of the point in the cell spanned by the probes' own positions
                   (the map inverted by Newton's method), so a probe that classification nudged off a
                   surface is read where it was baked, and a linear field stays exact; a corner moved
                   farther (out of a solid) keeps its slot, and a cell the moves would fold or flatten
                   (under `MOVED_MIN_VOLUME`) keeps the slots' weights
    normal_extrapolate : α > 0 blends a second tap at twice the bias, q2 = p + 2 · normal_bias · s · n,
                   and returns (1 + α) c(q) − α c(q2): the field extrapolated linearly from q back
                   towards the surface (α = 1 reaches p itself, ½ a quarter spacing off it), as the
                   light 0.1 m off a wall is not the light on it; needs a normal bias, and with `lattice`
                   applies only where the volume names its grid (the lattice's taps)
    max_darkening : with `normal_extrapolate`, the step α (c(q) − c(q2)) is scaled down where it would
                   take more than this share off the first tap's luminance at n (bands 1 and 2 with the
                   gain; no light where the first tap has none): a limiter, as a line through two taps
                   that straddle a shadow's edge, or the L2 ringing beside a light, overshoots into
                   the dark; it never brightens
    directional_gain : the blended SH's bands 1 and 2 are scaled by this before the irradiance is
                   evaluated: a point's light is interpolated (and extrapolated) from probes away from it,
                   and shrinking the directional part of that estimate toward its mean lowers its error on
                   surfaces (docs/interpolation.md §7); 1 leaves the SH as blended
    """

    normal_bias: float = 0.0
    backface: bool = False
    backface_floor: float = 0.2
    depth_filter: str = "nearest"
    chebyshev_power: float = 1.0
    crush: float = 0.0
    lattice: bool = False
    extrapolate: float = 0.0
    relocated_weight: float = 1.0
    moved_corners: float = 0.0
    normal_extrapolate: float = 0.0
    max_darkening: float = float("inf")
    directional_gain: float = 1.0

    @classmethod
    def plain(cls) -> Blend:
        """Barycentric weights with, under `use_depth`, the plain nearest-texel Chebyshev test."""
        return cls(normal_bias=0.0, backface=False, depth_filter="nearest", chebyshev_power=1.0, crush=0.0,
                   lattice=False, extrapolate=0.0)


@dataclass
class Sample:
    """Result of `sample` for M points.

    irradiance : float64 (M, 3) linear RGB
    sh         : float64 (M, 9, 3) interpolated radiance SH (intensity applied)
    tet        : int64 (M,) the tet (or lower-dimensional simplex) of the file's mesh at the point
    probes     : int64 (M, K) the probe of each weight: K = 4, the tet's (a lower-dimensional simplex
                 repeats one), or K = 8, the lattice cell's corners (x fastest, then y, then z)
    weights    : float64 (M, K) the final weights, summing to 1 (≥ 0 but where the lattice extrapolates)
    inside     : bool (M,) the point is in the probes' hull (elsewhere it took the nearest hull
                 point's weights); for a flat volume: on the triangulated region of the plane
    """

    irradiance: np.ndarray
    sh: np.ndarray
    tet: np.ndarray
    probes: np.ndarray
    weights: np.ndarray
    inside: np.ndarray


#: What `sample` does unless told otherwise, chosen by bench/receivers.py (docs/interpolation.md §7):
#: the point biased half the probe spacing along its normal (a quarter was worse in the atriums), the
#: Chebyshev test on bilinearly filtered depth moments (the nearest texel draws its edges on walls),
#: and, where the volume names the grid it was laid out on, that grid's lattice with half a cell of
#: extrapolation and a second tap at twice the bias extrapolated half-way back to the surface (Cornell
#: 10³: 14.6% → 8.1%; Sponza 1.5 m 16.5% → 15.0%); a volume that names no grid takes the file's mesh,
#: one tap (the second made the mesh's holes over relocated probes worse). The lattice is trilinear over a
#: cell's eight probes: against its Kuhn tets, better on every grid of the three scenes (Cornell 10³
#: 6.5% → 6.2%, atrium 1.5 m 19.1% → 16.1%, Sponza 3 m 27.6% → 20.7%). On either path bands 1 and 2
#: are scaled by 0.95 (Cornell 10³ 8.1% → 6.5%, better on every grid of the three scenes). DDGI's
#: backface weight, cubed bound and crush measured no better. On the lattice, corners within 0.15 of a
#: cell of their slots (classification's nudges off a surface, twice its clearance of 0.05 and up to three
#: of them) are read where they are (Cornell 14³ 7.7% → 7.3%; farther moves made Sponza's 3 m grid worse).
#: The second tap may take at most 30% off the first tap's light (Cornell 10³ leaks 0.98% → 0.49%, 5³
#: 41.5% → 18.2%; the atriums level or better).
DEFAULT_BLEND = Blend(normal_bias=0.5, depth_filter="bilinear", lattice=True, extrapolate=0.5, normal_extrapolate=0.5,
                      max_darkening=0.3, directional_gain=0.95, moved_corners=0.15)

_MESHES: dict[int, tuple[weakref.ref, TetMesh]] = {}


def volume_mesh(volume: Volume) -> TetMesh:
    """The mesh of a volume (cached per Volume object).

    With tets, the file's own; without (a coplanar, collinear or single-probe volume), the
    lower-dimensional mesh rebuilt from the valid probes, as `build_mesh` made it for the bake.
    """
    key = id(volume)
    hit = _MESHES.get(key)
    if hit is not None and hit[0]() is volume:
        return hit[1]
    positions = np.asarray(volume.probe_positions, dtype=np.float64)
    tets = np.asarray(volume.tet_vertices)
    if len(tets):
        if np.any(tets.astype(np.int64) >= len(positions)):
            raise ValueError("tet_vertices: refers to probes beyond probe_positions")
        nbr = np.asarray(volume.tet_neighbours)
        if np.any((nbr != NO_NEIGHBOUR) & (nbr.astype(np.int64) >= len(tets))):
            raise ValueError("tet_neighbours: refers to tets beyond tet_vertices")
        mesh = TetMesh(positions, tets.astype(np.uint32), nbr.astype(np.uint32))
    else:
        valid = (np.asarray(volume.probe_flags) & FLAG_VALID) != 0
        mesh = build_mesh(positions, valid=valid)
    _MESHES[key] = (weakref.ref(volume, lambda _ref, key=key: _MESHES.pop(key, None)), mesh)
    return mesh


def layout_grid(volume: Volume) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(min, max, resolution) of the grid the volume's probes were laid out on (metadata
    ``layout_grid``, docs/volume-format.md), or None: not a grid, or not the file's first probes (nor,
    for a refined grid, its added nodes next)."""
    text = volume.metadata.get("layout_grid")
    if not text:
        return None
    spec = json.loads(text)
    lo, hi = np.asarray(spec["min"], np.float64), np.asarray(spec["max"], np.float64)
    res = np.asarray(spec["resolution"], np.int64)
    if res.shape != (3,) or np.any(res < 1) or np.prod(res + 1) > volume.probe_count or np.any(hi <= lo):
        return None
    if spec.get("refined") and lattice_nodes(volume) is None:
        return None
    return lo, hi, res


class LatticeNodes:
    """The fine lattice of a refined grid (docs/refined-lattice.md): `probe` int64 (2nz+1, 2ny+1,
    2nx+1), the probe at each node (−1 where the node is the grid's trilinear value), and `fine`
    bool (nz, ny, nx), the cells read on the fine lattice (those with an added node)."""

    def __init__(self, res: np.ndarray, cells: np.ndarray):
        added = refined_nodes(res, cells)
        self.probe = np.full(added.shape, -1, np.int64)
        self.probe[::2, ::2, ::2] = np.arange(int(np.prod(res + 1))).reshape(added[::2, ::2, ::2].shape)
        self.probe[added] = int(np.prod(res + 1)) + np.arange(int(added.sum()))
        self.added = int(added.sum())
        cells = int(np.prod(res))
        self.fine = added.ravel()[cell_nodes(res, np.arange(cells))].any(axis=1).reshape(tuple(res[::-1]))

    def reads_fine(self, cell: np.ndarray) -> np.ndarray:
        """bool (M,): whether grid cells int64 (M, 3) (x, y, z) are read on the fine lattice."""
        return self.fine[cell[:, 2], cell[:, 1], cell[:, 0]]


_NODES: dict[int, tuple[weakref.ref, LatticeNodes | None]] = {}


def lattice_nodes(volume: Volume) -> LatticeNodes | None:
    """The fine lattice of a volume whose ``layout_grid`` names refined cells (cached per Volume),
    or None: none named, or the file's probes are not the grid's and then its added nodes."""
    key = id(volume)
    hit = _NODES.get(key)
    if hit is not None and hit[0]() is volume:
        return hit[1]
    spec = json.loads(volume.metadata.get("layout_grid") or "{}")
    nodes = None
    cells = np.asarray(spec.get("refined") or [], np.int64)
    res = np.asarray(spec.get("resolution", []), np.int64)
    if len(cells) and res.shape == (3,) and np.all(res >= 1) and cells.min() >= 0 and cells.max() < np.prod(res):
        nodes = LatticeNodes(res, cells)
        if int(np.prod(res + 1)) + nodes.added != volume.probe_count:
            nodes = None
    _NODES[key] = (weakref.ref(volume, lambda _ref, key=key: _NODES.pop(key, None)), nodes)
    return nodes


def layout_grid_metadata(layout) -> dict[str, str]:
    """The ``layout_grid`` metadata key of a volume baked on `layout` (a `lightprobes.layout.Layout`):
    its grid as JSON where the layout is one whole grid, else nothing (docs/volume-format.md §4)."""
    if layout.grid_shape is None or layout.grid_min is None or layout.grid_max is None:
        return {}
    return {"layout_grid": json.dumps(grid_spec(layout))}


#: The eight corners of a lattice cell, in the order of `lattice_weights` (x fastest, then y, then z).
CELL_CORNERS = np.array([[i, j, k] for k in (0, 1) for j in (0, 1) for i in (0, 1)], np.int64)


def _cell_factors(f: np.ndarray):
    """Per corner and axis of a cell, at cell coordinates f (M, 3): the trilinear factors at the
    cell's nearest point c = clip(f, 0, 1) (M, 8, 3), their signs (8, 3) and f − c (M, 3)."""
    c = np.clip(f, 0.0, 1.0)
    factors = np.where(CELL_CORNERS[None, :, :] == 1, c[:, None, :], 1.0 - c[:, None, :])
    return factors, np.where(CELL_CORNERS == 1, 1.0, -1.0), f - c


def _others(a: int) -> tuple[int, int]:
    return tuple(b for b in range(3) if b != a)


def cell_weights(f: np.ndarray) -> np.ndarray:
    """Weights (M, 8) over `CELL_CORNERS` at cell coordinates f (M, 3), summing to 1: trilinear inside
    the cell; beyond it, the trilinear weights at the cell's nearest point carried on linearly along
    their gradient (a linear extrapolation: a product of three extrapolating factors would amplify
    the probes' noise up to 4× in a corner half a cell out, this 2.6×)."""
    factors, sign, d = _cell_factors(f)
    w = factors.prod(axis=2)
    for a in range(3):
        b, c = _others(a)
        w = w + d[:, a:a + 1] * sign[None, :, a] * factors[..., b] * factors[..., c]
    return w


def _cell_map_jacobian(f: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """d x / d f (M, 3, 3) of the map f ↦ Σ_k cell_weights(f)_k x_k of cells with corners (M, 8, 3)
    (where f_a is exactly 0 or 1 and f is beyond the cell along another axis, the map has a kink: this
    is its derivative from inside the cell)."""
    factors, sign, d = _cell_factors(f)
    grad = np.empty(factors.shape)
    for a in range(3):
        b, c = _others(a)
        grad[..., a] = sign[:, a] * factors[..., b] * factors[..., c]
        # along an axis where f is inside the cell, the extrapolation along the others also moves
        cross = sign[:, a] * (d[:, b:b + 1] * sign[:, b] * factors[..., c] + d[:, c:c + 1] * sign[:, c] * factors[..., b])
        grad[..., a] += np.where(d[:, a:a + 1] == 0.0, cross, 0.0)
    return np.einsum("mkj,mka->mja", corners, grad)


def lattice_weights(grid: tuple[np.ndarray, np.ndarray, np.ndarray], points: np.ndarray, reach: float = 0.0):
    """Probes int64 (M, 8) and weights float64 (M, 8) of points (M, 3) in the grid's cells
    (docs/interpolation.md §5), the points clamped to `reach` cells beyond the grid's box: with f the
    point's coordinates in its cell, corner (i, j, k) of `CELL_CORNERS` weighs
    (i ? f_x : 1 − f_x)(j ? f_y : 1 − f_y)(k ? f_z : 1 − f_z) inside the box, and `cell_weights`
    extrapolates them linearly beyond it."""
    res = grid[2]
    t, cell = grid_cells(grid, points, reach)
    ijk = cell[:, None, :] + CELL_CORNERS[None]
    probes = ijk[..., 0] + (res[0] + 1) * (ijk[..., 1] + (res[1] + 1) * ijk[..., 2])
    return probes, cell_weights(t - cell)


def grid_cells(grid, points: np.ndarray, reach: float = 0.0):
    """(t, cell) of points (M, 3): their grid coordinates clamped to `reach` cells beyond the box, and
    the cell int64 (M, 3) whose weights they take (`lattice_weights`)."""
    lo, hi, res = grid
    t = np.clip((points - lo) / (hi - lo) * res, -reach, res + reach)
    return t, np.clip(np.floor(t), 0, res - 1).astype(np.int64)


def read_fine(grid, nodes: LatticeNodes, points: np.ndarray, reach: float = 0.0) -> np.ndarray:
    """bool (M,): the points of a refined grid whose cell is read on the fine lattice."""
    return nodes.reads_fine(grid_cells(grid, points, reach)[1])


def moved_weights(grid: tuple[np.ndarray, np.ndarray, np.ndarray], positions: np.ndarray, probes: np.ndarray,
                  weights: np.ndarray, reach: float) -> np.ndarray:
    """Weights float64 (M, 8) of the lattice cells of `lattice_weights` (probes, weights) with their
    corners within `reach` × the cell's largest edge of their slots taken where they are (positions
    (N, 3)): the `cell_weights` of the clamped point in the cell those corners span, its map inverted
    by `MOVED_NEWTON_STEPS` Newton steps from the slots' coordinates. Rows whose corners all
    sit at their slots (to float32 rounding), or whose moved cell is folded or flattened at the point
    (its Jacobian under `MOVED_MIN_VOLUME` of the slot cell's volume), keep their weights."""
    lo, hi, res = grid
    cell = (hi - lo) / res
    slots = _grid_slots(grid, probes)
    x = _where_baked(positions, probes, slots, reach * cell.max())
    rows = np.flatnonzero(np.any(np.linalg.norm(x - slots, axis=-1) > moved_still(cell, positions), axis=1))
    if not len(rows):
        return weights
    ok, moved = _moved_cell_weights(slots[rows], x[rows], weights[rows], cell)
    out = weights.copy()
    out[rows[ok]] = moved[ok]
    return out


def _where_baked(positions: np.ndarray, probes: np.ndarray, slots: np.ndarray, reach: float) -> np.ndarray:
    """Where a lattice reads probes (..., 3): at their positions where those are within `reach` of their
    slots (nudged off a surface), else at the slots (moved out of a solid)."""
    x = positions[probes]
    return np.where((np.linalg.norm(x - slots, axis=-1) <= reach)[..., None], x, slots)


def moved_still(cell: np.ndarray, positions: np.ndarray) -> float:
    """How near its slot a lattice corner counts as not moved: positions are stored as float32, so a
    probe within their rounding of its slot has not moved."""
    return 1e-6 * float(np.max(cell)) + float32_rounding(positions)


def _grid_slots(grid, probes: np.ndarray) -> np.ndarray:
    """The layout positions (..., 3) of grid probes (...,)."""
    lo, hi, res = grid
    nx, ny = res[0] + 1, res[1] + 1
    return lo + np.stack([probes % nx, (probes // nx) % ny, probes // (nx * ny)], axis=-1) * ((hi - lo) / res)


def _moved_cell_weights(s: np.ndarray, x: np.ndarray, weights: np.ndarray, cell: np.ndarray):
    """(ok (M,), weights (M, 8)) of cells whose corners at slots s (M, 8, 3) sit at x: the point
    Σ weights·s in the cell x spans, its map inverted by Newton's method; ok where it is not folded."""
    target = np.einsum("mk,mkj->mj", weights, s)  # the point as `lattice_weights` clamped it
    f = (target - s[:, 0]) / cell
    min_det = MOVED_MIN_VOLUME * np.prod(cell)
    for _ in range(MOVED_NEWTON_STEPS):
        residual = np.einsum("mk,mkj->mj", cell_weights(f), x) - target
        jacobian = _cell_map_jacobian(f, x)
        ok = np.linalg.det(jacobian) >= min_det
        f[ok] -= np.linalg.solve(jacobian[ok], residual[ok][..., None])[..., 0]
    return np.linalg.det(_cell_map_jacobian(f, x)) >= min_det, cell_weights(f)


def refined_weights(grid, nodes: LatticeNodes, positions: np.ndarray, points: np.ndarray, probes: np.ndarray,
                    weights: np.ndarray, reach: float = 0.0, moved_reach: float = 0.0):
    """Probes int64 (M, 16) and weights float64 (M, 16) of points (M, 3) on a refined grid, from their
    grid cell's `lattice_weights` (probes, weights (M, 8), moved or not where the cell is read on the
    grid; replaced where it is read fine): in a cell read on the fine lattice, the `cell_weights` of
    the point's half cell, whose corners are grid probes, added probes,
    or the grid's trilinear value (its weight goes to the cell's eight probes by their trilinear
    weights there); columns 0-7 are the cell's probes, 8-15 the half cell's added ones (weight 0 where
    a corner is none). With `moved_reach`, every corner within it of its slot is taken where it is (a
    node that is the grid's value, where the cell's corners put it) and the map is inverted as
    `moved_weights` does. Other rows keep their weights, with 0 in columns 8-15."""
    lo, hi, res = grid
    out_p = np.concatenate([probes, np.repeat(probes[:, :1], 8, axis=1)], axis=1)
    out_w = np.concatenate([weights, np.zeros_like(weights)], axis=1)
    t, cell = grid_cells(grid, points, reach)
    rows = np.flatnonzero(nodes.reads_fine(cell))
    if not len(rows):
        return out_p, out_w
    c = cell[rows]
    tf = 2.0 * (t[rows] - c)
    sub = np.clip(np.floor(tf), 0, 1).astype(np.int64)
    fw = cell_weights(tf - sub)
    node = 2 * c[:, None, :] + sub[:, None, :] + CELL_CORNERS[None]
    u = 0.5 * (node - 2 * c[:, None, :])  # each corner's coordinates in the grid cell: 0, ½ or 1
    spread = np.where(CELL_CORNERS[None, None] == 1, u[:, :, None, :], 1.0 - u[:, :, None, :]).prod(axis=-1)
    idx = nodes.probe[node[..., 2], node[..., 1], node[..., 0]]
    added = (idx >= 0) & ~np.all(node % 2 == 0, axis=-1)
    if moved_reach > 0:
        size = (hi - lo) / res
        reach_units = moved_reach * size.max()
        fslot = lo + node * (0.5 * size)
        fx = np.einsum("mfc,mcj->mfj", spread, _where_baked(positions, probes[rows], _grid_slots(grid, probes[rows]),
                                                              reach_units))
        fx = np.where(added[..., None], _where_baked(positions, np.where(added, idx, 0), fslot, reach_units), fx)
        moved = np.flatnonzero(np.any(np.linalg.norm(fx - fslot, axis=-1) > moved_still(size, positions), axis=1))
        if len(moved):
            ok, w = _moved_cell_weights(fslot[moved], fx[moved], fw[moved], 0.5 * size)
            fw[moved[ok]] = w[ok]
    out_w[rows, :8] = np.einsum("mf,mfc->mc", np.where(added, 0.0, fw), spread)
    out_w[rows, 8:] = np.where(added, fw, 0.0)
    out_p[rows, 8:] = np.where(added, idx, probes[rows, :1])
    return out_p, out_w


def float32_rounding(positions: np.ndarray) -> float:
    """A few float32 steps at the largest coordinate: how far stored positions may sit from where they
    were meant to be."""
    return 4.0 * np.spacing(np.float32(np.abs(positions).max())).item()


def volume_spacing(volume: Volume) -> float:
    """The volume's probe spacing: the median distance of valid probes to their nearest other one
    (the scale of the normal bias; a shader inlines it as a constant). On a refined grid, half that of
    the grid's own probes, its fine lattice's, everywhere: a bias that changed between split cells
    and the others would step at their faces, and the split cells are where the light changes
    (docs/refined-lattice.md). 1.0 for a lone probe."""
    key = id(volume)
    hit = _SPACINGS.get(key)
    if hit is not None and hit[0]() is volume:
        return hit[1]
    pos = np.asarray(volume.probe_positions, dtype=np.float64)
    valid = (np.asarray(volume.probe_flags) & FLAG_VALID) != 0
    grid = layout_grid(volume)
    refined = grid is not None and lattice_nodes(volume) is not None
    if refined:
        valid[int(np.prod(grid[2] + 1)):] = False
    pos = pos[valid]
    spacing = 1.0
    if len(pos) > 1:
        dist, _ = cKDTree(pos).query(pos, k=2)
        positive = dist[:, 1][dist[:, 1] > 0]
        spacing = float(np.median(positive)) if len(positive) else 1.0
        spacing *= 0.5 if refined else 1.0
    _SPACINGS[key] = (weakref.ref(volume, lambda _ref, key=key: _SPACINGS.pop(key, None)), spacing)
    return spacing


_SPACINGS: dict[int, tuple[weakref.ref, float]] = {}


def _fold(u: np.ndarray, v: np.ndarray, res: int) -> tuple[np.ndarray, np.ndarray]:
    """Texel indices one step beyond the tile folded back in: the octahedral map's edges are mirrored
    about their midpoints (texel (−1, v) is (0, R−1−v)), so bilinear filtering is seamless."""
    u_out, v_out = (u < 0) | (u >= res), (v < 0) | (v >= res)
    u2 = np.where(u_out, np.clip(u, 0, res - 1), np.where(v_out, res - 1 - u, u))
    v2 = np.where(v_out, np.clip(v, 0, res - 1), np.where(u_out, res - 1 - v, v))
    return u2, v2


def depth_moments(depth: np.ndarray, probes: np.ndarray, directions: np.ndarray, depth_filter: str) -> np.ndarray:
    """(mean, mean²) float64 (..., 2) of probes' depth tiles (N, R, R, 2) in directions (..., 3)."""
    res = depth.shape[1]
    if depth_filter == "nearest":
        uv = texel_of(directions, res)
        return depth[probes, uv[..., 1], uv[..., 0]].astype(np.float64)
    if depth_filter != "bilinear":
        raise ValueError(f"depth_filter: expected 'nearest' or 'bilinear', got {depth_filter!r}")
    t = (encode(directions) + 1.0) * 0.5 * res - 0.5
    t0 = np.floor(t)
    f = t - t0
    t0 = t0.astype(np.int64)
    out = np.zeros(probes.shape + (2,))
    for du in (0, 1):
        for dv in (0, 1):
            u, v = _fold(t0[..., 0] + du, t0[..., 1] + dv, res)
            w = (f[..., 0] if du else 1.0 - f[..., 0]) * (f[..., 1] if dv else 1.0 - f[..., 1])
            out += w[..., None] * depth[probes, v, u]
    return out


def visibility(volume: Volume, probes: np.ndarray, points: np.ndarray, blend: Blend | None = None) -> np.ndarray:
    """Chebyshev visibility float64 (M, K) of points (M, 3) from probes (M, K) (module docstring, step 2)."""
    blend = Blend.plain() if blend is None else blend
    pos = np.asarray(volume.probe_positions, dtype=np.float64)
    depth = np.asarray(volume.probe_depth)
    delta = points[:, None, :] - pos[probes]
    r = np.linalg.norm(delta, axis=-1)
    at_probe = r == 0.0
    direction = np.where(at_probe[..., None], np.array([0.0, 1.0, 0.0]), delta)
    texel = depth_moments(depth, probes, direction, blend.depth_filter)
    mean, mean2 = texel[..., 0], texel[..., 1]
    extent = float(np.ptp(pos, axis=0).max()) if len(pos) > 1 else 1.0
    var = np.maximum(mean2 - mean * mean, VARIANCE_FLOOR * max(extent, 1e-300) ** 2)
    excess = np.maximum(r - mean, 0.0)
    vis = (var / (var + excess * excess)) ** blend.chebyshev_power
    return np.where(at_probe | (r <= mean), 1.0, vis)


def sample(volume: Volume, points, normals, use_depth: bool = True, intensity: float = 1.0, *,
           blend: Blend | None = None) -> Sample:
    """Irradiance (and interpolated radiance SH) at points with normals, from a volume.

    points  : float (M, 3), finite
    normals : float (M, 3), finite, non-zero (normalised here)
    blend   : the weight shaping (default `DEFAULT_BLEND`); `use_depth` switches the depth test alone
    Returns a `Sample` (module docstring gives the formula). Raises ValueError naming the field.
    """
    blend = DEFAULT_BLEND if blend is None else blend
    p = check_points(points).reshape(-1, 3)
    n = check_points(normals, "normals").reshape(-1, 3)
    if n.shape != p.shape:
        raise ValueError(f"normals: expected one per point, {len(p)} points and {len(n)} normals")
    length = np.linalg.norm(n, axis=1)
    if np.any(length == 0.0):
        raise ValueError(f"normals[{int(np.argmax(length == 0.0))}]: must not be the zero vector")
    if not np.isfinite(intensity):
        raise ValueError(f"intensity: must be finite, got {intensity}")
    n = n / length[:, None]
    grid = layout_grid(volume) if blend.lattice else None
    bias = blend.normal_bias
    offset = bias * volume_spacing(volume)
    tet, probes, weights, inside, sh = _blend_at(volume, grid, p, n, p + offset * n if bias else p, use_depth, blend)
    # With `lattice`, a volume that names no grid goes through its mesh with one tap, as the chunk does.
    sh = _gained(sh, blend.directional_gain)
    if bias and blend.normal_extrapolate > 0 and (grid is not None or not blend.lattice):
        far = _gained(_blend_at(volume, grid, p, n, p + 2.0 * offset * n, use_depth, blend)[4], blend.directional_gain)
        sh = sh + _limited_step(blend.normal_extrapolate * (sh - far), sh, n, blend.max_darkening)
    sh = sh * intensity
    # L2 rings, and the second tap extrapolates: irradiance below 0 is no light, not negative light
    return Sample(np.maximum(irradiance_paired(sh, n), 0.0), sh, tet, probes, weights, inside)


def blended_probes(result: Sample) -> tuple[list[list[int]], list[list[float]]]:
    """Per point, the probes a `Sample` blended and their weights, as lists: a tet's four or a
    lattice cell's eight, and on a refined grid also the half cell's added probes that weigh."""
    probes, weights = np.asarray(result.probes), np.asarray(result.weights, np.float64)
    keep = (np.arange(probes.shape[1]) < 8)[None, :] | (weights != 0.0)
    return ([[int(k) for k in row[m]] for row, m in zip(probes, keep, strict=True)],
            [[float(w) for w in row[m]] for row, m in zip(weights, keep, strict=True)])


def _gained(sh: np.ndarray, gain: float) -> np.ndarray:
    """SH (M, 9, 3) with bands 1 and 2 scaled by `gain` (`Blend.directional_gain`)."""
    if gain != 1.0:
        sh = sh.copy()
        sh[:, 1:, :] *= gain
    return sh


def _limited_step(step: np.ndarray, near: np.ndarray, n: np.ndarray, max_darkening: float) -> np.ndarray:
    """The second tap's step (M, 9, 3), scaled where it would take more than `max_darkening` of the
    first tap's luminance at n (no light where the first tap's is not positive)."""
    if not np.isfinite(max_darkening):
        return step
    e = irradiance_paired(near, n) @ LUMINANCE
    d = irradiance_paired(step, n) @ LUMINANCE
    allowed = max_darkening * np.maximum(e, 0.0)
    over = d < -allowed
    scale = np.ones_like(d)
    scale[over] = allowed[over] / -d[over]
    return step * scale[:, None, None]


def _blend_at(volume: Volume, grid, p: np.ndarray, n: np.ndarray, q: np.ndarray, use_depth: bool, blend: Blend):
    """tet, probes, weights, inside and blended SH (M, 9, 3) (intensity not applied) of the biased points
    q (M, 3) of points p with unit normals n: steps 1 and 2 of the module docstring."""
    mesh = volume_mesh(volume)
    if mesh.dimension == 3:  # the GLSL chunk's location (lightprobes.shader), which a GPU can do exactly
        tet, weights = locate_by_walk(mesh, volume.lookup, volume.lookup_min, volume.lookup_max, q)
    else:
        tet, weights = locate(mesh, q)
    probes = mesh.probe_indices(tet)
    pos = np.asarray(volume.probe_positions, dtype=np.float64)
    nearest = np.einsum("mk,mkj->mj", weights, pos[probes])
    extent = float(np.ptp(pos, axis=0).max())
    # float32 positions far from the origin: allow their own rounding too
    slack = INSIDE_DISTANCE * extent + float32_rounding(pos)
    inside = np.linalg.norm(nearest - q, axis=1) <= slack
    valid = np.ones_like(weights)
    if grid is not None:
        probes, weights = lattice_weights(grid, q, blend.extrapolate)
        nodes = lattice_nodes(volume)
        if blend.moved_corners > 0 and nodes is None:
            weights = moved_weights(grid, pos, probes, weights, blend.moved_corners)
        elif blend.moved_corners > 0:  # cells read fine take their half cell's weights instead
            coarse = ~read_fine(grid, nodes, q, blend.extrapolate)
            weights[coarse] = moved_weights(grid, pos, probes[coarse], weights[coarse], blend.moved_corners)
        if nodes is not None:
            probes, weights = refined_weights(grid, nodes, pos, q, probes, weights, blend.extrapolate,
                                              blend.moved_corners)
        flags = np.asarray(volume.probe_flags)[probes]
        valid = ((flags & FLAG_VALID) != 0) * np.where((flags & FLAG_RELOCATED) != 0, blend.relocated_weight, 1.0)
    shaping = np.ones_like(weights)
    if blend.backface:
        to_probe = pos[probes] - p[:, None, :]
        dist = np.linalg.norm(to_probe, axis=-1)
        cos = np.einsum("mkj,mj->mk", to_probe, n) / np.where(dist > 0, dist, 1.0)
        shaping *= np.where(dist > 0, ((1.0 + cos) * 0.5) ** 2 + blend.backface_floor, 1.0)
    if use_depth and np.asarray(volume.probe_depth).size:
        shaping *= visibility(volume, probes, q, blend)
    if blend.crush > 0:
        shaping = np.where(shaping < blend.crush, shaping**3 / blend.crush**2, shaping)
    # Shaping scales the positive weights and renormalises them to what the negative ones (an
    # extrapolation's far layer, kept as they are) leave: the weights still sum to 1, and a hidden probe
    # never drives the sum towards 0, where dividing by it would blow up.
    w = weights * valid
    negative = np.where(w < 0.0, w, 0.0)
    positive = np.where(w > 0.0, w * shaping, 0.0)
    total = positive.sum(axis=1, keepdims=True)
    scale = (1.0 - negative.sum(axis=1, keepdims=True)) / np.where(total > 0.0, total, 1.0)
    # Where no positive weight is left (every probe hidden, or an extrapolation whose only positive
    # weights fall on invalid probes), the valid probes' plain weights: their positive parts, or failing
    # those their sizes, renormalised; an invalid probe never gets weight, and no valid probe, no light.
    plain = np.where(w > 0.0, w, 0.0)
    plain = np.where(plain.sum(axis=1, keepdims=True) > 0.0, plain, np.abs(w))
    size = plain.sum(axis=1, keepdims=True)
    weights = np.where(total > 0.0, negative + positive * scale, plain / np.where(size > 0.0, size, 1.0))
    sh = np.einsum("mk,mkic->mic", weights, np.asarray(volume.probe_sh, dtype=np.float64)[probes])
    return tet, probes, weights, inside, sh
