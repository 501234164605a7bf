"""The floor of the HTTP edge: the service's round trip with the planning taken out.

    python bench/http_floor.py [--scene mixed-1-007] [--requests 300]

Starts the service's own application (``vsplan.server.app.create_app``, uvicorn with the
protocol ``vsplan serve`` uses, one worker) in a subprocess whose planner is replaced by a
stub that returns the plan it computed for the same request before: every round trip is
then edge only (validation, the planning slot and thread, encoding, HTTP, the client's
work).  Prints, median over ``--requests`` sequential requests on one keep-alive client:

- the SDK's round trip (``PlannerClient.plan_request``: JSON request, MessagePack plan,
  typed Plan), an httpx POST of the same encoded request asking for MessagePack (no SDK
  work), the same POST answered with the JSON contract's nested lists and parsed with
  orjson (as a client of the contract would), and ``GET /health`` (HTTP, uvicorn and
  FastAPI with nothing to do);
- for each, the CPU time per request of the client (this thread) and of the server
  process (``/proc/PID/stat``): the round trip is the sum of the two, the client waiting
  while the server works.

The machine is shared and noisy: quote medians, and compare figures of one run.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import httpx
import numpy as np
import orjson

sys.path.insert(0, str(Path(__file__).resolve().parent))
from http_latency import _free_port, serving  # noqa: E402 (this directory's module)

from vsplan.client import PlannerClient
from vsplan.client.request import encode_request
from vsplan.scenes import load, planner_view

#: The server: the real application, its planner replaced by a stub (a plan per request,
#: computed once).
SERVER = r"""
import sys
import uvicorn
import vsplan.server.app as app_module
from vsplan.server.settings import Settings

planned = {}
real_plan = app_module.run_plan


def stub(request, budget=None):
    key = (request.initial.tobytes(), request.desired.tobytes())
    if key not in planned:
        planned[key] = real_plan(request, budget=budget)
    return planned[key]


app_module.run_plan = stub
uvicorn.run(
    app_module.create_app(Settings.from_env()),
    host="127.0.0.1",
    port=int(sys.argv[1]),
    log_level="warning",
    http="vsplan.server.protocol:TimedHttpToolsProtocol",
)
"""


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of process ``pid``."""
    fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _measure(work: Callable[[], object], pid: int, n: int) -> tuple[float, float, float]:
    """Median wall ms, client CPU ms (median) and server CPU ms (mean) per call."""
    for _ in range(10):
        work()
    wall, client = [], []
    server0 = _cpu_s(pid)
    for _ in range(n):
        t0, c0 = time.perf_counter(), time.thread_time()
        work()
        client.append((time.thread_time() - c0) * 1e3)
        wall.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(wall)), float(np.median(client)), (_cpu_s(pid) - server0) / n * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", default="mixed-1-007")
    ap.add_argument("--requests", type=int, default=300)
    args = ap.parse_args()
    port = _free_port()
    proc = subprocess.Popen(
        [sys.executable, "-c", SERVER, str(port)],
        env=os.environ | {"VSPLAN_LOG_LEVEL": "warning"},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        url = serving(proc, port)
        req = planner_view(load(args.scene))
        body = encode_request(req)
        headers = {"content-type": "application/json", "accept": "application/msgpack"}
        json_headers = {"content-type": "application/json"}
        with PlannerClient(url) as sdk, httpx.Client(base_url=url) as c:
            rows = {
                "SDK plan_request": _measure(
                    lambda: sdk.plan_request(req), proc.pid, args.requests
                ),
                "httpx POST, MessagePack": _measure(
                    lambda: c.post("/plan", content=body, headers=headers), proc.pid, args.requests
                ),
                "httpx POST, JSON lists": _measure(
                    lambda: orjson.loads(
                        c.post("/plan", content=body, headers=json_headers).content
                    ),
                    proc.pid,
                    args.requests,
                ),
                "GET /health": _measure(lambda: c.get("/health"), proc.pid, args.requests),
            }
        print(f"scene {args.scene}, {args.requests} requests each, planner stubbed")
        print(f"{'':26s} {'round trip':>11s} {'client CPU':>11s} {'server CPU':>11s}")
        for label, (wall, client, server) in rows.items():
            print(f"{label:26s} {wall:8.2f} ms {client:8.2f} ms {server:8.2f} ms")
    finally:
        proc.terminate()
        proc.wait(timeout=10)


if __name__ == "__main__":
    main()
