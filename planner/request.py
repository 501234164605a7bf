"""The request contract: strict JSON parsing, the request's fields, defaults and limits,
and its validation -- the one validator of every entry point.

``parse_json`` reads a document and ``PlanRequest.from_dict`` decides on it; ``plan(dict)``,
``vsplan plan`` and ``POST /plan`` all go through these two, so that the same document gets
the same answer everywhere (docs/api.md, docs/service.md).  Nothing is coerced: a string is
never read as a number, a number never as a boolean, a non-integral float never as an index
(an integer where a real is expected is fine).  Messages never echo more than a short
excerpt of a value.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np
import orjson

from .barriers import OcclusionConstraint, border_clearances
from .camera import Camera
from .errors import InvalidInput, InvalidJSON, finite_number, show, show_names
from .timing_spec import BOUNDARIES, LAWS, Boundary, LawName

#: Defaults of the request (documented in docs/api.md).
DEFAULTS: dict[str, Any] = {
    "visibility": {"enabled": True, "margin": 40.0, "weight": 1.0},
    "occlusion": {"influence": 20.0, "weight": 1.0},
    "step": 0.01,
    "frame_period": 0.04,
    "boundary": "natural",
    "max_iterations": 20000,
    "seed": 0,
    "max_residual_px": 1.0,
    "refine": False,
    "rescue": True,
    "noise_px": 0.0,
    "timing": {
        "law": "rest_to_rest",
        "d_star": 1.0,
        "max_speed": [0.25, 1.0],
        "max_acceleration": [0.5, 2.0],
        "max_image_speed": 300.0,
    },
}
MAX_MARKS = 256
#: Most occlusion constraints a request may hold.
MAX_OCCLUSIONS = 64
MAX_ITERATIONS = 100_000
#: Accepted ranges of the numeric request fields (beyond them floats lose the plan).
STEP_RANGE = (1e-4, 0.25)
FRAME_PERIOD_RANGE = (1e-4, 10.0)
#: Largest accepted declared noise (pixels) and timing limit (any unit).
MAX_NOISE_PX = 50.0
MAX_LIMIT = 1e6
#: The safety clearance (pixels) of the samples: ``SAFETY_PX + SAFETY_SIGMAS * noise_px``.
SAFETY_PX = 0.5
SAFETY_SIGMAS = 3.0
#: Without an explicit ``max_residual_px``, the accepted residual grows with the noise:
#: ``max(DEFAULTS["max_residual_px"], RESIDUAL_SIGMAS * noise_px)``.
RESIDUAL_SIGMAS = 2.5
#: The fields of a request object (any other is refused).
_REQUEST_FIELDS = (
    "camera",
    "initial",
    "desired",
    "plane",
    "visibility",
    "occlusions",
    "step",
    "frame_period",
    "boundary",
    "max_iterations",
    "seed",
    "max_residual_px",
    "refine",
    "rescue",
    "noise_px",
    "timing",
    "coordinates",
)
#: The values of the request's ``coordinates``: ``initial`` and ``desired`` in pixels (the
#: default), or in normalized coordinates ``(x, y) = (X/Z, Y/Z)`` (ViSP's
#: ``vpFeaturePoint``), converted to pixels with the camera (``u = fx x + skew y + cx``).
COORDINATES = ("pixels", "normalized")


@dataclass(frozen=True)
class Timing:
    """The timing law: ``law`` ``"rest_to_rest"`` (default) or ``"constant_speed"`` (the
    paper's); for the rest-to-rest law, ``d_star`` d̂* (meters, converts the linear
    limits), ``max_speed`` (m/s, rad/s), ``max_acceleration`` (m/s², rad/s²) of the camera
    twist and ``max_image_speed`` (px/s) of any mark (``docs/timing-law.md``)."""

    law: LawName = DEFAULTS["timing"]["law"]
    d_star: float = DEFAULTS["timing"]["d_star"]
    max_speed: tuple[float, float] = tuple(DEFAULTS["timing"]["max_speed"])
    max_acceleration: tuple[float, float] = tuple(DEFAULTS["timing"]["max_acceleration"])
    max_image_speed: float = DEFAULTS["timing"]["max_image_speed"]


@dataclass(frozen=True)
class Visibility:
    """V1 settings: ``enabled``; ``margin`` α (pixels); ``weight`` γ (dimensionless)."""

    enabled: bool = DEFAULTS["visibility"]["enabled"]
    margin: float = DEFAULTS["visibility"]["margin"]
    weight: float = DEFAULTS["visibility"]["weight"]


@dataclass(frozen=True, eq=False)
class PlanRequest:
    """A planning request.

    camera: intrinsics; initial, desired: (n, 2) pixels of the same n marks;
    plane: indices of the marks on the reference plane Π (>= 4: homography; 3: general
    target with that plane; None: general target, triple chosen by the planner);
    visibility: V1 settings; occlusions: V2 constraints; step: ε (Υ units);
    frame_period: T (seconds per full step); boundary: "natural" | "clamped";
    max_iterations: bound on potential-field steps; seed: of the escape's random component;
    max_residual_px: largest RMS reprojection residual (pixels) of the reconstruction that is
    accepted as a rigid motion (above: ``reconstruction_failed``); noise_px: the declared σ
    of the pixel measurements (the safety clearances grow with it); timing: the timing law
    (``boundary`` applies to the ``constant_speed`` law only: rest-to-rest is clamped).
    Validated on construction; the pixel arrays are stored as read-only copies.
    """

    camera: Camera
    initial: np.ndarray
    desired: np.ndarray
    plane: tuple[int, ...] | None = None
    visibility: Visibility = field(default_factory=Visibility)
    occlusions: tuple[OcclusionConstraint, ...] = ()
    step: float = DEFAULTS["step"]
    frame_period: float = DEFAULTS["frame_period"]
    boundary: Boundary = DEFAULTS["boundary"]
    max_iterations: int = DEFAULTS["max_iterations"]
    seed: int = DEFAULTS["seed"]
    max_residual_px: float = DEFAULTS["max_residual_px"]
    refine: bool = DEFAULTS["refine"]
    rescue: bool = DEFAULTS["rescue"]
    noise_px: float = DEFAULTS["noise_px"]
    timing: Timing = field(default_factory=Timing)

    @property
    def safety_px(self) -> float:
        """The clearance (pixels) every sample keeps from an image limit and from ζ."""
        return SAFETY_PX + SAFETY_SIGMAS * self.noise_px

    def __post_init__(self) -> None:
        _validate(self)

    @classmethod
    def from_dict(cls, data: Any) -> PlanRequest:
        """Parse and validate the JSON request; raises :class:`InvalidInput` naming the field.

        The fields are read (types) in the order below, the first malformed one raising,
        then the request is validated (values, :func:`_validate`) on construction.
        """
        _check_request_fields(data)
        camera = Camera.from_dict(data["camera"])
        initial = _pixels(data["initial"], "initial")
        desired = _pixels(data["desired"], "desired")
        normalized = _coordinates(data.get("coordinates", "pixels")) == "normalized"
        if normalized:
            initial, desired = camera.to_pixels(initial), camera.to_pixels(desired)
        plane = data.get("plane")
        if plane is not None:
            plane = tuple(_index(i, f"plane[{k}]") for k, i in enumerate(_list(plane, "plane")))
        visibility = _visibility(data.get("visibility", {}))
        occlusions = _occlusions(data.get("occlusions", []))
        max_it, seed = _integer_fields(data)
        flags = _flags(data)
        noise = _number(data.get("noise_px", DEFAULTS["noise_px"]), "noise_px")
        timing = _timing(data.get("timing", {}))
        boundary = _boundary(data.get("boundary"), timing)
        residual = _max_residual(data, noise)
        try:
            return cls(
                camera=camera,
                initial=initial,
                desired=desired,
                plane=plane,
                visibility=visibility,
                occlusions=occlusions,
                step=_number(data.get("step", DEFAULTS["step"]), "step"),
                frame_period=_number(
                    data.get("frame_period", DEFAULTS["frame_period"]), "frame_period"
                ),
                boundary=boundary,
                max_iterations=max_it,
                seed=seed,
                max_residual_px=residual,
                noise_px=noise,
                timing=timing,
                **flags,
            )
        except InvalidInput as exc:
            field = str(exc.details.get("field") or "")
            if normalized and field.startswith(("initial", "desired")):
                raise InvalidInput(
                    exc.message + " -- pixels converted with the camera from the request's "
                    '"coordinates": "normalized" values',
                    **exc.details,
                ) from None
            raise


def _check_request_fields(data: Any) -> None:
    """A request is an object of known fields (``_REQUEST_FIELDS``) with ``camera``,
    ``initial`` and ``desired``."""
    if not isinstance(data, dict):
        raise InvalidInput("the request must be a JSON object", field="")
    unknown = sorted((k for k in data if k not in _REQUEST_FIELDS), key=str)
    if unknown:
        raise InvalidInput(
            f"unknown request fields {show_names(unknown)}", field=str(unknown[0])[:40]
        )
    for key in ("camera", "initial", "desired"):
        if key not in data:
            raise InvalidInput(f"the request needs '{key}'", field=key)


def _visibility(vis: Any) -> Visibility:
    """The ``visibility`` object of a request (types only; values in :func:`_validate`)."""
    if not isinstance(vis, dict):
        raise InvalidInput("visibility must be an object", field="visibility")
    bad = sorted((k for k in vis if k not in ("enabled", "margin", "weight")), key=str)
    if bad:
        raise InvalidInput(f"unknown visibility fields {show_names(bad)}", field="visibility")
    d_vis = DEFAULTS["visibility"]
    enabled = vis.get("enabled", d_vis["enabled"])
    if not isinstance(enabled, bool):
        raise InvalidInput("visibility.enabled must be true or false", field="visibility.enabled")
    return Visibility(
        enabled=enabled,
        margin=_number(vis.get("margin", d_vis["margin"]), "visibility.margin"),
        weight=_number(vis.get("weight", d_vis["weight"]), "visibility.weight"),
    )


def _occlusions(value: Any) -> tuple[OcclusionConstraint, ...]:
    """The ``occlusions`` list of a request, at most ``MAX_OCCLUSIONS`` (types only)."""
    occlusion_list = _list(value, "occlusions")
    if len(occlusion_list) > MAX_OCCLUSIONS:
        raise InvalidInput(
            f"at most {MAX_OCCLUSIONS} occlusion constraints are accepted, "
            f"got {len(occlusion_list)}",
            field="occlusions",
        )
    return tuple(_occlusion(o, f"occlusions[{k}]") for k, o in enumerate(occlusion_list))


def _occlusion(o: Any, name: str) -> OcclusionConstraint:
    """One occlusion constraint ``name`` of a request (types only; values in
    :func:`_validate`)."""
    if not isinstance(o, dict):
        raise InvalidInput(f"{name} must be an object", field=name)
    bad = sorted(set(o) - {"point", "polygon", "min_distance", "influence", "weight"}, key=str)
    if bad:
        raise InvalidInput(f"unknown {name} fields {show_names(bad)}", field=name)
    for req in ("point", "polygon", "min_distance"):
        if req not in o:
            raise InvalidInput(f"{name} needs '{req}'", field=f"{name}.{req}")
    d_occ = DEFAULTS["occlusion"]
    return OcclusionConstraint(
        point=_index(o["point"], f"{name}.point"),
        polygon=tuple(
            _index(i, f"{name}.polygon[{j}]")
            for j, i in enumerate(_list(o["polygon"], f"{name}.polygon"))
        ),
        min_distance=_number(o["min_distance"], f"{name}.min_distance"),
        influence=_number(o.get("influence", d_occ["influence"]), f"{name}.influence"),
        weight=_number(o.get("weight", d_occ["weight"]), f"{name}.weight"),
    )


def _integer_fields(data: dict[str, Any]) -> tuple[int, int]:
    """``max_iterations`` and ``seed`` of a request, integers (values in :func:`_validate`)."""
    max_it = data.get("max_iterations", DEFAULTS["max_iterations"])
    seed = data.get("seed", DEFAULTS["seed"])
    for key, val in (("max_iterations", max_it), ("seed", seed)):
        if isinstance(val, bool) or not isinstance(val, int):
            raise InvalidInput(f"{key} must be an integer, got {show(val)}", field=key)
    return max_it, seed


def _flags(data: dict[str, Any]) -> dict[str, bool]:
    """``refine`` and ``rescue`` of a request, booleans."""
    flags = {}
    for key in ("refine", "rescue"):
        flags[key] = data.get(key, DEFAULTS[key])
        if not isinstance(flags[key], bool):
            raise InvalidInput(f"{key} must be true or false, got {show(flags[key])}", field=key)
    return flags


def _boundary(value: Any, timing: Timing) -> Any:
    """The ``boundary`` of a request: null (what a client sends for an unset field) is the
    law's own ends, the default; an explicit ``"natural"`` is refused with the rest-to-rest
    law (clamped).  Other values are checked in :func:`_validate`."""
    if value is None:
        return DEFAULTS["boundary"]
    if value == "natural" and timing.law == "rest_to_rest":
        raise InvalidInput(
            'boundary "natural" applies to the constant_speed timing law '
            "only (the rest_to_rest law starts and ends at rest: clamped); "
            'set timing.law = "constant_speed" or leave boundary out',
            field="boundary",
        )
    return value


def _max_residual(data: dict[str, Any], noise: float) -> float:
    """``max_residual_px`` of a request; without it ``max(DEFAULTS["max_residual_px"],
    RESIDUAL_SIGMAS * noise_px)`` (a noise out of range is refused later)."""
    if "max_residual_px" in data:
        return _number(data["max_residual_px"], "max_residual_px")
    return max(
        DEFAULTS["max_residual_px"],
        RESIDUAL_SIGMAS * noise if 0 <= noise <= MAX_NOISE_PX else 0.0,
    )


def _timing(value: Any) -> Timing:
    """The ``timing`` object of a request (types only; values in :func:`_validate`)."""
    if not isinstance(value, dict):
        raise InvalidInput("timing must be an object", field="timing")
    names = ("law", "d_star", "max_speed", "max_acceleration", "max_image_speed")
    bad = sorted((k for k in value if k not in names), key=str)
    if bad:
        raise InvalidInput(f"unknown timing fields {show_names(bad)}", field="timing")
    d = DEFAULTS["timing"]
    law = value.get("law", d["law"])
    if not isinstance(law, str):
        raise InvalidInput(
            f"timing.law must be one of {list(LAWS)}, got {show(law)}", field="timing.law"
        )
    pairs = {}
    for key in ("max_speed", "max_acceleration"):
        items = _list(value.get(key, d[key]), f"timing.{key}")
        if len(items) != 2:
            raise InvalidInput(
                f"timing.{key} must be [linear, angular], got {len(items)} numbers",
                field=f"timing.{key}",
            )
        pairs[key] = (_number(items[0], f"timing.{key}[0]"), _number(items[1], f"timing.{key}[1]"))
    return Timing(
        law=cast(LawName, law),  # one of LAWS: checked by _validate
        d_star=_number(value.get("d_star", d["d_star"]), "timing.d_star"),
        max_speed=pairs["max_speed"],
        max_acceleration=pairs["max_acceleration"],
        max_image_speed=_number(
            value.get("max_image_speed", d["max_image_speed"]), "timing.max_image_speed"
        ),
    )


def parse_json(data: bytes | bytearray | memoryview | str) -> Any:
    """The JSON value of ``data`` (bytes in UTF-8, or text).

    Strict RFC 8259: NaN, Infinity, lone UTF-16 surrogates (escaped or raw), invalid UTF-8
    and nesting deeper than 1024 levels raise :class:`InvalidJSON` (code
    ``invalid_json``); a leading UTF-8 byte-order mark is allowed.  Integers beyond 64 bits
    become floats (and are then refused where an integer is expected); a number beyond the
    float64 range (``1e400``) is refused as ``invalid_json``.
    """
    if isinstance(data, str):
        try:
            data = data.encode("utf-8")
        except UnicodeEncodeError:  # a str holding a lone surrogate
            raise InvalidJSON(
                "the document holds a lone UTF-16 surrogate, which is not valid Unicode"
            ) from None
    raw = bytes(data)
    if raw.startswith(b"\xef\xbb\xbf"):
        raw = raw[3:]
    try:
        return orjson.loads(raw)
    except orjson.JSONDecodeError as exc:
        raise InvalidJSON(f"the document is not valid JSON: {_short(str(exc))}") from None


def _short(text: str, limit: int = 200) -> str:
    return text if len(text) <= limit else text[:limit] + "..."


def _list(value: Any, name: str) -> list[Any]:
    if not isinstance(value, list | tuple):
        raise InvalidInput(f"{name} must be a list", field=name)
    return list(value)


def _number(value: Any, name: str) -> float:
    return finite_number(value, name)


def _index(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise InvalidInput(f"{name} must be an integer index, got {show(value)}", field=name)
    return value


def _pixels(value: Any, name: str) -> np.ndarray:
    rows = _list(value, name)
    pairs = []
    for j, r in enumerate(rows):
        if not isinstance(r, list | tuple) or len(r) != 2:
            raise InvalidInput(f"{name}[{j}] must be a pair [u, v] of pixels", field=f"{name}[{j}]")
        u, v = r[0], r[1]
        # a finite float as it comes from JSON; anything else is judged (and named) by
        # finite_number
        if type(u) is not float or not math.isfinite(u):
            u = _number(u, f"{name}[{j}][0]")
        if type(v) is not float or not math.isfinite(v):
            v = _number(v, f"{name}[{j}][1]")
        pairs.append((u, v))
    return np.array(pairs, dtype=float).reshape(len(pairs), 2)


def _validate(req: PlanRequest) -> None:
    """Domain checks of a request (types are assumed, values are not), in this order: the
    marks (stored as read-only copies), the plane, V1, V2, the scalar fields, the timing
    law, ``max_iterations``."""
    cam = req.camera
    for name in ("initial", "desired"):
        object.__setattr__(req, name, _checked_pixels(getattr(req, name), name, cam))
    n = len(req.initial)
    if len(req.desired) != n:
        raise InvalidInput(
            f"initial has {n} marks but desired has {len(req.desired)}", field="desired"
        )
    if n > MAX_MARKS:
        raise InvalidInput(f"at most {MAX_MARKS} marks are accepted, got {n}", field="initial")
    if req.plane is not None:
        _check_indices(req.plane, n, "plane")
    _check_visibility(req.visibility, cam)
    _check_occlusions(req.occlusions, n)
    _check_scalars(req)
    _check_timing(req.timing)
    if not 1 <= req.max_iterations <= MAX_ITERATIONS:
        raise InvalidInput(
            f"max_iterations must be in [1, {MAX_ITERATIONS}]", field="max_iterations"
        )


def _coordinates(value: Any) -> str:
    if not isinstance(value, str) or value not in COORDINATES:
        raise InvalidInput(
            f"coordinates must be one of {', '.join(COORDINATES)}, got {show(value)}",
            field="coordinates",
        )
    return value


def _outside_hint(p: np.ndarray, cam: Camera) -> str:
    """What marks outside the image look like, when they look like a known mistake:
    normalized coordinates sent as pixels, or (row, column) pairs."""
    if np.abs(p).max() <= 2.0 and min(cam.width, cam.height) > 8:
        return (
            "; every value is within [-2, 2]: these look like normalized coordinates "
            "(x, y) = (X/Z, Y/Z), as ViSP's vpFeaturePoint holds them -- send pixels, or "
            'add "coordinates": "normalized" to have them converted with the camera'
        )
    swapped = p[:, ::-1]
    # a mark a few pixels out is a near miss, not a transposition: the hint wants some mark
    # far outside (more than a tenth of the image) that the swap brings inside
    far = -border_clearances(p, cam.width, cam.height).min() > 0.1 * min(cam.width, cam.height)
    if far and border_clearances(swapped, cam.width, cam.height).min() >= 0:
        return (
            "; with u and v swapped every mark is inside: a mark is [u, v] = [column, row] "
            "(ViSP's vpImagePoint(i, j) and numpy's image[i, j] are (row, column) = (v, u))"
        )
    return ""


def _checked_pixels(value: Any, name: str, cam: Camera) -> np.ndarray:
    """The marks ``name`` (n, 2) pixels, finite and inside the image, as a read-only copy."""
    p = np.asarray(value, dtype=float)
    if p.ndim != 2 or p.shape[1] != 2:
        raise InvalidInput(f"{name} must be an (n, 2) array of pixels", field=name)
    if not np.all(np.isfinite(p)):
        raise InvalidInput(f"{name} has non-finite pixels", field=name)
    outside = np.flatnonzero(border_clearances(p, cam.width, cam.height).min(axis=1) < 0)
    if outside.size:
        j = int(outside[0])
        raise InvalidInput(
            f"{name}[{j}] = {p[j].tolist()} lies outside the {cam.width:g}x{cam.height:g} "
            f"image (pixels: 0 <= u <= width, 0 <= v <= height){_outside_hint(p, cam)}",
            field=f"{name}[{j}]",
        )
    p = p.copy()
    p.flags.writeable = False
    return p


def _check_visibility(v: Visibility, cam: Camera) -> None:
    """V1's margin and weight positive, the margin leaving some image (only when V1 acts)."""
    if not v.enabled:
        return
    if v.margin <= 0 or v.weight <= 0:
        raise InvalidInput(
            "visibility.margin and visibility.weight must be positive",
            field="visibility.margin" if v.margin <= 0 else "visibility.weight",
        )
    if 2 * v.margin >= min(cam.width, cam.height):
        raise InvalidInput(
            f"visibility.margin={v.margin} leaves no acceptable image region",
            field="visibility.margin",
        )


def _check_occlusions(occlusions: Sequence[OcclusionConstraint], n: int) -> None:
    """At most ``MAX_OCCLUSIONS`` V2 constraints, each over marks of the ``n``: a point off
    its polygon of >= 3 marks, ``ζ >= 0``, a positive influence and weight."""
    if len(occlusions) > MAX_OCCLUSIONS:
        raise InvalidInput(
            f"at most {MAX_OCCLUSIONS} occlusion constraints are accepted, got {len(occlusions)}",
            field="occlusions",
        )
    for k, c in enumerate(occlusions):
        name = f"occlusions[{k}]"
        _check_indices((c.point,), n, f"{name}.point")
        _check_indices(c.polygon, n, f"{name}.polygon")
        if len(c.polygon) < 3:
            raise InvalidInput(f"{name}.polygon needs at least 3 marks", field=f"{name}.polygon")
        if c.point in c.polygon:
            raise InvalidInput(
                f"{name}.point {c.point} is a vertex of its own polygon", field=f"{name}.point"
            )
        if c.min_distance < 0:
            raise InvalidInput(f"{name}.min_distance must be >= 0", field=f"{name}.min_distance")
        for attr in ("influence", "weight"):
            if not getattr(c, attr) > 0:
                raise InvalidInput(f"{name}.{attr} must be positive", field=f"{name}.{attr}")


def _check_scalars(req: PlanRequest) -> None:
    """The flags booleans; ``step``, ``frame_period``, ``seed``, ``noise_px`` in range;
    ``max_residual_px`` positive; ``boundary`` one of ``BOUNDARIES``."""
    for name in ("refine", "rescue"):
        if not isinstance(getattr(req, name), bool):
            raise InvalidInput(f"{name} must be true or false", field=name)
    for name, (lo, hi) in (("step", STEP_RANGE), ("frame_period", FRAME_PERIOD_RANGE)):
        value = getattr(req, name)
        if not lo <= value <= hi:
            raise InvalidInput(f"{name} must be in [{lo:g}, {hi:g}], got {value}", field=name)
    if not 0 <= req.seed < 2**63:
        raise InvalidInput(f"seed must be in [0, 2**63), got {req.seed}", field="seed")
    if not req.max_residual_px > 0:
        raise InvalidInput("max_residual_px must be positive", field="max_residual_px")
    if req.boundary not in BOUNDARIES:
        raise InvalidInput(
            f"boundary must be one of {list(BOUNDARIES)}, got {show(req.boundary)}",
            field="boundary",
        )
    if not 0 <= req.noise_px <= MAX_NOISE_PX:
        raise InvalidInput(
            f"noise_px must be in [0, {MAX_NOISE_PX:g}] pixels, got {req.noise_px}",
            field="noise_px",
        )


def _check_timing(tm: Timing) -> None:
    """The timing law one of ``LAWS``; its limits positive and at most ``MAX_LIMIT``."""
    if tm.law not in LAWS:
        raise InvalidInput(
            f"timing.law must be one of {list(LAWS)}, got {show(tm.law)}", field="timing.law"
        )
    for name, value in (
        ("d_star", tm.d_star),
        ("max_speed[0]", tm.max_speed[0]),
        ("max_speed[1]", tm.max_speed[1]),
        ("max_acceleration[0]", tm.max_acceleration[0]),
        ("max_acceleration[1]", tm.max_acceleration[1]),
        ("max_image_speed", tm.max_image_speed),
    ):
        if not 0 < value <= MAX_LIMIT:
            raise InvalidInput(
                f"timing.{name} must be positive and at most {MAX_LIMIT:g}, got {value}",
                field=f"timing.{name}",
            )


def _check_indices(idx: Sequence[int], n: int, name: str) -> None:
    for i in idx:
        if not 0 <= i < n:
            raise InvalidInput(f"{name} has index {i}, out of range for {n} marks", field=name)
    if len(set(idx)) != len(idx):
        raise InvalidInput(f"{name} repeats an index", field=name)
