"""The surface irradiance cache of the `cache` estimator (docs/estimators.md): a first pass that
estimates the non-delta irradiance arriving on the surfaces the probes see, and its use at each camera
ray's first hit (final gathering).

Build (the graph's `cache` stage, in batches by probe). From every valid probe,
`quality.cache_points_per_probe` rays (a spherical Fibonacci set under a random rotation keyed by
(bake seed, probe index)) find surface points x, each on the side facing the probe. From each x one path
of the bake's own path tracer estimates L = E(x)/π, where E is the irradiance at x from everything but
the delta lights' direct arrival (emitters by next-event estimation, the sky, every bounce): the first
vertex is shaded with albedo 1 and without point, spot and directional lights. Points are binned into
world cells of edge `cache_cell` × the probes' median spacing (`CacheGrid`) × the octahedral bin of
the side's normal (`NORMAL_BINS`); a cell's value C is the mean of its points' L, and the covariance of that mean is
kept for the error estimate.

Determinism: a batch's points depend only on its probes (randomness keyed per probe), and the
reduction concatenates every batch in probe order before binning, so the cache has the same bits for
any batch split or worker count.

Use (`final_gather`, called by `worker.integrator` for the `cache` estimator). At a camera ray's first
hit x in a cell with at least `MIN_CELL_POINTS` points, the radiance toward the probe is
Le(x) (as the path tracer finds it) + ρ(x)/π·E_delta(x) (one shadow ray per delta light, as the path
tracer's first vertex casts them) + ρ(x)·C[cell(x)]; the path ends there. A hit in a thinner cell goes
on as the path tracer's path (unbiased). The bias is the cell's mean standing for the value at x.

Two passes (`quality.cache_seed_points_per_probe` > 0, the default): a first, thinner cache of full
paths (the seed, the graph's `cache_seed` stage) is built first; the cache's own paths then end on the
seed at their second vertex as camera rays end on the cache at their first, so each cache point costs
about 3 rays instead of 9 and carries only its first bounce's noise (docs/estimators.md measures it).

Error: the rounds share the cache, so their spread misses its noise; `cache_error_sq` adds the linear
propagation Σ_cells (∂E/∂C_cell)ᵀ Cov(C_cell) (∂E/∂C_cell) to each probe's squared error, and through
the cache's links to its seed (∂C/∂C_seed) the seed's as well.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numba import njit

from lightprobes.sh import Y00, Y1, Y2_ABS, Y20, Y22
from worker.lighting import LUMINANCE
from worker.pathkernels import add_unoccluded, shade_vertices
from worker.sampling import hash_uniforms, probe_keys, random_rotation, spherical_fibonacci

#: A cell with fewer points than this is not used: its hits go on as traced paths.
MIN_CELL_POINTS = 4
#: Cache rays count from here in each probe's counter space: camera rays stay far below it
#: (MAX_RAYS_PER_PROBE = 2^22), so the cache's random numbers never repeat a camera ray's.
CACHE_COUNTER_BASE = 1 << 40
#: The seed pass counts from here (cache points per probe stay below 2^16, far from it).
SEED_COUNTER_BASE = CACHE_COUNTER_BASE + (1 << 32)
#: The seed's full paths play Russian roulette from their first bounce, not from the camera paths'
#: `min_bounces_rr`: under Sponza's 0.8 albedo every path otherwise runs to its fifth bounce, and the
#: seed is a third of an interior bake's rays. Unbiased; 9.2 → 7.8 rays a seed point there, its noise
#: lost in the probes' (docs/estimators.md, round 5).
SEED_MIN_BOUNCES_RR = 1
#: Hash stream of the cache rays' rotation (the integrator's streams are 1-3, 16+, 2^19+, 2^20+).
_S_CACHE_ROTATION = 7
_UNIT = np.ones(1)  # n p_dir of a cache point's first ray (no light samples at a cache point to weigh it against)
#: Cell indices per axis are kept in 18 bits around the grid's origin (with the normal bins: 59 bits).
_AXIS_BITS = 18
#: Normals are binned on an R×R octahedral tile (about 40° a bin at 6): a cell on a curved surface
#: (a column, an arch) would otherwise mix sides facing the light with sides facing away, and a probe
#: sees mostly the sides facing it (measured on Sponza: +0.6% in the aisles with the 6 axis buckets
#: whatever the cell size).
NORMAL_BINS = 6


@dataclass(frozen=True)
class CacheGrid:
    """World cells of edge `cell` from `origin` (3,); with the normal's octahedral bin, a cell key."""

    origin: tuple[float, float, float]
    cell: float

    def keys(self, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """int64 (k,) key of (cell, octahedral bin of the normal) for points (k, 3), unit normals (k, 3).
        Cells beyond 2^17 of them from the origin on an axis share the outermost one."""
        out = np.empty(len(points), np.int64)
        _cell_keys(np.ascontiguousarray(points, np.float64), np.ascontiguousarray(normals, np.float64),
                   np.asarray(self.origin, np.float64), float(self.cell), out)
        return out


@njit(cache=True, error_model="numpy")
def _cell_keys(points, normals, origin, cell, out):
    """`CacheGrid.keys` per point: the cell's axis indices (clamped to 2^17 either side of the origin) and
    the normal's texel on the NORMAL_BINS² octahedral tile (`lightprobes.octahedral.texel_of`)."""
    half = 1 << (_AXIS_BITS - 1)
    for i in range(points.shape[0]):
        key = 0
        for a in range(3):
            c = np.floor((points[i, a] - origin[a]) / cell)
            c = min(max(c, -half), half - 1)
            key = (key << _AXIS_BITS) | (np.int64(c) + half)
        x, y, z = normals[i, 0], normals[i, 1], normals[i, 2]
        s = abs(x) + abs(y) + abs(z)
        pu, pv = x / s, z / s
        if y < 0.0:
            pu, pv = (1.0 - abs(pv)) * (1.0 if pu >= 0.0 else -1.0), (1.0 - abs(pu)) * (1.0 if pv >= 0.0 else -1.0)
        u = min(max(np.floor((pu + 1.0) * (0.5 * NORMAL_BINS)), 0.0), NORMAL_BINS - 1.0)
        v = min(max(np.floor((pv + 1.0) * (0.5 * NORMAL_BINS)), 0.0), NORMAL_BINS - 1.0)
        out[i] = key * NORMAL_BINS**2 + np.int64(v) * NORMAL_BINS + np.int64(u)


_HASH_MUL = np.uint64(0x9E3779B97F4A7C15)


@njit(cache=True, inline="always")
def _slot(key, mask):
    return np.int64((np.uint64(key) * _HASH_MUL) >> np.uint64(20)) & mask


@njit(cache=True)
def _fill(table, keys, cells):
    mask = table.shape[0] - 1
    for i in range(keys.shape[0]):
        j = _slot(keys[i], mask)
        while table[j, 1] >= 0:
            j = (j + 1) & mask
        table[j, 0] = keys[i]
        table[j, 1] = cells[i]


@njit(cache=True)
def _lookup(table, keys):
    """keys (k,) int64 → in place, the cell of each key, −1 where the table has none."""
    mask = table.shape[0] - 1
    for i in range(keys.shape[0]):
        j = _slot(keys[i], mask)
        found = -1
        while table[j, 1] >= 0:
            if table[j, 0] == keys[i]:
                found = table[j, 1]
                break
            j = (j + 1) & mask
        keys[i] = found


def cache_grid(valid_positions: np.ndarray, fraction: float) -> CacheGrid:
    """The grid of a bake: cells of `fraction` × the median nearest-neighbour spacing of the valid
    probes (scene units; 1 for a single probe), from their bounds' lower corner."""
    from worker.classify import local_spacing

    p = np.asarray(valid_positions, np.float64).reshape(-1, 3)
    if len(p) == 0:
        raise ValueError("valid_positions: the cache needs at least one valid probe")
    spacing = float(np.median(local_spacing(p, fallback=1.0))) if len(p) > 1 else 1.0
    return CacheGrid(tuple(float(v) for v in p.min(axis=0)), float(fraction) * spacing)


@dataclass
class SurfaceCache:
    """The reduced cache: sorted keys (K,) int64, mean L (K, 3), covariance of the mean (K, 3, 3),
    points per cell (K,), and the points and rays it was built from. A cache whose paths ended on a
    seed cache keeps the seed's summary and `seed_draws` (K, SEED_DRAWS, 3) float32: how its means move
    under random draws of the seed's noise (δ ~ N(0, Cov) per seed cell, carried through the links
    ∂mean/∂seed), from which the seed's share of each probe's error is estimated."""

    grid: CacheGrid
    keys: np.ndarray
    mean: np.ndarray
    cov: np.ndarray
    count: np.ndarray
    points: int
    rays_traced: int
    seed: dict | None = None
    seed_draws: np.ndarray | None = None

    def find(self, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """Cell index (k,) of each point, −1 where its cell is missing or thinner than MIN_CELL_POINTS."""
        if len(self.keys) == 0:
            return np.full(len(points), -1, np.int64)
        out = self.grid.keys(points, normals)
        _lookup(self._usable_table(), out)
        return out

    def _usable_table(self) -> np.ndarray:
        """Open-addressing table (2^b, 2) int64 of (key, cell) for the usable cells, made once per process
        (not pickled): a lookup costs a probe or two where a binary search over the cells missed the
        caches at every step."""
        table = self.__dict__.get("_table")
        if table is None:
            usable = np.flatnonzero(self.count >= MIN_CELL_POINTS)
            size = 1 << max(4, int(2 * len(usable)).bit_length())
            table = np.full((size, 2), -1, np.int64)
            _fill(table, self.keys[usable], usable)
            self.__dict__["_table"] = table
        return table

    def __getstate__(self):
        # what `_usable_table` and `_per_process` derive is made again where the cache lands
        return {k: v for k, v in self.__dict__.items() if not k.startswith("_")}

    @property
    def total_rays(self) -> int:
        """Rays the cache cost, its seed's included."""
        return int(self.rays_traced) + (self.seed or {}).get("rays_traced", 0)

    def summary(self) -> dict:
        """For the bake report: cell size, points, cells used (≥ MIN_CELL_POINTS) and all cells; the
        seed's the same way, where there is one."""
        out = {"cell": self.grid.cell, "points": int(self.points), "rays_traced": int(self.rays_traced),
               "cells": int(len(self.keys)), "cells_used": int((self.count >= MIN_CELL_POINTS).sum())}
        if self.seed is not None:
            out["seed"] = self.seed
        return out


def reduce_cache(grid: CacheGrid, parts: list[dict[str, np.ndarray]], seed: SurfaceCache | None = None,
                 draws_seed: int = 0) -> SurfaceCache:
    """One cache from the batches' points (`cache_points` as dicts with keys, radiance, rays_traced, and
    with a `seed` the links of the paths that ended on it), in probe order: concatenated first, then
    binned, so the sums never depend on the split."""
    joined = join_points(parts)
    keys, values, rays = joined["keys"], np.ascontiguousarray(joined["radiance"]), int(joined["rays_traced"])
    uniq, inv = _group(keys)
    k = len(uniq)
    count, mean, cov = np.zeros(k, np.int64), np.zeros((k, 3)), np.zeros((k, 3, 3))
    _cell_moments(inv, values, count, mean, cov)
    cache = SurfaceCache(grid, uniq, mean, cov, count, int(len(keys)), rays)
    if seed is not None:
        cache.seed = seed.summary()
        cache.seed_draws = _seed_draws(seed, joined, inv, count, draws_seed)
    return cache


def _group(keys: np.ndarray):
    """(sorted distinct keys, index of each key among them): np.unique's answer, by a hash table over the
    keys and a sort of the distinct ones alone (there are far fewer cells than points)."""
    keys = np.ascontiguousarray(keys, np.int64)
    first, distinct = np.empty(len(keys), np.int64), np.empty(len(keys), np.int64)
    bits = max(4, int(len(keys) // 4).bit_length())  # most cells hold several points: start small, grow
    while True:
        table = np.full((1 << bits, 2), -1, np.int64)
        n = _first_seen(table, keys, first, distinct)
        if n >= 0:
            break
        bits += 2
    distinct = distinct[:n]
    order = np.argsort(distinct, kind="stable")
    rank = np.empty(len(order), np.int64)
    rank[order] = np.arange(len(order))
    return distinct[order], rank[first]


@njit(cache=True)
def _first_seen(table, keys, out, distinct):
    """out[i] = the order in which keys[i] was first seen, distinct[:n] the keys in that order; → n, or −1
    where the table is too small to stay at most half full."""
    mask = table.shape[0] - 1
    n = 0
    for i in range(keys.shape[0]):
        key = keys[i]
        j = _slot(key, mask)
        while table[j, 1] >= 0 and table[j, 0] != key:
            j = (j + 1) & mask
        if table[j, 1] < 0:
            if 2 * n >= table.shape[0]:
                return -1
            table[j, 0] = key
            table[j, 1] = n
            distinct[n] = key
            n += 1
        out[i] = table[j, 1]
    return n


@njit(cache=True, error_model="numpy")
def _cell_moments(inv, values, count, mean, cov):
    """Per cell: points, mean, and the sample covariance / n (the covariance of the mean), summed in point
    order as np.bincount sums."""
    k = count.shape[0]
    for i in range(inv.shape[0]):
        count[inv[i]] += 1
        for c in range(3):
            mean[inv[i], c] += values[i, c]
    for j in range(k):
        for c in range(3):
            mean[j, c] /= max(count[j], 1)
    for i in range(inv.shape[0]):
        j = inv[i]
        d0, d1, d2 = values[i, 0] - mean[j, 0], values[i, 1] - mean[j, 1], values[i, 2] - mean[j, 2]
        cov[j, 0, 0] += d0 * d0
        cov[j, 0, 1] += d0 * d1
        cov[j, 0, 2] += d0 * d2
        cov[j, 1, 1] += d1 * d1
        cov[j, 1, 2] += d1 * d2
        cov[j, 2, 2] += d2 * d2
    for j in range(k):
        scale = 1.0 / max(count[j] * (count[j] - 1), 1)
        for a in range(3):
            for b in range(a, 3):
                cov[j, a, b] *= scale
                cov[j, b, a] = cov[j, a, b]


#: Draws of the seed's noise carried into the cache for its error estimate (the estimate's own relative
#: noise is about √(2 / SEED_DRAWS) of the seed's share).
SEED_DRAWS = 16


def _seed_draws(seed: SurfaceCache, joined: dict, inv: np.ndarray, count: np.ndarray, draws_seed: int) -> np.ndarray:
    """(k, SEED_DRAWS, 3) float32: Σ_links ∂mean/∂seed · δ[seed cell] for δ ~ N(0, Cov(seed mean)) per seed
    cell, drawn from a generator keyed by the bake seed (deterministic: links are summed in their order).
    A point's path that ended on seed cell s with weight w moves its cell's mean by w / count[cell] · δ[s]."""
    rng = np.random.default_rng([int(draws_seed), 0x5EED])
    w, v = np.linalg.eigh(seed.cov)
    root = v * np.sqrt(np.maximum(w, 0.0))[:, None, :]  # (S, 3, 3): root rootᵀ = Cov, also where Cov is singular
    delta = np.matmul(rng.standard_normal((len(seed.keys), SEED_DRAWS, 3)), root.transpose(0, 2, 1))
    out = np.zeros((len(count), SEED_DRAWS, 3))
    _carry_draws(np.ascontiguousarray(joined["link_point"]), np.ascontiguousarray(joined["link_seed"]),
                 np.ascontiguousarray(joined["link_weight"]), inv, count, delta, out)
    return out.astype(np.float32)


@njit(cache=True, error_model="numpy")
def _carry_draws(link_point, seed_cell, link_weight, inv, count, delta, out):
    """out[cell] += link_weight / count[cell] · delta[seed cell] per link, in link order (points in probe
    order); the weights are read as stored (float32) and widened exactly."""
    for i in range(link_point.shape[0]):
        a, b = inv[link_point[i]], seed_cell[i]
        w0 = np.float64(link_weight[i, 0]) / count[a]
        w1 = np.float64(link_weight[i, 1]) / count[a]
        w2 = np.float64(link_weight[i, 2]) / count[a]
        for d in range(delta.shape[1]):
            out[a, d, 0] += w0 * delta[b, d, 0]
            out[a, d, 1] += w1 * delta[b, d, 1]
            out[a, d, 2] += w2 * delta[b, d, 2]


def join_points(parts: list[dict]) -> dict[str, np.ndarray]:
    """Batches (or pieces of one) as one batch: points and rays in order, and where they ended on a
    seed their links, link_point offset by the points before. Values keep the dtype they came in
    (float32 from `cache_points`): the reduction widens them as it sums, exactly."""
    def joined(name, dtype, width=0):
        arrays = [np.asarray(p[name]).reshape((-1, width) if width else -1) for p in parts]
        return np.concatenate(arrays) if arrays else np.zeros((0, width) if width else 0, dtype)

    out = {
        "keys": joined("keys", np.int64).astype(np.int64, copy=False),
        "radiance": joined("radiance", np.float32, 3),
        "rays_traced": np.int64(sum(int(p["rays_traced"]) for p in parts)),
    }
    if parts and "link_point" in parts[0]:
        offsets = np.cumsum([0] + [len(p["keys"]) for p in parts])[:-1]
        points = int(sum(len(p["keys"]) for p in parts))
        index = np.int32 if points < 2**31 else np.int64  # a batch's links stay int32
        out["link_point"] = np.concatenate([np.asarray(p["link_point"], np.int64) + o
                                            for p, o in zip(parts, offsets, strict=True)]).astype(index)
        out["link_seed"] = joined("link_seed", np.int32)
        out["link_weight"] = joined("link_weight", np.float32, 3)
    return out


def _tables(ctx) -> dict:
    """`shade` tables without delta lights (the cache's first vertex) and with delta lights alone (the
    final gather's shadow rays), made once per context."""
    tables = ctx.kernel_tables
    if "shade_no_delta" not in tables:
        shade = tables["shade"]
        # 0-9 emitters, 10-15 point and spot lights, 16-18 directional lights (pathkernels.shade_vertices)
        tables["shade_no_delta"] = shade[:10] + tuple(np.ascontiguousarray(a[:0]) for a in shade[10:])
        tables["shade_delta"] = tuple(np.ascontiguousarray(a[:0]) for a in shade[:10]) + shade[10:]
    return tables


def cache_points(ctx, positions: np.ndarray, probe_indices: np.ndarray, quality, grid: CacheGrid,
                 seed: SurfaceCache | None = None, seed_pass: bool = False) -> dict:
    """One batch's contribution: {keys (k,) int64, radiance (k, 3) f32 = E/π estimates, rays_traced}, for
    probes (B, 3) with their layout indices (B,). Points come in probe order, then ray order.
    `seed_pass`: the seed's points (`cache_seed_points_per_probe` of them, full paths). With a `seed`,
    paths end on it at their second vertex (`final_gather`), and the batch adds the links
    {link_point (l,) int32 (index into its points), link_seed (l,) int32 (seed cell), link_weight (l, 3) f32}."""
    from worker.integrator import MAX_WAVEFRONT_RAYS, _continue_paths, _gather

    tracer = ctx.tracer
    positions = np.ascontiguousarray(positions, np.float64).reshape(-1, 3)
    probe_indices = np.asarray(probe_indices)
    start = tracer.rays_traced
    n = int(quality.cache_seed_points_per_probe if seed_pass else quality.cache_points_per_probe)
    base = SEED_COUNTER_BASE if seed_pass else CACHE_COUNTER_BASE
    if seed_pass:
        quality = replace(quality, min_bounces_rr=min(quality.min_bounces_rr, SEED_MIN_BOUNCES_RR))
    keys_out, values_out, links = [], [], []
    done = 0
    per_chunk = max(1, MAX_WAVEFRONT_RAYS // n)
    tables = _tables(ctx)
    fib = spherical_fibonacci(n)
    for i in range(0, len(positions), per_chunk):
        pos, idx = positions[i : i + per_chunk], probe_indices[i : i + per_chunk]
        b = len(pos)
        pkeys = probe_keys(quality.seed, idx)
        rot = random_rotation(hash_uniforms(pkeys, np.full(b, base, np.uint64), _S_CACHE_ROTATION, 3))
        dirs = np.matmul(fib, rot.transpose(0, 2, 1)).reshape(-1, 3)
        ray_key = np.repeat(pkeys, n)
        ray_counter = (base + np.tile(np.arange(n, dtype=np.uint64), b)).astype(np.uint64)
        total = b * n
        d32 = np.ascontiguousarray(dirs, dtype=np.float32)
        o32 = np.ascontiguousarray(np.repeat(pos, n, axis=0) - tracer.shift, dtype=np.float32)
        pmf, row = np.zeros((1, 1)), np.zeros(total, np.int64)
        scratch = np.zeros((total, 3))  # what the probe would see straight away: not part of the cache
        state = _gather(ctx, tables, np.arange(total, dtype=np.int64), d32, np.ones((total, 3)), np.zeros(total),
                        tracer.intersect_prepared(o32, d32), True, pmf, row, _UNIT, 0, 0, scratch)
        ray, point, shade_n = state[0], state[1], state[2]
        radiance = np.zeros((total, 3))
        ended = [] if seed is not None else None
        _continue_paths(ctx, tables, state, radiance, ray_key, ray_counter, pmf, row, _UNIT, 0, 0, quality,
                        first_albedo=np.ones((len(ray), 3)), first_shade=tables["shade_no_delta"],
                        end_cache=seed, ended=ended)
        keys_out.append(grid.keys(point, shade_n))
        values_out.append(radiance[ray])
        if ended:
            point_of_ray = np.full(total, -1, np.int64)
            point_of_ray[ray] = done + np.arange(len(ray))
            links += [(point_of_ray[r], c, w) for r, c, w in ended]
        done += len(ray)
    # stored as float32 and int32 (the reduction sums in float64): a batch travels back to the service
    # and through its store, and half the bytes is most of the reduction's time
    out = {
        "keys": np.concatenate(keys_out) if keys_out else np.zeros(0, np.int64),
        "radiance": (np.concatenate(values_out) if values_out else np.zeros((0, 3))).astype(np.float32),
        "rays_traced": np.int64(tracer.rays_traced - start),
    }
    if seed is not None:
        out["link_point"] = (np.concatenate([r for r, _, _ in links]) if links else np.zeros(0)).astype(np.int32)
        out["link_seed"] = (np.concatenate([c for _, c, _ in links]) if links else np.zeros(0)).astype(np.int32)
        out["link_weight"] = (np.concatenate([w for _, _, w in links]) if links else np.zeros((0, 3))).astype(np.float32)
    return out


def build_cache(ctx, positions: np.ndarray, valid: np.ndarray, quality, batch_probes: int = 64,
                progress=None) -> SurfaceCache:
    """The whole cache in this process (what the graph's cache_seed and cache stages and their
    reductions do, in one call); `progress(stage, done, total)` is told of each pass."""
    positions = np.asarray(positions, np.float64)
    idx = np.flatnonzero(valid)
    grid = cache_grid(positions[idx], quality.cache_cell)
    progress = progress or (lambda stage, done, total: None)

    def one_pass(stage, seed):
        progress(stage, 0, len(idx))
        parts = [cache_points(ctx, positions[idx[a : a + batch_probes]], idx[a : a + batch_probes], quality, grid,
                              seed, stage == "cache_seed") for a in range(0, len(idx), batch_probes)]
        cache = reduce_cache(grid, parts, seed, quality.seed)
        progress(stage, len(idx), len(idx))
        return cache

    seed = one_pass("cache_seed", None) if quality.cache_seed_points_per_probe > 0 else None
    return one_pass("cache", seed)


def final_gather(ctx, cache: SurfaceCache, state, radiance, ray_key, ray_counter, quality, cached: list,
                 bounce: int = 1):
    """Ends the paths whose vertex (the `bounce`th) lies in a usable cell: radiance[ray] += β ρ C[cell]
    plus the delta lights' direct light at the vertex. Appends (ray, cell, β ρ) of those to `cached` and
    returns the state of the others, which go on as traced paths."""
    ray, point, shade_n, geo_n, face, beta = state
    cell = cache.find(point, shade_n)
    k = len(ray)
    delta = ctx.punctual.count + ctx.directional.count
    textured = ctx.surface is not None
    # the used vertices' state, copied in one pass (numpy's fancy indexing of each array cost more than
    # the lookups); the weight and the cached light are added there too where ρ is the face's
    u_ray, u_cell, u_face, weight = np.empty(k, np.int64), np.empty(k, np.int64), np.empty(k, np.int64), np.empty((k, 3))
    keep = textured or delta > 0  # the vertices' own state is needed after the split
    rows = k if keep else 0
    u_point, u_shade, u_geo = np.empty((rows, 3)), np.empty((rows, 3)), np.empty((rows, 3))
    u_albedo, u_beta = np.empty((rows, 3)), np.empty((rows, 3))
    rest = np.empty(k, np.int64)
    nu, nr = _split_cached(cell, ray, point, shade_n, geo_n, face, beta, ctx.face_albedo, cache.mean, radiance,
                           not textured, keep, u_ray, u_cell, u_face, u_point, u_shade, u_geo, u_albedo, u_beta,
                           weight, rest)  # fmt: skip
    if nu:
        r, c, f, weight = u_ray[:nu], u_cell[:nu], u_face[:nu], weight[:nu]
        albedo = u_albedo[:nu] if keep else None
        if textured:
            albedo = ctx.surface.modulate(f, u_point[:nu], albedo)
            _add_cached(r, c, u_beta[:nu], albedo, cache.mean, radiance, weight)
        if delta:
            _delta_lights(ctx, radiance, r, u_point[:nu], u_shade[:nu], u_geo[:nu], f, albedo, u_beta[:nu], ray_key,
                          ray_counter, bounce)
        cached.append((r, c, weight))
    if nr == 0:
        return tuple(a[:0] for a in state)
    rest = rest[:nr]
    return tuple(a[rest] for a in state)


@njit(cache=True, error_model="numpy")
def _split_cached(cell, ray, point, shade_n, geo_n, face, beta, face_albedo, mean, radiance, add, keep,
                  u_ray, u_cell, u_face, u_point, u_shade, u_geo, u_albedo, u_beta, weight, rest):
    """Splits vertices into those in a usable cell (cell ≥ 0; their ray, cell, face, and where `keep` their
    point, normals, face albedo and β, in order) and the rest (their indices). Where `add`, ρ is the face
    albedo, and weight = β ρ and radiance[ray] += weight · C[cell] are done here. → (used, rest)"""
    nu, nr = 0, 0
    for i in range(cell.shape[0]):
        c = cell[i]
        if c < 0:
            rest[nr] = i
            nr += 1
            continue
        f = face[i]
        u_ray[nu], u_cell[nu], u_face[nu] = ray[i], c, f
        if keep:
            for ch in range(3):
                u_point[nu, ch] = point[i, ch]
                u_shade[nu, ch] = shade_n[i, ch]
                u_geo[nu, ch] = geo_n[i, ch]
                u_albedo[nu, ch] = face_albedo[f, ch]
                u_beta[nu, ch] = beta[i, ch]
        if add:
            for ch in range(3):
                w = beta[i, ch] * face_albedo[f, ch]
                weight[nu, ch] = w
                radiance[ray[i], ch] += w * mean[c, ch]
        nu += 1
    return nu, nr


@njit(cache=True, error_model="numpy")
def _add_cached(ray, cell, beta, albedo, mean, radiance, weight):
    """weight = β ρ of each cached vertex (ρ its row of albedo) and radiance[ray] += weight · C[cell]."""
    for k in range(ray.shape[0]):
        for ch in range(3):
            w = beta[k, ch] * albedo[k, ch]
            weight[k, ch] = w
            radiance[ray[k], ch] += w * mean[cell[k], ch]


def _delta_lights(ctx, radiance, ray, point, shade_n, geo_n, face, albedo, beta, ray_key, ray_counter, bounce):
    """The path tracer's shadow rays to point, spot and directional lights at a vertex of the `bounce`th
    bounce (same hash stream), without its emitter sample and continuation."""
    from worker.integrator import _S_BOUNCE, MAX_SHADOW_RAYS

    tracer = ctx.tracer
    n_shadow = ctx.punctual.count + ctx.directional.count
    if n_shadow == 0:
        return
    shade = _tables(ctx)["shade_delta"]
    step = max(1, MAX_SHADOW_RAYS // n_shadow)
    for i0 in range(0, len(ray), step):
        sl = slice(i0, min(len(ray), i0 + step))
        kk = sl.stop - sl.start
        s_o, s_d = np.empty((kk * n_shadow, 3), np.float32), np.empty((kk * n_shadow, 3), np.float32)
        s_t, s_c, s_ray = np.empty(kk * n_shadow, np.float32), np.empty((kk * n_shadow, 3)), np.empty(kk * n_shadow, np.int64)
        c_o, c_d = np.empty((kk, 3), np.float32), np.empty((kk, 3), np.float32)
        c_beta, c_pdf, c_ray = np.empty((kk, 3)), np.empty(kk), np.empty(kk, np.int64)
        ns, _ = shade_vertices(
            ray[sl], point[sl], shade_n[sl], geo_n[sl], face[sl], albedo[sl], beta[sl], ray_key, ray_counter,
            _S_BOUNCE + bounce, False, *shade, tracer.shift, tracer.epsilon, tracer.shadow_shorten,
            s_o, s_d, s_t, s_c, s_ray, c_o, c_d, c_beta, c_pdf, c_ray,
        )  # fmt: skip
        if ns:
            add_unoccluded(radiance, s_ray[:ns], s_c[:ns], tracer.occluded_prepared(s_o[:ns], s_d[:ns], s_t[:ns]))


def cache_sensitivity(dirs: np.ndarray, ray_probe: np.ndarray, cached: list, n_pdf: np.ndarray):
    """The cached hits of one trace, for `group_sensitivities`: (probe (k,), cell (k,), direction (k, 3),
    β ρ / (n p_dir) (k, 3)), in hit order. `ray_probe` maps each camera ray to its probe; `n_pdf` is
    n p_dir, (1,) for every ray or (N,) one a ray (guided rays), as the path kernels take it."""
    if not cached:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3))
    ray = np.concatenate([c[0] for c in cached])
    cell = np.concatenate([c[1] for c in cached]).astype(np.int64)
    weight = np.concatenate([c[2] for c in cached])
    inv = 1.0 / np.atleast_1d(np.asarray(n_pdf, np.float64))
    weight *= (inv[ray] if len(inv) > 1 else inv)[:, None]
    return np.asarray(ray_probe[ray], np.int64), cell, np.asarray(dirs, np.float64)[ray], weight


def group_sensitivities(parts: list, b: int, cells: int):
    """∂sh/∂C summed per (probe, cell) over the hits of every trace (`cache_sensitivity`'s, in trace
    order): (probe (m,), cell (m,), g (m, 9, 3)) with g = Σ Y(ω) β ρ / (n p_dir), pairs grouped by probe,
    each probe's in the order its rays first met them; b probes, `cells` the cache's cell count. Rounds
    of the same probes traced in separate calls (pilot and guided, adaptive) add into the same pair."""
    if sum(len(p[0]) for p in parts) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 9, 3))
    probe, cell, dirs, weight = (np.concatenate([p[j] for p in parts]) for j in range(4))
    return _group_hits(probe, cell, np.ascontiguousarray(dirs), np.ascontiguousarray(weight), b, cells)


@njit(cache=True, inline="always")
def _by_probe(probe, b):
    """A stable counting sort of items by probe: (order, start of each probe's run (b + 1,))."""
    start = np.zeros(b + 1, np.int64)
    for k in range(probe.shape[0]):
        start[probe[k] + 1] += 1
    for p in range(b):
        start[p + 1] += start[p]
    order = np.empty(probe.shape[0], np.int64)
    pos = start[:-1].copy()
    for k in range(probe.shape[0]):
        order[pos[probe[k]]] = k
        pos[probe[k]] += 1
    return order, start


@njit(cache=True, inline="always")
def _first_pairs(probe, cell, order, start, b, cells, out_probe, out_cell, pair):
    """Number the distinct (probe, cell) pairs probe by probe, each probe's in the order its items come:
    pair[i] of item i; a dense cell → pair map, reset after each probe (no hash, no sort). → count"""
    slot = np.full(cells, -1, np.int64)
    m = 0
    for p in range(b):
        first = m
        for t in range(start[p], start[p + 1]):
            i = order[t]
            c = cell[i]
            if slot[c] < 0:
                slot[c] = m
                out_probe[m] = p
                out_cell[m] = c
                m += 1
            pair[i] = slot[c]
        for s in range(first, m):
            slot[out_cell[s]] = -1
    return m


@njit(cache=True, error_model="numpy")
def _group_hits(probe, cell, dirs, weight, b, cells):
    """Per (probe, cell) pair Σ Y(dir) · weight over the hits, the basis inline
    (pathkernels.project_groups), summed in hit order."""
    n = probe.shape[0]
    order, start = _by_probe(probe, b)
    out_probe, out_cell, pair = np.empty(n, np.int64), np.empty(n, np.int64), np.empty(n, np.int64)
    m = _first_pairs(probe, cell, order, start, b, cells, out_probe, out_cell, pair)
    g = np.zeros((m, 9, 3))
    for i in range(n):
        x, y, z = dirs[i, 0], dirs[i, 1], dirs[i, 2]
        basis = (Y00, -Y1 * y, Y1 * z, -Y1 * x, Y2_ABS * x * y, -Y2_ABS * y * z, Y20 * (3.0 * z * z - 1.0),
                 -Y2_ABS * x * z, Y22 * (x * x - y * y))
        w0, w1, w2 = weight[i, 0], weight[i, 1], weight[i, 2]
        s = pair[i]
        for j in range(9):
            g[s, j, 0] += basis[j] * w0
            g[s, j, 1] += basis[j] * w1
            g[s, j, 2] += basis[j] * w2
    return out_probe[:m], out_cell[:m], g


def cache_error_sq(cache: SurfaceCache, parts: list, done: np.ndarray, error_matrix: np.ndarray) -> np.ndarray:
    """Each probe's squared cache error, as the integrator's round error measures it: the mean over the
    error normals of Var E_lum(n) = Σ_cells dᵀ Cov(C) d, d_c = LUM_c Σ_i M[i, n] ∂sh_ic/∂C_c, with the
    sensitivities of every round (`cache_sensitivity`) summed and divided by the rounds done. → (B,)"""
    b = len(done)
    probe, cell, g = group_sensitivities(parts, b, len(cache.mean))
    if len(probe) == 0:
        return np.zeros(b)
    s = error_matrix @ error_matrix.T / error_matrix.shape[1]  # (9, 9): mean over the normals
    out = _propagated(cache, probe, cell, g, s, b)
    if cache.seed_draws is not None:
        out += _seed_error_sq(cache, probe, cell, g, s, b)
    return out / np.asarray(done, np.float64) ** 2  # both are quadratic in g: g / done per round, squared


def _per_process(cache, name: str, make):
    """An array derived from the cache once per process, not pickled (as `_usable_table`)."""
    value = cache.__dict__.get(name)
    if value is None:
        value = cache.__dict__[name] = make()
    return value


def _propagated(cache, probe, cell, g, s, b):
    """Σ over (probe, cell) pairs of the luminance variance gᵀ S g under Cov(C[cell]), per probe. → (b,)"""
    out = np.zeros(b)
    lum = np.asarray(LUMINANCE, np.float64)
    cov_lum = _per_process(cache, "_cov_lum", lambda: cache.cov * (lum[:, None] * lum[None, :]))
    _propagated_loop(probe, cell, np.ascontiguousarray(g), np.ascontiguousarray(s), cov_lum, out)
    return out


@njit(cache=True, error_model="numpy")
def _propagated_loop(probe, cell, g, s, cov_lum, out):
    """Per pair k: Σ_ab (LUM_a LUM_b Cov_ab) Σ_ij g_ia S_ij g_jb, added to its probe (pairs in order)."""
    sg = np.empty((9, 3))
    for k in range(probe.shape[0]):
        for i in range(9):
            for c in range(3):
                acc = 0.0
                for j in range(9):
                    acc += s[i, j] * g[k, j, c]
                sg[i, c] = acc
        var = 0.0
        for a in range(3):
            for c in range(3):
                m = 0.0
                for i in range(9):
                    m += g[k, i, a] * sg[i, c]
                var += m * cov_lum[cell[k], a, c]
        out[probe[k]] += var


def _seed_error_sq(cache, probe, cell, g, s, b):
    """The seed's share, from its draws: each draw's change of the luminance sh, Σ_pairs ∂sh/∂C[cell] δC[cell],
    as the variance over the error normals, averaged over the draws. → (b,)"""
    lum = np.asarray(LUMINANCE, np.float64)
    draws = _per_process(cache, "_draws_lum", lambda: cache.seed_draws.astype(np.float64) * lum)
    per_probe = np.zeros((b, 9, draws.shape[1]))
    _seed_shift(probe, cell, np.ascontiguousarray(g), draws, per_probe)
    return (per_probe * (s @ per_probe)).sum(axis=(1, 2)) / draws.shape[1]  # two plain products, not one einsum


@njit(cache=True, error_model="numpy")
def _seed_shift(probe, cell, g, draws_lum, out):
    """out[probe, i, d] += Σ_c g[k, i, c] LUM_c draws[cell, d, c] over the pairs k, in order."""
    for k in range(probe.shape[0]):
        p, q = probe[k], cell[k]
        for i in range(9):
            g0, g1, g2 = g[k, i, 0], g[k, i, 1], g[k, i, 2]
            for d in range(draws_lum.shape[1]):
                out[p, i, d] += g0 * draws_lum[q, d, 0] + g1 * draws_lum[q, d, 1] + g2 * draws_lum[q, d, 2]
