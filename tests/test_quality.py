"""Quality presets and request validation (DESIGN §5)."""

from __future__ import annotations

import math

import pytest

from worker.quality import PRESETS, Quality, QualityError


def test_production_is_the_default_with_meeps_4096_rays():
    assert Quality.from_request() == PRESETS["production"] == Quality()
    assert Quality().rays_per_probe == 4096


def test_presets_order_by_cost_and_every_preset_includes_indirect_light():
    rays = [PRESETS[p].rays_per_probe for p in ("preview", "draft", "production", "reference")]
    assert rays == sorted(rays) and len(set(rays)) == 4
    # the bounce cut is not a knob the presets turn: on every benchmark scene of docs/quality.md fewer
    # bounces lose light (max_bounces 1 is direct light only, 20-74% off at the probes)
    assert all(q.max_bounces == Quality().max_bounces for q in PRESETS.values())
    for quality in PRESETS.values():
        quality.validate()


def test_explicit_fields_override_the_preset():
    q = Quality.from_request("draft", seed=9, target_error=0.01)
    assert (q.rays_per_probe, q.seed, q.target_error) == (PRESETS["draft"].rays_per_probe, 9, 0.01)
    assert (
        Quality.from_request("draft", rays_per_probe=None).rays_per_probe == PRESETS["draft"].rays_per_probe
    )


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"rays_per_probe": 0}, "quality.rays_per_probe"),
        ({"rays_per_probe": 1.5}, "quality.rays_per_probe"),
        ({"rays_per_probe": True}, "quality.rays_per_probe"),
        ({"rays_per_probe": 1 << 30}, "quality.rays_per_probe"),
        ({"max_bounces": -1}, "quality.max_bounces"),
        ({"target_error": math.nan}, "quality.target_error"),
        ({"target_error": 0.0}, "quality.target_error"),
        ({"target_error": "0.1"}, "quality.target_error"),
        ({"seed": -3}, "quality.seed"),
        ({"depth_resolution": 0}, "quality.depth_resolution"),
        ({"rounds": 0}, "quality.rounds"),
        ({"colour": 1}, "quality.colour"),
    ],
)
def test_invalid_fields_are_refused_naming_the_field(overrides, field):
    with pytest.raises(QualityError) as info:
        Quality.from_request("production", **overrides)
    assert info.value.field == field
    assert field in str(info.value)


def test_unknown_preset_is_refused_naming_the_choices():
    with pytest.raises(QualityError, match="quality.preset.*production"):
        Quality.from_request("ultra")


def test_the_command_line_offers_every_preset_and_interior_bakes_on_the_seeded_cache():
    from client.cli import PRESETS as CLI_PRESETS
    from worker.graph import bake_stages

    assert set(CLI_PRESETS) == set(PRESETS)
    interior = Quality.from_request("interior")
    assert interior.estimator == "cache" and interior.cache_seed_points_per_probe > 0
    assert bake_stages(interior) == ("prepare", "cache_seed", "cache", "irradiance", "depth", "assemble")
    assert bake_stages(Quality()) == ("prepare", "irradiance", "depth", "assemble")
