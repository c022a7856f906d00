"""probebake's Python SDK: a client for the HTTP service (sync and async) and the volume reader.

    from client import Client, Volume
    with Client("http://127.0.0.1:8000") as pb:
        bake = pb.bake(pb.upload_scene("room.glb"), pb.create_layout(grid={...}), "draft")
        bake.wait()
        volume = Volume.load(bake.download("out").volume)
"""

from lightprobes.volume import Volume

from ._async import AsyncBake, AsyncClient
from ._client import Bake, Client, Download
from ._errors import (
    AuthenticationError,
    BadRequestError,
    BakeCancelledError,
    BakeError,
    BakeFailedError,
    BakeNotFinishedError,
    ConflictError,
    IdempotencyKeyReusedError,
    IntegrityError,
    InvalidFieldError,
    InvalidLayoutError,
    InvalidQualityError,
    InvalidSceneError,
    LimitExceededError,
    MalformedBodyError,
    NotFoundError,
    PayloadTooLargeError,
    ProbebakeError,
    ProblemError,
    ServerError,
    TooManyBakesError,
    TransportError,
    UnknownReferenceError,
)
from ._models import BakeEvent, BakeState, BakeStatus, Layout, Scene

__all__ = [
    "AsyncBake",
    "AsyncClient",
    "AuthenticationError",
    "BadRequestError",
    "Bake",
    "BakeCancelledError",
    "BakeError",
    "BakeEvent",
    "BakeFailedError",
    "BakeNotFinishedError",
    "BakeState",
    "BakeStatus",
    "Client",
    "ConflictError",
    "Download",
    "IdempotencyKeyReusedError",
    "IntegrityError",
    "InvalidFieldError",
    "InvalidLayoutError",
    "InvalidQualityError",
    "InvalidSceneError",
    "Layout",
    "LimitExceededError",
    "MalformedBodyError",
    "NotFoundError",
    "PayloadTooLargeError",
    "ProbebakeError",
    "ProblemError",
    "Scene",
    "ServerError",
    "TooManyBakesError",
    "TransportError",
    "UnknownReferenceError",
    "Volume",
]
