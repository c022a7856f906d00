"""Placement by lighting error (worker/placement.py `place_by_lighting`, docs/placement.md "By lighting")."""

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from lightprobes.layout import LayoutError
from lightprobes.volume import FLAG_VALID
from worker.classify import classify_probes
from worker.loaders import load_scene_file
from worker.placement import SEPARATION, AutoParams, budget_grid, params_from_spec, place_by_lighting, placer
from worker.scene import Material, Scene, Sky
from worker.tracer import Tracer

ROOT = Path(__file__).resolve().parents[1]
CORNELL = ROOT / "examples" / "cornell-box" / "CornellBox-Original.obj"
BUDGET = 120


def small(**overrides) -> AutoParams:
    """A tiny deciding bake: few validation points, few rays (noise is accounted for)."""
    values = {"max_probes": BUDGET, "target_error": 1e-3, "validation_points": 256, "decision_rays": 64, **overrides}
    return AutoParams(**values)


@pytest.fixture(scope="module")
def cornell():
    return load_scene_file(CORNELL)


@pytest.fixture(scope="module")
def lit(cornell):
    return place_by_lighting(cornell, small())


def test_the_same_scene_parameters_and_seed_give_the_same_positions_bit_for_bit(cornell, lit):
    again = place_by_lighting(cornell, small())
    assert again.positions.tobytes() == lit.positions.tobytes()
    other = place_by_lighting(cornell, small(seed=7))  # the seed draws the validation points and the rays
    assert other.positions.tobytes() != lit.positions.tobytes()


def test_inserted_probes_lower_the_estimated_error_within_the_budget_and_the_report_adds_up(cornell, lit):
    report = lit.lighting
    assert report["kept"] == "lighting" and 0 < report["inserted"] and len(lit.positions) <= BUDGET
    assert report["geometry_probes"] + report["inserted"] == len(lit.positions) == lit.counts["placed"]
    probes = [p["probes"] for p in report["passes"]]
    assert probes == list(np.cumsum([report["geometry_probes"]] + [p["inserted"] for p in report["passes"][:-1]]))
    assert sum(report["inserted_by_material"].values()) == report["inserted"]
    assert set(report["inserted_by_material"]) <= {m.name for m in cornell.materials}
    # the best pass measured is kept, and it is better than geometry alone on the same budget
    assert report["error_before"] == report["passes"][0]["error"]
    assert report["error_after"] == min(p["error"] for p in report["passes"]) < report["error_before"]
    assert report["error_after"] <= report.get("geometry_only_error", report["error_after"])
    # short of the target the budget's grid is tried as well; met, it is not (nor geometry alone)
    assert lit.grid is None and ("grids" in report) == (not report["met"])
    assert all(report["error_after"] <= g["error"] for g in report.get("grids", []))
    assert any("by lighting error" in w for w in lit.warnings)


def test_inserted_probes_are_in_free_air_and_apart_from_every_other_probe(cornell, lit):
    inserted = lit.positions[lit.lighting["geometry_probes"]:]
    classified = classify_probes(Tracer(cornell.vertices, cornell.faces), inserted)
    assert np.all((classified.flags & FLAG_VALID) != 0)
    lo, hi = cornell.bounds
    min_spacing = float((hi - lo).max()) / 8 / 4  # the defaults: max_spacing = extent / 8, min = max / 4
    distance = cKDTree(lit.positions).query(inserted, k=2)[0][:, 1]
    assert distance.min() >= SEPARATION * min_spacing * (1 - 1e-9)
    assert np.all((inserted >= lo) & (inserted <= hi))


def floor_under_sky() -> Scene:
    """A 100 × 100 floor of 1-unit quads (albedo 0.5) under a uniform sky of radiance 1. Over the middle
    every point sees the same sky above and the same floor below, so the light field is the same SH at
    every height: a volume there is exact, and any disagreement with traced light is noise."""
    n = 100
    x, z = np.meshgrid(np.linspace(-50, 50, n + 1), np.linspace(-50, 50, n + 1), indexing="ij")
    vertices = np.stack([x.ravel(), np.zeros(x.size), z.ravel()], axis=1)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    a = (i * (n + 1) + j).ravel()
    b, c, d = a + 1, a + n + 1, a + n + 2
    faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)]).astype(np.int32)  # normals +y
    grey = Material("floor", np.full(3, 0.5), np.zeros(3))
    return Scene(vertices, faces, np.zeros(len(faces), np.int32), [grey],
                 sky=Sky(type="uniform", radiance=np.ones(3)))


def test_noise_alone_asks_for_no_probes():
    scene = floor_under_sky()
    assert np.allclose(Tracer(scene.vertices, scene.faces).face_normals[:, 1], 1.0)
    bounds = {"bounds_min": np.array([-1.0, -0.05, -1.0]), "bounds_max": np.array([1.0, 1.0, 1.0])}
    placed = place_by_lighting(scene, small(target_error=1e-4, max_probes=400, **bounds))
    report = placed.lighting
    assert report["validation_points"] > 100
    # an unreachable target: were the noise not taken out, every pass would insert its full share
    assert report["error_before"] < 0.02
    assert report["inserted"] < 8


def test_auto_seed_and_target_error_are_read_and_bad_ones_refused_naming_the_field():
    params = params_from_spec({"target_error": 0.05, "seed": 3, "max_probes": 10})
    assert (params.target_error, params.seed, params.max_probes) == (0.05, 3, 10)
    assert params_from_spec({}).seed == 0
    for auto, field in [({"seed": -1}, "auto.seed"), ({"seed": 1.5}, "auto.seed"), ({"seed": True}, "auto.seed"),
                        ({"target_error": 0}, "auto.target_error"), ({"target_error": "x"}, "auto.target_error")]:
        with pytest.raises(LayoutError) as e:
            params_from_spec(auto)
        assert e.value.field == field


def test_the_budget_grids_are_within_the_budget_and_no_finer_than_min_spacing():
    lo, hi = np.array([0.0, 0.0, 0.0]), np.array([4.0, 2.0, 1.0])
    for budget in (8, 30, 343, 5000):
        g = budget_grid(lo, hi, budget, min_spacing=0.05)
        n = np.asarray(g.grid_shape) + 1  # probes per axis
        assert g.is_grid and g.probe_count == np.prod(n) <= budget and n.min() >= 2
        cell = (hi - lo) / n
        np.testing.assert_allclose(g.grid_min, lo + cell / 2)  # half a cell off each wall
        np.testing.assert_allclose(g.grid_max, hi - cell / 2)
        assert budget == 8 or cell.max() / cell.min() < 2  # near cubes, where two probes an axis allow it
    assert budget_grid(lo, hi, 5000, min_spacing=0.5).grid_shape == (7, 3, 1)  # 8 x 4 x 2 cells of 0.5
    assert budget_grid(lo, hi, 7, min_spacing=0.05) is None  # not two probes an axis
    # "bounds": on the corners of cells over the bounds less 1% a side, the same limits
    inner_lo, inner_hi = lo + 0.01 * (hi - lo), hi - 0.01 * (hi - lo)
    for budget in (8, 30, 343, 5000):
        g = budget_grid(lo, hi, budget, min_spacing=0.05, align="bounds")
        n = np.asarray(g.grid_shape) + 1
        assert g.probe_count == np.prod(n) <= budget and n.min() >= 2
        np.testing.assert_allclose(g.grid_min, inner_lo)
        np.testing.assert_allclose(g.grid_max, inner_hi)
        step = (inner_hi - inner_lo) / (n - 1)
        assert budget == 8 or step.max() / step.min() < 2
    assert budget_grid(lo, hi, 5000, min_spacing=0.5, align="bounds").grid_shape == (7, 3, 1)  # 0.56, 0.65, 0.98


def plain_room():
    """The Cornell box without its two blocks: light that changes smoothly across the room."""
    box = load_scene_file(CORNELL)
    names = [m.name for m in box.materials]
    keep = ~np.isin(np.asarray(box.face_material), [names.index("shortBox"), names.index("tallBox")])
    return Scene(box.vertices, box.faces[keep], np.asarray(box.face_material)[keep], box.materials, sky=box.sky)


def test_in_a_plain_room_the_budget_grid_is_kept_and_its_bake_reads_on_the_lattice():
    from lightprobes.layout import grid, layout_from_spec
    from lightprobes.sampler import layout_grid
    from worker.api import bake
    from worker.quality import Quality

    room = plain_room()
    auto = {"max_probes": 216, "target_error": 1e-3}
    placed = place_by_lighting(room, params_from_spec(auto))
    report = placed.lighting
    # the lattice of the 6 x 6 x 6 grid over the bounds less 1% estimates lower than every insertion
    # pass measured, and than the other grids: its probes on the mesh, and the cell centres either way
    kept = report["kept_grid"]
    assert report["kept"] == "grid" and (kept["align"], kept["read"], kept["resolution"]) == ("bounds", "lattice", [5, 5, 5])
    assert {(g["align"], g["read"]) for g in report["grids"]} == {(a, r) for a in ("centres", "bounds")
                                                                 for r in ("lattice", "mesh", "refined lattice")}
    assert report["error_after"] == kept["error"] == min(g["error"] for g in report["grids"])
    assert kept["error"] < min(p["error"] for p in report["passes"])
    assert report["error_after"] < report["geometry_only_error"] and report["inserted"] == 0
    spec = placed.grid
    np.testing.assert_array_equal(placed.positions, grid(spec["min"], spec["max"], spec["resolution"]).positions)
    # through a layout body: a whole grid, whose bake names it, so /sample blends on its lattice
    layout = layout_from_spec({"auto": auto}, place=placer(room))
    assert layout.grid_shape == (5, 5, 5) and any("uniform 6x6x6 grid" in w for w in layout.warnings)
    volume = bake(room, layout, Quality(rays_per_probe=32, depth_resolution=8))
    assert layout_grid(volume) is not None
    # with a hand-placed point, a grid of the user's or removals the grid is not tried: the layout
    # would not be a whole grid, nor read on a lattice
    hand = place_by_lighting(room, params_from_spec(auto), hand_points=np.array([[0.0, 1.0, 0.0]]))
    assert "grids" not in hand.lighting and hand.grid is None
    box = {"min": [-0.5, 0.5, -0.5], "max": [0.5, 1.5, 0.5], "resolution": [1, 1, 1]}
    for joined in ({"grid": box}, {"remove": [0]}):
        place = placer(room)
        layout = layout_from_spec({"auto": auto, **joined}, place=place)
        assert layout.grid_shape is None and "grids" not in place.lighting
        assert place.lighting["kept"] in ("lighting", "geometry")  # insertions or geometry alone, no grid


def test_a_budget_grid_with_every_probe_inside_geometry_is_no_candidate():
    import trimesh

    # 64 solid cubes around the cell centres of the 4 x 4 x 4 budget grid, in a dimly glowing room
    centres = np.array([-0.7125, -0.2375, 0.2375, 0.7125])
    cubes = [trimesh.creation.box(extents=(0.4, 0.4, 0.4)).apply_translation((x, y, z))
             for x in centres for y in centres for z in centres]
    room = trimesh.creation.box(extents=(1.9, 1.9, 1.9))
    room.invert()
    mesh = trimesh.util.concatenate([*cubes, room])
    material = np.zeros(len(mesh.faces), np.int32)
    material[-len(room.faces):] = 1
    scene = Scene(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int32), material,
                  [Material("grey", np.full(3, 0.5), np.zeros(3)), Material("glow", np.full(3, 0.5), np.full(3, 0.5))])
    lo, hi = (np.asarray(b, np.float64) for b in scene.bounds)
    np.testing.assert_allclose(np.unique(budget_grid(lo, hi, 64, 0.01).positions), centres)
    placed = place_by_lighting(scene, AutoParams(max_probes=64, target_error=1e-3))
    # the cell centres give no candidate either way; the grid over the bounds (its probes in the air
    # between the cubes) is measured, and the placement goes on
    uniform = {(g["align"], g["read"]) for g in placed.lighting["grids"] if g["read"] != "refined lattice"}
    assert uniform == {("bounds", "lattice"), ("bounds", "mesh")}
    assert 0 < len(placed.positions) <= 64


def test_a_refined_grid_splits_the_cells_where_its_lattice_and_the_split_one_disagree_most(cornell):
    """`refined_grid`: a base grid on a share of the budget, its cells split where the surface light of
    the base and of the base split everywhere differ most, within the budget; its bake names the split
    cells, and /sample reads their added probes."""
    from lightprobes.layout import refine
    from lightprobes.sampler import lattice_nodes, sample
    from worker.api import bake
    from worker.integrator import BakeContext
    from worker.lighting import LUMINANCE
    from worker.placement import REFINED_BASE_SHARE, _DecisionBake, refined_grid, validation_points
    from worker.quality import Quality

    ctx = BakeContext.from_scene(cornell)
    quality = Quality(rays_per_probe=64, depth_resolution=8)
    baker = _DecisionBake(ctx, quality, cornell.sha256)
    lo, hi = (np.asarray(b, np.float64) for b in cornell.bounds)
    viewpoints = budget_grid(lo, hi, 64, 0.01).positions
    points, normals, _ = validation_points(ctx.tracer, cornell, viewpoints, 512, lo, hi, 0.01, np.random.default_rng(1))
    budget = 300
    layout = refined_grid(baker, lo, hi, budget, 0.01, "centres", points, normals)
    base = budget_grid(lo, hi, int(budget * REFINED_BASE_SHARE), 0.02, "centres")
    assert layout.grid_shape == base.grid_shape and 0 < len(layout.grid_refined)
    assert base.probe_count < layout.probe_count <= budget
    np.testing.assert_array_equal(layout.positions[: base.probe_count], base.positions)
    # the cell of the point where the base and the base split everywhere disagree most is split
    shape = np.asarray(base.grid_shape)
    every = refine(base, range(int(np.prod(shape))))
    d2 = (sample(baker.volume(base), points, normals).irradiance @ LUMINANCE
          - sample(baker.volume(every), points, normals).irradiance @ LUMINANCE) ** 2
    t = np.clip(np.floor((points - base.grid_min) / (base.grid_max - base.grid_min) * shape), 0, shape - 1).astype(int)
    worst = t[int(np.argmax(d2))]
    assert int(worst[0] + shape[0] * (worst[1] + shape[1] * worst[2])) in layout.grid_refined
    # where the minimum spacing holds the base back, so that it fits the budget split everywhere, the
    # uniform grid of the half cells is left to the other candidates
    assert refined_grid(baker, lo, hi, 5000, 0.5, "centres", points, normals) is None
    volume = bake(cornell, layout, quality)
    assert lattice_nodes(volume) is not None
    got = sample(volume, points, normals)
    assert np.asarray(got.weights).shape == (len(points), 16) and np.any(np.asarray(got.weights)[:, 8:] > 0)
    assert np.all(np.isfinite(got.irradiance))
