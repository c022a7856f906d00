"""Immutable file downloads: strong ETag = sha256, 304 on If-None-Match, Range via FileResponse."""

from __future__ import annotations

from pathlib import Path

from fastapi import Request, Response
from fastapi.responses import FileResponse
from starlette.responses import MalformedRangeHeader, RangeNotSatisfiable

from service.problems import ProblemError

CACHE_CONTROL = "public, max-age=31536000, immutable"


def _matches(if_none_match: str, etag: str) -> bool:
    candidates = [c.strip() for c in if_none_match.split(",")]
    return "*" in candidates or any(c.removeprefix("W/") == etag for c in candidates)


def file_response(request: Request, path: Path, sha256: str, media_type: str, filename: str) -> Response:
    etag = f'"{sha256}"'
    headers = {"ETag": etag, "Cache-Control": CACHE_CONTROL}
    if_none_match = request.headers.get("if-none-match")
    if if_none_match is not None and _matches(if_none_match, etag):
        return Response(status_code=304, headers=headers)
    http_range = request.headers.get("range")
    if http_range is not None:
        try:
            FileResponse._parse_range_header(http_range, path.stat().st_size)
        except MalformedRangeHeader as exc:
            raise ProblemError(400, "malformed-body", f"Range: {exc.content}", field="Range") from None
        except RangeNotSatisfiable as exc:
            raise ProblemError(416, "range-not-satisfiable", f"Range: the file has {exc.max_size} bytes",
                               field="Range", headers={"Content-Range": f"bytes */{exc.max_size}"}) from None
    return FileResponse(path, media_type=media_type, headers=headers, filename=filename,
                        content_disposition_type="attachment")


def download_responses(media_type: str) -> dict[int | str, dict]:
    """OpenAPI entries for a download route's 200, 206 and 304."""
    binary = {media_type: {"schema": {"type": "string", "format": "binary"}}}
    etag = {"ETag": {"description": "strong: the file's sha256 in quotes", "schema": {"type": "string"}}}
    return {
        200: {"description": "the file", "content": binary, "headers": etag},
        206: {"description": "the requested byte range", "content": binary, "headers": etag},
        304: {"description": "unchanged (If-None-Match matched)", "headers": etag},
    }
