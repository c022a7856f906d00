"""Light tables for next-event estimation: emissive triangles chosen by power, punctual lights, suns.

Built once per scene (inside `BakeContext`). Emissive triangles are sampled uniformly by area after
choosing one by a discrete pdf: globally by power at path vertices, per probe by an estimate of the
power it receives (`probe_emitter_pmf`), which is what keeps the SH of a small bright light low-variance.

Every table carries `direct` (bool per light): False for a light baked "indirect", whose arrival
straight at the probe is left out while path vertices still see it (DESIGN §4).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lightprobes.sh import LUMINANCE
from worker.sampling import discrete_cdf
from worker.scene import DirectionalLight, PointLight, Scene, SpotLight


@dataclass
class EmitterTable:
    """The emissive triangles of a scene.

    faces        : int64 (E,) face index of each emitter
    radiance     : float64 (E, 3) emitted radiance
    area         : float64 (E,)
    normal       : float64 (E, 3) front normal
    double_sided : bool (E,) emits from both sides
    vertices     : float64 (E, 3, 3)
    power_pmf    : float64 (E,) choice probability at path vertices (∝ luminous power); sums to 1
    power_cdf    : float64 (E,)
    of_face      : int64 (F,) emitter index of each face; -1 for non-emissive faces
    direct       : bool (E,) the probe records this emitter's direct arrival (its material's bake is "all")
    """

    faces: np.ndarray
    radiance: np.ndarray
    area: np.ndarray
    normal: np.ndarray
    double_sided: np.ndarray
    vertices: np.ndarray
    power_pmf: np.ndarray
    power_cdf: np.ndarray
    of_face: np.ndarray
    direct: np.ndarray

    @property
    def count(self) -> int:
        return int(self.faces.shape[0])

    @classmethod
    def build(
        cls, vertices, faces, face_normals, face_areas, face_emission, face_double_sided, face_direct=None
    ):
        """face_direct: bool (F,), False for faces whose emission is baked "indirect"; None: all True."""
        power = (face_emission @ LUMINANCE) * face_areas * np.where(face_double_sided, 2.0, 1.0)
        emissive = np.flatnonzero((power > 0) & np.isfinite(power))
        of_face = np.full(len(faces), -1, dtype=np.int64)
        of_face[emissive] = np.arange(len(emissive))
        p = power[emissive]
        pmf = p / p.sum() if len(p) else p
        direct = np.ones(len(faces), bool) if face_direct is None else np.asarray(face_direct, bool)
        return cls(
            faces=emissive,
            radiance=face_emission[emissive],
            area=face_areas[emissive],
            normal=face_normals[emissive],
            double_sided=face_double_sided[emissive],
            vertices=vertices[faces[emissive]],
            power_pmf=pmf,
            power_cdf=discrete_cdf(pmf),
            of_face=of_face,
            direct=direct[emissive],
        )


def probe_emitter_pmf(emitters: EmitterTable, positions: np.ndarray) -> np.ndarray:
    """Per-probe emitter choice probabilities (B, E), ∝ luminance × the solid angle each emitter subtends
    (area·cos/d², capped at 2π so a probe next to a light does not put everything on it).

    Rows of probes that see no emitter's front side are all zero: those probes skip light sampling.
    Emitters baked "indirect" get zero: the probe leaves their direct arrival out.
    """
    centre = emitters.vertices.mean(axis=1)  # (E, 3)
    d = centre[None, :, :] - positions[:, None, :]  # (B, E, 3)
    d2 = np.maximum(np.einsum("bek,bek->be", d, d), 1e-300)
    # A flat triangle shows its front to every point on one side of its plane, so the centre decides.
    cos_l = -np.einsum("bek,ek->be", d, emitters.normal) / np.sqrt(d2)
    visible = (cos_l > 0) | emitters.double_sided[None]
    cos_l = np.abs(cos_l)
    omega = np.minimum(emitters.area[None] * np.maximum(cos_l, 0.05) / d2, 2.0 * np.pi)
    w = np.where(visible & emitters.direct[None], (emitters.radiance @ LUMINANCE)[None] * omega, 0.0)
    total = w.sum(axis=1, keepdims=True)
    return np.where(total > 0, w / np.where(total > 0, total, 1.0), 0.0)


@dataclass
class PunctualLights:
    """Point and spot lights (spots carry a cone; points have cos_outer = -2 so every direction passes).

    position : float64 (L, 3); intensity : float64 (L, 3) W/sr; axis : float64 (L, 3) unit, the direction
    light travels; cos_inner, cos_outer : float64 (L,); range : float64 (L,), inf when unbounded;
    direct : bool (L,).
    """

    position: np.ndarray
    intensity: np.ndarray
    axis: np.ndarray
    cos_inner: np.ndarray
    cos_outer: np.ndarray
    range: np.ndarray
    direct: np.ndarray

    @property
    def count(self) -> int:
        return int(self.position.shape[0])

    def radiant_intensity(self, light: int, to_point: np.ndarray, dist: np.ndarray) -> np.ndarray:
        """Intensity (k, 3) of `light` toward points at unit directions `to_point` (k, 3), distances (k,),
        with glTF's spot cone falloff and range window (KHR_lights_punctual's recommended formulas)."""
        cd = to_point @ self.axis[light]
        co, ci = self.cos_outer[light], self.cos_inner[light]
        if co > -1.5:
            scale = 1.0 / max(1e-3, ci - co)
            cone = np.clip((cd - co) * scale, 0.0, 1.0) ** 2
        else:
            cone = np.ones_like(cd)
        rng = self.range[light]
        window = np.clip(1.0 - (dist / rng) ** 4, 0.0, 1.0) ** 2 if np.isfinite(rng) else 1.0
        return (cone * window)[:, None] * self.intensity[light][None]


@dataclass
class DirectionalLights:
    """Directional lights and suns. to_light : float64 (S, 3) unit, toward the light (minus the travel
    direction); irradiance : float64 (S, 3); cos_half : float64 (S,), cos of the disc's half-angle
    (1 for a delta light); direct : bool (S,)."""

    to_light: np.ndarray
    irradiance: np.ndarray
    cos_half: np.ndarray
    direct: np.ndarray

    @property
    def count(self) -> int:
        return int(self.to_light.shape[0])


def punctual_lights(scene: Scene) -> tuple[PunctualLights, DirectionalLights]:
    """Split a scene's lights into the two tables."""
    pos, inten, axis, ci, co, rng, p_direct = [], [], [], [], [], [], []
    to_light, irr, cos_half, d_direct = [], [], [], []
    for light in scene.lights:
        if isinstance(light, SpotLight | PointLight):
            p_direct.append(light.bake == "all")
            pos.append(np.asarray(light.position, np.float64))
            inten.append(np.asarray(light.intensity, np.float64))
            rng.append(np.inf if light.range is None or light.range <= 0 else float(light.range))
            if isinstance(light, SpotLight):
                a = np.asarray(light.direction, np.float64)
                axis.append(a / np.linalg.norm(a))
                ci.append(np.cos(np.radians(light.inner_cone_deg)))
                co.append(np.cos(np.radians(light.outer_cone_deg)))
            else:
                axis.append(np.array([0.0, -1.0, 0.0]))
                ci.append(-2.0)
                co.append(-2.0)
        elif isinstance(light, DirectionalLight):
            d_direct.append(light.bake == "all")
            d = np.asarray(light.direction, np.float64)
            to_light.append(-d / np.linalg.norm(d))
            irr.append(np.asarray(light.irradiance, np.float64))
            cos_half.append(np.cos(np.radians(max(0.0, float(light.angular_diameter_deg)) / 2.0)))
    f3 = lambda xs: np.array(xs, np.float64).reshape(-1, 3)  # noqa: E731
    f1 = lambda xs: np.array(xs, np.float64).reshape(-1)  # noqa: E731
    return (
        PunctualLights(f3(pos), f3(inten), f3(axis), f1(ci), f1(co), f1(rng), np.array(p_direct, bool)),
        DirectionalLights(f3(to_light), f3(irr), f1(cos_half), np.array(d_direct, bool)),
    )
