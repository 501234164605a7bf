"""How much of a plan is the compiled kernels' own work, and how much the interpreter's.

    python bench/kernel_share.py [--scenes 30] [--repeat 5]

For the shipped scenes and generated ``mixed``, ``hard`` and ``occlusion`` scenes (seed 1,
as ``bench/versus.py``), each ``plan(request)`` (default options) is timed ``--repeat``
times after a warm-up, then run ``--repeat`` times more under cProfile to sum the time
spent in calls of the planner's compiled functions (every numba dispatcher of the
modules of ``planner/jit.py``'s ``COMPILED_MODULES``: their own time, numba's argument
dispatch included).  Prints per set, medians over the requests of the per-request
medians: the plan's time, the kernels' time and their share, and the largest kernels.

The kernels' time is a floor for the whole ``plan()`` call with the present algorithms: a
planner with no interpreted code at all would still spend it.  Compare it with a tenth of
another planner's p50 (``bench/versus.py``) to see whether a 10x target can be reached by
compiling the rest, or needs less work in the kernels themselves.
"""

from __future__ import annotations

import argparse
import cProfile
import importlib
import pstats
import time
from collections import defaultdict

import numpy as np
from numba.core.registry import CPUDispatcher

from vsplan.planner.jit import COMPILED_MODULES
from vsplan.planner.pipeline import plan
from vsplan.planner.request import PlanRequest
from vsplan.scenes import load, names, planner_view
from vsplan.scenes.generator import generate


def _kernels() -> set[tuple[str, int, str]]:
    """cProfile's keys (file, first line, name) of every compiled function of the planner."""
    keys = set()
    for file in COMPILED_MODULES:
        module = importlib.import_module(f"vsplan.planner.{file.removesuffix('.py')}")
        for obj in vars(module).values():
            if isinstance(obj, CPUDispatcher):
                code = obj.py_func.__code__
                keys.add((code.co_filename, code.co_firstlineno, code.co_name))
    return keys


def _measure(req: PlanRequest, repeat: int, kernels: set) -> tuple[float, float, dict]:
    """Median wall ms of ``plan(req)``, median ms in the kernels, and ms per kernel."""
    plan(req)
    wall = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        plan(req)
        wall.append((time.perf_counter() - t0) * 1e3)
    inside, per = [], defaultdict(float)
    for _ in range(repeat):
        prof = cProfile.Profile()
        prof.enable()
        plan(req)
        prof.disable()
        stats = pstats.Stats(prof).stats  # type: ignore[attr-defined]
        own = {f[2]: v[2] * 1e3 for f, v in stats.items() if f in kernels}
        inside.append(sum(own.values()))
        for name, ms in own.items():
            per[name] += ms / repeat
    return float(np.median(wall)), float(np.median(inside)), per


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", type=int, default=30)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    kernels = _kernels()
    sets = {"shipped": [planner_view(load(n)) for n in names()]}
    for kind in ("mixed", "hard", "occlusion"):
        sets[kind] = [planner_view(s) for s in generate(args.scenes, 1, kind)]
    print(f"{len(kernels)} compiled functions; medians over the requests (ms)")
    print(f"{'set':10s} {'plan':>7s} {'kernels':>8s} {'share':>6s}  largest kernels (mean ms)")
    for name, reqs in sets.items():
        rows = [_measure(PlanRequest.from_dict(r), args.repeat, kernels) for r in reqs]
        wall = float(np.median([r[0] for r in rows]))
        inside = float(np.median([r[1] for r in rows]))
        per: dict[str, float] = defaultdict(float)
        for r in rows:
            for k, ms in r[2].items():
                per[k] += ms / len(rows)
        top = sorted(per.items(), key=lambda kv: -kv[1])[:5]
        print(
            f"{name:10s} {wall:7.2f} {inside:8.2f} {inside / wall:6.0%}  "
            + ", ".join(f"{k} {ms:.2f}" for k, ms in top)
        )


if __name__ == "__main__":
    main()
