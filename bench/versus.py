"""Planning time of this checkout against another one, side by side in one run.

    python bench/versus.py --other /path/to/other/checkout/.venv/bin/python [--repeat 5]
    python bench/versus.py --other ... --simulate   # the simulator instead
    python bench/versus.py --other ... --serve      # the service's throughput and memory

With ``--simulate``: the wall time of one open-loop episode (the paper's tracking law on
the simulated UR5, the plan included) of each shipped scene, ``--repeat`` times, and the
real-time factor (episode duration over wall time).  With ``--serve``: each checkout's own
``vsplan serve --workers 2`` and SDK, 8 concurrent clients x 25 plans of the shipped scenes,
``--repeat`` times: plans/s, and the workers' peak resident memory after those runs.

The same requests -- the 16 shipped scenes; generated ``mixed``, ``hard`` and ``occlusion``
scenes (``--scenes`` each, seed 1); generated occlusion scenes with 1 px of noise on the
initial image (``noise_px: 1``, seed 2) -- are written to a file, and each interpreter
times ``plan(request)`` (the whole call: validation, reconstruction, field, timing law
and its checks; default options) on every one, ``--repeat`` times after one warm-up, in a
process of its own.  The two alternate, ``--rounds`` times each, so that a change of the
machine's load falls on both.  Prints p50 / p90 / p99 per set and interpreter, and the
ratios other / this.  The plans are compared too: how many agree within 1e-9 px, and of
those with the same samples bit for bit, how far their sample times are apart.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from vsplan.scenes import load, names, planner_view
from vsplan.scenes.generator import generate

#: Run by each interpreter: times plan() on the requests of a file, writes times and plans.
WORKER = r"""
import json, sys, time
import numpy as np
from vsplan.planner import plan
from vsplan.planner.errors import PlanningError
sets = json.load(open(sys.argv[1]))
repeat = int(sys.argv[2])
out = {}
for name, reqs in sets.items():
    times, plans, sample_times = [], [], []
    for req in reqs:
        try:
            p = plan(req)
            plans.append(np.asarray(p.features).tolist())
            sample_times.append(np.asarray(p.times).tolist())
        except PlanningError as exc:
            plans.append(exc.to_dict().get("reason") or exc.to_dict()["code"])
            sample_times.append(None)
        for _ in range(repeat):
            t0 = time.perf_counter()
            try:
                plan(req)
            except PlanningError:
                pass
            times.append((time.perf_counter() - t0) * 1e3)
    out[name] = {"times": times, "plans": plans, "sample_times": sample_times}
json.dump(out, open(sys.argv[3], "w"))
"""


#: With --simulate: the open-loop episode of each shipped scene (older checkouts: the
#: servoing module's old place, and open loop their only mode).
SIM_WORKER = r"""
import json, sys, time
try:
    from vsplan.control.robot.servoing import simulate_scene
    kw = {"closed_loop": False}
except ImportError:
    from vsplan.control.servoing import simulate_scene
    kw = {}
from vsplan.scenes import load, names
repeat = int(sys.argv[2])
out = {}
for name in names():
    scene = load(name)
    simulate_scene(scene, **kw)
    walls, duration = [], 0.0
    for _ in range(repeat):
        t0 = time.perf_counter()
        run = simulate_scene(scene, **kw)
        walls.append(time.perf_counter() - t0)
        m = run.episode.metrics
        duration = (m if isinstance(m, dict) else m.to_dict())["duration_s"]
    out[name] = {"times": [w * 1e3 for w in walls], "duration_s": duration}
json.dump({"simulate": out}, open(sys.argv[3], "w"))
"""


#: With --serve: ``vsplan serve --workers 2`` of the interpreter's own checkout, 8 SDK
#: clients x 25 plans of the shipped scenes (after one warm-up plan of each), ``repeat``
#: times; plans/s and the workers' peak resident memory (VmHWM, /proc) after the runs.
SERVE_WORKER = r"""
import json, os, socket, subprocess, sys, time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
import httpx
from vsplan.client import PlannerClient
from vsplan.scenes import load, names, planner_view
reqs = [planner_view(load(n)) for n in names()]
with socket.socket() as so:
    so.bind(("127.0.0.1", 0))
    port = so.getsockname()[1]
exe = Path(sys.executable).with_name("vsplan")
proc = subprocess.Popen(
    [str(exe), "serve", "--port", str(port), "--workers", "2"],
    env=os.environ | {"VSPLAN_LOG_LEVEL": "warning"},
    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
)
url = f"http://127.0.0.1:{port}"
try:
    for _ in range(600):
        try:
            if httpx.get(url + "/health", timeout=1).status_code == 200:
                break
        except httpx.HTTPError:
            time.sleep(0.1)
    with PlannerClient(url) as c:
        for r in reqs:
            c.plan_request(r)
    def client(k):
        with PlannerClient(url, timeout=120) as c:
            for i in range(25):
                c.plan_request(reqs[(k + i) % len(reqs)])
        return 25
    rates = []
    for _ in range(int(sys.argv[2])):
        t0 = time.perf_counter()
        with ThreadPoolExecutor(8) as pool:
            done = sum(pool.map(client, range(8)))
        rates.append(done / (time.perf_counter() - t0))
    peaks = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            if int(stat.read_text().rsplit(")", 1)[1].split()[1]) != proc.pid:
                continue
            status = (stat.parent / "status").read_text()
        except (OSError, ValueError, IndexError):
            continue
        hwm = [int(l.split()[1]) / 1024 for l in status.splitlines() if l.startswith("VmHWM:")]
        if hwm and hwm[0] > 50:  # the workers (not multiprocessing's resource tracker)
            peaks.append(hwm[0])
finally:
    proc.terminate()
    proc.wait(timeout=30)
json.dump({"serve": {"rates": rates, "peaks": sorted(peaks)}}, open(sys.argv[3], "w"))
"""


def serve_table(runs: dict[str, list[dict]]) -> None:
    """Throughput and worker memory of each interpreter's service, and their ratios."""
    print(f"\n{'':6s} {'plans/s (median of runs)':>26s} {'worker VmHWM MiB':>18s}")
    med = {}
    for who in ("other", "this"):
        rates = [x for r in runs[who] for x in r["serve"]["rates"]]
        peaks = [x for r in runs[who] for x in r["serve"]["peaks"]]
        med[who] = float(np.median(rates))
        print(
            f"{who:6s} {med[who]:12.1f} ({min(rates):.0f}-{max(rates):.0f}) "
            f"{max(peaks):12.0f} (max; {min(peaks):.0f} min)"
        )
    print(f"{'ratio':6s} {med['this'] / med['other']:12.2f}x (throughput this / other)")


def simulate_table(runs: dict[str, list[dict]]) -> None:
    """Per scene: the median wall time of each interpreter, their ratio, the real-time
    factors; then the medians over the scenes."""
    head = ("scene", "other s", "this s", "ratio", "RT other", "RT this")
    print("\n{:18s} {:>8s} {:>8s} {:>6s} {:>9s} {:>8s}".format(*head))
    ratios, rt = [], {"other": [], "this": []}
    for name in runs["this"][0]["simulate"]:
        med = {
            who: float(np.median(np.concatenate([r["simulate"][name]["times"] for r in runs[who]])))
            / 1e3
            for who in ("other", "this")
        }
        dur = {who: runs[who][0]["simulate"][name]["duration_s"] for who in ("other", "this")}
        for who in rt:
            rt[who].append(dur[who] / med[who])
        ratios.append(med["other"] / med["this"])
        print(
            f"{name:18s} {med['other']:8.3f} {med['this']:8.3f} {ratios[-1]:5.1f}x "
            f"{rt['other'][-1]:8.0f}x {rt['this'][-1]:7.0f}x"
        )
    print(
        f"{'median':18s} {'':8s} {'':8s} {np.median(ratios):5.1f}x "
        f"{np.median(rt['other']):8.0f}x {np.median(rt['this']):7.0f}x"
    )


def request_sets(count: int) -> dict[str, list[dict]]:
    sets = {"shipped": [planner_view(load(n)) for n in names()]}
    for kind in ("mixed", "hard", "occlusion"):
        sets[kind] = [planner_view(s) for s in generate(count, 1, kind)]
    rng = np.random.default_rng(2)
    noisy = []
    for s in generate(count, 2, "occlusion"):
        v = planner_view(s)
        v["initial"] = (
            np.asarray(v["initial"]) + rng.normal(0, 1.0, (len(v["initial"]), 2))
        ).tolist()
        v["noise_px"] = 1.0
        noisy.append(v)
    sets["occlusion, 1 px noise"] = noisy
    return sets


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--other", required=True, help="the other checkout's Python interpreter")
    ap.add_argument("--scenes", type=int, default=30)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--simulate", action="store_true", help="time the simulator instead")
    ap.add_argument(
        "--serve", action="store_true", help="throughput and memory of the service instead"
    )
    args = ap.parse_args()
    sets = {} if args.simulate or args.serve else request_sets(args.scenes)
    runs: dict[str, list[dict]] = {"this": [], "other": []}
    with tempfile.TemporaryDirectory() as tmp:
        req_file = Path(tmp) / "requests.json"
        req_file.write_text(json.dumps(sets))
        script = Path(tmp) / "worker.py"
        script.write_text(SERVE_WORKER if args.serve else SIM_WORKER if args.simulate else WORKER)
        for r in range(args.rounds):
            for who, python in (("other", args.other), ("this", sys.executable)):
                out = Path(tmp) / f"{who}-{r}.json"
                subprocess.run(
                    [python, str(script), str(req_file), str(args.repeat), str(out)],
                    check=True,
                    cwd=tmp,
                )
                runs[who].append(json.loads(out.read_text()))
                print(f"round {r + 1}: {who} done", flush=True)
    if args.simulate:
        simulate_table(runs)
        return
    if args.serve:
        serve_table(runs)
        return
    print(f"\n{'set':24s} {'':>6s} {'p50 ms':>8s} {'p90 ms':>8s} {'p99 ms':>8s}")
    for name in sets:
        stats = {}
        for who in ("other", "this"):
            t = np.concatenate([run[name]["times"] for run in runs[who]])
            stats[who] = np.percentile(t, [50, 90, 99])
            print(f"{name:24s} {who:>6s} " + " ".join(f"{v:8.2f}" for v in stats[who]))
        ratio = stats["other"] / stats["this"]
        print(f"{name:24s} {'ratio':>6s} " + " ".join(f"{v:7.1f}x" for v in ratio))
        a, b = runs["other"][0][name]["plans"], runs["this"][0][name]["plans"]
        same = sum(
            (x == y)
            if isinstance(x, str) or isinstance(y, str)
            else (np.shape(x) == np.shape(y) and float(np.max(np.abs(np.subtract(x, y)))) <= 1e-9)
            for x, y in zip(a, b, strict=True)
        )
        outcome = sum(
            (x == y) if isinstance(x, str) or isinstance(y, str) else True
            for x, y in zip(a, b, strict=True)
        )
        planned = sum(not isinstance(y, str) for y in b)
        print(
            f"{'':24s} plans equal within 1e-9 px (or the same failure): {same}/{len(a)}; "
            f"the same outcome: {outcome}/{len(a)}; planned here: {planned}/{len(b)}"
        )
        # the timing laws of the plans with the same samples: their times, relative to the
        # duration (a time shift dt moves the trajectory s*(t) by up to dt times its speed)
        rel = [
            float(np.max(np.abs(np.subtract(ta, tb)))) / max(float(ta[-1]), 1e-300)
            for x, y, ta, tb in zip(
                a,
                b,
                runs["other"][0][name]["sample_times"],
                runs["this"][0][name]["sample_times"],
                strict=True,
            )
            if ta is not None
            and tb is not None
            and np.shape(x) == np.shape(y)
            and np.array_equal(x, y)
        ]
        if rel:
            print(
                f"{'':24s} of the {len(rel)} with the same samples bit for bit, sample times "
                f"equal within 1e-12 of the duration: {sum(r <= 1e-12 for r in rel)}; "
                f"largest difference {max(rel):.1e} of the duration"
            )


if __name__ == "__main__":
    main()
