"""The one module that talks to embree: float32 conversion, the ray offset, closest hit and occlusion.

Everything outside works in float64 world coordinates. Here the scene is shifted so that its bounding
box is centred on the origin before it is rounded to float32: embree's float32 then resolves the same
*relative* detail whether the scene sits at the origin or 1e6 units away, and the ray offset can be a
fixed fraction of the scene's extent.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

try:
    from embreex import rtcore_scene as _rtcs
    from embreex.mesh_construction import TriangleMesh as _TriangleMesh
except ImportError:  # the client installs without embree; only baking needs it
    _rtcs = None
    _TriangleMesh = None

#: Ray origins are pushed off a surface by this fraction of the scene's bounding-box diagonal. float32
#: resolves about 6e-8 of the extent after centring; 1e-5 leaves two orders of margin for embree's
#: watertight-but-float32 hit distances, and stays far below any feature a probe bake resolves.
RAY_OFFSET_REL = 1e-5
#: Shadow rays stop this much short of their target (same reason, same scale).
SHADOW_SHORTEN_REL = 2e-5


@dataclass
class Hits:
    """Closest hits, flat parallel arrays of the ray count n.

    t    : float64 (n,)  distance along the (unit) direction; inf where the ray missed
    prim : int64 (n,)    face index into the scene's faces; -1 where it missed
    u, v : float64 (n,)  barycentric coordinates of the hit on the face (point = (1-u-v) v0 + u v1 + v v2)
    """

    t: np.ndarray
    prim: np.ndarray
    u: np.ndarray
    v: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        return self.prim >= 0


class Tracer:
    """Closest-hit and occlusion queries over one triangle soup.

    vertices : float (V, 3), world units; faces : int (F, 3), counter-clockwise front faces.
    `face_normals` are unit geometric normals (front side), float64 (F, 3); `face_areas` float64 (F,).
    `rays_traced` counts every ray passed to embree (closest hit and occlusion), for the bake report;
    `embree_seconds` is the CPU time spent inside embree itself (closest hit, occlusion), for the
    ray-rate bench; CPU rather than wall time so that a busy machine does not skew the split.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        if _rtcs is None:
            raise RuntimeError("embreex is not installed: install probebake[worker] to bake")
        vertices = np.asarray(vertices, dtype=np.float64)
        faces = np.asarray(faces, dtype=np.int64)
        self.vertices = vertices
        self.faces = faces
        if len(faces):
            lo, hi = vertices[faces].reshape(-1, 3).min(0), vertices[faces].reshape(-1, 3).max(0)
        else:
            lo = hi = np.zeros(3)
        self.bounds = np.stack([lo, hi])
        self.shift = (lo + hi) / 2.0
        self.extent = float(np.linalg.norm(hi - lo)) or 1.0
        self.epsilon = RAY_OFFSET_REL * self.extent
        self.shadow_shorten = SHADOW_SHORTEN_REL * self.extent
        tri = vertices[faces] if len(faces) else np.zeros((0, 3, 3))
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]) if len(faces) else np.zeros((0, 3))
        norm = np.linalg.norm(cross, axis=1)
        self.face_areas = norm / 2.0
        self.face_normals = cross / np.where(norm > 0, norm, 1.0)[:, None]
        # Hit points are rebuilt from these (one gather each) rather than from faces → vertices.
        self._v0 = np.ascontiguousarray(tri[:, 0])
        self._e1 = np.ascontiguousarray(tri[:, 1] - tri[:, 0])
        self._e2 = np.ascontiguousarray(tri[:, 2] - tri[:, 0])
        self.rays_traced = 0
        self.embree_seconds = {"intersect": 0.0, "occluded": 0.0}
        self._scene = None
        if len(faces):
            self._scene = _rtcs.EmbreeScene()
            _TriangleMesh(self._scene, (tri - self.shift).astype(np.float32))

    def _prepare(self, origins, directions, tmax):
        o = np.ascontiguousarray(np.asarray(origins, dtype=np.float64) - self.shift, dtype=np.float32)
        d = np.ascontiguousarray(directions, dtype=np.float32)
        n = o.shape[0]
        self.rays_traced += n
        if tmax is None:
            dist = None
        else:
            # float32 max keeps "infinite" tmax representable for embree
            dist = np.ascontiguousarray(
                np.minimum(np.broadcast_to(np.asarray(tmax, dtype=np.float64), (n,)), 3.0e38),
                dtype=np.float32,
            )
        return o, d, dist

    def intersect(self, origins: np.ndarray, directions: np.ndarray, tmax=None) -> Hits:
        """Closest hit of each ray. origins, directions: (n, 3); tmax: scalar or (n,), default unbounded."""
        n = len(origins)
        if self._scene is None or n == 0:
            self.rays_traced += n
            return Hits(np.full(n, np.inf), np.full(n, -1, np.int64), np.zeros(n), np.zeros(n))
        o, d, dist = self._prepare(origins, directions, tmax)
        t0 = time.process_time()
        r = (
            self._scene.run(o, d, dists=dist, output=1)
            if dist is not None
            else self._scene.run(o, d, output=1)
        )
        self.embree_seconds["intersect"] += time.process_time() - t0
        prim = r["primID"].astype(np.int64)
        hit = prim >= 0
        t = np.where(hit, r["tfar"].astype(np.float64), np.inf)
        return Hits(t, prim, r["u"].astype(np.float64), r["v"].astype(np.float64))

    def intersect_prepared(self, o32: np.ndarray, d32: np.ndarray):
        """Closest hits of rays already in this tracer's frame: float32 (n, 3) C-contiguous origins with
        `shift` subtracted, and unit directions. Returns embree's own arrays: prim int32 (n,) (-1 =
        miss), t float32, u float32, v float32 — for the integrator's compiled kernels."""
        n = len(o32)
        self.rays_traced += n
        if self._scene is None or n == 0:
            z = np.zeros(n, np.float32)
            return np.full(n, -1, np.int32), np.full(n, np.inf, np.float32), z, z
        t0 = time.process_time()
        r = self._scene.run(o32, d32, output=1)
        self.embree_seconds["intersect"] += time.process_time() - t0
        return r["primID"], r["tfar"], r["u"], r["v"]

    def occluded_prepared(self, o32: np.ndarray, d32: np.ndarray, tmax32: np.ndarray) -> np.ndarray:
        """`occluded` for rays already in this tracer's frame (see `intersect_prepared`); tmax32 float32
        (n,) finite."""
        n = len(o32)
        self.rays_traced += n
        if self._scene is None or n == 0:
            return np.zeros(n, dtype=bool)
        t0 = time.process_time()
        occluded = self._scene.run(o32, d32, dists=tmax32, query="OCCLUDED") >= 0
        self.embree_seconds["occluded"] += time.process_time() - t0
        return occluded

    def occluded(self, origins: np.ndarray, directions: np.ndarray, tmax) -> np.ndarray:
        """True where anything lies along the ray within (0, tmax). tmax: scalar or (n,); may be inf."""
        n = len(origins)
        if self._scene is None or n == 0:
            self.rays_traced += n
            return np.zeros(n, dtype=bool)
        o, d, dist = self._prepare(origins, directions, tmax)
        t0 = time.process_time()
        occluded = self._scene.run(o, d, dists=dist, query="OCCLUDED") >= 0
        self.embree_seconds["occluded"] += time.process_time() - t0
        return occluded

    def hit_points(self, hits: Hits, mask: np.ndarray | None = None) -> np.ndarray:
        """World positions of the hits (where `mask`, default every hit), float64 (k, 3), from the
        float64 triangle and the barycentrics rather than origin + t·d, so error does not grow with t."""
        m = hits.hit if mask is None else mask
        prim = hits.prim[m]
        return self._v0[prim] + hits.u[m, None] * self._e1[prim] + hits.v[m, None] * self._e2[prim]

    def offset_origins(self, points: np.ndarray, normals: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """Push `points` off their surface along the normal, to the side that `directions` leave by."""
        side = np.sign(np.einsum("ij,ij->i", normals, directions))
        side[side == 0] = 1.0
        return points + (side * self.epsilon)[:, None] * normals
