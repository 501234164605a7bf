"""The service at its limits: the most expensive accepted requests against a real
``vsplan serve`` under ``ulimit -v`` (6 GiB a process), with ``/health`` polled throughout.

    python bench/service_limits.py [--timeout 10] [--workers 2] [--rounds 2]
                                   [--save-baseline]

Prints, per request of the stress corpus (``vsplan.scenes.stress``, sent ``--rounds`` times
by 4 concurrent clients): status, code and round-trip time against the budget; the
``/health`` latency p50 / p90 / max while they run (one poller, every 50 ms); each
worker's peak resident memory (VmHWM).  With a stored baseline
(``bench/baselines/service_limits.json``, written by ``--save-baseline``) it also prints the
ratios to it.  The machine is shared and noisy: quote medians.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np

from vsplan.scenes.stress import circle_request, refine_request, repeated_occlusions
from vsplan.server.process_memory import descendants, peak_mib

BASELINE = Path(__file__).resolve().parent / "baselines" / "service_limits.json"
ULIMIT_KIB = 6 * 1024 * 1024


def corpus() -> dict[str, dict]:
    return {
        "circle 256 marks, 12800 edges, step 1e-4": circle_request(1e-4),
        "circle 256 marks, 12800 edges, step 1e-3": circle_request(1e-3),
        "circle 256 marks, 6400 edges, step 1e-2": circle_request(1e-2, occlusions=32),
        "occlusion-3-013 x64, step 1e-3": repeated_occlusions("occlusion-3-013", 1e-3),
        "paper-like x64, step 1e-3": repeated_occlusions("paper-like", 1e-3),
        "paper-like x64, step 1e-2": repeated_occlusions("paper-like", 1e-2),
        "refine 128 marks (NLP 128)": refine_request(128),
        "refine 64 marks + 32 edges (NLP 128)": refine_request(64, 32),
        "refine 96 marks + 16 edges (NLP 128)": refine_request(96, 16),
        "refine 129 marks (NLP 129)": refine_request(129),
        # many NLP shapes within the limit: the solver cache evicts and rebuilds
        **{
            f"refine {n} marks + {e} edges": refine_request(n, e)
            for n, e in (
                (9, 0),
                (16, 0),
                (25, 0),
                (36, 0),
                (49, 0),
                (64, 0),
                (16, 8),
                (25, 16),
                (36, 20),
                (49, 28),
                (64, 24),
                (81, 0),
                (100, 0),
                (121, 0),
                (30, 40),
                (20, 40),
                (10, 56),
                (60, 32),
            )
        },
    }


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--timeout", type=float, default=10.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--save-baseline", action="store_true")
    args = ap.parse_args()
    port = _free_port()
    exe = Path(sys.executable).with_name("vsplan")
    env = {k: v for k, v in os.environ.items() if not k.startswith("VSPLAN_")}
    env |= {"VSPLAN_LOG_LEVEL": "warning", "VSPLAN_TIMEOUT_S": str(args.timeout)}
    proc = subprocess.Popen(
        [
            "bash",
            "-c",
            f"ulimit -v {ULIMIT_KIB} && exec {exe} serve --port {port} --workers {args.workers}",
        ],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        for _ in range(300):
            try:
                if httpx.get(url + "/health", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.2)
        health: list[float] = []
        stop = threading.Event()

        peaks: dict[int, float] = {}

        def poll() -> None:
            with httpx.Client(timeout=30) as c:
                while not stop.is_set():
                    t0 = time.perf_counter()
                    try:
                        c.get(url + "/health")
                        health.append((time.perf_counter() - t0) * 1e3)
                    except httpx.HTTPError:  # a worker being replaced
                        health.append(float("nan"))
                    for pid in descendants(proc.pid):  # workers come and go (recycling)
                        if (m := peak_mib(pid)) is not None:  # not gone meanwhile
                            peaks[pid] = max(peaks.get(pid, 0.0), m)
                    time.sleep(0.05)

        poller = threading.Thread(target=poll)
        poller.start()
        rows = []

        def send(item):
            name, body = item
            t0 = time.perf_counter()
            r = httpx.post(url + "/plan", json=body, timeout=120)
            took = time.perf_counter() - t0
            code = "" if r.status_code == 200 else r.json()["detail"]["code"]
            return name, r.status_code, code, took, len(r.content)

        items = list(corpus().items()) * args.rounds
        with ThreadPoolExecutor(4) as pool:
            rows = list(pool.map(send, items))
        stop.set()
        poller.join()
        for pid in descendants(proc.pid):
            if (m := peak_mib(pid)) is not None:
                peaks[pid] = max(peaks.get(pid, 0.0), m)
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    print(f"budget {args.timeout:g} s, {args.workers} workers, ulimit -v {ULIMIT_KIB} KiB")
    print(f"{'request':44s} {'status':>6s} {'code':>14s} {'time s':>7s} {'bytes':>9s}")
    for name, status, code, took, size in rows:
        print(f"{name:44s} {status:6d} {code:>14s} {took:7.2f} {size:9d}")
    worst = max(t for *_, t, _ in rows)
    h = np.array([x for x in health if x == x])
    workers = sorted(v for v in peaks.values() if v == v)
    result = {
        "health_p50_ms": float(np.median(h)),
        "health_p90_ms": float(np.percentile(h, 90)),
        "health_max_ms": float(h.max()),
        "worst_round_trip_s": worst,
        "worker_peak_mib": max(workers),
    }
    print(
        f"slowest answer {worst:.2f} s (budget {args.timeout:g} s); 5xx other than 503: "
        f"{sum(1 for _, s, *_ in rows if s >= 500 and s != 503)}"
    )
    print(
        f"/health while they ran ({len(h)} polls): p50 {result['health_p50_ms']:.1f} ms, "
        f"p90 {result['health_p90_ms']:.1f} ms, max {result['health_max_ms']:.1f} ms"
    )
    print(
        f"processes below vsplan serve: {len(workers)} (its workers, replaced ones "
        f"included, and multiprocessing's resource tracker); /health polls without an "
        f"answer: {len(health) - len(h)}"
    )
    print("peak memory (VmHWM) of each: " + ", ".join(f"{m:.0f} MiB" for m in workers))
    if BASELINE.exists():
        base = json.loads(BASELINE.read_text())
        print(
            "ratio to the baseline: "
            + ", ".join(f"{k} {result[k] / base[k]:.2f}" for k in result if base.get(k))
        )
    if args.save_baseline:
        BASELINE.parent.mkdir(exist_ok=True)
        BASELINE.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
