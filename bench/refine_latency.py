"""Time of the CasADi NLP on the shipped scenes: refinement of the potential-field path and
rescue from the straight line, with the solver cached.

    python bench/refine_latency.py [--repeat 5]

For each scene: the build time of its solver (first call for that shape), then the median
over ``repeat`` runs of the refine step (``optimize_camera_path`` on the potential-field
path: NLP solve, densification and the exact feasibility check) and of the rescue step (the
same from the straight line), with IPOPT's iterations and whether the result was accepted.
Then the p50 / p90 over the scenes.  The machine is shared and noisy: quote medians.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

from vsplan.planner.parameterization import upsilon_from_pose
from vsplan.planner.path_refinement import optimize_camera_path
from vsplan.planner.pipeline import field_settings, plan
from vsplan.planner.request import PlanRequest
from vsplan.scenes import load, names, planner_view


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    print(
        f"machine: {platform.machine()} cores={os.cpu_count()} python={platform.python_version()}"
    )
    print(
        f"{'scene':16s} {'build ms':>9s} {'refine ms':>10s} {'it':>4s} {'used':>5s} "
        f"{'rescue ms':>10s} {'it':>4s} {'ok':>4s}"
    )
    refine_ms, rescue_ms = [], []
    for name in names():
        req = PlanRequest.from_dict(planner_view(load(name)))
        p = plan(req)
        P = p.reconstruction.points
        fs = field_settings(req)
        ups0 = upsilon_from_pose(p.reconstruction.rotation, p.reconstruction.translation)
        line = np.stack([ups0, np.zeros(6)])
        build = optimize_camera_path(req.camera, P, p.camera_path, fs).refinement.build_ms
        rows = {}
        for label, start, lower in (("refine", p.camera_path, True), ("rescue", line, False)):
            times, last = [], None
            for _ in range(args.repeat):
                t0 = time.perf_counter()
                last = optimize_camera_path(req.camera, P, start, fs, require_lower_cost=lower)
                times.append((time.perf_counter() - t0) * 1e3)
            rows[label] = (float(np.median(times)), last)
        refine_ms.append(rows["refine"][0])
        rescue_ms.append(rows["rescue"][0])
        rf, rs = rows["refine"][1], rows["rescue"][1]
        print(
            f"{name:16s} {build:9.0f} {rows['refine'][0]:10.1f} {rf.refinement.iterations:4d} "
            f"{'yes' if rf.path is not None else 'no':>5s} {rows['rescue'][0]:10.1f} "
            f"{rs.refinement.iterations:4d} {'yes' if rs.path is not None else 'NO':>4s}",
            flush=True,
        )
    print(
        f"refine: p50 {np.percentile(refine_ms, 50):.0f} ms, p90 "
        f"{np.percentile(refine_ms, 90):.0f} ms; rescue: p50 "
        f"{np.percentile(rescue_ms, 50):.0f} ms, p90 {np.percentile(rescue_ms, 90):.0f} ms "
        f"(solver cached; {args.repeat} runs per scene)"
    )


if __name__ == "__main__":
    main()
