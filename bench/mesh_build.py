"""Mesh + lookup build time and point location time for 1k, 10k and 100k probes, grid and random.

    .venv/bin/python bench/mesh_build.py [--queries 100000] [--sizes 1000 10000 100000]

Prints one row per layout: probes, tets, lookup cells, build seconds (mesh, lookup), locate and walk
seconds for the queries (uniform in the probe bounds, so a few lie outside a random layout's hull),
and queries per second; the ratio column compares locate against the walk seeded by the lookup grid
(the shader's algorithm). Writes bench/out/mesh_build.png.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from lightprobes import layout
from lightprobes.lookup import build_lookup, walk
from lightprobes.tetmesh import build_mesh, locate

OUT = Path(__file__).parent / "out"


def grid_layout(n: int) -> layout.Layout:
    cells = max(1, round(n ** (1 / 3)) - 1)
    return layout.grid([0, 0, 0], [1, 1, 1], resolution=cells)


def random_layout(n: int, seed: int = 0) -> layout.Layout:
    return layout.points(np.random.default_rng(seed).uniform(0, 1, (n, 3)))


def measure(lay: layout.Layout, queries: np.ndarray) -> dict:
    t0 = time.perf_counter()
    mesh = build_mesh(lay)
    t1 = time.perf_counter()
    lookup, lmin, lmax = build_lookup(mesh)
    t2 = time.perf_counter()
    locate(mesh, queries)
    t3 = time.perf_counter()
    walk(mesh, lookup, lmin, lmax, queries)
    t4 = time.perf_counter()
    return {"probes": lay.probe_count, "tets": mesh.tet_count, "cells": lookup.size,
            "mesh_s": t1 - t0, "lookup_s": t2 - t1, "locate_s": t3 - t2, "walk_s": t4 - t3}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--queries", type=int, default=100_000)
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 10_000, 100_000])
    args = parser.parse_args()
    queries = np.random.default_rng(1).uniform(0, 1, (args.queries, 3))
    rows = []
    print(f"{'layout':>7} {'probes':>7} {'tets':>8} {'cells':>7} {'mesh s':>7} {'lookup s':>8} "
          f"{'build s':>7} {'locate s':>8} {'walk s':>7} {'Mq/s loc':>8} {'loc/walk':>8}")
    for kind, make in (("grid", grid_layout), ("random", random_layout)):
        for n in args.sizes:
            r = measure(make(n), queries)
            r["kind"] = kind
            rows.append(r)
            build = r["mesh_s"] + r["lookup_s"]
            print(f"{kind:>7} {r['probes']:>7} {r['tets']:>8} {r['cells']:>7} {r['mesh_s']:>7.2f} "
                  f"{r['lookup_s']:>8.2f} {build:>7.2f} {r['locate_s']:>8.2f} {r['walk_s']:>7.2f} "
                  f"{args.queries / r['locate_s'] / 1e6:>8.2f} {r['locate_s'] / r['walk_s']:>8.2f}")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed: no plot")
        return
    OUT.mkdir(exist_ok=True)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for kind, marker in (("grid", "o"), ("random", "s")):
        sel = [r for r in rows if r["kind"] == kind]
        n = [r["probes"] for r in sel]
        axes[0].loglog(n, [r["mesh_s"] + r["lookup_s"] for r in sel], marker=marker, label=f"{kind}: mesh + lookup")
        axes[1].loglog(n, [r["locate_s"] for r in sel], marker=marker, label=f"{kind}: locate")
        axes[1].loglog(n, [r["walk_s"] for r in sel], marker=marker, linestyle="--", label=f"{kind}: walk")
    axes[0].set(xlabel="probes", ylabel="seconds", title="build")
    axes[1].set(xlabel="probes", ylabel="seconds", title=f"{args.queries} queries")
    for ax in axes:
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.savefig(OUT / "mesh_build.png", dpi=120, bbox_inches="tight")
    print(f"plot: {OUT / 'mesh_build.png'}")


if __name__ == "__main__":
    main()
