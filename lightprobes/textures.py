"""GPU-ready textures of a volume, named as meep's shader binds them (DESIGN §4, docs/volume-format.md).

Every texture is raw little-endian texel data, rows of at most ``MAX_WIDTH`` texels, x fastest, then
y, then z: the byte order of a three.js ``DataTexture``/``Data3DTexture`` and of ``glTexImage2D/3D``.
A shader reads texel (x, y) of a texture with ``texelFetch``; the packing of each is documented by the
``*_texel`` functions below, which the tests hold to the bytes.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from .volume import FLAG_VALID, NO_NEIGHBOUR, Volume

MAX_WIDTH = 4096  # the smallest max texture size that WebGL2 guarantees on every device
PROBE_DATA_TEXELS = 9  # one RGB(A) texel per SH coefficient
#: Probes per row of the probe data textures: 455 × 9 = 4095 texels, so a probe never spans rows.
PROBES_PER_ROW = MAX_WIDTH // PROBE_DATA_TEXELS
HALF_MAX = float(np.finfo(np.float16).max)  # 65504

NAMES = (
    "lpv_t_mesh_vertices",
    "lpv_t_mesh_neighbours",
    "lpv_t_mesh_lookup",
    "lpv_t_probe_positions",
    "lpv_t_probe_data",
    "lpv_t_probe_depth",
)
#: The half-float copy of ``lpv_t_probe_data`` (RGBA16F) for GPUs without float32 filtering.
HALF_NAME = "lpv_t_probe_data_half"

_COMPONENTS = {"RedIntegerFormat": 1, "RGFormat": 2, "RGBAFormat": 4, "RGBAIntegerFormat": 4}
_DTYPES = {"UnsignedIntType": np.dtype("<u4"), "FloatType": np.dtype("<f4"), "HalfFloatType": np.dtype("<f2")}


@dataclass(frozen=True)
class Texture:
    """One texture: ``width × height × depth`` texels (depth 1 for 2D) of ``format``/``type``.

    format : three.js format ("RGBAIntegerFormat", "RedIntegerFormat", "RGBAFormat", "RGFormat")
    type   : three.js type ("UnsignedIntType", "FloatType", "HalfFloatType")
    data   : bytes, little-endian, x fastest, then y, then z; exactly width·height·depth texels
    """

    name: str
    width: int
    height: int
    depth: int
    format: str
    type: str
    data: bytes

    @property
    def components(self) -> int:
        return _COMPONENTS[self.format]

    def array(self) -> np.ndarray:
        """The texels as numpy, shape (depth, height, width, components) (a read-only view of data)."""
        shape = (self.depth, self.height, self.width, self.components)
        return np.frombuffer(self.data, dtype=_DTYPES[self.type]).reshape(shape)

    def manifest(self) -> dict:
        """{name, width, height, depth, format, type, byte_length, sha256 (hex of data)}."""
        return {
            "name": self.name,
            "width": self.width,
            "height": self.height,
            "depth": self.depth,
            "format": self.format,
            "type": self.type,
            "byte_length": len(self.data),
            "sha256": hashlib.sha256(self.data).hexdigest(),
        }


def row_layout(count: int, per_row: int = MAX_WIDTH) -> tuple[int, int]:
    """(width, height) of a 2D texture holding ``count`` items, ``per_row`` to a row; at least 1×1."""
    width = max(1, min(count, per_row))
    return width, max(1, -(-count // width))


def _texture(name: str, texels: np.ndarray, width: int, height: int, fmt: str, typ: str, fill=0) -> Texture:
    """Pad a (count, components) array to width × height texels and wrap it."""
    comps = texels.shape[1]
    out = np.full((width * height, comps), fill, dtype=_DTYPES[typ])
    out[: len(texels)] = texels
    return Texture(name, width, height, 1, fmt, typ, out.tobytes())


def mesh_texel(tet: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Texel (x, y) of tetrahedron ``tet`` in the mesh textures: x = t mod width, y = t div width."""
    return tet % width, tet // width


def probe_texel(probe: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Texel (x, y) of a probe in ``lpv_t_probe_positions``: x = p mod width, y = p div width."""
    return probe % width, probe // width


def probe_data_texel(probe: np.ndarray, coefficient: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Texel (x, y) of SH coefficient i of a probe: x = 9 (p mod 455) + i, y = p div 455."""
    return PROBE_DATA_TEXELS * (probe % PROBES_PER_ROW) + coefficient, probe // PROBES_PER_ROW


def depth_tile(probe: np.ndarray, resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """Texel (x0, y0) of the corner of a probe's R×R depth tile: with k = 4096 div R tiles to a row,
    x0 = R (p mod k), y0 = R (p div k); octahedral texel (u, v) of the tile is atlas texel
    (x0 + u, y0 + v). The atlas is min(N, k)·R texels wide and ceil(N / k)·R high."""
    per_row = MAX_WIDTH // resolution
    return resolution * (probe % per_row), resolution * (probe // per_row)


def depth_atlas_size(probes: int, resolution: int) -> tuple[int, int]:
    """(width, height) in texels of ``lpv_t_probe_depth`` for ``probes`` tiles of R×R (`depth_tile`)."""
    tiles_x, tiles_y = row_layout(probes, MAX_WIDTH // resolution)
    return tiles_x * resolution, tiles_y * resolution


def depth_atlas_max_probes(resolution: int) -> int:
    """The most probes whose depth atlas stays within MAX_WIDTH texels in height too, (4096 div R)²:
    116,281 at R = 12, 65,536 at R = 16, 4,096 at R = 64. Every other texture holds far more."""
    return (MAX_WIDTH // resolution) ** 2


def lattice_node_texels(volume: Volume) -> np.ndarray:
    """The texels of ``lpv_t_probe_positions`` past its probes (M, 4) float32: a refined grid's fine
    lattice (`lightprobes.sampler.LatticeNodes`), four nodes a texel in its order (x fastest), each the
    probe there, or −1 where the node is the grid's trilinear value (−2 where such a node is the centre
    of a cell read on the fine lattice); none (0, 4) for any other volume."""
    from .sampler import lattice_nodes, layout_grid

    nodes = lattice_nodes(volume) if layout_grid(volume) is not None else None
    if nodes is None:
        return np.zeros((0, 4), np.float32)
    probe = nodes.probe.astype(np.float64)  # float32 holds every index below 2^24 exactly
    centres = probe[1::2, 1::2, 1::2]
    centres[(centres < 0) & nodes.fine] = -2.0
    flat = probe.ravel()
    out = np.full(-(-len(flat) // 4) * 4, -1.0)
    out[: len(flat)] = flat
    return out.reshape(-1, 4).astype(np.float32)


def volume_textures(volume: Volume, half_float: bool = True) -> dict[str, Texture]:
    """The six textures of DESIGN §4 (and, with ``half_float``, ``lpv_t_probe_data_half``), by name.

    lpv_t_mesh_vertices   : RGBA u32, one texel per tet (tet_vertices), rows of 4096
    lpv_t_mesh_neighbours : RGBA u32, one texel per tet (tet_neighbours, 0xFFFFFFFF on the hull)
    lpv_t_mesh_lookup     : 3D, Dx × Dy × Dz, R u32 (lookup)
    lpv_t_probe_positions : RGBA f32, one texel per probe (x, y, z, 1 if valid else 0), rows of 4096;
                            for a refined grid, its fine lattice after them (`lattice_node_texels`)
    lpv_t_probe_data      : RGBA f32, 9 texels per probe (coefficient i: r, g, b, 0), 455 probes a row
    lpv_t_probe_depth     : RG f32 atlas of R×R octahedral tiles (mean, mean²), 4096 div R tiles a row
    lpv_t_probe_data_half : as lpv_t_probe_data in RGBA16F; values beyond ±65504 saturate there
    Padding texels (past the last item of the last row) are 0, or 0xFFFFFFFF in the mesh textures.
    """
    volume.validate()
    n, t = volume.probe_count, volume.tet_count
    textures = {}

    width, height = row_layout(t)
    for name, tensor in (
        ("lpv_t_mesh_vertices", volume.tet_vertices),
        ("lpv_t_mesh_neighbours", volume.tet_neighbours),
    ):
        textures[name] = _texture(
            name, tensor, width, height, "RGBAIntegerFormat", "UnsignedIntType", NO_NEIGHBOUR
        )

    dz, dy, dx = volume.lookup.shape
    textures["lpv_t_mesh_lookup"] = Texture(
        "lpv_t_mesh_lookup",
        dx,
        dy,
        dz,
        "RedIntegerFormat",
        "UnsignedIntType",
        np.ascontiguousarray(volume.lookup, dtype="<u4").tobytes(),
    )

    nodes = lattice_node_texels(volume)
    width, height = row_layout(n + len(nodes))
    # w = 1 for a valid probe, 0 for an invalid one: the GLSL chunk's lattice path gives those no weight
    valid = (np.asarray(volume.probe_flags) & FLAG_VALID) != 0
    positions = np.concatenate([volume.probe_positions, valid[:, None].astype(np.float32)], axis=1)
    positions = np.concatenate([positions, nodes], axis=0)
    textures["lpv_t_probe_positions"] = _texture(
        "lpv_t_probe_positions", positions, width, height, "RGBAFormat", "FloatType"
    )

    width, height = row_layout(n, PROBES_PER_ROW)
    width *= PROBE_DATA_TEXELS
    sh = np.concatenate([volume.probe_sh, np.zeros((n, PROBE_DATA_TEXELS, 1), np.float32)], axis=2).reshape(
        -1, 4
    )
    textures["lpv_t_probe_data"] = _texture("lpv_t_probe_data", sh, width, height, "RGBAFormat", "FloatType")
    if half_float:
        half = np.clip(sh, -HALF_MAX, HALF_MAX)
        textures[HALF_NAME] = _texture(HALF_NAME, half, width, height, "RGBAFormat", "HalfFloatType")

    r = volume.depth_resolution
    if r > MAX_WIDTH:
        raise ValueError(f"probe_depth: resolution {r} exceeds the texture width limit {MAX_WIDTH}")
    width, height = depth_atlas_size(n, r)
    tiles_x, tiles_y = width // r, height // r
    # atlas (tile row, v, tile column, u), seen as (tile row, tile column, v, u): probe_depth[p, v, u]
    # lands on atlas texel (x0 + u, y0 + v) of depth_tile(p). Filled in place, one copy and its bytes:
    # the atlas is the largest texture (115 MiB at 100k probes, R = 12).
    atlas = np.zeros((tiles_y, r, tiles_x, r, 2), _DTYPES["FloatType"])
    tiles = atlas.transpose(0, 2, 1, 3, 4)
    depth = np.asarray(volume.probe_depth)
    full = n // tiles_x
    tiles[:full] = depth[: full * tiles_x].reshape(full, tiles_x, r, r, 2)
    if full < tiles_y:  # the last, partly filled tile row
        tiles[full, : n - full * tiles_x] = depth[full * tiles_x :]
    textures["lpv_t_probe_depth"] = Texture(
        "lpv_t_probe_depth", width, height, 1, "RGFormat", "FloatType", atlas.tobytes()
    )
    return textures
