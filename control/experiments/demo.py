"""The paper's experiment (§6, Figs. 5-7) on the shipped ``paper-like`` scene.

Three plans, each then tracked on the simulated UR5:

- (a) no repulsive potential (``visibility.enabled = false``, no occlusion constraint):
  the straight Cartesian path, whose image trajectories leave the image (Fig. 5);
- (b) the visibility barrier only: the marks stay in view but mark 7 crosses face P1
  (Fig. 6; the paper's caption of Fig. 6 says which potential is off);
- (c) both barriers (Fig. 7): in view and not occluded, then followed, with the image
  errors, the tracking errors and the camera velocities.

The executed motions are checked against the scene's occlusion constraint in every case.
Writes ``fig5.png``, ``fig6.png``, ``fig7.png``, one ``episode-<case>.png`` per case,
``summary.md`` and ``summary.json`` into the output folder.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from vsplan.control.robot.robot import load_ur5
from vsplan.control.robot.servoing import EpisodePlan, Perturbation, SceneRun, simulate_scene
from vsplan.control.robot.simulation import SimulationSettings, converge_threshold
from vsplan.planner.barriers import (
    OcclusionConstraint,
    border_clearances,
    occlusion_distances,
)
from vsplan.planner.camera import Camera

#: (case, label, plan options) of the three plans.
CASES: tuple[tuple[str, str, dict[str, Any]], ...] = (
    ("a", "no repulsive potential", {"visibility": {"enabled": False}, "occlusions": []}),
    ("b", "visibility barrier only", {"occlusions": []}),
    ("c", "visibility and occlusion barriers", {}),
)


def _planned(run: SceneRun) -> EpisodePlan:
    """The plan of a run of the planned controller (every case of the demo)."""
    if run.plan is None:
        raise ValueError("a run of the planned controller has a plan")
    return run.plan


def _planned_occlusion(plan: EpisodePlan, constraints: list[OcclusionConstraint]) -> np.ndarray:
    """(N, K) occlusion distances of the plan's samples, pixels."""
    return occlusion_distances(plan.features, constraints)


def run_demo(
    out: str | Path,
    *,
    server: str | None = None,
    scene_name: str = "paper-like",
    perturbation: Perturbation | None = None,
    progress: TextIO = sys.stderr,
) -> list[dict[str, Any]]:
    """Run the three cases, write the figures and the summary into ``out``; returns the
    summary rows.  perturbation: pixel noise and calibration errors (default none)."""
    from vsplan.scenes import load

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    scene = load(scene_name)
    camera = Camera.from_dict(scene["camera"])
    constraints = _constraints(scene)
    robot = load_ur5()
    noise = perturbation.noise_px if perturbation else 0.0
    settings = SimulationSettings(converge_px=converge_threshold(noise))
    runs: dict[str, SceneRun] = {}
    rows = []
    for key, label, options in CASES:
        t0 = time.perf_counter()
        print(f"[{key}] {label}: planning and tracking ...", file=progress, flush=True)
        # the paper's experiment: its tracking law alone (no safety filter in the loop)
        runs[key] = run = simulate_scene(
            scene,
            server=server,
            plan_options=options,
            robot=robot,
            perturbation=perturbation or Perturbation(),
            settings=settings,
            closed_loop=False,
        )
        row = _case_row(key, label, run, camera, constraints)
        rows.append(row)
        print(
            f"[{key}] done in {time.perf_counter() - t0:.1f} s: {row['outcome']}, planned "
            f"min border {row['planned_min_border_px']:.1f} px, planned min occlusion "
            f"{row['planned_min_occlusion_px']} px",
            file=progress,
            flush=True,
        )
        _episode_figure(out, key, label, run, camera, constraints, perturbation or Perturbation())
    print("writing figures ...", file=progress, flush=True)
    _fig5(out / "fig5.png", scene, camera, _planned(runs["a"]), constraints)
    _fig6(out / "fig6.png", scene, camera, _planned(runs["b"]), constraints)
    _fig7(out / "fig7.png", camera, runs["c"], constraints)
    (out / "summary.json").write_text(json.dumps(rows, indent=2))
    table = summary_table(rows)
    (out / "summary.md").write_text(table + "\n")
    return rows


def _constraints(scene: dict[str, Any]) -> list[OcclusionConstraint]:
    """The scene's occlusion constraints."""
    return [
        OcclusionConstraint(
            int(o["point"]), tuple(int(i) for i in o["polygon"]), float(o["min_distance"])
        )
        for o in scene["occlusions"]
    ]


def _case_row(
    key: str,
    label: str,
    run: SceneRun,
    camera: Camera,
    constraints: list[OcclusionConstraint],
) -> dict[str, Any]:
    """The summary row of one case: the plan's clearances and the episode's metrics."""
    plan, m = _planned(run), run.episode.metrics
    planned_occ = _planned_occlusion(plan, constraints)
    f = plan.features
    return {
        "case": key,
        "barriers": label,
        "planned_min_border_px": float(border_clearances(f, camera.width, camera.height).min()),
        "planned_min_occlusion_px": [float(v) for v in planned_occ.min(axis=0)],
        "outcome": m.outcome,
        "converged": m.converged,
        "final_error_px": m.final_error_px,
        "max_tracking_error_px": m.max_tracking_error_px,
        "min_border_px": m.min_border_px,
        "min_occlusion_px": list(m.min_occlusion_px),
        "camera_path_ratio": m.camera_path_ratio,
        "duration_s": m.duration_s,
    }


def _episode_figure(
    out: Path,
    key: str,
    label: str,
    run: SceneRun,
    camera: Camera,
    constraints: list[OcclusionConstraint],
    perturbation: Perturbation,
) -> None:
    """``episode-<key>.png``: the episode of one case against its plan."""
    from . import figures

    figures.episode_figure(
        out / f"episode-{key}.png",
        camera,
        run.episode,
        _planned(run).features,
        [c.min_distance for c in constraints],
        figures.episode_title(f"({key}) paper-like", label, run.episode, perturbation.describe()),
    )


def _fig5(
    path: Path,
    scene: dict[str, Any],
    camera: Camera,
    a: EpisodePlan,
    constraints: list[OcclusionConstraint],
) -> None:
    """Fig. 5: the initial and desired images with the faces and the occlusion
    constraints, the planned trajectories without repulsive potential (case a)."""
    import matplotlib.pyplot as plt

    from . import figures

    initial, desired = np.asarray(scene["initial"]), np.asarray(scene["desired"])
    faces = scene.get("faces")
    occ = [(c.point, list(c.polygon)) for c in constraints]
    fig, ax = plt.subplots(1, 3, figsize=(16, 5))
    figures.plot_image(ax[0], camera, initial, "(a) initial image", faces, occlusions=occ)
    figures.plot_image(ax[1], camera, desired, "(b) desired image", faces, occlusions=occ)
    figures.plot_trajectories(
        ax[2], camera, a.features, "(c) planned trajectories, no repulsive potential"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _fig6(
    path: Path,
    scene: dict[str, Any],
    camera: Camera,
    b: EpisodePlan,
    constraints: list[OcclusionConstraint],
) -> None:
    """Fig. 6: the visibility barrier only (case b): in view, but the occlusion constraint
    is broken -- the planned image where the first constraint's distance is smallest."""
    import matplotlib.pyplot as plt

    from . import figures

    j, poly = _first_constraint(constraints)
    fig, ax = plt.subplots(1, 3, figsize=(16, 5))
    figures.plot_trajectories(
        ax[0], camera, b.features, "(a) planned trajectories, visibility barrier only"
    )
    k = int(np.argmin(_planned_occlusion(b, constraints)[:, 0])) if constraints else 0
    figures.plot_image(
        ax[1],
        camera,
        b.features[k],
        f"(b) planned image at t = {b.times[k]:.2f} s: mark {j} vs polygon {poly}",
        scene.get("faces"),
        highlight=[j] if constraints else [],
    )
    if constraints:
        figures.plot_occlusion_distance(
            ax[2],
            b.times,
            _planned_occlusion(b, constraints)[:, 0],
            constraints[0].min_distance,
            f"(c) distance of mark {j} to polygon {poly}",
        )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _fig7(
    path: Path, camera: Camera, run: SceneRun, constraints: list[OcclusionConstraint]
) -> None:
    """Fig. 7: both barriers (case c), planned and tracked: the trajectories, the first
    constraint's distance, the image errors, the tracking errors, the camera velocities."""
    import matplotlib.pyplot as plt

    from . import figures

    c, e = _planned(run), run.episode
    j, poly = _first_constraint(constraints)
    fig, ax = plt.subplots(2, 3, figsize=(16, 9))
    figures.plot_trajectories(ax[0, 0], camera, c.features, "(a) planned trajectories")
    figures.plot_trajectories(
        ax[0, 1], camera, e.features, "(b) followed trajectories", desired=e.desired
    )
    if constraints:
        figures.plot_occlusion_distance(
            ax[0, 2],
            c.times,
            _planned_occlusion(c, constraints)[:, 0],
            constraints[0].min_distance,
            f"(c) distance of mark {j} to polygon {poly}",
            label="planned",
            style={"lw": 4.0, "alpha": 0.35, "color": "tab:blue"},
        )
        ax[0, 2].plot(e.times, e.occlusion_px[:, 0], lw=1.0, color="k", label="executed")
        ax[0, 2].legend(fontsize=7)
    figures.plot_errors(
        ax[1, 0], e.times, e.features - e.desired, "(d) errors in image point coordinates"
    )
    figures.plot_errors(ax[1, 1], e.times, e.features - e.reference, "(e) tracking errors")
    figures.plot_velocities(ax[1, 2], e.times, e.twists, "(f) camera velocities")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _first_constraint(constraints: list[OcclusionConstraint]) -> tuple[int, list[int]]:
    """The mark and the polygon of the first constraint (the figures show it); ``0, []``
    without one."""
    if not constraints:
        return 0, []
    return constraints[0].point, list(constraints[0].polygon)


def summary_table(rows: list[dict[str, Any]]) -> str:
    """The demo's summary as a Markdown table."""
    head = (
        "| case | barriers | planned min border px | planned min occlusion px | "
        "executed | final error px | max tracking px | min border px | "
        "min occlusion px | path ratio |"
    )
    lines = [head, "|" + "---|" * 10]
    for r in rows:
        lines.append(
            f"| ({r['case']}) | {r['barriers']} | {r['planned_min_border_px']:.1f} | "
            f"{', '.join(f'{v:.1f}' for v in r['planned_min_occlusion_px'])} | "
            f"{r['outcome']} | {r['final_error_px']:.2f} | {r['max_tracking_error_px']:.2f} | "
            f"{r['min_border_px']:.1f} | "
            f"{', '.join(f'{v:.1f}' for v in r['min_occlusion_px'])} | "
            f"{r['camera_path_ratio']:.2f} |"
        )
    return "\n".join(lines)
