"""HTTP round-trip latency and throughput of ``vsplan serve`` on the shipped scenes.

    python bench/http_latency.py [--repeat 10] [--workers 2] [--clients 8] [--requests 25]

Starts ``vsplan serve --workers W`` on a free loopback port, then prints:
- per scene, the in-process planning time (p50 of ``plan()``) and the HTTP round-trip p50
  (sequential, one keep-alive client) of the JSON contract (nested lists, parsed with
  orjson) and of the SDK (``PlannerClient.plan_request``: MessagePack with raw float64
  arrays, decoded into a typed Plan);
- for each, the round-trip p50 / p90 / p99 over all scenes and runs, and the cost of the
  HTTP edge (validation, JSON both ways, the thread hop) two ways: the per-scene medians'
  difference, and each round trip minus the planning time the server measured for that
  very request (``diagnostics.planning_ms``) -- free of the run-to-run noise of comparing
  two separate planning runs;
- the floor under that edge: the round trip of ``GET /health`` on the same keep-alive
  client (HTTP, uvicorn and FastAPI with nothing to do), and, in-process, the SDK's
  encoding of the request and decoding of the plan, the server's validation and encoding
  (medians over the scenes);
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
from functools import partial
from pathlib import Path

import httpx
import msgpack
import numpy as np
import orjson

from vsplan.client import Plan, PlannerClient
from vsplan.client.request import encode_request
from vsplan.planner.pipeline import plan
from vsplan.server.app import _binary_arrays, _validated
from vsplan.server.cli import request_from_scene

SCENES = Path(__file__).resolve().parents[1] / "scenes"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(workers: int) -> tuple[subprocess.Popen, str]:
    port = _free_port()
    exe = Path(sys.executable).with_name("vsplan")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "vsplan.cli"]
    proc = subprocess.Popen(
        [*cmd, "serve", "--port", str(port), "--workers", str(workers)],
        env=os.environ | {"VSPLAN_LOG_LEVEL": "warning"},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    return proc, serving(proc, port)


def serving(proc: subprocess.Popen, port: int) -> str:
    """The URL of the server ``proc`` on 127.0.0.1:``port`` once ``GET /health`` answers
    200 (up to 300 tries, 0.1 s apart); otherwise ``proc`` is killed and the script exits."""
    url = f"http://127.0.0.1:{port}"
    for _ in range(300):
        try:
            if httpx.get(url + "/health", timeout=1).status_code == 200:
                return url
        except httpx.HTTPError:
            time.sleep(0.1)
    proc.kill()
    raise SystemExit("the server did not start")


def _encoded(result) -> bytes:
    """The server's MessagePack of a plan (``server.app._plan_document``'s encoding)."""
    return msgpack.packb(_binary_arrays(result.to_dict(arrays=True)))


def _decoded(payload: bytes) -> Plan:
    """The SDK's typed Plan of a MessagePack answer (``PlannerClient.plan_request``)."""
    return Plan.from_json(msgpack.unpackb(payload))


def _ms(work) -> float:
    t0 = time.perf_counter()
    work()
    return (time.perf_counter() - t0) * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=10)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--requests", type=int, default=25)
    args = ap.parse_args()
    print(
        f"machine: {platform.machine()} cores={os.cpu_count()} "
        f"python={platform.python_version()}; server workers={args.workers}"
    )
    reqs = {
        f.stem: request_from_scene(json.loads(f.read_text())) for f in sorted(SCENES.glob("*.json"))
    }
    proc, url = _start(args.workers)
    try:
        rows, rt_json, rt_sdk, edge_json, edge_sdk = [], [], [], [], []
        with httpx.Client(base_url=url, timeout=60) as c, PlannerClient(url) as sdk:
            for name, req in reqs.items():
                plan(req)
                c.post("/plan", json=req)  # warm up all three
                sdk.plan_request(req)
                inproc, rj, rs, es = [], [], [], []
                for _ in range(args.repeat):
                    t0 = time.perf_counter()
                    plan(req)
                    inproc.append((time.perf_counter() - t0) * 1e3)
                    # the JSON contract: nested lists, parsed as any client would
                    t0 = time.perf_counter()
                    r = c.post("/plan", json=req)
                    body = orjson.loads(r.content)
                    rj.append((time.perf_counter() - t0) * 1e3)
                    assert r.status_code == 200 and body["status"] == "ok", r.text[:200]
                    edge_json.append(rj[-1] - body["diagnostics"]["planning_ms"])
                    # the SDK: MessagePack, raw float64 arrays, a typed Plan with PPolys
                    t0 = time.perf_counter()
                    typed = sdk.plan_request(req)
                    rs.append((time.perf_counter() - t0) * 1e3)
                    es.append(rs[-1] - typed.diagnostics["planning_ms"])
                    samples = typed.features.shape[0]
                rt_json += rj
                rt_sdk += rs
                edge_sdk += es
                rows.append(
                    (name, np.median(inproc), np.median(rj), np.median(rs), np.median(es), samples)
                )
        print(
            f"{'scene':18s} {'plan ms':>8s} {'JSON ms':>8s} {'SDK ms':>8s} "
            f"{'SDK edge':>9s} {'samples':>8s}"
        )
        for name, a, b, d, e, n in rows:
            print(f"{name:18s} {a:8.2f} {b:8.2f} {d:8.2f} {e:9.2f} {n:8d}")
        inproc_all = [row[1] for row in rows]
        print(f"in-process plan(): median over scenes {np.median(inproc_all):.2f} ms")
        for label, rt, same, col in (
            ("JSON lists", rt_json, edge_json, 2),
            ("SDK msgpack", rt_sdk, edge_sdk, 3),
        ):
            edge = [row[col] - row[1] for row in rows]
            print(
                f"{label}: round trip p50 {np.percentile(rt, 50):.2f} ms, p90 "
                f"{np.percentile(rt, 90):.2f} ms, p99 {np.percentile(rt, 99):.2f} ms; "
                f"edge vs in-process, median over scenes {np.median(edge):.2f} ms; "
                f"same-request edge (round trip - server planning_ms) p50 "
                f"{np.percentile(same, 50):.2f} ms, p90 {np.percentile(same, 90):.2f} ms"
            )
        with httpx.Client(base_url=url, timeout=60) as c:
            health = [_ms(lambda: c.get("/health")) for _ in range(10 * args.repeat)]
        parts: dict[str, list[float]] = {"sdk_encode": [], "sdk_decode": [], "validate": []}
        parts["encode"] = []
        for req in reqs.values():
            body = encode_request(req)
            result = plan(req)
            payload = _encoded(result)
            for key, work in (
                ("sdk_encode", partial(encode_request, req)),
                ("validate", partial(_validated, body)),
                ("encode", partial(_encoded, result)),
                ("sdk_decode", partial(_decoded, payload)),
            ):
                parts[key].append(float(np.median([_ms(work) for _ in range(args.repeat)])))
        floor = {k: float(np.median(v)) for k, v in parts.items()}
        print(
            f"floor: GET /health round trip p50 {np.percentile(health, 50):.2f} ms; "
            f"in-process, medians over the scenes: SDK encoding {floor['sdk_encode']:.2f} ms, "
            f"server validation {floor['validate']:.2f} ms, server encoding "
            f"{floor['encode']:.2f} ms, SDK decoding {floor['sdk_decode']:.2f} ms; "
            f"sum {np.percentile(health, 50) + sum(floor.values()):.2f} ms"
        )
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
        print(
            f"throughput: {done} plans in {dt:.2f} s = {done / dt:.1f} plans/s "
            f"({args.clients} clients, {args.workers} workers)"
        )
    finally:
        proc.terminate()
        proc.wait(timeout=10)


if __name__ == "__main__":
    main()
