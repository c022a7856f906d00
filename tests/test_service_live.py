"""The service on a live uvicorn (a subprocess on a free port): SSE, downloads, limits while streaming."""

from __future__ import annotations

import hashlib
import json
import os
import select
import signal
import socket
import time

import httpx
import numpy as np
import pytest
from conftest import FAST_QUALITY, FLOOR_OBJ, ROOT, SMALL_GRID, UNIFORM_SKY, LiveService, sse_events


def api(service) -> httpx.Client:
    return httpx.Client(base_url=service.url, timeout=60)


def upload_floor(client) -> str:
    response = client.post("/v1/scenes", files={"file": ("floor.obj", FLOOR_OBJ)}, data={"settings": UNIFORM_SKY})
    assert response.status_code in (200, 201), response.text
    return response.json()["id"]


def start_bake(client, scene, quality=FAST_QUALITY, layout=SMALL_GRID) -> str:
    response = client.post("/v1/bakes", json={"scene": scene, "layout": layout, "quality": quality})
    assert response.status_code == 202, response.text
    return response.json()["id"]


def read_events(client, path, headers=None, stop_after=None):
    """The events (pings left out) of one connection, until the stream ends or `stop_after` were read."""
    events = []
    with client.stream("GET", path, headers=headers or {}) as response:
        assert response.status_code == 200, response.read()
        for event in sse_events(response.iter_lines()):
            if "id" in event:
                event.pop("retry", None)  # sent on each connection's first event
                events.append(event)
                if stop_after is not None and len(events) >= stop_after:
                    break
    return events


EXAMPLES = ROOT / "examples"
# the bundled white furnace: albedo 0.5 and emission 1 everywhere inside a closed box, so with one
# bounce (max_bounces 1) the radiance is 1 + 0.5 in every direction and irradiance is 1.5 π
FURNACE_IRRADIANCE = 1.5 * np.pi
FURNACE_LAYOUT = {"grid": {"min": [-0.5, -0.5, -0.5], "max": [0.5, 0.5, 0.5], "resolution": [1, 1, 1]}}


@pytest.fixture(scope="module")
def baked(tmp_path_factory):
    """One live service and one finished bake of the bundled furnace, shared by the read-only tests."""
    service = LiveService(tmp_path_factory.mktemp("baked") / "data",
                          {"PROBEBAKE_WORKERS": "1", "PROBEBAKE_SSE_PING_SECONDS": "0.5", "PROBEBAKE_TOKENS": ""})
    service.start()
    client = api(service)
    furnace = (EXAMPLES / "furnace" / "furnace.glb").read_bytes()
    scene = client.post("/v1/scenes", files={"file": ("furnace.glb", furnace)}).json()["id"]
    bake = start_bake(client, scene, quality={"preset": "preview", "rays_per_probe": 4096, "max_bounces": 1},
                      layout=FURNACE_LAYOUT)
    events = read_events(client, f"/v1/bakes/{bake}/events")
    yield service, client, bake, events
    client.close()
    service.stop()


def test_a_bake_streams_state_progress_and_done_in_order_with_dense_ids(baked):
    _, client, bake, events = baked
    assert [int(e["id"]) for e in events] == list(range(1, len(events) + 1))
    data = [json.loads(e["data"]) for e in events]
    assert [d["status"] for e, d in zip(events, data, strict=True) if e["event"] == "state"] == ["queued", "running"]
    assert events[-1]["event"] == "done" and data[-1]["status"] == "succeeded", data[-1]
    stages = [d["stage"] for e, d in zip(events, data, strict=True) if e["event"] == "progress"]
    order = [s for i, s in enumerate(stages) if i == 0 or stages[i - 1] != s]
    assert order == ["prepare", "irradiance", "depth", "assemble"]
    status = client.get(f"/v1/bakes/{bake}").json()
    assert status["status"] == "succeeded" and status["progress"] == 1.0
    assert all(s["done"] == s["total"] > 0 for s in status["stages"])


def test_reconnecting_with_last_event_id_gets_exactly_the_missed_events(baked):
    _, client, bake, events = baked
    for cut in (1, 3, len(events) - 1):
        first = read_events(client, f"/v1/bakes/{bake}/events", stop_after=cut)
        rest = read_events(client, f"/v1/bakes/{bake}/events", headers={"Last-Event-ID": first[-1]["id"]})
        assert first + rest == events
    assert read_events(client, f"/v1/bakes/{bake}/events", headers={"Last-Event-ID": events[-1]["id"]}) == []


def test_volume_download_has_a_strong_sha256_etag_ranges_and_304(baked):
    _, client, bake, _ = baked
    response = client.get(f"/v1/bakes/{bake}/volume")
    assert response.status_code == 200
    sha = hashlib.sha256(response.content).hexdigest()
    assert response.headers["etag"] == f'"{sha}"'
    assert "immutable" in response.headers["cache-control"]
    assert response.headers["accept-ranges"] == "bytes"
    part = client.get(f"/v1/bakes/{bake}/volume", headers={"Range": "bytes=0-7"})
    assert part.status_code == 206 and part.content == response.content[:8]
    header_length = int.from_bytes(part.content, "little")
    assert json.loads(response.content[8:8 + header_length])["__metadata__"]["format"] == "probebake.lpv"
    tail = client.get(f"/v1/bakes/{bake}/volume", headers={"Range": "bytes=-10"})
    assert tail.status_code == 206 and tail.content == response.content[-10:]
    several = client.get(f"/v1/bakes/{bake}/volume", headers={"Range": "bytes=0-3,16-19"})
    assert several.status_code == 206
    assert several.headers["content-type"].startswith("multipart/byteranges")
    assert response.content[0:4] in several.content and response.content[16:20] in several.content
    cached = client.get(f"/v1/bakes/{bake}/volume", headers={"If-None-Match": f'"{sha}"'})
    assert cached.status_code == 304 and cached.content == b""
    outside = client.get(f"/v1/bakes/{bake}/volume", headers={"Range": f"bytes={len(response.content) + 5}-"})
    assert outside.status_code == 416
    assert outside.headers["content-type"].startswith("application/problem+json")


def test_textures_manifest_sha256_matches_each_downloaded_texture(baked):
    _, client, bake, _ = baked
    manifest = client.get(f"/v1/bakes/{bake}/textures").json()["textures"]
    names = {t["name"] for t in manifest}
    assert {"lpv_t_mesh_vertices", "lpv_t_probe_positions", "lpv_t_probe_data"} <= names
    for texture in manifest:
        response = client.get(f"/v1/bakes/{bake}/textures/{texture['name']}")
        assert response.status_code == 200
        assert len(response.content) == texture["byte_length"]
        assert hashlib.sha256(response.content).hexdigest() == texture["sha256"]
        assert response.headers["etag"] == f'"{texture["sha256"]}"'
    assert client.get(f"/v1/bakes/{bake}/textures/no_such_texture").status_code == 404


def test_sample_gives_the_furnace_irradiance_and_matches_the_cpu_sampler_on_the_download(baked, tmp_path):
    from lightprobes.sampler import sample
    from lightprobes.volume import read_volume

    _, client, bake, _ = baked
    path = tmp_path / "v.lpv"
    path.write_bytes(client.get(f"/v1/bakes/{bake}/volume").content)
    axes = [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -2, 0], [0, 0, 1], [0, 0, -1]]
    points = [[0.0, 0.0, 0.0], [0.2, 0.1, -0.3], [-0.4, 0.4, 0.4], [0.1, -0.2, 0.0], [0.3, 0.3, 0.3], [0, 0, 0]]
    normals = axes
    response = client.post(f"/v1/bakes/{bake}/sample", json={"points": points, "normals": normals})
    assert response.status_code == 200, response.text
    body = response.json()
    unit = np.asarray(normals) / np.linalg.norm(normals, axis=1, keepdims=True)
    expected = sample(read_volume(path), np.asarray(points), unit)
    np.testing.assert_allclose(body["irradiance"], expected.irradiance, rtol=1e-6)
    assert body["tet"] == np.asarray(expected.tet).tolist()
    np.testing.assert_allclose(body["irradiance"], FURNACE_IRRADIANCE, rtol=0.01)
    mismatched = client.post(f"/v1/bakes/{bake}/sample", json={"points": points, "normals": normals[:1]})
    assert mismatched.status_code == 422 and mismatched.json()["field"] == "normals"


def test_report_counts_probes_rays_and_stage_seconds(baked):
    _, client, bake, _ = baked
    report = client.get(f"/v1/bakes/{bake}/report").json()
    assert report["rays_traced"] > 0
    assert set(report["stage_seconds"]) >= {"prepare", "irradiance", "depth", "assemble"}
    assert report["workers"] >= 1
    assert report["probes"]["total"] == 8


def test_the_bundled_cornell_box_and_atrium_upload_and_bake(baked):
    import io
    import zipfile

    _, client, _, _ = baked
    archive = io.BytesIO()
    with zipfile.ZipFile(archive, "w") as z:
        for name in ("CornellBox-Original.obj", "CornellBox-Original.mtl"):
            z.write(EXAMPLES / "cornell-box" / name, name)
    cornell = client.post("/v1/scenes", files={"file": ("cornell.zip", archive.getvalue())})
    assert cornell.status_code == 201, cornell.text
    assert "light" in cornell.json()["materials"]
    atrium = client.post("/v1/scenes", files={"file": ("atrium.glb", (EXAMPLES / "atrium" / "atrium.glb").read_bytes())},
                         data={"settings": (EXAMPLES / "atrium" / "settings.json").read_text()})
    assert atrium.status_code == 201, atrium.text
    assert [light["type"] for light in atrium.json()["lights"]] == ["point", "point", "sun"]
    for scene in (cornell.json(), atrium.json()):
        layout = {"grid": {**scene["bounds"], "resolution": [1, 1, 1]}}
        bake = start_bake(client, scene["id"], quality={"preset": "preview", "rays_per_probe": 64}, layout=layout)
        done = json.loads(read_events(client, f"/v1/bakes/{bake}/events")[-1]["data"])
        assert done["status"] == "succeeded", done
        assert client.get(f"/v1/bakes/{bake}/volume").status_code == 200


def test_multiplexed_stream_carries_every_bake_of_the_tenant_once(live_service):
    service = live_service()
    client = api(service)
    scene = upload_floor(client)
    import threading

    collected: list[dict] = []
    ready = threading.Event()

    def listen():
        # from cursor 0 (the service is new: nothing before the bakes) rather than "from now", which the
        # server fixes only once the body starts, after the headers: a bake started then would be missed
        with client.stream("GET", "/v1/events", headers={"Last-Event-ID": "0"}) as response:
            ready.set()
            done = 0
            for event in sse_events(response.iter_lines()):
                if "id" in event:
                    collected.append(event)
                    done += event["event"] == "done"
                    if done == 2:
                        return

    listener = threading.Thread(target=listen, daemon=True)
    listener.start()
    assert ready.wait(10)
    bakes = {start_bake(client, scene), start_bake(client, scene, quality={**FAST_QUALITY, "seed": 1})}
    listener.join(120)
    assert not listener.is_alive()
    cursors = [int(e["id"]) for e in collected]
    assert cursors == sorted(set(cursors))
    for bake in bakes:
        mine = [json.loads(e["data"]) for e in collected if json.loads(e["data"])["bake_id"] == bake]
        direct = [json.loads(e["data"]) for e in read_events(client, f"/v1/bakes/{bake}/events")]
        assert mine == direct
    # the multiplexed cursor replays too: from the middle, exactly the rest
    middle = len(collected) // 2
    for event in collected:
        event.pop("retry", None)
    replay = read_events(client, "/v1/events", headers={"Last-Event-ID": collected[middle]["id"]},
                         stop_after=len(collected) - middle - 1)
    assert replay == collected[middle + 1:]


def test_an_idle_stream_sends_pings(live_service):
    service = live_service(PROBEBAKE_SSE_PING_SECONDS="0.2")
    client = api(service)
    pings = 0
    started = time.monotonic()
    with client.stream("GET", "/v1/events") as response:
        for event in sse_events(response.iter_lines()):
            pings += event.get("comment") == "ping"
            if pings == 3:
                break
    assert time.monotonic() - started < 10


def _multipart_head(boundary: bytes) -> bytes:
    return (b"--" + boundary + b'\r\nContent-Disposition: form-data; name="file"; filename="big.glb"\r\n'
            b"Content-Type: application/octet-stream\r\n\r\n")


def _read_response(sock: socket.socket) -> tuple[bytes, bytes]:
    """(status line and headers, body) of one HTTP/1.1 response with a Content-Length."""
    sock.settimeout(10)
    data = b""
    try:
        while b"\r\n\r\n" not in data:
            more = sock.recv(65536)
            if not more:
                break
            data += more
        head, _, body = data.partition(b"\r\n\r\n")
        length = next((int(line.split(b":")[1]) for line in head.split(b"\r\n")
                       if line.lower().startswith(b"content-length:")), 0)
        while len(body) < length:
            more = sock.recv(65536)
            if not more:
                break
            body += more
    except (ConnectionResetError, TimeoutError):
        return data, b""
    return head, body


def _rss_kib(pid: int) -> int:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


def test_a_2gb_upload_is_cut_at_the_limit_while_streaming(live_service):
    limit = 1 << 20
    service = live_service(PROBEBAKE_MAX_UPLOAD_BYTES=str(limit))
    rss_before = _rss_kib(service.process.pid)
    boundary = b"probebakeboundary"
    sent = 0
    chunk = b"\0" * (64 << 10)
    with socket.create_connection(("127.0.0.1", service.port)) as sock:
        sock.sendall(b"POST /v1/scenes HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\n"
                     b"Content-Type: multipart/form-data; boundary=" + boundary + b"\r\n\r\n")
        head = _multipart_head(boundary)
        sock.sendall(b"%x\r\n%s\r\n" % (len(head), head))
        while sent < 2 << 30:
            readable, _, _ = select.select([sock], [], [], 0)
            if readable:
                break
            try:
                sock.sendall(b"%x\r\n%s\r\n" % (len(chunk), chunk))
            except (BrokenPipeError, ConnectionResetError):
                break
            sent += len(chunk)
        answer, body = _read_response(sock)
    assert answer.startswith(b"HTTP/1.1 413"), answer[:200]
    assert json.loads(body)["limit"] == "max_upload_bytes"
    assert sent < 64 * limit, f"the service read {sent} bytes before refusing"
    assert _rss_kib(service.process.pid) - rss_before < 64 * 1024
    assert not list((service.data_dir / "artifacts" / "tmp").iterdir()), "the partial upload is removed"


def test_a_declared_oversized_upload_is_refused_before_its_body_is_read(live_service):
    service = live_service(PROBEBAKE_MAX_UPLOAD_BYTES="1000")
    boundary = b"b0undary"
    with socket.create_connection(("127.0.0.1", service.port)) as sock:
        sock.sendall(b"POST /v1/scenes HTTP/1.1\r\nHost: x\r\nContent-Length: 2147483648\r\n"
                     b"Content-Type: multipart/form-data; boundary=" + boundary + b"\r\n\r\n")
        answer, raw = _read_response(sock)
    assert answer.startswith(b"HTTP/1.1 413")
    body = json.loads(raw)
    assert body["limit"] == "max_upload_bytes" and body["field"] == "file"


def _children(pid: int) -> list[int]:
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as f:
            return [int(p) for p in f.read().split()]
    except FileNotFoundError:
        return []


@pytest.mark.slow
@pytest.mark.parametrize("stop", ["SIGKILL", "SIGTERM"])
def test_a_bake_stopped_mid_way_resumes_after_restart_with_continuing_event_ids(live_service, stop):
    from lightprobes.volume import read_volume

    service = live_service()
    client = api(service)
    scene = upload_floor(client)
    layout = {"grid": {"min": [-0.5, 0.1, -0.5], "max": [0.5, 0.6, 0.5], "resolution": [2, 2, 2]}}
    quality = {"preset": "draft", "rays_per_probe": 32768, "depth_resolution": 4}
    bake = start_bake(client, scene, quality=quality, layout=layout)
    path = f"/v1/bakes/{bake}/events"
    before = []
    with client.stream("GET", path) as response:
        for event in sse_events(response.iter_lines()):
            if "id" in event:
                event.pop("retry", None)
                before.append(event)
                data = json.loads(event["data"])
                if data.get("stage") == "irradiance" and data["done"] > 0:
                    break
    stored_before_kill = json.loads(before[-1]["data"])["done"]
    workers = _children(service.process.pid)
    if stop == "SIGKILL":
        service.kill()
    else:
        service.stop()
    for pid in workers:  # the pool's processes die with their parent's pipes; make sure of it
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    service.start()
    after = read_events(client, path, headers={"Last-Event-ID": before[-1]["id"]})
    full = read_events(client, path)
    assert before + after == full
    assert [int(e["id"]) for e in full] == list(range(1, len(full) + 1))
    done = json.loads(full[-1]["data"])
    assert full[-1]["event"] == "done" and done["status"] == "succeeded", done
    resumed = [json.loads(e["data"]) for e in after if "resumed" in json.loads(e["data"]).get("message", "")]
    assert resumed and resumed[0]["stage"] == "irradiance" and resumed[0]["done"] >= stored_before_kill
    # the resumed bake holds the same numbers as one that ran without interruption
    again = start_bake(client, scene, quality=quality, layout=layout)
    read_events(client, f"/v1/bakes/{again}/events")
    volumes = []
    for bake_id in (bake, again):
        file = service.data_dir.parent / f"{bake_id}.lpv"
        file.write_bytes(client.get(f"/v1/bakes/{bake_id}/volume").content)
        volumes.append(read_volume(file))
    np.testing.assert_array_equal(volumes[0].probe_sh, volumes[1].probe_sh)
    np.testing.assert_array_equal(volumes[0].probe_depth, volumes[1].probe_depth)


def test_a_json_body_declared_over_64_mib_is_refused_unread(live_service):
    service = live_service()
    with socket.create_connection(("127.0.0.1", service.port)) as sock:
        sock.sendall(b"POST /v1/layouts HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                     b"Content-Length: 100000000\r\n\r\n{")
        answer, raw = _read_response(sock)
    assert answer.startswith(b"HTTP/1.1 413")
    assert b"application/problem+json" in answer
    body = json.loads(raw)
    assert body["field"] == "body" and body["limit"] == "max_json_bytes"


def test_the_in_process_server_serves_on_a_free_port_and_stops(tmp_path):
    from service.main import InProcessServer

    with InProcessServer(data_dir=tmp_path / "data", workers=1) as url:
        assert httpx.get(url + "/healthz").json()["status"] == "ok"
    with pytest.raises(httpx.TransportError):
        httpx.get(url + "/healthz", timeout=2)


def test_the_multiplexed_stream_carries_only_the_callers_tenant(live_service):
    service = live_service(PROBEBAKE_TOKENS="alice:a-secret,bob:b-secret", PROBEBAKE_SSE_PING_SECONDS="0.3")
    alice = httpx.Client(base_url=service.url, timeout=60, headers={"Authorization": "Bearer a-secret"})
    bob = httpx.Client(base_url=service.url, timeout=60, headers={"Authorization": "Bearer b-secret"})
    bake = start_bake(alice, upload_floor(alice))
    read_events(alice, f"/v1/bakes/{bake}/events")
    seen_by_alice = read_events(alice, "/v1/events", headers={"Last-Event-ID": "0"}, stop_after=3)
    assert all(json.loads(e["data"])["bake_id"] == bake for e in seen_by_alice)
    pings = 0
    with bob.stream("GET", "/v1/events", headers={"Last-Event-ID": "0"}) as response:
        for event in sse_events(response.iter_lines()):
            assert "id" not in event, event  # nothing of alice's, even replaying from the start
            pings += event.get("comment") == "ping"
            if pings == 2:
                break
    unauthenticated = httpx.get(service.url + "/v1/events", timeout=10)
    assert unauthenticated.status_code == 401
