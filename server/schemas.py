"""The JSON contract of ``POST /plan`` as pydantic models, for the OpenAPI document
(``/openapi.json``, ``/docs``) with every field's unit and default, and what the document
says of the routes' other answers (``PLAN_RESPONSES``, ``PLAN_REQUEST_BODY``,
:func:`openapi_document`).

The models document; they do not decide.  The service hands the body to the planner's one
validator (``vsplan.planner.request``), so that a document gets the same answer over HTTP
as from ``plan(dict)`` and ``vsplan plan``.  The request models are strict (no coercion,
like the validator) and carry its limits; the validator checks more than a schema can say
(marks inside the image, index ranges against n, the cost model).
"""

from __future__ import annotations

import json
from typing import Annotated, Any, Literal

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from pydantic import BaseModel, ConfigDict, Field, StrictBool

from vsplan.planner.camera import MAX_PIXELS, MIN_PIXELS
from vsplan.planner.request import (
    DEFAULTS,
    FRAME_PERIOD_RANGE,
    MAX_ITERATIONS,
    MAX_LIMIT,
    MAX_MARKS,
    MAX_NOISE_PX,
    MAX_OCCLUSIONS,
    STEP_RANGE,
)

Finite = Annotated[float, Field(allow_inf_nan=False)]
Pixel = Annotated[list[Finite], Field(min_length=2, max_length=2, description="[u, v] pixels")]
Index = Annotated[int, Field(ge=0, lt=MAX_MARKS)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


class CameraModel(_Strict):
    """Pinhole intrinsics: ``u = fx x + skew y + cx``, ``v = fy y + cy``."""

    fx: Finite = Field(ge=MIN_PIXELS, description="focal length along u, pixels")
    fy: Finite = Field(ge=MIN_PIXELS, description="focal length along v, pixels")
    cx: Finite = Field(description="principal point u, pixels")
    cy: Finite = Field(description="principal point v, pixels")
    skew: Finite = Field(0.0, description="skew, pixels")
    width: int = Field(
        ge=MIN_PIXELS, le=MAX_PIXELS, description="image width, pixels (0 <= u <= width)"
    )
    height: int = Field(
        ge=MIN_PIXELS, le=MAX_PIXELS, description="image height, pixels (0 <= v <= height)"
    )


class VisibilityModel(_Strict):
    """The visibility barrier V1 (paper §3.5.1)."""

    enabled: bool = Field(DEFAULTS["visibility"]["enabled"], description="V1 on/off")
    margin: Finite = Field(
        DEFAULTS["visibility"]["margin"],
        gt=0,
        description="alpha, pixels: V1 acts closer than this to a limit",
    )
    weight: Finite = Field(DEFAULTS["visibility"]["weight"], gt=0, description="gamma")


class OcclusionModel(_Strict):
    """A self-occlusion constraint (paper §3.5.2, eq. 21)."""

    point: Index = Field(description="the mark that must stay out of the polygon")
    polygon: list[Index] = Field(
        min_length=3, max_length=MAX_MARKS, description="marks forming the polygon, in order"
    )
    min_distance: Finite = Field(ge=0, description="zeta, pixels: signed distance >= this")
    influence: Finite = Field(
        DEFAULTS["occlusion"]["influence"], gt=0, description="l, pixels: V2 acts below zeta + l"
    )
    weight: Finite = Field(DEFAULTS["occlusion"]["weight"], gt=0, description="chi")


Limit = Annotated[float, Field(gt=0, le=MAX_LIMIT, allow_inf_nan=False)]


class TimingModel(_Strict):
    """The timing law (``docs/timing-law.md``)."""

    law: Literal["rest_to_rest", "constant_speed"] = Field(
        DEFAULTS["timing"]["law"],
        description="rest_to_rest: time-optimal under the limits, starting and ending at "
        "rest; constant_speed: the paper's law (one full step per frame period)",
    )
    d_star: Limit = Field(
        DEFAULTS["timing"]["d_star"],
        description="estimate of d*, meters (converts the linear limits)",
    )
    max_speed: list[Limit] = Field(
        DEFAULTS["timing"]["max_speed"],
        min_length=2,
        max_length=2,
        description="[m/s, rad/s] of the camera twist",
    )
    max_acceleration: list[Limit] = Field(
        DEFAULTS["timing"]["max_acceleration"],
        min_length=2,
        max_length=2,
        description="[m/s^2, rad/s^2] of the camera twist",
    )
    max_image_speed: Limit = Field(
        DEFAULTS["timing"]["max_image_speed"], description="px/s of any mark"
    )


class PlanRequestModel(_Strict):
    """A planning request (``docs/api.md``)."""

    camera: CameraModel = Field(description="intrinsics and image size, pixels")
    initial: list[Pixel] = Field(
        min_length=4,
        max_length=MAX_MARKS,
        description="the n marks in the initial image, [u, v] pixels (u along the rows, "
        "v down the columns; or normalized (x, y) with coordinates: normalized): n >= 4 "
        "with a plane of 4 or more marks, n >= 8 otherwise",
    )
    desired: list[Pixel] = Field(
        min_length=4,
        max_length=MAX_MARKS,
        description="the same n marks in the desired image, in the same order",
    )
    coordinates: Literal["pixels", "normalized"] = Field(
        "pixels",
        description="pixels: initial and desired are [u, v] pixels; normalized: they are "
        "(x, y) = (X/Z, Y/Z) (ViSP's vpFeaturePoint), converted with the camera "
        "(u = fx x + skew y + cx, v = fy y + cy); the response is in pixels either way",
    )
    plane: list[Index] | None = Field(
        None,
        max_length=MAX_MARKS,
        description=">= 4 marks on the reference plane (homography route), exactly 3 "
        "(general target, n >= 8), or null (general target, triple chosen)",
    )
    visibility: VisibilityModel = Field(
        default_factory=lambda: VisibilityModel.model_validate({}),
        description="the visibility barrier V1",
    )
    occlusions: list[OcclusionModel] = Field(
        default_factory=list,
        max_length=MAX_OCCLUSIONS,
        description="self-occlusion constraints (V2)",
    )
    step: Finite = Field(
        DEFAULTS["step"],
        ge=STEP_RANGE[0],
        le=STEP_RANGE[1],
        description="epsilon, the length of a full step, in Upsilon units",
    )
    frame_period: Finite = Field(
        DEFAULTS["frame_period"],
        ge=FRAME_PERIOD_RANGE[0],
        le=FRAME_PERIOD_RANGE[1],
        description="T, seconds per full step",
    )
    boundary: Literal["natural", "clamped"] | None = Field(
        None,
        description="spline end conditions of the constant_speed law (null: natural); "
        "the rest_to_rest law is clamped ('natural' is refused with it)",
    )
    max_iterations: int = Field(
        DEFAULTS["max_iterations"],
        ge=1,
        le=MAX_ITERATIONS,
        description="bound on potential-field steps",
    )
    seed: int = Field(
        DEFAULTS["seed"], ge=0, lt=2**63, description="seed of the escape's random component"
    )
    max_residual_px: Finite = Field(
        DEFAULTS["max_residual_px"],
        gt=0,
        description="largest accepted RMS reconstruction residual, pixels",
    )
    refine: StrictBool = Field(
        DEFAULTS["refine"],
        description="smooth the potential-field path with the CasADi NLP "
        "(barriers as hard constraints); method 'refined' if "
        "that lowers the smoothness cost",
    )
    noise_px: Finite = Field(
        DEFAULTS["noise_px"],
        ge=0,
        le=MAX_NOISE_PX,
        description="declared sigma of the pixel measurements; the "
        "safety clearances are 0.5 + 3 sigma px and, when "
        "max_residual_px is not given, it is max(1, 2.5 "
        "sigma)",
    )
    timing: TimingModel = Field(
        default_factory=lambda: TimingModel.model_validate({}), description="the timing law"
    )
    rescue: StrictBool = Field(
        DEFAULTS["rescue"],
        description="when the potential field ends in a local minimum or "
        "runs out of iterations, solve the NLP from the "
        "straight line instead (method 'rescued')",
    )


class EncodedArrayModel(BaseModel):
    """A numeric array in a compact encoding: the raw little-endian float64 bytes, C
    order -- base64 text in JSON (``POST /plan?arrays=base64``), a ``bin`` in a
    MessagePack response (``Accept: application/msgpack``, docs/api.md)."""

    dtype: Literal["<f8"] = Field(description="always little-endian float64")
    shape: list[int] = Field(description="the array's shape")
    data: str = Field(
        description="base64 (RFC 4648) of the C-order bytes (in MessagePack: "
        "the bytes themselves, a bin)"
    )


def _array(description: str) -> Any:
    return Field(description=description + "; an EncodedArray with ?arrays=base64")


Floats1 = list[float] | EncodedArrayModel
Floats2 = list[list[float]] | EncodedArrayModel
Floats3 = list[list[list[float]]] | EncodedArrayModel


class SplineModel(BaseModel):
    """The C2 splines of the plan in scipy's PPoly layout: ``s*(t)`` and ``rho(t)``."""

    breaks: Floats1 = _array("sample times, seconds")
    features_coefficients: Floats3 = _array(
        "scipy PPoly c (4, N-1, 2n): c[m, i] multiplies (t - breaks[i])**(3-m); "
        "columns u1, v1, u2, v2, ..."
    )
    rho_coefficients: Floats3 = _array("PPoly c (4, N-1, n)")


class ReconstructionModel(BaseModel):
    """The scaled Euclidean reconstruction (docs/reconstruction.md): the initial camera in
    F*, translations over d*."""

    rotation: list[list[float]] = Field(description="*R_i (3x3)")
    translation: list[float] = Field(description="*t_i / d*")
    normal: list[float] = Field(description="n* in F*")
    homography: list[list[float]] = Field(description="G (pixels), p_i ~ G p*")
    parallax: list[float] = Field(description="d_j / Z*_j (eq. 16)")
    plane: list[int] = Field(description="marks defining the reference plane")
    residual_px: float = Field(description="RMS reprojection residual, pixels")
    method: str = Field(description="'homography' or 'essential'")


class RefinementModel(BaseModel):
    """The CasADi NLP (docs/api.md): IPOPT's status and the smoothness cost J."""

    kind: Literal["refine", "rescue"] = Field(
        description="refine: smoothing of the potential-field path (refine: true); "
        "rescue: the NLP from the straight line after the field failed"
    )
    accepted: bool = Field(description="its path is the plan's")
    reason: str = Field(description="why it was not accepted ('' if it was)")
    status: str = Field(description="IPOPT return status")
    success: bool = Field(description="IPOPT converged")
    iterations: int = Field(description="IPOPT iterations")
    cost_before: float = Field(description="J of the starting path (resampled to the knots)")
    cost_after: float = Field(description="J of the solution")
    solve_ms: float = Field(description="IPOPT's wall time, ms")
    build_ms: float = Field(description="building the solver, 0 when it was cached")


class DiagnosticsModel(BaseModel):
    """How the plan was made and how close it comes to its constraints."""

    iterations: int = Field(description="potential-field steps taken (0 for a rescued path)")
    planning_ms: float = Field(description="in-process planning time, ms")
    min_border_px: float = Field(description="smallest mark-to-image-limit distance, pixels")
    min_occlusion_px: list[float] = Field(description="per occlusion, smallest distance")
    escapes: int = Field(description="local-minimum escapes made")
    margin_px: float = Field(description="smallest alpha used, pixels")
    influence_px: list[float] = Field(description="l used per occlusion, pixels")
    inserted_samples: int = Field(description="samples inserted to keep the splines feasible")
    refinement: RefinementModel | None = Field(
        None, description="the NLP solve (refine or rescue), null when none ran"
    )
    timing: dict[str, Any] | None = Field(
        None,
        description="the timing law: law, boundary, and for rest_to_rest its limits, "
        "the peaks measured on the splines (speed [m/s, rad/s], "
        "acceleration [m/s^2, rad/s^2], image_speed px/s, path_speed) and "
        "the uniform stretch applied",
    )
    rounded_samples: int = Field(0, description="samples moved by the corner rounding")


class PlanResponseModel(BaseModel):
    """A feasible plan (``docs/api.md``)."""

    status: Literal["ok"] = Field(description="always ok: errors have their own body")
    method: Literal["potential_field", "refined", "rescued"] = Field(
        description="how the camera path was obtained: the potential field, smoothed by "
        "the NLP (refine), or the NLP from the straight line after the field failed"
    )
    times: Floats1 = _array("(N,) seconds")
    features: Floats3 = _array("(N, n, 2) pixels")
    rho: Floats2 = _array("(N, n) Z / d*")
    camera_path: Floats2 = _array("(N, 6) [t/d*, u theta] in F*")
    spline: SplineModel
    reconstruction: ReconstructionModel
    diagnostics: DiagnosticsModel
    warnings: list[str] = Field(
        description="what the planner changed or noticed without refusing: a margin "
        "narrowed at an end, an ambiguous reconstruction, a refinement not used"
    )


class ErrorDetailModel(BaseModel):
    """Every error of the service: ``code`` says what went wrong, ``field`` names the faulty
    request field (null if none), ``reason`` refines ``planning_failed`` and ``timeout``;
    some codes add keys (``too_expensive``: ``limit``, ``value``, ``maximum``)."""

    model_config = ConfigDict(extra="allow")
    code: Literal[
        "invalid_json",
        "payload_too_large",
        "unsupported_media_type",
        "invalid_input",
        "degenerate_configuration",
        "reconstruction_failed",
        "planning_failed",
        "too_expensive",
        "timeout",
        "overloaded",
        "request_timeout",
        "not_found",
        "method_not_allowed",
        "http_error",
        "bad_request",
        "internal_error",
    ] = Field(
        description="400 invalid_json; 413 payload_too_large; 415 unsupported_media_type; "
        "422 invalid_input, degenerate_configuration, reconstruction_failed, "
        "planning_failed, too_expensive; 503 timeout, overloaded; 408 "
        "request_timeout; 404 not_found; 405 method_not_allowed"
    )
    message: str = Field(description="for a person; at most ~2000 characters")
    field: str | None = Field(description="the request field at fault, e.g. 'initial[3]'")
    reason: (
        Literal[
            "local_minimum",
            "max_iterations",
            "infeasible_endpoint",
            "spline_violation",
            "numerical_error",
            "timeout",
            "overloaded",
        ]
        | None
    ) = Field(
        description="planning_failed: local_minimum (the field stopped short of the goal), "
        "max_iterations, infeasible_endpoint (an end breaks a constraint), "
        "spline_violation (no spline keeps the constraints), numerical_error; 503 "
        "timeout: timeout; 503 overloaded: overloaded; null for every other code"
    )


class ErrorModel(BaseModel):
    """The body of every error response."""

    detail: ErrorDetailModel


class HealthModel(BaseModel):
    status: Literal["ok"] = Field(description="the service answers")
    version: str = Field(description="vsplan's version")


#: The media type of a plan in MessagePack (``Accept: application/msgpack``, docs/api.md).
MSGPACK = "application/msgpack"

#: The answers of ``POST /plan`` besides its JSON plan, as the OpenAPI document lists them.
PLAN_RESPONSES: dict[int | str, dict[str, Any]] = {
    400: {"model": ErrorModel, "description": "the body is not JSON (invalid_json)"},
    413: {"model": ErrorModel, "description": "request body too large"},
    415: {"model": ErrorModel, "description": "Content-Type is not application/json"},
    422: {
        "model": ErrorModel,
        "description": "invalid request, too expensive, or no plan (docs/api.md)",
    },
    503: {
        "model": ErrorModel,
        "description": "time budget exceeded (timeout), or no planning slot (overloaded)",
    },
    200: {
        "content": {
            MSGPACK: {
                "schema": {
                    "type": "string",
                    "format": "binary",
                    "description": (
                        "with Accept: application/msgpack -- the same document as "
                        "MessagePack, each numeric array {dtype: '<f8', shape, "
                        "data: raw C-order bytes (bin)} (docs/api.md)"
                    ),
                }
            }
        }
    },
}

#: The request body of ``POST /plan`` in the OpenAPI document: the handler reads the raw
#: body (the planner's validator decides), so FastAPI would not describe it.
PLAN_REQUEST_BODY: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "content": {
            "application/json": {"schema": {"$ref": "#/components/schemas/PlanRequestModel"}}
        },
    }
}


#: The small request of the documents' examples: mixed-1-007's marks with a coarse step
#: and no occlusion constraint, whose plan has 5 samples (a real answer, short to read).
SMALL_EXAMPLE = ("mixed-1-007", {"step": 0.25, "occlusions": []})


def examples() -> dict[str, Any]:
    """The examples of ``POST /plan``: requests (paper-like, with its occlusion constraint;
    the small one), the plan of the small one, and a real 422 -- each made now, by the
    planner and the service's own error mapping, so they cannot drift from the contract."""
    from vsplan.planner.errors import PlanningError
    from vsplan.planner.pipeline import plan
    from vsplan.scenes import load, planner_view

    from .app import planning_error_response

    paper = planner_view(load("paper-like"))
    name, changes = SMALL_EXAMPLE
    small = {**planner_view(load(name)), **changes}
    outside = {**small, "initial": [[-20.0, 100.0], *small["initial"][1:]]}
    try:
        plan(outside)
    except PlanningError as exc:
        error = json.loads(bytes(planning_error_response(exc, 0.0).body))
    return {
        "requests": {
            "paper-like": {
                "summary": "the shipped paper-like scene: 11 marks, 3 faces, one occlusion",
                "value": paper,
            },
            "small": {"summary": f"{name}, a coarse step (a plan of 5 samples)", "value": small},
        },
        "plan": {
            "summary": f"the plan of the small request ({name})",
            "value": plan(small).to_dict(),
        },
        "error": {"summary": "a mark outside the image", "value": error},
    }


def openapi_document(app: FastAPI) -> dict[str, Any]:
    """The OpenAPI document of ``app`` (built once, then cached on it), with
    ``PlanRequestModel`` and the models it uses among its component schemas, and the
    examples of ``POST /plan`` (:func:`examples`)."""
    if app.openapi_schema is None:
        doc = get_openapi(
            title=app.title, version=app.version, description=app.description, routes=app.routes
        )
        schemas = doc.setdefault("components", {}).setdefault("schemas", {})
        req = PlanRequestModel.model_json_schema(ref_template="#/components/schemas/{model}")
        schemas.update(req.pop("$defs", {}))
        schemas["PlanRequestModel"] = req
        ex = examples()
        post = doc["paths"]["/plan"]["post"]
        post["requestBody"]["content"]["application/json"]["examples"] = ex["requests"]
        post["responses"]["200"]["content"]["application/json"]["examples"] = {"small": ex["plan"]}
        post["responses"]["422"]["content"]["application/json"]["examples"] = {
            "outside": ex["error"]
        }
        app.openapi_schema = doc
    return app.openapi_schema
