"""GPU textures: unpacking the bytes by the rules in docs/volume-format.md gives back the volume."""

import hashlib

import numpy as np
import pytest
from lpv_factory import random_volume, tiny_volume

from lightprobes import textures as tx
from lightprobes.volume import VolumeFormatError

NAMES = {
    "lpv_t_mesh_vertices",
    "lpv_t_mesh_neighbours",
    "lpv_t_mesh_lookup",
    "lpv_t_probe_positions",
    "lpv_t_probe_data",
    "lpv_t_probe_depth",
}


@pytest.fixture(scope="module")
def big():
    # Enough probes and tets to need several rows everywhere (455 probes, 4096 tets, 341 tiles per row).
    v = random_volume(n_probes=1000, n_tets=9000, depth_resolution=12, lookup_shape=(3, 5, 7), seed=4)
    return v, tx.volume_textures(v)


def texels(texture, dtype, components):
    """Raw bytes -> (height, width, components) by the documented byte order (x fastest)."""
    assert texture.depth == 1
    return np.frombuffer(texture.data, dtype=dtype).reshape(texture.height, texture.width, components)


def test_the_six_meep_names_and_the_half_float_copy_are_produced(big):
    _, textures = big
    assert set(textures) == NAMES | {"lpv_t_probe_data_half"}
    assert set(tx.volume_textures(tiny_volume(), half_float=False)) == NAMES
    for name, t in textures.items():
        assert t.name == name and t.width <= 4096


def test_manifest_describes_the_bytes(big):
    _, textures = big
    for t in textures.values():
        m = t.manifest()
        assert (
            m["byte_length"]
            == len(t.data)
            == t.width * t.height * t.depth * t.components * (2 if m["type"] == "HalfFloatType" else 4)
        )
        assert m["sha256"] == hashlib.sha256(t.data).hexdigest()
        assert {k: m[k] for k in ("name", "width", "height", "depth", "format", "type")} == {
            "name": t.name,
            "width": t.width,
            "height": t.height,
            "depth": t.depth,
            "format": t.format,
            "type": t.type,
        }


def test_mesh_textures_hold_one_rgba_u32_texel_per_tet_in_rows_of_4096(big):
    v, textures = big
    for name, tensor in (
        ("lpv_t_mesh_vertices", v.tet_vertices),
        ("lpv_t_mesh_neighbours", v.tet_neighbours),
    ):
        t = textures[name]
        assert (t.format, t.type, t.width, t.height) == ("RGBAIntegerFormat", "UnsignedIntType", 4096, 3)
        grid = texels(t, "<u4", 4)
        tet = np.arange(v.tet_count)
        np.testing.assert_array_equal(grid[tet // 4096, tet % 4096], tensor)
        # Padding past the last tet marks "no tet".
        assert np.all(grid.reshape(-1, 4)[v.tet_count :] == 0xFFFFFFFF)


def test_lookup_texture_is_3d_red_u32_with_x_fastest(big):
    v, textures = big
    t = textures["lpv_t_mesh_lookup"]
    assert (t.format, t.type) == ("RedIntegerFormat", "UnsignedIntType")
    assert (t.width, t.height, t.depth) == (7, 5, 3)
    flat = np.frombuffer(t.data, "<u4")
    for z, y, x in [(0, 0, 0), (2, 4, 6), (1, 3, 2)]:
        assert flat[x + 7 * (y + 5 * z)] == v.lookup[z, y, x]


def test_probe_positions_are_rgba_float_with_w_one_for_valid_probes_and_zero_for_invalid(big):
    v, textures = big
    t = textures["lpv_t_probe_positions"]
    assert (t.format, t.type, t.width, t.height) == ("RGBAFormat", "FloatType", 1000, 1)
    grid = texels(t, "<f4", 4)
    np.testing.assert_array_equal(grid[0, :, :3], v.probe_positions)
    valid = (v.probe_flags & 1) != 0
    assert valid.any() and not valid.all()
    np.testing.assert_array_equal(grid[0, :, 3], np.where(valid, 1.0, 0.0))


def test_probe_data_holds_nine_rgba_texels_per_probe_455_probes_to_a_row(big):
    v, textures = big
    t = textures["lpv_t_probe_data"]
    assert (t.format, t.type, t.width, t.height) == ("RGBAFormat", "FloatType", 4095, 3)
    grid = texels(t, "<f4", 4)
    p = np.arange(v.probe_count)[:, None]
    i = np.arange(9)[None, :]
    unpacked = grid[p // 455, 9 * (p % 455) + i]  # (N, 9, 4)
    np.testing.assert_array_equal(unpacked[..., :3], v.probe_sh)
    np.testing.assert_array_equal(unpacked[..., 3], 0.0)


def test_half_float_probe_data_rounds_to_nearest_half_and_saturates():
    v = tiny_volume()
    v.probe_sh[1, 0, 0] = 1e6
    v.probe_sh[2, 3, 2] = -7e4
    t = tx.volume_textures(v)["lpv_t_probe_data_half"]
    assert (t.format, t.type) == ("RGBAFormat", "HalfFloatType")
    grid = texels(t, "<f2", 4)
    unpacked = grid[0].reshape(4, 9, 4)[..., :3].astype(np.float32)
    with np.errstate(over="ignore"):  # the two out-of-range values are set below
        expected = v.probe_sh.astype(np.float16).astype(np.float32)
    expected[1, 0, 0], expected[2, 3, 2] = 65504.0, -65504.0
    np.testing.assert_array_equal(unpacked, expected)
    assert np.all(np.isfinite(unpacked))


def test_depth_atlas_places_each_probe_tile_by_the_documented_rule(big):
    v, textures = big
    t = textures["lpv_t_probe_depth"]
    r = 12
    per_row = 4096 // r  # 341
    assert (t.format, t.type) == ("RGFormat", "FloatType")
    assert (t.width, t.height) == (per_row * r, 3 * r)
    grid = texels(t, "<f4", 2)
    for p in [0, 1, 340, 341, 500, 999]:
        x0, y0 = r * (p % per_row), r * (p // per_row)
        # Tile texel (u, v) is probe_depth[p, v, u], the octahedral [v][u] order.
        np.testing.assert_array_equal(grid[y0 : y0 + r, x0 : x0 + r], v.probe_depth[p])


def test_packing_helpers_agree_with_the_bytes(big):
    v, textures = big
    p = np.arange(v.probe_count)
    x, y = tx.probe_data_texel(p, 4)
    np.testing.assert_array_equal(textures["lpv_t_probe_data"].array()[0, y, x, :3], v.probe_sh[:, 4])
    x, y = tx.mesh_texel(np.arange(v.tet_count), 4096)
    np.testing.assert_array_equal(textures["lpv_t_mesh_vertices"].array()[0, y, x], v.tet_vertices)
    x0, y0 = tx.depth_tile(p, 12)
    np.testing.assert_array_equal(
        textures["lpv_t_probe_depth"].array()[0, y0 + 5, x0 + 7], v.probe_depth[:, 5, 7]
    )


def test_a_volume_with_no_tets_gives_one_padding_texel():
    v = tiny_volume()
    v.tet_vertices = np.zeros((0, 4), np.uint32)
    v.tet_neighbours = np.zeros((0, 4), np.uint32)
    v.lookup[:] = 0xFFFFFFFF
    t = tx.volume_textures(v)["lpv_t_mesh_vertices"]
    assert (t.width, t.height) == (1, 1)
    np.testing.assert_array_equal(np.frombuffer(t.data, "<u4"), [0xFFFFFFFF] * 4)


def test_an_invalid_volume_is_refused_before_packing():
    v = tiny_volume()
    v.probe_positions[0, 0] = np.nan
    with pytest.raises(VolumeFormatError, match="probe_positions"):
        tx.volume_textures(v)


def test_depth_atlas_of_whole_tile_rows_and_the_most_probes_4096_rows_hold():
    r = 64  # 64 tiles to a row: 128 probes fill exactly two rows
    v = random_volume(n_probes=128, n_tets=10, depth_resolution=r, lookup_shape=(1, 1, 1), seed=5)
    t = tx.volume_textures(v, half_float=False)["lpv_t_probe_depth"]
    assert (t.width, t.height) == tx.depth_atlas_size(128, r) == (4096, 2 * r)
    grid = texels(t, "<f4", 2)
    for p in (0, 63, 64, 127):
        x0, y0 = r * (p % 64), r * (p // 64)
        np.testing.assert_array_equal(grid[y0 : y0 + r, x0 : x0 + r], v.probe_depth[p])
    for res in (1, 12, 16, 64):
        most = tx.depth_atlas_max_probes(res)
        assert tx.depth_atlas_size(most, res)[1] <= 4096 < tx.depth_atlas_size(most + 1, res)[1]
    assert tx.depth_atlas_max_probes(12) == 341 * 341
