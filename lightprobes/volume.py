"""The light probe volume and its `.lpv` file (safetensors; DESIGN §3).

Owner of the file format. `Volume` holds exactly the tensors of DESIGN §3 plus the string metadata.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

FORMAT = "probebake.lpv"
FORMAT_VERSION = 1
NO_NEIGHBOUR = 0xFFFFFFFF

FLAG_VALID = 1
FLAG_INSIDE = 2
FLAG_RELOCATED = 4


@dataclass
class Volume:
    """A baked volume. Arrays have the dtypes and shapes of DESIGN §3 (N probes, T tets, R depth res).

    probe_positions : float32 (N, 3)
    probe_sh        : float32 (N, 9, 3)   radiance SH, meep order, [probe][i][rgb]
    probe_depth     : float32 (N, R, R, 2) octahedral mean and mean² distance
    probe_flags     : uint8   (N,)        FLAG_VALID | FLAG_INSIDE | FLAG_RELOCATED
    probe_error     : float32 (N,)        relative standard error of irradiance
    tet_vertices    : uint32  (T, 4)      positively oriented
    tet_neighbours  : uint32  (T, 4)      NO_NEIGHBOUR on the hull
    lookup          : uint32  (Dz, Dy, Dx)
    lookup_min, lookup_max : float64 (3,) bounds of the lookup grid
    metadata        : str -> str (format, format_version, sh_basis, octahedral, ... as DESIGN §3)
    """

    probe_positions: np.ndarray
    probe_sh: np.ndarray
    probe_depth: np.ndarray
    probe_flags: np.ndarray
    probe_error: np.ndarray
    tet_vertices: np.ndarray
    tet_neighbours: np.ndarray
    lookup: np.ndarray
    lookup_min: np.ndarray
    lookup_max: np.ndarray
    metadata: dict[str, str] = field(default_factory=dict)

    @property
    def probe_count(self) -> int:
        return int(self.probe_positions.shape[0])
