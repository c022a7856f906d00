"""From the HTTP layout body to a `lightprobes.layout.Layout`, with the service's probe limit."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from pathlib import Path

from lightprobes import layout as core
from service.models import LayoutSpec
from service.problems import ProblemError


def layout_id(spec: LayoutSpec) -> str:
    """`sha256:<hex>` of the canonical JSON of the body: the same layout gives the same id."""
    body = spec.model_dump(mode="json")
    for key in ("auto", "scene"):  # absent parts leave the ids layouts had before they existed
        if body.get(key) is None:
            body.pop(key, None)
    canonical = json.dumps(body, sort_keys=True, separators=(",", ":"))
    return "sha256:" + hashlib.sha256(canonical.encode()).hexdigest()


def build_layout(spec: LayoutSpec, max_probes: int, prefix: str = "",
                 scene_path: Callable[[str], Path | None] | None = None) -> core.Layout:
    """Raises ProblemError 422 naming the field (`limit-exceeded` with `max_probes` for too many probes).

    prefix: where the layout sits in the request (`"layout"` inside a bake body), for field names.
    scene_path: scene id -> its stored `Scene.to_bytes()` file (or None when unknown), for `auto`.
    """
    return build_layout_placed(spec, max_probes, prefix, scene_path)[0]


def build_layout_placed(spec: LayoutSpec, max_probes: int, prefix: str = "",
                        scene_path: Callable[[str], Path | None] | None = None) -> tuple[core.Layout, dict | None]:
    """`build_layout` and the report of placement by lighting (None without `auto.target_error`)."""
    place = None
    if spec.auto is not None:
        place = _placer(spec, prefix, scene_path)
    try:
        layout = core.layout_from_spec(spec.model_dump(mode="json", exclude_none=True), max_probes=max_probes,
                                       place=place)
        return layout, getattr(place, "lighting", None)
    except core.LayoutError as exc:
        field = f"{prefix}.{exc.field}" if prefix else exc.field
        over = isinstance(exc, core.ProbeLimitError)
        extra = {"limit": "max_probes", "maximum": max_probes} if over else {}
        raise ProblemError(422, "limit-exceeded" if over else "invalid-layout", f"{field}: {exc.reason}",
                           field=field, errors=[{"field": field, "reason": exc.reason}], **extra) from None


def _placer(spec: LayoutSpec, prefix: str, scene_path):
    field = f"{prefix}.scene" if prefix else "scene"
    path = scene_path(spec.scene) if (scene_path is not None and spec.scene) else None
    if path is None:
        reason = (f"no scene {spec.scene} (upload it first)" if spec.scene else
                  "automatic placement needs the scene: name it here, or post the layout inline with a bake")
        raise ProblemError(422, "invalid-layout" if not spec.scene else "unknown-reference", f"{field}: {reason}",
                           field=field, errors=[{"field": field, "reason": reason}])
    from worker.placement import placer
    from worker.scene import Scene

    return placer(Scene.from_bytes(Path(path).read_bytes()))
