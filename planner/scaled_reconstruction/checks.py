"""Input checks of :func:`~vsplan.planner.scaled_reconstruction.reconstruct`.

Shapes and finiteness of the pixels, the plane indices, enough marks, duplicated marks, and
the shape of the plane marks (collinear in an image, or three of four collinear).  Raises
``InvalidInput`` or ``DegenerateConfiguration`` with a message for a person.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from ..camera import Camera
from ..errors import DegenerateConfiguration, InvalidInput
from .geometry import collinearities, collinearity
from .tolerances import (
    COLLINEAR_EXACT_TOL,
    COLLINEAR_TOL,
    DUPLICATE_TOL,
    MIN_MARKS,
    MIN_MARKS_GENERAL,
)


class CheckedInputs(NamedTuple):
    """The inputs of ``reconstruct`` once checked.

    initial, desired: (n, 2) float pixels; plane: the plane indices (or ``None``);
    near_collinear: why the plane marks are *nearly* collinear (see
    :func:`check_plane_shape`), or ``None``.
    """

    initial: np.ndarray
    desired: np.ndarray
    plane: tuple[int, ...] | None
    near_collinear: str | None


def check_inputs(
    camera: object, initial: object, desired: object, plane: Sequence[int] | None
) -> CheckedInputs:
    """Every check of ``reconstruct``'s inputs, in order: the camera, the pixels (n, 2, finite,
    the same count), the plane indices, at least ``MIN_MARKS`` marks and 3 plane marks, no
    duplicated marks (closer than ``DUPLICATE_TOL`` times the image diagonal), the shape of
    the plane marks (near collinearity tolerated with n >= ``MIN_MARKS_GENERAL``)."""
    if not isinstance(camera, Camera):
        raise InvalidInput("camera must be a Camera", field="camera")
    initial = _as_pixels(initial, "initial")
    desired = _as_pixels(desired, "desired")
    n = len(initial)
    if len(desired) != n:
        raise InvalidInput(
            f"initial and desired must list the same marks: initial has {n} "
            f"marks, desired has {len(desired)}",
            field="desired",
        )
    plane_t = _as_plane(plane, n)
    if n < MIN_MARKS:
        raise DegenerateConfiguration(f"at least {MIN_MARKS} marks are needed, got {n}")
    if plane_t is not None and len(plane_t) < 3:
        raise DegenerateConfiguration(
            f"the plane needs at least 3 marks (4 or more for the homography method), got "
            f"{len(plane_t)}"
        )
    tol = DUPLICATE_TOL * math.hypot(camera.width, camera.height)
    _check_duplicates(initial, tol, "initial")
    _check_duplicates(desired, tol, "desired")
    near_collinear = None
    if plane_t is not None:
        near_collinear = check_plane_shape(
            plane_t, initial, desired, tolerate=n >= MIN_MARKS_GENERAL
        )
    return CheckedInputs(initial, desired, plane_t, near_collinear)


def _as_pixels(value: object, field: str) -> np.ndarray:
    """``value`` as an (n, 2) float array of finite pixel coordinates."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InvalidInput(
            f"{field} must be an (n, 2) array of pixel coordinates: {exc}", field=field
        ) from None
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise InvalidInput(
            f"{field} must have shape (n, 2) (pixel u, v per mark), got shape {arr.shape}",
            field=field,
        )
    bad = np.flatnonzero(~np.all(np.isfinite(arr), axis=1))
    if bad.size:
        raise InvalidInput(
            f"{field} has non-finite pixel coordinates (nan or inf) at marks {bad.tolist()}",
            field=field,
        )
    return arr


def _as_plane(plane: Sequence[int] | None, n: int) -> tuple[int, ...] | None:
    """``plane`` as a tuple of distinct integer indices into the ``n`` marks (or ``None``)."""
    if plane is None:
        return None
    try:
        items = list(plane)
    except TypeError:
        raise InvalidInput("plane must be a list of mark indices", field="plane") from None
    out = []
    for v in items:
        if isinstance(v, bool | np.bool_) or not isinstance(v, int | np.integer):
            raise InvalidInput(f"plane indices must be integers, got {v!r}", field="plane")
        if not 0 <= int(v) < n:
            raise InvalidInput(
                f"plane index {int(v)} is out of range: there are {n} marks "
                f"(valid indices 0..{n - 1})",
                field="plane",
            )
        out.append(int(v))
    if len(set(out)) != len(out):
        dup = sorted({v for v in out if out.count(v) > 1})
        raise InvalidInput(f"plane indices are repeated: {dup}", field="plane")
    return tuple(out)


def _check_duplicates(pts: np.ndarray, tol: float, image: str) -> None:
    """Refuse two marks of ``pts`` (n, 2, pixels) closer than ``tol`` pixels."""
    from scipy.spatial import cKDTree

    pairs = cKDTree(pts).query_pairs(tol)
    if pairs:
        a, b = min(pairs)
        raise DegenerateConfiguration(
            f"duplicate marks: marks {a} and {b} are at the same pixel in the {image} image "
            f"(closer than {tol:.3g} px); every mark must be distinct"
        )


def check_plane_shape(
    plane: tuple[int, ...], initial: np.ndarray, desired: np.ndarray, tolerate: bool = False
) -> str | None:
    """Refuse plane marks collinear in an image, and 4 plane marks of which 3 are.

    tolerate (with >= 4 plane marks): marks only *nearly* collinear (collinearity measure
    between ``COLLINEAR_EXACT_TOL`` and ``COLLINEAR_TOL``) are not refused; the description
    of the first such set is returned instead (the homography route cannot be used, its
    fallback can).  Returns ``None`` when there is none.
    """
    near: list[str] = []
    tolerate = tolerate and len(plane) >= 4
    triples = list(itertools.combinations(plane, 3)) if len(plane) == 4 else []
    for pts, image in ((initial, "initial"), (desired, "desired")):
        # the plane's measure, then its triples' in one batched SVD; judged in order
        values = [collinearity(pts[list(plane)])]
        if triples:
            values += collinearities(pts[np.array(triples)]).tolist()
        for k, c in enumerate(values):
            if c >= COLLINEAR_TOL:
                continue
            if k == 0:
                what, why = f"the plane marks {list(plane)}", "they do not define a plane"
            else:
                what = f"three of the four plane marks, {list(triples[k - 1])},"
                why = "the homography of the plane is undetermined"
            if not tolerate or c < COLLINEAR_EXACT_TOL:
                raise DegenerateConfiguration(f"{what} are collinear in the {image} image: {why}")
            near.append(
                f"{what} are nearly collinear in the {image} image (collinearity {c:.2g} "
                f"< {COLLINEAR_TOL:g}): the plane homography is ill-conditioned"
            )
    return near[0] if near else None
