"""The request side of the SDK: ``build_request`` and ``camera_from_matrix``.

Mistakes of the caller are found here, before anything is sent: a ``ValueError`` or a
``TypeError`` that names the argument and says what is expected (a NaN pixel, a 2 x n
array, ragged lists, a 3x3 intrinsic matrix passed as ``camera``...).  Numpy scalars and
arrays anywhere in the request (occlusions, options) become plain Python numbers and lists.
The server stays the judge of everything the contract checks (marks inside the image,
lengths that match, indices in range, unknown options).
"""

from __future__ import annotations

import json
import math
import numbers
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

_CAMERA_KEYS = "fx, fy, cx, cy, skew, width, height"


def camera_from_matrix(
    K: Any, width: float, height: float, skew: float | None = None
) -> dict[str, float]:
    """The contract's camera dict from an OpenCV-style intrinsic matrix

        K = [[fx, s, cx],
             [0, fy, cy],
             [0,  0,  1]]

    (``u = fx x + s y + cx``, ``v = fy y + cy``; ``K[0, 1]`` is the skew).  ``skew`` gives
    the skew when ``K[0, 1]`` is 0 (it must agree with a non-zero ``K[0, 1]``).  Raises
    ``ValueError`` for a K that is not 3x3 and finite, whose last row is not ``[0, 0, 1]``,
    whose ``K[1, 0]`` is not 0, or whose focal lengths are not positive, and for a
    non-positive width or height."""
    try:
        k = np.asarray(K, dtype=float)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"K must be a 3x3 numeric matrix: {exc}") from None
    if k.shape != (3, 3):
        raise ValueError(f"K must be a 3x3 intrinsic matrix, got shape {k.shape}")
    if not np.isfinite(k).all():
        raise ValueError("K must hold finite numbers")
    if not np.array_equal(k[2], [0.0, 0.0, 1.0]):
        raise ValueError(
            f"the last row of K must be [0, 0, 1], got {k[2].tolist()} "
            "(divide K by K[2, 2] if it is a scaled intrinsic matrix)"
        )
    if k[1, 0] != 0.0:
        raise ValueError(f"K[1, 0] must be 0 in an intrinsic matrix, got {k[1, 0]!r}")
    if not (k[0, 0] > 0.0 and k[1, 1] > 0.0):
        raise ValueError(
            f"the focal lengths K[0, 0] and K[1, 1] must be positive, got "
            f"{k[0, 0]!r} and {k[1, 1]!r}"
        )
    s = float(k[0, 1])
    if skew is not None:
        given = _finite(skew, "skew")
        if s != 0.0 and given != s:
            raise ValueError(f"skew={given!r} contradicts K[0, 1]={s!r}")
        s = given
    out = {
        "fx": float(k[0, 0]),
        "fy": float(k[1, 1]),
        "cx": float(k[0, 2]),
        "cy": float(k[1, 2]),
        "skew": s,
    }
    for name, value in (("width", width), ("height", height)):
        v = _finite(value, name)
        if v <= 0.0 or not v.is_integer():
            raise ValueError(f"{name} must be a positive whole number of pixels, got {value!r}")
        out[name] = v
    return out


def build_request(
    camera: Any,
    initial: Any,
    desired: Any,
    plane: Sequence[int] | None = None,
    occlusions: Sequence[Mapping[str, Any]] | None = None,
    **options: Any,
) -> dict[str, Any]:
    """The JSON request of ``POST /plan`` (``docs/api.md``), in plain Python types.

    camera: a dict (``fx, fy, cx, cy, skew, width, height``) or an object with ``to_dict()``
    (:func:`camera_from_matrix` makes the dict from a 3x3 intrinsic matrix); initial,
    desired: (n, 2) pixels (lists or arrays), finite; plane: mark indices (integers);
    occlusions: dicts ``point, polygon, min_distance, influence, weight``; options:
    ``visibility``, ``step``, ``frame_period``, ``boundary``, ``max_iterations``, ``seed``,
    ``max_residual_px``, ``refine``, ``rescue``, ``noise_px``, ``timing`` (a dict: ``law``,
    ``d_star``, ``max_speed``, ``max_acceleration``, ``max_image_speed``).  Raises
    ``ValueError`` / ``TypeError`` naming the argument that is malformed.
    """
    body: dict[str, Any] = {
        "camera": _camera(camera),
        "initial": _pixels(initial, "initial"),
        "desired": _pixels(desired, "desired"),
    }
    if plane is not None:
        body["plane"] = _indices(plane, "plane")
    if occlusions is not None:
        if isinstance(occlusions, Mapping | str | bytes) or not _is_sequence(occlusions):
            raise TypeError(
                "occlusions must be a list of dicts (point, polygon, "
                f"min_distance, ...), got {type(occlusions).__name__}"
            )
        body["occlusions"] = []
        for k, o in enumerate(occlusions):
            if not isinstance(o, Mapping):
                raise TypeError(
                    f"occlusions[{k}] must be a dict (point, polygon, "
                    f"min_distance, ...), got {type(o).__name__}"
                )
            body["occlusions"].append(plain(o, f"occlusions[{k}]"))
    for name, value in options.items():
        body[name] = plain(value, name)
    return body


def encode_request(request: Any) -> bytes:
    """The JSON body of ``request`` (a dict; numpy values become plain numbers).  Raises
    ``TypeError`` / ``ValueError`` for what JSON cannot carry (NaN, infinity, objects)."""
    if not isinstance(request, Mapping):
        raise TypeError(
            f"request must be a dict (the JSON of docs/api.md), got {type(request).__name__}"
        )
    try:
        doc = _plain_fast(request)
    except (_NotPlain, RecursionError):
        # the general walk: numpy values, other numbers and mappings, or the error that
        # names where the request is wrong
        try:
            doc = plain(request, "request")
        except RecursionError:
            raise ValueError("request is nested too deeply to be JSON") from None
    try:
        return json.dumps(doc, ensure_ascii=False, separators=(",", ":"), allow_nan=False).encode()
    except RecursionError:  # json nests deeper than the walks: one frame per level too
        raise ValueError("request is nested too deeply to be JSON") from None


class _NotPlain(Exception):
    """Raised by :func:`_plain_fast` for anything but plain JSON values."""


def _plain_fast(value: Any) -> Any:
    """:func:`plain` of a request that holds only dicts with string keys, lists, tuples,
    strings, booleans, None, ints and finite floats (a request built from JSON, or by
    ``build_request``) -- without the paths for messages, several times faster; raises
    :class:`_NotPlain` for anything else (then :func:`plain` decides)."""
    kind = type(value)
    if kind is float:
        if value - value == 0.0:  # finite (inf - inf and NaN - NaN are NaN)
            return value
        raise _NotPlain
    if kind is int or kind is str or kind is bool or value is None:
        return value
    if kind is list or kind is tuple:
        return [_plain_fast(v) for v in value]
    if kind is dict:
        out = {}
        for key, v in value.items():
            if type(key) is not str:
                raise _NotPlain
            out[key] = _plain_fast(v)
        return out
    raise _NotPlain


def plain(value: Any, path: str) -> Any:
    """``value`` in plain JSON types: numpy scalars and arrays become Python numbers and
    lists, tuples become lists.  Raises ``ValueError`` for NaN / infinity and ``TypeError``
    for what JSON cannot carry, naming ``path`` (e.g. ``occlusions[0].min_distance``)."""
    if value is None or isinstance(value, bool | str):
        return value
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, numbers.Integral):
        return int(value)
    if isinstance(value, numbers.Real):
        return _finite(value, path)
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "biuf":
            raise TypeError(f"{path} must be numeric, got an array of dtype {value.dtype}")
        return plain(value.tolist(), path)
    if isinstance(value, Mapping):
        out = {}
        for key, v in value.items():
            if not isinstance(key, str):
                raise TypeError(f"{path} has a key {key!r} that is not a string")
            out[key] = plain(v, f"{path}.{key}")
        return out
    if isinstance(value, list | tuple):
        return [plain(v, f"{path}[{i}]") for i, v in enumerate(value)]
    raise TypeError(
        f"{path} must be a number, string, bool, list or dict, got {type(value).__name__}"
    )


def _finite(value: Any, name: str) -> float:
    if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a number, got {value!r}")
    try:
        out = float(value)
    except OverflowError:
        raise ValueError(f"{name} is too large a number") from None
    if not math.isfinite(out):
        raise ValueError(f"{name} must be a finite number, got {out!r}")
    return out


def _is_sequence(value: Any) -> bool:
    return isinstance(value, Sequence | np.ndarray)


def _camera(camera: Any) -> dict[str, Any]:
    if hasattr(camera, "to_dict") and not isinstance(camera, Mapping):
        camera = camera.to_dict()
    if isinstance(camera, Mapping):
        return plain(camera, "camera")
    shape = None
    try:
        shape = np.shape(camera)
    except (ValueError, TypeError):
        pass
    if shape == (3, 3):
        raise TypeError(
            "camera must be the contract's camera dict (" + _CAMERA_KEYS + "), "
            "not a 3x3 intrinsic matrix: use camera_from_matrix(K, width, "
            "height) to make it"
        )
    raise TypeError(
        f"camera must be a dict ({_CAMERA_KEYS}) or an object with to_dict(), "
        f"got {type(camera).__name__}"
    )


def _pixels(points: Any, name: str) -> list[list[float]]:
    """(n, 2) finite pixels as lists of floats."""
    expected = f"{name} must be an (n, 2) array of pixels"
    if isinstance(points, str | bytes | Mapping):
        raise TypeError(f"{expected}, got {type(points).__name__}")
    try:
        a = np.asarray(points)
    except (ValueError, TypeError) as exc:  # ragged lists
        raise ValueError(f"{expected}: the rows have different lengths ({exc})") from None
    if a.dtype.kind not in "iuf":
        if a.dtype.kind == "O" and a.ndim >= 1:
            raise ValueError(f"{expected}: the rows have different lengths or hold non-numbers")
        raise TypeError(f"{expected} (numbers), got elements of dtype {a.dtype}")
    if a.ndim != 2 or a.shape[1] != 2:
        hint = "; pixels are rows [u, v]: transpose it" if a.ndim == 2 and a.shape[0] == 2 else ""
        raise ValueError(f"{expected}, got shape {a.shape}{hint}")
    a = a.astype(float)
    bad = ~np.isfinite(a)
    if bad.any():
        j, c = (int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f"{name}[{j}][{c}] is {float(a[j, c])!r}: pixels must be finite numbers")
    return a.tolist()


def _indices(values: Any, name: str) -> list[int]:
    if isinstance(values, str | bytes | Mapping) or not _is_sequence(values):
        raise TypeError(f"{name} must be a list of mark indices, got {type(values).__name__}")
    out = []
    for k, i in enumerate(values.tolist() if isinstance(values, np.ndarray) else values):
        if isinstance(i, bool) or not isinstance(i, numbers.Integral):
            raise TypeError(f"{name}[{k}] must be a mark index (an integer), got {i!r}")
        out.append(int(i))
    return out
