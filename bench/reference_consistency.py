"""How far a plan made with wrong intrinsics is from any image of the true target.

    python bench/reference_consistency.py [--calibration-error 0.05] [--noise 0.5]
                                          [--seeds 1] [--scenes NAME ...] [--every 1]

With a calibration error (and pixel noise on the two images the planner gets) the planner
reconstructs a distorted target, and its image trajectories ``s*(t)`` are not exactly
reproducible by any motion of the true camera.  For every ``every``-th planned sample this
fits the pose of the true target (true intrinsics, warm-started along the path) to
``s*(t_k)`` in two senses and reports the largest value over the samples:

- ``lsq``: the largest per-mark residual of the least-squares pose (scipy
  ``least_squares``) -- what a least-squares image-based law (the tracker, classical IBVS)
  at best settles to, were it to know the true intrinsics and depths;
- ``minimax``: ``min over poses of max over marks |π(pose) - s*(t_k)|`` (epigraph form,
  SLSQP from the least-squares pose, on the samples where ``lsq`` exceeds 4 px, else the
  ``lsq`` value): a lower bound of the max tracking error of *any* controller.

next to the tracker's measured maximum in the simulation with the same perturbation.
"""

from __future__ import annotations

import argparse

import numpy as np
from scipy.optimize import least_squares, minimize
from scipy.spatial.transform import Rotation

from vsplan.control.robot import load_ur5
from vsplan.control.servoing import Perturbation, SceneTruth, simulate_scene
from vsplan.control.simulation import SimulationSettings
from vsplan.scenes import load, names

#: Below this least-squares residual (pixels) the minimax refinement is skipped.
MINIMAX_FROM_PX = 4.0


def best_achievable(truth: SceneTruth, features: np.ndarray, every: int = 1
                    ) -> tuple[float, float]:
    """``(lsq, minimax)`` pixels: the largest over the planned images ``features``
    (N, n, 2) of the per-mark residual of the best true-target pose, least-squares and
    minimax (see the module docstring)."""

    def marks(x: np.ndarray, k: int) -> np.ndarray:
        R = Rotation.from_rotvec(x[:3]).as_matrix()
        px, _ = truth.camera.project((truth.points - x[3:]) @ R)
        return px - features[k]

    x = np.concatenate([Rotation.from_matrix(truth.initial.rotation).as_rotvec(),
                        truth.initial.translation])
    worst_lsq = worst_mm = 0.0
    for k in sorted(set(range(0, len(features), every)) | {len(features) - 1}):
        x = least_squares(lambda x, k=k: marks(x, k).ravel(), x).x
        lsq = float(np.linalg.norm(marks(x, k), axis=1).max())
        mm = lsq
        if lsq > MINIMAX_FROM_PX:
            # min r s.t. |residual_j|^2 <= r^2 for every mark j
            sol = minimize(lambda z: z[6], np.append(x, lsq), method="SLSQP",
                           constraints=[{"type": "ineq", "fun": lambda z, k=k:
                                         z[6] ** 2 - (marks(z[:6], k) ** 2).sum(axis=1)}],
                           options={"maxiter": 500, "ftol": 1e-10})
            achieved = float(np.linalg.norm(marks(sol.x[:6], k), axis=1).max())
            if np.isfinite(achieved):
                mm = min(mm, achieved)  # the pose reached, whatever SLSQP reports
        worst_lsq, worst_mm = max(worst_lsq, lsq), max(worst_mm, mm)
    return worst_lsq, worst_mm


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--calibration-error", type=float, default=0.05)
    ap.add_argument("--noise", type=float, default=0.5, help="pixels (σ)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1])
    ap.add_argument("--scenes", nargs="+", default=None, help="default: the shipped ones")
    ap.add_argument("--every", type=int, default=1)
    args = ap.parse_args()
    robot = load_ur5()
    print(f"calibration error {args.calibration_error:g}, noise {args.noise:g} px, "
          f"seeds {args.seeds}")
    print(f"{'scene':16s} {'seed':>4s} {'lsq px':>7s} {'minimax px':>10s} {'tracker px':>10s}")
    over = []
    for name in args.scenes or names():
        scene = load(name)
        for seed in args.seeds:
            pert = Perturbation(noise_px=args.noise, calibration_error=args.calibration_error,
                                seed=seed)
            run = simulate_scene(scene, robot=robot, perturbation=pert,
                                 settings=SimulationSettings(converge_px=1.5))
            lsq, mm = best_achievable(SceneTruth.from_scene(scene), run.plan.features,
                                      args.every)
            tracked = run.episode.metrics["max_tracking_error_px"]
            over.append((tracked >= 5.0, lsq >= 5.0, mm >= 5.0))
            print(f"{name:16s} {seed:4d} {lsq:7.2f} {mm:10.2f} {tracked:10.2f}", flush=True)
    t, lq, m = (sum(col) for col in zip(*over, strict=True))
    print(f"runs {len(over)}: tracker >= 5 px in {t}; least-squares bound >= 5 px in {lq}; "
          f"minimax bound >= 5 px in {m}")


if __name__ == "__main__":
    main()
