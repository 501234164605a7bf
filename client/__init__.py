"""vsplan.client -- the Python SDK of the vsplan service (needs httpx, orjson, msgpack,
numpy and scipy; not FastAPI, not the planner).

    from vsplan.client import PlannerClient
    with PlannerClient("http://127.0.0.1:8000") as c:
        plan = c.plan(camera, initial, desired, plane=[0, 1, 2, 3])

Exceptions: ``errors.py`` (every failure of an exchange is a ``PlannerError``); the retry
policy: ``planner_client.py``.
"""

from .errors import (
    MalformedResponse,
    PlannerError,
    PlanRejected,
    PlanTimeout,
    ResponseLost,
    ServerUnavailable,
)
from .plan import Plan, decode_array
from .planner_client import AsyncPlannerClient, PlannerClient
from .request import build_request, camera_from_matrix

__all__ = [
    "AsyncPlannerClient",
    "MalformedResponse",
    "Plan",
    "PlanRejected",
    "PlanTimeout",
    "PlannerClient",
    "PlannerError",
    "ResponseLost",
    "ServerUnavailable",
    "build_request",
    "camera_from_matrix",
    "decode_array",
]
