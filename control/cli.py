"""``vsplan simulate``, ``vsplan demo`` and ``vsplan evaluate``: the client side on the
simulated UR5 -- the command layer over ``robot`` (``simulate``) and ``experiments``
(``demo``, ``evaluate``).

Pinocchio, matplotlib and the planner are imported by the commands, not by this module.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

if TYPE_CHECKING:
    from vsplan.control.experiments.evaluation import EvaluationRow
    from vsplan.control.laws.tracking_law import Gain
    from vsplan.control.robot.servoing import Perturbation, SceneRun
    from vsplan.control.robot.simulation import EpisodeMetrics, SimulationSettings

#: The keys of ``vsplan simulate --json``, in order: the first fourteen fields of
#: ``EpisodeMetrics`` (``tests/test_cli.py`` checks them; the simulator is not imported here).
JSON_KEYS = (
    "converged",
    "final_error_px",
    "max_tracking_error_px",
    "min_border_px",
    "min_occlusion_px",
    "camera_path_ratio",
    "joint_limit_margin_rad",
    "duration_s",
    "wall_s",
    "max_camera_speed",
    "max_camera_acceleration",
    "filter_active_frames",
    "replans",
    "remeasured",
)


class _Simulation(NamedTuple):
    """What ``vsplan simulate`` runs: the scene and the settings read from its options."""

    scene: dict[str, Any]
    perturbation: Perturbation
    settings: SimulationSettings
    gain: Gain
    acceleration: tuple[float, ...] | None


def _cmd_simulate(args: argparse.Namespace) -> int:
    simulation = _simulation_of(args)
    if isinstance(simulation, int):
        return simulation
    run = _run_simulation(args, simulation)
    if isinstance(run, int):
        return run
    m = run.episode.metrics
    name = _one_line(simulation.scene.get("name", args.scene))
    status = 0 if m.converged else 1
    if args.plot and not _write_episode_figure(
        args, simulation.scene, name, run, simulation.perturbation
    ):
        status = 1
    _print_episode(args, name, m)
    return status


def _simulation_of(args: argparse.Namespace) -> _Simulation | int:
    """The scene and the settings of ``vsplan simulate``'s options, or the exit status 2
    (the reason printed) when a file or an option is bad."""
    from vsplan.control.laws.tracking_law import Gain
    from vsplan.control.robot.servoing import Perturbation, SceneError, SceneTruth
    from vsplan.control.robot.simulation import SimulationSettings, converge_threshold

    scene, problem = read_scene(args.scene)
    if scene is None:
        print(f"vsplan simulate: {problem}", file=sys.stderr)
        return 2
    if args.plot and (problem := _unwritable_figure(args.plot)) is not None:
        print(f"vsplan simulate: --plot: {problem}", file=sys.stderr)
        return 2
    converge = args.converge_px if args.converge_px is not None else converge_threshold(args.noise)
    try:
        SceneTruth.from_scene(scene)
        perturbation = Perturbation(
            noise_px=args.noise,
            calibration_error=args.calibration_error,
            depth_error=args.depth_error,
            seed=args.seed,
        )
        acceleration = None if args.max_acceleration is None else tuple(args.max_acceleration)
        settings = SimulationSettings(
            converge_px=converge, latency_frames=int(args.latency), max_acceleration=acceleration
        )
        gain = Gain(args.gain, adaptive=args.adaptive_gain)
        _check_integral(args)
    except SceneError as exc:
        print(f"vsplan simulate: {_one_line(args.scene)}: {_one_line(exc)}", file=sys.stderr)
        return 2
    except (ValueError, KeyError, TypeError, AttributeError, IndexError) as exc:
        print(f"vsplan simulate: {_one_line(exc)}", file=sys.stderr)
        return 2
    return _Simulation(scene, perturbation, settings, gain, acceleration)


def _check_integral(args: argparse.Namespace) -> None:
    """Raise ``ValueError`` when ``--integral`` is given to classical IBVS or is not a
    finite number >= 0."""
    if args.integral is None:
        return
    if args.controller != "planned":
        raise ValueError("--integral is a gain of the planned tracker; classical IBVS has none")
    if not (math.isfinite(args.integral) and args.integral >= 0):
        raise ValueError(f"--integral must be a finite number >= 0, got {args.integral!r}")


def _plan_options(pairs: list[str], refine: bool) -> dict[str, Any]:
    """The planner options of ``--plan-option KEY=VALUE`` (repeatable; VALUE read as JSON,
    else as a string; ``timing.max_speed=[0.2,1]`` sets a nested field) and ``--refine``.
    Raises ``ValueError`` for a pair without ``=`` or an empty key; the planner's
    validator judges the rest."""
    options: dict[str, Any] = {"refine": True} if refine else {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        if not sep or not key.strip() or any(not k for k in key.split(".")):
            raise ValueError(f"--plan-option wants KEY=VALUE (e.g. refine=true), got {pair!r}")
        try:
            value = json.loads(text)
        except ValueError:
            value = text
        *parents, last = key.strip().split(".")
        node = options
        for k in parents:
            child = node.setdefault(k, {})
            if not isinstance(child, dict):
                raise ValueError(f"--plan-option {key}: {k} is not an object")
            node = child
        node[last] = value
    return options


def _run_simulation(args: argparse.Namespace, simulation: _Simulation) -> SceneRun | int:
    """Plan and servo the scene; the run, or the exit status (the reason printed): 1 when
    there is no plan or the robot cannot do it, 2 when the options do not fit the scene."""
    from vsplan.client import PlannerError
    from vsplan.control.robot.robot import RobotError
    from vsplan.control.robot.servoing import PlanRefused, simulate_scene
    from vsplan.planner import InvalidInput

    acceleration = simulation.acceleration
    try:
        options = _plan_options(args.plan_option or [], args.refine)
        if acceleration is not None:
            options.setdefault("timing", {})["max_acceleration"] = list(acceleration)
        return simulate_scene(
            simulation.scene,
            controller=args.controller,
            server=args.server,
            perturbation=simulation.perturbation,
            settings=simulation.settings,
            gain=simulation.gain,
            interaction=args.interaction,
            plan_options=options,
            closed_loop=not args.open_loop,
            integral=args.integral,
        )
    except PlanRefused as exc:  # refused, in-process or by the service
        print(f"vsplan simulate: no plan: {exc}", file=sys.stderr)
        return 1
    except PlannerError as exc:  # the service did not answer
        print(f"vsplan simulate: no plan: {exc}", file=sys.stderr)
        return 1
    except RobotError as exc:
        print(f"vsplan simulate: the robot cannot do this scene: {exc}", file=sys.stderr)
        return 1
    except (InvalidInput, ValueError) as exc:  # InvalidInput: the believed camera's range
        print(f"vsplan simulate: {_one_line(exc)}", file=sys.stderr)
        return 2
    except Exception as exc:  # a bug: one line that names it, not a traceback
        print(
            f"vsplan simulate: internal error: {type(exc).__name__}: {_one_line(exc)}",
            file=sys.stderr,
        )
        return 1


def _write_episode_figure(
    args: argparse.Namespace,
    scene: dict[str, Any],
    name: str,
    run: SceneRun,
    perturbation: Perturbation,
) -> bool:
    """Write the figure of the episode to ``--plot``; False (the reason printed) when it
    cannot be written."""
    from vsplan.control.experiments import figures
    from vsplan.planner.camera import Camera

    zetas = [float(o["min_distance"]) for o in scene.get("occlusions") or ()]
    label = _controller_label(args)
    try:
        figures.episode_figure(
            args.plot,
            Camera.from_dict(scene["camera"]),
            run.episode,
            None if run.plan is None else run.plan.features,
            zetas,
            figures.episode_title(name, label, run.episode, perturbation.describe()),
        )
    except (OSError, ValueError) as exc:
        print(
            f"vsplan simulate: cannot write the figure {_one_line(args.plot)}: {_one_line(exc)}",
            file=sys.stderr,
        )
        return False
    return True


def _print_episode(args: argparse.Namespace, name: str, m: EpisodeMetrics) -> None:
    """The metrics of the episode: one JSON object (``--json``) or a few lines of text."""
    if args.json:
        metrics = m.to_dict()
        print(json.dumps({k: _strict(metrics[k]) for k in JSON_KEYS}, allow_nan=False))
    else:
        _print_human(name, _controller_label(args), m)


def _controller_label(args: argparse.Namespace) -> str:
    """The controller as the report and the figure name it (``planned, open loop``)."""
    if args.controller == "classical" or not args.open_loop:
        return str(args.controller)
    return f"{args.controller}, open loop"


def read_scene(path: str) -> tuple[dict[str, Any] | None, str | None]:
    """(scene, None), or (None, a one-line reason) when ``path`` cannot be read, is not
    strict JSON in UTF-8 (``vsplan.planner.request.parse_json``, the parser of every
    entry point) or is not a JSON object."""
    from vsplan.planner.errors import InvalidJSON
    from vsplan.planner.request import parse_json

    shown = _one_line(path)
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        return None, f"cannot read the scene {shown}: {exc.strerror or exc}"
    try:
        scene = parse_json(data)
    except InvalidJSON as exc:
        return None, f"cannot read the scene {shown}: {_one_line(exc.message)}"
    if not isinstance(scene, dict):
        return None, f"{shown} is not a scene (a JSON object: docs/scene-format.md)"
    return scene, None


def _unwritable_figure(path: str) -> str | None:
    """Why a figure cannot be written to ``path`` (None when it can be tried): a folder,
    a missing parent folder, or a format matplotlib does not write."""
    target = Path(path)
    if target.is_dir():
        return f"{_one_line(path)} is a folder"
    if not target.parent.is_dir():
        return f"no folder {_one_line(str(target.parent))}"
    suffix = target.suffix[1:].lower()
    if suffix:
        from matplotlib.backend_bases import FigureCanvasBase

        formats = FigureCanvasBase.get_supported_filetypes()
        if suffix not in formats:
            return f"unknown figure format .{suffix} (one of: {', '.join(sorted(formats))})"
    return None


def _cannot_create(folder: Path) -> str | None:
    """Why ``folder`` cannot be made (None when it exists or was made)."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return f"cannot create the folder {_one_line(str(folder))}: {exc.strerror or exc}"
    return None


def _one_line(text: Any, limit: int = 300) -> str:
    """``str(text)`` on one printable line of at most ``limit`` characters."""
    line = "".join(c if c.isprintable() else "?" for c in " ".join(str(text).split()))
    return line if len(line) <= limit else line[: limit - 3] + "..."


def _strict(value: Any) -> Any:
    """``value`` with non-finite floats as None (strict JSON: null), recursively."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, list | tuple):
        return [_strict(v) for v in value]
    if isinstance(value, dict):
        return {k: _strict(v) for k, v in value.items()}
    return value


def _print_human(name: str, controller: str, m: EpisodeMetrics) -> None:
    occ = ", ".join(f"{v:.1f}" for v in m.min_occlusion_px) or "-"
    track = m.max_tracking_error_px
    print(
        f"{name} ({controller}): {m.outcome}; final error {m.final_error_px:.3f} px"
        + (f", max tracking error {track:.2f} px" if track is not None else "")
    )
    print(
        f"  min border {m.min_border_px:.1f} px, min occlusion distance {occ} px, "
        f"camera path ratio {m.camera_path_ratio:.2f}"
    )
    print(
        f"  joint-limit margin {m.joint_limit_margin_rad:.2f} rad, "
        f"{m.duration_s:.2f} s simulated in {m.wall_s:.2f} s "
        f"({m.duration_s / max(m.wall_s, 1e-9):.0f}x real time)"
    )
    v, w = m.max_camera_speed
    a, b = m.max_camera_acceleration
    print(
        f"  max camera speed {v:.3f} m/s, {w:.3f} rad/s; max acceleration {a:.2f} m/s², "
        f"{b:.2f} rad/s²"
    )
    loop = [
        f"{count} {label}"
        for count, label in (
            (m.filter_active_frames, "frames changed by the safety filter"),
            (m.remeasured, "new initial images at rest"),
        )
        if count
    ]
    if loop:
        print("  closed loop: " + "; ".join(loop))
    bound = [
        f"{count} {label}"
        for count, label in (
            (m.speed_limited_frames, "frames at the Cartesian speed limit"),
            (m.acceleration_limited_frames, "frames at the acceleration limit"),
            (m.velocity_limit_steps, "steps at a joint velocity limit"),
            (m.position_limit_steps, "steps at a joint position limit"),
        )
        if count
    ]
    if bound:
        print("  limits bound: " + "; ".join(bound))


def _cmd_demo(args: argparse.Namespace) -> int:
    from vsplan.client import PlannerError
    from vsplan.control.experiments.demo import run_demo, summary_table
    from vsplan.control.robot.servoing import Perturbation, PlanRefused

    try:
        perturbation = Perturbation(
            noise_px=args.noise, calibration_error=args.calibration_error, seed=args.seed
        )
    except ValueError as exc:
        print(f"vsplan demo: {exc}", file=sys.stderr)
        return 2
    try:
        Path(args.out).mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(
            f"vsplan demo: cannot create the output folder {_one_line(args.out)}: "
            f"{exc.strerror or exc}",
            file=sys.stderr,
        )
        return 2
    try:
        rows = run_demo(args.out, server=args.server, perturbation=perturbation)
    except PlanRefused as exc:  # refused, in-process or by the service
        print(f"vsplan demo: no plan: {_one_line(exc)}", file=sys.stderr)
        return 1
    except PlannerError as exc:  # the service did not answer
        print(f"vsplan demo: no plan: {_one_line(exc)}", file=sys.stderr)
        return 1
    except OSError as exc:
        print(
            f"vsplan demo: cannot write into {_one_line(args.out)}: {exc.strerror or exc}",
            file=sys.stderr,
        )
        return 1
    except Exception as exc:  # a bug: one line that names it, not a traceback
        print(
            f"vsplan demo: internal error: {type(exc).__name__}: {_one_line(exc)}", file=sys.stderr
        )
        return 1
    print(summary_table(rows))
    print(f"figures and summary written to {Path(args.out).resolve()}")
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from vsplan.control.experiments.evaluation import METHODS, report_markdown, summarise

    paths = _evaluation_scenes(args.dir)
    if not paths:
        print(f"vsplan evaluate: no scene files (*.json) in {args.dir}", file=sys.stderr)
        return 2
    methods = args.methods or list(METHODS)
    if (problem := _evaluate_options_problem(args, methods)) is not None:
        print(f"vsplan evaluate: {problem}", file=sys.stderr)
        return 2
    bad_files = _report_unreadable(paths)
    evaluated = _run_evaluation(args, paths, methods)
    if evaluated is None:
        return 1
    rows, wall = evaluated
    summary = summarise(rows)
    table = report_markdown(
        summary, _report_header(args, len(paths), wall), [r for r in rows if not r.success]
    )
    print(table)
    out = Path(args.out)
    if not _write_report(args, table, _report_document(args, methods, wall, summary, rows)):
        return 1
    print(f"written {out} and {out.with_suffix('.json')}")
    if bad_files:  # the report is written, but an input was bad: say so in the exit status
        print(f"vsplan evaluate: {bad_files} scene file(s) could not be read", file=sys.stderr)
        return 1
    return 0


def _evaluation_scenes(folder: str) -> list[Path]:
    """The scene files (``*.json`` with ground truth) of ``folder``, sorted; the other JSON
    files are skipped, and said so on stderr."""
    from vsplan.control.experiments.evaluation import is_scene_file

    candidates = sorted(Path(folder).glob("*.json")) if Path(folder).is_dir() else []
    paths = [p for p in candidates if is_scene_file(p)]
    if len(paths) < len(candidates):
        print(
            f"vsplan evaluate: skipping {len(candidates) - len(paths)} JSON files without "
            "scene ground truth",
            file=sys.stderr,
        )
    return paths


def _evaluate_options_problem(args: argparse.Namespace, methods: list[str]) -> str | None:
    """What is wrong with the options of ``vsplan evaluate`` (None when nothing is): the
    report's name, a method or a number out of its range, or where the report goes."""
    from vsplan.control.experiments.evaluation import METHODS

    out = Path(args.out)
    if out.suffix.lower() == ".json":
        return "--out is the Markdown report (its JSON goes beside it)"
    bad = [m for m in methods if m not in METHODS]
    if (
        bad
        or args.jobs < 1
        or (args.scheduler is not None and not _scheduler_ok(args.scheduler))
        or not 0 <= args.noise < math.inf
        or not 0 <= args.calibration_error < 0.5
        or not 0 <= args.occlusion_margin < 1e3
    ):
        return (
            f"bad options (methods: {', '.join(METHODS)}; --jobs >= 1; --scheduler local "
            "or an address such as tcp://host:8786; "
            "--noise >= 0; 0 <= --calibration-error < 0.5; --occlusion-margin >= 0)"
        )
    problem = f"{_one_line(args.out)} is a folder" if out.is_dir() else _cannot_create(out.parent)
    return None if problem is None else f"--out: {problem}"


def _scheduler_ok(value: str) -> bool:
    """``local``, or a scheduler address: ``[tcp|tls|ucx]://host:port`` or ``host:port``
    (port 1 to 65535)."""
    import re

    got = re.fullmatch(r"(?:(?:tcp|tls|ucx)://)?[A-Za-z0-9_.\-\[\]:]+:(\d{1,5})", value)
    return value == "local" or (got is not None and 1 <= int(got.group(1)) <= 65535)


def _report_unreadable(paths: list[Path]) -> int:
    """How many of ``paths`` cannot be read as a scene, each said so on stderr (each is
    still run, as a failed row of the report)."""
    bad_files = 0
    for path in paths:
        if (problem := read_scene(str(path))[1]) is not None:
            print(f"vsplan evaluate: {problem} (a failed run)", file=sys.stderr)
            bad_files += 1
    return bad_files


def _run_evaluation(
    args: argparse.Namespace, paths: list[Path], methods: list[str]
) -> tuple[list[EvaluationRow], float] | None:
    """Every scene with every method, and the wall time (s) it took; None (the reason
    printed) when the evaluation broke."""
    from vsplan.control.experiments.evaluation import EvaluationError, evaluate, progress_bar

    t0 = time.perf_counter()
    try:
        rows = evaluate(
            paths,
            methods,
            jobs=args.jobs,
            noise_px=args.noise,
            calibration_error=args.calibration_error,
            seed=args.seed,
            occlusion_margin_px=args.occlusion_margin,
            # a progress bar on a terminal only: no \r frames in a log or a pipe
            progress=None if args.quiet or not sys.stderr.isatty() else progress_bar(),
            scheduler=args.scheduler,
        )
    except EvaluationError as exc:  # the cluster is unreachable or has no worker
        print(f"vsplan evaluate: {_one_line(exc)}", file=sys.stderr)
        return None
    except Exception as exc:  # a bug or a dead worker: one line that names it
        print(
            f"\nvsplan evaluate: internal error: {type(exc).__name__}: {_one_line(exc)}",
            file=sys.stderr,
        )
        return None
    return rows, time.perf_counter() - t0


def _report_header(args: argparse.Namespace, scenes: int, wall: float) -> str:
    """The first line of the Markdown report: the scenes and the settings of the run."""
    return (
        f"# vsplan evaluate: {scenes} scenes of {Path(args.dir)}, noise {args.noise:g} px, "
        f"calibration error {args.calibration_error:g}, occlusion margin "
        f"{args.occlusion_margin:g} px, seed {args.seed}, {_workers(args)}, "
        f"{wall:.0f} s\n"
    )


def _workers(args: argparse.Namespace) -> str:
    """What ran the evaluation, for the report."""
    if args.scheduler is None:
        return f"{args.jobs} jobs"
    if args.scheduler == "local":
        return f"a local dask cluster of {args.jobs} workers"
    return f"the dask scheduler {args.scheduler}"


def _report_document(
    args: argparse.Namespace,
    methods: list[str],
    wall: float,
    summary: list[dict[str, Any]],
    rows: list[EvaluationRow],
) -> dict[str, Any]:
    """The JSON report: the settings of the run, the summary and every run."""
    return {
        "settings": {
            "dir": str(Path(args.dir)),
            "noise_px": args.noise,
            "calibration_error": args.calibration_error,
            "seed": args.seed,
            "occlusion_margin_px": args.occlusion_margin,
            "methods": methods,
            "jobs": args.jobs,
            "scheduler": args.scheduler,
            "wall_s": wall,
        },
        "summary": summary,
        "runs": [r.to_dict() for r in rows],
    }


def _write_report(args: argparse.Namespace, table: str, document: dict[str, Any]) -> bool:
    """Write the Markdown report to ``--out`` and its JSON beside it; False (the reason
    printed) when they cannot be written."""
    out = Path(args.out)
    try:
        out.write_text(table + "\n")
        out.with_suffix(".json").write_text(
            json.dumps(_strict(document), indent=1, allow_nan=False)
        )
    except OSError as exc:
        print(
            f"vsplan evaluate: cannot write the report {_one_line(args.out)}: "
            f"{exc.strerror or exc}",
            file=sys.stderr,
        )
        return False
    return True


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``simulate``, ``demo`` and ``evaluate`` to the ``vsplan`` sub-commands."""
    _add_simulate_parser(sub)
    _add_demo_parser(sub)
    _add_evaluate_parser(sub)


def _add_simulate_parser(sub: argparse._SubParsersAction) -> None:
    """``vsplan simulate SCENE.json``: the scene, the perturbations, the tracking, the output."""
    sp = sub.add_parser(
        "simulate",
        help="servo a scene on the simulated UR5",
        description="Plan a scene (through --server, or in-process), track "
        "the plan on the simulated UR5 and print the metrics. "
        "Exit status 0 when the episode converged.",
    )
    sp.add_argument("scene", metavar="SCENE.json", help="a scene file with its ground truth")
    _add_server_option(sp)
    sp.add_argument(
        "--plan-option",
        action="append",
        metavar="KEY=VALUE",
        help="a field of the planning request (docs/api.md), VALUE as JSON: refine=true, "
        "rescue=false, boundary=clamped, step=0.005, timing.max_speed=[0.2,1]; repeatable",
    )
    sp.add_argument(
        "--refine", action="store_true", help="smooth the plan with the NLP (refine=true)"
    )
    sp.add_argument(
        "--controller",
        choices=("planned", "classical"),
        default="planned",
        help="the tracking law of the paper (default) or point-to-point IBVS",
    )
    _add_perturbation_options(
        sp,
        noise_help="pixel noise σ, planner inputs and every frame (default 0)",
        calibration_help="relative error of the focal length and the principal point (default 0)",
    )
    sp.add_argument(
        "--depth-error",
        type=float,
        default=0.0,
        metavar="REL",
        help="relative error of the estimate of d* (default 0)",
    )
    sp.add_argument("--latency", action="store_true", help="one frame of vision latency")
    _add_tracking_options(sp)
    sp.add_argument(
        "--converge-px",
        type=float,
        default=None,
        metavar="PX",
        help="final-error threshold (default 0.5 + 2 σ)",
    )
    _add_seed_option(sp, "seed (>= 0) of the noise and of the calibration error's signs")
    sp.add_argument("--plot", metavar="OUT.png", help="write a figure of the episode")
    sp.add_argument(
        "--json", action="store_true", help="print exactly one JSON object with the metrics"
    )
    sp.set_defaults(func=_cmd_simulate)


def _add_tracking_options(sp: argparse.ArgumentParser) -> None:
    """The options of ``vsplan simulate`` that shape the tracking: the loop, the
    acceleration limits, the gains and classical IBVS's interaction matrix."""
    sp.add_argument(
        "--open-loop",
        action="store_true",
        help="the paper's tracking law alone (default: closed loop, through the "
        "safety filter, with new initial images when the reconstruction "
        "fails)",
    )
    sp.add_argument(
        "--max-acceleration",
        type=float,
        nargs=2,
        default=None,
        metavar=("LIN", "ANG"),
        help="camera acceleration limits, m/s² and rad/s²: the plan's timing "
        "law and the robot controller's limit on the twist's change",
    )
    sp.add_argument(
        "--gain",
        type=float,
        default=4.0,
        metavar="LAMBDA",
        help="λ, 1/s (default 4; the adaptive gain's value at zero error)",
    )
    sp.add_argument("--adaptive-gain", action="store_true", help="adaptive λ (ViSP's law)")
    sp.add_argument(
        "--integral",
        type=float,
        default=None,
        metavar="KI",
        help="the planned tracker's integral gain k_i, 1/s² (default λ²/4 in "
        "closed loop, 0 with --open-loop: the paper's proportional law)",
    )
    sp.add_argument(
        "--interaction",
        choices=("current", "desired", "mean"),
        default="desired",
        help="classical IBVS only: where L is taken (default desired)",
    )


def _add_demo_parser(sub: argparse._SubParsersAction) -> None:
    """``vsplan demo``: the output folder, the service, the perturbations."""
    dp = sub.add_parser(
        "demo",
        help="reproduce the paper's experiment (Figs. 5-7)",
        description="Plan the paper-like scene (a) without repulsive "
        "potential, (b) with the visibility barrier only, (c) "
        "with both, track each on the simulated UR5, write "
        "figures and a summary table into --out.",
    )
    dp.add_argument(
        "--out", default="vsplan-demo", metavar="DIR", help="output folder (default ./vsplan-demo)"
    )
    _add_server_option(dp)
    _add_perturbation_options(
        dp,
        noise_help="pixel noise σ (default 0)",
        calibration_help="relative error of the intrinsics (default 0)",
    )
    _add_seed_option(dp)
    dp.set_defaults(func=_cmd_demo)


def _add_evaluate_parser(sub: argparse._SubParsersAction) -> None:
    """``vsplan evaluate DIR``: the report, the workers, the perturbations, the methods."""
    ep = sub.add_parser(
        "evaluate",
        help="success rates of the planner and the baselines",
        description="Servo every scene of DIR with each method (straight "
        "line, classical IBVS, the planner with and without "
        "rescue and refine, open loop; the planner in closed "
        "loop) and write a Markdown table and JSON.",
    )
    ep.add_argument("dir", metavar="DIR", help="a folder of scene files")
    ep.add_argument(
        "--out",
        default="evaluation.md",
        metavar="REPORT.md",
        help="the report (and REPORT.json beside it)",
    )
    ep.add_argument(
        "--jobs",
        type=int,
        default=2,
        help="worker processes (default 2); with --scheduler local, the cluster's workers",
    )
    ep.add_argument(
        "--scheduler",
        metavar="local|ADDRESS",
        help="run on dask.distributed: 'local' starts a LocalCluster of --jobs workers, "
        "an address (tcp://host:8786) connects to a running scheduler (docs/evaluation.md; "
        "pip install 'vsplan[cluster]')",
    )
    _add_perturbation_options(
        ep, noise_help="pixel noise σ", calibration_help="relative error of the intrinsics"
    )
    _add_seed_option(ep)
    ep.add_argument(
        "--occlusion-margin",
        type=float,
        default=0.0,
        metavar="PX",
        help="the planner methods plan with every min_distance raised by PX "
        "(room for the tracking error); success is judged on the scene's",
    )
    ep.add_argument(
        "--methods",
        nargs="+",
        metavar="METHOD",
        help="a subset of: straight_line ibvs_current ibvs_desired planner_pf "
        "planner_rescue planner_refine planner_closed_loop (default all)",
    )
    ep.add_argument("--quiet", action="store_true", help="no progress bar")
    ep.set_defaults(func=_cmd_evaluate)


def _add_server_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--server", metavar="URL", help="plan through a running service")


def _add_perturbation_options(
    parser: argparse.ArgumentParser, *, noise_help: str, calibration_help: str
) -> None:
    """``--noise`` (pixels) and ``--calibration-error`` (relative), both 0 by default."""
    parser.add_argument("--noise", type=float, default=0.0, metavar="PX", help=noise_help)
    parser.add_argument(
        "--calibration-error",
        type=float,
        default=0.0,
        metavar="REL",
        help=calibration_help,
    )


def _add_seed_option(
    parser: argparse.ArgumentParser, help_text: str = "seed of the noise and errors"
) -> None:
    parser.add_argument("--seed", type=int, default=0, help=help_text)
