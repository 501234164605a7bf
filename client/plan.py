"""The SDK's typed plan: the JSON response of ``POST /plan`` with the splines evaluable.

Frames and units as in ``docs/api.md``: ``features`` (N, n, 2) pixels, ``rho`` (N, n)
``Z/d*``, ``camera_path`` (N, 6) ``[t/d*, uθ]`` of the planned frame in ``F*``, ``times``
(N,) seconds.  ``s(t)``, ``s_dot(t)``, ``s_ddot(t)`` and ``rho_at(t)`` evaluate the C2
splines (scipy ``PPoly``, also given as ``features_spline`` and ``rho_spline``) at any
time; outside ``[0, duration]`` they hold the end images, the derivatives zero, by default
(``outside="hold"``), or continue the end cubics as scipy does (``outside="extrapolate"``).
"""

from __future__ import annotations

import base64
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.interpolate import PPoly

from .errors import MalformedResponse


def decode_array(value: Any) -> np.ndarray:
    """A numeric array of the response as float64: nested JSON lists, or the compact
    EncodedArray ``{"dtype": "<f8", "shape": [...], "data": ...}`` whose ``data`` is base64
    text (``POST /plan?arrays=base64``) or raw bytes (a MessagePack response)
    (``docs/api.md``).  Raises ``ValueError`` if malformed (ragged or non-numeric lists,
    another dtype, a shape that is not a list of non-negative integers, data that is not
    base64 text or bytes, or whose length does not match the shape)."""
    if not isinstance(value, dict):
        return _from_lists(value)
    if value.get("dtype") != "<f8":
        raise ValueError(f"unsupported array dtype {value.get('dtype')!r}")
    if "data" not in value or "shape" not in value:
        raise ValueError("an EncodedArray needs 'dtype', 'shape' and 'data'")
    data = value["data"]
    if isinstance(data, bytes | bytearray):
        raw = bytes(data)
    elif isinstance(data, str):
        try:
            raw = base64.b64decode(data, validate=True)
        except ValueError as exc:  # binascii.Error, or non-ASCII text
            raise ValueError(f"array data is not base64 text: {exc}") from None
    else:
        raise ValueError(f"array data must be base64 text or bytes, not {type(data).__name__}")
    shape = _shape(value["shape"])
    if len(raw) != 8 * math.prod(shape):
        raise ValueError(f"{len(raw)} bytes do not hold a float64 array of shape {shape}")
    # a writable copy in native byte order (frombuffer's view would be read-only)
    return np.frombuffer(raw, dtype="<f8").reshape(shape).astype(float)


def _from_lists(value: Any) -> np.ndarray:
    try:
        a = np.asarray(value)
    except (ValueError, TypeError, OverflowError, RecursionError) as exc:
        raise ValueError(f"not a rectangular numeric array: {exc}") from None
    if a.dtype.kind not in "iuf":  # bool, text, None, objects, integers beyond 64 bits
        raise ValueError(f"not a numeric array (elements of dtype {a.dtype})")
    return a.astype(float, copy=False)


def _shape(shape: Any) -> tuple[int, ...]:
    if not isinstance(shape, list | tuple) or len(shape) > 32:
        raise ValueError(f"array shape must be a list of at most 32 integers, got {shape!r}")
    for k in shape:
        if isinstance(k, bool) or not isinstance(k, int) or not 0 <= k < 2**62:
            raise ValueError(f"array shape must hold non-negative integers, got {shape!r}")
    return tuple(shape)


#: the ``method`` values of the contract (``docs/api.md``)
METHODS = ("potential_field", "refined", "rescued")


def _malformed(what: str) -> MalformedResponse:
    return MalformedResponse(f"malformed plan from the server: {what}", status=200)


def _array(
    doc: dict[str, Any], key: str, shape: tuple[int | None, ...], name: str | None = None
) -> np.ndarray:
    """``doc[key]`` decoded, of ``shape`` (None: any length), every value finite."""
    name = name or key
    if key not in doc:
        raise _malformed(f"no {name!r}")
    try:
        a = decode_array(doc[key])
    except ValueError as exc:
        raise _malformed(f"{name}: {exc}") from None
    if a.ndim != len(shape) or any(
        w is not None and w != k for w, k in zip(shape, a.shape, strict=True)
    ):
        want = "(" + ", ".join("?" if w is None else str(w) for w in shape) + ")"
        raise _malformed(f"{name} has shape {a.shape}, expected {want}")
    if not np.isfinite(a).all():
        raise _malformed(f"{name} holds NaN or infinite values")
    return a


def _object(doc: dict[str, Any], key: str) -> dict[str, Any]:
    value = doc.get(key)
    if not isinstance(value, dict):
        raise _malformed(f"{key} must be an object, got {type(value).__name__}")
    return value


@dataclass(frozen=True, eq=False)
class Plan:
    """A plan received from the service."""

    times: np.ndarray
    features: np.ndarray
    rho: np.ndarray
    camera_path: np.ndarray
    reconstruction: dict[str, Any]
    diagnostics: dict[str, Any]
    method: str
    warnings: tuple[str, ...]
    _s: PPoly = field(repr=False)
    _rho: PPoly = field(repr=False)

    @classmethod
    def from_json(cls, body: Any) -> Plan:
        """Build from the response document, in any of its three encodings, after checking
        it against the contract: ``times`` (N,) finite and strictly increasing, N >= 2;
        ``features`` (N, n, 2), n >= 1; ``rho`` (N, n); ``camera_path`` (N, 6);
        ``spline.breaks`` equal to ``times``; ``spline.features_coefficients`` (4, N-1, 2n);
        ``spline.rho_coefficients`` (4, N-1, n); every number finite; ``method`` one of
        :data:`METHODS`; ``warnings`` a list of strings; ``reconstruction`` and
        ``diagnostics`` objects.  Raises :class:`~vsplan.client.MalformedResponse`
        otherwise."""
        if not isinstance(body, dict):
            raise _malformed(f"the document is a {type(body).__name__}, not an object")
        if body.get("status", "ok") != "ok":
            raise _malformed(f"status is {body.get('status')!r}, not 'ok'")
        method = body.get("method")
        if not isinstance(method, str) or method not in METHODS:
            raise _malformed(f"method {method!r} is not one of {', '.join(METHODS)}")
        warnings = body.get("warnings", [])
        if not isinstance(warnings, list) or not all(isinstance(w, str) for w in warnings):
            raise _malformed("warnings must be a list of strings")
        reconstruction, diagnostics = _object(body, "reconstruction"), _object(body, "diagnostics")
        times = _array(body, "times", (None,))
        n_samples = len(times)
        if n_samples < 2:
            raise _malformed(f"a plan has at least 2 samples, got {n_samples}")
        if not (np.diff(times) > 0.0).all():
            raise _malformed("times are not strictly increasing")
        features = _array(body, "features", (n_samples, None, 2))
        n = features.shape[1]
        if n < 1:
            raise _malformed("features hold no mark")
        rho = _array(body, "rho", (n_samples, n))
        camera_path = _array(body, "camera_path", (n_samples, 6))
        sp = _object(body, "spline")
        breaks = _array(sp, "breaks", (n_samples,), "spline.breaks")
        scale = max(1.0, float(np.abs(times).max()))
        if not (np.abs(breaks - times) <= 1e-12 * scale).all():
            raise _malformed("spline.breaks differ from times")
        fc = _array(
            sp, "features_coefficients", (4, n_samples - 1, 2 * n), "spline.features_coefficients"
        )
        rc = _array(sp, "rho_coefficients", (4, n_samples - 1, n), "spline.rho_coefficients")
        return cls(
            times=times,
            features=features,
            rho=rho,
            camera_path=camera_path,
            reconstruction=reconstruction,
            diagnostics=diagnostics,
            method=method,
            warnings=tuple(warnings),
            _s=PPoly(fc, times),
            _rho=PPoly(rc, times),
        )

    @property
    def n_marks(self) -> int:
        return self.features.shape[1]

    @property
    def duration(self) -> float:
        """Seconds from the initial to the desired image."""
        return float(self.times[-1])

    @property
    def features_spline(self) -> PPoly:
        """``s*(t)`` as scipy's ``PPoly`` (a copy): ``c`` (4, N-1, 2n), columns u1, v1, u2,
        v2, ..., breaks ``times``; it extrapolates its end cubics outside ``[0, T]``
        (``extrapolate=True``), where :meth:`s` holds the end images by default."""
        return PPoly(self._s.c.copy(), self._s.x.copy())

    @property
    def rho_spline(self) -> PPoly:
        """``ρ*(t)`` as scipy's ``PPoly`` (a copy): ``c`` (4, N-1, n), breaks ``times``."""
        return PPoly(self._rho.c.copy(), self._rho.x.copy())

    def _at(self, spline: PPoly, t: Any, order: int, outside: str) -> np.ndarray:
        """``spline``'s ``order``-th derivative at ``t``; outside ``[0, T]`` by ``outside``:
        ``"hold"`` the end value (derivatives 0), ``"extrapolate"`` the end cubics."""
        tt = np.asarray(t, dtype=float)
        f = spline if order == 0 else spline.derivative(order)
        if outside == "extrapolate":
            return np.asarray(f(tt))
        if outside != "hold":
            raise ValueError(f"outside must be 'hold' or 'extrapolate', got {outside!r}")
        v = np.asarray(f(np.clip(tt, 0.0, self.duration)))
        if order == 0:
            return v
        off = (tt > self.duration) | (tt < 0.0)
        return np.where(off.reshape(off.shape + (1,) * (v.ndim - off.ndim)), 0.0, v)

    def s(self, t: float | np.ndarray, outside: str = "hold") -> np.ndarray:
        """``s*(t)``: pixels, shape ``t.shape + (n, 2)``.  outside: ``"hold"`` (the
        initial image before 0, the desired one after T: a robot that waits) or
        ``"extrapolate"`` (scipy's, the end cubics continued)."""
        tt = np.asarray(t, dtype=float)
        return self._at(self._s, tt, 0, outside).reshape(tt.shape + (self.n_marks, 2))

    def s_dot(self, t: float | np.ndarray, outside: str = "hold") -> np.ndarray:
        """``∂s*/∂t`` (eq. 24): pixels/s, shape ``t.shape + (n, 2)``; with ``"hold"`` zero
        outside ``[0, T]``."""
        tt = np.asarray(t, dtype=float)
        return self._at(self._s, tt, 1, outside).reshape(tt.shape + (self.n_marks, 2))

    def s_ddot(self, t: float | np.ndarray, outside: str = "hold") -> np.ndarray:
        """``∂²s*/∂t²``: pixels/s², shape ``t.shape + (n, 2)``; with ``"hold"`` zero
        outside ``[0, T]``."""
        tt = np.asarray(t, dtype=float)
        return self._at(self._s, tt, 2, outside).reshape(tt.shape + (self.n_marks, 2))

    def rho_at(self, t: float | np.ndarray, outside: str = "hold") -> np.ndarray:
        """``ρ*(t) = Z/d*``: shape ``t.shape + (n,)``; outside as for :meth:`s`."""
        return self._at(self._rho, t, 0, outside)
