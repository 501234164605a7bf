"""``vsplan scenes generate``: random scenes in the scene format (``scenes/generator.py``)."""

from __future__ import annotations

import argparse
import sys


def _cmd_generate(args: argparse.Namespace) -> int:
    from .generator import KINDS, generate, write

    if args.kind not in KINDS:  # pragma: no cover - argparse's choices catch it
        return 2
    if args.count < 1 or args.seed < 0:
        print("vsplan scenes generate: --count must be >= 1 and --seed >= 0", file=sys.stderr)
        return 2
    try:
        paths = write(generate(args.count, args.seed, args.kind), args.out)
    except OSError as exc:
        print(f"vsplan scenes generate: cannot write to {args.out}: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:
        print(f"vsplan scenes generate: {exc}", file=sys.stderr)
        return 2
    except RuntimeError as exc:  # rejection sampling gave up
        print(f"vsplan scenes generate: {exc}", file=sys.stderr)
        return 1
    print(f"{len(paths)} {args.kind} scenes (seed {args.seed}) written to {args.out}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``scenes generate`` to the ``vsplan`` sub-commands."""
    from . import GENERATOR_KINDS as KINDS

    sp = sub.add_parser(
        "scenes",
        help="scene files: generate random ones",
        description="Scene files (docs/scene-format.md).",
    )
    ssub = sp.add_subparsers(dest="scenes_command", metavar="ACTION")
    gp = ssub.add_parser(
        "generate",
        help="random but realistic scenes",
        description="Random scenes: 11 marks on 3 faces, both ends in view, "
        "an occlusion constraint that holds at both ends "
        "(scenes/generator.py).",
    )
    gp.add_argument("--count", type=int, required=True, help="how many scenes")
    gp.add_argument("--seed", type=int, default=0, help="random seed (>= 0; reproducible)")
    gp.add_argument("--out", required=True, metavar="DIR", help="output folder")
    gp.add_argument(
        "--kind",
        choices=KINDS,
        default="mixed",
        help="mixed (default), hard (large rotations and rolls), occlusion "
        "(the straight-line path breaks the occlusion constraint)",
    )
    gp.set_defaults(func=_cmd_generate)
    sp.set_defaults(func=lambda args: (sp.print_help(), 2)[1])
