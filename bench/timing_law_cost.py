"""Planning time of the default (rest-to-rest) timing law against the paper's constant-speed
law, per shipped scene, in-process.

    python bench/timing_law_cost.py [--repeat 11] [--scenes DIR] [--save-baseline]

For each scene the two laws are planned alternately (so load on the shared machine hits
both alike), ``--repeat`` times after a warm-up; it prints the p50 of each, their ratio
(rest-to-rest / constant-speed: the acceptance bound is 2), the duration of each plan and
the rest-to-rest law's stretch.  ``constant_speed`` through this code is the planner's
former default (the natural-spline constant-speed law; the path is not rounded).  With a
stored baseline (``bench/baselines/timing_law_cost.json``, written by ``--save-baseline``)
it also prints each ratio against the baseline's.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from vsplan.planner.pipeline import plan
from vsplan.server.cli import request_from_scene

DEFAULT_SCENES = Path(__file__).resolve().parents[1] / "scenes"
BASELINE = Path(__file__).resolve().parent / "baselines" / "timing_law_cost.json"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=11)
    ap.add_argument("--scenes", type=Path, default=DEFAULT_SCENES)
    ap.add_argument("--save-baseline", action="store_true")
    args = ap.parse_args()
    print(
        f"machine: {platform.machine()} cores={os.cpu_count()} "
        f"python={platform.python_version()} numpy={np.__version__}"
    )
    base = json.loads(BASELINE.read_text())["scenes"] if BASELINE.exists() else {}
    out: dict[str, dict[str, float]] = {}
    print(
        f"{'scene':18s} {'rest ms':>8s} {'const ms':>8s} {'ratio':>6s} {'vs base':>7s} "
        f"{'rest s':>7s} {'const s':>7s} {'stretch':>7s}"
    )
    for f in sorted(args.scenes.glob("*.json")):
        req = request_from_scene(json.loads(f.read_text()))
        const = dict(req, timing={"law": "constant_speed"})
        p, q = plan(req), plan(const)  # warm-up (and the solver's import)
        ms: dict[str, list[float]] = {"rest": [], "const": []}
        for _ in range(args.repeat):
            for key, r in (("rest", req), ("const", const)):
                t0 = time.perf_counter()
                plan(r)
                ms[key].append((time.perf_counter() - t0) * 1e3)
        rest, cst = float(np.median(ms["rest"])), float(np.median(ms["const"]))
        ratio = rest / cst
        ref = base.get(f.stem, {}).get("ratio")
        vs = f"{ratio / ref:7.2f}" if ref else f"{'-':>7s}"
        out[f.stem] = {"rest_ms": rest, "constant_ms": cst, "ratio": ratio}
        print(
            f"{f.stem:18s} {rest:8.1f} {cst:8.1f} {ratio:6.2f} {vs} {p.times[-1]:7.2f} "
            f"{q.times[-1]:7.2f} {p.diagnostics.timing.stretch:7.3f}"
        )
    ratios = [v["ratio"] for v in out.values()]
    print(
        f"ratio rest/constant: median {np.median(ratios):.2f}, max {max(ratios):.2f} "
        f"({len(ratios)} scenes x {args.repeat} runs)"
    )
    if args.save_baseline:
        BASELINE.write_text(
            json.dumps(
                {"machine": platform.machine(), "repeat": args.repeat, "scenes": out}, indent=1
            )
            + "\n"
        )
        print(f"baseline written to {BASELINE}")


if __name__ == "__main__":
    main()
