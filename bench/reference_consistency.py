"""How far a plan made with wrong intrinsics is from any image of the true target.

    python bench/reference_consistency.py [--calibration-error 0.05] [--seed 1] [--every 5]

With a calibration error the planner reconstructs a distorted target, and its image
trajectories ``s*(t)`` are not exactly reproducible by any motion of the true camera.  For
every ``every``-th planned sample this fits the pose of the true target (true intrinsics,
scipy ``least_squares`` warm-started along the path) to ``s*(t_k)`` and reports the largest
per-mark residual: a lower bound (in the least-squares sense) of the tracking error any
controller can reach, next to the tracker's measured maximum (no noise).
"""

from __future__ import annotations

import argparse

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from vsplan.control.robot import load_ur5
from vsplan.control.servoing import Perturbation, SceneTruth, simulate_scene
from vsplan.control.simulation import SimulationSettings
from vsplan.scenes import load, names


def best_achievable(truth: SceneTruth, features: np.ndarray, every: int) -> float:
    """Largest per-mark residual (pixels) of the best true-target pose fitted to the
    planned images ``features`` (N, n, 2)."""
    x = np.concatenate([Rotation.from_matrix(truth.initial.rotation).as_rotvec(),
                        truth.initial.translation])
    worst = 0.0
    for k in list(range(0, len(features), every)) + [len(features) - 1]:
        def residual(x, k=k):
            R = Rotation.from_rotvec(x[:3]).as_matrix()
            px, _ = truth.camera.project((truth.points - x[3:]) @ R)
            return (px - features[k]).ravel()

        sol = least_squares(residual, x)
        x = sol.x
        worst = max(worst, float(np.linalg.norm(sol.fun.reshape(-1, 2), axis=1).max()))
    return worst


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--calibration-error", type=float, default=0.05)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--every", type=int, default=5)
    args = ap.parse_args()
    robot = load_ur5()
    print(f"calibration error {args.calibration_error:g}, seed {args.seed}, no noise")
    print(f"{'scene':16s} {'lower bound px':>15s} {'tracker px':>11s}")
    for name in names():
        scene = load(name)
        run = simulate_scene(scene, robot=robot, settings=SimulationSettings(converge_px=1.5),
                             perturbation=Perturbation(calibration_error=args.calibration_error,
                                                       seed=args.seed))
        bound = best_achievable(SceneTruth.from_scene(scene), run.plan.features, args.every)
        print(f"{name:16s} {bound:15.2f} {run.episode.metrics['max_tracking_error_px']:11.2f}",
              flush=True)


if __name__ == "__main__":
    main()
