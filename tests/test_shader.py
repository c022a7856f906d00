"""The GLSL chunk's text (uniforms, names, constants, compilation by glslang) and its route; the CPU
sampler's location rule that the chunk reproduces. The chunk's values are checked in a browser:
tests/test_shader_browser.py."""

from __future__ import annotations

import hashlib
import re
import shutil
import subprocess

import numpy as np
import pytest
from conftest import FAST_QUALITY, FLOOR_OBJ, SMALL_GRID, UNIFORM_SKY, wait_for_terminal
from test_sampler import GRID, linear_sh, make_volume

from lightprobes.lookup import WALK_STEPS, locate_by_walk
from lightprobes.sampler import Blend, sample, volume_mesh
from lightprobes.shader import ShaderError, glsl_chunk
from lightprobes.tetmesh import locate
from lightprobes.textures import NAMES

GLSLANG = shutil.which("glslangValidator")
EXPECTED_UNIFORMS = {
    ("highp usampler2D", "lpv_t_mesh_vertices"),
    ("highp usampler2D", "lpv_t_mesh_neighbours"),
    ("highp usampler3D", "lpv_t_mesh_lookup"),
    ("highp sampler2D", "lpv_t_probe_positions"),
    ("highp sampler2D", "lpv_t_probe_data"),
    ("highp sampler2D", "lpv_t_probe_depth"),
    ("float", "lpv_intensity"),
}


def scattered_volume(seed=0, n=40):
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-1, 1, (n, 3)) * [2.0, 1.0, 0.5] + [10.0, 0.0, -3.0]
    return make_volume(pos, linear_sh(pos))


def grid_volume():
    return make_volume(GRID.positions, linear_sh(GRID.positions), grid_shape=GRID.grid_shape)


def test_chunk_declares_exactly_the_six_samplers_named_as_the_textures_and_lpv_intensity():
    text = glsl_chunk(scattered_volume())
    uniforms = set(re.findall(r"^uniform ((?:highp )?\w+) (\w+);", text, re.MULTILINE))
    assert uniforms == EXPECTED_UNIFORMS
    assert {name for _, name in uniforms} - {"lpv_intensity"} == set(NAMES)
    assert text.count("uniform ") == len(EXPECTED_UNIFORMS)


def test_every_name_the_chunk_defines_starts_with_lpv():
    text = glsl_chunk(scattered_volume())
    functions = re.findall(r"^\w+ (\w+)\(", text, re.MULTILINE)
    constants = re.findall(r"^const \w+ (\w+) =", text, re.MULTILINE)
    structs = re.findall(r"^struct (\w+)", text, re.MULTILINE)
    assert "lpv_irradiance" in functions and len(constants) > 5 and structs
    assert all(name.startswith("lpv_") for name in functions + constants + structs), functions + constants + structs
    assert not re.search(r"^\s*#\s*(version|extension)", text, re.MULTILINE)  # the host's first line; none needed


def test_chunk_inlines_the_bake_constants_and_states_its_walk_bound():
    volume = scattered_volume()
    text = glsl_chunk(volume)
    dz, dy, dx = volume.lookup.shape
    assert f"const ivec3 lpv_lookup_dims = ivec3({dx}, {dy}, {dz});" in text
    assert f"const int lpv_walk_steps = {WALK_STEPS};" in text
    assert f"at most lpv_walk_steps = {WALK_STEPS} steps" in text
    lmin = re.search(r"lpv_lookup_min = vec3\(([^)]*)\)", text).group(1)
    # float32-exact literals: they parse back to the float32 bounds the sampler clamps to
    np.testing.assert_array_equal(np.float32([float(v) for v in lmin.split(",")]), np.float32(volume.lookup_min))
    assert glsl_chunk(volume) == text  # deterministic


def test_volume_without_tetrahedra_is_refused_with_the_reason():
    floor = make_volume(np.array([[0, 0, 0], [1, 0, 0], [0, 0, 1], [1, 0, 1.0]]), np.ones((4, 9, 3)))
    with pytest.raises(ShaderError, match="no tetrahedra"):
        glsl_chunk(floor)


@pytest.mark.skipif(GLSLANG is None, reason="glslangValidator (Debian glslang-tools) is not installed")
@pytest.mark.parametrize("version", ["300 es", "330 core"])
@pytest.mark.parametrize("stage", ["vert", "frag"])
@pytest.mark.parametrize("kind", ["scattered", "refined grid"])
def test_chunk_compiles_without_extensions_under_glsl_es_300_and_desktop_330(tmp_path, version, stage, kind):
    head = f"#version {version}\nprecision highp float;\nprecision highp int;\n"
    if stage == "vert":
        main = "in vec3 p; in vec3 n; out vec3 e; void main() { e = lpv_irradiance(p, n); gl_Position = vec4(p, 1.0); }"
    else:
        main = "in vec3 p; in vec3 n; out vec4 o; void main() { o = vec4(lpv_irradiance(p, n), 1.0); }"
    source = tmp_path / f"chunk.{stage}"
    if kind == "refined grid":
        from test_refined_lattice import refined_volume

        volume = refined_volume()[0]
    else:
        volume = scattered_volume()
    source.write_text(head + glsl_chunk(volume) + main + "\n")
    result = subprocess.run([GLSLANG, "-S", stage, str(source)], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "WARNING" not in result.stdout


@pytest.mark.skipif(GLSLANG is None, reason="glslangValidator (Debian glslang-tools) is not installed")
def test_glslang_check_fails_on_a_broken_chunk(tmp_path):
    """The compile test can fail: an undeclared sampler is an error."""
    source = tmp_path / "broken.frag"
    text = glsl_chunk(scattered_volume()).replace("uniform highp sampler2D lpv_t_probe_depth;", "")
    source.write_text("#version 330 core\n" + text + "out vec4 o; void main() { o = vec4(lpv_irradiance(vec3(0.0), vec3(0.0, 1.0, 0.0)), 1.0); }\n")
    result = subprocess.run([GLSLANG, "-S", "frag", str(source)], capture_output=True, text=True, timeout=60)
    assert result.returncode != 0 and "lpv_t_probe_depth" in result.stdout


# --- the location rule the chunk and the sampler share ---------------------------------------------


def test_outside_a_grid_the_sampler_takes_the_nearest_hull_point_as_before():
    volume = grid_volume()
    rng = np.random.default_rng(5)
    q = rng.uniform(-1.5, 3.5, (400, 3))
    s = sample(volume, q, np.tile([0.0, 1.0, 0.0], (len(q), 1)), use_depth=False, blend=Blend.plain())
    pos = volume.probe_positions.astype(np.float64)
    blended = np.einsum("mk,mkj->mj", s.weights, pos[s.probes])
    # the hull is the box [0,2]x[0,1]x[0,1]: its nearest point is the clamp
    np.testing.assert_allclose(blended, np.clip(q, [0, 0, 0], [2, 1, 1]), atol=1e-6)
    tet, weights = locate(volume_mesh(volume), q)
    np.testing.assert_allclose(np.einsum("mk,mkj->mj", weights, pos[volume_mesh(volume).probe_indices(tet)]),
                               blended, atol=1e-6)


def test_sampler_locates_by_the_walk_and_agrees_with_exact_location_inside_the_hull():
    volume = scattered_volume(2)
    mesh = volume_mesh(volume)
    rng = np.random.default_rng(6)
    lo, hi = volume.lookup_min, volume.lookup_max
    q = rng.uniform(lo - 0.5 * (hi - lo), hi + 0.5 * (hi - lo), (2000, 3))
    s = sample(volume, q, np.tile([0.0, 0.0, 1.0], (len(q), 1)), use_depth=False, blend=Blend.plain())
    tet, weights = locate_by_walk(mesh, volume.lookup, lo, hi, q)
    np.testing.assert_array_equal(s.tet, tet)
    np.testing.assert_allclose(s.weights, weights, atol=1e-12)
    assert 0.05 < s.inside.mean() < 0.95
    exact_tet, exact_weights = locate(mesh, q[s.inside])
    pos = volume.probe_positions.astype(np.float64)
    np.testing.assert_allclose(np.einsum("mk,mkj->mj", exact_weights, pos[mesh.probe_indices(exact_tet)]),
                               q[s.inside], atol=1e-6)
    np.testing.assert_allclose(np.einsum("mk,mkj->mj", s.weights[s.inside], pos[s.probes[s.inside]]),
                               q[s.inside], atol=1e-6)
    # outside, the weights are a point on the hull: at least one is zero
    assert np.all((s.weights[~s.inside] == 0).any(axis=1))


# --- the route ---------------------------------------------------------------------------------------


def finished_bake(client, layout=SMALL_GRID) -> str:
    scene = client.post("/v1/scenes", files={"file": ("floor.obj", FLOOR_OBJ)}, data={"settings": UNIFORM_SKY})
    assert scene.status_code == 201, scene.text
    bake = client.post("/v1/bakes", json={"scene": scene.json()["id"], "layout": layout, "quality": FAST_QUALITY})
    assert bake.status_code == 202, bake.text
    bake_id = bake.json()["id"]
    assert wait_for_terminal(client, bake_id, timeout=120.0)["status"] == "succeeded"
    return bake_id


def test_shader_route_serves_the_chunk_as_text_with_an_etag_and_304(client):
    from lightprobes.volume import read_volume

    bake_id = finished_bake(client)
    response = client.get(f"/v1/bakes/{bake_id}/shader")
    assert response.status_code == 200
    assert response.headers["content-type"].startswith("text/plain")
    data = client.get(f"/v1/bakes/{bake_id}/volume").content
    expected = glsl_chunk(read_volume(data), source=f"volume sha256 {hashlib.sha256(data).hexdigest()}")
    assert response.text == expected
    etag = response.headers["etag"]
    assert etag.startswith('"') and etag.endswith('"')
    again = client.get(f"/v1/bakes/{bake_id}/shader", headers={"If-None-Match": etag})
    assert again.status_code == 304 and again.headers["etag"] == etag
    assert client.get(f"/v1/bakes/{bake_id}/shader", headers={"If-None-Match": '"other"'}).status_code == 200


def test_shader_route_refuses_a_flat_volume_and_an_unknown_bake(client):
    flat = {"points": [[-0.5, 0.3, -0.5], [0.5, 0.3, -0.5], [-0.5, 0.3, 0.5], [0.5, 0.3, 0.5]]}
    bake_id = finished_bake(client, flat)
    response = client.get(f"/v1/bakes/{bake_id}/shader")
    assert response.status_code == 409
    assert response.headers["content-type"] == "application/problem+json"
    assert "no tetrahedra" in response.json()["detail"]
    assert client.get("/v1/bakes/bk_0000000000000000/shader").status_code == 404


def test_the_chunk_has_a_twin_for_every_shaping_the_default_blend_uses():
    """lightprobes.shader mirrors sampler.sample with DEFAULT_BLEND: a shaping that the chunk does not
    implement must not become the default without its GLSL twin (docs/shader.md §4)."""
    from lightprobes.sampler import DEFAULT_BLEND

    assert not DEFAULT_BLEND.backface, "the chunk has no backface weight"
    assert DEFAULT_BLEND.crush == 0.0, "the chunk has no crush"
    assert DEFAULT_BLEND.chebyshev_power == 1.0, "the chunk's Chebyshev bound is not raised to a power"
    assert DEFAULT_BLEND.depth_filter == "bilinear", "the chunk filters depth bilinearly"


def test_the_chunk_inlines_the_default_blend_normal_bias_and_its_lattice_choice():
    import json

    from lightprobes.sampler import DEFAULT_BLEND, volume_spacing

    def bias(text: str) -> float:
        return float(re.search(r"lpv_normal_bias = ([^;]*);", text).group(1))

    volume = grid_volume()
    text = glsl_chunk(volume)
    assert "const bool lpv_has_grid = false;" in text
    assert bias(text) == pytest.approx(DEFAULT_BLEND.normal_bias * volume_spacing(volume), rel=1e-6)
    volume.metadata["layout_grid"] = json.dumps({"min": [0, 0, 0], "max": [2, 1, 1], "resolution": [4, 2, 2]})
    text = glsl_chunk(volume)
    # the lattice is the sampler's option, off in DEFAULT_BLEND (docs/interpolation.md §7 has why)
    assert ("const bool lpv_has_grid = true;" in text) == DEFAULT_BLEND.lattice
    assert bias(text) == pytest.approx(DEFAULT_BLEND.normal_bias * volume_spacing(volume), rel=1e-6)
    # bands 1 and 2 of the blend scaled as the sampler scales them, on either path
    gain = float(re.search(r"lpv_directional_gain = ([^;]*);", text).group(1))
    assert gain == pytest.approx(DEFAULT_BLEND.directional_gain, rel=1e-7) and gain < 1
    assert "c[i] *= lpv_directional_gain" in text
