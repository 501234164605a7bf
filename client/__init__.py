"""vsplan.client -- the Python SDK of the vsplan service (needs httpx, orjson, msgpack,
numpy and scipy; not FastAPI, not the planner).

    from vsplan.client import PlannerClient
    with PlannerClient("http://127.0.0.1:8000") as c:
        plan = c.plan(camera, initial, desired, plane=[0, 1, 2, 3])
"""

from .errors import PlannerError, PlanRejected, PlanTimeout, ServerUnavailable
from .plan import Plan, decode_array
from .planner_client import AsyncPlannerClient, PlannerClient, build_request

__all__ = ["AsyncPlannerClient", "Plan", "PlanRejected", "PlanTimeout", "PlannerClient",
           "PlannerError", "ServerUnavailable", "build_request", "decode_array"]
