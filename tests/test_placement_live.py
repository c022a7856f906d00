"""Automatic placement through a live service: POST /v1/layouts with `auto` and `scene`, `auto` inline in
a bake, the SDK's `create_layout(auto=..., scene=...)` and the CLI's `--auto --max-probes N`; placement by
lighting error (`auto.target_error`, `--placement-error`) the same ways."""

import os
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest
from scipy.spatial import cKDTree

from client import Client
from lightprobes.sampler import layout_grid
from lightprobes.volume import read_volume
from tests.client_support import shared_service
from worker.loaders import load_scene_file
from worker.placement import params_from_spec, place, place_by_geometry

ROOT = Path(__file__).resolve().parents[1]
# live service and CLI subprocesses: the slow tier (.ci/run runs it after the default suite)
pytestmark = pytest.mark.slow
CORNELL = ROOT / "examples" / "cornell-box" / "CornellBox-Original.obj"
QUALITY = {"rays_per_probe": 64, "max_bounces": 1, "depth_resolution": 4, "seed": 1}
AUTO = {"max_probes": 300}


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    live = shared_service(tmp_path_factory)
    yield live
    live.stop()


def test_a_layout_with_auto_needs_a_known_scene_and_names_the_field(service):
    with httpx.Client(base_url=service.url) as http:
        answer = http.post("/v1/layouts", json={"auto": AUTO})
        assert answer.status_code == 422 and answer.json()["field"] == "scene"
        answer = http.post("/v1/layouts", json={"auto": AUTO, "scene": "sha256:" + "0" * 64})
        assert answer.status_code == 422 and answer.json()["field"] == "scene"
        assert answer.json()["type"].endswith("unknown-reference")
        with Client(service.url) as client:
            scene = client.upload_scene(CORNELL)
        answer = http.post("/v1/layouts", json={"auto": {"max_probes": 0}, "scene": scene.id})
        assert answer.status_code == 422 and answer.json()["field"] == "auto.max_probes"


def test_the_sdk_places_probes_in_a_stored_scene_as_the_engine_does_deterministically(service):
    with Client(service.url) as client:
        scene = client.upload_scene(CORNELL)
        layout = client.create_layout(auto=AUTO, scene=scene)
        again = client.create_layout(auto=AUTO, scene=scene)
    # standing alone, placement by geometry is a whole grid
    local = place(load_scene_file(CORNELL), params_from_spec(AUTO))
    assert local.grid is not None
    assert layout.id == again.id and layout.probe_count == again.probe_count == len(local.positions)
    assert 0 < layout.probe_count <= AUTO["max_probes"]
    assert any("auto: placed" in w and "grid" in w for w in layout.warnings)


def test_auto_inline_in_a_bake_is_placed_in_the_bakes_scene_and_bakes(service, tmp_path):
    with Client(service.url) as client:
        scene = client.upload_scene(CORNELL)
        bake = client.bake(scene, {"auto": AUTO, "points": [[0.0, 1.0, 0.0]]}, QUALITY)
        assert bake.wait(progress=False).status.value == "succeeded"
        volume = read_volume(bake.download_volume(tmp_path / "auto.lpv"))
    local = place_by_geometry(load_scene_file(CORNELL), params_from_spec(AUTO), np.array([[0.0, 1.0, 0.0]]))
    positions = np.asarray(volume.probe_positions, np.float64)
    assert len(positions) == len(local.positions) + 1
    np.testing.assert_allclose(positions[-1], [0.0, 1.0, 0.0], atol=1e-6)  # the hand-placed point, last
    # the bake's classification may move a probe again, by at most half its spacing
    distance = cKDTree(local.positions).query(positions[:-1])[0]
    assert np.all(distance <= 0.5 * local.cell.max())


def test_the_cli_bakes_with_auto_and_a_probe_budget(service, tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "client.cli", "bake", str(CORNELL), "--auto", "--max-probes", "200",
         "--rays", "64", "--bounces", "1", "--url", service.url, "-o", "auto.lpv"],
        cwd=tmp_path, capture_output=True, text=True, timeout=240, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert result.returncode == 0, result.stderr
    volume = read_volume(tmp_path / "auto.lpv")
    assert 0 < len(volume.probe_positions) <= 200
    # a whole grid: the volume names it, so /sample and the shader read it on its lattice
    assert layout_grid(volume) is not None and int(np.prod(layout_grid(volume)[2] + 1)) == volume.probe_count
    misuse = subprocess.run(
        [sys.executable, "-m", "client.cli", "bake", str(CORNELL), "--spacing", "1", "--max-probes", "200",
         "-o", "x.lpv"], cwd=tmp_path, capture_output=True, text=True, timeout=60,
        env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert misuse.returncode == 2 and "--max-probes" in misuse.stderr


LIGHTING = {"max_probes": 300, "target_error": 0.001}
#: A probe placed by hand: with one, placement tries no whole grid (a 300-probe grid on its lattice
#: beats the insertions on this box), so the layout below is the insertions'.
HAND = [[0.0, 1.0, 0.0]]


def test_a_layout_placed_by_lighting_reports_its_error_and_matches_the_engine(service):
    with Client(service.url) as client:
        scene = client.upload_scene(CORNELL)
        layout = client.create_layout(auto={**LIGHTING, "seed": 2}, points=HAND, scene=scene)
        again = client.create_layout(auto={**LIGHTING, "seed": 2}, points=HAND, scene=scene)
    local = place(load_scene_file(CORNELL), params_from_spec({**LIGHTING, "seed": 2}), np.array(HAND))
    assert layout.id == again.id and layout.probe_count == again.probe_count == len(local.positions) + len(HAND)
    report = layout.placement
    assert report == local.lighting and report["inserted"] > 0
    assert report["error_after"] < report["error_before"] and len(report["passes"]) >= 2
    assert any("by lighting error" in w for w in layout.warnings)
    geometric = place(load_scene_file(CORNELL), params_from_spec({"max_probes": LIGHTING["max_probes"]}))
    assert geometric.lighting is None and len(geometric.positions) != len(local.positions)


def test_auto_by_lighting_inline_in_a_bake_takes_the_bakes_seed(service, tmp_path):
    with Client(service.url) as client:
        scene = client.upload_scene(CORNELL)
        bake = client.bake(scene, {"auto": LIGHTING}, {**QUALITY, "seed": 5})
        assert bake.wait(progress=False).status.value == "succeeded"
        volume = read_volume(bake.download_volume(tmp_path / "lit.lpv"))
    layout = httpx.get(f"{service.url}/v1/layouts/{bake.state.layout}").json()
    local = place(load_scene_file(CORNELL), params_from_spec({**LIGHTING, "seed": 5}))
    positions = np.asarray(volume.probe_positions, np.float64)
    assert len(positions) == len(local.positions) and layout["placement"] == local.lighting
    distance = cKDTree(local.positions).query(positions)[0]
    assert np.all(distance <= 0.5 * local.cell.max())


def test_the_cli_places_by_lighting_with_placement_error(service, tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "client.cli", "bake", str(CORNELL), "--auto", "--max-probes", "150",
         "--placement-error", "0.001", "--rays", "64", "--bounces", "1", "--url", service.url, "-o", "lit.lpv"],
        cwd=tmp_path, capture_output=True, text=True, timeout=240, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert result.returncode == 0, result.stderr
    assert "placement by lighting: estimated surface error" in result.stderr
    assert 0 < len(read_volume(tmp_path / "lit.lpv").probe_positions) <= 150
    misuse = subprocess.run(
        [sys.executable, "-m", "client.cli", "bake", str(CORNELL), "--spacing", "1", "--placement-error", "0.1",
         "-o", "x.lpv"], cwd=tmp_path, capture_output=True, text=True, timeout=60,
        env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert misuse.returncode == 2 and "--placement-error" in misuse.stderr
