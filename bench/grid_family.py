"""Is a denser grid never worse? The Cornell box's grids at every count per axis from --from to --to,
read at the receivers (bench/receivers.py) with `/sample`'s default, each against the 10³ grid (the
issue's target grid) on the same receivers: the paired difference and its bootstrap standard error
(docs/interpolation.md §7, round 8). Two families: the receiver bench's, over the inner 90% of the
room (its walls 5% of the room beyond the outer layers, half a spacing at 10³ only), and the
cell-centre grids `auto` places (the walls half a spacing beyond, at every count; the same grid at 10³).

    .venv/bin/python bench/grid_family.py [--from 10] [--to 17]

Bakes at production are cached in bench/out/ (the receiver bench's own for 10, 14 and 17). Writes
bench/results/grid_family_cornell.json and .png.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from receivers import RESULTS, admissible, baked, bootstrap_draws, load_scene, resampled_nrms, truth  # noqa: E402

from lightprobes.layout import grid  # noqa: E402
from lightprobes.sampler import sample  # noqa: E402
from worker.lighting import LUMINANCE  # noqa: E402
from worker.quality import PRESETS  # noqa: E402

BASE = 10


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--from", dest="first", type=int, default=BASE)
    parser.add_argument("--to", dest="last", type=int, default=17)
    args = parser.parse_args()
    scene, _ = load_scene("cornell")
    data = truth("cornell", scene, 2048)
    keep = admissible(scene, data["points"], data["normals"])
    data = {k: v[keep] for k, v in data.items()}
    t = data["irradiance"] @ LUMINANCE
    draws = bootstrap_draws(len(t))
    lo, hi = scene.bounds
    margin = 0.05 * (hi - lo)  # the inner 90% of the room, as bench/receivers.py lays it

    def nrms(e, rows):
        return resampled_nrms(e, t, rows)

    every = np.arange(len(t))
    counts = sorted({BASE, *range(args.first, args.last + 1)})
    families = {}
    for family in ("inner 90%", "cell centres"):
        estimates = {}
        for n in counts:
            if family == "inner 90%":
                first, last, tag = lo + margin, hi - margin, f"g{n}_i0.9"
            else:  # 10 cell centres are the inner-90% grid's 10 probes: one bake
                step = (hi - lo) / n
                first, last, tag = lo + step / 2, hi - step / 2, f"g{n}_i0.9" if n == BASE else f"g{n}_centres"
            layout = grid(first, last, resolution=[n - 1] * 3)
            spec = {"min": first.tolist(), "max": last.tolist(), "resolution": list(layout.grid_shape)}
            volume = baked("cornell", scene, layout, tag, PRESETS["production"], spec)
            estimates[n] = (sample(volume, data["points"], data["normals"]).irradiance @ LUMINANCE,
                            float(np.max((last - first) / (n - 1))))
        rows = families[family] = []
        base = estimates[BASE][0]
        for n, (e, spacing) in estimates.items():
            diff = nrms(e, draws) - nrms(base, draws)
            rows.append({"per_axis": n, "probes": n**3, "spacing": round(spacing, 4), "nrms": round(float(nrms(e, every)), 4),
                         "nrms_se": round(float(nrms(e, draws).std()), 4),
                         "minus_base": round(float(nrms(e, every) - nrms(base, every)), 4),
                         "minus_base_se": round(float(diff.std()), 4)})
            r = rows[-1]
            print(f"{family:>12s} {n:3d}^3 ({r['probes']:5d} probes, spacing {r['spacing']:.3f}): nrms {r['nrms']:.4f}  "
                  f"minus {BASE}^3 {r['minus_base']:+.4f} ± {r['minus_base_se']:.4f}", flush=True)
    RESULTS.mkdir(parents=True, exist_ok=True)
    out = RESULTS / "grid_family_cornell.json"
    out.write_text(json.dumps({"scene": "cornell", "receivers": len(t), "base": BASE, "families": families}, indent=1)
                   + "\n")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), constrained_layout=True)
    for family, rows in families.items():
        ax.errorbar([r["per_axis"] for r in rows], [r["nrms"] for r in rows], yerr=[r["minus_base_se"] for r in rows],
                    fmt="o-", capsize=3, label=family)
    ax.legend()
    ax.set_xlabel("probes per axis")
    ax.set_ylabel("receiver nrms (bars: s.e. paired with 10³)")
    ax.set_title("Cornell box: denser grids")
    fig.savefig(out.with_suffix(".png"), dpi=120)


if __name__ == "__main__":
    main()
