"""The `probebake` command run as a user runs it: a subprocess, its exit code and its messages."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from client_support import BOX_GRID, BOX_LIGHT, BOX_OBJ, FAST, UNIFORM_SKY, shared_service, write_scene

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    live = shared_service(tmp_path_factory)
    yield live
    live.stop()


def probebake(*args: str, cwd: Path, timeout: float = 240, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "client.cli", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, "PYTHONPATH": str(ROOT)}, **kwargs)


def quality_args() -> list[str]:
    return ["--preset", FAST["preset"], "--rays", str(FAST["rays_per_probe"])]


@pytest.fixture
def scene_files(tmp_path: Path) -> tuple[Path, Path]:
    settings = tmp_path / "settings.json"
    settings.write_text(json.dumps(UNIFORM_SKY))
    return write_scene(tmp_path / "scene"), settings


def test_bake_without_url_writes_a_volume_that_inspect_and_sample_read(tmp_path, scene_files, capsys):
    scene, settings = scene_files
    result = probebake("bake", str(scene), "--settings", str(settings), "--grid", "-1,0,-1:1,1,1:1,1,1",
                       *quality_args(), "-o", "out.lpv", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "wrote out.lpv" in result.stdout
    assert "irradiance" in result.stderr, "progress per stage is shown"

    inspected = probebake("inspect", "out.lpv", "--json", cwd=tmp_path)
    assert inspected.returncode == 0, inspected.stderr
    summary = json.loads(inspected.stdout)
    assert summary["probes"] == 8 and summary["valid"] == 8
    assert summary["bounds"] == {"min": [-1.0, 0.0, -1.0], "max": [1.0, 1.0, 1.0]}
    assert summary["metadata"]["format"] == "probebake.lpv"

    from client.cli import main

    assert main(["inspect", str(tmp_path / "out.lpv")]) == 0
    human = capsys.readouterr().out
    assert "8 probes (8 valid" in human and "sh_basis" in human and "meep-l2-cs" in human

    sampled = probebake("sample", "out.lpv", "0", "0.5", "0", "--normal", "1", "0", "0", "--json", cwd=tmp_path)
    assert sampled.returncode == 0, sampled.stderr
    answer = json.loads(sampled.stdout)
    assert set(answer) == {"irradiance", "tet", "probes", "weights"}
    assert sorted(answer["probes"]) == list(range(8))  # a whole grid: its lattice cell's eight corners
    np.testing.assert_allclose(answer["irradiance"], np.pi, rtol=0.05)
    assert answer["tet"] >= 0 and sum(answer["weights"]) == pytest.approx(1.0)


def test_bake_of_the_cornell_box_example_with_spacing_grids_its_bounds(service, tmp_path):
    example = ROOT / "examples" / "cornell-box" / "CornellBox-Original.obj"
    result = probebake("bake", str(example), "--spacing", "0.5", *quality_args(), "--url", service.url,
                       "-o", "cornell.lpv", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    summary = json.loads(probebake("inspect", "cornell.lpv", "--json", cwd=tmp_path).stdout)
    vertices = np.array([[float(v) for v in line.split()[1:4]] for line in example.read_text().splitlines()
                         if line.startswith("v ")])
    cells = np.maximum(1, np.round(np.ptp(vertices, axis=0) / 0.5)).astype(int)
    assert summary["probes"] == int(np.prod(cells + 1))
    # Under the ceiling light, a surface facing up gets more light than one facing down.
    centre = [str(v) for v in vertices.mean(axis=0)]
    up, down = (json.loads(probebake("sample", "cornell.lpv", *centre, "--normal", "0", str(sign), "0", "--json",
                                     cwd=tmp_path).stdout)["irradiance"] for sign in (1, -1))
    assert sum(up) > sum(down) > 0


# three.js format -> channels, type -> bytes per channel: a texture's byte length follows from its size
CHANNELS = {"RGBAIntegerFormat": 4, "RedIntegerFormat": 1, "RGBAFormat": 4, "RGFormat": 2}
CHANNEL_BYTES = {"UnsignedIntType": 4, "FloatType": 4, "HalfFloatType": 2}


def test_bake_with_textures_writes_them_and_their_manifest_and_inspect_lists_the_same(service, tmp_path,
                                                                                      scene_files):
    import hashlib

    from lightprobes.volume import read_volume

    scene, settings = scene_files
    result = probebake("bake", str(scene), "--settings", str(settings), "--grid", "-1,0,-1:1,1,1:1,1,1",
                       *quality_args(), "--url", service.url, "--textures", "tex", "-o", "out.lpv", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    manifest = json.loads((tmp_path / "tex" / "manifest.json").read_text())
    assert f"wrote tex/ ({len(manifest)} textures + manifest.json)" in result.stdout
    names = {entry["name"] for entry in manifest}
    assert {"lpv_t_mesh_vertices", "lpv_t_mesh_neighbours", "lpv_t_mesh_lookup", "lpv_t_probe_positions",
            "lpv_t_probe_data", "lpv_t_probe_depth"} <= names
    assert sorted(p.name for p in (tmp_path / "tex").iterdir()) == sorted(
        [f"{name}.bin" for name in names] + ["manifest.json"])
    for entry in manifest:
        data = (tmp_path / "tex" / f"{entry['name']}.bin").read_bytes()
        assert hashlib.sha256(data).hexdigest() == entry["sha256"] and len(data) == entry["byte_length"]
        texels = entry["width"] * entry["height"] * entry["depth"]
        assert len(data) == texels * CHANNELS[entry["format"]] * CHANNEL_BYTES[entry["type"]], entry["name"]
    # the positions texture holds the file's probes as (x, y, z, 1)
    volume = read_volume(tmp_path / "out.lpv")
    positions = np.frombuffer((tmp_path / "tex" / "lpv_t_probe_positions.bin").read_bytes(), "<f4").reshape(-1, 4)
    np.testing.assert_array_equal(positions[:8, :3], volume.probe_positions)
    assert (positions[:8, 3] == 1).all()

    # inspect makes the textures from the file itself: the same list as the service's manifest
    listed = probebake("inspect", "out.lpv", "--textures", "--json", cwd=tmp_path, timeout=60)
    assert listed.returncode == 0, listed.stderr
    by_name = sorted(json.loads(listed.stdout)["textures"], key=lambda entry: entry["name"])
    assert by_name == sorted(manifest, key=lambda entry: entry["name"])
    human = probebake("inspect", "out.lpv", "--textures", cwd=tmp_path, timeout=60).stdout.splitlines()
    for entry in manifest:
        row = next(line.split() for line in human if line.startswith(entry["name"] + " "))
        size = "x".join(str(entry[k]) for k in ("width", "height", "depth") if k != "depth" or entry[k] > 1)
        assert row == [entry["name"], size, f"{entry['format']}/{entry['type']}", str(entry["byte_length"])]
    assert "textures" not in json.loads(probebake("inspect", "out.lpv", "--json", cwd=tmp_path).stdout)


BAD_INPUT = [
    (["missing.obj", "--spacing", "1"], "SCENE", "no such file"),
    (["{scene}", "--grid", "0,0,0:1,1"], "--grid", "expected MINX,MINY,MINZ:MAXX,MAXY,MAXZ:NX,NY,NZ"),
    (["{scene}", "--spacing", "1", "--points", "p.json"], "--points", "not allowed with argument --spacing"),
    (["{scene}", "--spacing", "1", "--preset", "ultra"], "--preset", "invalid choice: 'ultra'"),
    (["{scene}", "--spacing", "1", "--settings", "{bad_json}"], "--settings", "is not valid JSON"),
    # The same checks, run in this process (faster):
    (["{scene}", "--grid", "0,0,0:1,1,1:2,0,2"], "--grid", "resolution must be three integers >= 1"),
    (["{scene}", "--grid", "0,0,0:nan,1,1:2,2,2"], "--grid", "finite"),
    (["{scene}", "--spacing", "1", "--rays", "0"], "--rays", "must be positive"),
    (["{scene}", "--points", "{bad_points}"], "--points", "point 1 is not three finite numbers"),
    (["{scene}", "--spacing", "1", "-o", "out.png"], "-o", "must be a .lpv file"),
    (["{scene}", "--spacing", "1", "--textures", "{bad_json}"], "--textures", "exists and is not a folder"),
]
SUBPROCESS_CASES = 5


def run_in_process(args: list[str], cwd: Path, capsys, monkeypatch) -> tuple[int, str]:
    from client.cli import main

    monkeypatch.chdir(cwd)
    try:
        code = main(args)
    except SystemExit as exit_:
        code = exit_.code
    return code, capsys.readouterr().err


@pytest.mark.parametrize("case", range(len(BAD_INPUT)))
def test_bad_input_is_one_line_naming_the_argument_with_exit_code_2(tmp_path, scene_files, case, capsys,
                                                                       monkeypatch):
    args, argument, reason = BAD_INPUT[case]
    scene, _ = scene_files
    (tmp_path / "bad.json").write_text("{sky: }")
    (tmp_path / "points.json").write_text("[[0, 0, 0], [1, 2]]")
    names = {"scene": str(scene), "bad_json": "bad.json", "bad_points": "points.json"}
    args = ["bake", *(a.format(**names) for a in args)]
    if "-o" not in args:
        args += ["-o", "out.lpv"]
    if case < SUBPROCESS_CASES:
        result = probebake(*args, cwd=tmp_path, timeout=60)
        code, stderr = result.returncode, result.stderr
    else:
        code, stderr = run_in_process(args, tmp_path, capsys, monkeypatch)
    assert code == 2, stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    assert argument in lines[0] and reason in lines[0]
    assert not (tmp_path / "out.lpv").exists()


def test_inspect_and_sample_refuse_a_file_that_is_not_a_volume(tmp_path):
    (tmp_path / "x.lpv").write_bytes(b"not a safetensors file")
    for args in (["inspect", "x.lpv"], ["sample", "x.lpv", "0", "0", "0"], ["inspect", "none.lpv"]):
        result = probebake(*args, cwd=tmp_path, timeout=60)
        assert result.returncode == 2 and result.stderr.count("\n") == 1, result.stderr
        assert "FILE.lpv" in result.stderr


def test_bake_with_spacing_over_a_flat_floor_lays_probes_one_spacing_above_it(service, tmp_path):
    from conftest import FLOOR_OBJ

    (tmp_path / "floor.obj").write_bytes(FLOOR_OBJ)
    (tmp_path / "sky.json").write_text(json.dumps(UNIFORM_SKY))
    result = probebake("bake", "floor.obj", "--settings", "sky.json", "--spacing", "1", *quality_args(),
                       "--url", service.url, "-o", "floor.lpv", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "flat along y" in result.stderr
    info = json.loads(probebake("inspect", "floor.lpv", "--json", cwd=tmp_path, timeout=60).stdout)
    # x, z: -1..1 at spacing 1 (3 probes each); y: a layer on the floor (relocated off it) and one at 1
    assert info["probes"] == 3 * 2 * 3
    assert 0.0 < info["bounds"]["min"][1] < 0.5 and info["bounds"]["max"][1] == 1.0


def test_inspect_into_a_pipe_closed_early_stops_quietly(tmp_path):
    from lpv_factory import tiny_volume

    from lightprobes.volume import write_volume

    write_volume(tmp_path / "v.lpv", tiny_volume())
    proc = subprocess.Popen([sys.executable, "-m", "client.cli", "inspect", "v.lpv"], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    proc.stdout.close()  # as `probebake inspect v.lpv | head -0` would, before anything is written
    stderr = proc.stderr.read().decode()
    assert proc.wait(60) == 0, stderr
    assert stderr == ""


def test_a_service_error_prints_the_problem_title_and_detail_with_exit_code_1(service, tmp_path):
    (tmp_path / "broken.glb").write_bytes(b"glTF\x02\x00\x00\x00truncated")
    result = probebake("bake", "broken.glb", "--spacing", "1", "--url", service.url, "-o", "out.lpv",
                       cwd=tmp_path, timeout=60)
    assert result.returncode == 1, result.stderr
    assert "The scene cannot be loaded" in result.stderr
    assert result.stderr.strip().splitlines()[-1].count(":") >= 2, "title and detail"


def _as_in_a_terminal() -> None:
    # A shell starts a background job with SIGINT ignored, and the CLI would inherit that when the
    # suite itself runs in the background; a user's Ctrl-C reaches a foreground command.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_ctrl_c_cancels_the_bake_on_the_service_and_exits_130(service, tmp_path):
    box = write_scene(tmp_path / "box", BOX_OBJ, "box.obj")
    (tmp_path / "light.json").write_text(json.dumps(BOX_LIGHT))
    big = {**BOX_GRID, "resolution": [8, 8, 8]}
    grid = ":".join(",".join(str(v) for v in big[k]) for k in ("min", "max", "resolution"))
    process = subprocess.Popen(
        [sys.executable, "-m", "client.cli", "bake", str(box), "--settings", "light.json", "--grid", grid,
         "--preset", "draft", "--rays", "8192", "--url", service.url, "-o", "out.lpv"],
        cwd=tmp_path, stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)}, preexec_fn=_as_in_a_terminal)
    try:
        bake_id = None
        deadline = time.monotonic() + 60
        while bake_id is None and time.monotonic() < deadline:
            line = process.stderr.readline()
            if line.startswith("bake bk_"):
                bake_id = line.split()[1].rstrip(":")
        assert bake_id is not None, "the CLI never announced its bake"
        while httpx.get(f"{service.url}/v1/bakes/{bake_id}").json()["status"] == "queued":
            time.sleep(0.05)
        process.send_signal(signal.SIGINT)
        _, rest = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == 130, rest
    assert f"cancelling bake {bake_id}" in rest
    assert httpx.get(f"{service.url}/v1/bakes/{bake_id}").json()["status"] == "cancelled"
    assert not (tmp_path / "out.lpv").exists()


def test_serve_runs_the_service_on_the_given_port_and_data_dir(tmp_path):
    from conftest import free_port

    port = free_port()
    process = subprocess.Popen([sys.executable, "-m", "client.cli", "serve", "--port", str(port),
                                "--data-dir", "state", "--workers", "1"], cwd=tmp_path,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                               env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                health = httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=1)
                break
            except httpx.TransportError:
                assert process.poll() is None and time.monotonic() < deadline, "serve did not come up"
                time.sleep(0.1)
        assert health.status_code == 200 and health.json()["status"] == "ok"
        assert (tmp_path / "state").is_dir()
    finally:
        process.send_signal(signal.SIGINT)
        process.wait(30)


@pytest.mark.slow
def test_demo_bakes_the_cornell_box_into_a_volume_textures_report_and_preview(tmp_path):
    result = probebake("demo", "--out", "demo", cwd=tmp_path, timeout=300)
    assert result.returncode == 0, result.stderr
    demo = tmp_path / "demo"
    summary = json.loads(probebake("inspect", str(demo / "cornell-box.lpv"), "--json", cwd=tmp_path).stdout)
    assert summary["probes"] == 11 ** 3 and summary["valid"] > 0
    manifest = json.loads((demo / "textures" / "manifest.json").read_text())
    assert {"lpv_t_mesh_vertices", "lpv_t_probe_data", "lpv_t_probe_depth"} <= {t["name"] for t in manifest}
    assert json.loads((demo / "report.json").read_text())["rays_traced"] > 0
    assert (demo / "preview.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for name in ("cornell-box.lpv", "textures", "report.json", "preview.png"):
        assert str(Path("demo") / name) in result.stdout, "the demo says where each file went"
