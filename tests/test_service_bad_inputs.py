"""Bad inputs: each is refused with a problem naming the field and the reason, and nothing is stored.

The cases are the rows of docs/bad-inputs.md; a test holds the table to them.
"""

from __future__ import annotations

import json
import re
import struct
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest
from conftest import FAST_QUALITY, FLOOR_OBJ, SMALL_GRID, UNIFORM_SKY

TABLE = Path(__file__).resolve().parent.parent / "docs" / "bad-inputs.md"
TYPE = "https://probebake.dev/problems/"


def glb(gltf: dict, binary: bytes = b"") -> bytes:
    """A GLB container (header, JSON chunk, optional BIN chunk), as the glTF 2.0 spec lays it out."""
    text = json.dumps(gltf).encode()
    text += b" " * (-len(text) % 4)
    body = struct.pack("<II", len(text), 0x4E4F534A) + text
    if binary:
        binary += b"\0" * (-len(binary) % 4)
        body += struct.pack("<II", len(binary), 0x004E4942) + binary
    return struct.pack("<III", 0x46546C67, 2, 12 + len(body)) + body


def triangle_gltf(uri: str | None) -> dict:
    buffer = {"byteLength": 36} if uri is None else {"uri": uri, "byteLength": 36}
    return {"asset": {"version": "2.0"}, "buffers": [buffer], "bufferViews": [{"buffer": 0, "byteLength": 36}],
            "accessors": [{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3",
                           "min": [0, 0, 0], "max": [1, 1, 0]}],
            "meshes": [{"primitives": [{"attributes": {"POSITION": 0}}]}], "nodes": [{"mesh": 0}],
            "scenes": [{"nodes": [0]}], "scene": 0}


TRIANGLE = struct.pack("<9f", 0, 0, 0, 1, 0, 0, 0, 1, 0)


def upload(client, data, filename, settings=None):
    form = {"settings": settings} if settings is not None else None
    return client.post("/v1/scenes", files={"file": (filename, data)}, data=form)


def scene_id(client) -> str:
    return upload(client, FLOOR_OBJ, "floor.obj", UNIFORM_SKY).json()["id"]


def post_json_bytes(client, path, raw: bytes):
    return client.post(path, content=raw, headers={"content-type": "application/json"})


def bake_on_deleted_scene(client):
    scene = scene_id(client)
    assert client.delete(f"/v1/scenes/{scene}").status_code == 204
    return client.post("/v1/bakes", json={"scene": scene, "layout": SMALL_GRID, "quality": FAST_QUALITY})


def bake_with(client, **quality):
    return client.post("/v1/bakes", json={"scene": scene_id(client), "layout": SMALL_GRID, "quality": quality})


def layout_with_grid(client, **grid):
    return client.post("/v1/layouts", json={"grid": {"min": [0, 0, 0], "max": [1, 1, 1], **grid}})


@dataclass
class Case:
    name: str
    send: Callable
    status: int
    kind: str
    field: str | None


CASES = [
    Case("truncated GLB", lambda c: upload(c, glb(triangle_gltf(None), TRIANGLE)[:40], "t.glb"), 422,
         "invalid-scene", "file"),
    Case("GLB buffer with a URI to /etc/passwd",
         lambda c: upload(c, glb(triangle_gltf("/etc/passwd")), "p.glb"), 422, "invalid-scene",
         "file.buffers[0].uri"),
    Case("GLB buffer with an http URL",
         lambda c: upload(c, glb(triangle_gltf("http://example.com/a.bin")), "u.glb"), 422, "invalid-scene",
         "file.buffers[0].uri"),
    Case("empty file", lambda c: upload(c, b"", "e.obj"), 422, "invalid-scene", "file"),
    Case("settings that are not JSON", lambda c: upload(c, FLOOR_OBJ, "f.obj", "{sky"), 400, "malformed-body",
         "settings"),
    Case("settings with NaN", lambda c: upload(c, FLOOR_OBJ, "f.obj", '{"sky": {"type": "uniform", "radiance": '
                                                                     '[NaN, 1, 1]}}'),
         422, "invalid-scene", "settings.sky.radiance[0]"),
    Case("settings with a negative radiance",
         lambda c: upload(c, FLOOR_OBJ, "f.obj", '{"sky": {"type": "uniform", "radiance": [1, -1, 1]}}'), 422,
         "invalid-scene", "settings.sky.radiance[1]"),
    Case("settings overriding an unknown material",
         lambda c: upload(c, FLOOR_OBJ, "f.obj", '{"materials": {"nope": {"albedo": [1, 1, 1]}}}'), 422,
         "invalid-scene", "settings.materials.nope"),
    Case("NaN in a layout", lambda c: post_json_bytes(
        c, "/v1/layouts", b'{"grid": {"min": [0, NaN, 0], "max": [1, 1, 1], "resolution": [1, 1, 1]}}'), 422,
         "validation", "grid.min[1]"),
    Case("Infinity in layout points", lambda c: post_json_bytes(
        c, "/v1/layouts", b'{"points": [[0, 0, Infinity]]}'), 422, "validation", "points[0][2]"),
    Case("coordinate beyond float32", lambda c: c.post("/v1/layouts", json={"points": [[0, 0, 1e300]]}), 422,
         "validation", "points[0][2]"),
    Case("negative resolution", lambda c: layout_with_grid(c, resolution=[2, -1, 2]), 422, "invalid-layout",
         "grid.resolution[1]"),
    Case("zero spacing", lambda c: layout_with_grid(c, spacing=0), 422, "invalid-layout", "grid.spacing"),
    Case("both resolution and spacing", lambda c: layout_with_grid(c, resolution=[1, 1, 1], spacing=0.5), 422,
         "invalid-layout", "grid.resolution"),
    Case("grid planes float32 cannot tell apart",
         lambda c: c.post("/v1/layouts", json={"grid": {"min": [1e6, 0, 0], "max": [1e6 + 0.01, 1, 1],
                                                         "resolution": 2}}), 422, "invalid-layout", "grid.resolution"),
    Case("removal index out of range",
         lambda c: c.post("/v1/layouts", json={**SMALL_GRID, "remove": [8]}), 422, "invalid-layout", "remove[0]"),
    Case("unknown member in a layout", lambda c: c.post("/v1/layouts", json={**SMALL_GRID, "gird": {}}), 422,
         "validation", "gird"),
    Case("10^9 rays per probe", lambda c: bake_with(c, rays_per_probe=10**9), 422, "limit-exceeded",
         "quality.rays_per_probe"),
    Case("unknown preset", lambda c: bake_with(c, preset="ultra"), 422, "invalid-quality", "quality.preset"),
    Case("negative max_bounces", lambda c: bake_with(c, max_bounces=-1), 422, "invalid-quality",
         "quality.max_bounces"),
    Case("target_error of 2", lambda c: bake_with(c, target_error=2.0), 422, "invalid-quality",
         "quality.target_error"),
    Case("invalid UTF-8 in JSON", lambda c: post_json_bytes(c, "/v1/layouts", b'{"points": [[0, 0, 0]], "\xff": 1}'),
         400, "malformed-body", "body"),
    Case("truncated JSON", lambda c: post_json_bytes(c, "/v1/layouts", b'{"points": [[0, 0'), 400,
         "malformed-body", "body"),
    Case("a bake on a deleted scene", bake_on_deleted_scene, 422, "unknown-reference", "scene"),
    Case("a bake on an unknown layout id", lambda c: c.post("/v1/bakes", json={
        "scene": scene_id(c), "layout": "sha256:" + "0" * 64}), 422, "unknown-reference", "layout"),
    Case("Last-Event-ID that is not a number", lambda c: c.get("/v1/events", headers={"Last-Event-ID": "abc"}), 422,
         "validation", "header.Last-Event-ID"),
]


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_bad_input_is_refused_with_the_field_named(client, case):
    response = case.send(client)
    assert response.status_code == case.status, response.text
    assert response.headers["content-type"].startswith("application/problem+json")
    body = response.json()
    assert body["type"] == TYPE + case.kind, body
    assert body.get("field") == case.field, body
    if case.field is not None:
        assert case.field in body["detail"], body
    assert client.get("/v1/bakes").json()["items"] == [], "a refused request stores no bake"


def _table_rows() -> dict[str, list[str]]:
    rows = {}
    for line in TABLE.read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) >= 4 and cells[0] and not set(cells[0]) <= {"-", ":"} and cells[0] != "input":
            rows[cells[0]] = cells
    return rows


def test_the_bad_inputs_table_lists_every_case_with_its_answer():
    rows = _table_rows()
    for case in CASES:
        assert case.name in rows, f"docs/bad-inputs.md lacks {case.name!r}"
        status, kind, field = rows[case.name][1:4]
        assert status == str(case.status), case.name
        assert kind.strip("`") == case.kind, case.name
        assert re.sub(r"[`\\]", "", field) == (case.field or "—"), case.name
