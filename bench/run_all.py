"""All the benchmarks in one table.

    python bench/run_all.py [--scenes 30] [--repeat 3]

Prints the machine, then one row per figure:
- in-process planning p50 / p90 per kind of scene (generated ``mixed``, ``hard``,
  ``occlusion``: ``--scenes`` each, seed 1; and the 16 shipped ones), both barriers, rescue
  on (the table says how many plans needed it);
- HTTP round trip p50 / p99 (shipped scenes x ``--repeat``: with few samples the p99 is
  about the maximum; the SDK's MessagePack and the JSON lists)
  and throughput with 8 concurrent clients against ``vsplan serve --workers 2``;
- peak resident memory (VmHWM) of the server's processes under that load;
- the NLP's refine and rescue time (shipped scenes, solver cached);
- the first plan and the first refine of a fresh process against the steady ones;
- the simulation's real-time factor (planned tracker, shipped scenes).
The machine is shared and noisy: quote medians, and several runs.

    python bench/run_all.py --save-baseline   # write the figures to bench/baseline.json
    python bench/run_all.py --compare         # each figure beside the baseline's, as a ratio

``--compare`` exits with 1 when a figure is more than ``REGRESSION`` (25 %) worse than the
baseline's (slower, fewer plans/s, more memory), and prints which.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
import orjson

from vsplan.client import PlannerClient
from vsplan.planner.pipeline import field_settings, plan
from vsplan.planner.request import PlanRequest
from vsplan.scenes import load, names, planner_view
from vsplan.scenes.generator import generate

HERE = Path(__file__).resolve().parent
BASELINE = HERE / "baseline.json"
#: A figure this much worse than the baseline's is a regression (``--compare`` exits 1).
REGRESSION = 0.25


class Figures:
    """The numbers behind the table: name -> (value, unit, whether lower is better)."""

    def __init__(self) -> None:
        self.values: dict[str, tuple[float, str, bool]] = {}

    def add(self, name: str, value: float, unit: str, lower_is_better: bool = True) -> None:
        self.values[name] = (float(value), unit, lower_is_better)

    def to_json(self) -> dict:
        return {
            k: {"value": v, "unit": u, "lower_is_better": low}
            for k, (v, u, low) in self.values.items()
        }

    def compare(self, baseline: dict) -> list[str]:
        """Print each figure beside the baseline's; return the regressions' lines."""
        bad = []
        width = max(len(k) for k in self.values)
        print(f"\n| {'figure':{width}s} | now | baseline | ratio (>1 is worse) |")
        print(f"|{'-' * (width + 2)}|---|---|---|")
        for name, (value, unit, low) in self.values.items():
            base = baseline.get(name)
            if base is None:
                print(f"| {name:{width}s} | {value:.4g} {unit} | - | - |")
                continue
            b = float(base["value"])
            worse = (value / b if low else b / value) if b > 0 and value > 0 else 1.0
            flag = " REGRESSION" if worse > 1.0 + REGRESSION else ""
            print(f"| {name:{width}s} | {value:.4g} {unit} | {b:.4g} {unit} | {worse:.2f}{flag} |")
            if flag:
                bad.append(f"{name}: {value:.4g} {unit} against {b:.4g} {unit} ({worse:.2f}x)")
        return bad


def _module(name: str):
    spec = importlib.util.spec_from_file_location(name, HERE / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _vm_hwm_kb(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def _children(pid: int) -> list[int]:
    out = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                stat = (p / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(p.name))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", type=int, default=30)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", metavar="FILE", help="also write the table as JSON")
    ap.add_argument(
        "--save-baseline", action="store_true", help=f"write the figures to {BASELINE.name}"
    )
    ap.add_argument(
        "--compare",
        action="store_true",
        help=f"print each figure beside {BASELINE.name}'s; exit 1 on a regression "
        f"beyond {REGRESSION:.0%}",
    )
    args = ap.parse_args()
    if args.compare and not BASELINE.exists():
        ap.error(f"no baseline: run with --save-baseline first ({BASELINE})")
    # read before this run may replace it: --compare --save-baseline compares with the
    # old baseline, then stores this run as the new one
    previous = json.loads(BASELINE.read_text()) if args.compare else {}
    rows: list[tuple[str, str]] = []
    figures = Figures()
    print(
        f"machine: {platform.machine()} {platform.processor() or ''} cores={os.cpu_count()} "
        f"python={platform.python_version()} ({platform.platform()})",
        flush=True,
    )

    # -- planning in-process, per kind
    sets = {
        kind: [planner_view(s) for s in generate(args.scenes, 1, kind)]
        for kind in ("mixed", "hard", "occlusion")
    }
    sets["shipped"] = [planner_view(load(n)) for n in names()]
    for kind, reqs in sets.items():
        times, methods = [], {}
        for req in reqs:
            plan(req)  # warm
            for _ in range(args.repeat):
                t0 = time.perf_counter()
                p = plan(req)
                times.append((time.perf_counter() - t0) * 1e3)
            methods[p.method] = methods.get(p.method, 0) + 1
        figures.add(f"planning {kind} p50", np.percentile(times, 50), "ms")
        figures.add(f"planning {kind} p90", np.percentile(times, 90), "ms")
        rows.append(
            (
                f"planning in-process, {kind} ({len(reqs)} scenes x {args.repeat})",
                f"p50 {np.percentile(times, 50):.1f} ms, p90 "
                f"{np.percentile(times, 90):.1f} ms ({methods})",
            )
        )
        print(rows[-1], flush=True)

    # -- HTTP: round trips, throughput, server memory
    http = _module("http_latency")
    proc, url = http._start(2)
    try:
        reqs = sets["shipped"]
        rt_sdk, rt_json = [], []
        with PlannerClient(url) as sdk, httpx.Client(base_url=url, timeout=60) as c:
            for req in reqs:
                sdk.plan_request(req)
                for _ in range(args.repeat):
                    t0 = time.perf_counter()
                    sdk.plan_request(req)
                    rt_sdk.append((time.perf_counter() - t0) * 1e3)
                    t0 = time.perf_counter()
                    orjson.loads(c.post("/plan", json=req).content)
                    rt_json.append((time.perf_counter() - t0) * 1e3)
        figures.add("HTTP round trip SDK p50", np.percentile(rt_sdk, 50), "ms")
        figures.add("HTTP round trip JSON p50", np.percentile(rt_json, 50), "ms")
        rows.append(
            (
                "HTTP round trip, SDK (MessagePack)",
                f"p50 {np.percentile(rt_sdk, 50):.1f} ms, p99 {np.percentile(rt_sdk, 99):.1f} ms",
            )
        )
        rows.append(
            (
                "HTTP round trip, JSON lists",
                f"p50 {np.percentile(rt_json, 50):.1f} ms, p99 {np.percentile(rt_json, 99):.1f} ms",
            )
        )

        def client(k: int) -> int:
            with PlannerClient(url, timeout=120) as c:
                for i in range(25):
                    c.plan_request(reqs[(k + i) % len(reqs)])
            return 25

        t0 = time.perf_counter()
        with ThreadPoolExecutor(8) as pool:
            done = sum(pool.map(client, range(8)))
        dt = time.perf_counter() - t0
        figures.add("throughput 8 clients", done / dt, "plans/s", lower_is_better=False)
        rows.append(("throughput, 8 clients x 25 plans, --workers 2", f"{done / dt:.1f} plans/s"))
        pids = [proc.pid, *_children(proc.pid)]
        hwm = {pid: _vm_hwm_kb(pid) for pid in pids}
        workers = [hwm[p] for p in pids[1:]] or [0]
        figures.add("server peak memory per worker", max(workers) / 1024, "MiB")
        rows.append(
            (
                "server peak memory (VmHWM) under that load",
                f"{max(workers) / 1024:.0f} MiB per worker, "
                f"{sum(hwm.values()) / 1024:.0f} MiB all {len(pids)} processes",
            )
        )
        for r in rows[-4:]:
            print(r, flush=True)
    finally:
        proc.terminate()
        proc.wait(timeout=10)

    # -- the NLP
    from vsplan.planner.parameterization import upsilon_from_pose
    from vsplan.planner.path_refinement import optimize_camera_path

    refine_ms, rescue_ms = [], []
    for req_d in sets["shipped"]:
        req = PlanRequest.from_dict(req_d)
        p = plan(req)
        fs = field_settings(req)
        P = p.reconstruction.points
        ups0 = upsilon_from_pose(p.reconstruction.rotation, p.reconstruction.translation)
        line = np.stack([ups0, np.zeros(6)])
        optimize_camera_path(req.camera, P, p.camera_path, fs)  # build / warm
        for start, lower, acc in ((p.camera_path, True, refine_ms), (line, False, rescue_ms)):
            t0 = time.perf_counter()
            optimize_camera_path(req.camera, P, start, fs, require_lower_cost=lower)
            acc.append((time.perf_counter() - t0) * 1e3)
    figures.add("NLP refine p50", np.percentile(refine_ms, 50), "ms")
    figures.add("NLP rescue p50", np.percentile(rescue_ms, 50), "ms")
    rows.append(
        (
            "NLP refine (shipped scenes, solver cached)",
            f"p50 {np.percentile(refine_ms, 50):.0f} ms, p90 {np.percentile(refine_ms, 90):.0f} ms",
        )
    )
    rows.append(
        (
            "NLP rescue from the straight line",
            f"p50 {np.percentile(rescue_ms, 50):.0f} ms, p90 {np.percentile(rescue_ms, 90):.0f} ms",
        )
    )
    print(rows[-2], rows[-1], flush=True)

    # -- a fresh process: the first plan against the steady ones (after the import only)
    fresh = _module("first_call").measure()
    # the import loads the compiled code (planner/__init__.py): its cost, watched too
    figures.add("fresh process import of vsplan.planner", fresh["import_ms"], "ms")
    for key, what in (
        ("plan", "plan()"),
        ("refine", "plan(refine) after a plan()"),
        ("rescue", "rescue after a plan()"),
        ("refine_cold", "plan(refine) as its first call"),
        ("rescue_cold", "rescue as its first call"),
    ):
        first, steady = fresh[f"{key}_first_ms"], fresh[f"{key}_steady_ms"]
        name = key.replace("_cold", " as the first call")
        figures.add(f"fresh process first {name}", first, "ms")
        figures.add(f"fresh process first {name} / steady", first / steady, "x")
        rows.append(
            (
                f"fresh process, first {what} (paper-like), after the import",
                f"{first:.0f} ms, steady p50 {steady:.0f} ms ({first / steady:.2f}x)"
                + (f"; import {fresh['import_ms']:.0f} ms" if key == "plan" else ""),
            )
        )
        print(rows[-1], flush=True)

    # -- the simulation
    from vsplan.control.robot.robot import load_ur5
    from vsplan.control.robot.servoing import simulate_scene

    robot = load_ur5()
    factors = []
    for n in names():
        m = simulate_scene(load(n), robot=robot).episode.metrics
        factors.append(m.duration_s / m.wall_s)
    figures.add("simulation real-time factor", np.median(factors), "x", lower_is_better=False)
    rows.append(
        (
            "simulation real-time factor (1 kHz joints, planned tracker)",
            f"median {np.median(factors):.0f}x, min {np.min(factors):.0f}x",
        )
    )

    width = max(len(a) for a, _ in rows)
    print()
    print(f"| {'benchmark':{width}s} | figure |")
    print(f"|{'-' * (width + 2)}|---|")
    for a, b in rows:
        print(f"| {a:{width}s} | {b} |")
    if args.json:
        Path(args.json).write_text(json.dumps(dict(rows), indent=1))
    bad = figures.compare(previous) if args.compare else []
    if args.save_baseline:
        import subprocess

        commit = subprocess.run(
            ["git", "-C", str(HERE), "rev-parse", "--short", "HEAD"], capture_output=True, text=True
        ).stdout.strip()
        doc = {
            "machine": f"{platform.machine()} cores={os.cpu_count()}",
            "commit": commit,
            **figures.to_json(),
        }
        BASELINE.write_text(json.dumps(doc, indent=1) + "\n")
        print(f"written {BASELINE}")
    if bad:
        print("regressions beyond " + f"{REGRESSION:.0%}:\n  " + "\n  ".join(bad))
        raise SystemExit(1)


if __name__ == "__main__":
    main()
