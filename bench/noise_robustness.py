"""Planning under pixel noise: how many (scene, seed) requests plan, and the residuals.

    python bench/noise_robustness.py [--sigma 0.5 1.0] [--seeds 5]

Gaussian noise of standard deviation sigma (pixels) is added to both images of every shipped
scene (seeded); prints, per sigma, the outcome counts and the median / max reconstruction
residual of the plans.
"""

from __future__ import annotations

import argparse
import collections

import numpy as np

from vsplan import scenes
from vsplan.planner import PlanningError, plan


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sigma", type=float, nargs="+", default=[0.5, 1.0])
    ap.add_argument("--seeds", type=int, default=5)
    args = ap.parse_args()
    for sigma in args.sigma:
        outcomes: collections.Counter[str] = collections.Counter()
        residuals = []
        for name in scenes.names():
            scene = scenes.load(name)
            for seed in range(args.seeds):
                rng = np.random.default_rng(seed)
                req = scenes.planner_view(scene)
                for key in ("initial", "desired"):
                    pts = np.array(scene[key])
                    req[key] = (pts + rng.normal(0.0, sigma, pts.shape)).tolist()
                try:
                    residuals.append(plan(req).reconstruction.residual_px)
                    outcomes["ok"] += 1
                except PlanningError as exc:
                    outcomes[f"{exc.code}/{exc.details.get('reason', '-')}"] += 1
        total = sum(outcomes.values())
        print(
            f"sigma={sigma:g} px: {outcomes['ok']}/{total} planned; "
            f"{dict(outcomes)}; residual median {np.median(residuals):.3f} px, "
            f"max {np.max(residuals):.3f} px"
        )


if __name__ == "__main__":
    main()
