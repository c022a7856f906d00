"""`/v1/layouts`: validate a probe layout, count its probes and tetrahedra, keep it for bakes."""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, Response
from fastapi.concurrency import run_in_threadpool

from service.deps import Service, ServiceDep, Tenant
from service.layouts import build_layout_placed, layout_id
from service.models import MAX_JSON_BYTES, LayoutInfo, LayoutSpec
from service.problems import ProblemError, responses

router = APIRouter(prefix="/v1/layouts", tags=["layouts"])


def scene_file(service: Service, tenant: str, scene_id: str) -> Path | None:
    """The stored scene file of the caller's scene `scene_id`, or None."""
    if service.store.scene(scene_id, tenant) is None:
        return None
    path = service.artifacts.path(scene_id.removeprefix("sha256:"))
    return path if path.is_file() else None


def store_layout(service: Service, tenant: str, spec: LayoutSpec, prefix: str = "") -> LayoutInfo:
    """Build (validating) and keep a layout; the same body gives the same id. Blocking."""
    from lightprobes.tetmesh import build_mesh

    lid = layout_id(spec)
    known = service.store.layout(lid, tenant)
    if known is not None:
        return LayoutInfo.model_validate(known[1])
    layout, placement = build_layout_placed(spec, service.settings.max_probes, prefix,
                                            lambda sid: scene_file(service, tenant, sid))
    mesh = build_mesh(layout)
    info = LayoutInfo(id=lid, probe_count=layout.probe_count, tet_count=int(mesh.vertices.shape[0]),
                      warnings=list(layout.warnings) + list(getattr(mesh, "warnings", []) or []), placement=placement)
    service.store.add_layout(lid, tenant, spec.model_dump(mode="json"), info.model_dump(mode="json"))
    return info


@router.post("", status_code=201, response_model=LayoutInfo, operation_id="create_layout", max_body_size=MAX_JSON_BYTES,
             summary="Create a probe layout", responses=responses(400, 401, 422))
async def create_layout(spec: LayoutSpec, response: Response, service: ServiceDep, tenant: Tenant) -> LayoutInfo:
    info = await run_in_threadpool(store_layout, service, tenant, spec)
    response.headers["Location"] = f"/v1/layouts/{info.id}"
    return info


@router.get("/{layout_id}", response_model=LayoutInfo, operation_id="get_layout", summary="Describe a layout",
            responses=responses(401, 404, 422))
def get_layout(layout_id: str, service: ServiceDep, tenant: Tenant) -> LayoutInfo:
    known = service.store.layout(layout_id, tenant)
    if known is None:
        raise ProblemError(404, "not-found", f"no layout {layout_id}", field="layout_id")
    return LayoutInfo.model_validate(known[1])
