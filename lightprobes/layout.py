"""Probe layouts: grids, explicit points, removals, merging, validation (DESIGN §2 "Grid layout")."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


class LayoutError(ValueError):
    """A layout field is invalid. `field` names it (e.g. ``"grid.resolution"``, ``"points[3]"``)."""

    def __init__(self, field: str, reason: str):
        super().__init__(f"{field}: {reason}")
        self.field = field
        self.reason = reason


@dataclass
class Layout:
    """Probe positions in layout order (grid probes first, x fastest, then explicit points).

    positions  : float64 (N, 3)
    grid_shape : (nx, ny, nz) cell counts when the layout is exactly one grid with nothing added or
                 removed (the mesh then splits cells explicitly instead of running Delaunay), else None
    grid_min, grid_max : float64 (3,) of that grid, else None
    warnings   : human-readable notes (merged duplicates, ...)
    """

    positions: np.ndarray
    grid_shape: tuple[int, int, int] | None = None
    grid_min: np.ndarray | None = None
    grid_max: np.ndarray | None = None
    warnings: list[str] = field(default_factory=list)

    @property
    def probe_count(self) -> int:
        return int(self.positions.shape[0])
