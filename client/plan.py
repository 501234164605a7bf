"""The SDK's typed plan: the JSON response of ``POST /plan`` with the splines evaluable.

Frames and units as in ``docs/api.md``: ``features`` (N, n, 2) pixels, ``rho`` (N, n)
``Z/d*``, ``camera_path`` (N, 6) ``[t/d*, uθ]`` of the planned frame in ``F*``, ``times``
(N,) seconds.  ``s(t)``, ``s_dot(t)`` and ``rho_at(t)`` evaluate the C2 splines (scipy
``PPoly``) at any time, clamped to ``[0, duration]`` (the plan holds the desired image
after its end).
"""

from __future__ import annotations

import base64
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.interpolate import PPoly


def decode_array(value: Any) -> np.ndarray:
    """A numeric array of the response as float64: nested JSON lists, or the compact
    EncodedArray ``{"dtype": "<f8", "shape": [...], "data": ...}`` whose ``data`` is base64
    text (``POST /plan?arrays=base64``) or raw bytes (a MessagePack response)
    (``docs/api.md``).  Raises ``ValueError`` if malformed."""
    if not isinstance(value, dict):
        return np.asarray(value, dtype=float)
    if value.get("dtype") != "<f8":
        raise ValueError(f"unsupported array dtype {value.get('dtype')!r}")
    data = value["data"]
    if isinstance(data, bytes):
        raw = data
    elif isinstance(data, str):
        raw = base64.b64decode(data, validate=True)
    else:
        raise ValueError(f"array data must be base64 text or bytes, not {type(data).__name__}")
    shape = tuple(int(k) for k in value["shape"])
    if len(raw) != 8 * math.prod(shape):
        raise ValueError(f"{len(raw)} bytes do not hold a float64 array of shape {shape}")
    # a writable copy in native byte order (frombuffer's view would be read-only)
    return np.frombuffer(raw, dtype="<f8").reshape(shape).astype(float)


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
    def from_json(cls, body: dict[str, Any]) -> Plan:
        """Build from the response document (raises ``KeyError``/``ValueError`` if malformed)."""
        sp = body["spline"]
        breaks = decode_array(sp["breaks"])
        s = PPoly(decode_array(sp["features_coefficients"]), breaks)
        r = PPoly(decode_array(sp["rho_coefficients"]), breaks)
        return cls(times=decode_array(body["times"]), features=decode_array(body["features"]),
                   rho=decode_array(body["rho"]), camera_path=decode_array(body["camera_path"]),
                   reconstruction=body["reconstruction"], diagnostics=body["diagnostics"],
                   method=body["method"], warnings=tuple(body.get("warnings", ())),
                   _s=s, _rho=r)

    @property
    def n_marks(self) -> int:
        return self.features.shape[1]

    @property
    def duration(self) -> float:
        """Seconds from the initial to the desired image."""
        return float(self.times[-1])

    def _clamp(self, t: float | np.ndarray) -> np.ndarray:
        return np.clip(np.asarray(t, dtype=float), 0.0, self.duration)

    def s(self, t: float | np.ndarray) -> np.ndarray:
        """``s*(t)``: pixels, shape ``t.shape + (n, 2)``."""
        tt = self._clamp(t)
        return self._s(tt).reshape(tt.shape + (self.n_marks, 2))

    def s_dot(self, t: float | np.ndarray) -> np.ndarray:
        """``∂s*/∂t`` (eq. 24): pixels/s, shape ``t.shape + (n, 2)``; zero after the end."""
        tt = np.asarray(t, dtype=float)
        v = self._s.derivative()(self._clamp(tt)).reshape(tt.shape + (self.n_marks, 2))
        after = (tt > self.duration) | (tt < 0.0)
        return np.where(after[..., None, None], 0.0, v)

    def rho_at(self, t: float | np.ndarray) -> np.ndarray:
        """``ρ*(t) = Z/d*``: shape ``t.shape + (n,)``."""
        return self._rho(self._clamp(t))
