"""Small, deterministic, valid volumes built by hand, for tests of the file format and textures."""

import json

import numpy as np

from lightprobes.volume import NO_NEIGHBOUR, Volume

METADATA = {
    "depth_max": "per probe: 1.5 x the longest edge of its tetrahedra",
    "scene_sha256": "0" * 64,
    "bake_params": json.dumps({"rays_per_probe": 64, "max_bounces": 1}),
    "seed": "7",
    "created": "2026-01-01T00:00:00Z",
    "probebake_version": "0.1.0",
}


def tiny_volume(depth_resolution: int = 4, seed: int = 0) -> Volume:
    """4 probes on the corners of a positively oriented tet, one tet, a 2×2×2 lookup of it."""
    rng = np.random.default_rng(seed)
    r = depth_resolution
    return Volume(
        probe_positions=np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float32),
        probe_sh=rng.normal(size=(4, 9, 3)).astype(np.float32),
        probe_depth=rng.uniform(0, 5, size=(4, r, r, 2)).astype(np.float32),
        probe_flags=np.array([1, 1, 5, 3], dtype=np.uint8),
        probe_error=rng.uniform(0, 0.1, size=4).astype(np.float32),
        tet_vertices=np.array([[0, 1, 2, 3]], dtype=np.uint32),
        tet_neighbours=np.full((1, 4), NO_NEIGHBOUR, dtype=np.uint32),
        lookup=np.zeros((2, 2, 2), dtype=np.uint32),
        lookup_min=np.array([0.0, 0.0, 0.0]),
        lookup_max=np.array([1.0, 1.0, 1.0]),
        metadata=dict(METADATA),
    )


def random_volume(n_probes: int, n_tets: int, depth_resolution: int, lookup_shape, seed: int = 0) -> Volume:
    """Arbitrary (not geometric) but format-valid contents of the given sizes."""
    rng = np.random.default_rng(seed)
    r = depth_resolution
    neighbours = rng.integers(0, n_tets, size=(n_tets, 4)).astype(np.uint32)
    neighbours[rng.random((n_tets, 4)) < 0.2] = NO_NEIGHBOUR
    return Volume(
        probe_positions=rng.uniform(-50, 50, size=(n_probes, 3)).astype(np.float32),
        probe_sh=rng.normal(size=(n_probes, 9, 3)).astype(np.float32),
        probe_depth=rng.uniform(0, 20, size=(n_probes, r, r, 2)).astype(np.float32),
        probe_flags=rng.integers(0, 8, size=n_probes).astype(np.uint8),
        probe_error=rng.uniform(0, 0.2, size=n_probes).astype(np.float32),
        tet_vertices=rng.integers(0, n_probes, size=(n_tets, 4)).astype(np.uint32),
        tet_neighbours=neighbours,
        lookup=rng.integers(0, n_tets, size=lookup_shape).astype(np.uint32),
        lookup_min=np.array([-50.0, -50.0, -50.0]),
        lookup_max=np.array([50.0, 50.0, 50.0]),
        metadata=dict(METADATA),
    )
