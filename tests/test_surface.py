"""Per-hit albedo: texture coordinates from the files, bilinear lookup with glTF's wrap modes, and the
albedo at a point of a face."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from upload_files import zip_bytes

from worker.loaders import albedo_texture, load_scene, load_scene_file
from worker.scene import MAX_TEXTURE_SIZE, Scene, Texture
from worker.surface import SurfaceAlbedo, barycentrics, texture_lookup

ROOT = Path(__file__).resolve().parent.parent
FEATURES = ROOT / "tests" / "data" / "gltf_features.gltf"
RNG = np.random.default_rng(11)


def _centre(col, row, w, h):
    return [(col + 0.5) / w, (row + 0.5) / h]


def test_lookup_at_texel_centres_returns_the_texel():
    image = RNG.random((3, 5, 3)).astype(np.float32)
    uv = np.array([_centre(c, r, 5, 3) for r in range(3) for c in range(5)])
    np.testing.assert_allclose(texture_lookup(Texture(image), uv), image.reshape(-1, 3), rtol=1e-6)


def test_lookup_halfway_between_texel_centres_is_their_mean():
    image = RNG.random((2, 2, 3)).astype(np.float32)
    out = texture_lookup(Texture(image, "clamp", "clamp"), np.array([[0.5, 0.25]]))
    np.testing.assert_allclose(out[0], (image[0, 0] + image[0, 1]) / 2, rtol=1e-6)


@pytest.mark.parametrize(
    ("mode", "u", "col"),
    [("repeat", 1.25, 0), ("repeat", -0.25, 1), ("clamp", 1.75, 1), ("clamp", -3.0, 0), ("mirror", 1.25, 1),
     ("mirror", 2.25, 0), ("mirror", -0.25, 0)],
)  # fmt: skip
def test_wrap_modes_fold_u_as_gltf_samplers_do(mode, u, col):
    image = np.array([[[1, 0, 0], [0, 1, 0]]], np.float32)  # two texels, one row
    out = texture_lookup(Texture(image, mode, "clamp"), np.array([[u, 0.5]]))
    np.testing.assert_allclose(out[0], image[0, col], atol=1e-6)


def test_barycentrics_rebuild_the_point():
    tri = RNG.normal(size=(50, 3, 3))
    w = RNG.dirichlet([1, 1, 1], size=50)
    points = np.einsum("ij,ijk->ik", w, tri)
    np.testing.assert_allclose(barycentrics(tri, points), w, atol=1e-9)


def test_albedo_texture_is_divided_by_its_mean_and_box_filtered_when_large():
    big = RNG.random((3 * MAX_TEXTURE_SIZE, 2 * MAX_TEXTURE_SIZE, 3))
    tex = albedo_texture(big, "mirror", "clamp")
    assert tex.image.shape == (MAX_TEXTURE_SIZE, round(2 * MAX_TEXTURE_SIZE / 3), 3)
    np.testing.assert_allclose(tex.image.reshape(-1, 3).mean(axis=0), 1.0, rtol=1e-5)
    assert (tex.wrap_s, tex.wrap_t) == ("mirror", "clamp")
    black_red = albedo_texture(np.array([[[0.5, 0, 0], [0.1, 0, 0]]]))
    np.testing.assert_allclose(black_red.image[0], [[5 / 3, 0, 0], [1 / 3, 0, 0]], rtol=1e-6)


def test_gltf_texture_coordinates_carry_the_texture_transform_and_sampler():
    scene = load_scene_file(FEATURES)
    (painted,) = [i for i, m in enumerate(scene.materials) if m.name == "painted"]
    mat = scene.materials[painted]
    assert mat.texture is not None
    tex = scene.textures[mat.texture]
    assert (tex.wrap_s, tex.wrap_t) == ("mirror", "clamp")
    # uv (0,0), (0.25,0), (0,0.5) scaled by (2, 1) then offset by (0.5, 0)
    face = np.flatnonzero(scene.face_material == painted)[0]
    np.testing.assert_allclose(scene.face_uv[face], [[0.5, 0], [1.0, 0], [0.5, 0.5]])


def test_surface_albedo_at_a_corner_is_the_material_albedo_times_the_normalised_texel():
    scene = load_scene_file(FEATURES)
    surface = SurfaceAlbedo.from_scene(scene)
    (painted,) = [i for i, m in enumerate(scene.materials) if m.name == "painted"]
    face = np.flatnonzero(scene.face_material == painted)[0]
    corners = scene.vertices[scene.faces[face]]
    got = surface.albedo(np.array([face, face]), corners[[0, 2]])
    tex = scene.textures[scene.materials[painted].texture]
    expected = scene.materials[painted].albedo * texture_lookup(
        tex, scene.face_uv[face][[0, 2]].astype(float)
    )
    np.testing.assert_allclose(got, expected, rtol=1e-6)
    # an untextured face gets its material's albedo
    (glow,) = np.flatnonzero(scene.face_material != painted)
    np.testing.assert_array_equal(surface.albedo(np.array([glow]), scene.vertices[scene.faces[glow]][:1]),
                                  [scene.materials[scene.face_material[glow]].albedo])  # fmt: skip


def test_surface_albedo_averages_to_the_material_albedo_over_a_unit_uv_square():
    image = RNG.random((8, 8, 3))
    tex = albedo_texture(image)
    verts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    from worker.scene import Material

    scene = Scene(
        verts, np.array([[0, 1, 2], [0, 2, 3]], np.int32), np.zeros(2, np.int32),
        [Material("m", np.array([0.5, 0.25, 0.125]), np.zeros(3), texture=0)],
        textures=[tex], face_uv=np.array([[[0, 0], [1, 0], [1, 1]], [[0, 0], [1, 1], [0, 1]]], np.float32),
    )  # fmt: skip
    surface = SurfaceAlbedo.from_scene(scene)
    g = (np.arange(64) + 0.5) / 64
    x, y = np.meshgrid(g, g)
    pts = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    face = np.where(pts[:, 0] >= pts[:, 1], 0, 1)
    np.testing.assert_allclose(surface.albedo(face, pts).mean(axis=0), [0.5, 0.25, 0.125], rtol=1e-3)


def test_a_scene_without_textures_has_no_surface_lookup():
    assert (
        SurfaceAlbedo.from_scene(
            load_scene_file(ROOT / "examples" / "cornell-box" / "CornellBox-Original.obj")
        )
        is None
    )


def _png(pixels) -> bytes:
    out = io.BytesIO()
    Image.fromarray(np.asarray(pixels, np.uint8), "RGB").save(out, format="PNG")
    return out.getvalue()


def test_obj_map_kd_becomes_a_texture_with_v_flipped_to_gltf_convention():
    obj = b"mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nusemtl wood\nf 1/1 2/2 3/3\n"
    mtl = b"newmtl wood\nKd 0.5 0.5 0.5\nmap_Kd tex/wood.png\n"
    scene = load_scene(
        zip_bytes({"s.obj": obj, "m.mtl": mtl, "tex/wood.png": _png([[[255, 0, 0], [0, 255, 0]]])}), "s.zip"
    )
    (mat,) = scene.materials
    assert mat.texture == 0
    np.testing.assert_allclose(scene.face_uv[0], [[0, 1], [1, 1], [0, 0]])
    np.testing.assert_allclose(mat.albedo, [0.25, 0.25, 0])  # Kd × the texture's mean


def test_obj_textured_faces_without_vt_fall_back_to_the_mean_albedo_with_a_warning():
    obj = b"mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl wood\nf 1 2 3\n"
    mtl = b"newmtl wood\nmap_Kd wood.png\n"
    scene = load_scene(zip_bytes({"s.obj": obj, "m.mtl": mtl, "wood.png": _png([[[255, 0, 0]]])}), "s.zip")
    assert scene.materials[0].texture is None and scene.face_uv is None
    assert any("without texture coordinates" in w for w in scene.warnings)


def test_an_albedo_override_replaces_the_texture():
    scene = load_scene_file(FEATURES, {"materials": {"painted": {"albedo": [0.5, 0.5, 0.5]}}})
    assert all(m.texture is None for m in scene.materials)
    assert scene.face_uv is not None  # still stored; nothing reads it
    np.testing.assert_array_equal([m.albedo for m in scene.materials if m.name == "painted"][0], [0.5] * 3)
