"""The light probe volume and its `.lpv` file (safetensors; DESIGN §3, docs/volume-format.md).

Owner of the file format. `Volume` holds exactly the tensors of DESIGN §3 plus the string metadata.
`write_volume` refuses anything a reader would refuse, so no file it writes fails to load.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import os
import struct
from dataclasses import dataclass, field
from importlib import metadata as _pkg_metadata
from pathlib import Path

import numpy as np
from safetensors import SafetensorError
from safetensors.numpy import load as _st_load

from .atomic import write_atomic
from .octahedral import OCTAHEDRAL, OCTAHEDRAL_FORMULA

FORMAT = "probebake.lpv"
FORMAT_VERSION = 1
NO_NEIGHBOUR = 0xFFFFFFFF

FLAG_VALID = 1
FLAG_INSIDE = 2
FLAG_RELOCATED = 4
SH_BASIS = "meep-l2-cs"

#: Tensor name -> (dtype, safetensors dtype, shape with symbolic dims N, T, R, Dz, Dy, Dx).
TENSORS: dict[str, tuple[np.dtype, str, tuple[str, ...]]] = {
    "probe_positions": (np.dtype("<f4"), "F32", ("N", "3")),
    "probe_sh": (np.dtype("<f4"), "F32", ("N", "9", "3")),
    "probe_depth": (np.dtype("<f4"), "F32", ("N", "R", "R", "2")),
    "probe_flags": (np.dtype("u1"), "U8", ("N",)),
    "probe_error": (np.dtype("<f4"), "F32", ("N",)),
    "tet_vertices": (np.dtype("<u4"), "U32", ("T", "4")),
    "tet_neighbours": (np.dtype("<u4"), "U32", ("T", "4")),
    "lookup": (np.dtype("<u4"), "U32", ("Dz", "Dy", "Dx")),
}
_FLOAT_TENSORS = ("probe_positions", "probe_sh", "probe_depth", "probe_error")

#: Metadata keys every volume carries (DESIGN §3). The writer fills the first eight itself.
WRITER_KEYS = (
    "format",
    "format_version",
    "sh_basis",
    "octahedral",
    "lookup_min",
    "lookup_max",
    "created",
    "probebake_version",
)
REQUIRED_METADATA = WRITER_KEYS + ("depth_max", "scene_sha256", "bake_params", "seed")

_MAX_HEADER_BYTES = 100_000_000  # the safetensors limit; a larger header is a corrupt file


class VolumeFormatError(ValueError):
    """A volume or `.lpv` file breaks the format: the message names the tensor or key and why."""


@dataclass
class Volume:
    """A baked volume. Arrays have the dtypes and shapes of DESIGN §3 (N probes, T tets, R depth res).

    probe_positions : float32 (N, 3)
    probe_sh        : float32 (N, 9, 3)   radiance SH, meep order, [probe][i][rgb]
    probe_depth     : float32 (N, R, R, 2) octahedral mean and mean² distance
    probe_flags     : uint8   (N,)        FLAG_VALID | FLAG_INSIDE | FLAG_RELOCATED
    probe_error     : float32 (N,)        relative standard error of irradiance
    tet_vertices    : uint32  (T, 4)      positively oriented
    tet_neighbours  : uint32  (T, 4)      NO_NEIGHBOUR on the hull
    lookup          : uint32  (Dz, Dy, Dx)
    lookup_min, lookup_max : float64 (3,) bounds of the lookup grid
    metadata        : str -> str (format, format_version, sh_basis, octahedral, ... as DESIGN §3)
    """

    probe_positions: np.ndarray
    probe_sh: np.ndarray
    probe_depth: np.ndarray
    probe_flags: np.ndarray
    probe_error: np.ndarray
    tet_vertices: np.ndarray
    tet_neighbours: np.ndarray
    lookup: np.ndarray
    lookup_min: np.ndarray
    lookup_max: np.ndarray
    metadata: dict[str, str] = field(default_factory=dict)

    @property
    def probe_count(self) -> int:
        return int(self.probe_positions.shape[0])

    @property
    def tet_count(self) -> int:
        return int(self.tet_vertices.shape[0])

    @property
    def depth_resolution(self) -> int:
        return int(self.probe_depth.shape[1])

    def tensors(self) -> dict[str, np.ndarray]:
        """The eight tensors by file name."""
        return {name: getattr(self, name) for name in TENSORS}

    def validate(self) -> None:
        """Raise VolumeFormatError unless the volume can be written and read back as it is."""
        _check_tensors(self.tensors())
        _bounds("lookup_min", self.lookup_min)
        _bounds("lookup_max", self.lookup_max)

    def to_bytes(self) -> bytes:
        """The `.lpv` file contents."""
        return _serialise(self)

    @classmethod
    def from_bytes(cls, data: bytes) -> Volume:
        return read_volume(bytes(data))

    @classmethod
    def load(cls, path: str | os.PathLike) -> Volume:
        return read_volume(Path(path))

    # Short names for the SDK's users; the tensors keep DESIGN §3's names.

    @property
    def positions(self) -> np.ndarray:
        """float32 (N, 3): `probe_positions`."""
        return self.probe_positions

    @property
    def sh(self) -> np.ndarray:
        """float32 (N, 9, 3): `probe_sh`."""
        return self.probe_sh

    @property
    def flags(self) -> np.ndarray:
        """uint8 (N,): `probe_flags`."""
        return self.probe_flags

    @property
    def error(self) -> np.ndarray:
        """float32 (N,): `probe_error`."""
        return self.probe_error

    def sample(self, points, normals, use_depth: bool = True, intensity: float = 1.0):
        """`lightprobes.sampler.sample` on this volume: irradiance (M, 3), tet (M,), probes and weights
        (M, 4), or (M, 8) where the volume names its layout grid."""
        from lightprobes.sampler import sample

        return sample(self, points, normals, use_depth=use_depth, intensity=intensity)

    def textures(self) -> dict:
        """`lightprobes.textures.volume_textures`: meep's GPU textures by name."""
        from lightprobes.textures import volume_textures

        return volume_textures(self)


def _bounds(name: str, value) -> np.ndarray:
    try:
        b = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise VolumeFormatError(f"{name}: expected 3 numbers, got {value!r}") from e
    if b.shape != (3,):
        raise VolumeFormatError(f"{name}: expected 3 numbers, got shape {b.shape}")
    if not np.all(np.isfinite(b)):
        raise VolumeFormatError(f"{name}: contains NaN or Inf")
    return b


def _check_shapes(shapes: dict[str, tuple[int, ...]], dtypes: dict[str, str]) -> None:
    """Check names, dtypes and shapes, binding N, T, R, Dz, Dy, Dx from the tensors."""
    missing = [name for name in TENSORS if name not in shapes]
    if missing:
        raise VolumeFormatError(f"missing tensor(s): {', '.join(missing)}")
    extra = [name for name in shapes if name not in TENSORS]
    if extra:
        raise VolumeFormatError(f"unknown tensor(s): {', '.join(extra)}")
    dims: dict[str, int] = {}
    for name, (_, st_dtype, symbolic) in TENSORS.items():
        if dtypes[name] != st_dtype:
            raise VolumeFormatError(f"{name}: expected dtype {st_dtype}, got {dtypes[name]}")
        shape = tuple(shapes[name])
        expected = "[" + ",".join(symbolic) + "]"
        if len(shape) != len(symbolic):
            raise VolumeFormatError(f"{name}: expected shape {expected}, got {list(shape)}")
        for sym, n in zip(symbolic, shape, strict=True):
            if sym.isdigit():
                ok = n == int(sym)
            else:
                ok = dims.setdefault(sym, n) == n
            if not ok:
                bound = ", ".join(f"{k}={v}" for k, v in dims.items())
                raise VolumeFormatError(f"{name}: expected shape {expected} ({bound}), got {list(shape)}")
    for sym in ("N", "R", "Dz", "Dy", "Dx"):
        if dims[sym] < 1:
            raise VolumeFormatError(f"{sym}: must be at least 1 (from the tensor shapes)")


def _check_tensors(tensors: dict[str, np.ndarray]) -> None:
    for name, value in tensors.items():
        if name in TENSORS and not isinstance(value, np.ndarray):
            raise VolumeFormatError(f"{name}: expected a numpy array, got {type(value).__name__}")
    _check_shapes(
        {k: v.shape for k, v in tensors.items()}, {k: _st_dtype(v.dtype) for k, v in tensors.items()}
    )
    for name in _FLOAT_TENSORS:
        bad = ~np.isfinite(tensors[name])
        if bad.any():
            raise VolumeFormatError(f"{name}: {int(bad.sum())} non-finite value(s) (NaN or Inf)")
    n = tensors["probe_positions"].shape[0]
    t = tensors["tet_vertices"].shape[0]
    if t and tensors["tet_vertices"].max() >= n:
        raise VolumeFormatError(f"tet_vertices: probe index out of range (N={n})")
    nb = tensors["tet_neighbours"]
    if np.any((nb >= t) & (nb != NO_NEIGHBOUR)):
        raise VolumeFormatError(f"tet_neighbours: tet index out of range (T={t}) and not 0xFFFFFFFF")
    lk = tensors["lookup"]
    if np.any((lk >= t) & (lk != NO_NEIGHBOUR)):
        raise VolumeFormatError(f"lookup: tet index out of range (T={t}) and not 0xFFFFFFFF")


def _st_dtype(dtype: np.dtype) -> str:
    """The safetensors name of a numpy dtype ("F32", "U8", ...), whatever its byte order."""
    kind = {"f": "F", "u": "U", "i": "I", "b": "BOOL"}.get(dtype.kind, dtype.kind)
    return kind if kind == "BOOL" else f"{kind}{8 * dtype.itemsize}"


def _default_created() -> str:
    # SOURCE_DATE_EPOCH (reproducible-builds.org) lets a caller make the file bytes reproducible.
    epoch = os.environ.get("SOURCE_DATE_EPOCH")
    when = (
        datetime.datetime.fromtimestamp(int(epoch), datetime.UTC)
        if epoch
        else datetime.datetime.now(datetime.UTC)
    )
    return when.replace(microsecond=0).isoformat().replace("+00:00", "Z")


def _package_version() -> str:
    try:
        return _pkg_metadata.version("probebake")
    except _pkg_metadata.PackageNotFoundError:
        return "0+unknown"


def _file_metadata(volume: Volume) -> dict[str, str]:
    meta = {}
    for key, value in volume.metadata.items():
        if not isinstance(key, str) or not isinstance(value, str):
            raise VolumeFormatError(
                f"metadata[{key!r}]: keys and values must be strings, got {type(value).__name__}"
            )
        meta[key] = value
    meta.update(
        format=FORMAT,
        format_version=str(FORMAT_VERSION),
        sh_basis=SH_BASIS,
        octahedral=OCTAHEDRAL,
        octahedral_formula=OCTAHEDRAL_FORMULA,
        lookup_min=json.dumps([float(v) for v in _bounds("lookup_min", volume.lookup_min)]),
        lookup_max=json.dumps([float(v) for v in _bounds("lookup_max", volume.lookup_max)]),
    )
    meta.setdefault("created", _default_created())
    meta.setdefault("probebake_version", _package_version())
    _check_metadata(meta)
    return meta


def _check_metadata(meta: dict[str, str]) -> None:
    # Format and version first: a newer file may lack keys, and the message should say why.
    for key in ("format", "format_version"):
        if key not in meta:
            raise VolumeFormatError(f"metadata: missing key {key} (not a probebake volume?)")
    if meta["format"] != FORMAT:
        raise VolumeFormatError(f"metadata.format: expected {FORMAT!r}, got {meta['format']!r}")
    try:
        version = int(meta["format_version"])
    except ValueError as e:
        raise VolumeFormatError(
            f"metadata.format_version: expected an integer, got {meta['format_version']!r}"
        ) from e
    if version > FORMAT_VERSION:
        raise VolumeFormatError(
            f"metadata.format_version: the file is format version {version}, this reader knows up to "
            f"{FORMAT_VERSION}; upgrade probebake to read it"
        )
    if version < 1:
        raise VolumeFormatError(f"metadata.format_version: {version} is not a valid version")
    missing = [key for key in REQUIRED_METADATA if key not in meta]
    if missing:
        raise VolumeFormatError(f"metadata: missing key(s) {', '.join(missing)}")
    for key, expected in (("sh_basis", SH_BASIS), ("octahedral", OCTAHEDRAL)):
        if meta[key] != expected:
            raise VolumeFormatError(f"metadata.{key}: expected {expected!r}, got {meta[key]!r}")
    for key in ("lookup_min", "lookup_max", "bake_params"):
        try:
            json.loads(meta[key])
        except json.JSONDecodeError as e:
            raise VolumeFormatError(f"metadata.{key}: not valid JSON ({e.msg})") from e
    lmin = _bounds("metadata.lookup_min", json.loads(meta["lookup_min"]))
    lmax = _bounds("metadata.lookup_max", json.loads(meta["lookup_max"]))
    # Equal on an axis is allowed: a flat (coplanar) volume has zero extent there.
    if not np.all(lmin <= lmax):
        raise VolumeFormatError(
            f"metadata.lookup_min: must not exceed lookup_max on any axis ({lmin} vs {lmax})"
        )
    if not isinstance(json.loads(meta["bake_params"]), dict):
        raise VolumeFormatError("metadata.bake_params: expected a JSON object")
    try:
        int(meta["seed"])
    except ValueError as e:
        raise VolumeFormatError(f"metadata.seed: expected an integer, got {meta['seed']!r}") from e


#: Order of the tensors in the data section: the 4-byte types first, so every tensor starts aligned.
DATA_ORDER = tuple(name for name in TENSORS if name != "probe_flags") + ("probe_flags",)


def _serialise(volume: Volume) -> bytes:
    """The safetensors bytes, written here rather than by ``safetensors.numpy.save``, whose metadata
    order changes from process to process: sorted keys and a fixed tensor order make the same
    volume the same bytes."""
    volume.validate()
    meta = _file_metadata(volume)
    header: dict[str, object] = {"__metadata__": dict(sorted(meta.items()))}
    blobs, offset = [], 0
    for name in DATA_ORDER:
        dtype, st_dtype, _ = TENSORS[name]
        blob = np.ascontiguousarray(getattr(volume, name), dtype=dtype).tobytes()
        header[name] = {
            "dtype": st_dtype,
            "shape": list(getattr(volume, name).shape),
            "data_offsets": [offset, offset + len(blob)],
        }
        blobs.append(blob)
        offset += len(blob)
    text = json.dumps(header, separators=(",", ":"), ensure_ascii=False).encode("utf-8")
    text += b" " * (-len(text) % 8)  # data starts 8-byte aligned, as safetensors pads it
    return b"".join([struct.pack("<Q", len(text)), text, *blobs])


def write_volume(path: str | os.PathLike, volume: Volume) -> str:
    """Write `volume` to `path` atomically (temporary file in the same folder, fsync, rename).

    Fills the metadata keys ``format``, ``format_version``, ``sh_basis``, ``octahedral`` (and
    ``octahedral_formula``, its text), ``lookup_min``/``lookup_max`` (from the fields), and ``created``/``probebake_version`` when
    missing; the others of DESIGN §3 (``depth_max``, ``scene_sha256``, ``bake_params``, ``seed``) must
    be in ``volume.metadata``. Raises VolumeFormatError, writing nothing, on any invalid tensor
    (NaN/Inf included) or metadata. Returns the sha256 (hex) of the file bytes.
    """
    data = _serialise(volume)
    write_atomic(path, data)
    return hashlib.sha256(data).hexdigest()


def _parse_header(data: bytes) -> dict:
    if len(data) < 8:
        raise VolumeFormatError(f"file: {len(data)} bytes is too short for a safetensors header")
    (n,) = struct.unpack("<Q", data[:8])
    if n > _MAX_HEADER_BYTES or 8 + n > len(data):
        raise VolumeFormatError(f"file: header length {n} does not fit the {len(data)}-byte file")
    try:
        header = json.loads(data[8 : 8 + n])
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise VolumeFormatError(f"file: header is not valid JSON ({e})") from e
    if not isinstance(header, dict):
        raise VolumeFormatError("file: header is not a JSON object")
    return header


def read_volume(source: str | os.PathLike | bytes | bytearray | memoryview) -> Volume:
    """Read and validate a `.lpv` file (a path or the file's bytes).

    Raises VolumeFormatError naming the problem: a newer ``format_version`` than this reader knows, a
    missing or unknown tensor, a wrong dtype or shape, a non-finite value, an index out of range,
    missing or malformed metadata. Arrays come back little-endian with the dtypes of DESIGN §3.
    """
    if isinstance(source, bytes | bytearray | memoryview):
        data = bytes(source)
    else:
        data = Path(source).read_bytes()
    header = _parse_header(data)
    meta = header.pop("__metadata__", None)
    if not isinstance(meta, dict) or not all(isinstance(v, str) for v in meta.values()):
        raise VolumeFormatError("metadata: missing or not a string-to-string object")
    _check_metadata(meta)  # before the tensors: a newer version may have other ones
    try:
        _check_shapes(
            {k: tuple(v["shape"]) for k, v in header.items()}, {k: v["dtype"] for k, v in header.items()}
        )
    except (KeyError, TypeError) as e:
        raise VolumeFormatError(f"file: malformed tensor entry in header ({e})") from e
    try:
        tensors = _st_load(data)
    except SafetensorError as e:
        raise VolumeFormatError(f"file: not a valid safetensors file ({e})") from e
    tensors = {k: v.astype(TENSORS[k][0], copy=False) for k, v in tensors.items()}
    _check_tensors(tensors)
    return Volume(
        **tensors,
        lookup_min=np.asarray(json.loads(meta["lookup_min"]), dtype=np.float64),
        lookup_max=np.asarray(json.loads(meta["lookup_max"]), dtype=np.float64),
        metadata=dict(meta),
    )
