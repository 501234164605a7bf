"""The cost model of a request: the limits on its work and memory, and its time budget.

What a plan costs grows with four figures of the request (``docs/service.md``):

- ``n``, the marks (at most ``MAX_MARKS``);
- ``E``, the polygon edges of all occlusion constraints (``Σ_k |polygon_k|``);
- ``N``, the samples of the path: at least ``|Υ_i| / ε + 1`` (the field moves at most
  ``ε`` a step), at most ``max_iterations + 1`` plus the samples inserted to repair the
  splines;
- the NLP of refine / rescue: ``KNOTS x (5 n + K)`` constraint rows over expressions of
  ``n + 2 E`` terms a knot.

Limits, each checked before the work it bounds is allocated:

- **response size:** ``N x (15 n + 8)`` numbers at most ``MAX_RESPONSE_NUMBERS``: the
  response's arrays are ``times`` and ``spline.breaks`` (N each), ``features`` (2nN),
  ``rho`` (nN), ``camera_path`` (6N) and the spline coefficients (8n(N-1) + 4n(N-1)).
  JSON writes a float64 in at most 24 characters plus a separator and brackets, so the cap
  keeps every response under
  ``MAX_RESPONSE_BYTES`` (32 MiB) in any encoding (base64: 10.7 bytes a number; MessagePack
  raw: 8).  The bound is checked on the lower bound of ``N`` before the potential field
  runs, and on the actual ``N`` as the path grows (the field's sample list, the inserted
  samples, the densified NLP path): ``too_expensive`` as soon as it is exceeded;
- **NLP size:** ``n + 2 E`` at most ``MAX_NLP_SIZE`` for refine or rescue (building the
  solver is one uninterruptible call whose time and memory grow linearly with it: about
  20 ms and 2 MB a unit here);
- **working memory:** batched polygon distances are evaluated in chunks of at most
  ``CHUNK_BYTES`` of temporaries (:func:`chunk_rows`).

The time budget (:class:`Budget`) is checked in every phase: reconstruction, potential
field (every 64 steps), spline fitting and checking (every chunk), sample insertion, NLP
(before the build, before the solve, IPOPT's own wall-time cap set to what is left, after).
"""

from __future__ import annotations

import math
import threading
import time
from typing import Any

from .errors import PlanningFailed, TooExpensive

#: Numbers in a response's arrays (see the module docstring): < 32 MiB in any encoding.
MAX_RESPONSE_NUMBERS = 1_000_000
#: What MAX_RESPONSE_NUMBERS guarantees for a whole response (JSON lists, the largest).
MAX_RESPONSE_BYTES = 32 * 1024 * 1024
#: Largest ``n + 2 E`` for which the NLP (refine, rescue) is built.
MAX_NLP_SIZE = 128
#: Bytes of temporaries one chunk of a batched distance evaluation may take.
CHUNK_BYTES = 16 * 1024 * 1024


def numbers_per_sample(n: int) -> int:
    """Numbers the response holds per sample of a plan of ``n`` marks (module docstring)."""
    return 15 * n + 8


def max_samples(n: int) -> int:
    """The most samples a plan of ``n`` marks may have (the response-size cap)."""
    return max(2, MAX_RESPONSE_NUMBERS // numbers_per_sample(n))


def check_samples(count: int, n: int, what: str, cap: int | None = None) -> None:
    """:class:`TooExpensive` if a path of ``count`` samples of ``n`` marks exceeds the
    response-size cap (or ``cap``, when given); ``what`` says where the figure comes from."""
    cap = max_samples(n) if cap is None else cap
    if count > cap:
        raise TooExpensive(
            f"{what} needs {count} samples; with {n} marks a plan may have at most {cap} "
            f"(the response is capped at {MAX_RESPONSE_NUMBERS} numbers, "
            f"{numbers_per_sample(n)} a sample): use a larger step",
            limit="samples",
            value=count,
            maximum=cap,
        )


def min_samples(path_length: float, step: float) -> int:
    """A lower bound on the samples of any path of the potential field from ``Υ_i`` to 0:
    the field moves at most ``step`` a step, so it needs ``|Υ_i| / step`` steps."""
    return int(math.ceil(path_length / step - 1e-9)) + 1


def nlp_size(n: int, edges: int) -> int:
    """The NLP size ``n + 2 E`` of ``n`` marks and ``E`` polygon edges."""
    return n + 2 * edges


def check_nlp_size(n: int, occlusions: Any, kind: str) -> None:
    """:class:`TooExpensive` if the NLP of ``kind`` ('refine', 'rescue') over ``n`` marks and
    the occlusion constraints ``occlusions`` (each with a ``polygon``) is too large."""
    edges = sum(len(c.polygon) for c in occlusions)
    size = nlp_size(n, edges)
    if size > MAX_NLP_SIZE:
        raise TooExpensive(
            f"the {kind} NLP of {n} marks and {edges} polygon edges has size n + 2E = "
            f"{size}, above the limit {MAX_NLP_SIZE}",
            limit="nlp_size",
            value=size,
            maximum=MAX_NLP_SIZE,
        )


def chunk_rows(bytes_per_row: int) -> int:
    """How many rows of ``bytes_per_row`` temporaries fit in ``CHUNK_BYTES`` (at least 1)."""
    return max(1, CHUNK_BYTES // max(1, bytes_per_row))


class Budget:
    """The time budget of one plan, and its cancellation.

    timeout: seconds from now (None: no limit); cancel: an event another thread sets to
    stop the plan (the service sets it when the client has gone).  :meth:`check` raises
    :class:`PlanningFailed` with reason ``timeout`` or ``cancelled``; the planner calls it
    between and inside its phases, so a plan stops within one step of its limit.
    """

    __slots__ = ("deadline", "cancel", "timeout")

    def __init__(self, timeout: float | None = None, cancel: threading.Event | None = None) -> None:
        self.timeout = timeout
        self.deadline = None if timeout is None else time.perf_counter() + timeout
        self.cancel = cancel

    def remaining(self) -> float:
        """Seconds left (``inf`` without a limit, 0 once cancelled)."""
        if self.cancel is not None and self.cancel.is_set():
            return 0.0
        if self.deadline is None:
            return math.inf
        return max(0.0, self.deadline - time.perf_counter())

    def expired(self) -> bool:
        """Whether the plan must stop now."""
        if self.cancel is not None and self.cancel.is_set():
            return True
        return self.deadline is not None and time.perf_counter() > self.deadline

    def check(self, stage: str, **details: object) -> None:
        """Raise :class:`PlanningFailed` (``timeout`` / ``cancelled``) if the plan must stop;
        ``stage`` names the phase in the message."""
        if self.cancel is not None and self.cancel.is_set():
            raise PlanningFailed(f"planning was cancelled ({stage})", reason="cancelled", **details)
        if self.deadline is not None and time.perf_counter() > self.deadline:
            raise PlanningFailed(
                f"planning exceeded its time budget of {self.timeout:g} s ({stage})",
                reason="timeout",
                **details,
            )


#: A budget that never expires.
UNLIMITED = Budget()


def check_request_cost(request: Any) -> None:
    """The limits a request can be held to before any work: :class:`TooExpensive` for a
    ``refine`` whose NLP is above ``MAX_NLP_SIZE``.  request: a
    :class:`~vsplan.planner.request.PlanRequest` (typed loosely: this module imports no
    other planner module but the errors)."""
    if request.refine:
        check_nlp_size(len(request.initial), request.occlusions, "refine")
