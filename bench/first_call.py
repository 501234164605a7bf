"""The first plans of a fresh Python process against the steady ones (no call to
``warm_up``: what the import of the planner does, and nothing else).

    python bench/first_call.py [--scene paper-like] [--repeat 5] [--table]

In new interpreters (the compiled code on numba's disk cache, as after an install and one
run), each figure the first call and the median of the next ``--repeat``:

- two interpreters: the import of ``vsplan.planner`` and its ``plan`` (which loads the
  compiled code from the disk cache), the first ``plan(request)``, then
  the first ``plan`` with ``refine`` (its NLP's solver built for the request's shape) in
  one, the first rescue (the potential field cut short, ``max_iterations: 5``: the NLP
  from the straight line) in the other -- the NLP's own first-call cost, after the
  planner's compiled code has loaded;
- one interpreter each whose very first call is the ``refine`` (``refine_cold``) or the
  rescue (``rescue_cold``) request: that cost plus whatever of a first plan the import
  left (the compiled code of the planner is loaded by the import).

Prints one JSON object (milliseconds) and, with ``--table``, a readable line per figure.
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
kinds = {"plan": {}, "refine": {"refine": True}, "rescue": {"max_iterations": 5}}
out = {"import_ms": imported}
for key in sys.argv[3:]:
    r = dict(req, **kinds[key.removesuffix("_cold")])
    t = time.perf_counter(); got = plan(r); first = (time.perf_counter() - t) * 1e3
    assert key.startswith("plan") or got.diagnostics.refinement.accepted, key
    steady = []
    for _ in range(repeat):
        t = time.perf_counter(); plan(r); steady.append((time.perf_counter() - t) * 1e3)
    out[key + "_first_ms"], out[key + "_steady_ms"] = first, float(np.median(steady))
print(json.dumps(out))
"""

#: the figures: (interpreter's calls in order), one interpreter each
RUNS = (("plan", "refine"), ("plan", "rescue"), ("refine_cold",), ("rescue_cold",))


def measure(scene: str = "paper-like", repeat: int = 5) -> dict[str, float]:
    """The figures of a fresh interpreter (module docstring)."""
    out: dict[str, float] = {}
    for calls in RUNS:
        got = subprocess.run(
            [sys.executable, "-c", CHILD, scene, str(repeat), *calls],
            check=True,
            capture_output=True,
            text=True,
        )
        figures = json.loads(got.stdout.strip().splitlines()[-1])
        for key, value in figures.items():  # the first interpreter's plan and import
            out.setdefault(key, value)
    return out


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
    for key in ("plan", "refine", "rescue", "refine_cold", "rescue_cold"):
        first, steady = m[f"{key}_first_ms"], m[f"{key}_steady_ms"]
        print(
            f"{key}: first {first:.0f} ms, steady p50 {steady:.0f} ms, ratio {first / steady:.2f}"
        )


if __name__ == "__main__":
    main()
