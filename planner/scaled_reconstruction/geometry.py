"""Small geometric helpers shared by the routes.

Homogeneous coordinates, Hartley normalization, the cross product, the collinearity measure
of a set of pixels, the least-squares plane through 3-D points, the angle between two
rotations, and the boolean mask of the marks of a plane.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


def homog(m: np.ndarray) -> np.ndarray:
    """(n, 2) -> (n, 3) by appending ones."""
    return np.column_stack([m, np.ones(len(m))])


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a × b`` of 3-vectors ``a``, ``b`` (..., 3), broadcast against each other: numpy's
    ``np.cross`` bit for bit (the same products and differences, in the same order) without
    its axis bookkeeping (a third of its time on the reconstruction's single vectors).
    float64 out; ``ValueError`` unless both last axes have length 3."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.shape[-1:] != (3,) or b.shape[-1:] != (3,):
        raise ValueError(f"3-vectors expected, got shapes {a.shape} and {b.shape}")
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a1 * b2 - a2 * b1
    out[..., 1] = a2 * b0 - a0 * b2
    out[..., 2] = a0 * b1 - a1 * b0
    return out


def hartley(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Similarity ``T`` (3, 3) moving ``pts`` (n, 2) to centroid 0, mean distance sqrt(2).

    Returns ``(T, (pts - centroid) * scale)``, the normalized points (n, 2).
    """
    c = pts.mean(axis=0)
    dist = np.linalg.norm(pts - c, axis=1).mean()
    s = math.sqrt(2.0) / dist if dist > 0 else 1.0
    T = np.array([[s, 0.0, -s * c[0]], [0.0, s, -s * c[1]], [0.0, 0.0, 1.0]])
    return T, (pts - c) * s


def dehomog(x: np.ndarray) -> np.ndarray:
    """(n, 3) -> (n, 2) dividing by the last coordinate."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return x[:, :2] / x[:, 2:3]


def collinearity(pts: np.ndarray) -> float:
    """Smallest / largest singular value of the centered pixels (n, 2); 0 means collinear."""
    s = np.linalg.svd(pts - pts.mean(axis=0), compute_uv=False)
    return float(s[1] / s[0]) if s[0] > 0 else 0.0


def collinearities(sets: np.ndarray) -> np.ndarray:
    """:func:`collinearity` of each of ``sets`` (k, n, 2) pixels, in one batched SVD: (k,),
    the same values bit for bit (``tests/test_scaled_reconstruction.py``)."""
    s = np.linalg.svd(sets - sets.mean(axis=1, keepdims=True), compute_uv=False)
    out = np.zeros(len(sets))
    np.divide(s[:, 1], s[:, 0], out=out, where=s[:, 0] > 0)
    return out


def plane_through(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The least-squares plane through ``points`` (k, 3), k >= 3, in their frame: its unit
    normal (3,) (the right singular vector of the centered points of least singular value;
    its sign is arbitrary) and the centroid (3,) it passes through."""
    c = points.mean(axis=0)
    return np.linalg.svd(points - c)[2][-1], c


def angle_deg(R1: np.ndarray, R2: np.ndarray) -> float:
    """Angle (degrees) of the rotation ``R1^T R2``."""
    c = (float(np.trace(R1.T @ R2)) - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def plane_mask(n: int, plane: Sequence[int]) -> np.ndarray:
    """(n,) boolean mask, True for the marks ``plane`` (indices into the ``n`` marks)."""
    on = np.zeros(n, dtype=bool)
    on[list(plane)] = True
    return on
