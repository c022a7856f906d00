"""From the HTTP layout body to a `lightprobes.layout.Layout`, with the service's probe limit."""

from __future__ import annotations

import hashlib
import json

from lightprobes import layout as core
from service.models import LayoutSpec
from service.problems import ProblemError


def layout_id(spec: LayoutSpec) -> str:
    """`sha256:<hex>` of the canonical JSON of the body: the same layout gives the same id."""
    canonical = json.dumps(spec.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))
    return "sha256:" + hashlib.sha256(canonical.encode()).hexdigest()


def build_layout(spec: LayoutSpec, max_probes: int, prefix: str = "") -> core.Layout:
    """Raises ProblemError 422 naming the field (`limit-exceeded` with `max_probes` for too many probes).

    prefix: where the layout sits in the request (`"layout"` inside a bake body), for field names.
    """
    try:
        return core.layout_from_spec(spec.model_dump(mode="json", exclude_none=True), max_probes=max_probes)
    except core.LayoutError as exc:
        field = f"{prefix}.{exc.field}" if prefix else exc.field
        over = isinstance(exc, core.ProbeLimitError)
        extra = {"limit": "max_probes", "maximum": max_probes} if over else {}
        raise ProblemError(422, "limit-exceeded" if over else "invalid-layout", f"{field}: {exc.reason}",
                           field=field, errors=[{"field": field, "reason": exc.reason}], **extra) from None
