"""Depth maps against distances known in closed form: a sphere around the probe, a plane below it."""

import numpy as np
import pytest
import trimesh

from lightprobes import octahedral
from worker.depth import depth_maps, depth_max_per_probe
from worker.tracer import Tracer

R = 12


def sphere_tracer(radius, centre=(0.0, 0.0, 0.0)):
    # subdivision 6: the facets' deviation from the true sphere is under 1e-4 of the radius
    mesh = trimesh.creation.icosphere(subdivisions=6, radius=1.0)
    vertices = np.asarray(mesh.vertices) * radius + np.asarray(centre)
    return Tracer(vertices, np.asarray(mesh.faces)[:, ::-1])  # inward facing, as a room would be


def plane_tracer(height, half_size, normal=(0.0, 1.0, 0.0)):
    """A square of the plane {x : x·n = -height}, facing the origin; n is normalised."""
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    t = np.cross(n, [0.0, 0.0, 1.0] if abs(n[2]) < 0.9 else [1.0, 0.0, 0.0])
    t /= np.linalg.norm(t)
    b = np.cross(n, t)
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float) * half_size
    v = -height * n + corners[:, :1] * t + corners[:, 1:] * b
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    if np.dot(np.cross(v[1] - v[0], v[2] - v[0]), n) < 0:
        faces = faces[:, ::-1]
    return Tracer(v, faces)


@pytest.mark.parametrize("scale", [1.0, 1e-3, 1e4])
def test_probe_at_sphere_centre_sees_the_radius_in_every_texel(scale):
    radius = 2.0 * scale
    tracer = sphere_tracer(radius)
    depth = depth_maps(tracer, np.zeros((1, 3)), np.array([0]), np.array([10.0 * scale]), R, seed=1)
    assert depth.shape == (1, R, R, 2) and depth.dtype == np.float32
    assert np.allclose(depth[0, ..., 0], radius, rtol=2e-4)
    assert np.allclose(depth[0, ..., 1], radius**2, rtol=4e-4)


def test_distances_beyond_depth_max_are_clamped_exactly():
    tracer = sphere_tracer(5.0)
    depth = depth_maps(tracer, np.zeros((1, 3)), np.array([0]), np.array([3.0]), R, seed=0)
    assert np.all(depth[0, ..., 0] == np.float32(3.0))
    assert np.all(depth[0, ..., 1] == np.float32(9.0))


def texel_distance_range(height, normal, resolution, steps=17):
    """Min and max over each texel (dense sampling of its square) of the distance h / -(d·n) to the
    plane x·n = -h, inf where the direction misses it; float64 (R, R) each, indexed [v][u]."""
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    centres = octahedral.texel_centres(resolution)
    k = (np.arange(steps) / (steps - 1) - 0.5) * (2.0 / resolution)
    offsets = np.stack(np.meshgrid(k, k, indexing="ij"), -1).reshape(-1, 2)
    cos = -octahedral.decode(centres[:, :, None, :] + offsets) @ n
    dist = np.where(cos > 0, height / np.maximum(cos, 1e-300), np.inf)
    return dist.min(axis=-1), dist.max(axis=-1)


@pytest.mark.parametrize("normal", [(0.0, 1.0, 0.0), (0.5, 0.8, -0.2), (-0.3, -0.2, 1.0)])
def test_plane_gives_height_over_cosine_in_the_texels_facing_it(normal):
    h = 0.7
    tracer = plane_tracer(h, half_size=1e4, normal=normal)
    dmax = 5.0
    depth = depth_maps(tracer, np.zeros((1, 3)), np.array([3]), np.array([dmax]), R, seed=2)[0].astype(float)
    lo, hi = texel_distance_range(h, normal, R)
    facing = hi < dmax  # every ray of the texel hits the plane within depth_max
    assert facing.sum() >= 20
    slack = 1e-5
    assert np.all(depth[..., 0][facing] >= lo[facing] * (1 - slack))
    assert np.all(depth[..., 0][facing] <= hi[facing] * (1 + slack))
    assert np.all(depth[..., 1][facing] >= lo[facing] ** 2 * (1 - slack))
    assert np.all(depth[..., 1][facing] <= hi[facing] ** 2 * (1 + slack))
    # the texel straight towards the plane reads close to h itself (1/cos varies little there)
    u, v = octahedral.texel_of(-np.asarray(normal) / np.linalg.norm(normal), R)
    assert depth[v, u, 0] == pytest.approx(h, rel=0.05)
    # texels that look away from the plane see nothing, which counts as depth_max
    away = lo == np.inf
    assert away.sum() >= R * R // 3
    assert np.all(depth[..., 0][away] == np.float32(dmax))
    assert np.all(depth[..., 1][away] == np.float32(dmax**2))


def test_second_moment_is_never_below_the_squared_mean():
    tracer = plane_tracer(0.3, half_size=2.0)
    depth = depth_maps(tracer, np.array([[0.1, 0.0, -0.4]]), np.array([0]), np.array([4.0]), R, seed=5)
    mean, mean2 = depth[0, ..., 0].astype(float), depth[0, ..., 1].astype(float)
    assert np.all(mean2 >= mean**2 * (1 - 1e-6))
    assert np.isfinite(depth).all()


def test_depth_maps_are_deterministic_whatever_the_batch_split():
    tracer = plane_tracer(0.5, half_size=3.0)
    rng = np.random.default_rng(0)
    positions = rng.uniform(-1, 1, (6, 3))
    indices = np.arange(10, 16)
    dmax = np.full(6, 2.0)
    whole = depth_maps(tracer, positions, indices, dmax, R, seed=9)
    again = depth_maps(tracer, positions, indices, dmax, R, seed=9)
    split = np.concatenate([depth_maps(tracer, positions[a:b], indices[a:b], dmax[a:b], R, seed=9)
                            for a, b in ((0, 1), (1, 4), (4, 6))])  # fmt: skip
    assert whole.tobytes() == again.tobytes() == split.tobytes()
    other_seed = depth_maps(tracer, positions, indices, dmax, R, seed=10)
    assert not np.array_equal(whole, other_seed)


def test_resolution_sets_the_tile_size():
    tracer = sphere_tracer(1.0)
    depth = depth_maps(tracer, np.zeros((2, 3)), np.array([0, 1]), np.full(2, 3.0), 4, seed=0)
    assert depth.shape == (2, 4, 4, 2)


def test_depth_max_is_one_and_a_half_times_the_longest_incident_edge():
    positions = np.array([[0.0, 0, 0], [1, 0, 0], [0, 2, 0], [0, 0, 1], [5, 5, 5]])
    tets = np.array([[0, 1, 2, 3]], dtype=np.uint32)
    spacing = np.array([1.0, 1.0, 1.0, 1.0, 4.0])
    dmax = depth_max_per_probe(positions, tets, spacing)
    longest = np.array([2.0, np.sqrt(5), np.sqrt(5), np.sqrt(5), np.nan])
    assert np.allclose(dmax[:4], 1.5 * longest[:4])
    assert dmax[4] == pytest.approx(3.0 * 4.0)  # in no tetrahedron: 3 × its spacing


def test_splitting_the_rays_into_smaller_embree_calls_changes_nothing(monkeypatch):
    import worker.depth as depth

    tracer = plane_tracer(0.5, half_size=3.0)
    positions = np.random.default_rng(2).uniform(-1, 1, (7, 3))
    args = (tracer, positions, np.arange(7), np.full(7, 2.0), R, 4)
    whole = depth_maps(*args)
    monkeypatch.setattr(depth, "MAX_RAYS_PER_CALL", 1000)
    assert depth_maps(*args).tobytes() == whole.tobytes()
