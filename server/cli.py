"""The service's commands of ``vsplan`` (assembled by ``vsplan.cli``).

    vsplan plan REQUEST.json               print the response (or the error object)
    vsplan plan --scene A.json [B.json ...] --out DIR
                                           plan each scene, write DIR/<scene name>.json
    vsplan serve [--host --port --workers --timeout]

Exit status: 0 when every request planned, 1 when one was refused or failed, 2 on usage
errors.  Heavy modules are imported only by the command that needs them.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any


def request_from_scene(scene: dict[str, Any]) -> dict[str, Any]:
    """The planning request of a scene file: only the fields a planner may read
    (``vsplan.scenes.PLANNER_FIELDS``: camera, initial, desired, plane, occlusions)."""
    from vsplan.scenes import planner_view

    return planner_view(scene)


def _plan_one(request: Any, server: str | None = None) -> tuple[bool, dict[str, Any]]:
    """(ok, response or error object), planned in-process or through ``server``."""
    if server is not None:
        return _plan_remote(request, server)
    from vsplan.planner.errors import PlanningError
    from vsplan.planner.pipeline import plan

    try:
        return True, plan(request).to_dict()
    except PlanningError as exc:
        return False, {"status": "error", **exc.to_dict()}


def _plan_remote(request: Any, server: str) -> tuple[bool, dict[str, Any]]:
    """Plan through a running service with the SDK; the body as the service answered it."""
    from vsplan.client import PlannerClient, PlanRejected, PlanTimeout, ServerUnavailable

    try:
        with PlannerClient(server, timeout=60.0) as client:
            return True, client.plan_json(request)
    except PlanRejected as exc:
        if isinstance(exc.details, dict):
            return False, {"status": "error", **exc.details}
        return False, _error(exc.code, exc.message, detail=exc.details)
    except PlanTimeout as exc:
        return False, _error("timeout", str(exc))
    except ServerUnavailable as exc:
        return False, _error("server_unavailable", str(exc))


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
                ok, body = _plan_one(request_from_scene(scene), args.server)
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
    ok, body = (False, err) if err is not None else _plan_one(request, args.server)
    print(json.dumps(body, indent=args.indent))
    return 0 if ok else 1


def _cmd_serve(args: argparse.Namespace) -> int:
    import os

    from .settings import Settings, SettingsError

    try:
        base = Settings.from_env()
        overrides = {k: v for k, v in (("host", args.host), ("port", args.port),
                                       ("workers", args.workers), ("timeout_s", args.timeout))
                     if v is not None}
        settings = Settings(**{**base.__dict__, **overrides})
        settings.check()
    except SettingsError as exc:
        print(f"vsplan serve: {exc}", file=sys.stderr)
        return 2
    import uvicorn

    # every process (the one worker, or each of N) builds its app from these, through the
    # factory: nothing may build it before they are set
    os.environ.update(settings.to_env())
    uvicorn.run("vsplan.server.app:create_app", factory=True, host=settings.host,
                port=settings.port, workers=settings.workers, access_log=False,
                log_level=settings.log_level)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``plan`` and ``serve`` to the ``vsplan`` sub-commands (``vsplan.cli``)."""
    pp = sub.add_parser("plan", help="plan image trajectories from a request or scene files",
                        description="Plan from a JSON request (printed response) or from "
                                    "scene files (one response file each in --out).")
    pp.add_argument("request", nargs="?", help="request JSON file ('-' for stdin)")
    pp.add_argument("--scene", nargs="+", metavar="SCENE.json",
                    help="scene files; the request is built from their camera, initial, "
                         "desired, plane and occlusions")
    pp.add_argument("--out", metavar="DIR", help="output folder for --scene")
    pp.add_argument("--indent", type=int, default=None, help="indent the printed JSON")
    pp.add_argument("--server", metavar="URL",
                    help="plan through a running service (e.g. http://127.0.0.1:8000) "
                         "instead of in-process")
    pp.set_defaults(func=_cmd_plan)
    sp = sub.add_parser("serve", help="run the HTTP service (POST /plan, GET /health)",
                        description="Run the HTTP service with uvicorn.  Options override "
                                    "the VSPLAN_* environment variables (server/settings.py).")
    sp.add_argument("--host", default=None, help="bind address (default 127.0.0.1)")
    sp.add_argument("--port", type=int, default=None, help="port (default 8000)")
    sp.add_argument("--workers", type=int, default=None,
                    help="worker processes (default 1; planning is CPU-bound)")
    sp.add_argument("--timeout", type=float, default=None,
                    help="time budget of one plan, seconds (default 10)")
    sp.set_defaults(func=_cmd_serve)
