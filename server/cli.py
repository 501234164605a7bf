"""The service's commands of ``vsplan`` (assembled by ``vsplan.cli``).

    vsplan plan REQUEST.json               print the response (or the error object)
    vsplan plan --scene A.json [B.json ...] --out DIR
                                           plan each scene, write DIR/<scene name>.json
    vsplan serve [--host --port --workers --timeout]

Exit status: 0 when every request planned, 1 when one was refused or failed, 2 on usage
errors.  Files are read as bytes by ``vsplan.planner.request.parse_json``, the parser of
``POST /plan``.  Every refusal is an error object (``invalid_json``, ``invalid_input``, the
planner's, or ``internal_error`` naming an unexpected exception), never a traceback; a
bad scene file gets its line and its error file and the batch goes on.  Heavy modules are
imported only by the command that needs them.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any


def request_from_scene(scene: dict[str, Any]) -> dict[str, Any]:
    """The planning request of a scene file: only the fields a planner may read
    (``vsplan.scenes.PLANNER_FIELDS``: camera, initial, desired, plane, occlusions)."""
    from vsplan.scenes import planner_view

    return planner_view(scene)


def _plan_one(request: Any, server: str | None = None) -> tuple[bool, dict[str, Any]]:
    """(ok, response or error object), planned in-process or through ``server``.

    A domain error is the planner's error object; any other exception (a bug, or a
    request the planner did not foresee) becomes an ``internal_error`` object naming the
    exception, so that one request never ends a batch with a traceback.
    """
    try:
        if server is not None:
            return _plan_remote(request, server)
        from vsplan.planner.errors import PlanningError
        from vsplan.planner.pipeline import plan

        try:
            return True, plan(request).to_dict()
        except PlanningError as exc:
            return False, {"status": "error", **exc.to_dict()}
    except Exception as exc:  # reported as an error object, never hidden
        return False, _error(
            "internal_error", f"{type(exc).__name__}: {exc}", exception=type(exc).__name__
        )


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
    """(document, None) or (None, error object) for a file path ('-' is stdin).

    The file is read as bytes and parsed by ``vsplan.planner.request.parse_json``, the
    parser of ``POST /plan``: the same document gets the same decision from both.  A file
    that cannot be read is ``invalid_input``; one that is not strict JSON in UTF-8 is
    ``invalid_json``.
    """
    from vsplan.planner.errors import InvalidJSON
    from vsplan.planner.request import parse_json

    shown = _printable(path)
    try:
        data = sys.stdin.buffer.read() if path == "-" else Path(path).read_bytes()
    except OSError as exc:
        return None, _error("invalid_input", f"cannot read {shown}: {exc.strerror or exc}")
    try:
        return parse_json(data), None
    except InvalidJSON as exc:
        return None, {"status": "error", **exc.to_dict(), "message": f"{shown}: {exc.message}"}


#: The longest output file stem of ``vsplan plan --scene`` (characters; and at most
#: ``_MAX_NAME_BYTES`` bytes in UTF-8, so that "-<k>.json" still fits a file name).
_MAX_NAME_CHARS = 100
_MAX_NAME_BYTES = 200


def _printable(text: str) -> str:
    """``text`` safe to print on one line: control characters as backslash escapes, and
    the undecodable bytes of a file name (surrogate escapes) as ``\\xNN``."""
    out = []
    for c in text:
        if c.isprintable():
            out.append(c)
        elif 0xDC80 <= ord(c) <= 0xDCFF:
            out.append(f"\\x{ord(c) - 0xDC00:02x}")
        else:
            out.append(c.encode("unicode_escape").decode("ascii"))
    return "".join(out)


def _safe_stem(raw: str) -> str:
    """``raw`` as a file stem: its last path component (``/`` or ``\\``), without control,
    format or surrogate characters, trimmed of spaces and dots, capped in length; ``""``
    when nothing is left."""
    import unicodedata

    name = raw.replace("\\", "/").rsplit("/", 1)[-1]
    name = "".join(c for c in name if unicodedata.category(c)[0] != "C")
    name = name.strip(" .")[:_MAX_NAME_CHARS]
    while len(name.encode("utf-8")) > _MAX_NAME_BYTES:
        name = name[:-1]
    return name.rstrip(" .")


def _output_name(scene: Any, path: str, taken: set[str]) -> str:
    """A safe, unique file stem for the response of the scene file ``path``: the scene's
    ``name`` made safe (``_safe_stem``), else the file's stem, else ``"scene"``; ``-2``,
    ``-3``... when taken (compared without case, for case-insensitive file systems)."""
    raw = scene.get("name") if isinstance(scene, dict) else None
    name = _safe_stem(raw) if isinstance(raw, str) else ""
    name = name or _safe_stem(Path(path).stem) or "scene"
    stem, k = name, 2
    while name.casefold() in taken:
        name = f"{stem}-{k}"
        k += 1
    taken.add(name.casefold())
    return name


def _one_line(text: Any, limit: int = 300) -> str:
    """``text`` on one printable line of at most ``limit`` characters."""
    line = _printable(" ".join(str(text).split()))
    return line if len(line) <= limit else line[: limit - 3] + "..."


def _plan_scene_file(path: str, server: str | None) -> tuple[Any, bool, dict[str, Any]]:
    """(scene or None, ok, response or error object) of one scene file."""
    scene, err = _read_json(path)
    if err is not None:
        return None, False, err
    if not isinstance(scene, dict):
        return (
            None,
            False,
            _error("invalid_input", f"{_printable(path)} is not a scene (a JSON object)"),
        )
    missing = [k for k in ("camera", "initial", "desired") if k not in scene]
    if missing:
        return (
            scene,
            False,
            _error(
                "invalid_input",
                f"{_printable(path)}: the scene has no '{missing[0]}' (docs/scene-format.md)",
                field=missing[0],
            ),
        )
    ok, body = _plan_one(request_from_scene(scene), server)
    return scene, ok, body


def _plan_scenes(paths: Sequence[str], out: Path, server: str | None) -> int:
    """Plan each scene file into ``out``, one line each; a bad scene never stops the
    batch.  0 when every scene planned, else 1."""
    all_ok, taken = True, set[str]()
    for path in paths:
        scene, ok, body = _plan_scene_file(path, server)
        name = _output_name(scene, path, taken)
        shown = _printable(name)
        all_ok &= ok
        target = out / f"{name}.json"
        try:
            target.write_text(json.dumps(body, default=str))
        except OSError as exc:
            all_ok = False
            print(f"{shown}: cannot write {_printable(str(target))}: {exc.strerror or exc}")
            continue
        if ok:
            print(f"{shown}: ok  {_summary(body)}")
        else:
            reason = f" {body['reason']}" if body.get("reason") else ""
            print(
                f"{shown}: {body.get('code', 'error')}{reason}: "
                f"{_one_line(body.get('message', ''))}"
            )
    return 0 if all_ok else 1


def _summary(body: dict[str, Any]) -> str:
    """The figures of a planned response, for its line of ``vsplan plan --scene``."""
    try:
        d = body["diagnostics"]
        return (
            f"N={len(body['times'])}  {d['planning_ms']:.1f} ms  "
            f"min_border={d['min_border_px']:.1f} px  escapes={d['escapes']}"
        )
    except (KeyError, TypeError, ValueError):  # a service's body without the figures
        return "(no diagnostics)"


def _cmd_plan(args: argparse.Namespace) -> int:
    if args.server is not None and not args.server.startswith(("http://", "https://")):
        print(
            f"vsplan plan: --server must be an http:// or https:// URL, got "
            f"{_one_line(args.server)}",
            file=sys.stderr,
        )
        return 2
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
            print(
                f"vsplan plan: cannot create the output folder {_printable(str(out))}: "
                f"{exc.strerror or exc}",
                file=sys.stderr,
            )
            return 2
        return _plan_scenes(args.scene, out, args.server)
    if args.request is None:
        print("vsplan plan: give REQUEST.json or --scene FILE ... --out DIR", file=sys.stderr)
        return 2
    request, err = _read_json(args.request)
    ok, body = (False, err) if err is not None else _plan_one(request, args.server)
    print(json.dumps(body, indent=args.indent, default=str))
    return 0 if ok else 1


def _cmd_serve(args: argparse.Namespace) -> int:
    import math
    import os

    from .settings import Settings, SettingsError

    try:
        base = Settings.from_env()
        overrides = {
            k: v
            for k, v in (
                ("host", args.host),
                ("port", args.port),
                ("workers", args.workers),
                ("timeout_s", args.timeout),
            )
            if v is not None
        }
        settings = Settings(**{**base.__dict__, **overrides})
        settings.check()
    except SettingsError as exc:
        print(f"vsplan serve: {exc}", file=sys.stderr)
        return 2
    import uvicorn
    from uvicorn.supervisors import Multiprocess

    _compile_once()
    # every worker process builds its app from these, through the factory: nothing may
    # build it before they are set
    os.environ.update(settings.to_env())
    os.environ["VSPLAN_SUPERVISED"] = "1"  # workers may retire (server/app.py)
    # the protocol adds header and body read timeouts to uvicorn's keep-alive timeout
    # (server/protocol.py); all three are in the settings
    config = uvicorn.Config(
        "vsplan.server.app:create_app",
        factory=True,
        host=settings.host,
        port=settings.port,
        workers=settings.workers,
        access_log=False,
        log_level=settings.log_level,
        http="vsplan.server.protocol:TimedHttpToolsProtocol",
        timeout_keep_alive=max(1, math.ceil(settings.keepalive_s)),
    )
    # uvicorn's supervisor even for one worker: it replaces a worker that has exited (one
    # that recycles itself above VSPLAN_RECYCLE_MIB, or one that died)
    try:
        sock = config.bind_socket()
    except SystemExit:  # uvicorn has logged why (address in use, permission)
        return 1
    Multiprocess(config, sockets=[sock]).run()
    return 0


def _compile_once() -> None:
    """The planner's compiled code onto the disk cache before the workers start, in a
    process of its own (it exits, and its memory with it): the first start after an
    install compiles it once (~30 s) instead of in every worker at once; later starts find
    it cached (~1 s).  A failure here is the workers' to report."""
    import subprocess

    code = "import vsplan.planner.pipeline"  # its import loads (here: compiles) the code
    subprocess.run([sys.executable, "-c", code], check=False)


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``plan`` and ``serve`` to the ``vsplan`` sub-commands (``vsplan.cli``)."""
    pp = sub.add_parser(
        "plan",
        help="plan image trajectories from a request or scene files",
        description="Plan from a JSON request (printed response) or from "
        "scene files (one response file each in --out).",
    )
    pp.add_argument("request", nargs="?", help="request JSON file ('-' for stdin)")
    pp.add_argument(
        "--scene",
        nargs="+",
        metavar="SCENE.json",
        help="scene files; the request is built from their camera, initial, "
        "desired, plane and occlusions",
    )
    pp.add_argument("--out", metavar="DIR", help="output folder for --scene")
    pp.add_argument("--indent", type=int, default=None, help="indent the printed JSON")
    pp.add_argument(
        "--server",
        metavar="URL",
        help="plan through a running service (e.g. http://127.0.0.1:8000) instead of in-process",
    )
    pp.set_defaults(func=_cmd_plan)
    sp = sub.add_parser(
        "serve",
        help="run the HTTP service (POST /plan, GET /health)",
        description="Run the HTTP service with uvicorn.  Options override "
        "the VSPLAN_* environment variables (server/settings.py).",
    )
    sp.add_argument("--host", default=None, help="bind address (default 127.0.0.1)")
    sp.add_argument("--port", type=int, default=None, help="port (default 8000)")
    sp.add_argument(
        "--workers",
        type=int,
        default=None,
        help="worker processes (default 1; planning is CPU-bound)",
    )
    sp.add_argument(
        "--timeout", type=float, default=None, help="time budget of one plan, seconds (default 10)"
    )
    sp.set_defaults(func=_cmd_serve)
