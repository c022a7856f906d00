"""Liveness and the dashboard."""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse

from service.models import Health
from service.problems import ProblemError, responses

router = APIRouter()

STATIC_DIR = Path(__file__).resolve().parent.parent / "static"


def _version() -> str:
    try:
        return version("probebake")
    except PackageNotFoundError:
        return "0+unknown"


@router.get("/healthz", response_model=Health, operation_id="healthz", tags=["system"], summary="Liveness")
def healthz() -> Health:
    return Health(status="ok", version=_version())


@router.get("/", operation_id="dashboard", tags=["system"], summary="The dashboard", response_class=FileResponse,
            responses={200: {"content": {"text/html": {"schema": {"type": "string"}}}, "description": "HTML"},
                       **responses(404)})
def dashboard() -> FileResponse:
    index = STATIC_DIR / "index.html"
    if not index.is_file():
        raise ProblemError(404, "not-found", "the dashboard is not installed")
    return FileResponse(index, media_type="text/html")
