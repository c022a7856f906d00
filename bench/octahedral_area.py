"""Texel solid angles of the octahedral map (y-up-v1): max/min ratio per tile resolution, and a plot.

Run: .venv/bin/python bench/octahedral_area.py
"""

from pathlib import Path

import numpy as np

from lightprobes.octahedral import texel_solid_angles

OUT = Path(__file__).parent / "out"


def main() -> None:
    print(f"{'R':>4} {'max/min':>8} {'max/mean':>9} {'min/mean':>9} {'sum/4pi - 1':>12}")
    for r in (4, 8, 12, 16, 24, 32, 64, 128):
        a = texel_solid_angles(r, subsamples=64 if r <= 32 else 16)
        mean = 4 * np.pi / r**2
        print(f"{r:>4} {a.max() / a.min():>8.3f} {a.max() / mean:>9.3f} {a.min() / mean:>9.3f} "
              f"{a.sum() / (4 * np.pi) - 1:>12.1e}")
    print(f"limit R -> inf: 3*sqrt(3) = {3 * np.sqrt(3):.3f} (face centre vs octahedron vertex)")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    OUT.mkdir(exist_ok=True)
    a = texel_solid_angles(12, subsamples=64)
    fig, ax = plt.subplots(figsize=(5, 4))
    im = ax.imshow(a / (4 * np.pi / 144), origin="lower", cmap="viridis")
    ax.set_xlabel("u (along x)")
    ax.set_ylabel("v (along z)")
    ax.set_title("texel solid angle / mean, R = 12")
    fig.colorbar(im)
    fig.savefig(OUT / "octahedral_area.png", dpi=120, bbox_inches="tight")
    print(f"plot: {OUT / 'octahedral_area.png'}")


if __name__ == "__main__":
    main()
