"""How far a plan made with wrong intrinsics is from any image of the true target.

    python bench/reference_consistency.py [--calibration-error 0.05] [--noise 0.5]
                                          [--seeds 1] [--scenes NAME ...] [--every 1]
                                          [--gain 4] [--refine] [--evaluate-seeding]
                                          [--open-loop] [--no-integral]

With a calibration error (and pixel noise on the two images the planner gets) the planner
reconstructs a distorted target, and its image trajectories ``s*(t)`` are not exactly
reproducible by any motion of the true camera.  For every ``every``-th planned sample this
fits the pose of the true target (true intrinsics, warm-started along the path) to
``s*(t_k)`` in two senses and reports the largest value over the samples:

- ``lsq``: the largest per-mark residual of the least-squares pose -- what a
  pseudo-inverse image-based law (the tracker, classical IBVS) approaches at rest,
  exactly so only with the true intrinsics and depths in its ``L``;
- ``minimax``: ``min over poses of max over marks`` (searched locally where ``lsq``
  exceeds 4 px, else the ``lsq`` value; the value a pose reaches): an upper estimate of
  the lower bound of the max tracking error of any controller

(``vsplan.control.experiments.reference_consistency``), next to the tracker's measured
maximum in the simulation with the same perturbation (closed loop unless ``--open-loop``;
its integral action off with ``--no-integral``).  With
``--evaluate-seeding`` the perturbation of each scene is seeded as ``vsplan evaluate`` seeds
it (``scene_seed(seed, name)``), so the bound is that of the evaluation's run.
"""

from __future__ import annotations

import argparse

from vsplan.control.experiments.evaluation import scene_seed
from vsplan.control.experiments.reference_consistency import reference_consistency
from vsplan.control.laws.tracking_law import Gain
from vsplan.control.robot.robot import load_ur5
from vsplan.control.robot.servoing import Perturbation, SceneTruth, simulate_scene
from vsplan.control.robot.simulation import SimulationSettings
from vsplan.scenes import load, names


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--calibration-error", type=float, default=0.05)
    ap.add_argument("--noise", type=float, default=0.5, help="pixels (σ)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1])
    ap.add_argument("--scenes", nargs="+", default=None, help="default: the shipped ones")
    ap.add_argument("--every", type=int, default=1)
    ap.add_argument("--gain", type=float, default=4.0, help="the tracker's λ (1/s)")
    ap.add_argument("--refine", action="store_true", help="plan with the NLP refinement")
    ap.add_argument(
        "--evaluate-seeding", action="store_true", help="seed each scene as vsplan evaluate does"
    )
    ap.add_argument("--open-loop", action="store_true", help="track with the §5 law alone")
    ap.add_argument(
        "--no-integral",
        action="store_true",
        help="closed loop with the proportional law (no integral action)",
    )
    args = ap.parse_args()
    robot = load_ur5()
    print(
        f"calibration error {args.calibration_error:g}, noise {args.noise:g} px, "
        f"seeds {args.seeds}, λ {args.gain:g}{', refined plans' if args.refine else ''}"
    )
    print(f"{'scene':16s} {'seed':>4s} {'lsq px':>7s} {'minimax px':>10s} {'tracker px':>10s}")
    over = []
    for name in args.scenes or names():
        scene = load(name)
        truth = SceneTruth.from_scene(scene)
        for seed in args.seeds:
            pert = Perturbation(
                noise_px=args.noise,
                calibration_error=args.calibration_error,
                seed=scene_seed(seed, name) if args.evaluate_seeding else seed,
            )
            run = simulate_scene(
                scene,
                robot=robot,
                perturbation=pert,
                settings=SimulationSettings(converge_px=1.5),
                gain=Gain(lam0=args.gain),
                closed_loop=not args.open_loop,
                integral=0.0 if args.no_integral else None,
                plan_options={"refine": True} if args.refine else None,
            )
            bound = reference_consistency(
                truth.camera,
                truth.points,
                run.plan.features,
                truth.initial.rotation,
                truth.initial.translation,
                every=args.every,
            )
            lsq, mm = bound.lsq_px, bound.minimax_px
            tracked = run.episode.metrics.max_tracking_error_px
            over.append((tracked >= 5.0, lsq >= 5.0, mm >= 5.0))
            print(f"{name:16s} {seed:4d} {lsq:7.2f} {mm:10.2f} {tracked:10.2f}", flush=True)
    t, lq, m = (sum(col) for col in zip(*over, strict=True))
    print(
        f"runs {len(over)}: tracker >= 5 px in {t}; least-squares bound >= 5 px in {lq}; "
        f"minimax bound >= 5 px in {m}"
    )


if __name__ == "__main__":
    main()
