"""Evaluation of the planner + tracker against the baselines users would otherwise pick, on
many scenes (``vsplan evaluate``).

Methods (the same robot, gain and Cartesian speed limits for all; ``docs/control.md``):

| method | what |
|---|---|
| ``straight_line`` | the straight camera path (as PBVS): the planner without barriers, tracked |
| ``ibvs_current`` | classical IBVS, ``L`` at the current features, depths of the goal |
| ``ibvs_desired`` | classical IBVS, ``L`` at the desired features |
| ``planner_pf`` | the planner, potential field only (``rescue: false``), tracked |
| ``planner_rescue`` | the planner with the NLP rescue (the default), tracked |
| ``planner_refine`` | the planner with ``refine: true`` (and rescue), tracked |
| ``planner_closed_loop`` | rescue + closed loop (safety filter, integral, new image at rest) |

Every method but ``planner_closed_loop`` runs open loop (``closed_loop=False``: the
paper's law alone, or classical IBVS).  Every method of a scene starts from the same robot
set-up (``servoing.scene_placement``: placed once, from the scene's noise-free plan).

A run *succeeds* when it converged (final error below ``converge_px`` = 0.5 + 2σ px), kept
every mark in the image and every occlusion distance at least ζ along the whole executed
motion (checked every millisecond).  A plan, or a robot set-up, that fails counts as a
failure of its method: ``outcome`` ``no_plan`` (``error`` "no plan: ...") or
``no_placement`` (``error`` "placement: ..."); ``error`` otherwise.  The "in view" and
"occlusion-free" counts are of the executed motions, which stop at the first lost or
hidden mark.

:func:`evaluate_scene` is a pure function of its arguments (a scene dict, a method, the
perturbation): :func:`evaluate` maps it over ``concurrent.futures`` processes, and the same
function maps unchanged onto a distributed engine, e.g. with Dask
``client.map(evaluate_scene, scenes, methods)`` or Ray
``ray.get([ray.remote(evaluate_scene).remote(s, m) for s, m in tasks])``.  (The only state a
process keeps is a cache of the robot set-ups of the scenes it has seen: the same rows.)
"""

from __future__ import annotations

import json
import math
import sys
import time
import zlib
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

METHODS = (
    "straight_line",
    "ibvs_current",
    "ibvs_desired",
    "planner_pf",
    "planner_rescue",
    "planner_refine",
    "planner_closed_loop",
)
_SPEC: dict[str, dict[str, Any]] = {
    "straight_line": {
        "controller": "planned",
        "plan_options": {"visibility": {"enabled": False}, "occlusions": []},
    },
    "ibvs_current": {"controller": "classical", "interaction": "current"},
    "ibvs_desired": {"controller": "classical", "interaction": "desired"},
    "planner_pf": {"controller": "planned", "plan_options": {"rescue": False}},
    "planner_rescue": {"controller": "planned", "plan_options": {}},
    "planner_refine": {"controller": "planned", "plan_options": {"refine": True}},
    "planner_closed_loop": {"controller": "planned", "plan_options": {}, "closed_loop": True},
}
#: The ``outcome`` of a row whose episode did not run.
NO_PLAN, NO_PLACEMENT, ERROR = "no_plan", "no_placement", "error"


@lru_cache(maxsize=1)
def _robot():
    from .robot import load_ur5

    return load_ur5()  # built once per process (Pinocchio's Model), a fresh Data per episode


def scene_seed(seed: int, name: str) -> int:
    """The perturbation seed of one scene: the same for every method on that scene (a
    paired comparison), different from scene to scene (noise and calibration-error signs
    are not one fixed bias over the whole evaluation)."""
    return int(np.random.SeedSequence([seed, zlib.crc32(name.encode())]).generate_state(1)[0])


def evaluate_scene(
    scene: dict[str, Any],
    method: str,
    noise_px: float = 0.0,
    calibration_error: float = 0.0,
    seed: int = 0,
    occlusion_margin_px: float = 0.0,
) -> dict[str, Any]:
    """One scene with one method: a JSON-ready row (``success``, ``outcome``, the episode's
    metrics, ``plan_ms``, ``plan_method``, ``error``).  The perturbation is seeded by
    :func:`scene_seed`.  occlusion_margin_px: the planner methods plan with every ζ raised
    by this much (room for the tracking error); success is still judged on the scene's ζ.
    A scene that cannot be simulated is a row with ``error``."""
    from vsplan.client import PlannerError
    from vsplan.planner.errors import PlanningError

    from .robot import RobotError
    from .servoing import Perturbation, PlacementFailed, SceneError, simulate_scene
    from .simulation import SimulationSettings, converge_threshold

    if method not in _SPEC:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    spec = _SPEC[method]
    zetas = [float(o["min_distance"]) for o in scene.get("occlusions", ())]
    options = dict(spec.get("plan_options") or {})
    if occlusion_margin_px and spec["controller"] == "planned" and "occlusions" not in options:
        options["occlusions"] = [
            dict(o, min_distance=float(o["min_distance"]) + occlusion_margin_px)
            for o in scene.get("occlusions", ())
        ]
    row: dict[str, Any] = {
        "scene": scene.get("name", "?"),
        "method": method,
        "kind": _kind(scene),
        "success": False,
        "outcome": ERROR,
        "error": None,
        "plan_ms": None,
        "plan_method": None,
    }
    t0 = time.perf_counter()
    try:
        run = simulate_scene(
            scene,
            controller=spec["controller"],
            robot=_robot(),
            interaction=spec.get("interaction", "desired"),
            plan_options=options,
            closed_loop=bool(spec.get("closed_loop", False)),
            perturbation=Perturbation(
                noise_px=noise_px,
                calibration_error=calibration_error,
                seed=scene_seed(seed, str(row["scene"])),
            ),
            settings=SimulationSettings(converge_px=converge_threshold(noise_px)),
        )
    except PlannerError as exc:
        row["outcome"] = NO_PLAN
        row["error"] = f"no plan: {getattr(exc, 'code', 'error')}: {exc}"[:300]
        row["wall_s"] = time.perf_counter() - t0
        return row
    except PlacementFailed as exc:
        row["outcome"] = NO_PLACEMENT
        row["error"] = f"placement: {exc}"[:300]
        row["wall_s"] = time.perf_counter() - t0
        return row
    except RobotError as exc:
        row["error"] = f"robot: {exc}"[:300]
        row["wall_s"] = time.perf_counter() - t0
        return row
    except (SceneError, PlanningError, ValueError, KeyError, TypeError) as exc:
        row["error"] = f"scene: {type(exc).__name__}: {exc}"[:300]
        row["wall_s"] = time.perf_counter() - t0
        return row
    m = {k: v for k, v in run.episode.metrics.items() if k != "wall_s"}
    row.update(m)
    row["wall_s"] = time.perf_counter() - t0
    if run.plan is not None:
        row["plan_ms"] = float(run.plan.diagnostics["planning_ms"])
        row["plan_method"] = run.plan.method
    in_view = m["min_border_px"] >= 0.0
    occ_free = all(d >= z for d, z in zip(m["min_occlusion_px"], zetas, strict=True))
    row["in_view"], row["occlusion_free"] = bool(in_view), bool(occ_free)
    row["success"] = bool(m["converged"] and in_view and occ_free)
    return row


def _kind(scene: dict[str, Any]) -> str:
    gen = (scene.get("truth") or {}).get("generator") or {}
    if "kind" in gen:
        return str(gen["kind"])
    return str(scene.get("name", "?")).split("-")[0]


def _task(args: tuple[str, str, float, float, int, float]) -> dict[str, Any]:
    path, method, noise, cal, seed, margin = args
    try:
        scene = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        return {
            "scene": Path(path).stem,
            "method": method,
            "kind": "?",
            "success": False,
            "outcome": ERROR,
            "error": f"unreadable: {exc}"[:300],
            "plan_ms": None,
            "plan_method": None,
        }
    return evaluate_scene(scene, method, noise, cal, seed, margin)


def is_scene_file(path: str | Path) -> bool:
    """A JSON file with the ground truth of a scene (``points``, ``initial_pose``) -- what
    :func:`evaluate` runs; other JSON files in a folder (reports...) are skipped."""
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return True  # reported as unreadable, not silently skipped
    return isinstance(doc, dict) and "points" in doc and "initial_pose" in doc


def evaluate(
    paths: Sequence[str | Path],
    methods: Sequence[str] = METHODS,
    *,
    jobs: int = 2,
    noise_px: float = 0.0,
    calibration_error: float = 0.0,
    seed: int = 0,
    occlusion_margin_px: float = 0.0,
    progress: Callable[[int, int, dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """Every scene file x every method, on ``jobs`` processes (1: in this process).
    Rows come back in the order of ``paths`` x ``methods`` whatever the completion order,
    so a report is reproducible."""
    for m in methods:
        if m not in _SPEC:
            raise ValueError(f"unknown method {m!r} (methods: {', '.join(METHODS)})")
    tasks = [
        (str(p), m, noise_px, calibration_error, seed, occlusion_margin_px)
        for p in paths
        for m in methods
    ]
    rows: list[dict[str, Any] | None] = [None] * len(tasks)
    if jobs <= 1:
        for i, t in enumerate(tasks):
            rows[i] = _task(t)
            if progress:
                progress(i + 1, len(tasks), rows[i])
    else:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            futures = {pool.submit(_task, t): i for i, t in enumerate(tasks)}
            for done, fut in enumerate(as_completed(futures), start=1):
                rows[futures[fut]] = fut.result()
                if progress:
                    progress(done, len(tasks), rows[futures[fut]])
    return [r for r in rows if r is not None]


def progress_bar(stream: Any = sys.stderr) -> Callable[[int, int, dict[str, Any]], None]:
    """A one-line text progress bar for :func:`evaluate`."""
    t0 = time.perf_counter()

    def show(done: int, total: int, row: dict[str, Any]) -> None:
        width = 30
        filled = int(width * done / total)
        eta = (time.perf_counter() - t0) / done * (total - done)
        stream.write(
            f"\r[{'#' * filled}{'.' * (width - filled)}] {done}/{total} "
            f"eta {eta:4.0f} s  {row['scene'][:22]:22s} {row['method']:15s}"
        )
        if done == total:
            stream.write("\n")
        stream.flush()

    return show


def _pct(values: Iterable[float], q: float) -> float:
    v = [x for x in values if x is not None and math.isfinite(x)]
    return float(np.percentile(v, q)) if v else float("nan")


def _no_placement(row: dict[str, Any]) -> bool:
    return str(row.get("error") or "").startswith("placement:")


def summarise(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """One summary per (kind, method), then per method over all kinds.  ``no_placement``:
    runs without a robot set-up; ``no_plan``: every other run that did not run (no plan,
    or an unusable scene)."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["kind"], r["method"]), []).append(r)
        groups.setdefault(("all", r["method"]), []).append(r)
    out = []
    order = {m: i for i, m in enumerate(METHODS)}
    for (kind, method), rs in sorted(
        groups.items(), key=lambda kv: (kv[0][0] == "all", kv[0][0], order.get(kv[0][1], 99))
    ):
        ran = [r for r in rs if r["error"] is None]
        ok = [r for r in rs if r["success"]]
        ratio = [r["camera_path_ratio"] for r in ok]
        track = [
            r["max_tracking_error_px"] for r in ran if r.get("max_tracking_error_px") is not None
        ]
        plan_ms = [r["plan_ms"] for r in rs if r["plan_ms"] is not None]
        no_placement = sum(_no_placement(r) for r in rs)
        out.append(
            {
                "kind": kind,
                "method": method,
                "scenes": len(rs),
                "success": len(ok),
                "success_rate": len(ok) / len(rs),
                "converged": sum(bool(r.get("converged")) for r in ran),
                "in_view": sum(bool(r.get("in_view")) for r in ran),
                "occlusion_free": sum(bool(r.get("occlusion_free")) for r in ran),
                "no_plan": len(rs) - len(ran) - no_placement,
                "no_placement": no_placement,
                "path_ratio_median": _pct(ratio, 50),
                "path_ratio_p90": _pct(ratio, 90),
                "path_ratio_max": max(ratio) if ratio else float("nan"),
                "tracking_median_px": _pct(track, 50),
                "tracking_max_px": _pct(track, 100),
                "plan_ms_p50": _pct(plan_ms, 50),
                "plan_ms_p90": _pct(plan_ms, 90),
            }
        )
    return out


def report_markdown(summary: Sequence[dict[str, Any]], header: str = "") -> str:
    """The evaluation's Markdown table (one row per kind x method)."""

    def f(x: float, fmt: str = ".2f") -> str:
        return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, fmt)

    lines = [header] if header else []
    lines += [
        "| scenes | method | success | converged | in view | occlusion-free | no plan | "
        "no placement | path ratio median / p90 / max | max tracking px median / max | "
        "planning ms p50 / p90 |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for s in summary:
        n = s["scenes"]
        lines.append(
            f"| {s['kind']} ({n}) | {s['method']} | {s['success']}/{n} "
            f"({100 * s['success_rate']:.1f} %) | {s['converged']} | {s['in_view']} | "
            f"{s['occlusion_free']} | {s['no_plan']} | {s.get('no_placement', 0)} | "
            f"{f(s['path_ratio_median'])} / "
            f"{f(s['path_ratio_p90'])} / {f(s['path_ratio_max'])} | "
            f"{f(s['tracking_median_px'])} / {f(s['tracking_max_px'])} | "
            f"{f(s['plan_ms_p50'], '.1f')} / {f(s['plan_ms_p90'], '.1f')} |"
        )
    lines.append("")
    lines.append(
        "success: converged, every mark in the image and every occlusion distance "
        ">= ζ along the executed motion; path ratio over the successful runs; "
        "tracking error for the planned methods."
    )
    return "\n".join(lines)
