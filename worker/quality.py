"""Bake quality: presets are measured points on the speed/accuracy curve (DESIGN §5).

`bench/curves.py` draws that curve on four benchmark scenes (error at probes against a reference, and on
surfaces against Mitsuba, vs CPU time, one curve per knob); the presets below are its knees
(docs/quality.md says what each costs and buys).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

from lightprobes.errors import FieldError

#: Caps that keep one request from asking for an unbounded amount of work or memory.
MAX_RAYS_PER_PROBE = 1 << 22
MAX_BOUNCES = 256
MAX_ROUNDS = 4096
MAX_DEPTH_RESOLUTION = 64
#: How each probe's light is estimated (docs/estimators.md): the path tracer, or final gathering on a
#: surface irradiance cache built by the bake's `cache` stage.
ESTIMATORS = ("path", "cache")
MAX_CACHE_POINTS_PER_PROBE = 1 << 16
MAX_CACHE_CELL = 16.0
#: `probe_error` of a probe traced in a single round (one ray per probe): no spread to estimate from, so
#: the error is unknown; 1.0 (100%) says so, stays finite, and is never under a target_error (< 1).
UNKNOWN_ERROR = 1.0


class QualityError(FieldError):
    """A quality field is invalid. `field` names it (e.g. ``"quality.rays_per_probe"``)."""


@dataclass(frozen=True)
class Quality:
    """rays_per_probe: camera rays per probe (the cap when target_error is set).
    max_bounces: surface interactions whose scattered light counts; 0 = emitters and sky seen directly,
    1 = direct lighting of visible surfaces (meep's direct-only cube-map mode), more = indirect bounces. A white
    furnace (albedo a, emission Le everywhere) gives radiance Le·Σ_{k=0..max_bounces} a^k.
    depth_resolution: R of the R×R octahedral depth map per probe.
    target_error: relative standard error of irradiance at which adaptive sampling stops, or None.
    seed: bake seed; each probe's random numbers are a hash of (seed, probe index).
    min_bounces_rr: paths are never terminated by Russian roulette before this many bounces.
    rounds: the rays are traced in this many independent rounds of rays_per_probe // rounds rays; the
    spread between rounds is the error estimate. With target_error a probe stops after any round from
    the 8th on once its estimate is under the target. Fewer rays than rounds trace one ray per round
    (`traced_rounds`); a single round has no spread, and its error estimate is `UNKNOWN_ERROR`.
    estimator: "path" (the path tracer) or "cache" (a first pass caches the non-delta irradiance on the
    surfaces the probes see; camera rays end on it at their first hit: `worker.cache`).
    cache_cell: the cache's cell edge as a fraction of the probes' median spacing.
    cache_points_per_probe: cache points (one path each) traced from every valid probe.
    cache_seed_points_per_probe: points of the seed cache (full paths, traced first) on which the cache's
    own paths end at their second vertex; 0 builds the cache from full paths in one pass.
    guiding: the first quarter of the rounds learns where each probe's light comes from and the rest draw
    their camera rays there (`worker.guide`).
    """

    rays_per_probe: int = 4096
    max_bounces: int = 64
    depth_resolution: int = 12
    target_error: float | None = None
    seed: int = 0
    min_bounces_rr: int = 5
    rounds: int = 16
    estimator: str = "path"
    cache_cell: float = 1 / 3
    cache_points_per_probe: int = 4096
    cache_seed_points_per_probe: int = 1024
    guiding: bool = False

    @classmethod
    def from_request(cls, preset: str | None = None, **overrides) -> Quality:
        """A preset (default `production`) with explicit fields overriding it, validated.

        Raises QualityError naming the field (``quality.<name>``) for an unknown preset or field, a wrong
        type, a non-finite number or a value out of range.
        """
        name = "production" if preset is None else preset
        if not isinstance(name, str) or name not in PRESETS:
            raise QualityError("quality.preset", f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
        known = {f.name for f in fields(cls)}
        for key in overrides:
            if key not in known:
                raise QualityError(f"quality.{key}", f"unknown field; known fields are {sorted(known)}")
        values = {k: v for k, v in overrides.items() if not (v is None and k != "target_error")}
        quality = replace(PRESETS[name], **values)
        quality.validate()
        return quality

    def validate(self) -> None:
        """Raise QualityError for the first invalid field."""
        ints = {
            "rays_per_probe": (1, MAX_RAYS_PER_PROBE),
            "max_bounces": (0, MAX_BOUNCES),
            "depth_resolution": (1, MAX_DEPTH_RESOLUTION),
            "min_bounces_rr": (1, MAX_BOUNCES),
            "rounds": (1, MAX_ROUNDS),
            "seed": (0, 2**63 - 1),
            "cache_points_per_probe": (1, MAX_CACHE_POINTS_PER_PROBE),
            "cache_seed_points_per_probe": (0, MAX_CACHE_POINTS_PER_PROBE),
        }
        for key, (lo, hi) in ints.items():
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, int):
                raise QualityError(f"quality.{key}", f"must be an integer, got {value!r}")
            if not lo <= value <= hi:
                raise QualityError(f"quality.{key}", f"must be in [{lo}, {hi}], got {value}")
        if not isinstance(self.guiding, bool):
            raise QualityError("quality.guiding", f"must be true or false, got {self.guiding!r}")
        if not isinstance(self.estimator, str) or self.estimator not in ESTIMATORS:
            raise QualityError(
                "quality.estimator", f"unknown estimator {self.estimator!r}; choose one of {list(ESTIMATORS)}"
            )
        c = self.cache_cell
        if isinstance(c, bool) or not isinstance(c, int | float):
            raise QualityError("quality.cache_cell", f"must be a number, got {c!r}")
        if not math.isfinite(c) or not 0 < c <= MAX_CACHE_CELL:
            raise QualityError(
                "quality.cache_cell", f"must be in (0, {MAX_CACHE_CELL:g}] (a fraction of the probe spacing), got {c}"
            )
        t = self.target_error
        if t is not None:
            if isinstance(t, bool) or not isinstance(t, int | float):
                raise QualityError("quality.target_error", f"must be a number or null, got {t!r}")
            if not math.isfinite(t) or not 0 < t < 1:
                raise QualityError("quality.target_error", f"must be in (0, 1), got {t}")

    @property
    def traced_rounds(self) -> int:
        """Rounds actually traced: `rounds`, or one per ray when there are fewer rays than rounds."""
        return min(self.rounds, self.rays_per_probe)

    def to_dict(self) -> dict:
        return asdict(self)


#: Named points on the measured trade-off curve (see the module docstring). Every preset keeps all bounces:
#: fewer save time only by losing light (Sponza is still 17% off at 8). `preview` is the fastest point that
#: includes indirect light (below 256 rays the surface error rises steeply for ~1 ms per probe saved);
#: `draft` is where the error on surfaces meets its interpolation floor.
PRESETS: dict[str, Quality] = {
    "preview": Quality(rays_per_probe=256, rounds=8),
    "draft": Quality(rays_per_probe=1024, rounds=8),
    "production": Quality(),
    "reference": Quality(rays_per_probe=65536, rounds=64),
    # the surface cache on a seed (worker.cache, docs/estimators.md) with guided camera rays (worker.guide),
    # each probe's rounds stopping at 0.5% (its own camera noise; the cache's is shared): a real interior
    # lit through openings (Sponza) within 1% RMS in every region at fewer rays than production casts
    # there; not the default, as a rebake that names a base rebuilds the whole cache
    "interior": Quality(rays_per_probe=10240, rounds=20, estimator="cache", cache_points_per_probe=2560,
                        cache_seed_points_per_probe=1536, guiding=True, target_error=0.005),
}
