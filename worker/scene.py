"""The scene as the tracer sees it: flat triangles, per-triangle materials, lights and a sky.

Loaders (glTF, OBJ+MTL, PLY) produce a `Scene`; `Scene.to_bytes`/`from_bytes` move it between
processes and into the content-addressed store, keyed by `Scene.sha256`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


class SceneError(ValueError):
    """The scene (or its settings) is unusable. `field` names the part, e.g. ``"settings.sky.radiance"``."""

    def __init__(self, field: str, reason: str):
        super().__init__(f"{field}: {reason}")
        self.field = field
        self.reason = reason


@dataclass
class Material:
    name: str
    albedo: np.ndarray  # float64 (3,) diffuse reflectance in [0, 1)
    emission: np.ndarray  # float64 (3,) radiance W/m²/sr, emitted from the front face (both if double_sided)
    double_sided: bool = True


@dataclass
class PointLight:
    position: np.ndarray  # (3,)
    intensity: np.ndarray  # (3,) W/sr
    range: float | None = None  # glTF range: contribution is zero beyond it


@dataclass
class SpotLight:
    position: np.ndarray
    direction: np.ndarray  # unit, the direction light travels
    intensity: np.ndarray  # (3,) W/sr on the axis
    inner_cone_deg: float
    outer_cone_deg: float
    range: float | None = None


@dataclass
class DirectionalLight:
    direction: np.ndarray  # unit, the direction light travels (glTF)
    irradiance: np.ndarray  # (3,) W/m² on a surface facing the light
    angular_diameter_deg: float = 0.0  # 0: a delta light; the sun of settings may have a disc


@dataclass
class Sky:
    """Radiance arriving from directions that hit nothing.

    type: "black" | "uniform" | "gradient" | "equirect"
    uniform: radiance (3,); gradient: zenith, horizon, ground (3,) each;
    equirect: image float32 (H, W, 3) (row 0 = +Y, longitude from +X towards +Z... see loader docs) × scale
    """

    type: str = "black"
    radiance: np.ndarray | None = None
    zenith: np.ndarray | None = None
    horizon: np.ndarray | None = None
    ground: np.ndarray | None = None
    image: np.ndarray | None = None
    scale: float = 1.0


@dataclass
class Scene:
    """vertices: float64 (V, 3); faces: int32 (F, 3); face_material: int32 (F,) index into materials.

    Degenerate (zero-area) triangles are already dropped by the loader and counted in `warnings`.
    `lights` holds punctual lights and the sun (a DirectionalLight with angular_diameter_deg > 0 is the sun).
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_material: np.ndarray
    materials: list[Material]
    lights: list[PointLight | SpotLight | DirectionalLight] = field(default_factory=list)
    sky: Sky = field(default_factory=Sky)
    warnings: list[str] = field(default_factory=list)
