"""The SDK's exceptions: one class per problem kind the service sends (its `type` URI ends in the kind).

    ProbebakeError
    ├── TransportError              the service could not be reached or did not answer in time
    ├── ProblemError                the service answered with an RFC 9457 problem (status >= 400)
    │   ├── BadRequestError           400/422
    │   │   ├── InvalidFieldError       validation: a request field is invalid (`field` names it)
    │   │   ├── MalformedBodyError      malformed-body: the body is not valid JSON
    │   │   ├── InvalidSceneError       invalid-scene: the scene file or its settings cannot be loaded
    │   │   ├── InvalidLayoutError      invalid-layout
    │   │   ├── InvalidQualityError     invalid-quality (e.g. an unknown preset)
    │   │   └── UnknownReferenceError   unknown-reference: a bake names a scene or layout that is gone
    │   ├── AuthenticationError       unauthorized (401)
    │   ├── NotFoundError             not-found (404; also another tenant's resource)
    │   ├── ConflictError             conflict (409)
    │   │   ├── IdempotencyKeyReusedError  the key was used with a different body
    │   │   └── BakeNotFinishedError       the bake has not produced this output yet
    │   ├── LimitExceededError        limit-exceeded (`limit`, `maximum` name it)
    │   │   ├── PayloadTooLargeError    payload-too-large (413)
    │   │   └── TooManyBakesError       too-many-bakes (429)
    │   └── ServerError               internal, or any 5xx
    ├── BakeError                   a bake ended without a volume
    │   ├── BakeFailedError           it failed (the message is the service's error)
    │   └── BakeCancelledError        it was cancelled
    └── IntegrityError              a downloaded file does not match its sha256

A kind this SDK does not know maps to the class of its status code. Misuse of the SDK itself (a path
that does not exist, an argument of the wrong kind) raises the usual `ValueError`/`TypeError`/
`FileNotFoundError`, never one of these.
"""

from __future__ import annotations

import json
from typing import Any

import httpx


class ProbebakeError(Exception):
    """Base of every error the SDK raises about the service or a bake."""


class TransportError(ProbebakeError):
    """Connecting, sending or receiving failed (after the retries an idempotent request gets)."""


class ProblemError(ProbebakeError):
    """The service answered with an error. Carries the problem+json members.

    status : HTTP status code
    type   : the problem's stable type URI (one per error kind)
    title  : short summary of the kind
    detail : what went wrong with this request
    field  : the offending request field (e.g. ``"grid.resolution"``), or None
    problem: the whole problem object as sent
    """

    def __init__(self, status: int, problem: dict[str, Any]):
        self.status = status
        self.problem = problem
        self.type = str(problem.get("type") or "about:blank")
        self.title = str(problem.get("title") or httpx.codes.get_reason_phrase(status) or "Error")
        self.detail = str(problem.get("detail") or "")
        field = problem.get("field")
        errors = problem.get("errors")
        if field is None and isinstance(errors, list) and errors and isinstance(errors[0], dict):
            field = errors[0].get("field")
        self.field = str(field) if field is not None else None
        super().__init__(self._message())

    def _message(self) -> str:
        text = f"{self.status} {self.title}"
        if self.detail:
            text += f": {self.detail}"
        if self.field and self.field not in self.detail:
            text += f" (field {self.field})"
        return text


class BadRequestError(ProblemError):
    """400 or 422: the request is malformed or a field is invalid."""


class InvalidFieldError(BadRequestError):
    """A request field failed validation; `field` names it, `problem["errors"]` lists every one."""


class MalformedBodyError(BadRequestError):
    """The request body is not valid JSON."""


class InvalidSceneError(BadRequestError):
    """The uploaded scene (or its settings) cannot be loaded."""


class InvalidLayoutError(BadRequestError):
    """The probe layout is invalid (bounds, resolution, points, removals)."""


class InvalidQualityError(BadRequestError):
    """The bake quality is invalid (an unknown preset, a field out of range)."""


class UnknownReferenceError(BadRequestError):
    """The request names a scene or layout that does not exist."""


class AuthenticationError(ProblemError):
    """401: the service wants a bearer token, or does not know this one."""


class NotFoundError(ProblemError):
    """404: the resource does not exist, or belongs to another tenant."""


class ConflictError(ProblemError):
    """409: the resource is in a state that forbids the request."""


class IdempotencyKeyReusedError(ConflictError):
    """The Idempotency-Key was sent before with a different request body."""


class BakeNotFinishedError(ConflictError):
    """The bake has not produced the requested output (volume, textures, report) yet."""


class LimitExceededError(ProblemError):
    """A configured limit was reached; `limit` names it and `maximum` is its value."""

    @property
    def limit(self) -> str | None:
        return self.problem.get("limit")

    @property
    def maximum(self) -> float | None:
        return self.problem.get("maximum")


class PayloadTooLargeError(LimitExceededError):
    """413: the upload is larger than the configured limit."""


class TooManyBakesError(LimitExceededError):
    """429: the tenant has as many bakes running as it may."""


class ServerError(ProblemError):
    """5xx: the service failed."""


class BakeError(ProbebakeError):
    """A bake reached a terminal state other than `succeeded`. `bake` is its last status."""

    def __init__(self, message: str, bake: Any = None):
        super().__init__(message)
        self.bake = bake


class BakeFailedError(BakeError):
    """The bake failed; the message is the service's `error`."""


class BakeCancelledError(BakeError):
    """The bake was cancelled."""


class IntegrityError(ProbebakeError):
    """A downloaded file's sha256 differs from the one the service declared."""


TYPE_BASE = "https://probebake.dev/problems/"

_BY_KIND: dict[str, type[ProblemError]] = {
    "validation": InvalidFieldError,
    "malformed-body": MalformedBodyError,
    "invalid-scene": InvalidSceneError,
    "invalid-layout": InvalidLayoutError,
    "invalid-quality": InvalidQualityError,
    "unknown-reference": UnknownReferenceError,
    "unauthorized": AuthenticationError,
    "not-found": NotFoundError,
    "conflict": ConflictError,
    "idempotency-key-reused": IdempotencyKeyReusedError,
    "bake-not-finished": BakeNotFinishedError,
    "limit-exceeded": LimitExceededError,
    "payload-too-large": PayloadTooLargeError,
    "too-many-bakes": TooManyBakesError,
    "internal": ServerError,
}

_BY_STATUS: dict[int, type[ProblemError]] = {
    400: BadRequestError,
    401: AuthenticationError,
    403: AuthenticationError,
    404: NotFoundError,
    409: ConflictError,
    413: PayloadTooLargeError,
    422: BadRequestError,
    429: TooManyBakesError,
}


def error_class(status: int, problem_type: str | None) -> type[ProblemError]:
    """The exception class for a problem: by its kind when known, else by the status code."""
    kind = (problem_type or "").rstrip("/").rsplit("/", 1)[-1]
    if kind in _BY_KIND:
        return _BY_KIND[kind]
    return _BY_STATUS.get(status, ServerError if status >= 500 else ProblemError)


def problem_error(response: httpx.Response) -> ProblemError:
    """The exception for an error response: problem+json members when the body is one, else the text."""
    try:
        body = json.loads(response.content) if response.content else {}
    except (ValueError, UnicodeDecodeError):
        body = {}
    if not isinstance(body, dict):
        body = {}
    if not body:
        body = {"detail": response.text[:500]}
    status = response.status_code
    return error_class(status, body.get("type"))(status, body)
