"""Volume file and texture packing speed, against plain safetensors.numpy save/load as the baseline.

Run: .venv/bin/python bench/volume_io.py
For N probes (about 6 tets each, R = 12) prints MB, write/read/texture milliseconds and the ratio of the
validating writer and reader to the library's unchecked save/load of the same tensors.
"""

import sys
import time
from pathlib import Path

import safetensors.numpy

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from lpv_factory import random_volume  # noqa: E402

from lightprobes.textures import volume_textures  # noqa: E402
from lightprobes.volume import read_volume  # noqa: E402


def best_of(fn, repeats: int = 3) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    print(f"{'probes':>8} {'MB':>7} {'write ms':>9} {'(lib)':>7} {'read ms':>8} {'(lib)':>7} {'textures ms':>11}")
    for n in (1_000, 10_000, 100_000):
        v = random_volume(n_probes=n, n_tets=6 * n, depth_resolution=12, lookup_shape=(32, 32, 32), seed=0)
        data = v.to_bytes()
        tensors = v.tensors()
        t_write = best_of(v.to_bytes)
        meta = v.metadata
        t_lib_write = best_of(lambda t=tensors, m=meta: safetensors.numpy.save(t, metadata=m))
        t_read = best_of(lambda data=data: read_volume(data))
        t_lib_read = best_of(lambda data=data: safetensors.numpy.load(data))
        t_tex = best_of(lambda v=v: volume_textures(v), repeats=1)
        ms = [1e3 * t for t in (t_write, t_lib_write, t_read, t_lib_read, t_tex)]
        print(f"{n:>8} {len(data) / 1e6:>7.1f} {ms[0]:>9.1f} {ms[1]:>7.1f} {ms[2]:>8.1f} {ms[3]:>7.1f} "
              f"{ms[4]:>11.1f}   write x{t_write / t_lib_write:.1f}, read x{t_read / t_lib_read:.1f}")


if __name__ == "__main__":
    main()
