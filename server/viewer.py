"""The plan viewer (``GET /``) and the offline API documentation (``/docs``, ``/redoc``).

The viewer is one page with its script and style sheet, served from this package
(``server/static/viewer``; no build step, nothing from another host).  It loads a shipped
scene (``GET /viewer/scenes``, ``GET /viewer/scenes/{name}``) or a pasted or uploaded
request or scene file, plans it with ``POST /plan`` -- the service's one planning route,
so the viewer shows exactly what any client gets, errors included -- and asks
``POST /viewer/constraints`` for the constraint distances along the planned samples, so
that they come from the planner's own geometry (``barriers.border_clearances``,
``OcclusionGeometry``), not from a second copy in the script.  ``GET /?scene=NAME`` opens
with that scene planned.

Swagger UI and ReDoc are served from the assets of the ``fastapi-offline`` distribution
(PyPI; its ``static`` folder: ``swagger-ui-bundle.js``, ``swagger-ui.css``,
``redoc.standalone.js``, ``favicon.png``), with Google Fonts off: on an offline lab
network both pages work.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import orjson
from fastapi import APIRouter, FastAPI, Request
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles

from vsplan.planner.barriers import OcclusionGeometry, border_clearances
from vsplan.planner.camera import MAX_PIXELS
from vsplan.planner.cost_model import check_request_cost
from vsplan.planner.errors import InvalidInput, PlanningError
from vsplan.planner.request import PlanRequest, parse_json

from .app import (
    _json_media,
    error_response,
    planning_error_response,
    read_body_with,
    unsupported_media_response,
)

STATIC = Path(__file__).resolve().parent / "static"
#: The most samples ``POST /viewer/constraints`` takes (a plan has at most a few thousand).
MAX_VIEWER_SAMPLES = 50_000
#: The path of the documentation assets.
DOCS_ASSETS = "/docs-assets"
#: The pages' Content-Security-Policy: nothing from another host, whatever a script asks
#: (ReDoc's bundle shows a logo from cdn.redoc.ly: the browser does not fetch it, and
#: ReDoc hides the missing image); inline scripts for Swagger UI's and ReDoc's start-up.
CSP = (
    "default-src 'self'; script-src 'self' 'unsafe-inline'; style-src 'self' 'unsafe-inline'; "
    "img-src 'self' data: blob:; worker-src 'self' blob:; connect-src 'self'; "
    "font-src 'self' data:; frame-ancestors 'self'"
)

routes = APIRouter(include_in_schema=False)


def docs_assets() -> Path:
    """The folder of Swagger UI's and ReDoc's files in the ``fastapi-offline`` package."""
    return Path(str(resources.files("fastapi_offline") / "static"))


@routes.get("/")
async def viewer_page() -> FileResponse:
    """The viewer's page (HTML, 200, no redirect; its query ``scene=NAME`` is read by the
    page's script)."""
    return FileResponse(
        STATIC / "viewer" / "index.html",
        media_type="text/html",
        headers={"content-security-policy": CSP},
    )


@routes.get("/viewer/scenes")
async def viewer_scenes() -> dict[str, Any]:
    """The shipped scenes' names and the fields of a scene file a request takes."""
    from vsplan.scenes import PLANNER_FIELDS, names

    return {"names": names(), "planner_fields": list(PLANNER_FIELDS)}


@routes.get("/viewer/scenes/{name}")
async def viewer_scene(name: str) -> Response:
    """A shipped scene: its request (``planner_view``) and its faces; 404 for another name."""
    from vsplan.scenes import load, names, planner_view

    if name not in names():
        return error_response(404, "not_found", f"no shipped scene {name[:100]!r}")
    scene = load(name)
    return JSONResponse(
        {"name": name, "request": planner_view(scene), "faces": scene.get("faces", {})}
    )


@routes.post("/viewer/constraints")
async def viewer_constraints(http: Request) -> Response:
    """``{"request": <a plan request>, "features": (N, n, 2)}`` -> the constraint
    distances at each sample: ``border_px`` (N, n), each mark's smallest clearance to the
    four image limits, and ``occlusion_px`` (N, K), each occlusion constraint's signed
    distance of its mark to its polygon (pixels; ``scene-format.md``).  As ``POST /plan``:
    415 for a Content-Type other than JSON, the request validated by the planner's
    validator and its cost model (400/422 with their codes), the work in a worker thread
    for a large body (``read_body_with``: the event loop stays free)."""
    content_type = http.headers.get("content-type")
    if not _json_media(content_type):
        return unsupported_media_response(content_type or "")
    body = await http.body()
    try:
        payload = await read_body_with(_constraints, body)
    except PlanningError as exc:
        return planning_error_response(exc, timeout_s=0.0)
    return Response(payload, media_type="application/json")


def _constraints(body: bytes) -> bytes:
    """:func:`viewer_constraints`' answer to ``body`` (JSON bytes); raises the planner's
    errors."""
    data = parse_json(body)
    if not isinstance(data, dict) or set(data) != {"request", "features"}:
        raise InvalidInput("the body must be an object with 'request' and 'features'")
    req = PlanRequest.from_dict(data["request"])
    check_request_cost(req)
    px = _features(data["features"], len(req.initial))
    border = border_clearances(px, req.camera.width, req.camera.height).min(axis=-1)
    occlusion = OcclusionGeometry(req.occlusions).distances(px)
    return orjson.dumps(
        {"border_px": border, "occlusion_px": occlusion}, option=orjson.OPT_SERIALIZE_NUMPY
    )


def _features(value: Any, n: int) -> np.ndarray:
    """``value`` as an (N, n, 2) array of pixels: numbers (not booleans) within
    ``MAX_PIXELS`` in magnitude, N <= ``MAX_VIEWER_SAMPLES``."""
    shape_error = InvalidInput(
        f"features must be samples of {n} [u, v] pixel pairs (the request's {n} marks)",
        field="features",
    )
    if not isinstance(value, list) or not 0 < len(value) <= MAX_VIEWER_SAMPLES:
        raise InvalidInput(
            f"features must be a list of 1 to {MAX_VIEWER_SAMPLES} samples", field="features"
        )
    for sample in value:
        if not isinstance(sample, list) or len(sample) != n:
            raise shape_error
        for pair in sample:
            if not (
                isinstance(pair, list)
                and len(pair) == 2
                and all(isinstance(x, int | float) and not isinstance(x, bool) for x in pair)
            ):
                raise shape_error
    px = np.asarray(value, dtype=float)
    if not np.all(np.abs(px) <= MAX_PIXELS):
        raise InvalidInput(
            f"features must be finite pixels within {MAX_PIXELS:g} in magnitude",
            field="features",
        )
    return px


def docs_html(kind: str, openapi_url: str, title: str) -> HTMLResponse:
    """Swagger UI (``kind='swagger'``) or ReDoc on the package's own assets, under
    ``CSP``."""
    page = _docs_page(kind, openapi_url, title)
    page.headers["content-security-policy"] = CSP
    return page


def _docs_page(kind: str, openapi_url: str, title: str) -> HTMLResponse:
    if kind == "swagger":
        return get_swagger_ui_html(
            openapi_url=openapi_url,
            title=f"{title} - Swagger UI",
            swagger_js_url=f"{DOCS_ASSETS}/swagger-ui-bundle.js",
            swagger_css_url=f"{DOCS_ASSETS}/swagger-ui.css",
            swagger_favicon_url=f"{DOCS_ASSETS}/favicon.png",
            swagger_ui_parameters={"validatorUrl": None},  # no badge from swagger.io
        )
    return get_redoc_html(
        openapi_url=openapi_url,
        title=f"{title} - ReDoc",
        redoc_js_url=f"{DOCS_ASSETS}/redoc.standalone.js",
        redoc_favicon_url=f"{DOCS_ASSETS}/favicon.png",
        with_google_fonts=False,
    )


def mount(app: FastAPI) -> None:
    """Add the viewer, its assets and the offline documentation to ``app`` (built with
    ``docs_url=None, redoc_url=None``)."""
    app.include_router(routes)
    app.mount("/viewer/static", StaticFiles(directory=STATIC / "viewer"), name="viewer")
    app.mount(DOCS_ASSETS, StaticFiles(directory=docs_assets()), name="docs-assets")
    url = app.openapi_url or "/openapi.json"

    @app.get("/docs", include_in_schema=False)
    async def swagger() -> HTMLResponse:
        return docs_html("swagger", url, app.title)

    @app.get("/redoc", include_in_schema=False)
    async def redoc() -> HTMLResponse:
        return docs_html("redoc", url, app.title)
