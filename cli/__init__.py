"""The ``vsplan`` command line: the composition root of the commands.

    vsplan plan ...       plan requests or scene files (vsplan.server.cli)
    vsplan serve ...      run the HTTP service (vsplan.server.cli)
    vsplan simulate ...   servo a scene on the simulated UR5 (vsplan.control.cli)
    vsplan demo ...       the paper's experiment, Figs. 5-7 (vsplan.control.cli)
    vsplan evaluate ...   success rates of the planner and the baselines (vsplan.control.cli)
    vsplan scenes generate ...  random scenes (vsplan.scenes.cli)
    vsplan --version

Each command imports its heavy modules (the planner, uvicorn, pinocchio, matplotlib) only
when it runs.  Exit status: 0 on success, 1 when the job failed, 2 on usage errors (for
``simulate`` and ``demo``, a missing, unreadable or malformed input file too; ``plan``
prints the error object instead and exits 1).  An error is one line on stderr or that
object, never a traceback; a batch goes on past a bad item.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

from vsplan.control import cli as control_cli
from vsplan.scenes import cli as scenes_cli
from vsplan.server import cli as server_cli
from vsplan.server import package_version


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``vsplan`` (one sub-command per job)."""
    p = argparse.ArgumentParser(
        prog="vsplan",
        description="vsplan: image-space path "
        "planning for visual servoing, and its tracking on a "
        "simulated robot.",
    )
    p.add_argument("--version", action="version", version=f"vsplan {package_version()}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    server_cli.register(sub)
    control_cli.register(sub)
    scenes_cli.register(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``vsplan`` with ``argv`` (default: the command line); returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args))
    except KeyboardInterrupt:
        print(f"vsplan {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader of stdout went away (`vsplan ... | head`)
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except Exception as exc:  # a bug a command did not catch: one line, not a traceback
        text = " ".join(str(exc).split())[:300]
        print(
            f"vsplan {args.command}: internal error: {type(exc).__name__}: {text}", file=sys.stderr
        )
        return 1
