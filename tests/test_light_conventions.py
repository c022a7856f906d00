"""DESIGN §2/§4 light conventions through the upload path: settings JSON → loader → bake → volume.

Every `direction` is the direction light travels; `irradiance` is measured facing the light. With no
geometry in the way, next-event estimation is exact, so a light arriving from s gives c_i = E·Y_i(s),
and the L2 truncation of that delta gives E(s) = 17/16·E and E(−s) = 1/16·E.
"""

import numpy as np
import pytest

from lightprobes.layout import points
from lightprobes.sh import irradiance, sh_basis
from worker.api import bake
from worker.loaders import load_scene
from worker.quality import Quality

# one small triangle far away, so nothing shadows or lights the probe at the origin
FAR_TRIANGLE_OBJ = b"v 1000 0 1000\nv 1001 0 1000\nv 1000 0 1001\nf 1 3 2\n"
E = np.array([1.0, 2.0, 3.0])
UP, DOWN = np.array([[0.0, 1.0, 0.0]]), np.array([[0.0, -1.0, 0.0]])

LIGHTS_POINTING_DOWN = {
    "sun": {"sun": {"direction": [0, -1, 0], "irradiance": E.tolist(), "angular_diameter_deg": 0}},
    "directional": {"lights": [{"type": "directional", "direction": [0, -1, 0], "irradiance": E.tolist()}]},
    # intensity / distance² = E at the probe, 2 units below the light
    "spot": {"lights": [{"type": "spot", "position": [0, 2, 0], "direction": [0, -1, 0],
                         "intensity": (4 * E).tolist(), "inner_cone_deg": 10, "outer_cone_deg": 20}]},
    "point": {"lights": [{"type": "point", "position": [0, 2, 0], "intensity": (4 * E).tolist()}]},
}  # fmt: skip


def bake_origin_probe(settings):
    scene = load_scene(FAR_TRIANGLE_OBJ, "far.obj", settings)
    layout = points([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]])
    quality = Quality.from_request("preview", rays_per_probe=64, depth_resolution=4)
    return bake(scene, layout, quality, created="2026-01-01T00:00:00Z").probe_sh[0].astype(np.float64)


@pytest.mark.parametrize("kind", sorted(LIGHTS_POINTING_DOWN))
def test_a_light_pointing_down_lights_the_upward_face_of_a_probe(kind):
    c = bake_origin_probe(LIGHTS_POINTING_DOWN[kind])
    # light arrives from s = −direction = +Y
    np.testing.assert_allclose(c, sh_basis(UP[0])[:, None] * E, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(irradiance(c, UP)[0], 17 / 16 * E, rtol=1e-5)
    np.testing.assert_allclose(irradiance(c, DOWN)[0], 1 / 16 * E, rtol=1e-4)


def test_a_spot_pointing_away_from_the_probe_gives_it_nothing():
    spot = dict(LIGHTS_POINTING_DOWN["spot"]["lights"][0], direction=[0, 1, 0])
    c = bake_origin_probe({"lights": [spot]})
    assert np.abs(c).max() == 0.0
