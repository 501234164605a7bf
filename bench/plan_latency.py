"""In-process planning latency on the shipped scenes (both barriers on).

    python bench/plan_latency.py [--repeat 15] [--scenes DIR]

Prints, per scene, the p50 / p90 of the wall time of ``plan(request)`` (reconstruction,
potential field, timing law and spline verification; JSON conversion excluded) over
``--repeat`` runs after one warm-up, then the p50 / p90 over all scenes and runs, and the
median of the per-scene p50s.  The machine is shared and noisy: quote medians.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from vsplan.planner.errors import PlanningError
from vsplan.planner.pipeline import plan
from vsplan.server.cli import request_from_scene

DEFAULT_SCENES = Path(__file__).resolve().parents[1] / "scenes"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=15)
    ap.add_argument("--scenes", type=Path, default=DEFAULT_SCENES)
    args = ap.parse_args()
    print(
        f"machine: {platform.machine()} {platform.processor() or ''} cores={os.cpu_count()} "
        f"python={platform.python_version()} numpy={np.__version__}"
    )
    files = sorted(args.scenes.glob("*.json"))
    rows, all_ms, p50s = [], [], []
    for f in files:
        scene = json.loads(f.read_text())
        req = request_from_scene(scene)
        try:
            plan(req)
        except PlanningError as exc:
            print(f"{f.stem:18s} failed: {exc.to_dict()}")
            continue
        ms = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            p = plan(req)
            ms.append((time.perf_counter() - t0) * 1e3)
        all_ms += ms
        p50s.append(np.median(ms))
        rows.append(
            (
                f.stem,
                np.percentile(ms, 50),
                np.percentile(ms, 90),
                len(p.times),
                p.diagnostics.escapes,
            )
        )
    print(f"{'scene':18s} {'p50 ms':>8s} {'p90 ms':>8s} {'N':>5s} {'escapes':>7s}")
    for name, p50, p90, n, esc in rows:
        print(f"{name:18s} {p50:8.2f} {p90:8.2f} {n:5d} {esc:7d}")
    print(
        f"{'overall':18s} {np.percentile(all_ms, 50):8.2f} {np.percentile(all_ms, 90):8.2f}"
        f"   ({len(rows)} scenes x {args.repeat} runs)"
    )
    print(f"median of per-scene p50: {np.median(p50s):.2f} ms")


if __name__ == "__main__":
    main()
