"""Placement by lighting error (worker/placement.py `place_by_lighting`, docs/placement.md "By lighting")."""

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from lightprobes.layout import LayoutError
from lightprobes.volume import FLAG_VALID
from worker.classify import classify_probes
from worker.loaders import load_scene_file
from worker.placement import SEPARATION, AutoParams, params_from_spec, place_by_lighting
from worker.scene import Material, Scene, Sky
from worker.tracer import Tracer

ROOT = Path(__file__).resolve().parents[1]
CORNELL = ROOT / "examples" / "cornell-box" / "CornellBox-Original.obj"
BUDGET = 120


def small(**overrides) -> AutoParams:
    """A tiny deciding bake: few validation points, few rays (noise is accounted for)."""
    values = {"max_probes": BUDGET, "target_error": 1e-3, "validation_points": 256, "decision_rays": 64, **overrides}
    return AutoParams(**values)


@pytest.fixture(scope="module")
def cornell():
    return load_scene_file(CORNELL)


@pytest.fixture(scope="module")
def lit(cornell):
    return place_by_lighting(cornell, small())


def test_the_same_scene_parameters_and_seed_give_the_same_positions_bit_for_bit(cornell, lit):
    again = place_by_lighting(cornell, small())
    assert again.positions.tobytes() == lit.positions.tobytes()
    other = place_by_lighting(cornell, small(seed=7))  # the seed draws the validation points and the rays
    assert other.positions.tobytes() != lit.positions.tobytes()


def test_inserted_probes_lower_the_estimated_error_within_the_budget_and_the_report_adds_up(cornell, lit):
    report = lit.lighting
    assert report["kept"] == "lighting" and 0 < report["inserted"] and len(lit.positions) <= BUDGET
    assert report["geometry_probes"] + report["inserted"] == len(lit.positions) == lit.counts["placed"]
    probes = [p["probes"] for p in report["passes"]]
    assert probes == list(np.cumsum([report["geometry_probes"]] + [p["inserted"] for p in report["passes"][:-1]]))
    assert sum(report["inserted_by_material"].values()) == report["inserted"]
    assert set(report["inserted_by_material"]) <= {m.name for m in cornell.materials}
    # the best pass measured is kept, and it is better than geometry alone on the same budget
    assert report["error_before"] == report["passes"][0]["error"]
    assert report["error_after"] == min(p["error"] for p in report["passes"]) < report["error_before"]
    assert report["error_after"] <= report.get("geometry_only_error", report["error_after"])
    assert any("by lighting error" in w for w in lit.warnings)


def test_inserted_probes_are_in_free_air_and_apart_from_every_other_probe(cornell, lit):
    inserted = lit.positions[lit.lighting["geometry_probes"]:]
    classified = classify_probes(Tracer(cornell.vertices, cornell.faces), inserted)
    assert np.all((classified.flags & FLAG_VALID) != 0)
    lo, hi = cornell.bounds
    min_spacing = float((hi - lo).max()) / 8 / 4  # the defaults: max_spacing = extent / 8, min = max / 4
    distance = cKDTree(lit.positions).query(inserted, k=2)[0][:, 1]
    assert distance.min() >= SEPARATION * min_spacing * (1 - 1e-9)
    assert np.all((inserted >= lo) & (inserted <= hi))


def floor_under_sky() -> Scene:
    """A 100 × 100 floor of 1-unit quads (albedo 0.5) under a uniform sky of radiance 1. Over the middle
    every point sees the same sky above and the same floor below, so the light field is the same SH at
    every height: a volume there is exact, and any disagreement with traced light is noise."""
    n = 100
    x, z = np.meshgrid(np.linspace(-50, 50, n + 1), np.linspace(-50, 50, n + 1), indexing="ij")
    vertices = np.stack([x.ravel(), np.zeros(x.size), z.ravel()], axis=1)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    a = (i * (n + 1) + j).ravel()
    b, c, d = a + 1, a + n + 1, a + n + 2
    faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)]).astype(np.int32)  # normals +y
    grey = Material("floor", np.full(3, 0.5), np.zeros(3))
    return Scene(vertices, faces, np.zeros(len(faces), np.int32), [grey],
                 sky=Sky(type="uniform", radiance=np.ones(3)))


def test_noise_alone_asks_for_no_probes():
    scene = floor_under_sky()
    assert np.allclose(Tracer(scene.vertices, scene.faces).face_normals[:, 1], 1.0)
    bounds = {"bounds_min": np.array([-1.0, -0.05, -1.0]), "bounds_max": np.array([1.0, 1.0, 1.0])}
    placed = place_by_lighting(scene, small(target_error=1e-4, max_probes=400, **bounds))
    report = placed.lighting
    assert report["validation_points"] > 100
    # an unreachable target: were the noise not taken out, every pass would insert its full share
    assert report["error_before"] < 0.02
    assert report["inserted"] < 8


def test_auto_seed_and_target_error_are_read_and_bad_ones_refused_naming_the_field():
    params = params_from_spec({"target_error": 0.05, "seed": 3, "max_probes": 10})
    assert (params.target_error, params.seed, params.max_probes) == (0.05, 3, 10)
    assert params_from_spec({}).seed == 0
    for auto, field in [({"seed": -1}, "auto.seed"), ({"seed": 1.5}, "auto.seed"), ({"seed": True}, "auto.seed"),
                        ({"target_error": 0}, "auto.target_error"), ({"target_error": "x"}, "auto.target_error")]:
        with pytest.raises(LayoutError) as e:
            params_from_spec(auto)
        assert e.value.field == field
