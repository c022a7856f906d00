"""Bake quality: presets are measured points on the speed/accuracy curve (DESIGN §5)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Quality:
    """rays_per_probe: camera rays per probe (the cap when target_error is set).
    max_bounces: surface interactions whose scattered light counts; 0 = emitters and sky seen directly,
    1 = direct lighting of visible surfaces (the `preview` preset), more = indirect bounces.
    target_error: relative standard error of irradiance at which adaptive sampling stops, or None.
    """

    rays_per_probe: int = 4096
    max_bounces: int = 8
    depth_resolution: int = 12
    target_error: float | None = None
    seed: int = 0
