"""`/v1/bakes`: create (idempotent), status, cancel, outputs (volume, textures, report, sample)."""

from __future__ import annotations

import hashlib
import json
import secrets
from datetime import UTC, datetime
from functools import lru_cache
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Depends, Header, Query, Request, Response
from fastapi.concurrency import run_in_threadpool

from service.deps import Service, ServiceDep, Tenant
from service.downloads import download_responses, file_response
from service.models import (
    MAX_JSON_BYTES,
    BakeCreate,
    BakeInfo,
    BakeList,
    BakeReport,
    SampleRequest,
    SampleResult,
    TextureEntry,
    TextureManifest,
)
from service.problems import ProblemError, field_error, limit_error, responses
from service.routes.layouts import store_layout
from service.store import BakeRow, BakeStatus, ConcurrencyLimit, IdempotencyConflict

router = APIRouter(prefix="/v1/bakes", tags=["bakes"])

LPV_MEDIA_TYPE = "application/vnd.probebake.lpv"


def _time(t: float | None) -> datetime | None:
    return None if t is None else datetime.fromtimestamp(t, UTC)


def bake_info(bake: BakeRow) -> BakeInfo:
    return BakeInfo(id=bake.id, status=bake.status, scene=bake.scene, layout=bake.layout, quality=bake.quality,
                    stages=bake.stages, progress=bake.progress, created=_time(bake.created),
                    started=_time(bake.started), finished=_time(bake.finished), error=bake.error)


def owned_bake(bake_id: str, service: ServiceDep, tenant: Tenant) -> BakeRow:
    """The caller's bake; another tenant's is as absent as a missing one."""
    bake = service.store.bake(bake_id, tenant)
    if bake is None:
        raise ProblemError(404, "not-found", f"no bake {bake_id}", field="bake_id")
    return bake


OwnedBake = Annotated[BakeRow, Depends(owned_bake)]


def resolve_quality(service: Service, spec: BakeCreate) -> dict[str, Any]:
    from worker.quality import Quality, QualityError

    overrides = spec.quality.model_dump(exclude={"preset"}, exclude_none=True)
    limit = service.settings.max_rays_per_probe
    # the service's limit is checked first so that the refusal names it, not the engine's own cap
    requested = overrides.get("rays_per_probe")
    if isinstance(requested, int) and requested > limit:
        raise limit_error(422, "max_rays_per_probe", limit,
                          f"quality.rays_per_probe: {requested} is over the limit of {limit}",
                          field="quality.rays_per_probe")
    try:
        quality = Quality.from_request(preset=spec.quality.preset, **overrides)
    except QualityError as exc:
        raise ProblemError(422, "invalid-quality", f"{exc.field}: {exc.reason}", field=exc.field,
                           errors=[{"field": exc.field, "reason": exc.reason}]) from None
    if quality.rays_per_probe > limit:
        raise limit_error(422, "max_rays_per_probe", limit,
                          f"quality.rays_per_probe: the preset's {quality.rays_per_probe} is over the limit "
                          f"of {limit}", field="quality.preset")
    return quality.to_dict()


def _check_base(service: Service, tenant: str, base_id: str) -> None:
    """An incremental bake's base: the caller's own succeeded bake whose scene is still stored."""
    base = service.store.bake(base_id, tenant)
    if base is None:
        raise field_error(422, "unknown-reference", "base", f"no bake {base_id}")
    if base.status is not BakeStatus.SUCCEEDED:
        raise field_error(422, "validation", "base", f"bake {base_id} is {base.status.value}, not succeeded")
    if not service.artifacts.path(base.scene.removeprefix("sha256:")).is_file():
        raise field_error(422, "validation", "base", f"the scene of bake {base_id} is no longer stored")


def _check_depth_atlas(probes: int, resolution: int) -> None:
    """The depth atlas (lpv_t_probe_depth) must fit 4096 texels in height as in width, the texture size
    every WebGL2 device takes; it is the first texture to outgrow that (docs/job-graph.md, "Scale")."""
    from lightprobes.textures import MAX_WIDTH, depth_atlas_max_probes, depth_atlas_size

    maximum = depth_atlas_max_probes(resolution)
    if probes > maximum:
        height = depth_atlas_size(probes, resolution)[1]
        raise limit_error(422, "depth_atlas_probes", maximum,
                          f"layout: {probes} probes of {resolution}x{resolution} depth maps need a depth atlas "
                          f"{height} texels tall, over {MAX_WIDTH}; at quality.depth_resolution {resolution} "
                          f"a bake holds at most {maximum} probes", field="layout")


def _request_hash(spec: BakeCreate) -> str:
    canonical = json.dumps(spec.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(canonical.encode()).hexdigest()


@router.post("", status_code=202, response_model=BakeInfo, operation_id="create_bake", max_body_size=MAX_JSON_BYTES, summary="Start a bake",
             responses={**responses(400, 401, 422, 429)})
async def create_bake(spec: BakeCreate, response: Response, service: ServiceDep, tenant: Tenant,
                      idempotency_key: Annotated[str | None, Header(max_length=200)] = None) -> BakeInfo:
    """202 with `Location`; the same `Idempotency-Key` and body give the same bake."""
    if service.store.scene(spec.scene, tenant) is None:
        raise field_error(422, "unknown-reference", "scene", f"no scene {spec.scene} (upload it first)")
    quality = resolve_quality(service, spec)
    if isinstance(spec.layout, str):
        known = service.store.layout(spec.layout, tenant)
        if known is None:
            raise field_error(422, "unknown-reference", "layout", f"no layout {spec.layout}")
        layout_id = spec.layout
        probes = known[1]["probe_count"]
    else:
        if spec.layout.auto is not None and spec.layout.scene is None:  # placed in the bake's own scene
            spec = spec.model_copy(update={"layout": spec.layout.model_copy(update={"scene": spec.scene})})
        auto = spec.layout.auto
        if auto is not None and auto.target_error is not None and auto.seed is None:  # placed with the bake's seed
            auto = auto.model_copy(update={"seed": quality["seed"]})
            spec = spec.model_copy(update={"layout": spec.layout.model_copy(update={"auto": auto})})
        info = await run_in_threadpool(store_layout, service, tenant, spec.layout, "layout")
        layout_id, probes = info.id, info.probe_count
    if probes > service.settings.max_probes:
        raise limit_error(422, "max_probes", service.settings.max_probes,
                          f"layout: {probes} probes, over the limit of {service.settings.max_probes}",
                          field="layout")
    _check_depth_atlas(probes, quality["depth_resolution"])
    if spec.base is not None:
        _check_base(service, tenant, spec.base)
    bake_id = "bk_" + secrets.token_hex(8)
    try:
        bake, created = service.store.create_bake(bake_id, tenant, spec.scene, layout_id, quality,
                                                  idempotency_key, _request_hash(spec),
                                                  service.settings.max_concurrent_bakes)
    except IdempotencyConflict:
        raise ProblemError(422, "idempotency-key-reused",
                           "Idempotency-Key: already used with a different request body",
                           field="Idempotency-Key") from None
    except ConcurrencyLimit as exc:
        raise limit_error(429, "max_concurrent_bakes", service.settings.max_concurrent_bakes,
                          f"{exc.active} bakes are unfinished for this tenant, the limit is "
                          f"{service.settings.max_concurrent_bakes}", kind="too-many-bakes",
                          headers={"Retry-After": "5"}) from None
    if created:
        if spec.base is not None:
            service.runner.set_base(bake.id, spec.base)
        service.hub.notify()
        service.runner.submit(bake.id)
    else:
        response.headers["Idempotent-Replayed"] = "true"
    response.headers["Location"] = f"/v1/bakes/{bake.id}"
    return bake_info(bake)


@router.get("", response_model=BakeList, operation_id="list_bakes", summary="List bakes, newest first",
            responses=responses(401, 422))
def list_bakes(service: ServiceDep, tenant: Tenant,
               status: BakeStatus | None = None, limit: Annotated[int, Query(ge=1, le=1000)] = 100) -> BakeList:
    rows = service.store.bakes(tenant, limit=limit, status=status.value if status else None)
    return BakeList(items=[bake_info(b) for b in rows])


@router.get("/{bake_id}", response_model=BakeInfo, operation_id="get_bake", summary="A bake's status",
            responses=responses(401, 404, 422))
def get_bake(bake: OwnedBake) -> BakeInfo:
    return bake_info(bake)


@router.post("/{bake_id}/cancel", response_model=BakeInfo, operation_id="cancel_bake", summary="Cancel a bake",
             responses=responses(401, 404, 422))
def cancel_bake(bake: OwnedBake, service: ServiceDep) -> BakeInfo:
    """Idempotent; a finished bake is returned unchanged."""
    return bake_info(service.runner.cancel(bake))


# ---- outputs ------------------------------------------------------------------------------------------


def finished_workdir(service: Service, bake: BakeRow, what: str) -> Path:
    if bake.status is not BakeStatus.SUCCEEDED:
        raise ProblemError(409, "bake-not-finished", f"bake {bake.id} is {bake.status.value}; no {what} yet",
                           field="bake_id", status_of_bake=bake.status.value)
    return service.runner.workdir(bake.id)


@router.get("/{bake_id}/volume", operation_id="download_volume", summary="The baked .lpv volume",
            response_class=Response, responses={**download_responses(LPV_MEDIA_TYPE),
                                                **responses(400, 401, 404, 409, 416, 422)})
def download_volume(request: Request, bake: OwnedBake, service: ServiceDep) -> Response:
    path = finished_workdir(service, bake, "volume") / "volume.lpv"
    return file_response(request, path, bake.volume_sha256, LPV_MEDIA_TYPE, f"{bake.id}.lpv")


def read_manifest(workdir: Path) -> dict[str, TextureEntry]:
    raw = json.loads((workdir / "textures" / "manifest.json").read_text())
    entries = raw.get("textures", raw) if isinstance(raw, dict) else raw
    if isinstance(entries, dict):
        entries = [{"name": name, **entry} for name, entry in entries.items()]
    return {e["name"]: TextureEntry.model_validate(e) for e in entries}


@router.get("/{bake_id}/textures", response_model=TextureManifest, operation_id="list_textures",
            summary="The GPU textures' manifest", responses=responses(401, 404, 409, 422))
def list_textures(bake: OwnedBake, service: ServiceDep) -> TextureManifest:
    manifest = read_manifest(finished_workdir(service, bake, "textures"))
    return TextureManifest(textures=list(manifest.values()))


@router.get("/{bake_id}/textures/{name}", operation_id="download_texture", summary="One texture's raw bytes",
            response_class=Response, responses={**download_responses("application/octet-stream"),
                                                **responses(400, 401, 404, 409, 416, 422)})
def download_texture(name: str, request: Request, bake: OwnedBake, service: ServiceDep) -> Response:
    workdir = finished_workdir(service, bake, "textures")
    entry = read_manifest(workdir).get(name)
    if entry is None:
        raise ProblemError(404, "not-found", f"no texture {name!r}", field="name")
    return file_response(request, workdir / "textures" / f"{name}.bin", entry.sha256,
                         "application/octet-stream", f"{name}.bin")


@router.get("/{bake_id}/report", response_model=BakeReport, operation_id="get_report",
            summary="The quality report", responses=responses(401, 404, 409, 422))
def get_report(bake: OwnedBake, service: ServiceDep) -> BakeReport:
    workdir = finished_workdir(service, bake, "report")
    return BakeReport.model_validate(json.loads((workdir / "report.json").read_text()))


@lru_cache(maxsize=8)
def _volume(path: str, sha256: str) -> Any:
    from lightprobes.volume import read_volume

    return read_volume(Path(path))


@router.post("/{bake_id}/sample", response_model=SampleResult, operation_id="sample_volume", max_body_size=MAX_JSON_BYTES,
             summary="Irradiance at points, from the baked volume", responses=responses(400, 401, 404, 409, 422))
async def sample_volume(body: SampleRequest, bake: OwnedBake, service: ServiceDep) -> SampleResult:
    from lightprobes.sampler import blended_probes, sample

    if len(body.normals) != len(body.points):
        raise field_error(422, "validation", "normals",
                          f"needs one normal per point: {len(body.points)} points, {len(body.normals)} normals")
    limit = service.settings.max_sample_points
    if len(body.points) > limit:
        raise limit_error(422, "max_sample_points", limit,
                          f"points: {len(body.points)} points, over the limit of {limit}", field="points")
    normals = np.asarray(body.normals, dtype=np.float64)
    lengths = np.linalg.norm(normals, axis=1)
    if np.any(lengths == 0):
        index = int(np.argmax(lengths == 0))
        raise field_error(422, "validation", f"normals[{index}]", "must not be the zero vector")
    path = finished_workdir(service, bake, "volume") / "volume.lpv"
    volume = _volume(str(path), bake.volume_sha256)
    points = np.asarray(body.points, dtype=np.float64)
    result = await run_in_threadpool(sample, volume, points, normals / lengths[:, None])
    probes, weights = blended_probes(result)
    return SampleResult(irradiance=np.asarray(result.irradiance, dtype=np.float64).tolist(), tet=np.asarray(result.tet).astype(int).tolist(),
                        probes=probes, weights=weights)


SHADER_MEDIA_TYPE = "text/plain; charset=utf-8"


@lru_cache(maxsize=8)
def _shader(path: str, sha256: str) -> str:
    from lightprobes.shader import glsl_chunk

    return glsl_chunk(_volume(path, sha256), source=f"volume sha256 {sha256}")


@router.get("/{bake_id}/shader", operation_id="get_shader", summary="The GLSL chunk that samples the volume",
            response_class=Response,
            responses={200: {"description": "GLSL ES 3.00 source (also GLSL 3.30), docs/shader.md",
                             "content": {"text/plain": {"schema": {"type": "string"}}}},
                       304: {"description": "unchanged (If-None-Match matched)"},
                       **responses(401, 404, 409, 422)})
def get_shader(request: Request, bake: OwnedBake, service: ServiceDep) -> Response:
    from lightprobes.shader import ShaderError, chunk_etag

    path = finished_workdir(service, bake, "shader") / "volume.lpv"
    try:
        text = _shader(str(path), bake.volume_sha256)
    except ShaderError as exc:
        raise ProblemError(409, "conflict", str(exc), field="bake_id") from None
    etag = chunk_etag(text)
    headers = {"ETag": etag, "Cache-Control": "no-cache"}
    if_none_match = request.headers.get("if-none-match")
    if if_none_match is not None and etag in [c.strip().removeprefix("W/") for c in if_none_match.split(",")]:
        return Response(status_code=304, headers=headers)
    return Response(text, media_type=SHADER_MEDIA_TYPE, headers=headers)
