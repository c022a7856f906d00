"""The `.lpv` file: exact round trips, readability without the library, and refusals (DESIGN §3)."""

import hashlib
import json
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import safetensors.numpy
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from lpv_factory import random_volume, tiny_volume

from lightprobes import sh
from lightprobes import volume as lpv
from lightprobes.volume import NO_NEIGHBOUR, Volume, VolumeFormatError, read_volume, write_volume

DTYPES = {"F32": "<f4", "U8": "u1", "U32": "<u4"}


def plain_read(data: bytes):
    """A reader as an engine would write it: struct + json, no safetensors, no probebake."""
    (header_len,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + header_len].decode("utf-8"))
    metadata = header.pop("__metadata__")
    base = 8 + header_len
    tensors = {}
    for name, entry in header.items():
        start, stop = entry["data_offsets"]
        raw = data[base + start : base + stop]
        tensors[name] = np.frombuffer(raw, dtype=DTYPES[entry["dtype"]]).reshape(entry["shape"])
    return tensors, metadata


def assert_same_volume(a: Volume, b: Volume):
    for name in lpv.TENSORS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        assert x.tobytes() == y.tobytes(), name
    np.testing.assert_array_equal(a.lookup_min, b.lookup_min)
    np.testing.assert_array_equal(a.lookup_max, b.lookup_max)


def test_round_trip_is_bit_exact_for_arrays_and_metadata(tmp_path):
    v = random_volume(n_probes=37, n_tets=51, depth_resolution=12, lookup_shape=(3, 4, 5), seed=1)
    v.lookup_min = np.array([-1.0 / 3.0, 1e-300, 12345.678901234567])
    v.lookup_max = np.array([0.1, 0.2, 1e300])
    v.metadata["note"] = "atrium, ünïcode ✓"
    path = tmp_path / "v.lpv"
    digest = write_volume(path, v)
    assert digest == hashlib.sha256(path.read_bytes()).hexdigest()
    back = read_volume(path)
    assert_same_volume(v, back)
    assert {k: back.metadata[k] for k in v.metadata} == v.metadata
    assert back.metadata["format"] == "probebake.lpv" and back.metadata["format_version"] == "1"
    assert back.metadata["sh_basis"] == "meep-l2-cs" and back.metadata["octahedral"] == "y-up-v1"
    assert back.metadata["octahedral_formula"].startswith("y-up-v1: s=|x|+|y|+|z|")
    assert json.loads(back.metadata["lookup_min"]) == v.lookup_min.tolist()
    # Writing what was read gives the same bytes.
    assert back.to_bytes() == path.read_bytes()
    assert_same_volume(Volume.load(path), v)
    assert_same_volume(Volume.from_bytes(memoryview(v.to_bytes())), v)


def test_a_plain_struct_and_json_reader_sees_the_same_tensors_and_metadata():
    v = random_volume(n_probes=9, n_tets=4, depth_resolution=6, lookup_shape=(2, 3, 4), seed=2)
    data = v.to_bytes()
    tensors, metadata = plain_read(data)
    assert set(tensors) == set(lpv.TENSORS)
    for name, array in tensors.items():
        np.testing.assert_array_equal(array, getattr(v, name), err_msg=name)
        assert array.dtype == getattr(v, name).dtype
    assert metadata == read_volume(data).metadata


def test_the_safetensors_library_reads_the_file():
    v = tiny_volume()
    loaded = safetensors.numpy.load(v.to_bytes())
    for name in lpv.TENSORS:
        np.testing.assert_array_equal(loaded[name], getattr(v, name))


def test_data_section_is_aligned_and_tightly_packed():
    data = random_volume(n_probes=5, n_tets=3, depth_resolution=2, lookup_shape=(1, 1, 3)).to_bytes()
    (header_len,) = struct.unpack("<Q", data[:8])
    assert (8 + header_len) % 8 == 0
    header = json.loads(data[8 : 8 + header_len])
    header.pop("__metadata__")
    spans = sorted(e["data_offsets"] for e in header.values())
    assert spans[0][0] == 0 and spans[-1][1] == len(data) - 8 - header_len
    assert all(a[1] == b[0] for a, b in zip(spans, spans[1:], strict=False))
    assert all(e["data_offsets"][0] % 4 == 0 for e in header.values())


def test_same_volume_gives_the_same_bytes_in_another_process(tmp_path):
    script = (
        "import sys; sys.path.insert(0, 'tests'); from lpv_factory import random_volume;"
        "from lightprobes.volume import write_volume;"
        "print(write_volume(sys.argv[1], random_volume(20, 10, 4, (2, 2, 2), seed=3)))"
    )
    root = Path(__file__).resolve().parents[1]
    digests = {
        subprocess.run(
            [sys.executable, "-c", script, str(tmp_path / f"{i}.lpv")],
            cwd=root,
            check=True,
            capture_output=True,
            text=True,
        ).stdout.strip()
        for i in range(2)
    }
    assert len(digests) == 1
    assert (tmp_path / "0.lpv").read_bytes() == (tmp_path / "1.lpv").read_bytes()


def test_writer_fills_created_and_version_when_missing(tmp_path, monkeypatch):
    v = tiny_volume()
    del v.metadata["created"], v.metadata["probebake_version"]
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    meta = read_volume(v.to_bytes()).metadata
    assert meta["created"] == "2023-11-14T22:13:20Z"
    assert meta["probebake_version"]


def test_write_is_atomic_and_a_refused_volume_leaves_the_old_file(tmp_path):
    path = tmp_path / "v.lpv"
    write_volume(path, tiny_volume(seed=1))
    before = path.read_bytes()
    bad = tiny_volume(seed=2)
    bad.probe_sh[2, 4, 1] = np.nan
    with pytest.raises(VolumeFormatError, match="probe_sh: 1 non-finite"):
        write_volume(path, bad)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["v.lpv"]


@pytest.mark.parametrize("name", ["probe_positions", "probe_sh", "probe_depth", "probe_error"])
@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_writer_refuses_non_finite_values_naming_the_tensor(name, value):
    v = tiny_volume()
    getattr(v, name).reshape(-1)[1] = value
    with pytest.raises(VolumeFormatError, match=f"^{name}: 1 non-finite"):
        v.to_bytes()


def test_writer_refuses_wrong_dtype_and_shape_naming_tensor_and_expected_shape():
    v = tiny_volume()
    v.probe_sh = v.probe_sh.astype(np.float64)
    with pytest.raises(VolumeFormatError, match="probe_sh: expected dtype F32, got F64"):
        v.to_bytes()
    v = tiny_volume()
    v.probe_sh = v.probe_sh[:, :8]
    with pytest.raises(
        VolumeFormatError, match=r"probe_sh: expected shape \[N,9,3\] \(N=4\), got \[4, 8, 3\]"
    ):
        v.to_bytes()
    v = tiny_volume()
    v.probe_depth = np.zeros((4, 4, 3, 2), np.float32)
    with pytest.raises(VolumeFormatError, match=r"probe_depth: expected shape \[N,R,R,2\]"):
        v.to_bytes()
    v = tiny_volume()
    v.probe_flags = np.ones(5, np.uint8)
    with pytest.raises(VolumeFormatError, match=r"probe_flags: expected shape \[N\] \(N=4"):
        v.to_bytes()


def test_writer_refuses_indices_out_of_range():
    v = tiny_volume()
    v.tet_vertices[0, 2] = 4
    with pytest.raises(VolumeFormatError, match="tet_vertices: probe index out of range"):
        v.to_bytes()
    v = tiny_volume()
    v.tet_neighbours[0, 1] = 1
    with pytest.raises(VolumeFormatError, match="tet_neighbours"):
        v.to_bytes()
    v = tiny_volume()
    v.lookup[1, 1, 1] = 3
    with pytest.raises(VolumeFormatError, match="lookup"):
        v.to_bytes()
    v = tiny_volume()
    v.lookup[:] = NO_NEIGHBOUR  # allowed: no tet near the cell
    read_volume(v.to_bytes())


def test_writer_refuses_missing_or_bad_metadata():
    v = tiny_volume()
    del v.metadata["scene_sha256"]
    with pytest.raises(VolumeFormatError, match="missing key.*scene_sha256"):
        v.to_bytes()
    v = tiny_volume()
    v.metadata["bake_params"] = "{rays: 3"
    with pytest.raises(VolumeFormatError, match="metadata.bake_params: not valid JSON"):
        v.to_bytes()
    v = tiny_volume()
    v.metadata["seed"] = "seven"
    with pytest.raises(VolumeFormatError, match="metadata.seed"):
        v.to_bytes()
    v = tiny_volume()
    v.metadata["seed"] = 7
    with pytest.raises(VolumeFormatError, match="must be strings"):
        v.to_bytes()
    v = tiny_volume()
    v.lookup_max = np.array([1.0, -0.5, 1.0])
    with pytest.raises(VolumeFormatError, match="lookup_min: must not exceed lookup_max"):
        v.to_bytes()
    v.lookup_max = np.array([1.0, 0.0, 1.0])  # a flat volume: zero extent on one axis is fine
    np.testing.assert_array_equal(read_volume(v.to_bytes()).lookup_max, [1.0, 0.0, 1.0])
    v = tiny_volume()
    v.lookup_min = np.array([0.0, np.nan, 0.0])
    with pytest.raises(VolumeFormatError, match="lookup_min: contains NaN"):
        v.to_bytes()


def rewrite(data: bytes, edit) -> bytes:
    """Apply `edit(header)` to a file's JSON header, keeping its data section."""
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + n])
    edit(header)
    text = json.dumps(header).encode()
    text += b" " * (-len(text) % 8)
    return struct.pack("<Q", len(text)) + text + data[8 + n :]


def test_reader_refuses_a_newer_format_version_naming_both_versions():
    data = rewrite(tiny_volume().to_bytes(), lambda h: h["__metadata__"].update(format_version="2"))
    with pytest.raises(VolumeFormatError, match="format version 2, this reader knows up to 1"):
        read_volume(data)

    # Even when the newer file has other tensors and keys, the version is what the message names.
    def newer(h):
        h["__metadata__"] = {"format": "probebake.lpv", "format_version": "3"}
        h["probe_extra"] = h.pop("probe_error")

    with pytest.raises(VolumeFormatError, match="format version 3"):
        read_volume(rewrite(tiny_volume().to_bytes(), newer))


def test_reader_refuses_what_the_writer_would_refuse():
    good = tiny_volume().to_bytes()

    def set_dtype(h):
        h["probe_error"]["dtype"] = "I32"

    def drop(h):
        del h["lookup"]

    def reshape(h):
        h["probe_sh"]["shape"] = [4, 27]

    def no_meta(h):
        del h["__metadata__"]

    def missing_key(h):
        del h["__metadata__"]["octahedral"]

    def other_basis(h):
        h["__metadata__"]["sh_basis"] = "sloan-l2"

    cases = [
        (set_dtype, "probe_error: expected dtype F32, got I32"),
        (drop, "missing tensor.*lookup"),
        (reshape, r"probe_sh: expected shape \[N,9,3\]"),
        (no_meta, "metadata: missing"),
        (missing_key, "missing key.*octahedral"),
        (other_basis, "metadata.sh_basis: expected 'meep-l2-cs'"),
    ]
    for edit, message in cases:
        with pytest.raises(VolumeFormatError, match=message):
            read_volume(rewrite(good, edit))


def test_reader_refuses_non_finite_values_in_the_file():
    data = bytearray(tiny_volume().to_bytes())
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + n])
    start = 8 + n + header["probe_depth"]["data_offsets"][0]
    data[start : start + 4] = struct.pack("<f", np.inf)
    with pytest.raises(VolumeFormatError, match="probe_depth: 1 non-finite"):
        read_volume(bytes(data))


def test_reader_refuses_truncated_and_garbage_files(tmp_path):
    good = tiny_volume().to_bytes()
    for data, message in [
        (b"", "too short"),
        (good[:5], "too short"),
        (struct.pack("<Q", 10**12) + b"{}", "header length"),
        (struct.pack("<Q", 4) + b"nope", "not valid JSON"),
        (good[:-8], "not a valid safetensors file"),
    ]:
        with pytest.raises(VolumeFormatError, match=message):
            read_volume(data)
    assert issubclass(VolumeFormatError, ValueError)


def docs_javascript_reader() -> str:
    text = (Path(__file__).resolve().parents[1] / "docs" / "volume-format.md").read_text()
    return text.split("```js\n", 1)[1].split("```", 1)[0]


def run_node(folder: Path, driver: str) -> subprocess.CompletedProcess:
    """Run the JavaScript `driver` with Node on folder/v.lpv."""
    (folder / "read.js").write_text(driver)
    command = ["node", str(folder / "read.js"), str(folder / "v.lpv")]
    return subprocess.run(command, capture_output=True, text=True, timeout=60)


@pytest.mark.skipif(shutil.which("node") is None, reason="needs Node.js")
def test_the_javascript_reader_in_the_docs_reads_the_file_and_evaluates_irradiance(tmp_path):
    v = random_volume(n_probes=6, n_tets=5, depth_resolution=3, lookup_shape=(2, 3, 4), seed=5)
    write_volume(tmp_path / "v.lpv", v)
    normal = [0.48, -0.6, 0.64]
    driver = docs_javascript_reader() + (
        "const fs = require('fs');\n"
        "const b = fs.readFileSync(process.argv[2]);\n"
        "const vol = readLpv(b.buffer.slice(b.byteOffset, b.byteOffset + b.byteLength));\n"
        "const out = {meta: vol.meta, lookupMin: vol.lookupMin, tensors: {}, "
        f"irradiance: probeIrradiance(vol, 4, {json.dumps(normal)})}};\n"
        "for (const [k, t] of Object.entries(vol.tensors)) out.tensors[k] = {shape: t.shape, data: Array.from(t.data)};\n"
        "console.log(JSON.stringify(out));\n"
    )
    run = run_node(tmp_path, driver)
    assert run.returncode == 0, run.stderr
    out = json.loads(run.stdout)
    back = read_volume(tmp_path / "v.lpv")
    assert out["meta"] == back.metadata
    assert out["lookupMin"] == v.lookup_min.tolist()
    for name in lpv.TENSORS:
        array = getattr(v, name)
        assert out["tensors"][name]["shape"] == list(array.shape)
        np.testing.assert_array_equal(
            np.array(out["tensors"][name]["data"], dtype=array.dtype), array.reshape(-1)
        )
    expected = sh.irradiance(v.probe_sh[4].astype(np.float64), [normal])[0]
    # The docs' constants have 9 digits: agreement to ~1e-9 of the coefficients' size.
    np.testing.assert_allclose(out["irradiance"], expected, rtol=0, atol=1e-8 * np.abs(v.probe_sh[4]).sum())


@pytest.mark.skipif(shutil.which("node") is None, reason="needs Node.js")
def test_the_javascript_reader_in_the_docs_refuses_a_newer_version(tmp_path):
    data = rewrite(tiny_volume().to_bytes(), lambda h: h["__metadata__"].update(format_version="2"))
    (tmp_path / "v.lpv").write_bytes(data)
    driver = docs_javascript_reader() + (
        "const b = require('fs').readFileSync(process.argv[2]);\n"
        "readLpv(b.buffer.slice(b.byteOffset, b.byteOffset + b.byteLength));\n"
    )
    run = run_node(tmp_path, driver)
    assert run.returncode != 0 and "format_version 2" in run.stderr


f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)  # subnormals, ±0 and ±max included


@settings(max_examples=40, deadline=None)
@given(
    st.integers(1, 6),
    st.integers(0, 5),
    st.integers(1, 4),
    st.tuples(st.integers(1, 3), st.integers(1, 3), st.integers(1, 3)),
    st.data(),
)
def test_round_trip_property_any_sizes_and_float_values(n, t, r, lookup_shape, data):
    v = random_volume(n_probes=n, n_tets=max(t, 1), depth_resolution=r, lookup_shape=lookup_shape, seed=n)
    if t == 0:
        v.tet_vertices = np.zeros((0, 4), np.uint32)
        v.tet_neighbours = np.zeros((0, 4), np.uint32)
        v.lookup[:] = NO_NEIGHBOUR
    v.probe_sh = data.draw(arrays(np.float32, (n, 9, 3), elements=f32))
    v.probe_positions = data.draw(arrays(np.float32, (n, 3), elements=f32))
    back = read_volume(v.to_bytes())
    assert_same_volume(v, back)
    assert back.to_bytes() == v.to_bytes()
