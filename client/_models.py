"""The service's resources as pydantic models (DESIGN §4), shared by the sync and async clients.

Models accept members they do not know (a newer service may add some) and keep them as extras.
"""

from __future__ import annotations

import json
from datetime import datetime
from enum import StrEnum
from typing import Any

from pydantic import BaseModel, ConfigDict, Field


class _Resource(BaseModel):
    model_config = ConfigDict(extra="allow", frozen=True)


class BakeStatus(StrEnum):
    """A bake's state; `succeeded`, `failed` and `cancelled` are terminal and never change."""

    QUEUED = "queued"
    RUNNING = "running"
    CANCELLING = "cancelling"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"

    @property
    def terminal(self) -> bool:
        return self in (BakeStatus.SUCCEEDED, BakeStatus.FAILED, BakeStatus.CANCELLED)


class Bounds(_Resource):
    min: tuple[float, float, float]
    max: tuple[float, float, float]


class Scene(_Resource):
    """An uploaded scene; `id` is ``"sha256:<hex>"`` of its canonical form."""

    id: str
    triangles: int
    bounds: Bounds
    materials: list[str] = Field(default_factory=list)
    lights: list[Any] = Field(default_factory=list)
    warnings: list[str] = Field(default_factory=list)


class Layout(_Resource):
    id: str
    probe_count: int
    tet_count: int
    warnings: list[str] = Field(default_factory=list)
    #: placement by lighting's report (`auto.target_error`): error before and after, passes, where probes went
    placement: dict[str, Any] | None = None


class Stage(_Resource):
    name: str
    done: int = 0
    total: int = 0


class BakeState(_Resource):
    """A bake's status monitor, as `GET /v1/bakes/{id}` returns it."""

    id: str
    status: BakeStatus
    scene: str | None = None
    layout: str | None = None
    quality: dict[str, Any] = Field(default_factory=dict)
    stages: list[Stage] = Field(default_factory=list)
    progress: float = 0.0
    created: datetime | None = None
    started: datetime | None = None
    finished: datetime | None = None
    error: str | None = None


class BakeEvent(_Resource):
    """One event of a bake's SSE stream, or of the multiplexed stream of all bakes.

    id    : on a bake's stream, its event sequence number (increasing by one, kept across service
            restarts); on the multiplexed stream, the cursor over all events (increasing, with gaps)
    event : ``"state"``, ``"progress"`` or ``"done"`` (``"done"`` is a bake's last)
    data  : the event's JSON payload
    """

    id: int
    event: str
    data: dict[str, Any] = Field(default_factory=dict)

    @property
    def bake_id(self) -> str | None:
        return self.data.get("bake_id")

    @property
    def seq(self) -> int | None:
        """The bake's own event number (equal to `id` on a bake's stream)."""
        return self.data.get("seq")

    @property
    def time(self) -> float | None:
        """Unix seconds when the service stored the event."""
        return self.data.get("time")

    @property
    def status(self) -> BakeStatus | None:
        try:
            return BakeStatus(self.data.get("status"))
        except ValueError:
            return None

    @property
    def stage(self) -> str | None:
        return self.data.get("stage")

    @property
    def done(self) -> int | None:
        return self.data.get("done")

    @property
    def total(self) -> int | None:
        return self.data.get("total")


class TextureInfo(_Resource):
    """A manifest entry of a GPU texture (three.js format and type names)."""

    name: str
    width: int
    height: int
    depth: int = 1
    format: str
    type: str
    byte_length: int
    sha256: str


class SampleResult(_Resource):
    """Irradiance per point (RGB), the tet of the volume's mesh there, and the probes it was blended from
    with their weights: the tet's four, or on a volume that names its layout grid the lattice cell's eight
    (then, on a refined grid, its half cell's added probes that weigh)."""

    irradiance: list[tuple[float, float, float]]
    tet: list[int] = Field(default_factory=list)
    probes: list[list[int]] = Field(default_factory=list)
    weights: list[list[float]] = Field(default_factory=list)


def parse_event(event: str, data: str, event_id: str) -> BakeEvent:
    """A `BakeEvent` from the raw SSE fields; a payload that is not a JSON object lands in data["value"]."""
    try:
        payload = json.loads(data) if data else {}
    except ValueError:
        payload = {"value": data}
    if not isinstance(payload, dict):
        payload = {"value": payload}
    return BakeEvent(id=int(event_id), event=event, data=payload)


def parse_manifest(body: Any) -> list[TextureInfo]:
    """The textures manifest, given as a list of entries or as a mapping name -> entry."""
    if isinstance(body, dict) and "textures" in body:
        body = body["textures"]
    if isinstance(body, dict):
        return [TextureInfo.model_validate({"name": name, **entry}) for name, entry in body.items()]
    return [TextureInfo.model_validate(entry) for entry in body]
