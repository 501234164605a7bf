"""Pinhole camera: intrinsics, the one frame transform and the one projection of the project.

Frames (Pinocchio's ``aMb`` convention, the paper's ``*R_c``, ``*t_c``): a pose ``*M_c`` of the
camera in the desired frame ``F*`` maps a mark ``X*`` given in ``F*`` to
``X_c = *R_c^T (X* - *t_c)`` in the camera frame (:func:`to_camera_frame`); the planner,
the simulator, the scene generator and the bounds all go through it.

Pixel convention (``scene-format.md``): ``u = fx*x + skew*y + cx``, ``v = fy*y + cy`` with
``x = X/Z``, ``y = Y/Z`` in the camera frame (+z optical axis, +x right, +y down); the image
spans ``0 <= u <= width``, ``0 <= v <= height``.  This is the paper's matrix ``A``; its
upper-left 2x2 block is the paper's ``a`` (eq. 9).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import InvalidInput, finite_number, show_names
from .jit import njit

#: Bound on every intrinsic and image dimension (pixels); beyond it floats lose the geometry.
MAX_PIXELS = 1e6
#: Smallest focal length and image side (pixels): below, the intrinsics are degenerate (a
#: field of view near 180°, or normalized coordinates given for pixels) and ``A^-1``
#: overflows for tiny values.
MIN_PIXELS = 1.0


def to_camera_frame(
    points: np.ndarray, rotation: np.ndarray, translation: np.ndarray
) -> np.ndarray:
    """Marks in the camera frame: ``X_c = *R_c^T (X* - *t_c)``, row-wise.

    points: (n, 3) (or one point (3,)) in ``F*`` (any length unit: meters, or scaled by
    ``d*``); rotation ``*R_c`` (3, 3) or (N, 3, 3); translation ``*t_c`` (3,) or (N, 3), the
    unit of ``points``.  Returns (n, 3) (or (3,)), or (N, n, 3) (or (N, 3)) for N poses.
    Raises ``ValueError`` when the rotations and translations do not pair up.
    """
    P = np.asarray(points, dtype=float)
    R = np.asarray(rotation, dtype=float)
    t = np.asarray(translation, dtype=float)
    if R.shape[-2:] != (3, 3) or t.shape[-1:] != (3,) or R.shape[:-2] != t.shape[:-1] or R.ndim > 3:
        raise ValueError(
            f"rotation (3, 3) or (N, 3, 3) with translation (3,) or (N, 3) "
            f"expected, got {R.shape} and {t.shape}"
        )
    if P.shape[-1:] != (3,) or P.ndim > 2:
        raise ValueError(f"points (n, 3) or (3,) expected, got {P.shape}")
    # C-ordered and writable: a read-only array is another type to numba, compiled (and
    # loaded) again for it
    Pc = np.require(P.reshape(-1, 3), requirements=("C", "W"))
    R3 = np.require(R.reshape(-1, 3, 3), requirements=("C", "W"))
    t3 = np.require(t.reshape(-1, 3), requirements=("C", "W"))
    out = np.empty((len(R3), len(Pc), 3))
    _frames_into(Pc, R3, t3, out)
    return out.reshape(R.shape[:-2] + P.shape)


@njit(cache=True)
def frame_into(P: np.ndarray, R: np.ndarray, t: np.ndarray, out: np.ndarray) -> None:
    """The frame transform, compiled: ``out[j] = R^T (P[j] - t)`` for points P (n, 3),
    rotation ``*R_c`` (3, 3), translation ``*t_c`` (3,); out (n, 3) (the kernel of
    :func:`to_camera_frame` and of the compiled field)."""
    for j in range(P.shape[0]):
        a0, a1, a2 = P[j, 0] - t[0], P[j, 1] - t[1], P[j, 2] - t[2]
        for i in range(3):
            out[j, i] = a0 * R[0, i] + a1 * R[1, i] + a2 * R[2, i]


@njit(cache=True)
def _frames_into(P: np.ndarray, R: np.ndarray, t: np.ndarray, out: np.ndarray) -> None:
    """:func:`frame_into` for N poses: R (N, 3, 3), t (N, 3), out (N, n, 3)."""
    for k in range(R.shape[0]):
        frame_into(P, R[k], t[k], out[k])


@njit(cache=True, error_model="numpy")
def project_into(
    X: np.ndarray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    skew: float,
    px: np.ndarray,
    Z: np.ndarray,
    m: np.ndarray,
) -> None:
    """The projection, compiled: camera-frame points X (M, 3) -> pixels ``px`` (M, 2),
    depths ``Z`` (M,), normalized coordinates ``m`` (M, 2), written in place (the kernel of
    :meth:`Camera.project_normalized` and of the compiled field; ``Z = 0`` gives non-finite
    pixels, as a division by zero does in numpy)."""
    for j in range(X.shape[0]):
        z = X[j, 2]
        x, y = X[j, 0] / z, X[j, 1] / z
        Z[j], m[j, 0], m[j, 1] = z, x, y
        px[j, 0] = fx * x + skew * y + cx
        px[j, 1] = fy * y + cy


@dataclass(frozen=True)
class Camera:
    """Intrinsics in pixels and the image size in pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: float
    height: float
    skew: float = 0.0

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy", "width", "height", "skew"):
            object.__setattr__(self, name, finite_number(getattr(self, name), f"camera.{name}"))
        for name in ("fx", "fy", "width", "height"):
            if getattr(self, name) <= 0:
                raise InvalidInput(
                    f"camera.{name} must be positive, got {getattr(self, name)}",
                    field=f"camera.{name}",
                )
            if getattr(self, name) < MIN_PIXELS:
                raise InvalidInput(
                    f"camera.{name} = {getattr(self, name):g} is below {MIN_PIXELS:g} px: "
                    "the intrinsics and the image size are in pixels (normalized "
                    "coordinates or meters are not accepted)",
                    field=f"camera.{name}",
                )
        for name in ("width", "height"):
            if not float(getattr(self, name)).is_integer():
                raise InvalidInput(
                    f"camera.{name} = {getattr(self, name)!r} is not a whole number of "
                    "pixels: the image size is the count of pixel columns (rows)",
                    field=f"camera.{name}",
                )
        for name in ("fx", "fy", "cx", "cy", "width", "height", "skew"):
            if abs(getattr(self, name)) > MAX_PIXELS:
                raise InvalidInput(
                    f"camera.{name} = {getattr(self, name):g} is beyond "
                    f"{MAX_PIXELS:g} px: not a camera this planner supports",
                    field=f"camera.{name}",
                )

    # -- matrices -------------------------------------------------------------------------
    @property
    def K(self) -> np.ndarray:
        """The intrinsic matrix ``A`` (3, 3) (a read-only array, built once)."""
        K = self.__dict__.get("_K")
        if K is None:
            K = np.array([[self.fx, self.skew, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])
            K.flags.writeable = False
            object.__setattr__(self, "_K", K)
        return K

    @property
    def K_inv(self) -> np.ndarray:
        """``A^-1`` (3, 3)."""
        return np.array(
            [
                [
                    1.0 / self.fx,
                    -self.skew / (self.fx * self.fy),
                    (self.skew * self.cy - self.cx * self.fy) / (self.fx * self.fy),
                ],
                [0.0, 1.0 / self.fy, -self.cy / self.fy],
                [0.0, 0.0, 1.0],
            ]
        )

    @property
    def a(self) -> np.ndarray:
        """The 2x2 block ``a`` of ``A`` that maps normalized to pixel displacements (eq. 9)."""
        return np.array([[self.fx, self.skew], [0.0, self.fy]])

    # -- conversions ----------------------------------------------------------------------
    def normalize(self, pixels: np.ndarray) -> np.ndarray:
        """Pixels ``(..., 2)`` -> normalized image coordinates ``(..., 2)`` (``A^-1 p``)."""
        p = np.asarray(pixels, dtype=float)
        y = (p[..., 1] - self.cy) / self.fy
        x = (p[..., 0] - self.cx - self.skew * y) / self.fx
        return np.stack([x, y], axis=-1)

    def to_pixels(self, normalized: np.ndarray) -> np.ndarray:
        """Normalized coordinates ``(..., 2)`` -> pixels ``(..., 2)`` (``A m``)."""
        m = np.asarray(normalized, dtype=float)
        u = self.fx * m[..., 0] + self.skew * m[..., 1] + self.cx
        v = self.fy * m[..., 1] + self.cy
        return np.stack([u, v], axis=-1)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project points given in the camera frame.

        points: ``(..., 3)`` any length unit, camera frame.
        Returns ``(pixels (..., 2), depth (...,))``; depth is ``Z`` in the unit of ``points``.
        Points with ``Z <= 0`` get non-finite or meaningless pixels: callers check depth.
        """
        pixels, depth, _ = self.project_normalized(points)
        return pixels, depth

    def project_pose(
        self, points: np.ndarray, rotation: np.ndarray, translation: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`project` of marks ``points`` (n, 3) given in ``F*``, seen from the camera
        pose(s) ``*R_c`` (3, 3) or (N, 3, 3), ``*t_c`` (3,) or (N, 3)
        (:func:`to_camera_frame`): pixels (..., n, 2), depths (..., n)."""
        return self.project(to_camera_frame(points, rotation, translation))

    def project_normalized(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`project`, plus the normalized coordinates ``(X/Z, Y/Z)`` (..., 2)."""
        P = np.asarray(points, dtype=float)
        lead = P.shape[:-1]
        X = np.ascontiguousarray(P.reshape(-1, 3))
        pixels, Z, m = np.empty((len(X), 2)), np.empty(len(X)), np.empty((len(X), 2))
        project_into(X, self.fx, self.fy, self.cx, self.cy, self.skew, pixels, Z, m)
        return pixels.reshape(lead + (2,)), Z.reshape(lead), m.reshape(lead + (2,))

    @classmethod
    def from_K(cls, K: Any, width: float, height: float) -> Camera:
        """The camera of an OpenCV-style intrinsic matrix ``K`` (3, 3) =
        ``[[fx, skew, cx], [0, fy, cy], [0, 0, 1]]`` (pixels; OpenCV's ``cameraMatrix``,
        ViSP's ``vpCameraParameters::get_K()``) and the image size in pixels.  Raises
        :class:`InvalidInput` (field ``camera``) for a K that is not 3x3 and finite, whose
        last row is not ``[0, 0, 1]`` or whose ``K[1, 0]`` is not 0; the values are then
        checked as any camera's."""
        try:
            k = np.asarray(K, dtype=float)
        except (TypeError, ValueError):
            raise InvalidInput("K must be a 3x3 matrix of numbers", field="camera") from None
        if k.shape != (3, 3) or not np.all(np.isfinite(k)):
            raise InvalidInput(
                f"K must be a finite 3x3 intrinsic matrix, got shape {k.shape}", field="camera"
            )
        if not np.array_equal(k[2], [0.0, 0.0, 1.0]) or k[1, 0] != 0.0:
            raise InvalidInput(
                "K must be [[fx, skew, cx], [0, fy, cy], [0, 0, 1]] (divide a scaled K by "
                f"K[2, 2]); got rows {k[1].tolist()} and {k[2].tolist()}",
                field="camera",
            )
        return cls(
            fx=float(k[0, 0]),
            fy=float(k[1, 1]),
            cx=float(k[0, 2]),
            cy=float(k[1, 2]),
            width=width,
            height=height,
            skew=float(k[0, 1]),
        )

    # -- JSON -----------------------------------------------------------------------------
    @classmethod
    def from_dict(cls, data: Any) -> Camera:
        """Build from the contract's ``camera`` object (``skew`` optional, default 0)."""
        if not isinstance(data, dict):
            raise InvalidInput(
                "camera must be an object with fx, fy, cx, cy, width, height", field="camera"
            )
        missing = [k for k in ("fx", "fy", "cx", "cy", "width", "height") if k not in data]
        if missing:
            raise InvalidInput(f"camera is missing {', '.join(missing)}", field="camera")
        unknown = sorted(set(data) - {"fx", "fy", "cx", "cy", "width", "height", "skew"}, key=str)
        if unknown:
            raise InvalidInput(f"camera has unknown fields {show_names(unknown)}", field="camera")
        return cls(
            fx=data["fx"],
            fy=data["fy"],
            cx=data["cx"],
            cy=data["cy"],
            width=data["width"],
            height=data["height"],
            skew=data.get("skew", 0.0),
        )

    def to_dict(self) -> dict[str, float]:
        """The contract's ``camera`` object."""
        return {
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "skew": self.skew,
            "width": self.width,
            "height": self.height,
        }
