"""Cost of the exact minimum irradiance and of deringing, against dense sampling of normals.

Run: .venv/bin/python bench/sh_dering.py
Prints per-probe times and how far a 4096-normal sampled minimum sits above the exact one.
"""

import time

import numpy as np

from lightprobes import sh


def ringing_probes(n: int, seed: int = 0) -> np.ndarray:
    c = np.random.default_rng(seed).normal(size=(n, 9, 3))
    c[:, 0] = np.abs(c[:, 0]) + 2.0
    return c


def timed(fn, *args, **kwargs):
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t0


def main() -> None:
    normals = sh.fibonacci_sphere(4096)
    for n in (1_000, 10_000):
        c = ringing_probes(n)
        exact, t_exact = timed(sh.min_irradiance, c)
        sampled, t_sampled = timed(lambda c=c: sh.irradiance(c, normals).min(axis=1))
        sigma, t_dering = timed(sh.dering_strength, c)
        gap = sampled - exact
        print(f"{n:>6} probes: exact min {t_exact / n * 1e6:6.1f} us/probe, "
              f"4096-normal sampling {t_sampled / n * 1e6:6.1f} us/probe "
              f"(ratio {t_sampled / t_exact:.1f}x), sampled-minus-exact max {gap.max():.2e} "
              f"(mean |c0| {np.abs(c[:, 0]).mean():.2f})")
        print(f"{'':>6}         dering_strength {t_dering / n * 1e6:6.1f} us/probe, "
              f"{(sigma > 0).mean():.0%} needed a window, median sigma {np.median(sigma[sigma > 0]):.3f}")


if __name__ == "__main__":
    main()
