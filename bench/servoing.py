"""Servoing the shipped scenes on the simulated UR5: the planned tracker against classical
IBVS, and the simulation's speed.

    python bench/servoing.py [--seed 1] [--scenes NAME ...]

Prints, per scene and controller: the outcome, the final and the max tracking error, the
smallest border clearance and occlusion margin (distance - ζ) along the executed motion,
the camera path ratio and the simulation's speed (simulated s per wall s, the episode loop
alone).  Then a summary per controller: how often it converged, kept every mark in view,
respected every occlusion constraint; the median camera path ratio; the median speed.

Controllers: ``planned`` (the §5 law alone, noise-free), ``planned+noise+calib`` (0.5 px
and 5 % calibration error), ``closed`` and ``closed+noise+calib`` (the same with the safety
filter in the loop: the difference of the wall time per vision frame is the filter's cost),
``classical-<L>`` (noise-free point-to-point IBVS with L at the desired features,
the current ones, or their mean; same gain and Cartesian speed limits).
"""

from __future__ import annotations

import argparse
import os
import platform

import numpy as np

from vsplan.control.robot.robot import load_ur5
from vsplan.control.robot.servoing import Perturbation, simulate_scene
from vsplan.control.robot.simulation import SimulationSettings
from vsplan.scenes import load, names

CONTROLLERS = {
    "planned": dict(controller="planned", closed_loop=False),
    "planned+noise+calib": dict(controller="planned", noisy=True, closed_loop=False),
    "closed": dict(controller="planned", closed_loop=True),
    "closed+noise+calib": dict(controller="planned", noisy=True, closed_loop=True),
    "classical-desired": dict(controller="classical", interaction="desired"),
    "classical-current": dict(controller="classical", interaction="current"),
    "classical-mean": dict(controller="classical", interaction="mean"),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--scenes", nargs="*", default=None)
    args = ap.parse_args()
    print(
        f"machine: {platform.machine()} cores={os.cpu_count()} python={platform.python_version()}"
    )
    robot = load_ur5()
    scenes = args.scenes or names()
    results: dict[str, list[dict]] = {k: [] for k in CONTROLLERS}
    print(
        f"{'scene':16s} {'controller':18s} {'outcome':9s} {'final px':>9s} {'track px':>9s} "
        f"{'border px':>9s} {'occ-ζ px':>9s} {'ratio':>6s} {'speed':>6s}"
    )
    for name in scenes:
        scene = load(name)
        zetas = np.array([o["min_distance"] for o in scene["occlusions"]])
        for label, spec in CONTROLLERS.items():
            noisy = spec.get("noisy", False)
            pert = (
                Perturbation(noise_px=0.5, calibration_error=0.05, seed=args.seed)
                if noisy
                else Perturbation(seed=args.seed)
            )
            run = simulate_scene(
                scene,
                controller=spec["controller"],
                robot=robot,
                interaction=spec.get("interaction", "desired"),
                perturbation=pert,
                closed_loop=spec.get("closed_loop", False),
                settings=SimulationSettings(converge_px=1.5 if noisy else 0.5),
            )
            m = run.episode.metrics.to_dict()
            occ = np.array(m["min_occlusion_px"]) - zetas
            m["occlusion_margin_px"] = float(occ.min()) if len(occ) else float("inf")
            m["speed"] = m["duration_s"] / m["wall_s"]
            m["frame_us"] = 1e6 * m["wall_s"] / max(1, len(run.episode.times))
            results[label].append(m)
            print(
                f"{name:16s} {label:18s} {m['outcome']:9s} {m['final_error_px']:9.2f} "
                f"{m['max_tracking_error_px'] or float('nan'):9.2f} "
                f"{m['min_border_px']:9.1f} "
                f"{m['occlusion_margin_px']:9.1f} {m['camera_path_ratio']:6.2f} "
                f"{m['speed']:5.0f}x",
                flush=True,
            )
    print()
    print(
        "| controller | converged | marks kept in view | occlusions respected | "
        "median camera path ratio | max tracking error px (median, max) | "
        "simulation speed (median) | wall per vision frame (median) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    n = len(scenes)
    for label, ms in results.items():
        conv = sum(m["converged"] for m in ms)
        view = sum(m["min_border_px"] >= 0 for m in ms)
        occ = sum(m["occlusion_margin_px"] >= 0 for m in ms)
        ratio = np.median([m["camera_path_ratio"] for m in ms if m["converged"]] or [np.nan])
        track = [m["max_tracking_error_px"] or np.nan for m in ms]
        speed = np.median([m["speed"] for m in ms])
        frame = np.median([m["frame_us"] for m in ms])
        tr = (
            f"{np.median(track):.2f}, {np.max(track):.2f}"
            if not label.startswith("class")
            else "n/a (no reference)"
        )
        print(
            f"| {label} | {conv}/{n} | {view}/{n} | {occ}/{n} | {ratio:.2f} | {tr} | "
            f"{speed:.0f}x real time | {frame:.0f} µs |"
        )
    print("camera path ratio: over the converged episodes only")


if __name__ == "__main__":
    main()
