"""Every real scene in the shared folder beside the checkout bakes with no hand edits."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lightprobes.layout import grid
from lightprobes.sh import irradiance
from lightprobes.volume import FLAG_VALID, read_volume
from worker.api import bake_file
from worker.loaders import load_scene_file
from worker.quality import Quality

ROOT = Path(__file__).resolve().parents[1]
SHARED_SCENES = ROOT.parent / "shared" / "scenes"
SCENE_SUFFIXES = (".glb", ".gltf", ".obj", ".ply")


def shared_scene_files() -> list[Path]:
    files = []
    for folder in sorted(p for p in SHARED_SCENES.glob("*") if p.is_dir()):
        files += sorted(f for f in folder.iterdir() if f.suffix.lower() in SCENE_SUFFIXES)
    return files


def test_the_shared_scenes_are_there():
    # CI lays shared/ beside the clone; without it the parametrised bakes below would silently be none.
    assert shared_scene_files(), f"no scenes under {SHARED_SCENES}"


@pytest.mark.parametrize("path", shared_scene_files(), ids=lambda p: p.parent.name)
def test_each_shared_scene_bakes_into_a_finite_lit_volume(path, tmp_path):
    scene = load_scene_file(path)
    lo, hi = scene.bounds
    inset = 0.05 * (hi - lo)
    layout = grid(lo + inset, hi - inset, resolution=(3, 3, 3))
    out = tmp_path / "scene.lpv"
    bake_file(path, layout, Quality.from_request("preview"), out)

    volume = read_volume(out)
    assert volume.probe_count == layout.probe_count
    valid = (volume.probe_flags & FLAG_VALID) != 0
    assert valid.sum() >= layout.probe_count // 2
    for name in ("probe_positions", "probe_sh", "probe_depth", "probe_error"):
        assert np.isfinite(getattr(volume, name)).all(), name
    # Emitters or lights in the scene must light it: every valid probe sees some irradiance.
    if any(m.emission.any() for m in scene.materials) or scene.lights:
        e = irradiance(volume.probe_sh[valid].astype(np.float64), np.eye(3))
        assert (e.sum(axis=(1, 2)) > 0).all()


def test_the_bundled_cornell_box_is_the_shared_original_unedited():
    for name in ("CornellBox-Original.obj", "CornellBox-Original.mtl"):
        shipped = (ROOT / "examples" / "cornell-box" / name).read_bytes()
        assert shipped == (SHARED_SCENES / "cornell-box-original" / name).read_bytes()
