"""Scene files as one upload: an OBJ goes with its MTL files and their textures, zipped.

The service takes one file per scene (glb, gltf with embedded buffers, ply, or a zip of obj+mtl). A
user points at `room.obj`; this module finds what it references (`mtllib`, then the MTL's `map_*`,
`bump`, `disp`, `norm`, `refl` maps) and zips them under their paths relative to the OBJ's folder, in a
fixed order with fixed timestamps so the same files always give the same bytes.
"""

from __future__ import annotations

import io
import zipfile
from pathlib import Path, PurePosixPath

_MTL_MAP_KEYWORDS = ("map_", "bump", "disp", "decal", "norm", "refl")
_ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)

_MAGIC = (
    (b"glTF", "scene.glb"),
    (b"PK\x03\x04", "scene.zip"),
    (b"ply", "scene.ply"),
)


def scene_payload(scene: str | Path | bytes, filename: str | None = None) -> tuple[str, bytes]:
    """`(filename, bytes)` to upload for a path (file or folder) or raw bytes.

    Raw bytes need a `filename` whose extension names the format, unless they start with a glb, zip
    or ply signature.
    """
    if isinstance(scene, bytes | bytearray | memoryview):
        data = bytes(scene)
        if filename is None:
            filename = next((name for magic, name in _MAGIC if data.startswith(magic)), None)
            if filename is None:
                raise ValueError("filename: needed for raw bytes that are not glb, zip or ply")
        return filename, data
    path = Path(scene)
    if path.is_dir():
        return filename or f"{path.name or 'scene'}.zip", _zip_folder(path)
    if not path.is_file():
        raise FileNotFoundError(f"scene: no such file or folder: {path}")
    if path.suffix.lower() == ".obj":
        return filename or f"{path.stem}.zip", _zip_files(path.parent, obj_dependencies(path))
    return filename or path.name, path.read_bytes()


def obj_dependencies(obj_path: Path) -> list[Path]:
    """The OBJ and every existing file it references through its MTLs, relative to the OBJ's folder.

    References that leave the folder are left out: the service refuses them anyway.
    """
    root = obj_path.parent.resolve()
    found: list[Path] = [obj_path.resolve()]
    for mtl_name in _directive_values(obj_path, ("mtllib",)):
        mtl = _inside(root, mtl_name)
        if mtl is None or mtl in found:
            continue
        found.append(mtl)
        for texture_name in _directive_values(mtl, _MTL_MAP_KEYWORDS):
            texture = _inside(root, texture_name)
            if texture is not None and texture not in found:
                found.append(texture)
    return found


def _directive_values(path: Path, keywords: tuple[str, ...]) -> list[str]:
    values = []
    for line in path.read_text(errors="replace").splitlines():
        words = line.strip().split()
        if len(words) < 2 or not words[0].lower().startswith(keywords):
            continue
        if words[0].lower() == "mtllib":
            values.extend(words[1:])
        else:
            # Map options (`-s 1 1 1`, `-bm 0.5`) come first; the file name is the last word.
            values.append(words[-1])
    return values


def _inside(root: Path, name: str) -> Path | None:
    candidate = (root / name.replace("\\", "/")).resolve()
    if not candidate.is_file() or not candidate.is_relative_to(root):
        return None
    return candidate


def _zip_folder(folder: Path) -> bytes:
    root = folder.resolve()
    files = sorted(p for p in root.rglob("*") if p.is_file() and not p.name.startswith("."))
    if not files:
        raise ValueError(f"scene: folder {folder} holds no files")
    return _zip_files(root, files)


def _zip_files(root: Path, files: list[Path]) -> bytes:
    root = root.resolve()
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as archive:
        for path in sorted(files):
            info = zipfile.ZipInfo(str(PurePosixPath(*path.relative_to(root).parts)), _ZIP_EPOCH)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            archive.writestr(info, path.read_bytes())
    return buffer.getvalue()
