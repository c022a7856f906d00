"""Closed boxes whose inside and outside are known by construction, shared by the bake tests."""

import numpy as np

from worker.scene import Material, Scene, Sky
from worker.tracer import Tracer

# A unit cube's 12 triangles, counter-clockwise seen from outside (outward normals).
CUBE_VERTICES = np.array(
    [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float
)
CUBE_FACES = np.array(
    [
        [0, 2, 1], [0, 3, 2],  # z = 0
        [4, 5, 6], [4, 6, 7],  # z = 1
        [0, 1, 5], [0, 5, 4],  # y = 0
        [3, 7, 6], [3, 6, 2],  # y = 1
        [0, 4, 7], [0, 7, 3],  # x = 0
        [1, 2, 6], [1, 6, 5],  # x = 1
    ]
)  # fmt: skip


def box(lo, hi, inward=False):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    faces = CUBE_FACES[:, ::-1] if inward else CUBE_FACES
    return lo + CUBE_VERTICES * (hi - lo), faces.copy()


def merge(*meshes):
    vertices, faces, base = [], [], 0
    for v, f in meshes:
        vertices.append(v)
        faces.append(f + base)
        base += len(v)
    return np.concatenate(vertices), np.concatenate(faces)


def room_with_block(scale=1.0):
    """A 10-unit room (normals inward) holding a closed block (normals outward), clear of the floor."""
    v, f = merge(box([0, 0, 0], [10, 10, 10], inward=True), box([3.5, 0.5, 3.5], [6.5, 3.5, 6.5]))
    return Tracer(v * scale, f)


def room_scene(sky_radiance=None, emission_top=None):
    """`room_with_block` as a Scene: grey walls (albedo 0.5), optionally an emissive ceiling and a sky.

    With `emission_top`, the ceiling (y = 10) emits that radiance downwards.
    """
    v, f = merge(box([0, 0, 0], [10, 10, 10], inward=True), box([3.5, 0.5, 3.5], [6.5, 3.5, 6.5]))
    grey = Material("grey", np.full(3, 0.5), np.zeros(3))
    materials = [grey]
    face_material = np.zeros(len(f), np.int32)
    if emission_top is not None:
        materials.append(Material("light", np.full(3, 0.5), np.asarray(emission_top, float)))
        face_material[6:8] = 1  # the room's y = 10 face
    sky = Sky() if sky_radiance is None else Sky("uniform", radiance=np.asarray(sky_radiance, float))
    return Scene(v, f.astype(np.int32), face_material, materials, sky=sky)
