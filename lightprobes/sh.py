"""Real L2 spherical harmonics in meep's order with Condon–Shortley signs (DESIGN §2).

Coefficient arrays are ``(..., 9)`` per channel or ``(..., 9, 3)`` for RGB, index ``i`` as in the table
of DESIGN §2. Directions are unit vectors ``(..., 3)`` in a right-handed, +Y-up frame.
"""

from __future__ import annotations

import numpy as np

_SQRT_PI = np.sqrt(np.pi)
Y00 = 1.0 / (2.0 * _SQRT_PI)  # 0.282095
Y1 = np.sqrt(3.0) / (2.0 * _SQRT_PI)  # 0.488603
Y2_ABS = np.sqrt(15.0) / (2.0 * _SQRT_PI)  # 1.092548
Y20 = np.sqrt(5.0) / (4.0 * _SQRT_PI)  # 0.315392
Y22 = np.sqrt(15.0) / (4.0 * _SQRT_PI)  # 0.546274

#: Band of each coefficient index.
BAND = np.array([0, 1, 1, 1, 2, 2, 2, 2, 2])
#: Clamped-cosine convolution constants Â_l (Ramamoorthi & Hanrahan 2001), per band.
A_HAT_BAND = np.array([np.pi, 2.0 * np.pi / 3.0, np.pi / 4.0])
#: Â per coefficient index, so irradiance is ``sum_i A_HAT[i] * c_i * Y_i(n)``.
A_HAT = A_HAT_BAND[BAND]


def sh_basis(directions: np.ndarray) -> np.ndarray:
    """Evaluate the 9 basis functions.

    directions : float array, shape (..., 3), unit length (not renormalised here).
    Returns float64, shape (..., 9).
    """
    d = np.asarray(directions, dtype=np.float64)
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    out = np.empty(d.shape[:-1] + (9,), dtype=np.float64)
    out[..., 0] = Y00
    out[..., 1] = -Y1 * y
    out[..., 2] = Y1 * z
    out[..., 3] = -Y1 * x
    out[..., 4] = Y2_ABS * x * y
    out[..., 5] = -Y2_ABS * y * z
    out[..., 6] = Y20 * (3.0 * z * z - 1.0)
    out[..., 7] = -Y2_ABS * x * z
    out[..., 8] = Y22 * (x * x - y * y)
    return out
