"""The tetrahedral mesh joining the probes, and point location in it (see docs/interpolation.md).

Build rules:

* A pure grid (every probe valid) is split explicitly, 6 tetrahedra per cell around the cell's
  (0,0,0)–(1,1,1) diagonal (Kuhn/Freudenthal), so faces match across cells and no Delaunay runs on
  cospherical points.
* Anything else is a Delaunay triangulation by Qhull with ties broken by a tiny deterministic lift
  (a regular triangulation with weights ``TIE_BREAK · nn² · u``, u in [0, 1) from a fixed-seed
  generator, nn the distance to the nearest other probe): cospherical probes (grids with points
  added or removed) then get a conforming mesh of simplices instead of Qhull's zero-volume fillers,
  and every probe stays a vertex (a weight below nn² never hides one). Tets that are still
  degenerate (quality below ``SLIVER_QUALITY``, e.g. flat slivers on a planar hull face) are dropped.
* Probes that span fewer than 3 dimensions (all on a plane or a line, fewer than 4 probes, one
  probe) give a lower-dimensional mesh: triangles in the plane, segments on the line, or a single
  probe. `TetMesh.vertices` is then empty (T = 0) and `dimension` says which.

Location (`locate`): every query gets a simplex and barycentric weights ≥ 0 summing to 1. Inside the
hull the simplex contains the point; outside, the weights are those of the nearest point of the hull
(for lower dimensions, of the nearest point of the triangulated plane region or segment chain).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import ConvexHull, QhullError, cKDTree

from lightprobes.volume import NO_NEIGHBOUR

#: Singular-value ratio (relative to the largest) under which the probes are taken to span fewer dims.
FLATNESS = 1e-9
#: Size of the lift that breaks Delaunay ties, relative to nn² (must stay below 1 to keep every probe).
TIE_BREAK = 1e-3
_TIE_SEED = 0x1B5
#: Simplices whose solid sine at vertex 0 is below this are degenerate (a regular tet has ~0.69).
SLIVER_QUALITY = 1e-10
#: Barycentric tolerance for "inside" in the walk (coordinates are normalised to the probe bounds).
INSIDE_TOLERANCE = 1e-12
#: Steps `locate` allows its walk from the nearest probe before falling back to a nearest search.
LOCATE_STEPS = 64
#: Steps for the walks still going after LOCATE_STEPS; a walk on a sound mesh never cycles.
LONG_WALK_STEPS = 4096
_CHUNK = 1 << 16


class MeshError(ValueError):
    """The probes cannot be meshed (no valid probe, wrong shapes)."""


@dataclass(eq=False)
class TetMesh:
    """The mesh over the valid probes, indices into the full probe list (invalid probes keep theirs).

    positions  : float64 (N, 3) every probe of the layout
    vertices   : uint32 (T, 4) probe indices, positively oriented (det[b−a, c−a, d−a] > 0); empty
                 when dimension < 3
    neighbours : uint32 (T, 4) the tet across the face opposite vertex k; NO_NEIGHBOUR (0xFFFFFFFF) on
                 the hull
    dimension  : 3, or 2 / 1 / 0 for coplanar, collinear or single-probe layouts
    lower_simplices  : int64 (K, dimension+1) probe indices of the triangles / segments / the probe
                       when dimension < 3, else None
    lower_neighbours : int64 (K, dimension+1) across the facet opposite vertex k, −1 on the boundary
    frame_origin, frame_basis : float64 (3,) and (dimension, 3): working coordinates of a point p are
                       (p − origin) @ basis.T (basis rows are orthogonal, scaled by 1 / extent)
    warnings   : human-readable notes (probes left out, degenerate tets dropped)
    """

    positions: np.ndarray
    vertices: np.ndarray
    neighbours: np.ndarray
    dimension: int = 3
    lower_simplices: np.ndarray | None = None
    lower_neighbours: np.ndarray | None = None
    frame_origin: np.ndarray | None = None
    frame_basis: np.ndarray | None = None
    warnings: list[str] = field(default_factory=list)
    _cache: _Simplicial | None = field(default=None, init=False, repr=False)

    @property
    def simplices(self) -> np.ndarray:
        """int64 (K, 4): probe indices per simplex; lower dimensions repeat their last vertex."""
        if self.dimension == 3:
            return self.vertices.astype(np.int64)
        s = self.lower_simplices
        return np.concatenate([s, np.repeat(s[:, -1:], 3 - self.dimension, axis=1)], axis=1)

    @property
    def tet_count(self) -> int:
        return int(self.vertices.shape[0])

    def probe_indices(self, tet: np.ndarray) -> np.ndarray:
        """int64 (..., 4): the probes that the weights of `locate` apply to."""
        return self.simplices[np.asarray(tet)]

    def __getstate__(self) -> dict:
        # the search structure is derived and rebuilt on first use, and about six times the mesh's
        # size: a prepared setup travels from its worker and into the store without it
        return {**self.__dict__, "_cache": None}


# --- building -------------------------------------------------------------------------------------


def build_mesh(layout_or_positions, grid_shape=None, valid=None) -> TetMesh:
    """Mesh the valid probes.

    layout_or_positions : a `lightprobes.layout.Layout` (its grid_shape is used) or float (N, 3)
    grid_shape : (nx, ny, nz) when the positions are such a grid (x fastest); positions that are
                 not one (e.g. relocated probes) are triangulated by Delaunay instead
    valid      : bool (N,), probes to include (default all); the others keep their indices but are
                 in no tet
    Raises MeshError when no probe is valid or shapes disagree.
    """
    if hasattr(layout_or_positions, "positions"):
        if grid_shape is None:
            grid_shape = layout_or_positions.grid_shape
        positions = layout_or_positions.positions
    else:
        positions = layout_or_positions
    positions = np.ascontiguousarray(positions, dtype=np.float64)
    if positions.ndim != 2 or positions.shape[1] != 3:
        raise MeshError(f"positions: expected shape (N, 3), got {positions.shape}")
    if not np.all(np.isfinite(positions)):
        raise MeshError("positions: contains NaN or Inf")
    n = positions.shape[0]
    valid = np.ones(n, dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    if valid.shape != (n,):
        raise MeshError(f"valid: expected shape ({n},), got {valid.shape}")
    used = np.flatnonzero(valid)
    if len(used) == 0:
        raise MeshError("valid: no valid probe to mesh")
    if grid_shape is not None and len(used) == n and _is_grid(positions, grid_shape):
        vertices = _kuhn_grid(grid_shape)
        vertices = _orient(positions, vertices)
        return TetMesh(positions, vertices.astype(np.uint32), _to_u32(_face_neighbours(vertices)))
    return _delaunay_mesh(positions, used)


def _is_grid(positions: np.ndarray, grid_shape) -> bool:
    """The positions are an axis-aligned grid of `grid_shape` cells in layout order (x fastest)."""
    nx, ny, nz = (int(c) for c in grid_shape)
    if len(positions) != (nx + 1) * (ny + 1) * (nz + 1):
        return False
    p = positions.reshape(nz + 1, ny + 1, nx + 1, 3)
    lines = (p[0, 0, :, 0], p[0, :, 0, 1], p[:, 0, 0, 2])
    return (all(np.all(np.diff(line) > 0) for line in lines)
            and np.array_equal(p[..., 0], np.broadcast_to(lines[0][None, None, :], p.shape[:3]))
            and np.array_equal(p[..., 1], np.broadcast_to(lines[1][None, :, None], p.shape[:3]))
            and np.array_equal(p[..., 2], np.broadcast_to(lines[2][:, None, None], p.shape[:3])))


def _to_u32(neighbours: np.ndarray) -> np.ndarray:
    out = neighbours.astype(np.int64)
    out[out < 0] = NO_NEIGHBOUR
    return out.astype(np.uint32)


def _kuhn_grid(grid_shape) -> np.ndarray:
    """int64 (6·nx·ny·nz, 4): each cell split into 6 tets sharing its (0,0,0)–(1,1,1) diagonal."""
    nx, ny, nz = (int(c) for c in grid_shape)
    sx, sy = 1, nx + 1
    sz = (nx + 1) * (ny + 1)
    k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    base = (i * sx + j * sy + k * sz).ravel()
    step = (sx, sy, sz)
    tets = []
    for perm in itertools.permutations(range(3)):
        a = base
        b = a + step[perm[0]]
        c = b + step[perm[1]]
        d = c + step[perm[2]]
        tets.append(np.stack([a, b, c, d], axis=1))
    return np.concatenate(tets, axis=0)


def signed_volumes(coords: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Six times the signed volume of each tet: float64 (T,), positive for positive orientation.

    coords : float (N, 3); tets : int (T, 4) indices into coords.
    """
    a = coords[tets[:, 0]]
    return np.einsum("ij,ij->i", np.cross(coords[tets[:, 1]] - a, coords[tets[:, 2]] - a), coords[tets[:, 3]] - a)


def _orient(positions: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Swap the last two vertices of negatively oriented tets (in bounds-normalised coordinates)."""
    lo, hi = positions.min(axis=0), positions.max(axis=0)
    coords = (positions - 0.5 * (lo + hi)) / max(float((hi - lo).max()), np.finfo(float).tiny)
    tets = tets.copy()
    neg = signed_volumes(coords, tets) < 0
    tets[neg, 2], tets[neg, 3] = tets[neg, 3], tets[neg, 2].copy()
    return tets


def _face_neighbours(simplices: np.ndarray) -> np.ndarray:
    """int64 (K, m): the simplex sharing the facet opposite vertex k, −1 where none does.

    A facet shared by more than two simplices (a broken mesh) links only its first two.
    """
    k, m = simplices.shape
    nb = np.full((k, m), -1, dtype=np.int64)
    if k == 0 or m == 1:
        return nb
    faces = np.sort(np.concatenate([np.delete(simplices, j, axis=1) for j in range(m)], axis=0), axis=1)
    owner = np.tile(np.arange(k), m)
    local = np.repeat(np.arange(m), k)
    order, f = _sorted_rows(faces)
    same = np.all(f[1:] == f[:-1], axis=1)
    first = np.flatnonzero(same & ~np.concatenate([[False], same[:-1]]))
    a, b = order[first], order[first + 1]
    nb[owner[a], local[a]] = owner[b]
    nb[owner[b], local[b]] = owner[a]
    return nb


def _sorted_rows(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Order that sorts integer rows lexicographically, and the sorted rows (one int64 key if it fits)."""
    width = max(int(rows.max()).bit_length(), 1) if rows.size else 1
    if width * rows.shape[1] <= 63:
        key = np.zeros(len(rows), dtype=np.int64)
        for j in range(rows.shape[1]):
            key = (key << width) | rows[:, j].astype(np.int64)
        order = np.argsort(key, kind="stable")
    else:
        order = np.lexsort(rows.T[::-1])
    return order, rows[order]


def _count_overshared(simplices: np.ndarray) -> int:
    m = simplices.shape[1]
    if m < 2 or len(simplices) < 3:
        return 0
    faces = np.sort(np.concatenate([np.delete(simplices, j, axis=1) for j in range(m)], axis=0), axis=1)
    _, f = _sorted_rows(faces)
    return int(np.count_nonzero(np.all(f[2:] == f[:-2], axis=1)))


def _frame(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Origin, basis (d, 3) scaled by 1/extent, and the dimension d spanned by `points`."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    origin = 0.5 * (lo + hi)
    extent = float((hi - lo).max())
    if extent == 0.0 or len(points) == 1:
        return origin, np.zeros((0, 3)), 0
    q = (points - origin) / extent
    _, s, vt = np.linalg.svd(q - q.mean(axis=0), full_matrices=False)
    d = int(np.count_nonzero(s > FLATNESS * s[0]))
    if d == 3:
        return origin, np.eye(3) / extent, 3
    return origin, vt[:d] / extent, d


def _delaunay_mesh(positions: np.ndarray, used: np.ndarray) -> TetMesh:
    warnings: list[str] = []
    pts = positions[used]
    origin, basis, d = _frame(pts)
    coords = (pts - origin) @ basis.T
    if d == 0:
        simplices = used[:1].reshape(1, 1)
        neighbours = np.full((1, 1), -1, dtype=np.int64)
        if len(used) > 1:
            warnings.append(f"{len(used) - 1} probes coincide with probe {used[0]} and are left out of the mesh")
    else:
        local = _regular_triangulation(coords)
        local = _drop_degenerate(coords, local, warnings)
        if d == 3:
            local = _orient(coords, local)
        simplices = used[local]
        neighbours = _face_neighbours(local)
        missing = np.flatnonzero(np.bincount(local.ravel(), minlength=len(used)) == 0)
        if len(missing):
            warnings.append(f"{len(missing)} probes (e.g. {used[missing[0]]}) are not mesh vertices: they "
                            "coincide with others to working precision")
        repeated = _count_overshared(local)
        if repeated:
            warnings.append(f"{repeated} faces are shared by more than two tets")
    if d == 3:
        return TetMesh(positions, simplices.astype(np.uint32), _to_u32(neighbours), warnings=warnings)
    spans, by = {2: ("a plane", "over triangles in it"), 1: ("a line", "along segments of it"),
                 0: ("a single point", "not at all (one probe)")}[d]
    warnings.insert(0, f"degenerate layout: the probes span only {spans}, so the mesh has no tetrahedra "
                       f"(T = 0) and sampling interpolates {by}")
    return TetMesh(positions, np.zeros((0, 4), np.uint32), np.zeros((0, 4), np.uint32), dimension=d,
                   lower_simplices=simplices.astype(np.int64), lower_neighbours=neighbours,
                   frame_origin=origin, frame_basis=basis, warnings=warnings)


def _regular_triangulation(coords: np.ndarray) -> np.ndarray:
    """int64 (K, d+1): Delaunay simplices of `coords` (n, d) with ties broken by a tiny lift."""
    n, d = coords.shape
    if n == d + 1:
        return np.arange(n).reshape(1, n)
    nn = cKDTree(coords).query(coords, k=2)[0][:, 1]
    u = np.random.default_rng(_TIE_SEED).random(n)
    height = np.einsum("ij,ij->i", coords, coords) + TIE_BREAK * nn * nn * u
    lifted = np.column_stack([coords, height])
    try:
        hull = ConvexHull(lifted, qhull_options="Qt Qbb Qc")
    except QhullError:
        hull = ConvexHull(lifted, qhull_options="Qt Qbb Qc QJ")
    lower = hull.equations[:, d] < -1e-12
    return hull.simplices[lower].astype(np.int64)


def _quality(coords: np.ndarray, simplices: np.ndarray) -> np.ndarray:
    """|det[e_1 … e_d]| / Π|e_k| over the edges at vertex 0 (the solid sine): 0 for flat simplices,
    independent of size and of edge-length ratios (a needle to a distant probe is not degenerate)."""
    v = coords[simplices]
    edges = v[:, 1:] - v[:, :1]
    d = coords.shape[1]
    vol = np.abs(np.linalg.det(edges)) if d > 1 else np.abs(edges[:, 0, 0])
    scale = np.prod(np.linalg.norm(edges, axis=2), axis=1)
    return vol / np.maximum(scale, np.finfo(float).tiny)


def _drop_degenerate(coords: np.ndarray, simplices: np.ndarray, warnings: list[str]) -> np.ndarray:
    keep = _quality(coords, simplices) >= SLIVER_QUALITY
    if not keep.all():
        warnings.append(f"dropped {int((~keep).sum())} degenerate (near-zero volume) simplices")
    return simplices[keep]


# --- location -------------------------------------------------------------------------------------


class _Simplicial:
    """Working-coordinate view of a mesh: simplices, neighbours, barycentric transforms, search trees."""

    def __init__(self, mesh: TetMesh):
        if mesh.dimension == 3:
            simp = mesh.vertices.astype(np.int64)
            nbr = mesh.neighbours.astype(np.int64)
            nbr[mesh.neighbours == NO_NEIGHBOUR] = -1
            used = np.unique(simp)
            if len(used):
                lo, hi = mesh.positions[used].min(axis=0), mesh.positions[used].max(axis=0)
            else:
                lo = hi = np.zeros(3)
            origin = 0.5 * (lo + hi)
            basis = np.eye(3) / max(float((hi - lo).max()), np.finfo(float).tiny)
        else:
            simp, nbr = mesh.lower_simplices, mesh.lower_neighbours
            origin, basis = mesh.frame_origin, mesh.frame_basis
        self.d = mesh.dimension
        self.origin, self.basis = origin, basis
        self.coords = (mesh.positions - origin) @ basis.T
        self.simp, self.nbr = simp, nbr
        self._seed_grid = None
        if len(simp) == 0:
            raise MeshError("mesh: no simplices to locate points in")
        if self.d == 0:
            return
        v = self.coords[simp]
        self.v0 = v[:, 0]
        edges = np.swapaxes(v[:, 1:] - v[:, :1], 1, 2)  # columns are edges
        det = np.linalg.det(edges)
        scale = np.prod(np.linalg.norm(edges, axis=1), axis=1)
        ok = np.abs(det) > 1e-14 * np.maximum(scale, np.finfo(float).tiny)
        inv = np.zeros_like(edges)
        if ok.any():
            inv[ok] = np.linalg.inv(edges[ok])
        if (~ok).any():  # flat tets (e.g. float32 positions read back): least-squares weights, never NaN
            inv[~ok] = np.linalg.pinv(edges[~ok])
        self.inv = inv
        used = np.unique(simp)
        self.vertex_ids = used
        self.vertex_tree = cKDTree(self.coords[used])
        first = np.full(len(mesh.positions), -1, dtype=np.int64)
        flat = simp.ravel()[::-1]
        first[flat] = np.repeat(np.arange(len(simp)), self.d + 1)[::-1]
        self.vertex_simplex = first
        # Boundary facets (hull, plus any facet left unmatched): candidates for the nearest point.
        owner, local = np.nonzero(nbr < 0)
        self.bnd_simplex, self.bnd_local = owner, local
        if len(owner):
            faces = _facet_vertices(simp, owner, local)
            fv = self.coords[faces]
            centroid = fv.mean(axis=1)
            self.bnd_tree = cKDTree(centroid)
            self.bnd_radius = float(np.linalg.norm(fv - centroid[:, None], axis=2).max())
            self.bnd_faces = faces
            # Facet id of (simplex, local vertex), and per boundary vertex its fan of facets (padded −1).
            self.bnd_of = np.full(simp.size, -1, dtype=np.int64)
            self.bnd_of[owner * (self.d + 1) + local] = np.arange(len(owner))
            fv_flat = faces.ravel()
            order = np.argsort(fv_flat, kind="stable")
            verts, start, count = np.unique(fv_flat[order], return_index=True, return_counts=True)
            self.fan_row = np.full(len(mesh.positions), -1, dtype=np.int64)
            self.fan_row[verts] = np.arange(len(verts))
            fan = np.full((len(verts), int(count.max())), -1, dtype=np.int64)
            slot = np.arange(len(order)) - np.repeat(start, count)
            fan[np.repeat(np.arange(len(verts)), count), slot] = order // faces.shape[1]
            self.fan = fan

    def seed(self, x: np.ndarray) -> np.ndarray:
        """Start simplex (M,) for points x (M, d): from a grid of about one cell per vertex whose
        cells hold the simplex reached from the vertex nearest their centre (built on first use)."""
        if self._seed_grid is None:
            lo, hi = self.coords[self.vertex_ids].min(axis=0), self.coords[self.vertex_ids].max(axis=0)
            extent = np.maximum(hi - lo, 1e-300)
            dims = np.array(cell_counts(extent, min(len(self.vertex_ids), 1 << 21), 256))
            axes = [lo[a] + (np.arange(dims[a]) + 0.5) * extent[a] / dims[a] for a in range(self.d)]
            centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, self.d)
            _, nearest = self.vertex_tree.query(centres)
            start = self.vertex_simplex[self.vertex_ids[nearest]]
            tet, _, _ = walk_simplices(self, start, centres, LOCATE_STEPS)
            self._seed_grid = (lo, extent, dims, tet.reshape(tuple(dims)))
        lo, extent, dims, grid = self._seed_grid
        cell = np.clip(np.floor((x - lo) / extent * dims), 0, dims - 1).astype(np.int64)
        return grid[tuple(cell.T)]

    def barycentric(self, tets: np.ndarray, x: np.ndarray) -> np.ndarray:
        """float64 (M, d+1) weights of points x (M, d) in simplices tets (M,)."""
        lam = np.einsum("mij,mj->mi", self.inv[tets], x - self.v0[tets])
        return np.concatenate([1.0 - lam.sum(axis=1, keepdims=True), lam], axis=1)


def cell_counts(extent: np.ndarray, target: int, max_axis: int) -> list[int]:
    """Cells per axis, about `target` in all, as close to cubes as `extent` (d,) allows.

    h = (Π extent_a / target)^(1/k) over the k axes at least h long (thinner ones get one cell),
    D_a = clamp(round(extent_a / h), 1, max_axis).
    """
    extent = np.maximum(np.asarray(extent, dtype=np.float64), 0.0)
    spread = extent > 0
    h = 1.0
    for _axis in range(len(extent)):
        if not spread.any():
            return [1] * len(extent)
        h = (float(np.prod(extent[spread])) / target) ** (1.0 / int(spread.sum()))
        thin = spread & (extent < h)
        if not thin.any():
            break
        spread &= ~thin
    return [int(min(max(round(e / h), 1), max_axis)) if s else 1 for e, s in zip(extent, spread, strict=True)]


def _facet_vertices(simp: np.ndarray, owner: np.ndarray, local: np.ndarray) -> np.ndarray:
    m = simp.shape[1]
    cols = np.arange(m)[None, :].repeat(len(owner), axis=0)
    mask = cols != local[:, None]
    return simp[owner][mask].reshape(len(owner), m - 1)


def search_structure(mesh: TetMesh) -> _Simplicial:
    """The mesh's location structures in working coordinates, built on first use and kept."""
    if mesh._cache is None:
        mesh._cache = _Simplicial(mesh)
    return mesh._cache


def check_points(points, name: str = "points") -> np.ndarray:
    """float64 (..., 3) contiguous, or ValueError naming the first non-finite query."""
    arr = np.ascontiguousarray(points, dtype=np.float64)
    if arr.ndim < 1 or arr.shape[-1] != 3:
        raise ValueError(f"{name}: expected shape (..., 3), got {arr.shape}")
    bad = ~np.isfinite(arr)
    if bad.any():
        first = np.argwhere(bad.any(axis=-1))[0]
        index = "".join(f"[{int(i)}]" for i in first)
        raise ValueError(f"{name}{index}: must be finite, got {arr[tuple(first)].tolist()}")
    return arr


def locate(mesh: TetMesh, points) -> tuple[np.ndarray, np.ndarray]:
    """Simplex and barycentric weights of each point.

    points : float (..., 3), finite (NaN or Inf raise ValueError naming the point)
    Returns tet int64 (...,) indexing ``mesh.simplices`` (``mesh.vertices`` when dimension is 3) and
    weights float64 (..., 4), ≥ 0, summing to 1, for the probes ``mesh.probe_indices(tet)``. Points
    outside the hull get the weights of the nearest point of the hull.
    """
    arr = check_points(points)
    shape = arr.shape[:-1]
    flat = arr.reshape(-1, 3)
    s = search_structure(mesh)
    tet = np.zeros(len(flat), dtype=np.int64)
    weights = np.zeros((len(flat), 4))
    for start in range(0, len(flat), _CHUNK * 4):
        sl = slice(start, start + _CHUNK * 4)
        tet[sl], weights[sl] = _locate_unchecked(s, flat[sl])
    return tet.reshape(shape), weights.reshape(shape + (4,))


def _locate_unchecked(s: _Simplicial, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    m = len(p)
    if s.d == 0:
        w = np.zeros((m, 4))
        w[:, 0] = 1.0
        return np.zeros(m, dtype=np.int64), w
    x = (p - s.origin) @ s.basis.T
    tet, bary, status = walk_simplices(s, s.seed(x), x, LOCATE_STEPS)
    slow = np.flatnonzero(status == 2)
    if len(slow):  # long walks (thin fans of tets): let them go on; only a broken mesh needs more
        tet[slow], bary[slow], status[slow] = walk_simplices(s, tet[slow], x[slow], LONG_WALK_STEPS)
        stuck = slow[status[slow] == 2]
        if len(stuck):  # a cycle (tets inverted by float32 storage): the nearest point of where it is
            bary[stuck], _ = closest_in_simplices(s, tet[stuck], x[stuck])
            status[stuck] = 0
    out = np.flatnonzero(status == 1)
    if len(out) and s.d >= 2:
        exit_facet = s.bnd_of[tet[out] * (s.d + 1) + np.argmin(bary[out], axis=1)]
        t, b, certified = _descend_hull(s, exit_facet, x[out])
        tet[out[certified]], bary[out[certified]] = t[certified], b[certified]
        status[out[certified]] = 0
    lost = np.flatnonzero(status != 0)
    if len(lost):
        tet[lost], bary[lost] = _nearest_on_boundary(s, x[lost])
    return tet, pad_weights(clamp_weights(bary))


def pad_weights(bary: np.ndarray) -> np.ndarray:
    """(M, d+1) weights as (M, 4), zeros after the simplex's own vertices."""
    out = np.zeros((len(bary), 4))
    out[:, : bary.shape[1]] = bary
    return out


def clamp_weights(bary: np.ndarray) -> np.ndarray:
    """Clamp rounding-level negatives and renormalise to sum 1."""
    w = np.maximum(bary, 0.0)
    return w / w.sum(axis=1, keepdims=True)


def walk_simplices(s: _Simplicial, start: np.ndarray, x: np.ndarray, max_steps: int):
    """Visibility walk: from `start`, cross the facet with the most negative weight until none is.

    Returns tet int64 (M,), raw barycentric float64 (M, d+1), status int8 (M,): 0 inside, 1 left
    through a boundary facet (the point is outside it; tet is the last simplex), 2 out of steps.
    """
    m = len(x)
    tet = start.copy()
    bary = np.zeros((m, s.d + 1))
    status = np.full(m, 2, dtype=np.int8)
    live = np.arange(m)
    # Bounded: a walk on a Delaunay mesh never cycles, but one on a mesh read from a file may.
    for _step in range(max_steps):
        if len(live) == 0:
            break
        t = tet[live]
        b = s.barycentric(t, x[live])
        bary[live] = b
        k = np.argmin(b, axis=1)
        worst = b[np.arange(len(live)), k]
        inside = worst >= -INSIDE_TOLERANCE
        nxt = s.nbr[t, k]
        exited = ~inside & (nxt < 0)
        status[live[inside]] = 0
        status[live[exited]] = 1
        move = ~inside & ~exited
        tet[live[move]] = nxt[move]
        live = live[move]
    if len(live):
        bary[live] = s.barycentric(tet[live], x[live])
    return tet, bary, status


def closest_in_simplices(s: _Simplicial, tets: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weights (M, d+1) of the point of simplex tets[i] nearest x[i], and the squared distance (M,)."""
    bary = s.barycentric(tets, x)
    v = s.coords[s.simp[tets]]
    w, dist2 = _closest_on_faces(x, v)
    inside = np.all(bary >= 0.0, axis=1)
    w[inside] = bary[inside]
    dist2[inside] = 0.0
    return w, dist2


def _closest_on_triangles(x: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest point of triangles v (M, 3, d) to x (M, d), by Voronoi regions (Ericson, Real-Time
    Collision Detection §5.1.5). Returns weights (M, 3) and squared distances (M,)."""
    a, b, c = v[:, 0], v[:, 1], v[:, 2]
    ab, ac, ap = b - a, c - a, x - a
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    abab, abac, acac = np.einsum("ij,ij->i", ab, ab), np.einsum("ij,ij->i", ab, ac), np.einsum("ij,ij->i", ac, ac)
    d3, d4 = d1 - abab, d2 - abac
    d5, d6 = d1 - abac, d2 - acac
    vc, vb, va = d1 * d4 - d3 * d2, d5 * d2 - d1 * d6, d3 * d6 - d5 * d4

    def ratio(num, den):
        return num / np.where(den != 0.0, den, 1.0)

    t_ab = ratio(d1, d1 - d3)
    t_ac = ratio(d2, d2 - d6)
    t_bc = ratio(d4 - d3, (d4 - d3) + (d5 - d6))
    total = va + vb + vc
    fv, fw = ratio(vb, total), ratio(vc, total)
    one, zero = np.ones_like(d1), np.zeros_like(d1)
    regions = [
        (d1 <= 0) & (d2 <= 0),
        (d3 >= 0) & (d4 <= d3),
        (vc <= 0) & (d1 >= 0) & (d3 <= 0),
        (d6 >= 0) & (d5 <= d6),
        (vb <= 0) & (d2 >= 0) & (d6 <= 0),
        (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0),
    ]
    choices_v = [zero, one, t_ab, zero, zero, 1.0 - t_bc]
    choices_w = [zero, zero, zero, one, t_ac, t_bc]
    wv = np.select(regions, choices_v, fv)
    ww = np.select(regions, choices_w, fw)
    weights = np.stack([1.0 - wv - ww, wv, ww], axis=1)
    q = a + wv[:, None] * ab + ww[:, None] * ac
    return weights, np.einsum("ij,ij->i", x - q, x - q)


def _closest_on_faces(x: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest point to x (M, d) of the faces, up to triangles, of simplices v (M, m, d).

    A facet (m ≤ d) counts itself; a full-dimensional simplex (m = d + 1) only its proper faces, as
    callers test its inside by barycentric weights. Returns weights (M, m) over the m vertices and
    squared distances (M,). Each sub-simplex's projection counts only where its own weights are
    ≥ 0; vertices always count, so the minimum is over a non-empty set.
    """
    mcount, m, d = v.shape
    if m == 3 and d == 3:
        return _closest_on_triangles(x, v)
    largest = min(m - (m == d + 1), 3)
    best = np.full(mcount, np.inf)
    weights = np.zeros((mcount, m))
    for size in range(1, largest + 1):
        for sub in itertools.combinations(range(m), size):
            base = v[:, sub[0]]
            r = x - base
            if size == 1:
                lam = np.zeros((mcount, 0))
            elif size == 2:
                e = v[:, sub[1]] - base
                ee = np.einsum("ij,ij->i", e, e)
                lam = (np.einsum("ij,ij->i", e, r) / np.where(ee > 0, ee, np.inf))[:, None]
            else:
                e1, e2 = v[:, sub[1]] - base, v[:, sub[2]] - base
                a, b, c = (np.einsum("ij,ij->i", e1, e1), np.einsum("ij,ij->i", e1, e2),
                           np.einsum("ij,ij->i", e2, e2))
                r1, r2 = np.einsum("ij,ij->i", e1, r), np.einsum("ij,ij->i", e2, r)
                det = a * c - b * b
                safe = np.where(det > 1e-14 * a * c, det, np.inf)
                lam = np.stack([(c * r1 - b * r2) / safe, (a * r2 - b * r1) / safe], axis=1)
            full = np.concatenate([1.0 - lam.sum(axis=1, keepdims=True), lam], axis=1)
            ok = np.all(full >= 0.0, axis=1)
            point = full[:, :1] * base
            for j in range(1, size):
                point = point + full[:, j : j + 1] * v[:, sub[j]]
            dist2 = np.einsum("ij,ij->i", x - point, x - point)
            better = ok & (dist2 < best)
            best = np.where(better, dist2, best)
            w_sub = np.zeros((int(better.sum()), m))
            w_sub[:, list(sub)] = full[better]
            weights[better] = w_sub
    return weights, best


def _descend_hull(s: _Simplicial, facet: np.ndarray, x: np.ndarray):
    """Nearest hull point by descent over boundary facets, from the facet each walk left through.

    Each round moves to the facet, among the fans of the vertices supporting the current nearest
    point, that is strictly nearer; it stops where none is. The result is certified where x − q lies
    in the normal cone of the hull at q (for a convex hull that makes q the nearest point): every
    fan vertex u has (x − q)·(u − q) ≤ 0. Returns simplex (M,), weights (M, d+1), certified (M,) bool.
    """
    m, d = len(x), s.d
    cur = facet.copy()
    valid = cur >= 0
    cur[~valid] = 0
    w, d2 = _closest_on_faces(x, s.coords[s.bnd_faces[cur]])
    live = np.flatnonzero(valid)
    for _round in range(64):  # each round strictly decreases the distance, so it cannot cycle
        if len(live) == 0:
            break
        fw = w[live]
        top = np.argsort(-fw, axis=1)[:, :2]
        v1 = s.bnd_faces[cur[live], top[:, 0]]
        second = fw[np.arange(len(live)), top[:, 1]] > 0.0
        v2 = np.where(second, s.bnd_faces[cur[live], top[:, 1]], v1)
        cand = np.concatenate([s.fan[s.fan_row[v1]], s.fan[s.fan_row[v2]]], axis=1)
        c = cand.shape[1]
        cw, cd2 = _closest_on_faces(np.repeat(x[live], c, axis=0), s.coords[s.bnd_faces[np.maximum(cand, 0)].reshape(-1, d)])
        cd2 = np.where(cand.ravel() >= 0, cd2, np.inf).reshape(len(live), c)
        j = np.argmin(cd2, axis=1)
        best = cd2[np.arange(len(live)), j]
        move = best < d2[live] * (1.0 - 1e-12) - 1e-300
        moved = live[move]
        cur[moved] = cand[move, j[move]]
        w[moved] = cw.reshape(len(live), c, d)[move, j[move]]
        d2[moved] = best[move]
        live = moved
    # Certificate: the normal cone condition over the fans of every vertex carrying weight.
    q = np.einsum("mk,mkj->mj", w, s.coords[s.bnd_faces[cur]])
    r = x - q
    scale = np.sqrt(d2) + 1e-300
    certified = valid.copy()
    certified[live] = False
    for col in range(d):
        v = s.bnd_faces[cur, col]
        fans = s.fan[s.fan_row[v]]
        carries = w[:, col] > 0.0
        for slot in range(fans.shape[1]):
            f = fans[:, slot]
            has = carries & (f >= 0)
            for k in range(d):
                u = s.coords[s.bnd_faces[np.maximum(f, 0), k]]
                ok = np.einsum("ij,ij->i", r, u - q) <= 1e-9 * scale * np.linalg.norm(u - q, axis=1)
                certified &= ~has | ok
    # A nearest point inside a facet: x must be on its outer side (the owning simplex's other vertex inside).
    inner = s.coords[s.simp[s.bnd_simplex[cur], s.bnd_local[cur]]]
    certified &= np.einsum("ij,ij->i", r, inner - q) <= 1e-9 * scale * np.linalg.norm(inner - q, axis=1)
    full = np.zeros((m, d + 1))
    loc = s.bnd_local[cur]
    cols = np.arange(d + 1)[None, :] != loc[:, None]
    full[cols] = w.ravel()
    return s.bnd_simplex[cur], full, certified


def _nearest_on_boundary(s: _Simplicial, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For points outside: simplex and weights of the nearest point on the boundary facets.

    Exact: candidates are the k boundary facets with the nearest centroids, and k grows until no
    farther facet can be closer (centroid distance − facet radius ≥ best distance).
    """
    m = len(x)
    tet = np.zeros(m, dtype=np.int64)
    bary = np.zeros((m, s.d + 1))
    nb = len(s.bnd_simplex)
    for start in range(0, m, _CHUNK):
        idx = np.arange(start, min(m, start + _CHUNK))
        k = min(8, nb)
        for _round in range(16):  # k at least quadruples each round, so this ends at k = nb
            cd, ci = s.bnd_tree.query(x[idx], k=k)
            cd, ci = cd.reshape(len(idx), k), ci.reshape(len(idx), k)
            faces = s.bnd_faces[ci.ravel()]
            xr = np.repeat(x[idx], k, axis=0)
            w, d2 = _closest_on_faces(xr, s.coords[faces])
            d2 = d2.reshape(len(idx), k)
            j = np.argmin(d2, axis=1)
            pick = ci[np.arange(len(idx)), j]
            wf = w.reshape(len(idx), k, -1)[np.arange(len(idx)), j]
            t, loc = s.bnd_simplex[pick], s.bnd_local[pick]
            full = np.zeros((len(idx), s.d + 1))
            cols = np.arange(s.d + 1)[None, :] != loc[:, None]
            full[cols] = wf.ravel()
            tet[idx], bary[idx] = t, full
            done = np.sqrt(d2[np.arange(len(idx)), j]) + s.bnd_radius <= cd[:, -1]
            if k == nb or done.all():
                break
            idx = idx[~done]
            k = min(nb, k * 4)
    return tet, bary
