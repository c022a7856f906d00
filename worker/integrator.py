"""The wavefront path tracer that turns probe positions into radiance SH (DESIGN §2) and an error estimate.

Estimator, per probe and per independent round of n camera rays:

    c_i = Σ_rays Y_i(ω) L(ω) / (n p_dir)  +  Σ_light-samples Y_i(ω) Le V / (n p_dir + m p_light(ω))
          + Σ_lights E V Y_i(s)                                     (punctual lights and suns: exact deltas)

Camera rays are a spherical Fibonacci set (p_dir = 1/4π) under a random rotation per (probe, round), or,
with `quality.guiding`, after the first quarter of the rounds a lattice drawn from the density those
rounds found (`worker.guide`; p_dir per ray);
m light samples per round pick an emissive triangle by the power the probe receives from it and a point
on it by area. Both techniques see direct emission, combined by the balance heuristic (Veach 1997 §9.2),
so direct emission in a camera ray's L carries the weight n p_dir / (n p_dir + m p_light). L(ω) is a
path traced with cosine-weighted continuation, next-event estimation at every vertex (punctual lights,
suns — a disc sampled as a cone —, and one emissive triangle chosen by power, balance-weighted against
the continuation that may hit it), Russian roulette after `min_bounces_rr` and a hard `max_bounces`.

Surfaces are Lambertian. A single-sided material's back face is black: a ray that reaches it ends there.

Light samples at the probe and a sun's disc lie on randomised lattices per (probe, round): each sample
alone is uniform (unbiased), together they are stratified. The rounds are independent, and their spread
is the error estimate (`_round_error`).

Light modes (DESIGN §4): a light, emitter or sky baked "indirect" is left out of every term that brings
it straight to the probe — its probe deltas, the probe's light and sky samples (an emitter gets zero in
the probe's pmf), and its emission or sky found by a camera ray —, so both halves of its direct MIS go
together, while every later path vertex still sees it. `Scene.exposure` scales the result by
2**exposure at the end (a power of two is exact in floating point); the error estimate is relative.

All paths of a batch advance one bounce per embree call; the per-ray work between the calls runs in
compiled loops (`worker.pathkernels`) over the compacted live paths, the loop over bounces is bounded
by `max_bounces`. Randomness is a counter-based hash of (bake seed, probe index, ray, use), so a batch
split never changes a bit. Accumulation is float64.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from lightprobes.sh import A_HAT, sh_basis
from worker import guide as guiding
from worker.lighting import (
    LUMINANCE,
    DirectionalLights,
    EmitterTable,
    PunctualLights,
    probe_emitter_pmf,
    punctual_lights,
)
from worker.pathkernels import add_unoccluded, gather_hits, probe_light_rays, project_groups, shade_vertices
from worker.quality import UNKNOWN_ERROR, Quality
from worker.sampling import (
    discrete_cdf,
    hash_uniforms,
    lattice_uniforms,
    probe_keys,
    random_rotation,
    sample_uniform_cone,
    spherical_fibonacci,
    to_world,
)
from worker.scene import Scene
from worker.sky import SkyDistribution, sample_sky, sky_distribution, sky_pdf, sky_radiance
from worker.surface import SurfaceAlbedo
from worker.tracer import Tracer

#: Adaptive sampling looks at its error estimate only after this many rounds: fewer make the
#: variance across rounds too noisy to stop on.
MIN_ROUNDS = 8
#: Number of normals the irradiance error is measured over (a fixed spherical Fibonacci set).
ERROR_NORMALS = 64
#: Probe light samples per camera ray, when the scene has emissive triangles.
LIGHT_SAMPLE_RATIO = 1.0
#: Camera rays in one wavefront; a path's state is a few hundred bytes, so this bounds memory near 200 MB.
MAX_WAVEFRONT_RAYS = 1 << 19
#: Shadow rays prepared at once at path vertices (a slice of the vertices when lights are many).
MAX_SHADOW_RAYS = 1 << 21
#: Above this many emissive triangles probes choose them by power alone, not by a per-probe table.
MAX_PROBE_EMITTERS = 4096
#: Cone samples per round for a sun with a disc (a delta sun needs one).
SUN_DISC_SAMPLES = 16

# Hash streams: each use of random numbers gets its own, so no two uses share uniforms.
_S_ROTATION = 1
_S_PROBE_LIGHT = 2
_S_PROBE_SUN_BASE = 1 << 20  # + directional light index
_S_PROBE_SKY = 3
_S_SKY_NEE = 1 << 19  # + bounce
_S_BOUNCE = 16  # + bounce: continuation, roulette, emitter choice, sun cone
_S_GUIDE = 4


class _Guide:
    """The guided camera rays of one `trace_probes` call (`worker.guide`): the pilot rounds' binned
    luminance per probe (by index into the call's probes), then the densities drawn from."""

    def __init__(self, pilot: int, count: int):
        self.pilot = pilot
        self.acc = np.zeros((count, guiding.GUIDE_BINS))
        self.row_cdf = self.col_cdf = None

    @classmethod
    def start(cls, quality: Quality, count: int):
        """A guide for `count` probes, or None where `quality.guiding` is off or the rounds are too few.
        Where the probe also samples emitters or the sky, the balance heuristic of the guided rounds
        takes each guided ray's n p(ω) on both sides (`_trace_rounds`)."""
        pilot = guiding.pilot_rounds(quality.traced_rounds) if quality.guiding else 0
        return cls(pilot, count) if pilot else None

    def add(self, probe, dirs, luminance):
        guiding.accumulate(self.acc, probe, dirs, luminance)

    def ready(self):
        if self.row_cdf is None:
            self.row_cdf, self.col_cdf = guiding.build(self.acc)


@dataclass
class BakeContext:
    """Everything the integrator needs about one scene, built once per process and reused across batches.

    tracer            : the embree scene
    face_albedo       : float64 (F, 3) diffuse reflectance per face
    face_emission     : float64 (F, 3) emitted radiance per face
    face_double_sided : bool (F,)
    face_emissive     : bool (F,) any emission channel > 0
    emitters          : emissive triangles (`EmitterTable`)
    punctual          : point and spot lights; directional : directional lights and suns
    sky               : radiance of escaping directions, (n, 3) unit → (n, 3) float64
    sky_is_black      : skip sky lookups entirely
    sky_dist          : importance-sampling table of an equirect sky (None for the others, whose smooth
                        radiance the cosine and Fibonacci directions already sample well)
    surface           : per-hit albedo of textured faces, or None (then `face_albedo` is exact)
    sky_direct        : the probe records the sky seen straight from it (the sky's bake is "all")
    exposure_scale    : 2**Scene.exposure, applied to the probes' SH
    """

    tracer: Tracer
    face_albedo: np.ndarray
    face_emission: np.ndarray
    face_double_sided: np.ndarray
    face_emissive: np.ndarray
    emitters: EmitterTable
    punctual: PunctualLights
    directional: DirectionalLights
    sky: Callable[[np.ndarray], np.ndarray]
    sky_is_black: bool
    surface: SurfaceAlbedo | None = None
    sky_dist: SkyDistribution | None = None
    sky_direct: bool = True
    exposure_scale: float = 1.0
    kernel_tables: dict | None = None

    def __post_init__(self):
        em, pl, dl, tr = self.emitters, self.punctual, self.directional, self.tracer
        c = np.ascontiguousarray
        v = em.vertices
        face_direct = np.ones(len(self.face_emissive), bool)
        face_direct[em.faces] = em.direct
        self.kernel_tables = {
            # argument order of pathkernels.shade_vertices after its per-call arguments
            "shade": (
                c(em.faces), c(em.radiance), c(em.area), c(em.normal), c(em.double_sided),
                c(v[:, 0]), c(v[:, 1] - v[:, 0]), c(v[:, 2] - v[:, 0]), c(em.power_cdf), c(em.power_pmf),
                c(pl.position), c(pl.intensity), c(pl.axis), c(pl.cos_inner), c(pl.cos_outer), c(pl.range),
                c(dl.to_light), c(dl.irradiance), c(dl.cos_half),
            ),
            "gather": (
                c(tr.face_normals), c(self.face_double_sided), c(self.face_emissive), c(self.face_emission),
                c(em.of_face), c(em.area), c(em.power_pmf),
            ),
            # camera rays: emitters baked "indirect" are not emissive for them
            "gather_first": (
                c(tr.face_normals), c(self.face_double_sided), c(self.face_emissive & face_direct),
                c(self.face_emission), c(em.of_face), c(em.area), c(em.power_pmf),
            ),
            "points": (tr._v0, tr._e1, tr._e2),
        }  # fmt: skip

    @classmethod
    def from_scene(cls, scene: Scene) -> BakeContext:
        vertices = np.asarray(scene.vertices, dtype=np.float64)
        faces = np.asarray(scene.faces, dtype=np.int64).reshape(-1, 3)
        fm = np.asarray(scene.face_material, dtype=np.int64).reshape(-1)
        tracer = Tracer(vertices, faces)
        if scene.materials:
            albedo = np.array([np.asarray(m.albedo, np.float64) for m in scene.materials]).reshape(-1, 3)
            emission = np.array([np.asarray(m.emission, np.float64) for m in scene.materials]).reshape(-1, 3)
            double = np.array([bool(m.double_sided) for m in scene.materials])
            direct = np.array([m.bake == "all" for m in scene.materials])
        else:
            albedo, emission, double = np.zeros((1, 3)), np.zeros((1, 3)), np.ones(1, bool)
            direct = np.ones(1, bool)
        fm = fm if len(fm) == len(faces) else np.zeros(len(faces), np.int64)
        face_albedo = np.clip(np.nan_to_num(albedo[fm]), 0.0, 1.0)
        face_emission = np.maximum(np.nan_to_num(emission[fm], posinf=0.0), 0.0)
        face_double = double[fm]
        # Degenerate faces (zero area) can neither scatter nor emit: their normal is undefined.
        degenerate = tracer.face_areas <= 0
        face_albedo[degenerate] = 0.0
        face_emission[degenerate] = 0.0
        emitters = EmitterTable.build(
            vertices, faces, tracer.face_normals, tracer.face_areas, face_emission, face_double, direct[fm]
        )
        punctual, directional = punctual_lights(scene)
        sky = scene.sky
        return cls(
            tracer=tracer,
            face_albedo=face_albedo,
            face_emission=face_emission,
            face_double_sided=face_double,
            face_emissive=face_emission.max(axis=1) > 0,
            emitters=emitters,
            punctual=punctual,
            directional=directional,
            sky=lambda dirs: sky_radiance(sky, dirs),
            sky_is_black=sky.type == "black",
            surface=SurfaceAlbedo.from_scene(scene),
            sky_dist=sky_distribution(sky),
            sky_direct=sky.bake == "all",
            exposure_scale=float(2.0 ** float(scene.exposure)),
        )


def trace_probes(
    ctx: BakeContext, positions: np.ndarray, probe_indices: np.ndarray, quality: Quality, cache=None
) -> tuple[np.ndarray, np.ndarray]:
    """Radiance SH and irradiance error estimate of a batch of probes.

    positions     : float (B, 3) world positions
    probe_indices : int (B,) the probes' indices in the layout (they seed each probe's random numbers)
    quality       : rays, bounces, rounds, target error, seed, estimator
    cache         : the bake's `worker.cache.SurfaceCache`, required by (and only read for) the `cache`
                    estimator; its own error is added to the estimate (`worker.cache.cache_error_sq`)
    Returns sh float64 (B, 9, 3) (DESIGN §2: c_i = ∫ L Y_i dω, meep order) and error float64 (B,), the
    estimated relative standard error of the probe's irradiance over `ERROR_NORMALS` normals.
    """
    positions = np.ascontiguousarray(positions, dtype=np.float64)
    probe_indices = np.asarray(probe_indices)
    if positions.ndim != 2 or positions.shape[1] != 3:
        raise ValueError(f"positions: expected shape (B, 3), got {positions.shape}")
    if probe_indices.shape != (positions.shape[0],):
        raise ValueError(f"probe_indices: expected shape ({positions.shape[0]},), got {probe_indices.shape}")
    if not np.isfinite(positions).all():
        raise ValueError("positions: must be finite")
    b = positions.shape[0]
    if b == 0:
        return np.zeros((0, 9, 3)), np.zeros(0)
    if quality.estimator != "cache":
        cache = None
    elif cache is None:
        raise ValueError("cache: the cache estimator needs the bake's surface cache (worker.cache.build_cache)")
    sens = [] if cache is not None else None
    probes = np.arange(b)

    keys = probe_keys(quality.seed, probe_indices)
    total_rounds = quality.traced_rounds
    n = max(1, quality.rays_per_probe // total_rounds)
    rounds_sh = np.zeros((b, total_rounds, 9, 3))
    done = np.zeros(b, dtype=np.int64)
    guide = _Guide.start(quality, b)

    def trace(sel, rounds):
        # a call traces pilot rounds or guided ones, never both: the guide is built between them
        if guide is not None and rounds[0] < guide.pilot < rounds[-1] + 1:
            return np.concatenate([trace(sel, rounds[rounds < guide.pilot]),
                                   trace(sel, rounds[rounds >= guide.pilot])], axis=1)
        if guide is not None and rounds[0] >= guide.pilot:
            guide.ready()
        return _trace_rounds_chunked(ctx, positions[sel], keys[sel], rounds, n, quality, cache, sens, probes[sel],
                                     guide)

    if quality.target_error is None:
        rounds_sh[:] = trace(probes, np.arange(total_rounds))
        done[:] = total_rounds
    else:
        first = min(MIN_ROUNDS, total_rounds)
        rounds_sh[:, :first] = trace(probes, np.arange(first))
        done[:] = first
        # Every live probe has done the same number of rounds, so the schedule depends on the probe alone.
        for _step in range(total_rounds):
            err = _round_error(rounds_sh, done)
            live = np.flatnonzero((done < total_rounds) & (err > quality.target_error))
            if len(live) == 0:
                break
            start = int(done[live[0]])
            stop = min(total_rounds, start + max(1, start // 4))
            rounds_sh[live, start:stop] = trace(live, np.arange(start, stop))
            done[live] = stop

    mask = np.arange(total_rounds)[None, :] < done[:, None]
    sh = (rounds_sh * mask[:, :, None, None]).sum(axis=1) / done[:, None, None]
    extra = None
    if cache is not None:
        from worker.cache import cache_error_sq

        extra = cache_error_sq(cache, sens, done, _ERROR_MATRIX)
    error = _round_error(rounds_sh, done, extra)
    if ctx.exposure_scale != 1.0:
        sh *= ctx.exposure_scale
    if not (np.isfinite(sh).all() and np.isfinite(error).all()):
        raise FloatingPointError("integrator produced a non-finite value")
    return sh, error


def _max3(a: np.ndarray) -> np.ndarray:
    """Row-wise maximum of a (k, 3) array (numpy's reduce over a length-3 axis is slow)."""
    return np.maximum(np.maximum(a[:, 0], a[:, 1]), a[:, 2])


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot product of (k, 3) arrays → (k,)."""
    return np.einsum("ij,ij->i", a, b)


def _error_matrix() -> np.ndarray:
    """(9, M): SH coefficients → luminance-free irradiance at the fixed error normals."""
    return (sh_basis(spherical_fibonacci(ERROR_NORMALS)) * A_HAT[None, :]).T


_ERROR_MATRIX = _error_matrix()


def _round_error(rounds_sh: np.ndarray, done: np.ndarray, extra_se2: np.ndarray | None = None) -> np.ndarray:
    """Relative standard error of the mean irradiance (luminance) over the error normals, from the
    spread of the first done[p] rounds of each probe: RMS standard error / RMS irradiance.
    rounds_sh (B, R, 9, 3) → (B,). `extra_se2` (B,): a squared error the rounds share (the surface
    cache's), as a mean over the normals, added to theirs."""
    # Two plain contractions: a three-operand einsum takes a slow generic path.
    e = np.einsum("bri,im->brm", np.einsum("bric,c->bri", rounds_sh, LUMINANCE), _ERROR_MATRIX)  # (B, R, M)
    mask = (np.arange(e.shape[1])[None, :] < done[:, None])[:, :, None]
    k = done[:, None].astype(np.float64)
    mean = (e * mask).sum(1) / k
    var = (((e - mean[:, None, :]) ** 2) * mask).sum(1) / np.maximum(k - 1.0, 1.0)
    se2 = var / k
    # RMS over normals in numerator and denominator: a normal facing away from every light has
    # near-zero irradiance and would make a per-normal ratio meaningless.
    mean_sq = (mean * mean).mean(axis=1)
    se2 = se2.mean(axis=1) + (0.0 if extra_se2 is None else extra_se2)
    error = np.sqrt(np.where(mean_sq > 0, se2 / np.where(mean_sq > 0, mean_sq, 1.0), 0.0))
    return np.where(done >= 2, error, UNKNOWN_ERROR)  # one round has no spread (Quality.traced_rounds)


def _trace_rounds_chunked(ctx, positions, keys, rounds, n, quality, cache=None, sens=None, probes=None,
                          guide=None) -> np.ndarray:
    """`_trace_rounds` over slices of the probes, so one wavefront holds at most MAX_WAVEFRONT_RAYS camera
    rays (memory stays bounded whatever the batch; each probe's bits do not depend on its slice). With a
    surface cache, each slice's sensitivities to it go to `sens`, by index into `probes` (B,)."""
    if len(rounds) > 1 and len(rounds) * n > MAX_WAVEFRONT_RAYS:
        # One probe's rounds alone overflow a wavefront (rays_per_probe above 2^19): slices of rounds,
        # which are independent, so the bits do not change.
        step = max(1, MAX_WAVEFRONT_RAYS // n)
        return np.concatenate(
            [_trace_rounds_chunked(ctx, positions, keys, rounds[j : j + step], n, quality, cache, sens, probes, guide)
             for j in range(0, len(rounds), step)],
            axis=1,
        )
    per_chunk = max(1, MAX_WAVEFRONT_RAYS // (len(rounds) * n))
    parts = []
    for i in range(0, len(positions), per_chunk):
        sl = slice(i, i + per_chunk)
        parts.append(_trace_rounds(ctx, positions[sl], keys[sl], rounds, n, quality, cache, sens,
                                   None if probes is None else probes[sl], guide))
    return np.concatenate(parts, axis=0)


def _trace_rounds(
    ctx: BakeContext, positions: np.ndarray, keys: np.ndarray, rounds: np.ndarray, n: int, quality: Quality,
    cache=None, sens=None, probes=None, guide=None,
) -> np.ndarray:
    """SH estimates (B, len(rounds), 9, 3) of the given rounds (each n camera rays) for B probes; with a
    surface cache, (probe, cell, ∂sh/∂C) of the cached hits are appended to `sens` (probe from `probes`).
    With a `_Guide`, pilot rounds add to its bins and later rounds draw from it (`worker.guide`)."""
    b, r = positions.shape[0], len(rounds)
    q = b * r  # (probe, round) groups, probe-major
    group_probe = np.repeat(np.arange(b), r)
    group_round = np.tile(np.asarray(rounds, np.int64), b)
    group_key = keys[group_probe]
    sh = np.zeros((q, 9, 3))

    ray_group = np.repeat(np.arange(q), n)
    ray_key = group_key[ray_group]
    ray_counter = (group_round[ray_group] * n + np.tile(np.arange(n), q)).astype(np.uint64)
    n_pdf = n / (4.0 * np.pi)  # n · p_dir
    guided = guide is not None and rounds[0] >= guide.pilot
    # the guide's probe of each group, for the guided rays and the probe's light and sky samples
    guided_by = (guide, probes[group_probe], n) if guided else None
    if guided:
        # a randomised lattice per (probe, round) through the probe's guided density
        shifts = hash_uniforms(group_key, group_round, _S_GUIDE, 2)  # `lattice_uniforms`' shifts
        dirs, pdf = guiding.sample_lattice(shifts, n, probes[group_probe], guide.row_cdf, guide.col_cdf)
        ray_n_pdf = n * pdf  # n · p_dir of each ray
    else:
        # Camera rays: a spherical Fibonacci set under one random rotation per (probe, round).
        rot = random_rotation(hash_uniforms(group_key, group_round, _S_ROTATION, 3))  # (q, 3, 3)
        dirs = np.matmul(spherical_fibonacci(n), rot.transpose(0, 2, 1)).reshape(-1, 3)  # 7× einsum's speed
        ray_n_pdf = np.full(1, n_pdf)  # one for every ray

    probe_pmf = None
    pmf_row = np.zeros(b, np.int64)  # which row of probe_pmf each probe samples its emitters from
    m = 0
    # Light and sky sampling at the probe serve direct arrival only: none for what is baked "indirect".
    m_sky = max(1, int(round(n * LIGHT_SAMPLE_RATIO))) if ctx.sky_dist is not None and ctx.sky_direct else 0
    if ctx.emitters.direct.any():
        m = max(1, int(round(n * LIGHT_SAMPLE_RATIO)))
        if ctx.emitters.count <= MAX_PROBE_EMITTERS:
            probe_pmf = probe_emitter_pmf(ctx.emitters, positions)  # (B, E)
            pmf_row = np.arange(b)
        elif ctx.emitters.direct.all():  # a (B, E) table would not fit: every probe samples by power
            probe_pmf = ctx.emitters.power_pmf[None, :]
        else:
            direct_power = ctx.emitters.power_pmf * ctx.emitters.direct
            probe_pmf = (direct_power / direct_power.sum())[None, :]

    cached = []
    radiance = _trace_paths(
        ctx,
        positions[group_probe][ray_group],
        dirs,
        ray_key,
        ray_counter,
        pmf_row[group_probe][ray_group],
        probe_pmf,
        ray_n_pdf,
        m,
        m_sky,
        quality,
        cache,
        cached,
    )  # (q·n, 3)
    ray_probe = probes[group_probe][ray_group] if cache is not None or guide is not None else None
    if cache is not None:
        from worker.cache import cache_sensitivity

        sens.append(cache_sensitivity(dirs, ray_probe, cached, ray_n_pdf))
    if guided:
        sh += project_groups(dirs, radiance * (1.0 / ray_n_pdf)[:, None], q, n)
    else:
        sh += project_groups(dirs, radiance, q, n) / n_pdf
        if guide is not None:
            guide.add(ray_probe, dirs, radiance @ LUMINANCE)

    if m:
        sh += _probe_light_samples(
            ctx, positions, group_probe, pmf_row[group_probe], group_round, group_key, probe_pmf, n_pdf, m, guided_by
        )
    if m_sky:
        sh += _probe_sky_samples(ctx, positions, group_probe, group_round, group_key, n_pdf, m_sky, guided_by)
    if ctx.punctual.direct.any() or ctx.directional.direct.any():
        sh += _probe_punctual(ctx, positions, group_probe, group_round, group_key)
    return sh.reshape(b, r, 9, 3)


def _probe_light_samples(ctx, positions, group_probe, group_row, group_round, group_key, probe_pmf, n_pdf, m,
                         guided=None):
    """The light-sampling technique at the probe: m emitter samples per (probe, round) group. → (q, 9, 3)
    `guided` = (guide, its probe of each group, n): the balance heuristic weighs the samples against the
    guided camera rays' n p_dir instead of the uniform `n_pdf`."""
    em, tracer = ctx.emitters, ctx.tracer
    q = len(group_probe)
    shifts = hash_uniforms(group_key, group_round, _S_PROBE_LIGHT, 2)
    s_o = np.empty((q * m, 3), np.float32)
    s_d = np.empty((q * m, 3), np.float32)
    s_t = np.empty(q * m, np.float32)
    s_index = np.empty(q * m, np.int64)
    value = np.empty((q * m, 3))
    dirs = np.empty((q * m, 3))
    mp_light = np.empty(q * m)
    v = ctx.kernel_tables["shade"]
    ns = probe_light_rays(
        positions, group_probe, group_row, shifts, m, discrete_cdf(probe_pmf), probe_pmf, em.radiance, em.area,
        em.normal, em.double_sided, v[5], v[6], v[7], n_pdf, tracer.shift, tracer.shadow_shorten,
        s_o, s_d, s_t, s_index, value, dirs, mp_light,
    )  # fmt: skip
    occluded = tracer.occluded_prepared(s_o[:ns], s_d[:ns], s_t[:ns])
    value[s_index[:ns][occluded]] = 0.0
    if guided is not None and ns:
        guide, guide_probe, n = guided
        guiding.reweigh_light_samples(value, s_index[:ns], dirs, mp_light, n_pdf, n, m, guide_probe, guide.row_cdf,
                                      guide.col_cdf)
    # Samples are grouped (q, m): a reshape and sum projects them, no scatter needed.
    return project_groups(dirs, value, q, m)


def _probe_punctual(ctx, positions, group_probe, group_round, group_key):
    """Point, spot and directional lights baked "all" seen from the probe, as exact deltas (a sun's
    disc is sampled as a cone). → (q, 9, 3)"""
    tracer, pl, dl = ctx.tracer, ctx.punctual, ctx.directional
    q = len(group_probe)
    out = np.zeros((q, 9, 3))
    origin = positions[group_probe]
    for light in np.flatnonzero(pl.direct).tolist():
        to = pl.position[light][None] - origin
        dist = np.linalg.norm(to, axis=1)
        ok = dist > 0
        w = to / np.where(ok, dist, 1.0)[:, None]
        inten = pl.radiant_intensity(light, -w, dist)
        e = inten / np.where(ok, dist * dist, 1.0)[:, None] * ok[:, None]
        vis = ~tracer.occluded(origin, w, np.maximum(dist - tracer.shadow_shorten, 0.0))
        out += sh_basis(w)[:, :, None] * (e * vis[:, None])[:, None, :]
    for s in np.flatnonzero(dl.direct).tolist():
        cos_half = dl.cos_half[s]
        k = 1 if cos_half >= 1.0 else SUN_DISC_SAMPLES
        grp = np.repeat(np.arange(q), k)
        if k == 1:
            w = np.broadcast_to(dl.to_light[s], (q, 3)).copy()
        else:
            # A stratified lattice over the disc per (probe, round): the disc is smooth, so this converges
            # far faster than independent samples.
            u = lattice_uniforms(group_key, group_round, _S_PROBE_SUN_BASE + s, k, permute=False).reshape(
                -1, 2
            )
            w = to_world(sample_uniform_cone(u, cos_half), np.broadcast_to(dl.to_light[s], (len(grp), 3)))
        vis = ~tracer.occluded(origin[grp], w, np.inf)
        contrib = sh_basis(w) * (vis / k)[:, None]  # (q·k, 9)
        out += contrib.reshape(q, k, 9).sum(1)[:, :, None] * dl.irradiance[s][None, None, :]
    return out


def _probe_sky_samples(ctx, positions, group_probe, group_round, group_key, n_pdf, m_sky, guided=None):
    """The sky-sampling technique at the probe (equirect skies): m_sky directions per (probe, round)
    group from the sky's luminance table on a randomised lattice, balance-weighted against the camera
    rays that escape (n_pdf = their n p_dir; `guided` as `_probe_light_samples` takes it). → (q, 9, 3)"""
    q = len(group_probe)
    u = lattice_uniforms(group_key, group_round, _S_PROBE_SKY, m_sky, permute=False).reshape(-1, 2)
    w, p_sky = sample_sky(ctx.sky_dist, u)
    origin = positions[np.repeat(group_probe, m_sky)]
    escaped = ~ctx.tracer.occluded(origin, w, np.inf)
    if guided is not None:
        guide, guide_probe, n = guided
        n_pdf = n * guiding.density(np.repeat(guide_probe, m_sky), w, guide.row_cdf, guide.col_cdf)
    value = ctx.sky(w) * (escaped / (n_pdf + m_sky * p_sky))[:, None]
    return project_groups(np.ascontiguousarray(w), np.ascontiguousarray(value), q, m_sky)


def _vertex_sky_samples(
    ctx, radiance, ray, point, shade_n, geo_n, albedo, beta, ray_key, ray_counter, bounce
):
    """Next-event estimation to an equirect sky at path vertices, balance-weighted against the cosine
    continuation (whose escapes `_gather` weights to match)."""
    tracer = ctx.tracer
    u = hash_uniforms(ray_key[ray], ray_counter[ray], _S_SKY_NEE + bounce, 2)
    w, p_sky = sample_sky(ctx.sky_dist, u)
    cos_s = _dot(w, shade_n)
    ok = np.flatnonzero(cos_s > 0)
    if len(ok) == 0:
        return
    origin = tracer.offset_origins(point[ok], geo_n[ok], w[ok])
    escaped = ~tracer.occluded(origin, w[ok], np.inf)
    ok = ok[escaped]
    pdf_bsdf = cos_s[ok] / np.pi
    value = beta[ok] * albedo[ok] / np.pi * ctx.sky(w[ok]) * (cos_s[ok] / (p_sky[ok] + pdf_bsdf))[:, None]
    # Each path vertex is here once, so this fancy-indexed add does not drop repeats.
    radiance[ray[ok]] += value


def _trace_paths(ctx, origins, dirs, ray_key, ray_counter, ray_row, probe_pmf, n_pdf, m, m_sky, quality,
                 cache=None, cached=None):
    """Radiance (N, 3) arriving along each camera ray, direct emission MIS-weighted against the probe's
    light samples (m per n camera rays; n_pdf = n · p_dir, (1,) for all rays or (N,) one a ray). The
    per-ray work of each bounce runs in `worker.pathkernels`; this loop owns the wavefront and the embree calls. With a surface `cache`,
    first vertices in its cells end there (`worker.cache.final_gather`, which appends to `cached`)."""
    tracer = ctx.tracer
    total = origins.shape[0]
    radiance = np.zeros((total, 3))
    tables = ctx.kernel_tables
    pmf = probe_pmf if probe_pmf is not None else np.zeros((1, 1))

    # Camera rays: emission and sky seen directly, then the first vertices.
    d32 = np.ascontiguousarray(dirs, dtype=np.float32)
    o32 = np.ascontiguousarray(origins - tracer.shift, dtype=np.float32)
    ray = np.arange(total, dtype=np.int64)
    beta = np.ones((total, 3))
    pdf = np.zeros(total)
    state = _gather(ctx, tables, ray, d32, beta, pdf, tracer.intersect_prepared(o32, d32), True,
                    pmf, ray_row, n_pdf, m, m_sky, radiance)  # fmt: skip
    if cache is not None and quality.max_bounces > 0:
        from worker.cache import final_gather

        # the cache estimator: first vertices in a usable cell end on the cached value (worker.cache)
        state = final_gather(ctx, cache, state, radiance, ray_key, ray_counter, quality, cached)
    _continue_paths(ctx, tables, state, radiance, ray_key, ray_counter, pmf, ray_row, n_pdf, m, m_sky, quality)
    return radiance


def _continue_paths(ctx, tables, state, radiance, ray_key, ray_counter, pmf, ray_row, n_pdf, m, m_sky, quality,
                    first_albedo=None, first_shade=None, end_cache=None, ended=None):
    """The bounce loop from the vertices `state` (bounce 1 first): next-event estimation, roulette and
    continuation, adding into radiance. `first_albedo` (k, 3) and `first_shade` (a `shade` table) replace
    the first vertices' albedo and light tables, and second vertices in a cell of `end_cache` end on it
    (appending to `ended`): the surface cache's build (`worker.cache`)."""
    tracer, em, pl, dl = ctx.tracer, ctx.emitters, ctx.punctual, ctx.directional
    n_shadow = pl.count + dl.count + (1 if em.count else 0)
    for bounce in range(1, quality.max_bounces + 1):
        ray, point, shade_n, geo_n, face, beta = state
        k = len(ray)
        if k == 0:
            break
        if bounce == 1 and first_albedo is not None:
            albedo = first_albedo
        else:
            albedo = ctx.face_albedo[face]
            if ctx.surface is not None:  # textured faces: the texel under the hit, not the texture's mean
                albedo = ctx.surface.modulate(face, point, albedo)
        shade = first_shade if bounce == 1 and first_shade is not None else tables["shade"]
        c_o = np.empty((k, 3), np.float32)
        c_d = np.empty((k, 3), np.float32)
        c_beta = np.empty((k, 3))
        c_pdf = np.empty(k)
        c_ray = np.empty(k, np.int64)
        nc = 0
        # Vertices in slices so that the shadow rays of a scene with many lights stay bounded in memory.
        step = max(1, MAX_SHADOW_RAYS // max(n_shadow, 1))
        for i0 in range(0, k, step):
            sl = slice(i0, min(k, i0 + step))
            kk = sl.stop - sl.start
            s_o = np.empty((kk * n_shadow, 3), np.float32)
            s_d = np.empty((kk * n_shadow, 3), np.float32)
            s_t = np.empty(kk * n_shadow, np.float32)
            s_c = np.empty((kk * n_shadow, 3))
            s_ray = np.empty(kk * n_shadow, np.int64)
            ns, nck = shade_vertices(
                ray[sl], point[sl], shade_n[sl], geo_n[sl], face[sl], albedo[sl], beta[sl], ray_key, ray_counter,
                _S_BOUNCE + bounce, bounce >= quality.min_bounces_rr, *shade, tracer.shift,
                tracer.epsilon, tracer.shadow_shorten, s_o, s_d, s_t, s_c, s_ray,
                c_o[nc:], c_d[nc:], c_beta[nc:], c_pdf[nc:], c_ray[nc:],
            )  # fmt: skip
            nc += nck
            if ns:
                occluded = tracer.occluded_prepared(s_o[:ns], s_d[:ns], s_t[:ns])
                add_unoccluded(radiance, s_ray[:ns], s_c[:ns], occluded)
        if ctx.sky_dist is not None:
            _vertex_sky_samples(
                ctx, radiance, ray, point, shade_n, geo_n, albedo, beta, ray_key, ray_counter, bounce
            )
        if nc == 0:
            break
        c_o, c_d = c_o[:nc], c_d[:nc]
        state = _gather(ctx, tables, c_ray[:nc], c_d, c_beta[:nc], c_pdf[:nc],
                        tracer.intersect_prepared(c_o, c_d), False, pmf, ray_row, n_pdf, m, m_sky, radiance)  # fmt: skip
        if bounce == 1 and end_cache is not None:
            from worker.cache import final_gather

            state = final_gather(ctx, end_cache, state, radiance, ray_key, ray_counter, quality, ended, bounce=2)


def _gather(ctx, tables, ray, d32, beta, pdf, hits, first, pmf, ray_row, n_pdf, m, m_sky, radiance):
    """Emission and sky found by rays `ray` (directions d32), and the next path vertices."""
    prim, tfar, hu, hv = hits
    k = len(ray)
    n_ray = np.empty(k, np.int64)
    n_point = np.empty((k, 3))
    n_shade = np.empty((k, 3))
    n_geo = np.empty((k, 3))
    n_face = np.empty(k, np.int64)
    n_beta = np.empty((k, 3))
    miss = np.empty(k, np.int64)
    nl, nm = gather_hits(
        ray, d32, beta, pdf, prim, tfar, hu, hv, first, *tables["gather_first" if first else "gather"], pmf,
        ray_row, n_pdf, m,
        *tables["points"], radiance, n_ray, n_point, n_shade, n_geo, n_face, n_beta, miss,
    )  # fmt: skip
    # A camera ray that escapes sees the sky straight from the probe: not for a sky baked "indirect".
    if nm and not ctx.sky_is_black and (ctx.sky_direct or not first):
        miss = miss[:nm]
        wo = d32[miss].astype(np.float64)
        wo /= np.linalg.norm(wo, axis=1)[:, None]
        value = beta[miss] * ctx.sky(wo)
        if ctx.sky_dist is not None:
            # The sky is also light-sampled (at the probe, and at every vertex): balance heuristic.
            p_sky = sky_pdf(ctx.sky_dist, wo)
            if first:
                n_p = n_pdf[ray[miss]] if len(n_pdf) > 1 else n_pdf[0]  # one a ray where guided
                value *= (n_p / (n_p + m_sky * p_sky))[:, None]
            else:
                value *= (pdf[miss] / (pdf[miss] + p_sky))[:, None]
        # Each ray is here once, so this fancy-indexed add does not drop repeats.
        radiance[ray[miss]] += value
    return n_ray[:nl], n_point[:nl], n_shade[:nl], n_geo[:nl], n_face[:nl], n_beta[:nl]
