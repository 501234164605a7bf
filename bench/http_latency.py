"""HTTP round-trip latency and throughput of ``vsplan serve`` on the shipped scenes.

    python bench/http_latency.py [--repeat 10] [--workers 2] [--clients 8] [--requests 25]

Starts ``vsplan serve --workers W`` on a free loopback port, then prints:
- per scene, the in-process planning time (p50 of ``plan()``), the HTTP round-trip p50
  (sequential, one keep-alive client) and their difference (the cost of the HTTP edge:
  validation, JSON both ways, the thread hop);
- the round-trip p50 / p90 / p99 over all scenes and runs;
- the throughput (plans/s) with C concurrent clients x R requests each, cycling the scenes.
The machine is shared and noisy: quote medians.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
import orjson

from vsplan.planner.pipeline import plan
from vsplan.server.cli import request_from_scene

SCENES = Path(__file__).resolve().parents[1] / "scenes"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(workers: int) -> tuple[subprocess.Popen, str]:
    port = _free_port()
    exe = Path(sys.executable).with_name("vsplan")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "vsplan.server.cli"]
    proc = subprocess.Popen([*cmd, "serve", "--port", str(port), "--workers", str(workers)],
                            env=os.environ | {"VSPLAN_LOG_LEVEL": "warning"},
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    for _ in range(300):
        try:
            if httpx.get(url + "/health", timeout=1).status_code == 200:
                return proc, url
        except httpx.HTTPError:
            time.sleep(0.1)
    proc.kill()
    raise SystemExit("the server did not start")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=10)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--requests", type=int, default=25)
    args = ap.parse_args()
    print(f"machine: {platform.machine()} cores={os.cpu_count()} "
          f"python={platform.python_version()}; server workers={args.workers}")
    reqs = {f.stem: request_from_scene(json.loads(f.read_text()))
            for f in sorted(SCENES.glob("*.json"))}
    proc, url = _start(args.workers)
    try:
        rows, all_rt = [], []
        with httpx.Client(base_url=url, timeout=60) as c:
            for name, req in reqs.items():
                plan(req)
                c.post("/plan", json=req)  # warm up both
                inproc, rt = [], []
                for _ in range(args.repeat):
                    t0 = time.perf_counter()
                    plan(req)
                    inproc.append((time.perf_counter() - t0) * 1e3)
                    t0 = time.perf_counter()
                    r = c.post("/plan", json=req)
                    body = orjson.loads(r.content)  # what the SDK does with the answer
                    rt.append((time.perf_counter() - t0) * 1e3)
                    assert r.status_code == 200 and body["status"] == "ok", r.text[:200]
                all_rt += rt
                rows.append((name, np.median(inproc), np.median(rt)))
        print(f"{'scene':18s} {'plan ms':>8s} {'HTTP ms':>8s} {'edge ms':>8s}")
        for name, a, b in rows:
            print(f"{name:18s} {a:8.2f} {b:8.2f} {b - a:8.2f}")
        edge = [b - a for _, a, b in rows]
        print(f"round trip p50 {np.percentile(all_rt, 50):.2f} ms, p90 "
              f"{np.percentile(all_rt, 90):.2f} ms, p99 {np.percentile(all_rt, 99):.2f} ms; "
              f"HTTP edge (round trip - in-process), median over scenes {np.median(edge):.2f} ms")
        names = list(reqs)

        def client(k: int) -> int:
            with httpx.Client(base_url=url, timeout=120) as c:
                for i in range(args.requests):
                    r = c.post("/plan", json=reqs[names[(k + i) % len(names)]])
                    assert r.status_code == 200
            return args.requests

        t0 = time.perf_counter()
        with ThreadPoolExecutor(args.clients) as pool:
            done = sum(pool.map(client, range(args.clients)))
        dt = time.perf_counter() - t0
        print(f"throughput: {done} plans in {dt:.2f} s = {done / dt:.1f} plans/s "
              f"({args.clients} clients, {args.workers} workers)")
    finally:
        proc.terminate()
        proc.wait(timeout=10)


if __name__ == "__main__":
    main()
