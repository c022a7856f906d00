"""Load on one service: 20 concurrent bakes of small scenes watched by 100 SSE subscribers.

Prints events delivered per second, the delay from a batch being stored (the event's `time`) to its
event reaching a subscriber (p50/p99), the same delay for one bake and one subscriber on the same
service as a baseline, and whether any subscriber lost or got a duplicate event. Writes a histogram to
bench/out/load_latency.png.

    .venv/bin/python bench/load.py [--bakes 20] [--subscribers 100] [--workers 2]

80 % of the subscribers watch the multiplexed `/v1/events`, the rest one bake's stream each (round robin).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "bench" / "out"

FLOOR_OBJ = b"o floor\nv -1 0 -1\nv 1 0 -1\nv 1 0 1\nv -1 0 1\nf 1 3 2\nf 1 4 3\n"
LAYOUT = {"grid": {"min": [-0.5, 0.1, -0.5], "max": [0.5, 0.6, 0.5], "resolution": [2, 2, 2]}}
QUALITY = {"preset": "preview", "rays_per_probe": 512, "depth_resolution": 4}


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def start_service(data_dir: Path, workers: int, bakes: int) -> tuple[subprocess.Popen, str]:
    port = free_port()
    env = {**os.environ, "PROBEBAKE_DATA_DIR": str(data_dir), "PROBEBAKE_WORKERS": str(workers),
           "PROBEBAKE_BAKE_THREADS": str(bakes), "PROBEBAKE_MAX_CONCURRENT_BAKES": str(bakes + 1),
           "PROBEBAKE_TOKENS": ""}
    process = subprocess.Popen([sys.executable, "-m", "uvicorn", "service.app:create_app", "--factory",
                                "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning"],
                               cwd=ROOT, env=env)
    url = f"http://127.0.0.1:{port}"
    for _ in range(600):
        try:
            if httpx.get(url + "/healthz", timeout=1).status_code == 200:
                return process, url
        except httpx.TransportError:
            time.sleep(0.1)
    raise RuntimeError("the service did not start")


def cpu_seconds(pid: int) -> float:
    """User + system CPU of one process (not its children: the bake workers are apart)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def parse_sse(buffer: str) -> tuple[list[dict], str]:
    events = []
    while "\n\n" in buffer:
        block, buffer = buffer.split("\n\n", 1)
        event: dict = {}
        for line in block.split("\n"):
            name, _, value = line.partition(":")
            if name in ("event", "id", "data"):
                event[name] = value.removeprefix(" ")
        if "id" in event:
            events.append(event)
    return events, buffer


class Subscriber:
    """One SSE connection; `received` holds (arrival time, parsed data) per event."""

    def __init__(self, client: httpx.AsyncClient, path: str, expect_done: int):
        self.client, self.path, self.expect_done = client, path, expect_done
        self.received: list[tuple[float, dict]] = []
        self.connected = asyncio.Event()

    async def run(self) -> None:
        done = 0
        async with self.client.stream("GET", self.path) as response:
            self.connected.set()
            buffer = ""
            async for text in response.aiter_text():
                now = time.time()
                events, buffer = parse_sse(buffer + text)
                for event in events:
                    data = json.loads(event["data"])
                    self.received.append((now, data))
                    done += event["event"] == "done"
                if done >= self.expect_done:
                    return


async def upload(client: httpx.AsyncClient, radiance: float) -> str:
    settings = json.dumps({"sky": {"type": "uniform", "radiance": [radiance] * 3}})
    response = await client.post("/v1/scenes", files={"file": ("floor.obj", FLOOR_OBJ)}, data={"settings": settings})
    response.raise_for_status()
    return response.json()["id"]


async def full_log(client: httpx.AsyncClient, bake: str) -> list[dict]:
    sub = Subscriber(client, f"/v1/bakes/{bake}/events", 1)
    await sub.run()
    return [d for _, d in sub.received]


def delays_of(received: list[tuple[float, dict]], bakes: set[str]) -> list[float]:
    """Seconds from a stored batch (a progress event with probes done) to its arrival."""
    return [t - d["time"] for t, d in received
            if d["bake_id"] in bakes and d.get("stage") in ("irradiance", "depth") and d.get("done", 0) > 0]


async def phase(client: httpx.AsyncClient, scenes: list[str], subscribers: int, seed: int, pid: int) -> dict:
    multiplexed = [Subscriber(client, "/v1/events", len(scenes)) for _ in range(max(1, subscribers * 4 // 5))]
    tasks = [asyncio.create_task(s.run()) for s in multiplexed]
    await asyncio.gather(*(s.connected.wait() for s in multiplexed))
    await asyncio.sleep(0.3)
    started = time.time()
    cpu_before = cpu_seconds(pid)
    client_before = time.process_time()
    bakes = []
    for i, scene in enumerate(scenes):
        body = {"scene": scene, "layout": LAYOUT, "quality": {**QUALITY, "seed": seed + i}}
        response = await client.post("/v1/bakes", json=body)
        response.raise_for_status()
        bakes.append(response.json()["id"])
    per_bake = [Subscriber(client, f"/v1/bakes/{bakes[i % len(bakes)]}/events", 1)
                for i in range(subscribers - len(multiplexed))]
    tasks += [asyncio.create_task(s.run()) for s in per_bake]
    await asyncio.wait_for(asyncio.gather(*tasks), timeout=900)
    finished = time.time()
    service_cpu = cpu_seconds(pid) - cpu_before
    client_cpu = time.process_time() - client_before
    logs = {bake: await full_log(client, bake) for bake in bakes}
    lost = duplicated = 0
    for sub in multiplexed + per_bake:
        mine = [b for b in bakes if sub in multiplexed or sub.path.endswith(f"/{b}/events")]
        for bake in mine:
            seqs = [d["seq"] for _, d in sub.received if d["bake_id"] == bake]
            expected = [d["seq"] for d in logs[bake]]
            # multiplexed subscribers joined before the bake existed, per-bake ones replay from seq 1:
            # both must see every event of the log
            lost += len(set(expected) - set(seqs))
            duplicated += len(seqs) - len(set(seqs))
    statuses = [log[-1]["status"] for log in logs.values()]
    deliveries = sum(len(s.received) for s in multiplexed + per_bake)
    delays = [d for s in multiplexed + per_bake for d in delays_of(s.received, set(bakes))]
    return {"bakes": len(bakes), "subscribers": subscribers, "seconds": finished - started,
            "deliveries": deliveries, "events": sum(len(log) for log in logs.values()),
            "delays": np.asarray(delays), "lost": lost, "duplicated": duplicated,
            "succeeded": statuses.count("succeeded"), "service_cpu": service_cpu,
            "client_cpu": client_cpu}


def report(name: str, r: dict) -> None:
    p50, p99 = (np.percentile(r["delays"], [50, 99]) * 1e3) if len(r["delays"]) else (float("nan"),) * 2
    print(f"{name}: {r['bakes']} bakes ({r['succeeded']} succeeded), {r['subscribers']} subscribers, "
          f"{r['events']} events stored, {r['deliveries']} delivered in {r['seconds']:.1f} s "
          f"= {r['deliveries'] / r['seconds']:.0f} events/s; batch-to-subscriber delay p50 {p50:.1f} ms, "
          f"p99 {p99:.1f} ms over {len(r['delays'])} deliveries; lost {r['lost']}, duplicated {r['duplicated']}; "
          f"service process CPU {r['service_cpu']:.1f} s = {r['service_cpu'] / r['deliveries'] * 1e6:.0f} µs "
          f"per delivery (bake workers excluded); subscribers' process CPU {r['client_cpu']:.1f} s; "
          f"machine load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")


async def main_async(args: argparse.Namespace, url: str, pid: int) -> None:
    limits = httpx.Limits(max_connections=args.subscribers + 50, max_keepalive_connections=args.subscribers + 50)
    async with httpx.AsyncClient(base_url=url, timeout=httpx.Timeout(60, read=300), limits=limits) as client:
        scenes = [await upload(client, 1.0 + 0.05 * i) for i in range(args.bakes)]
        # warm the pool's workers so the baseline does not time process start-up
        await phase(client, scenes[:1], 1, seed=10_000, pid=pid)
        baseline = await phase(client, scenes[:1], 1, seed=20_000, pid=pid)
        loaded = await phase(client, scenes, args.subscribers, seed=0, pid=pid)
    report("baseline", baseline)
    report("load", loaded)
    if len(baseline["delays"]) and len(loaded["delays"]):
        ratio = np.percentile(loaded["delays"], 50) / np.percentile(baseline["delays"], 50)
        print(f"load p50 delay / baseline p50 delay = {ratio:.2f}")
    ok = loaded["lost"] == 0 and loaded["duplicated"] == 0 and baseline["lost"] == baseline["duplicated"] == 0
    print("no event lost or duplicated" if ok else "EVENTS LOST OR DUPLICATED")
    plot(baseline, loaded)


def plot(baseline: dict, loaded: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    OUT.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(7, 4))
    top = max(float(np.percentile(loaded["delays"], 99.5)) * 1e3, 1.0) if len(loaded["delays"]) else 1.0
    bins = np.linspace(0, top, 60)
    for name, r in (("baseline: 1 bake, 1 subscriber", baseline),
                    (f"load: {loaded['bakes']} bakes, {loaded['subscribers']} subscribers", loaded)):
        ax.hist(np.clip(r["delays"] * 1e3, 0, top), bins=bins, density=True, alpha=0.6, label=name)
    ax.set_xlabel("delay from batch stored to event received (ms)")
    ax.set_ylabel("density")
    ax.legend()
    fig.tight_layout()
    fig.savefig(OUT / "load_latency.png", dpi=120)
    print(f"wrote {OUT / 'load_latency.png'}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bakes", type=int, default=20)
    parser.add_argument("--subscribers", type=int, default=100)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="probebake-load-") as tmp:
        process, url = start_service(Path(tmp) / "data", args.workers, args.bakes)
        try:
            asyncio.run(main_async(args, url, process.pid))
        finally:
            process.terminate()
            process.wait(30)


if __name__ == "__main__":
    main()
