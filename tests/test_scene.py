"""Scene serialisation: deterministic bytes, exact round trips, refusal of foreign bytes."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from worker.loaders import load_scene_file
from worker.scene import DirectionalLight, PointLight, Scene, SceneError, Sky, SpotLight

ROOT = Path(__file__).resolve().parent.parent
FEATURES = ROOT / "tests" / "data" / "gltf_features.gltf"


def _scene_with_everything() -> Scene:
    scene = load_scene_file(FEATURES)
    scene.lights.append(DirectionalLight(np.array([0.0, -0.6, 0.8]), np.array([1.0, 2.0, 3.0]), 0.53))
    rng = np.random.default_rng(3)
    scene.sky = Sky("equirect", image=rng.random((4, 8, 3)).astype(np.float32), scale=2.5)
    scene.warnings.append("a note")
    return scene


def _assert_same(a: Scene, b: Scene) -> None:
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)
    np.testing.assert_array_equal(a.face_material, b.face_material)
    assert a.vertices.dtype == np.float64 and a.faces.dtype == np.int32 and a.face_material.dtype == np.int32
    assert [m.name for m in a.materials] == [m.name for m in b.materials]
    for ma, mb in zip(a.materials, b.materials, strict=True):
        np.testing.assert_array_equal(ma.albedo, mb.albedo)
        np.testing.assert_array_equal(ma.emission, mb.emission)
        assert ma.double_sided == mb.double_sided
    assert [type(x) for x in a.lights] == [type(x) for x in b.lights]
    for la, lb in zip(a.lights, b.lights, strict=True):
        for name, value in vars(la).items():
            np.testing.assert_array_equal(value, getattr(lb, name))
    assert a.sky.type == b.sky.type and a.sky.scale == b.sky.scale
    np.testing.assert_array_equal(a.sky.image, b.sky.image)
    assert a.warnings == b.warnings
    assert [m.texture for m in a.materials] == [m.texture for m in b.materials]
    assert len(a.textures) == len(b.textures) >= 1
    for ta, tb in zip(a.textures, b.textures, strict=True):
        np.testing.assert_array_equal(ta.image, tb.image)
        assert (ta.wrap_s, ta.wrap_t) == (tb.wrap_s, tb.wrap_t)
    np.testing.assert_array_equal(a.face_uv, b.face_uv)


def test_scene_bytes_round_trip_every_field_exactly():
    scene = _scene_with_everything()
    assert {type(x) for x in scene.lights} == {PointLight, SpotLight, DirectionalLight}
    back = Scene.from_bytes(scene.to_bytes())
    _assert_same(scene, back)
    assert back.to_bytes() == scene.to_bytes()


def test_scene_bytes_are_the_same_in_another_process():
    code = (
        "from worker.loaders import load_scene_file; import sys;"
        f"sys.stdout.write(load_scene_file({str(FEATURES)!r}).sha256)"
    )
    other = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert other.stdout == load_scene_file(FEATURES).sha256


def test_scene_sha256_changes_with_any_material_value():
    scene = load_scene_file(FEATURES)
    before = scene.sha256
    scene.materials[0].albedo = scene.materials[0].albedo + np.array([0.0, 0.0, 1e-15])
    assert scene.sha256 != before


def test_scene_bounds_and_triangle_count_describe_the_used_vertices():
    scene = load_scene_file(FEATURES)
    assert scene.triangle_count == 2
    np.testing.assert_allclose(scene.bounds, [[1, 0, -3], [5, 5, 3]], atol=1e-12)


@pytest.mark.parametrize("data", [b"", b"not a scene at all", b"\x08\x00\x00\x00\x00\x00\x00\x00{}      "])
def test_scene_from_foreign_bytes_is_refused(data):
    with pytest.raises(SceneError) as err:
        Scene.from_bytes(data)
    assert err.value.field == "scene"
