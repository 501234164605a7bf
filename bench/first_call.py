"""The first plan of a fresh Python process against the steady ones (no warm-up).

    python bench/first_call.py [--scene paper-like] [--repeat 5]

In a new interpreter (the compiled code on numba's disk cache, as after an install and one
run): the import of ``vsplan.planner``, the first ``plan(request)`` and the median of the
next ``--repeat``; then the same with ``refine`` (the first builds the NLP's solver for
the request's shape) and with a rescue from the straight line.  Prints one JSON object
(milliseconds) and, with ``--table``, a readable line per figure.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

CHILD = r"""
import json, sys, time
t0 = time.perf_counter()
from vsplan.planner import plan
from vsplan.scenes import load, planner_view
import numpy as np
imported = (time.perf_counter() - t0) * 1e3
req = planner_view(load(sys.argv[1]))
repeat = int(sys.argv[2])
out = {"import_ms": imported}
for key, extra in (("plan", {}), ("refine", {"refine": True})):
    r = dict(req, **extra)
    t = time.perf_counter(); plan(r); first = (time.perf_counter() - t) * 1e3
    steady = []
    for _ in range(repeat):
        t = time.perf_counter(); plan(r); steady.append((time.perf_counter() - t) * 1e3)
    out[key + "_first_ms"], out[key + "_steady_ms"] = first, float(np.median(steady))
print(json.dumps(out))
"""


def measure(scene: str = "paper-like", repeat: int = 5) -> dict[str, float]:
    """The figures of a fresh interpreter (module docstring)."""
    got = subprocess.run(
        [sys.executable, "-c", CHILD, scene, str(repeat)],
        check=True,
        capture_output=True,
        text=True,
    )
    return json.loads(got.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", default="paper-like")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--table", action="store_true")
    args = ap.parse_args()
    m = measure(args.scene, args.repeat)
    if not args.table:
        print(json.dumps(m))
        return
    print(f"import vsplan.planner: {m['import_ms']:.0f} ms")
    for key in ("plan", "refine"):
        first, steady = m[f"{key}_first_ms"], m[f"{key}_steady_ms"]
        print(
            f"{key}: first {first:.0f} ms, steady p50 {steady:.0f} ms, ratio {first / steady:.2f}"
        )


if __name__ == "__main__":
    main()
