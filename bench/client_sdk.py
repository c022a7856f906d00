"""What the SDK costs on top of the wire: SSE parsing rate, and downloads against plain httpx.

    .venv/bin/python bench/client_sdk.py [--events 200000] [--probes-per-axis 16]

Prints
- the SSE parser's rate (events/s) on a stream of real-shaped bake events, fed in 64 KiB chunks and
  in 7-byte chunks (the worst split), against a baseline that splits on blank lines and does nothing
  else (the floor any parser pays), with the ratio;
- for a volume baked by an in-process service: `Bake.download_volume` (resumable, sha256-verified)
  against one `httpx.get` of the same URL, best of 5 each, and the ratio; then the time to finish a
  download from a half-written `.part` (a Range request for the second half).
Writes bench/out/client_sdk.png.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import httpx

from client import Client
from client._sse import SSEParser

OUT = Path(__file__).resolve().parent / "out"


def event_stream(count: int) -> bytes:
    parts = []
    for seq in range(1, count + 1):
        data = {"bake_id": "bk_0123456789abcdef", "seq": seq, "stage": "irradiance", "done": seq,
                "total": count, "time": 1797274659.71 + seq}
        parts.append(f"id: {seq}\nevent: progress\ndata: {json.dumps(data)}\n\n")
        if seq % 50 == 0:
            parts.append(": ping\n\n")
    return "".join(parts).encode()


def parse_rate(stream: bytes, chunk: int) -> float:
    parser = SSEParser()
    start = time.perf_counter()
    n = 0
    for i in range(0, len(stream), chunk):
        for _ in parser.feed(stream[i:i + chunk]):
            n += 1
    return n / (time.perf_counter() - start)


def baseline_rate(stream: bytes) -> float:
    start = time.perf_counter()
    n = sum(1 for block in stream.split(b"\n\n") if block and not block.startswith(b":"))
    return n / (time.perf_counter() - start)


def best_of(runs: int, fn) -> float:
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def download_figures(probes_per_axis: int) -> dict[str, float]:
    from service.main import InProcessServer

    with tempfile.TemporaryDirectory() as tmp, InProcessServer(data_dir=Path(tmp) / "data") as url, \
            Client(url) as pb:
        tmp = Path(tmp)
        scene_path = Path(__file__).resolve().parents[1] / "examples" / "cornell-box" / "CornellBox-Original.obj"
        scene = pb.upload_scene(scene_path)
        n = probes_per_axis - 1
        bake = pb.bake(scene, {"grid": {"min": [-0.9, 0.1, -0.9], "max": [0.9, 1.9, 0.9], "resolution": [n, n, n]}},
                       {"preset": "preview", "rays_per_probe": 16, "depth_resolution": 16})
        bake.wait(progress=False)
        volume_url = f"{url}/v1/bakes/{bake.id}/volume"
        size = len(httpx.get(volume_url).content)

        def sdk():
            target = tmp / "sdk.lpv"
            target.unlink(missing_ok=True)
            bake.download_volume(target)

        def plain():
            (tmp / "plain.lpv").write_bytes(httpx.get(volume_url).content)

        sdk_s, plain_s = best_of(5, sdk), best_of(5, plain)
        whole = (tmp / "sdk.lpv").read_bytes()

        def resume():
            target = tmp / "resumed.lpv"
            target.unlink(missing_ok=True)
            target.with_name(target.name + ".part").write_bytes(whole[: len(whole) // 2])
            bake.download_volume(target)

        resume_s = best_of(5, resume)
        return {"bytes": size, "sdk_s": sdk_s, "plain_s": plain_s, "resume_s": resume_s}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--events", type=int, default=200_000)
    parser.add_argument("--probes-per-axis", type=int, default=16)
    args = parser.parse_args()

    stream = event_stream(args.events)
    big, small, floor = parse_rate(stream, 65536), parse_rate(stream, 7), baseline_rate(stream)
    print(f"SSE: {args.events} events, {len(stream) / 1e6:.1f} MB")
    print(f"  parser, 64 KiB chunks : {big:12,.0f} events/s")
    print(f"  parser, 7-byte chunks : {small:12,.0f} events/s")
    print(f"  split on blank lines  : {floor:12,.0f} events/s  (parser / split = {big / floor:.3f})")

    figures = download_figures(args.probes_per_axis)
    mb = figures["bytes"] / 1e6
    print(f"download of a {args.probes_per_axis}^3-probe volume, {mb:.2f} MB, best of 5:")
    print(f"  Bake.download_volume  : {figures['sdk_s'] * 1e3:8.1f} ms  ({mb / figures['sdk_s']:.0f} MB/s)")
    print(f"  httpx.get             : {figures['plain_s'] * 1e3:8.1f} ms  ({mb / figures['plain_s']:.0f} MB/s)"
          f"  (sdk / plain = {figures['sdk_s'] / figures['plain_s']:.2f})")
    print(f"  resume from half      : {figures['resume_s'] * 1e3:8.1f} ms")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    OUT.mkdir(exist_ok=True)
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    left.bar(["parser 64 KiB", "parser 7 B", "split only"], [big, small, floor])
    left.set_ylabel("events / s")
    left.set_title("SSE parsing")
    right.bar(["download_volume", "httpx.get", "resume half"],
              [figures["sdk_s"] * 1e3, figures["plain_s"] * 1e3, figures["resume_s"] * 1e3])
    right.set_ylabel("ms")
    right.set_title(f"volume download ({mb:.2f} MB)")
    fig.savefig(OUT / "client_sdk.png", dpi=100)
    print(f"wrote {OUT / 'client_sdk.png'}")


if __name__ == "__main__":
    main()
