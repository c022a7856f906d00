"""Octahedral depth maps: per probe, the mean and mean² distance to the first hit in each texel (DESIGN §3).

Each texel of the R×R octahedral tile (`lightprobes.octahedral`) is covered by a stratified s×s set of
rays, each jittered inside its stratum by uniforms hashed from the bake seed, so a probe's map never
depends on the batch it was traced in. Distances are clamped to the probe's `depth_max` and a ray that
hits nothing counts as `depth_max`: the shader's visibility test then treats open space as far away,
and the moments stay finite.

`depth_max` is per probe: 1.5 × the longest edge of the tetrahedra the probe belongs to (every point
the probe shades lies within that edge, so nothing it needs is clipped; the triangles or segments of a
lower-dimensional mesh count the same way), and 3 × the probe's local spacing for a probe in none (an
invalid probe, whose map no shader reads).
"""

from __future__ import annotations

import numpy as np

from lightprobes import octahedral
from worker.sampling import hash_uniforms, probe_keys
from worker.tracer import Tracer

#: Rays per texel side: 3 × 3 = 9 per texel, 1296 per probe at R = 12 (a third of production's 4096
#: camera rays, with no bounces); stratified, so a texel's mean stays inside the range of distances the
#: texel actually covers.
STRATA = 3
DEPTH_MAX_EDGE_FACTOR = 1.5
DEPTH_MAX_SPACING_FACTOR = 3.0
DEPTH_MAX_RULE = (
    "per probe: 1.5 x the longest edge of the probe's tetrahedra (triangles, segments in a lower-dimensional "
    "mesh); 3 x the distance to the nearest other probe for a probe in none; misses count as depth_max"
)
#: Stream id of the depth jitter in `hash_uniforms`, apart from the integrator's (bounces below 300, suns from 2^20).
DEPTH_STREAM = 0xDE9
#: Bound on rays per embree call, to keep a large batch's memory flat.
MAX_RAYS_PER_CALL = 1 << 18


def depth_max_per_probe(positions: np.ndarray, tet_vertices: np.ndarray, spacing: np.ndarray) -> np.ndarray:
    """`depth_max` of every probe (see the module docstring), float64 (N,).

    positions : float64 (N, 3); tet_vertices : uint32/int (T, 4) probe indices (a lower-dimensional
    simplex repeats a vertex, which adds only zero-length edges); spacing : float64 (N,).
    """
    positions = np.asarray(positions, dtype=np.float64)
    n = len(positions)
    longest = np.zeros(n)
    tets = np.asarray(tet_vertices, dtype=np.int64).reshape(-1, 4)
    for a in range(4):
        for b in range(a + 1, 4):
            length = np.linalg.norm(positions[tets[:, a]] - positions[tets[:, b]], axis=1)
            np.maximum.at(longest, tets[:, a], length)
            np.maximum.at(longest, tets[:, b], length)
    return np.where(
        longest > 0, DEPTH_MAX_EDGE_FACTOR * longest, DEPTH_MAX_SPACING_FACTOR * np.asarray(spacing, float)
    )


def texel_sample_points(resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """Octahedral coordinates of each texel's centre and its strata offsets.

    Returns centres float64 (R, R, 2) in [-1, 1]², indexed [v][u] as `octahedral.texel_centres`, and
    the lower corners of the s×s strata relative to the centre, float64 (s², 2), in the same units.
    """
    centres = octahedral.texel_centres(resolution)
    size = 2.0 / resolution
    k = np.arange(STRATA, dtype=np.float64) / STRATA - 0.5
    corners = np.stack(np.meshgrid(k, k, indexing="ij"), axis=-1).reshape(-1, 2) * size
    return centres, corners


def texel_ray_directions(resolution: int, seed: int) -> np.ndarray:
    """The depth rays of every texel: unit float64 (R, R, s², 3), indexed [v][u] like the tile.

    Each texel's square is cut into s×s strata and one ray is jittered inside each, by uniforms hashed
    from the bake seed; every probe uses the same set (the texel grid already fixes where a map's
    detail lies, so varying the jitter per probe would buy nothing but cost).
    """
    r = int(resolution)
    centres, corners = texel_sample_points(r)
    per_texel = len(corners)
    key = probe_keys(seed, np.array([0]))
    u = hash_uniforms(np.repeat(key, r * r * per_texel), np.arange(r * r * per_texel), DEPTH_STREAM, 2)
    jitter = u.reshape(r, r, per_texel, 2) * (2.0 / (r * STRATA))
    return octahedral.decode(np.clip(centres[:, :, None, :] + corners + jitter, -1.0, 1.0))


def depth_maps(
    tracer: Tracer,
    positions: np.ndarray,
    probe_indices: np.ndarray,
    depth_max: np.ndarray,
    resolution: int,
    seed: int,
) -> np.ndarray:
    """Depth moments of each probe: float32 (B, R, R, 2), [..., 0] mean, [..., 1] mean² distance.

    positions : float64 (B, 3); probe_indices : int (B,) the probes' indices in the layout (the rays do
    not depend on them: a probe's map is a function of its position, depth_max and the seed alone);
    depth_max : float64 (B,) positive; resolution : R.
    """
    positions = np.asarray(positions, dtype=np.float64)
    depth_max = np.asarray(depth_max, dtype=np.float64)
    b, r = len(positions), int(resolution)
    dirs = texel_ray_directions(r, seed).reshape(-1, 3)
    per_probe = len(dirs)
    per_texel = per_probe // (r * r)
    out = np.empty((b, r, r, 2), dtype=np.float32)
    probes_per_call = max(1, MAX_RAYS_PER_CALL // per_probe)
    for start in range(0, b, probes_per_call):
        stop = min(b, start + probes_per_call)
        m = stop - start
        dmax = np.repeat(depth_max[start:stop], per_probe)
        origins = np.repeat(positions[start:stop], per_probe, axis=0)
        hits = tracer.intersect(origins, np.tile(dirs, (m, 1)), tmax=dmax)
        t = np.minimum(hits.t, dmax).reshape(m, r, r, per_texel)
        out[start:stop, ..., 0] = t.mean(axis=-1)
        out[start:stop, ..., 1] = (t * t).mean(axis=-1)
    return out
