"""From the HTTP layout body to a `lightprobes.layout.Layout`, with the service's probe limit."""

from __future__ import annotations

import hashlib
import json
import math

from lightprobes import layout as core
from service.models import LayoutSpec
from service.problems import ProblemError, limit_error


def layout_id(spec: LayoutSpec) -> str:
    """`sha256:<hex>` of the canonical JSON of the body: the same layout gives the same id."""
    canonical = json.dumps(spec.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))
    return "sha256:" + hashlib.sha256(canonical.encode()).hexdigest()


def expected_probes(spec: LayoutSpec) -> int:
    """Upper bound of the probe count, computed before anything is allocated."""
    count = len(spec.points)
    grid = spec.grid
    if grid is not None:
        if grid.resolution is not None:
            cells = grid.resolution
        elif grid.spacing is not None:
            spacing = grid.spacing if isinstance(grid.spacing, tuple) else (grid.spacing,) * 3
            if len(spacing) != 3:
                return count
            cells = tuple(math.ceil(abs(hi - lo) / s) if math.isfinite(abs(hi - lo) / s) else 10**12
                          for lo, hi, s in zip(grid.min, grid.max, spacing, strict=True))
        else:
            return count
        count += math.prod(c + 1 for c in cells)
    return count


def build_layout(spec: LayoutSpec, max_probes: int, prefix: str = "") -> core.Layout:
    """Raises ProblemError 422 (limit `max_probes`, or the core's LayoutError with its field).

    prefix: where the layout sits in the request (`"layout"` inside a bake body), for field names.
    """
    if expected_probes(spec) > max_probes:
        raise limit_error(422, "max_probes", max_probes,
                          f"the layout has {expected_probes(spec)} probes, over the limit of {max_probes}",
                          field=_join(prefix, "grid" if spec.grid is not None else "points"))
    parts = []
    try:
        if spec.grid is not None:
            parts.append(core.grid(spec.grid.min, spec.grid.max, resolution=spec.grid.resolution,
                                   spacing=spec.grid.spacing))
        if spec.points:
            parts.append(core.points(spec.points))
        if not parts:
            raise core.LayoutError("grid", "a layout needs a grid or points")
        result = core.combine(*parts, remove=list(spec.remove))
    except core.LayoutError as exc:
        raise layout_problem(exc, prefix) from None
    if result.probe_count > max_probes:
        raise limit_error(422, "max_probes", max_probes,
                          f"the layout has {result.probe_count} probes, over the limit of {max_probes}",
                          field=prefix or None)
    return result


def layout_problem(exc: core.LayoutError, prefix: str = "") -> ProblemError:
    field = _join(prefix, exc.field)
    return ProblemError(422, "invalid-layout", f"{field}: {exc.reason}", field=field,
                        errors=[{"field": field, "reason": exc.reason}])


def _join(prefix: str, field: str) -> str:
    return f"{prefix}.{field}" if prefix else field
