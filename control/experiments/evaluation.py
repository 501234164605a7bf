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
set-up (``vsplan.control.robot.servoing.scene_placement``: placed once, from the scene's
noise-free plan).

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
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # the simulator (Pinocchio) is imported by the runs, not by this module
    from vsplan.control.robot.simulation import EpisodeMetrics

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


@dataclass(frozen=True)
class EvaluationRow:
    """One scene with one method (:func:`evaluate_scene`).

    scene: its name; method: one of :data:`METHODS`; kind: the scene's generator kind (or
    its name's prefix); success: converged, in view and occlusion-free; outcome: the
    episode's, or :data:`NO_PLAN`, :data:`NO_PLACEMENT`, :data:`ERROR` when it did not
    run; error: why it did not run (None when it ran); plan_ms, plan_method: the plan's
    planning time and method (None without a plan); metrics: the episode's (None when it
    did not run); in_view, occlusion_free: every mark in the image, every occlusion
    distance at least the scene's ζ along the executed motion (None when it did not run);
    wall_s: the row's wall-clock seconds (None for an unreadable scene file)."""

    scene: str
    method: str
    kind: str
    success: bool = False
    outcome: str = ERROR
    error: str | None = None
    plan_ms: float | None = None
    plan_method: str | None = None
    metrics: EpisodeMetrics | None = None
    in_view: bool | None = None
    occlusion_free: bool | None = None
    wall_s: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """The JSON-ready row of the report (``runs``): the row's fields, then the
        episode's metrics (but its wall time), ``wall_s``, ``in_view`` and
        ``occlusion_free``; the keys of what did not happen are left out."""
        row: dict[str, Any] = {
            "scene": self.scene,
            "method": self.method,
            "kind": self.kind,
            "success": self.success,
            "outcome": self.outcome,
            "error": self.error,
            "plan_ms": self.plan_ms,
            "plan_method": self.plan_method,
        }
        if self.metrics is not None:
            m = self.metrics.to_dict()
            del m["wall_s"], m["outcome"]  # the row's own wall time; its outcome is above
            row.update(m)
        if self.wall_s is not None:
            row["wall_s"] = self.wall_s
        if self.metrics is not None:
            row["in_view"], row["occlusion_free"] = self.in_view, self.occlusion_free
        return row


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
) -> EvaluationRow:
    """One scene with one method: its :class:`EvaluationRow` (``to_dict()``: the JSON-ready
    row).  The perturbation is seeded by :func:`scene_seed`.  occlusion_margin_px: the
    planner methods plan with every ζ raised by this much (room for the tracking error);
    success is still judged on the scene's ζ.  A scene that cannot be simulated is a row
    with ``error``."""
    from vsplan.control.robot import ur5
    from vsplan.control.robot.robot import RobotError
    from vsplan.control.robot.servoing import (
        Perturbation,
        PlacementFailed,
        PlanRefused,
        SceneError,
        simulate_scene,
    )
    from vsplan.control.robot.simulation import SimulationSettings, converge_threshold
    from vsplan.planner import InvalidInput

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
    head = EvaluationRow(scene=str(scene.get("name", "?")), method=method, kind=_kind(scene))
    t0 = time.perf_counter()

    def failed(outcome: str, error: str) -> EvaluationRow:
        return replace(head, outcome=outcome, error=error[:300], wall_s=time.perf_counter() - t0)

    try:
        run = simulate_scene(
            scene,
            controller=spec["controller"],
            robot=ur5(),
            interaction=spec.get("interaction", "desired"),
            plan_options=options,
            closed_loop=bool(spec.get("closed_loop", False)),
            perturbation=Perturbation(
                noise_px=noise_px,
                calibration_error=calibration_error,
                seed=scene_seed(seed, head.scene),
            ),
            settings=SimulationSettings(converge_px=converge_threshold(noise_px)),
        )
    except PlanRefused as exc:  # "code: message"
        return failed(NO_PLAN, f"no plan: {exc}")
    except PlacementFailed as exc:
        return failed(NO_PLACEMENT, f"placement: {exc}")
    except RobotError as exc:
        return failed(ERROR, f"robot: {exc}")
    except (SceneError, InvalidInput, ValueError, KeyError, TypeError) as exc:
        # InvalidInput: a believed camera beyond the planner's range of cameras
        return failed(ERROR, f"scene: {type(exc).__name__}: {exc}")
    m = run.episode.metrics
    wall_s = time.perf_counter() - t0
    in_view = m.min_border_px >= 0.0
    occ_free = all(d >= z for d, z in zip(m.min_occlusion_px, zetas, strict=True))
    return replace(
        head,
        success=bool(m.converged and in_view and occ_free),
        outcome=m.outcome,
        plan_ms=None if run.plan is None else run.plan.planning_ms,
        plan_method=None if run.plan is None else run.plan.method,
        metrics=m,
        in_view=bool(in_view),
        occlusion_free=bool(occ_free),
        wall_s=wall_s,
    )


def _kind(scene: dict[str, Any]) -> str:
    gen = (scene.get("truth") or {}).get("generator") or {}
    if "kind" in gen:
        return str(gen["kind"])
    return str(scene.get("name", "?")).split("-")[0]


def _load(path: str) -> tuple[dict[str, Any] | None, str]:
    """A scene file's contents, or None and why it cannot be read."""
    try:
        return json.loads(Path(path).read_text()), ""
    except (OSError, ValueError) as exc:
        return None, f"unreadable: {exc}"


def _task(args: tuple[str, str, float, float, int, float]) -> EvaluationRow:
    path, method, noise, cal, seed, margin = args
    scene, problem = _load(path)
    if scene is None:
        return EvaluationRow(scene=Path(path).stem, method=method, kind="?", error=problem[:300])
    return evaluate_scene(scene, method, noise, cal, seed, margin)


def is_scene_file(path: str | Path) -> bool:
    """A JSON file with the ground truth of a scene (``points``, ``initial_pose``) -- what
    :func:`evaluate` runs; other JSON files in a folder (reports...) are skipped."""
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return True  # reported as unreadable, not silently skipped
    return isinstance(doc, dict) and "points" in doc and "initial_pose" in doc


#: How long (s) an evaluation on a dask scheduler waits to reach it, and for a worker
#: when it has none (none joined yet, or every one died): then it stops with an error.
DASK_CONNECT_S = 10.0
DASK_NO_WORKER_S = 60.0


class EvaluationError(RuntimeError):
    """The evaluation could not run: the cluster is unreachable or has no worker."""


def evaluate(
    paths: Sequence[str | Path],
    methods: Sequence[str] = METHODS,
    *,
    jobs: int = 2,
    noise_px: float = 0.0,
    calibration_error: float = 0.0,
    seed: int = 0,
    occlusion_margin_px: float = 0.0,
    progress: Callable[[int, int, EvaluationRow], None] | None = None,
    scheduler: str | None = None,
    no_worker_s: float = DASK_NO_WORKER_S,
) -> list[EvaluationRow]:
    """Every scene file x every method, on ``jobs`` processes (1: in this process), or on
    a dask.distributed cluster: ``scheduler="local"`` starts a ``LocalCluster`` of ``jobs``
    single-threaded worker processes, any other value is a scheduler's address
    (``tcp://host:8786``) to connect to.  Each run is the same pure function
    (:func:`evaluate_scene` of the scene's contents, read here, so that the workers need
    no access to the files) whatever runs it.  Rows come back in the order of ``paths`` x
    ``methods`` whatever the completion order, so a report is reproducible.  Raises
    :class:`EvaluationError` when the scheduler cannot be reached, or has had no worker for
    ``no_worker_s`` seconds while runs wait."""
    for m in methods:
        if m not in _SPEC:
            raise ValueError(f"unknown method {m!r} (methods: {', '.join(METHODS)})")
    tasks = [
        (str(p), m, noise_px, calibration_error, seed, occlusion_margin_px)
        for p in paths
        for m in methods
    ]
    rows: list[EvaluationRow | None] = [None] * len(tasks)
    if scheduler is not None:
        for i, row in _on_dask(tasks, scheduler, jobs, no_worker_s):
            rows[i] = row
            if progress:
                progress(sum(r is not None for r in rows), len(tasks), row)
    elif jobs <= 1:
        for i, t in enumerate(tasks):
            rows[i] = row = _task(t)
            if progress:
                progress(i + 1, len(tasks), row)
    else:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            futures = {pool.submit(_task, t): i for i, t in enumerate(tasks)}
            for done, fut in enumerate(as_completed(futures), start=1):
                rows[futures[fut]] = row = fut.result()
                if progress:
                    progress(done, len(tasks), row)
    return [r for r in rows if r is not None]


def _on_dask(
    tasks: list[tuple[str, str, float, float, int, float]],
    scheduler: str,
    jobs: int,
    no_worker_s: float = DASK_NO_WORKER_S,
) -> Iterator[tuple[int, EvaluationRow]]:
    """(index, row) of each task as the cluster finishes it (:func:`evaluate`).  Raises
    :class:`EvaluationError` when the scheduler cannot be reached within
    ``DASK_CONNECT_S`` or has had no worker for ``no_worker_s`` while tasks wait."""
    try:
        from distributed import Client, LocalCluster, wait
    except ImportError:
        raise EvaluationError(
            "--scheduler needs dask.distributed: pip install 'vsplan[cluster]'"
        ) from None
    cluster = None
    if scheduler == "local":
        cluster = LocalCluster(
            n_workers=max(1, jobs), threads_per_worker=1, processes=True, dashboard_address=None
        )
        client = Client(cluster)
    else:
        try:
            client = Client(scheduler, timeout=f"{DASK_CONNECT_S}s")
        except (OSError, TimeoutError) as exc:
            raise EvaluationError(
                f"cannot reach the dask scheduler {scheduler} within {DASK_CONNECT_S:g} s: {exc}"
            ) from None
    try:
        futures = {}
        for i, (path, method, *rest) in enumerate(tasks):
            scene, problem = _load(path)
            if scene is None:
                yield (
                    i,
                    EvaluationRow(
                        scene=Path(path).stem, method=method, kind="?", error=problem[:300]
                    ),
                )
                continue
            fut = client.submit(evaluate_scene, scene, method, *rest, pure=False)
            futures[fut] = i
        pending, alone_since = set(futures), None
        while pending:
            try:
                done, pending = wait(pending, timeout=2.0, return_when="FIRST_COMPLETED")
            except TimeoutError:  # nothing finished within the poll
                done = set()
            for fut in done:
                yield futures[fut], fut.result()
            if done or client.scheduler_info().get("workers"):
                alone_since = None
            elif alone_since is None:
                alone_since = time.monotonic()
            elif time.monotonic() - alone_since > no_worker_s:
                raise EvaluationError(
                    f"the dask scheduler {scheduler} has had no worker for {no_worker_s:g} s "
                    f"({len(pending)} runs waiting): start one with "
                    f"'dask worker {scheduler} --nthreads 1'"
                )
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def progress_bar(stream: Any = sys.stderr) -> Callable[[int, int, EvaluationRow], None]:
    """A one-line text progress bar for :func:`evaluate`."""
    t0 = time.perf_counter()

    def show(done: int, total: int, row: EvaluationRow) -> None:
        width = 30
        filled = int(width * done / total)
        eta = (time.perf_counter() - t0) / done * (total - done)
        stream.write(
            f"\r[{'#' * filled}{'.' * (width - filled)}] {done}/{total} "
            f"eta {eta:4.0f} s  {row.scene[:22]:22s} {row.method:15s}"
        )
        if done == total:
            stream.write("\n")
        stream.flush()

    return show


def _pct(values: Iterable[float], q: float) -> float:
    v = [x for x in values if x is not None and math.isfinite(x)]
    return float(np.percentile(v, q)) if v else float("nan")


def summarise(rows: Sequence[EvaluationRow]) -> list[dict[str, Any]]:
    """One summary per (kind, method), then per method over all kinds.  ``no_placement``:
    runs without a robot set-up; ``no_plan``: every other run that did not run (no plan,
    or an unusable scene)."""
    groups: dict[tuple[str, str], list[EvaluationRow]] = {}
    for r in rows:
        groups.setdefault((r.kind, r.method), []).append(r)
        groups.setdefault(("all", r.method), []).append(r)
    out = []
    order = {m: i for i, m in enumerate(METHODS)}
    for (kind, method), rs in sorted(
        groups.items(), key=lambda kv: (kv[0][0] == "all", kv[0][0], order.get(kv[0][1], 99))
    ):
        ran = [r for r in rs if r.error is None]
        ran_metrics = [r.metrics for r in ran if r.metrics is not None]
        ok = [r.metrics for r in rs if r.success and r.metrics is not None]
        ratio = [m.camera_path_ratio for m in ok]
        track = [
            m.max_tracking_error_px for m in ran_metrics if m.max_tracking_error_px is not None
        ]
        plan_ms = [r.plan_ms for r in rs if r.plan_ms is not None]
        no_placement = sum(r.outcome == NO_PLACEMENT for r in rs)
        out.append(
            {
                "kind": kind,
                "method": method,
                "scenes": len(rs),
                "success": len(ok),
                "success_rate": len(ok) / len(rs),
                "converged": sum(m.converged for m in ran_metrics),
                "in_view": sum(bool(r.in_view) for r in ran),
                "occlusion_free": sum(bool(r.occlusion_free) for r in ran),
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


def report_markdown(
    summary: Sequence[dict[str, Any]],
    header: str = "",
    failures: Sequence[EvaluationRow] = (),
) -> str:
    """The evaluation's Markdown table (one row per kind x method), then each failed run
    of ``failures`` with its reason (:func:`failure_reason`)."""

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
    if failures:
        lines += ["", f"## Failed runs ({len(failures)})", ""]
        lines += ["| scene | method | outcome | why |", "|---|---|---|---|"]
        for r in failures:
            why = failure_reason(r).replace("|", "\\|").replace("\n", " ")
            lines.append(f"| {r.scene} | {r.method} | {r.outcome} | {why} |")
    return "\n".join(lines)


def failure_reason(row: EvaluationRow) -> str:
    """Why a run did not succeed, in one line: its error (no plan, no placement, a bad
    file), or what the episode broke -- not converged (its final error), a mark out of the
    image, an occlusion distance below ζ."""
    if row.error:
        return row.error
    m = row.metrics
    if m is None:
        return row.outcome
    why = []
    if not m.converged:
        why.append(f"{m.outcome}, final error {m.final_error_px:.3g} px")
    if row.in_view is False:
        why.append(f"a mark left the image ({m.min_border_px:.3g} px)")
    if row.occlusion_free is False:
        dist = ", ".join(f"{d:.3g}" for d in m.min_occlusion_px)
        why.append(f"an occlusion distance below its ζ (min {dist} px)")
    return "; ".join(why) or row.outcome
