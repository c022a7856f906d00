"""The one shape of a refused input: which field, and why. Layouts, quality and scenes raise subclasses."""

from __future__ import annotations


class FieldError(ValueError):
    """An input field is invalid. `field` names it as a path (``"grid.resolution[1]"``), `reason` says why."""

    def __init__(self, field: str, reason: str):
        super().__init__(f"{field}: {reason}")
        self.field = field
        self.reason = reason
