"""The ``vsplan`` command line.

    vsplan plan REQUEST.json               print the response (or the error object)
    vsplan plan --scene A.json [B.json ...] --out DIR
                                           plan each scene, write DIR/<scene name>.json
    vsplan --version

Exit status: 0 when every request planned, 1 when one was refused or failed, 2 on usage
errors.  Heavy modules are imported only by the command that needs them.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any


def _version() -> str:
    try:
        return version("vsplan")
    except PackageNotFoundError:  # running from a source tree without installing
        return "0+unknown"


def request_from_scene(scene: dict[str, Any]) -> dict[str, Any]:
    """The planning request of a scene file: only the fields a planner may read
    (``vsplan.scenes.PLANNER_FIELDS``: camera, initial, desired, plane, occlusions)."""
    from vsplan.scenes import planner_view

    return planner_view(scene)


def _plan_one(request: Any) -> tuple[bool, dict[str, Any]]:
    from vsplan.planner.errors import PlanningError
    from vsplan.planner.pipeline import plan

    try:
        return True, plan(request).to_dict()
    except PlanningError as exc:
        return False, {"status": "error", **exc.to_dict()}


def _error(code: str, message: str, **extra: Any) -> dict[str, Any]:
    return {"status": "error", "code": code, "message": message, **extra}


def _read_json(path: str) -> tuple[Any, dict[str, Any] | None]:
    """(document, None) or (None, error object) for a file path ('-' is stdin)."""
    try:
        text = sys.stdin.read() if path == "-" else Path(path).read_text()
    except OSError as exc:
        return None, _error("invalid_input", f"cannot read {path}: {exc.strerror or exc}")
    try:
        return json.loads(text), None
    except json.JSONDecodeError as exc:
        return None, _error("invalid_input", f"{path} is not valid JSON: {exc}")


def _output_name(scene: Any, path: str, taken: set[str]) -> str:
    """A safe, unique file stem: the scene's name without any directory part."""
    raw = scene.get("name") if isinstance(scene, dict) else None
    name = Path(raw).name if isinstance(raw, str) else ""
    if name in ("", ".", ".."):
        name = Path(path).stem
    stem, k = name, 2
    while name in taken:
        name = f"{stem}-{k}"
        k += 1
    taken.add(name)
    return name


def _cmd_plan(args: argparse.Namespace) -> int:
    if args.scene:
        if args.request is not None:
            print("vsplan plan: give either REQUEST.json or --scene, not both", file=sys.stderr)
            return 2
        if args.out is None:
            print("vsplan plan: --scene needs --out DIR", file=sys.stderr)
            return 2
        out = Path(args.out)
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            print(f"vsplan plan: cannot create the output folder {out}: {exc}", file=sys.stderr)
            return 2
        all_ok, taken = True, set()
        for path in args.scene:
            scene, err = _read_json(path)
            if err is None and not isinstance(scene, dict):
                err = _error("invalid_input", f"{path} is not a scene object")
            name = _output_name(scene, path, taken)
            if err is None:
                ok, body = _plan_one(request_from_scene(scene))
            else:
                ok, body = False, err
            all_ok &= ok
            (out / f"{name}.json").write_text(json.dumps(body))
            if ok:
                d = body["diagnostics"]
                print(f"{name}: ok  N={len(body['times'])}  {d['planning_ms']:.1f} ms  "
                      f"min_border={d['min_border_px']:.1f} px  escapes={d['escapes']}")
            else:
                print(f"{name}: {body['code']} {body.get('reason', '')}: {body['message']}")
        return 0 if all_ok else 1
    if args.request is None:
        print("vsplan plan: give REQUEST.json or --scene FILE ... --out DIR", file=sys.stderr)
        return 2
    request, err = _read_json(args.request)
    ok, body = (False, err) if err is not None else _plan_one(request)
    print(json.dumps(body, indent=args.indent))
    return 0 if ok else 1


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``vsplan`` (one sub-command per job)."""
    p = argparse.ArgumentParser(prog="vsplan", description=__doc__.split("\n\n")[0])
    p.add_argument("--version", action="version", version=f"vsplan {_version()}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    pp = sub.add_parser("plan", help="plan image trajectories from a request or scene files",
                        description="Plan from a JSON request (printed response) or from "
                                    "scene files (one response file each in --out).")
    pp.add_argument("request", nargs="?", help="request JSON file ('-' for stdin)")
    pp.add_argument("--scene", nargs="+", metavar="SCENE.json",
                    help="scene files; the request is built from their camera, initial, "
                         "desired, plane and occlusions")
    pp.add_argument("--out", metavar="DIR", help="output folder for --scene")
    pp.add_argument("--indent", type=int, default=None, help="indent the printed JSON")
    pp.set_defaults(func=_cmd_plan)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``vsplan`` with ``argv`` (default: the command line); returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    return int(args.func(args))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
