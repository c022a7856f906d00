"""RFC 9457 problem details: one `type` URI per error kind, the offending field named.

Every error the service sends, FastAPI's own 404/405/422 included, is `application/problem+json`
shaped like `Problem`. The kinds are listed in `KINDS` (and in docs/http-api.md).
"""

from __future__ import annotations

import logging
import re
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field
from starlette.datastructures import Headers
from starlette.exceptions import HTTPException as StarletteHTTPException

log = logging.getLogger("probebake.service")

PROBLEM_MEDIA_TYPE = "application/problem+json"
TYPE_BASE = "https://probebake.dev/problems/"

# kind -> title; the type URI is TYPE_BASE + kind and never changes.
KINDS: dict[str, str] = {
    "validation": "A request field is invalid",
    "malformed-body": "The request body cannot be parsed",
    "invalid-scene": "The scene cannot be loaded",
    "invalid-layout": "The probe layout is invalid",
    "invalid-quality": "The bake quality is invalid",
    "unknown-reference": "The request refers to a resource that does not exist",
    "limit-exceeded": "A configured limit was exceeded",
    "payload-too-large": "The request body is larger than the configured limit",
    "too-many-bakes": "Too many unfinished bakes for this tenant",
    "unauthorized": "A valid bearer token is required",
    "not-found": "No such resource",
    "method-not-allowed": "The method is not allowed on this resource",
    "unsupported-media-type": "The request's content type is not accepted",
    "not-acceptable": "The requested representation is not available",
    "range-not-satisfiable": "The requested range is outside the file",
    "conflict": "The resource is in a state that forbids the request",
    "idempotency-key-reused": "The Idempotency-Key was used with a different request body",
    "bake-not-finished": "The bake has not produced this output",
    "internal": "The service failed",
    "http-error": "The request failed",
}


class FieldError(BaseModel):
    field: str = Field(description="dotted path of the offending field, e.g. `grid.resolution[0]`")
    reason: str


class Problem(BaseModel):
    """An RFC 9457 problem. Extension members: `field`, `errors`, `limit`, `maximum`."""

    model_config = ConfigDict(extra="allow")

    type: str = Field(description="stable URI naming the error kind")
    title: str
    status: int
    detail: str = ""
    instance: str | None = None
    field: str | None = Field(default=None, description="the offending request field, when there is one")
    errors: list[FieldError] | None = Field(default=None, description="every invalid field, for validation")
    limit: str | None = Field(default=None, description="the configured limit that was exceeded")
    maximum: float | None = Field(default=None, description="the limit's value")


class ProblemError(Exception):
    """Raised anywhere behind a route; the handler turns it into a problem+json response."""

    def __init__(self, status: int, kind: str, detail: str = "", *, field: str | None = None,
                 headers: dict[str, str] | None = None, **extra: Any):
        super().__init__(detail or KINDS[kind])
        self.status = status
        self.kind = kind
        self.detail = detail
        self.field = field
        self.headers = headers
        self.extra = extra


def field_error(status: int, kind: str, field: str, reason: str) -> ProblemError:
    return ProblemError(status, kind, f"{field}: {reason}", field=field,
                        errors=[{"field": field, "reason": reason}])


def limit_error(status: int, limit: str, maximum: float, detail: str, *, field: str | None = None,
                kind: str = "limit-exceeded", headers: dict[str, str] | None = None) -> ProblemError:
    return ProblemError(status, kind, detail, field=field, limit=limit, maximum=maximum, headers=headers)


def problem_response(request: Request | None, status: int, kind: str, detail: str = "", *,
                     field: str | None = None, headers: dict[str, str] | None = None,
                     **extra: Any) -> JSONResponse:
    body: dict[str, Any] = {"type": TYPE_BASE + kind, "title": KINDS[kind], "status": status,
                            "detail": detail or KINDS[kind]}
    if request is not None:
        body["instance"] = request.url.path
    if field is not None:
        body["field"] = field
    body.update({k: v for k, v in extra.items() if v is not None})
    return JSONResponse(body, status_code=status, media_type=PROBLEM_MEDIA_TYPE, headers=headers)


# pydantic puts the union member it tried into `loc` ("str", "LayoutSpec", "tuple[int, int, int]")
_UNION_TAG = re.compile(r"^(str|int|float|bool|[a-z]+\[.*\]|[A-Z][A-Za-z0-9]+|function-[a-z]+\[.*\]|constrained-[a-z]+)$")


def _is_tag(part: Any) -> bool:
    return isinstance(part, str) and _UNION_TAG.match(part) is not None


def dotted(loc: tuple[Any, ...] | list[Any]) -> str:
    """("body", "grid", "min", 0) -> "grid.min[0]"; the request part is dropped for the body only."""
    parts = [p for i, p in enumerate(loc) if not (i > 0 and loc[0] != "header" and _is_tag(p))]
    if parts and parts[0] == "body":
        parts = parts[1:]
    text = ""
    for part in parts:
        if isinstance(part, int):
            text += f"[{part}]"
        else:
            text += ("." if text else "") + str(part)
    return text or "body"


def errors_from_pydantic(errors: list[dict[str, Any]], prefix: str = "") -> list[dict[str, str]]:
    """Field errors; of a union's members, a bare-string member's complaint is dropped when another
    member got further (an object given for `layout` is a layout, not a wrong id)."""
    deeper = [e for e in errors if "str" not in e.get("loc", ())]
    out = []
    for error in deeper or errors:
        field = dotted(tuple(error.get("loc", ())))
        if prefix:
            field = prefix if field == "body" else f"{prefix}.{field}"
        out.append({"field": field, "reason": str(error.get("msg", "invalid"))})
    return out


_STATUS_KINDS = {400: "malformed-body", 401: "unauthorized", 404: "not-found", 405: "method-not-allowed",
                 406: "not-acceptable", 409: "conflict", 413: "payload-too-large",
                 415: "unsupported-media-type", 416: "range-not-satisfiable"}


def install(app: FastAPI) -> None:
    """Route every error through problem+json."""

    @app.exception_handler(ProblemError)
    async def _problem(request: Request, exc: ProblemError) -> JSONResponse:
        return problem_response(request, exc.status, exc.kind, exc.detail, field=exc.field,
                                headers=exc.headers, **exc.extra)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        raw = list(exc.errors())
        if any(e.get("type") == "json_invalid" for e in raw):
            reason = next(str(e.get("ctx", {}).get("error", e.get("msg"))) for e in raw
                          if e.get("type") == "json_invalid")
            return problem_response(request, 400, "malformed-body", f"body: not valid JSON ({reason})",
                                    field="body", errors=[{"field": "body", "reason": reason}])
        errors = errors_from_pydantic(raw)
        detail = "; ".join(f"{e['field']}: {e['reason']}" for e in errors)
        return problem_response(request, 422, "validation", detail, field=errors[0]["field"] if errors else None,
                                errors=errors)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        kind = _STATUS_KINDS.get(exc.status_code, "http-error")
        detail = exc.detail if isinstance(exc.detail, str) else KINDS[kind]
        field = "body" if kind in ("malformed-body", "payload-too-large") else None
        if kind == "malformed-body" and field == "body" and "body" in detail and ":" not in detail:
            detail = "body: cannot be parsed (JSON bodies must be UTF-8)"
        return problem_response(request, exc.status_code, kind, detail, field=field,
                                headers=getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def _internal(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return problem_response(request, 500, "internal", f"{type(exc).__name__}: the service failed")


def responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI `responses` entries declaring problem+json for the given statuses."""
    out: dict[int | str, dict[str, Any]] = {}
    for status in statuses:
        out[status] = {"description": _DESCRIPTIONS.get(status, "Error"),
                       "content": {PROBLEM_MEDIA_TYPE: {"schema": {"$ref": "#/components/schemas/Problem"}}}}
    return out


_DESCRIPTIONS = {400: "Malformed request", 401: "Missing or unknown bearer token", 404: "Not found",
                 409: "Conflict", 413: "Payload too large", 415: "Unsupported media type",
                 416: "Range not satisfiable", 422: "Invalid field", 429: "Too many bakes",
                 500: "Internal error"}


class DeclaredBodyLimit:
    """Refuse a non-multipart request whose Content-Length is over `limit`, as a problem, unread.

    (A chunked body is cut by the routes' own `max_body_size`; uploads have their own streaming limit.)
    """

    def __init__(self, app: Any, limit: int):
        self.app = app
        self.limit = limit

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] == "http":
            headers = Headers(scope=scope)
            length = headers.get("content-length", "")
            if (length.isdigit() and int(length) > self.limit
                    and not headers.get("content-type", "").startswith("multipart/")):
                response = problem_response(None, 413, "payload-too-large",
                                            f"body: {length} bytes, over the limit of {self.limit}",
                                            field="body", limit="max_json_bytes", maximum=self.limit)
                await response(scope, receive, send)
                return
        await self.app(scope, receive, send)
