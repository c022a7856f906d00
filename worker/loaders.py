"""Scene files → `Scene`: glTF 2.0 (.glb, .gltf), OBJ (+MTL), PLY, or a .zip holding one of them.

glTF is read from its JSON and buffers here, not through trimesh: trimesh rounds baseColorFactor to
8 bits and drops `KHR_materials_emissive_strength` and `KHR_lights_punctual`. OBJ has its own small
parser too: trimesh 5.2 misplaces relative (negative) face indices across materials. PLY (no
materials) goes through trimesh.

Materials are diffuse: albedo = baseColorFactor × mean of the baseColorTexture (metallic and
roughness are ignored), emission = emissiveFactor × mean of the emissiveTexture × emissive strength;
texture means are taken after sRGB decoding. OBJ: albedo = Kd (× mean of map_Kd), emission = Ke;
OBJ and PLY surfaces are two-sided except OBJ emitters, which emit from their front face only.
A surface with no material (bare OBJ, PLY, glTF primitive without one) gets `DEFAULT_ALBEDO`.
Albedo is clamped to `ALBEDO_MAX`. glTF light intensities (lux, candela) are taken one to one as
W/m² and W/sr (DESIGN §2). Albedo textures (baseColorTexture with TEXCOORD_n, KHR_texture_transform
and the sampler's wrap modes; map_Kd with vt) also travel in the scene, box-filtered to
`MAX_TEXTURE_SIZE`, for per-hit lookup (`worker.surface`); the material's albedo stays their mean.
Limits that keep the tracer's arithmetic finite: `MAX_COORDINATE`, `MAX_UV`, `MAX_RADIOMETRIC`.

Nothing outside the upload is read: glTF buffers and images must be `data:` URIs, or, inside a .zip,
relative paths to files of the zip. Triangles of zero area are dropped with a warning that counts them.
"""

from __future__ import annotations

import base64
import binascii
import io
import json
import math
import posixpath
import struct
import urllib.parse
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from worker.scene import (
    ALBEDO_MAX,
    DEFAULT_ALBEDO,
    MAX_COORDINATE,
    MAX_TEXTURE_SIZE,
    DirectionalLight,
    Material,
    PointLight,
    Scene,
    SceneError,
    SpotLight,
    Texture,
)
from worker.settings import (
    apply_settings,
    check_colour,
    check_cones,
    check_number,
    check_product,
    check_vector,
    parse_settings,
)

SCENE_SUFFIXES = (".glb", ".gltf", ".obj", ".ply")
#: glTF extensions a file may list in `extensionsRequired`: those whose meaning survives the
#: diffuse, mean-texture model (texture transforms and webp sources do not change a texture's mean).
SUPPORTED_REQUIRED_EXTENSIONS = (
    "KHR_lights_punctual",
    "KHR_materials_emissive_strength",
    "KHR_mesh_quantization",
    "KHR_texture_transform",
    "EXT_texture_webp",
)
#: A triangle counts as zero-area when twice its area is below this fraction of the squared scene
#: diagonal: its sides are then under ~1e-7 of the scene, finer than float32 resolves after centring.
DEGENERATE_AREA_REL = 1e-14
#: Largest accessor read (a sparse or view-less accessor would otherwise allocate whatever `count` says).
MAX_ACCESSOR_COUNT = 1 << 27
#: Texture coordinates are stored as float32: within ±MAX_UV a 256-texel texture keeps sub-texel precision.
MAX_UV = 1e4
#: Refuse zips that unpack to more than this (the upload limit is on the compressed size).
MAX_UNZIPPED_BYTES = 1 << 30

Resolver = Callable[[str], "bytes | None"]


@dataclass
class _Parts:
    """What a format reader produces, before validation and clean-up."""

    vertices: list[np.ndarray] = field(default_factory=list)  # float64 (k, 3) blocks
    faces: list[np.ndarray] = field(default_factory=list)  # int64 (m, 3) blocks, indices into all vertices
    face_material: list[np.ndarray] = field(default_factory=list)  # int64 (m,) blocks
    materials: list[Material] = field(default_factory=list)
    lights: list = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    vertex_count: int = 0
    textures: list[Texture] = field(default_factory=list)
    uv: list[np.ndarray] = field(default_factory=list)  # float64 (m, 3, 2) blocks, zeros where unused
    uv_missing: set[int] = field(default_factory=set)  # textured materials with faces that lack UVs

    def add(self, vertices: np.ndarray, faces: np.ndarray, material, uv: np.ndarray | None = None) -> None:
        self.vertices.append(vertices)
        self.faces.append(faces + self.vertex_count)
        self.face_material.append(np.broadcast_to(np.asarray(material, dtype=np.int64), (len(faces),)))
        self.uv.append(np.zeros((len(faces), 3, 2)) if uv is None else uv)
        self.vertex_count += len(vertices)


def default_material(name: str = "default") -> Material:
    return Material(name, np.full(3, DEFAULT_ALBEDO), np.zeros(3), double_sided=True)


# --- entry points -------------------------------------------------------------------------------------


def load_scene(data: bytes, filename: str, settings: dict | None = None) -> Scene:
    """Read a scene upload. `filename` picks the format by its suffix (.glb .gltf .obj .ply .zip).

    A .zip holds exactly one scene file plus what it refers to (MTL, textures, glTF buffers) and the
    files `settings` names (an equirect sky's .hdr). Raises SceneError(field, reason).
    """
    suffix = Path(filename).suffix.lower()
    if suffix == ".zip":
        upload = _ZipUpload(data)
        name = upload.scene_file()
        return _load(
            upload.read(name), name, upload.resolver(posixpath.dirname(name)), upload.resolver(""), settings
        )
    return _load(data, filename, None, None, settings)


def load_scene_file(path: str | Path, settings: dict | None = None) -> Scene:
    """Read a scene from disk; files it refers to (MTL, textures, sky images) are looked up beside it."""
    path = Path(path)
    data = path.read_bytes()
    if path.suffix.lower() == ".zip":
        return load_scene(data, path.name, settings)
    resolver = _directory_resolver(path.parent)
    return _load(data, path.name, resolver, resolver, settings)


def _load(data: bytes, name: str, resolve: Resolver | None, resources: Resolver | None, settings) -> Scene:
    parsed = parse_settings(settings, resources)
    try:
        parts = _read(data, name, resolve)
    except SceneError:
        raise
    except (AttributeError, TypeError, KeyError, IndexError, ValueError) as exc:
        # a JSON value of the wrong kind where a reader expects an object, a list or a number
        raise SceneError(
            "file", f"malformed {Path(name).suffix[1:]} file ({type(exc).__name__}: {exc})"
        ) from exc
    scene = _finish(parts)
    apply_settings(scene, parsed)
    return scene


def _read(data: bytes, name: str, resolve: Resolver | None) -> _Parts:
    suffix = Path(name).suffix.lower()
    if suffix == ".glb":
        gltf, binary = _split_glb(data)
        return _read_gltf(gltf, binary, resolve)
    if suffix == ".gltf":
        return _read_gltf(_parse_json(data, "file"), None, resolve)
    if suffix == ".obj":
        return _read_obj(data, Path(name).name, resolve)
    if suffix == ".ply":
        return _read_ply(data)
    raise SceneError(
        "file", f"unsupported file type {suffix or name!r}: expected .glb, .gltf, .obj, .ply or .zip"
    )


def _finish(parts: _Parts) -> Scene:
    """Check and clean what a reader produced: finite vertices, no zero-area faces, used parts only."""
    warnings = list(parts.warnings)
    if not parts.faces:
        raise SceneError("file", "the scene has no triangles")
    vertices = np.concatenate(parts.vertices) if parts.vertices else np.zeros((0, 3))
    faces = np.concatenate(parts.faces).astype(np.int64)
    face_material = np.concatenate(parts.face_material).astype(np.int64)
    if len(faces) == 0:
        raise SceneError("file", "the scene has no triangles")
    bad = ~np.isfinite(vertices).all(axis=1)
    if bad.any():
        raise SceneError("file", f"vertex {int(np.flatnonzero(bad)[0])} is not finite")
    far = (np.abs(vertices) > MAX_COORDINATE).any(axis=1)
    if far.any():
        raise SceneError("file", f"vertex {int(np.flatnonzero(far)[0])} lies beyond ±{MAX_COORDINATE:g}")
    tri = vertices[faces]
    used = vertices[np.unique(faces)]
    diagonal = float(np.linalg.norm(used.max(axis=0) - used.min(axis=0)))
    twice_area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    keep = twice_area > DEGENERATE_AREA_REL * diagonal * diagonal
    dropped = int(len(faces) - keep.sum())
    if dropped == len(faces):
        raise SceneError(
            "file", f"the scene has no triangles of non-zero area (all {dropped} are degenerate)"
        )
    uv = np.concatenate(parts.uv)
    if dropped:
        warnings.append(f"dropped {dropped} zero-area triangle{'s' if dropped > 1 else ''}")
        faces, face_material, uv = faces[keep], face_material[keep], uv[keep]
    # keep only the vertices, materials and textures that faces use, in their original order
    used_v, faces = np.unique(faces, return_inverse=True)
    used_m, face_material = np.unique(face_material, return_inverse=True)
    for i in sorted(parts.uv_missing):
        if parts.materials[i].texture is not None and i in used_m:
            warnings.append(
                f"material {parts.materials[i].name!r}: faces without texture coordinates, mean albedo used"
            )
        parts.materials[i].texture = None
    materials = [parts.materials[i] for i in used_m]
    used_t = sorted({m.texture for m in materials if m.texture is not None})
    for m in materials:
        m.albedo = np.minimum(np.asarray(m.albedo, dtype=np.float64), ALBEDO_MAX)
        m.emission = np.asarray(m.emission, dtype=np.float64)
        m.texture = None if m.texture is None else used_t.index(m.texture)
    return Scene(
        textures=[parts.textures[t] for t in used_t],
        face_uv=uv.astype(np.float32) if used_t else None,
        vertices=np.ascontiguousarray(vertices[used_v], dtype=np.float64),
        faces=faces.reshape(-1, 3).astype(np.int32),
        face_material=face_material.astype(np.int32),
        materials=materials,
        lights=list(parts.lights),
        warnings=warnings,
    )


# --- uploads: zips and directories --------------------------------------------------------------------


def _safe_join(base: str, name: str) -> str | None:
    """`name` relative to `base` inside an upload, or None where it would leave it."""
    name = name.replace("\\", "/")
    if name.startswith("/") or (len(name) > 1 and name[1] == ":"):
        return None
    joined = posixpath.normpath(posixpath.join(base, name))
    if joined.startswith("../") or joined == ".." or joined.startswith("/"):
        return None
    return joined


class _ZipUpload:
    def __init__(self, data: bytes):
        try:
            self.zip = zipfile.ZipFile(io.BytesIO(data))
            infos = [
                i for i in self.zip.infolist() if not i.is_dir() and not i.filename.startswith("__MACOSX/")
            ]
        except (zipfile.BadZipFile, ValueError) as exc:
            raise SceneError("file", f"not a valid zip archive ({exc})") from exc
        if sum(i.file_size for i in infos) > MAX_UNZIPPED_BYTES:
            raise SceneError("file", f"the zip unpacks to more than {MAX_UNZIPPED_BYTES >> 20} MiB")
        self.names = {posixpath.normpath(i.filename): i for i in infos}

    def scene_file(self) -> str:
        found = sorted(n for n in self.names if Path(n).suffix.lower() in SCENE_SUFFIXES)
        if len(found) != 1:
            what = "no scene file" if not found else f"{len(found)} scene files ({', '.join(found[:5])})"
            raise SceneError(
                "file", f"the zip must hold exactly one .glb, .gltf, .obj or .ply; it holds {what}"
            )
        return found[0]

    def read(self, name: str) -> bytes:
        try:
            return self.zip.read(self.names[name])
        except (zipfile.BadZipFile, OSError, KeyError) as exc:
            raise SceneError(f"file:{name}", f"cannot be read from the zip ({exc})") from exc

    def resolver(self, base: str) -> Resolver:
        def resolve(name: str) -> bytes | None:
            joined = _safe_join(base, name)
            if joined is not None and joined in self.names:
                return self.read(joined)
            # exporters write absolute paths into MTL files: fall back to a unique file of that name
            leaf = posixpath.basename(name.replace("\\", "/"))
            matches = [n for n in self.names if posixpath.basename(n) == leaf]
            return self.read(matches[0]) if len(matches) == 1 else None

        return resolve


def _directory_resolver(root: Path) -> Resolver:
    def resolve(name: str) -> bytes | None:
        joined = _safe_join("", name)
        if joined is None:
            return None
        path = root / joined
        return path.read_bytes() if path.is_file() else None

    return resolve


# --- glTF ---------------------------------------------------------------------------------------------

_GLB_MAGIC = b"glTF"
_CHUNK_JSON = 0x4E4F534A
_CHUNK_BIN = 0x004E4942
_COMPONENT = {5120: "<i1", 5121: "<u1", 5122: "<i2", 5123: "<u2", 5125: "<u4", 5126: "<f4"}
_NORMALIZE = {5120: 127.0, 5121: 255.0, 5122: 32767.0, 5123: 65535.0}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}


def _is_index(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _obj(parent: dict, key: str, f: str) -> dict:
    """parent[key] as a JSON object, {} when absent; `f` is the parent's field path."""
    value = parent.get(key)
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise SceneError(f"{f}.{key}" if f else key, "must be an object")
    return value


def _seq(parent: dict, key: str, f: str) -> list:
    value = parent.get(key)
    if value is None:
        return []
    if not isinstance(value, list):
        raise SceneError(f"{f}.{key}" if f else key, "must be a list")
    return value


def _count(parent: dict, key: str, f: str, default: int | None = None) -> int:
    """A non-negative integer field (byte offsets, lengths, counts)."""
    value = parent.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise SceneError(f"{f}.{key}", "must be a non-negative integer")
    return value


def _reject_constant(name: str):
    raise SceneError("file", f"the JSON holds the non-finite number {name}")


def _parse_json(data: bytes, field_name: str) -> dict:
    try:
        doc = json.loads(data.decode("utf-8-sig"), parse_constant=_reject_constant)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SceneError(field_name, f"not valid glTF JSON ({exc})") from exc
    if not isinstance(doc, dict):
        raise SceneError(field_name, "glTF JSON must be an object")
    return doc


def _split_glb(data: bytes) -> tuple[dict, bytes | None]:
    if len(data) < 12:
        raise SceneError("file", f"truncated GLB: {len(data)} bytes, shorter than its 12-byte header")
    magic, version, length = struct.unpack_from("<4sII", data)
    if magic != _GLB_MAGIC:
        raise SceneError("file", "not a GLB file (no 'glTF' magic)")
    if version != 2:
        raise SceneError("file", f"GLB container version {version} is not supported (only 2)")
    if length > len(data):
        raise SceneError("file", f"truncated GLB: the header says {length} bytes, the file has {len(data)}")
    chunks = []
    offset = 12
    while offset < length:
        if offset + 8 > length:
            raise SceneError("file", f"truncated GLB: chunk header at byte {offset} is cut off")
        size, kind = struct.unpack_from("<II", data, offset)
        if offset + 8 + size > length:
            raise SceneError(
                "file", f"truncated GLB: chunk at byte {offset} needs {size} bytes past its header"
            )
        chunks.append((kind, data[offset + 8 : offset + 8 + size]))
        offset += 8 + size + (-size % 4)
    if not chunks or chunks[0][0] != _CHUNK_JSON:
        raise SceneError("file", "GLB does not start with a JSON chunk")
    binary = next((c for k, c in chunks[1:] if k == _CHUNK_BIN), None)
    return _parse_json(chunks[0][1], "file"), binary


def _data_uri(uri: str, field_name: str) -> bytes:
    head, sep, payload = uri.partition(",")
    if not sep:
        raise SceneError(field_name, "malformed data: URI (no ',')")
    try:
        if head.endswith(";base64"):
            return base64.b64decode(payload, validate=True)
        return urllib.parse.unquote_to_bytes(payload)
    except (binascii.Error, ValueError) as exc:
        raise SceneError(field_name, f"malformed base64 in data: URI ({exc})") from exc


def _refuse_uri(uri: str, field_name: str, where: str):
    raise SceneError(
        field_name, f"external URI {uri[:80]!r} refused ({where}): embed it as a data: URI or use a .glb"
    )


def _uri_inside(uri: str, resolve: Resolver | None) -> bool:
    """Whether a non-data URI names a file of the upload (a relative path that stays inside it)."""
    scheme = urllib.parse.urlsplit(uri).scheme
    return resolve is not None and not scheme and _safe_join("", urllib.parse.unquote(uri)) is not None


def _check_uris(doc: dict, resolve: Resolver | None) -> None:
    """Refuse every buffer and image URI that points outside the upload, used or not."""
    for key in ("buffers", "images"):
        for i, item in enumerate(_seq(doc, key, "")):
            uri = item.get("uri") if isinstance(item, dict) else None
            if isinstance(uri, str) and not uri.startswith("data:") and not _uri_inside(uri, resolve):
                _refuse_uri(uri, f"{key}[{i}].uri", "outside the upload")


def _uri_bytes(uri, field_name: str, resolve: Resolver | None) -> bytes:
    if not isinstance(uri, str):
        raise SceneError(field_name, "must be a string")
    if uri.startswith("data:"):
        return _data_uri(uri, field_name)
    inside = _uri_inside(uri, resolve)
    data = resolve(urllib.parse.unquote(uri)) if inside else None
    if data is None:
        _refuse_uri(uri, field_name, "outside the upload" if not inside else "not in the upload")
    return data


class _Gltf:
    """Reads accessors, materials and images of one glTF document, caching what is reused."""

    def __init__(self, doc: dict, binary: bytes | None, resolve: Resolver | None):
        self.doc = doc
        self.binary = binary
        self.resolve = resolve
        self._buffers: dict[int, bytes] = {}
        self._images: dict[int, np.ndarray] = {}
        self.noted: set[str] = set()  # warnings given once per file
        self._textures: dict[tuple, int] = {}
        self.uv_spec: dict[int, tuple[int, np.ndarray]] = {}  # glTF material → (TEXCOORD set, 3×3 transform)
        self.material_index: dict[int | None, int] = {}
        self.parts = _Parts()

    def items(self, key: str) -> list:
        return _seq(self.doc, key, "")

    def item(self, key: str, index, field_name: str) -> dict:
        seq = self.items(key)
        if not _is_index(index) or not 0 <= index < len(seq):
            raise SceneError(field_name, f"refers to {key}[{index}], which does not exist")
        value = seq[index]
        if not isinstance(value, dict):
            raise SceneError(f"{key}[{index}]", "must be an object")
        return value

    def buffer(self, index, field_name: str) -> bytes:
        self.item("buffers", index, field_name)  # refuses what is not a valid index
        if index in self._buffers:
            return self._buffers[index]
        buf = self.item("buffers", index, field_name)
        f = f"buffers[{index}]"
        if "uri" in buf:
            data = _uri_bytes(buf["uri"], f"{f}.uri", self.resolve)
        elif index == 0 and self.binary is not None:
            data = self.binary
        else:
            raise SceneError(f, "has no uri and there is no GLB binary chunk for it")
        length = _count(buf, "byteLength", f, 0)
        if len(data) < length:
            raise SceneError(f, f"holds {len(data)} bytes, byteLength says {length} (truncated?)")
        self._buffers[index] = data
        return data

    def view_bytes(self, index, field_name: str) -> tuple[bytes, int, int, int | None]:
        """(buffer, start, length, byteStride) of a bufferView, bounds-checked."""
        bv = self.item("bufferViews", index, field_name)
        f = f"bufferViews[{index}]"
        data = self.buffer(bv.get("buffer"), f"{f}.buffer")
        start = _count(bv, "byteOffset", f, 0)
        length = _count(bv, "byteLength", f)
        stride = bv.get("byteStride")
        if stride is not None and (
            isinstance(stride, bool) or not isinstance(stride, int) or not 4 <= stride <= 252
        ):
            raise SceneError(f"{f}.byteStride", "must be an integer from 4 to 252")
        if start + length > len(data):
            raise SceneError(
                f, f"bytes {start}..{start + length} lie past the end of its {len(data)}-byte buffer"
            )
        return data, start, length, stride

    def _strided(self, view, byte_offset: int, count: int, ctype: int, width: int, f: str) -> np.ndarray:
        data, start, length, stride = self.view_bytes(view, f"{f}.bufferView")
        dtype = np.dtype(_COMPONENT[ctype])
        item = dtype.itemsize * width
        stride = stride or item
        if count and byte_offset + stride * (count - 1) + item > length:
            raise SceneError(f, f"{count} elements do not fit in bufferViews[{view}]")
        arr = np.ndarray(
            (count, width), dtype, buffer=data, offset=start + byte_offset, strides=(stride, dtype.itemsize)
        )
        return arr.copy()

    def accessor(self, index, field_name: str) -> np.ndarray:
        """float64 or integer (count, width) array of an accessor, normalised where it says so."""
        acc = self.item("accessors", index, field_name)
        f = f"accessors[{index}]"
        ctype = acc.get("componentType")
        width = _WIDTH.get(acc.get("type")) if isinstance(acc.get("type"), str) else None
        count = _count(acc, "count", f)
        if not _is_index(ctype) or ctype not in _COMPONENT or width is None:
            raise SceneError(f, "needs a known componentType and a SCALAR/VEC2/VEC3/VEC4 type")
        if count > MAX_ACCESSOR_COUNT:
            raise SceneError(f"{f}.count", f"{count} elements, more than {MAX_ACCESSOR_COUNT}")
        offset = _count(acc, "byteOffset", f, 0)
        if "bufferView" in acc:
            arr = self._strided(acc["bufferView"], offset, count, ctype, width, f)
        else:
            arr = np.zeros((count, width), _COMPONENT[ctype])
        sparse = _obj(acc, "sparse", f)
        if sparse:
            arr = self._apply_sparse(arr, sparse, ctype, width, f"{f}.sparse")
        if acc.get("normalized") and ctype in _NORMALIZE:
            return np.maximum(arr / _NORMALIZE[ctype], -1.0)
        return arr.astype(np.float64) if ctype == 5126 else arr

    def _apply_sparse(self, arr: np.ndarray, sparse: dict, ctype: int, width: int, f: str) -> np.ndarray:
        n = _count(sparse, "count", f)
        ind, val = _obj(sparse, "indices", f), _obj(sparse, "values", f)
        if not _is_index(ind.get("componentType")) or ind["componentType"] not in (5121, 5123, 5125):
            raise SceneError(f"{f}.indices.componentType", "must be an unsigned integer type")
        if n > len(arr):
            raise SceneError(f"{f}.count", "is larger than the accessor's count")
        ioff, voff = _count(ind, "byteOffset", f"{f}.indices", 0), _count(val, "byteOffset", f"{f}.values", 0)
        idx = self._strided(ind.get("bufferView"), ioff, n, ind["componentType"], 1, f)[:, 0]
        values = self._strided(val.get("bufferView"), voff, n, ctype, width, f)
        if n and int(idx.max()) >= len(arr):
            raise SceneError(f"{f}.indices", "an index lies past the accessor's count")
        arr = arr.copy()
        arr[idx.astype(np.int64)] = values
        return arr

    # materials and images

    def material(self, index) -> int:
        """Index into parts.materials of glTF material `index` (None: the default), read on first use."""
        if index is not None and not _is_index(index):
            raise SceneError("material", f"must be an index into materials, got {index!r}")
        if index in self.material_index:
            return self.material_index[index]
        mat = default_material() if index is None else self._read_material(index)
        self.parts.materials.append(mat)
        self.material_index[index] = len(self.parts.materials) - 1
        return self.material_index[index]

    def _read_material(self, index: int) -> Material:
        mat = self.item("materials", index, "material")
        f = f"materials[{index}]"
        pbr = _obj(mat, "pbrMetallicRoughness", f)
        factor = check_vector(
            pbr.get("baseColorFactor", [1, 1, 1, 1]), f"{f}.pbrMetallicRoughness.baseColorFactor", 4, 0.0, 1.0
        )
        albedo = factor[:3].copy()
        texture = None
        if "baseColorTexture" in pbr:
            info = pbr["baseColorTexture"]
            f_tex = f"{f}.pbrMetallicRoughness.baseColorTexture"
            linear = self._texture_image(info, f_tex)
            if linear is not None:
                albedo *= linear.reshape(-1, 3).mean(axis=0)
                texture = self._albedo_texture(info, linear)
                self.uv_spec[index] = _uv_transform(info, f_tex)
        emission = check_colour(mat.get("emissiveFactor", [0, 0, 0]), f"{f}.emissiveFactor")
        if "emissiveTexture" in mat and emission.any():
            linear = self._texture_image(mat["emissiveTexture"], f"{f}.emissiveTexture")
            if linear is not None:
                emission = emission * linear.reshape(-1, 3).mean(axis=0)
        strength = _obj(_obj(mat, "extensions", f), "KHR_materials_emissive_strength", f"{f}.extensions").get(
            "emissiveStrength", 1.0
        )
        f_strength = f"{f}.extensions.KHR_materials_emissive_strength.emissiveStrength"
        with np.errstate(over="ignore"):
            emission = check_product(emission * check_number(strength, f_strength, lo=0.0), f_strength)
        see_through = [
            x
            for x in ("KHR_materials_transmission", "KHR_materials_volume")
            if x in _obj(mat, "extensions", f)
        ]
        if mat.get("alphaMode", "OPAQUE") != "OPAQUE" or see_through:
            what = ", ".join(see_through) or f"alphaMode {mat.get('alphaMode')}"
            self.parts.warnings.append(f"{f} ({what}) is baked as an opaque diffuse surface")
        double_sided = mat.get("doubleSided", False)
        if not isinstance(double_sided, bool):
            raise SceneError(f"{f}.doubleSided", "must be true or false")
        name = (
            mat.get("name") if isinstance(mat.get("name"), str) and mat.get("name") else f"materials[{index}]"
        )
        taken = {m.name for m in self.parts.materials}
        unique, k = name, 1
        while unique in taken:
            unique, k = f"{name}.{k}", k + 1
        return Material(unique, np.minimum(albedo, ALBEDO_MAX), emission, double_sided, texture)

    def _texture_image(self, info, f: str) -> np.ndarray | None:
        """Linear float64 (H, W, 3) image of a textureInfo (None: the texture names no image)."""
        if not isinstance(info, dict):
            raise SceneError(f, "must be an object")
        tex = self.item("textures", info.get("index"), f"{f}.index")
        source = tex.get("source")
        for ext in ("EXT_texture_webp",):
            source = _obj(_obj(tex, "extensions", "textures"), ext, "textures.extensions").get(
                "source", source
            )
        if source is None:
            return None
        self.item("images", source, f"textures[{info.get('index')}].source")
        if source not in self._images:
            self._images[source] = self._decode(source)
        return self._images[source]

    def _albedo_texture(self, info: dict, linear: np.ndarray) -> int:
        """Index into parts.textures of the texture `info` names, with its sampler's wrap modes."""
        tex = self.item("textures", info.get("index"), "texture")
        wrap = ("repeat", "repeat")
        if tex.get("sampler") is not None:
            sampler = self.item("samplers", tex["sampler"], f"textures[{info['index']}].sampler")
            wrap = (
                _WRAP.get(sampler.get("wrapS", 10497), "repeat"),
                _WRAP.get(sampler.get("wrapT", 10497), "repeat"),
            )
        key = (info["index"], wrap)
        if key not in self._textures:
            self.parts.textures.append(albedo_texture(linear, *wrap))
            self._textures[key] = len(self.parts.textures) - 1
        return self._textures[key]

    def _decode(self, index) -> np.ndarray:
        img = self.item("images", index, "texture.source")
        f = f"images[{index}]"
        if "bufferView" in img:
            data, start, length, _ = self.view_bytes(img["bufferView"], f"{f}.bufferView")
            raw = data[start : start + length]
        elif "uri" in img:
            raw = _uri_bytes(img["uri"], f"{f}.uri", self.resolve)
        else:
            raise SceneError(f, "has neither a bufferView nor a uri")
        label = str(img.get("name") or img.get("mimeType") or "image")
        # base colour and emissive textures are both sRGB-encoded (glTF 2.0 §3.9)
        return decode_image(raw, f, label)


def _srgb_to_linear(c: np.ndarray) -> np.ndarray:
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


_SRGB_LUT = _srgb_to_linear(np.arange(256) / 255.0)


def decode_image(raw: bytes, field_name: str, label: str) -> np.ndarray:
    """Linear RGB float64 (H, W, 3) of an sRGB-encoded image (PNG, JPEG, WebP: whatever pillow reads)."""
    from PIL import Image

    try:
        with Image.open(io.BytesIO(raw)) as im:
            im.load()
            if im.mode.startswith("I"):  # 16-bit greyscale
                grey = _srgb_to_linear(np.asarray(im, dtype=np.float64) / 65535.0)
                values = np.repeat(grey[..., None], 3, axis=2)
            else:
                values = _SRGB_LUT[np.asarray(im.convert("RGB"), dtype=np.uint8)]
    except Exception as exc:  # pillow raises many types for bad data; all mean "cannot decode"
        raise SceneError(field_name, f"could not decode {label}: {exc}") from exc
    if values.size == 0:
        raise SceneError(field_name, f"{label} has no pixels")
    return values


def albedo_texture(linear: np.ndarray, wrap_s: str = "repeat", wrap_t: str = "repeat") -> Texture:
    """A `Texture` of a linear image: box-filtered to at most MAX_TEXTURE_SIZE a side, divided by its mean."""
    from PIL import Image

    h, w = linear.shape[:2]
    scale = max(h, w) / MAX_TEXTURE_SIZE
    if scale > 1:
        size = (max(1, round(w / scale)), max(1, round(h / scale)))
        channels = [
            Image.fromarray(linear[..., c].astype(np.float32), "F").resize(size, Image.BOX) for c in range(3)
        ]
        linear = np.stack([np.asarray(c, dtype=np.float64) for c in channels], axis=2)
    mean = linear.reshape(-1, 3).mean(axis=0)
    image = np.where(mean > 0, linear / np.where(mean > 0, mean, 1.0), 0.0)
    return Texture(image.astype(np.float32), wrap_s, wrap_t)


_WRAP = {10497: "repeat", 33071: "clamp", 33648: "mirror"}


def _uv_transform(info: dict, f: str) -> tuple[int, np.ndarray]:
    """(TEXCOORD set, 3×3 matrix) of a textureInfo, with KHR_texture_transform (offset · rotation · scale)."""
    ext = _obj(_obj(info, "extensions", f), "KHR_texture_transform", f"{f}.extensions")
    fe = f"{f}.extensions.KHR_texture_transform"
    texcoord = _count(ext, "texCoord", fe, _count(info, "texCoord", f, 0))
    offset = check_vector(ext.get("offset", [0, 0]), f"{fe}.offset", 2)
    rotation = check_number(ext.get("rotation", 0.0), f"{fe}.rotation")
    scale = check_vector(ext.get("scale", [1, 1]), f"{fe}.scale", 2)
    c, s = math.cos(rotation), math.sin(rotation)
    t = np.array([[1, 0, offset[0]], [0, 1, offset[1]], [0, 0, 1.0]])
    r = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1.0]])
    return texcoord, t @ r @ np.diag([scale[0], scale[1], 1.0])


def _node_matrix(node: dict, f: str) -> np.ndarray:
    if "matrix" in node:
        m = check_vector(node["matrix"], f"{f}.matrix", 16)
        return m.reshape(4, 4).T  # glTF stores column-major
    t = check_vector(node.get("translation", [0, 0, 0]), f"{f}.translation")
    q = check_vector(node.get("rotation", [0, 0, 0, 1]), f"{f}.rotation", 4)
    s = check_vector(node.get("scale", [1, 1, 1]), f"{f}.scale")
    peak = np.abs(q).max()
    if peak == 0.0:
        raise SceneError(f"{f}.rotation", "must be a non-zero quaternion")
    q = q / peak
    x, y, z, w = q / np.linalg.norm(q)
    r = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    m = np.eye(4)
    m[:3, :3] = r * s[None, :]
    m[:3, 3] = t
    return m


def _world_nodes(g: _Gltf) -> list[tuple[int, np.ndarray]]:
    """(node index, world matrix float64 (4,4)) of every node reachable from the scene, depth first."""
    nodes = g.items("nodes")
    scenes = g.items("scenes")
    if scenes:
        chosen = g.doc.get("scene", 0)
        roots = _seq(g.item("scenes", chosen, "scene"), "nodes", f"scenes[{chosen}]")
    else:  # no scenes: every node that is nobody's child is a root
        children = {
            c
            for i, n in enumerate(nodes)
            for c in _seq(g.item("nodes", i, "nodes"), "children", f"nodes[{i}]")
        }
        roots = [i for i in range(len(nodes)) if i not in children]
    out = []
    seen: set[int] = set()
    stack = [(r, np.eye(4), "scenes.nodes") for r in reversed(roots)]
    # each node is visited at most once (a glTF node has one parent), so the loop is bounded
    for _step in range(len(nodes) + 1):
        if not stack:
            break
        index, parent, f = stack.pop()
        node = g.item("nodes", index, f)
        if index in seen:
            raise SceneError(f"nodes[{index}]", "appears twice in the node graph (a cycle or two parents)")
        seen.add(index)
        with np.errstate(over="ignore", invalid="ignore"):
            world = parent @ _node_matrix(node, f"nodes[{index}]")
        if not np.isfinite(world).all():
            raise SceneError(f"nodes[{index}]", "its world transform overflows")
        out.append((index, world))
        stack.extend(
            (c, world, f"nodes[{index}].children")
            for c in reversed(_seq(node, "children", f"nodes[{index}]"))
        )
    else:
        raise SceneError("nodes", "the node graph has a cycle")
    return out


def _primitive_triangles(mode: int, n: int, f: str) -> np.ndarray | None:
    """Vertex order (m, 3) int64 of a primitive's triangles for `n` (indexed) vertices, None for points/lines."""
    if mode == 4:
        if n % 3:
            raise SceneError(f, f"TRIANGLES with {n} indices (not a multiple of 3)")
        return np.arange(n).reshape(-1, 3)
    if mode == 5:  # strip: every other triangle flips so that all keep the first one's winding
        i = np.arange(max(n - 2, 0))
        odd = i % 2
        return np.stack([i, i + 1 + odd, i + 2 - odd], axis=1)
    if mode == 6:
        i = np.arange(1, max(n - 1, 1))
        return np.stack([i, i + 1, np.zeros_like(i)], axis=1)
    if mode in (0, 1, 2, 3):
        return None
    raise SceneError(f"{f}.mode", f"unknown primitive mode {mode}")


def _read_gltf(doc: dict, binary: bytes | None, resolve: Resolver | None) -> _Parts:
    version = str(_obj(doc, "asset", "").get("version", ""))
    if not version.startswith("2."):
        raise SceneError("asset.version", f"glTF {version or '(missing)'} is not supported (only 2.x)")
    required = _seq(doc, "extensionsRequired", "")
    for name in required:
        if name not in SUPPORTED_REQUIRED_EXTENSIONS:
            raise SceneError(
                "extensionsRequired",
                f"required extension {name!r} is not supported (supported: {', '.join(SUPPORTED_REQUIRED_EXTENSIONS)})",
            )
    _check_uris(doc, resolve)
    g = _Gltf(doc, binary, resolve)
    parts = g.parts
    lights_def = _seq(
        _obj(_obj(doc, "extensions", ""), "KHR_lights_punctual", "extensions"),
        "lights",
        "extensions.KHR_lights_punctual",
    )
    skipped = 0
    for node_index, world in _world_nodes(g):
        node = g.doc["nodes"][node_index]
        if "mesh" in node:
            skipped += _add_mesh(g, node["mesh"], world, f"nodes[{node_index}].mesh")
        light_ref = _obj(
            _obj(node, "extensions", f"nodes[{node_index}]"),
            "KHR_lights_punctual",
            f"nodes[{node_index}].extensions",
        )
        if light_ref:
            li = light_ref.get("light")
            f = f"nodes[{node_index}].extensions.KHR_lights_punctual.light"
            if not _is_index(li) or not 0 <= li < len(lights_def):
                raise SceneError(f, f"refers to light {li}, which does not exist")
            parts.lights.append(
                _gltf_light(lights_def[li], world, f"extensions.KHR_lights_punctual.lights[{li}]")
            )
    if skipped:
        parts.warnings.append(f"skipped {skipped} point or line primitives (only triangles are baked)")
    return parts


def _add_mesh(g: _Gltf, mesh_index, world: np.ndarray, f: str) -> int:
    mesh = g.item("meshes", mesh_index, f)
    linear = world[:3, :3]
    # a mirroring transform turns counter-clockwise into clockwise: swap two corners to keep the front face
    with np.errstate(all="ignore"):
        flip = np.linalg.det(linear) < 0
    skipped = 0
    for p, prim in enumerate(_seq(mesh, "primitives", f"meshes[{mesh_index}]")):
        fp = f"meshes[{mesh_index}].primitives[{p}]"
        if not isinstance(prim, dict):
            raise SceneError(fp, "must be an object")
        attrs = _obj(prim, "attributes", fp)
        if "POSITION" not in attrs:
            raise SceneError(f"{fp}.attributes.POSITION", "is required")
        pos = g.accessor(attrs["POSITION"], f"{fp}.attributes.POSITION").astype(np.float64)
        if pos.shape[1] != 3:
            raise SceneError(f"{fp}.attributes.POSITION", "must be VEC3")
        if not np.isfinite(pos).all():
            raise SceneError(f"{fp}.attributes.POSITION", "holds a non-finite vertex")
        if "indices" in prim:
            idx = g.accessor(prim["indices"], f"{fp}.indices")
            if idx.shape[1] != 1 or idx.dtype.kind != "u":
                raise SceneError(f"{fp}.indices", "must be an unsigned integer SCALAR accessor")
            idx = idx[:, 0].astype(np.int64)
            if len(idx) and int(idx.max()) >= len(pos):
                raise SceneError(f"{fp}.indices", f"index {int(idx.max())} is past the {len(pos)} vertices")
        else:
            idx = np.arange(len(pos))
        order = _primitive_triangles(prim.get("mode", 4), len(idx), fp)
        if "COLOR_0" in attrs and "vertex colours" not in g.noted:
            g.noted.add("vertex colours")
            g.parts.warnings.append(
                f"{fp}: COLOR_0 vertex colours are ignored (albedo comes from the material)"
            )
        if order is None:
            skipped += 1
            continue
        faces = idx[order]
        if flip:
            faces = faces[:, [0, 2, 1]]
        with np.errstate(over="ignore", invalid="ignore"):
            world_pos = pos @ linear.T + world[:3, 3]
        if not (np.abs(world_pos) <= MAX_COORDINATE).all():
            raise SceneError(
                f"{fp}.attributes.POSITION", f"lies beyond ±{MAX_COORDINATE:g} in the world transform of {f}"
            )
        material = g.material(prim.get("material"))
        g.parts.add(world_pos, faces, material, _primitive_uv(g, prim, attrs, faces, len(pos), material, fp))
    return skipped


def _primitive_uv(g: _Gltf, prim: dict, attrs: dict, faces: np.ndarray, n: int, material: int, fp: str):
    """Per-corner UVs (m, 3, 2) of a primitive whose material has a texture, else None."""
    spec = g.uv_spec.get(prim.get("material"))
    if spec is None:
        return None
    texcoord, transform = spec
    key = f"TEXCOORD_{texcoord}"
    if key not in attrs:
        g.parts.uv_missing.add(material)
        return None
    uv = np.asarray(g.accessor(attrs[key], f"{fp}.attributes.{key}"), dtype=np.float64)
    if uv.shape != (n, 2):
        raise SceneError(f"{fp}.attributes.{key}", f"must be VEC2 with one entry per vertex ({n})")
    if not np.isfinite(uv).all():
        raise SceneError(f"{fp}.attributes.{key}", "holds a non-finite texture coordinate")
    with np.errstate(over="ignore", invalid="ignore"):
        uv = uv @ transform[:2, :2].T + transform[:2, 2]
    if not (np.abs(uv) <= MAX_UV).all():
        raise SceneError(
            f"{fp}.attributes.{key}", f"texture coordinates beyond ±{MAX_UV:g} (after KHR_texture_transform)"
        )
    return uv[faces]


def _gltf_light(light, world: np.ndarray, f: str):
    if not isinstance(light, dict):
        raise SceneError(f, "must be an object")
    colour = check_colour(light.get("color", [1, 1, 1]), f"{f}.color")
    with np.errstate(over="ignore"):
        value = check_product(
            colour * check_number(light.get("intensity", 1.0), f"{f}.intensity", lo=0.0), f"{f}.intensity"
        )
    position = world[:3, 3].copy()
    if (np.abs(position) > MAX_COORDINATE).any():
        raise SceneError(f, f"the light's node lies beyond ±{MAX_COORDINATE:g}")
    axis = world[:3, :3] @ np.array([0.0, 0.0, -1.0])  # a glTF light shines along its node's −Z
    norm = float(np.linalg.norm(axis))
    kind = light.get("type")
    if kind in ("directional", "spot") and not norm > 0.0:
        raise SceneError(f, "its node's transform collapses the light's direction to zero")
    rng = light.get("range")
    rng = None if rng is None else check_number(rng, f"{f}.range", lo=0.0, lo_open=True)
    if kind == "directional":
        return DirectionalLight(axis / norm, value)
    if kind == "point":
        return PointLight(position, value, rng)
    if kind == "spot":
        spot = _obj(light, "spot", f)
        inner = check_number(spot.get("innerConeAngle", 0.0), f"{f}.spot.innerConeAngle", lo=0.0)
        outer = check_number(spot.get("outerConeAngle", math.pi / 4), f"{f}.spot.outerConeAngle", lo=0.0)
        inner_deg, outer_deg = math.degrees(inner), math.degrees(outer)
        check_cones(inner_deg, outer_deg, f"{f}.spot")
        return SpotLight(position, axis / norm, value, inner_deg, outer_deg, rng)
    raise SceneError(f"{f}.type", f"unknown light type {kind!r} (directional, point or spot)")


# --- OBJ + MTL ----------------------------------------------------------------------------------------


def _logical_lines(text: str):
    """(line number, tokens) of each non-empty line, comments stripped, `\\` continuations joined."""
    pending, start = "", 0
    for number, line in enumerate(text.splitlines(), 1):
        if not pending:
            start = number
        if line.endswith("\\"):
            pending += line[:-1] + " "
            continue
        line, pending = pending + line, ""
        line = line.split("#", 1)[0].strip()
        if line:
            yield start, line


def _keyword(line: str) -> tuple[str, str]:
    head, *rest = line.split(None, 1)
    return head, rest[0] if rest else ""


def _floats(tokens: list[str], n: int, where: str) -> np.ndarray:
    try:
        values = np.array([float(t) for t in tokens[:n]])
    except ValueError as exc:
        raise SceneError(where, f"expected {n} numbers ({exc})") from exc
    if len(values) < n:
        raise SceneError(where, f"expected {n} numbers, got {len(values)}")
    if not np.isfinite(values).all():
        raise SceneError(where, "holds a non-finite number")
    return values


def _read_obj(data: bytes, name: str, resolve: Resolver | None) -> _Parts:
    text = data.decode("utf-8", errors="replace")
    vertices: list[tuple[float, float, float]] = []
    vertex_lines: list[int] = []
    texcoords: list[np.ndarray] = []
    faces: list[tuple[int, int, int]] = []
    face_texcoords: list[tuple[int, int, int]] = []  # vt indices of each face's corners, -1 where none
    face_material: list[int] = []
    positive_refs: list[tuple[int, int]] = []  # (forward index, line) to check once all v are read
    material_ids: dict[str | None, int] = {}
    current: str | None = None
    libraries: list[str] = []
    for number, line in _logical_lines(text):
        keyword, rest = _keyword(line)
        if keyword == "v":
            xyz = rest.split()
            try:
                vertices.append((float(xyz[0]), float(xyz[1]), float(xyz[2])))
            except (ValueError, IndexError) as exc:
                raise SceneError(f"{name}:{number}", f"expected 3 numbers ({exc})") from exc
            vertex_lines.append(number)
        elif keyword == "vt":
            tokens = rest.split()
            where = f"{name}:{number}"
            texcoords.append(_floats(tokens[:2] if len(tokens) > 1 else tokens + ["0"], 2, where))
        elif keyword == "f":
            corners, tcs = _face_refs(rest.split(), len(vertices), len(texcoords), f"{name}:{number}")
            if corners[-1] is None:  # a forward reference, checked once all vertices are read
                corners.pop()
                positive_refs.append((max(corners) + 1, number))
            mid = material_ids.setdefault(current, len(material_ids))
            for k in range(1, len(corners) - 1):
                faces.append((corners[0], corners[k], corners[k + 1]))
                face_texcoords.append((tcs[0], tcs[k], tcs[k + 1]))
                face_material.append(mid)
        elif keyword == "usemtl":
            current = rest.strip()
        elif keyword == "mtllib":
            libraries.append(rest.strip())
    vertex_array = np.array(vertices, dtype=np.float64).reshape(-1, 3)
    bad = ~np.isfinite(vertex_array).all(axis=1)
    if bad.any():
        raise SceneError(f"{name}:{vertex_lines[int(np.flatnonzero(bad)[0])]}", "holds a non-finite number")
    for i, number in positive_refs:
        if i > len(vertices):
            raise SceneError(f"{name}:{number}", f"vertex index {i} is past the {len(vertices)} vertices")
    parts = _Parts()
    if not faces:
        raise SceneError("file", f"{name} has no faces")
    library, found_any = _read_mtl_libraries(libraries, resolve, parts)
    for mat_name in material_ids:  # insertion order = order of first use
        if mat_name is None:
            parts.materials.append(default_material())
        elif mat_name in library:
            parts.materials.append(library[mat_name])
        else:
            parts.materials.append(default_material(mat_name))
            if found_any:
                parts.warnings.append(
                    f"material {mat_name!r} is not in the MTL: default albedo {DEFAULT_ALBEDO}"
                )
    if not found_any:
        parts.warnings.append(
            f"no MTL file found for {name}: every material gets the default albedo {DEFAULT_ALBEDO}"
        )
    fm = np.array(face_material)
    uv = None
    if parts.textures:
        # OBJ's v grows upwards from the image's bottom; Scene.face_uv is glTF's (down from the top)
        table = np.concatenate([np.array(texcoords).reshape(-1, 2), np.zeros((1, 2))]) * [1, -1] + [0, 1]
        tc = np.array(face_texcoords, dtype=np.int64).reshape(-1, 3)
        if not (np.abs(table) <= MAX_UV).all():
            raise SceneError(f"{name}", f"texture coordinates beyond ±{MAX_UV:g}")
        uv = table[tc]  # -1 picks the padding row; those faces are caught below
        textured = np.array([m.texture is not None for m in parts.materials])[fm]
        parts.uv_missing.update(int(m) for m in np.unique(fm[textured & (tc < 0).any(axis=1)]))
    parts.add(vertex_array, np.array(faces, dtype=np.int64).reshape(-1, 3), fm, uv)
    return parts


def _face_refs(refs: list[str], n_vertices: int, n_texcoords: int, where: str) -> tuple[list, list[int]]:
    """0-based vertex and vt indices of an `f` line's corners (vt -1 where none). OBJ indices count
    from 1; negative ones are relative to what was read so far. A forward vertex reference (legal in
    some exporters' files) appends None to the vertex list, for the caller to check later."""
    if len(refs) < 3:
        raise SceneError(where, "a face needs at least 3 vertices")
    corners: list = []
    tcs: list[int] = []
    forward = False
    try:
        for ref in refs:
            head, _, tail = ref.partition("/")
            i = int(head)
            if i > 0:
                i -= 1
                forward |= i >= n_vertices
            elif i < 0:
                i += n_vertices
                if i < 0:
                    raise SceneError(where, f"relative index {head} reaches before the first vertex")
            else:
                raise SceneError(where, "vertex index 0 (OBJ indices start at 1)")
            corners.append(i)
            vt = tail.partition("/")[0]
            if vt:
                t = int(vt)
                t = t - 1 if t > 0 else t + n_texcoords
                if not 0 <= t < n_texcoords:
                    raise SceneError(
                        where, f"texture coordinate {vt} is not among the {n_texcoords} read so far"
                    )
                tcs.append(t)
            else:
                tcs.append(-1)
    except ValueError as exc:
        if isinstance(exc, SceneError):
            raise
        raise SceneError(where, f"bad vertex reference in {' '.join(refs)!r}") from exc
    if forward:
        corners.append(None)
    return corners, tcs


def _read_mtl_libraries(libraries: list[str], resolve: Resolver | None, parts: _Parts) -> tuple[dict, bool]:
    library: dict[str, Material] = {}
    found_any = False
    for lib in libraries:
        # `mtllib a.mtl b.mtl` names several files; a single name may also hold spaces
        for candidate in [lib] + (lib.split() if " " in lib else []):
            data = resolve(candidate) if resolve is not None else None
            if data is not None:
                found_any = True
                base = posixpath.dirname(candidate.replace("\\", "/"))
                library.update(_read_mtl(data, posixpath.basename(candidate), resolve, base, parts))
                if candidate == lib:
                    break
    return library, found_any


def _read_mtl(
    data: bytes, name: str, resolve: Resolver | None, base: str, parts: _Parts
) -> dict[str, Material]:
    """Kd, Ke and the means of map_Kd, map_Ke per material; map_Kd multiplies Kd (Kd 1 when absent)."""
    text = data.decode("utf-8", errors="replace")
    raw: dict[str, dict[str, np.ndarray]] = {}
    current: dict[str, np.ndarray] | None = None
    for number, line in _logical_lines(text):
        keyword, rest = _keyword(line)
        where = f"{name}:{number}"
        keyword = keyword.lower()
        if keyword == "newmtl":
            current = raw.setdefault(rest.strip(), {})
        elif current is None:
            continue
        elif keyword in ("kd", "ke"):
            tokens = rest.split()
            if tokens and tokens[0] in ("spectral", "xyz"):
                parts.warnings.append(f"{where}: {keyword} {tokens[0]} is not supported, ignored")
                continue
            values = _floats(tokens * 3 if len(tokens) == 1 else tokens, 3, where)
            if (values < 0).any():
                raise SceneError(where, f"{keyword.capitalize()} must not be negative")
            if keyword == "kd" and (values > 1).any():
                parts.warnings.append(f"{where}: Kd above 1 clamped to {ALBEDO_MAX}")
            current[keyword] = values
        elif keyword in ("map_kd", "map_ke") and rest.split():
            texture = rest.split()[-1]  # options (-bm, -o ...) come before the file name
            data = (
                resolve(posixpath.join(base, texture) if base else texture) if resolve is not None else None
            )
            if data is None:
                parts.warnings.append(f"{where}: texture {texture!r} is not in the upload, ignored")
                continue
            linear = decode_image(data, where, texture)
            current[keyword] = linear.reshape(-1, 3).mean(axis=0)
            if keyword == "map_kd":
                parts.textures.append(albedo_texture(linear))
                current["texture"] = len(parts.textures) - 1
    out = {}
    for mat_name, v in raw.items():
        albedo = v.get("kd", np.ones(3) if "map_kd" in v else np.full(3, DEFAULT_ALBEDO)) * v.get(
            "map_kd", 1.0
        )
        emission = v.get("ke", np.ones(3) if "map_ke" in v else np.zeros(3)) * v.get("map_ke", 1.0)
        texture = v.get("texture")
        # OBJ has no sidedness: surfaces are two-sided, emitters emit from their front only, as area
        # lights do in MTL-driven renderers (the Cornell box's light faces down, 1 cm under the ceiling)
        out[mat_name] = Material(
            mat_name, np.minimum(albedo, ALBEDO_MAX), emission, not emission.any(), texture
        )
    return out


# --- PLY ----------------------------------------------------------------------------------------------


def _read_ply(data: bytes) -> _Parts:
    import trimesh

    try:
        mesh = trimesh.load(io.BytesIO(data), file_type="ply", process=False)
    except Exception as exc:  # trimesh's PLY reader raises assorted types on corrupt input
        raise SceneError("file", f"could not read the PLY file ({exc})") from exc
    faces = getattr(mesh, "faces", None)
    if faces is None or len(faces) == 0:
        raise SceneError("file", "the PLY file has no faces")
    parts = _Parts()
    parts.materials.append(default_material())
    parts.warnings.append(f"PLY carries no materials: default albedo {DEFAULT_ALBEDO} (material 'default')")
    parts.add(np.asarray(mesh.vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64), 0)
    return parts
