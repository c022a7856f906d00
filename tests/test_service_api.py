"""The HTTP API surface through TestClient: contracts of DESIGN §4 and §7 that need no finished bake."""

from __future__ import annotations

import json

import pytest
from conftest import FAST_QUALITY, FLOOR_OBJ, SMALL_GRID, UNIFORM_SKY, wait_for_terminal

PROBLEM = "application/problem+json"
TYPE = "https://probebake.dev/problems/"


def upload(client, data=FLOOR_OBJ, filename="floor.obj", settings=UNIFORM_SKY, headers=None):
    files = {"file": (filename, data, "application/octet-stream")}
    form = {"settings": settings} if settings is not None else None
    return client.post("/v1/scenes", files=files, data=form, headers=headers or {})


def assert_problem(response, status, kind, field=None):
    assert response.status_code == status, response.text
    assert response.headers["content-type"].startswith(PROBLEM)
    body = response.json()
    assert body["type"] == TYPE + kind
    assert body["status"] == status
    assert body["title"] and body["detail"]
    if field is not None:
        assert body["field"] == field, body
    return body


def slow_bake_body(scene_id):
    # enough work that the bake is still unfinished when the test looks at it
    return {"scene": scene_id, "layout": {"grid": {"min": [-0.5, 0.1, -0.5], "max": [0.5, 0.6, 0.5],
                                                   "resolution": [6, 6, 6]}},
            "quality": {"preset": "draft", "rays_per_probe": 60000}}


# ---- system and errors ------------------------------------------------------------------------------------


def test_healthz_answers_ok(client):
    response = client.get("/healthz")
    assert response.status_code == 200
    assert response.json()["status"] == "ok"


def test_unknown_route_and_wrong_method_are_problem_json(client):
    assert_problem(client.get("/v1/nothing-here"), 404, "not-found")
    assert_problem(client.put("/healthz"), 405, "method-not-allowed")


def test_dashboard_is_served_at_root_and_its_files_under_static(client):
    response = client.get("/")
    assert response.status_code == 200
    assert response.headers["content-type"].startswith("text/html")
    assert "<html" in response.text.lower()
    assert client.get("/static/index.html").status_code == 200


def test_openapi_declares_every_route_with_operation_ids_and_problem_responses(client):
    spec = client.get("/openapi.json").json()
    operation_ids = set()
    for path, methods in spec["paths"].items():
        for method, operation in methods.items():
            assert operation.get("operationId"), (method, path)
            operation_ids.add(operation["operationId"])
            if path.startswith("/v1"):
                codes = set(operation["responses"])
                assert "401" in codes and "422" in codes, (method, path, codes)
                for code in codes - {"200", "201", "202", "204", "206", "304"}:
                    assert PROBLEM in operation["responses"][code]["content"], (method, path, code)
    assert {"create_scene", "get_scene", "delete_scene", "create_layout", "create_bake", "list_bakes",
            "get_bake", "stream_bake_events", "cancel_bake", "download_volume", "list_textures",
            "download_texture", "sample_volume", "get_report", "stream_events", "healthz"} <= operation_ids
    upload_schema = spec["paths"]["/v1/scenes"]["post"]["requestBody"]["content"]["multipart/form-data"]
    assert upload_schema["schema"]["$ref"].endswith("/SceneUpload")
    assert "SceneSettings" in spec["components"]["schemas"]
    assert spec["components"]["schemas"]["BakeInfo"]["properties"]["status"]


def test_bake_status_enum_lists_the_six_states(client):
    schemas = client.get("/openapi.json").json()["components"]["schemas"]
    assert schemas["BakeStatus"]["enum"] == ["queued", "running", "cancelling", "succeeded", "failed", "cancelled"]


# ---- scenes -------------------------------------------------------------------------------------------------


def test_scene_upload_describes_the_scene_and_the_same_upload_gives_the_same_id(client):
    first = upload(client)
    assert first.status_code == 201, first.text
    body = first.json()
    assert body["id"].startswith("sha256:") and len(body["id"]) == 7 + 64
    assert body["triangles"] == 2
    assert body["bounds"]["min"] == [-1, 0, -1] and body["bounds"]["max"] == [1, 0, 1]
    assert first.headers["location"] == f"/v1/scenes/{body['id']}"
    again = upload(client)
    assert again.status_code == 201
    assert again.json() == body and again.headers["location"] == first.headers["location"]
    assert client.get(f"/v1/scenes/{body['id']}").json() == body


def test_different_settings_give_a_different_scene_id(client):
    a = upload(client).json()["id"]
    b = upload(client, settings='{"sky": {"type": "uniform", "radiance": [2, 2, 2]}}').json()["id"]
    assert a != b


def test_settings_errors_name_the_field(client):
    bad = '{"sky": {"type": "uniform", "radiance": [1, -1, 1]}}'
    body = assert_problem(upload(client, settings=bad), 422, "invalid-scene")
    assert body["field"].startswith("settings.sky.radiance")
    assert_problem(upload(client, settings='{"sky": {"type": "plasma"}}'), 422, "invalid-scene",
                   "settings.sky.type")
    assert_problem(upload(client, settings='{"sky": '), 400, "malformed-body", "settings")
    assert_problem(upload(client, settings='{"sun": {"direction": [0, NaN, 0], "irradiance": [1, 1, 1]}}'),
                   422, "invalid-scene", "settings.sun.direction[1]")
    assert_problem(upload(client, settings='{"lights": [{"type": "point", "position": [0, 1, 0], '
                                           '"intensity": [1, Infinity, 1]}]}'),
                   422, "invalid-scene", "settings.lights[0].intensity[1]")


def test_upload_without_file_part_or_not_multipart_is_refused(client):
    assert_problem(client.post("/v1/scenes", data={"settings": "{}"}, files={"other": ("x", b"1")}),
                   422, "validation", "file")
    assert_problem(client.post("/v1/scenes", json={"file": "x"}), 415, "unsupported-media-type")


def test_upload_over_the_byte_limit_is_413_naming_the_limit(make_client):
    client = make_client(max_upload_bytes=100)
    body = assert_problem(upload(client, data=FLOOR_OBJ * 10), 413, "payload-too-large", "file")
    assert body["limit"] == "max_upload_bytes" and body["maximum"] == 100
    assert not list((client.app.state.service.artifacts.tmp).iterdir()), "the partial upload is removed"


def test_scene_over_the_triangle_limit_is_422_naming_the_limit(make_client):
    client = make_client(max_triangles=1)
    body = assert_problem(upload(client), 422, "limit-exceeded", "file")
    assert body["limit"] == "max_triangles" and body["maximum"] == 1


def test_unknown_scene_is_404_and_delete_removes_it(client):
    assert_problem(client.get("/v1/scenes/sha256:" + "0" * 64), 404, "not-found")
    scene = upload(client).json()["id"]
    assert client.delete(f"/v1/scenes/{scene}").status_code == 204
    assert_problem(client.get(f"/v1/scenes/{scene}"), 404, "not-found")
    assert_problem(client.delete(f"/v1/scenes/{scene}"), 404, "not-found")


# ---- layouts ------------------------------------------------------------------------------------------------


def test_layout_counts_probes_and_tets_and_is_content_addressed(client):
    response = client.post("/v1/layouts", json=SMALL_GRID)
    assert response.status_code == 201, response.text
    body = response.json()
    assert body["probe_count"] == 8
    assert body["tet_count"] >= 5  # a cube splits into at least five tetrahedra
    assert client.post("/v1/layouts", json=SMALL_GRID).json()["id"] == body["id"]
    assert client.get(f"/v1/layouts/{body['id']}").json() == body


@pytest.mark.parametrize("points, spans", [
    ([[0, 0, 0], [1, 0, 0], [0, 0, 1], [1, 0, 1]], "a plane"),
    ([[0, 0, 0], [1, 1, 1], [2, 2, 2]], "a line"),
    ([[0, 0, 0]], "a single point"),
])  # fmt: skip
def test_a_layout_with_no_tetrahedra_says_it_is_degenerate(client, points, spans):
    body = client.post("/v1/layouts", json={"points": points}).json()
    assert body["tet_count"] == 0
    assert any("degenerate" in w and spans in w for w in body["warnings"]), body["warnings"]
    assert not any("degenerate" in w for w in client.post("/v1/layouts", json=SMALL_GRID).json()["warnings"])


def test_layout_of_grid_points_and_removals_keeps_the_combined_count(client):
    spec = {**SMALL_GRID, "points": [[0, 0.3, 0], [0.1, 0.3, 0.1]], "remove": [0]}
    body = client.post("/v1/layouts", json=spec).json()
    assert body["probe_count"] == 8 + 2 - 1


def test_layout_over_the_probe_limit_is_422_naming_the_limit(make_client):
    client = make_client(max_probes=100)
    spec = {"grid": {"min": [0, 0, 0], "max": [1, 1, 1], "resolution": [10, 10, 10]}}
    body = assert_problem(client.post("/v1/layouts", json=spec), 422, "limit-exceeded", "grid.resolution")
    assert body["limit"] == "max_probes" and body["maximum"] == 100


# ---- bakes --------------------------------------------------------------------------------------------------


def test_bake_whose_depth_atlas_would_outgrow_4096_texels_is_422_naming_the_limit(client):
    # at R = 64 the atlas holds 64 tiles to a row and 64 rows: 4096 probes; this grid has 17 x 17 x 16
    scene = upload(client).json()["id"]
    layout = {"grid": {"min": [-0.5, 0.1, -0.5], "max": [0.5, 0.6, 0.5], "resolution": [16, 16, 15]}}
    response = client.post("/v1/bakes", json={"scene": scene, "layout": layout,
                                              "quality": {**FAST_QUALITY, "depth_resolution": 64}})
    body = assert_problem(response, 422, "limit-exceeded", "layout")
    assert body["limit"] == "depth_atlas_probes" and body["maximum"] == 4096
    assert "4624 probes" in body["detail"] and "4672 texels tall" in body["detail"]  # 73 tile rows of 64
    assert client.get("/v1/bakes").json()["items"] == []


def test_bake_is_accepted_with_location_and_queued_status(client):
    scene = upload(client).json()["id"]
    response = client.post("/v1/bakes", json={"scene": scene, "layout": SMALL_GRID, "quality": FAST_QUALITY})
    assert response.status_code == 202, response.text
    body = response.json()
    assert response.headers["location"] == f"/v1/bakes/{body['id']}"
    assert body["status"] in ("queued", "running", "succeeded")
    assert [s["name"] for s in body["stages"]] == ["prepare", "irradiance", "depth", "assemble"]
    # the preset resolved with the request's overrides: preview keeps every bounce
    assert body["quality"]["rays_per_probe"] == 64 and body["quality"]["max_bounces"] == 64
    listed = client.get("/v1/bakes").json()["items"]
    assert [b["id"] for b in listed] == [body["id"]]


def test_idempotency_key_returns_the_same_bake_and_refuses_a_different_body(client):
    scene = upload(client).json()["id"]
    body = {"scene": scene, "layout": SMALL_GRID, "quality": FAST_QUALITY}
    first = client.post("/v1/bakes", json=body, headers={"Idempotency-Key": "k1"})
    second = client.post("/v1/bakes", json=body, headers={"Idempotency-Key": "k1"})
    assert first.status_code == second.status_code == 202
    assert first.json()["id"] == second.json()["id"]
    assert second.headers["idempotent-replayed"] == "true"
    other = {**body, "quality": {**FAST_QUALITY, "seed": 7}}
    assert_problem(client.post("/v1/bakes", json=other, headers={"Idempotency-Key": "k1"}), 422,
                   "idempotency-key-reused", "Idempotency-Key")
    assert len(client.get("/v1/bakes").json()["items"]) == 1


def test_bake_quality_and_references_are_checked_with_the_field_named(client):
    scene = upload(client).json()["id"]
    base = {"scene": scene, "layout": SMALL_GRID}
    assert_problem(client.post("/v1/bakes", json={**base, "quality": {"preset": "ultra"}}), 422,
                   "invalid-quality", "quality.preset")
    body = assert_problem(client.post("/v1/bakes", json={**base, "quality": {"rays_per_probe": 10**9}}), 422,
                          "limit-exceeded", "quality.rays_per_probe")
    assert body["limit"] == "max_rays_per_probe"
    assert_problem(client.post("/v1/bakes", json={**base, "scene": "sha256:" + "1" * 64}), 422,
                   "unknown-reference", "scene")
    assert_problem(client.post("/v1/bakes", json={**base, "layout": "sha256:" + "2" * 64}), 422,
                   "unknown-reference", "layout")
    bad_layout = {"grid": {"min": [0, 0, 0], "max": [1, 1, 1], "resolution": [2, -1, 2]}}
    assert_problem(client.post("/v1/bakes", json={**base, "layout": bad_layout}), 422, "invalid-layout",
                   "layout.grid.resolution[1]")
    assert client.get("/v1/bakes").json()["items"] == []


def test_concurrent_bakes_per_tenant_are_limited_with_429(make_client):
    client = make_client(max_concurrent_bakes=1)
    scene = upload(client).json()["id"]
    first = client.post("/v1/bakes", json=slow_bake_body(scene))
    assert first.status_code == 202
    body = assert_problem(client.post("/v1/bakes", json=slow_bake_body(scene)), 429, "too-many-bakes")
    assert body["limit"] == "max_concurrent_bakes" and body["maximum"] == 1
    assert client.post("/v1/bakes", json=slow_bake_body(scene)).headers["retry-after"] == "5"
    other = make_client(max_concurrent_bakes=1, tokens="a:1,b:2")
    scene_b = upload(other, headers={"Authorization": "Bearer 2"}).json()["id"]
    assert other.post("/v1/bakes", json=slow_bake_body(upload(other, headers={"Authorization": "Bearer 1"}).json()["id"]),
                      headers={"Authorization": "Bearer 1"}).status_code == 202
    # the limit is per tenant: b may still start one while a's runs
    assert other.post("/v1/bakes", json=slow_bake_body(scene_b), headers={"Authorization": "Bearer 2"}).status_code == 202
    client.post(f"/v1/bakes/{first.json()['id']}/cancel")
    for tenant in ("1", "2"):
        for bake in other.get("/v1/bakes", headers={"Authorization": f"Bearer {tenant}"}).json()["items"]:
            other.post(f"/v1/bakes/{bake['id']}/cancel", headers={"Authorization": f"Bearer {tenant}"})


def test_bakes_can_be_listed_by_status(client):
    scene = upload(client).json()["id"]
    bake = client.post("/v1/bakes", json=slow_bake_body(scene)).json()
    client.post(f"/v1/bakes/{bake['id']}/cancel")
    wait_for_terminal(client, bake["id"])
    assert [b["id"] for b in client.get("/v1/bakes?status=cancelled").json()["items"]] == [bake["id"]]
    assert client.get("/v1/bakes?status=running").json()["items"] == []
    assert_problem(client.get("/v1/bakes?status=sleeping"), 422, "validation", "query.status")


def test_deleting_a_scene_in_use_is_409_and_a_bake_on_a_deleted_scene_is_422(client):
    scene = upload(client).json()["id"]
    bake = client.post("/v1/bakes", json=slow_bake_body(scene)).json()
    body = assert_problem(client.delete(f"/v1/scenes/{scene}"), 409, "conflict", "scene_id")
    assert body["bakes"] == [bake["id"]]
    cancelled = client.post(f"/v1/bakes/{bake['id']}/cancel").json()
    assert cancelled["status"] in ("cancelling", "cancelled")
    wait_for_terminal(client, bake["id"])
    assert client.delete(f"/v1/scenes/{scene}").status_code == 204
    assert_problem(client.post("/v1/bakes", json=slow_bake_body(scene)), 422, "unknown-reference", "scene")


def test_cancel_is_idempotent_and_terminal_states_never_change(client):
    scene = upload(client).json()["id"]
    bake = client.post("/v1/bakes", json=slow_bake_body(scene)).json()
    client.post(f"/v1/bakes/{bake['id']}/cancel")
    final = wait_for_terminal(client, bake["id"])
    assert final["status"] == "cancelled" and final["finished"] is not None
    again = client.post(f"/v1/bakes/{bake['id']}/cancel").json()
    assert again == final
    assert_problem(client.get(f"/v1/bakes/{bake['id']}/volume"), 409, "bake-not-finished", "bake_id")


def test_bake_event_stream_replays_from_the_store_and_ends_after_done(client):
    scene = upload(client).json()["id"]
    bake = client.post("/v1/bakes", json=slow_bake_body(scene)).json()
    client.post(f"/v1/bakes/{bake['id']}/cancel")
    wait_for_terminal(client, bake["id"])
    with client.stream("GET", f"/v1/bakes/{bake['id']}/events") as response:
        assert response.headers["content-type"].startswith("text/event-stream")
        events = [e for e in sse(response) if "id" in e]
    ids = [int(e["id"]) for e in events]
    assert ids == list(range(1, len(ids) + 1))
    assert events[0]["event"] == "state" and json.loads(events[0]["data"])["status"] == "queued"
    assert events[-1]["event"] == "done" and json.loads(events[-1]["data"])["status"] == "cancelled"
    assert all(json.loads(e["data"])["bake_id"] == bake["id"] for e in events)
    with client.stream("GET", f"/v1/bakes/{bake['id']}/events", headers={"Last-Event-ID": str(ids[-2])}) as r:
        tail = [e for e in sse(r) if "id" in e]
    assert [int(e["id"]) for e in tail] == [ids[-1]]
    assert_problem(client.get(f"/v1/bakes/{bake['id']}/events", headers={"Last-Event-ID": "x"}), 422,
                   "validation", "header.Last-Event-ID")


def sse(response):
    from conftest import sse_events

    return sse_events(response.iter_lines())


# ---- tenants ------------------------------------------------------------------------------------------------


def test_tokens_make_tenants_that_cannot_see_each_others_resources(make_client):
    client = make_client(tokens="alice:a-secret,bob:b-secret")
    alice = {"Authorization": "Bearer a-secret"}
    bob = {"Authorization": "Bearer b-secret"}
    body = assert_problem(upload(client), 401, "unauthorized")
    assert body["field"] == "Authorization"
    assert_problem(upload(client, headers={"Authorization": "Bearer nope"}), 401, "unauthorized")
    scene = upload(client, headers=alice).json()["id"]
    assert client.get(f"/v1/scenes/{scene}", headers=alice).status_code == 200
    assert_problem(client.get(f"/v1/scenes/{scene}", headers=bob), 404, "not-found")
    assert_problem(client.delete(f"/v1/scenes/{scene}", headers=bob), 404, "not-found")
    bake = client.post("/v1/bakes", json={"scene": scene, "layout": SMALL_GRID, "quality": FAST_QUALITY},
                       headers=alice).json()
    assert_problem(client.get(f"/v1/bakes/{bake['id']}", headers=bob), 404, "not-found")
    assert_problem(client.post(f"/v1/bakes/{bake['id']}/cancel", headers=bob), 404, "not-found")
    assert client.get("/v1/bakes", headers=bob).json()["items"] == []
    assert_problem(client.post("/v1/bakes", json={"scene": scene, "layout": SMALL_GRID}, headers=bob), 422,
                   "unknown-reference", "scene")
    assert client.get("/healthz").status_code == 200


@pytest.mark.parametrize("raw", ["alice:a1,b2", "alice:a1, b2 ,"])
def test_tokens_setting_accepts_named_and_bare_tokens(raw):
    from service.config import Settings

    tokens = Settings(tokens=raw).tokens
    assert tokens["a1"] == "alice"
    assert tokens["b2"].startswith("t-") and len(tokens) == 2


def test_deleting_a_scene_does_not_reveal_another_tenants_bakes(make_client):
    client = make_client(tokens="alice:a-secret,bob:b-secret")
    alice = {"Authorization": "Bearer a-secret"}
    bob = {"Authorization": "Bearer b-secret"}
    scene = upload(client, headers=alice).json()["id"]
    assert upload(client, headers=bob).json()["id"] == scene
    bake = client.post("/v1/bakes", json=slow_bake_body(scene), headers=alice).json()
    assert client.delete(f"/v1/scenes/{scene}", headers=bob).status_code == 204
    assert client.get(f"/v1/scenes/{scene}", headers=alice).status_code == 200
    assert_problem(client.delete(f"/v1/scenes/{scene}", headers=alice), 409, "conflict")
    client.post(f"/v1/bakes/{bake['id']}/cancel", headers=alice)


def test_an_upload_part_of_an_unknown_name_is_refused_by_name(client):
    response = client.post("/v1/scenes", files={"file": ("floor.obj", FLOOR_OBJ)}, data={"setting": UNIFORM_SKY})
    assert_problem(response, 422, "validation", "setting")
