"""The fallback of the homography route: the general two-view model with the plane marks on
``Pi``, for when the route has no physically valid solution (pixel noise on a plane seen
nearly edge-on) or three of four plane marks are nearly collinear; n >= 8 marks."""

from __future__ import annotations

import math

import numpy as np

from ..camera import Camera
from ..errors import DegenerateConfiguration, ReconstructionFailed
from .bundle_adjustment import bundle_adjust
from .epipolar import essential_state, refine_epipolar, state_from_points, triangulate
from .geometry import homog, plane_mask
from .homography import decompose_homography, estimate_homography, euclidean_homography
from .result import State, is_valid, residual_px
from .tolerances import FALLBACK_MAX_PX, MIN_MARKS_GENERAL

_NO_START = (DegenerateConfiguration, ReconstructionFailed, np.linalg.LinAlgError)


def homography_fallback(
    camera: Camera, initial: np.ndarray, desired: np.ndarray, plane: tuple[int, ...], refine: bool
) -> tuple[float, str, State] | None:
    """A reconstruction with the ``plane`` marks on ``Pi`` when the homography route cannot
    give one: ``(residual_px, method, state)``, or ``None``.

    The route fails on noise when ``Pi`` is seen nearly edge-on in an image: its marks are
    then nearly collinear there, and pixel noise of the order of the height of their
    triangles flips the orientation of one of them: no homography maps the plane marks with
    a consistent sign, or every decomposition of the one found puts a mark behind a camera,
    or three of them end up nearly collinear.  The other marks are not affected, and with
    n >= 8 of them the general two-view model is well determined.  Starts:

    * ``"essential"``: the essential-matrix solution over all marks (8-point, cheirality,
      Sampson refinement, triangulation) with ``Pi`` fitted (least squares) through the
      triangulated plane marks;
    * ``"homography"``: the motion of each decomposition of the plane homography
      (:func:`_homography_motions`), refined on the Sampson distances of all marks (which
      do not see on which side of a camera a mark is), then triangulation and ``Pi`` as
      above -- for when the 8-point solution puts a mark behind a camera;

    each bundle-adjusted (unless not ``refine``) with the plane marks on ``Pi``: the
    maximum-likelihood model of the homography route.  The physically valid result of least
    residual is kept if it explains the images within ``FALLBACK_MAX_PX`` (pixel noise does;
    wrong correspondences do not).  ``None`` with fewer than 8 marks: with 5-7 marks the
    model is too weakly determined to tell a wrong solution by its residual (measured on the
    scene of the tests cut to 5 and 6 marks: 19 of 29 and 11 of 32 such answers were off by
    more than 15 deg, with a sub-pixel residual).
    """
    n = len(initial)
    if n < MIN_MARKS_GENERAL:
        return None
    on = plane_mask(n, plane)
    with np.errstate(all="ignore"):
        starts = _starts(camera, initial, desired, plane)
        found = _valid_fits(camera, initial, desired, on, starts, refine)
    found.sort(key=lambda f: (f[0], f[1]))
    if not found or not found[0][0] <= FALLBACK_MAX_PX:
        return None
    res, _, method, state = found[0]
    return res, method, state


def _starts(
    camera: Camera, initial: np.ndarray, desired: np.ndarray, plane: tuple[int, ...]
) -> list[tuple[str, State]]:
    """``("essential", state)`` (if the 8-point solution is physically valid), then
    ``("homography", state)`` per usable motion of the plane homography."""
    starts: list[tuple[str, State]] = []
    try:
        starts.append(("essential", essential_state(camera, initial, desired, plane)))
    except _NO_START:
        pass
    try:
        motions = _homography_motions(camera, initial, desired, plane)
    except _NO_START:
        motions = []
    ms, mi = camera.normalize(desired), camera.normalize(initial)
    for R, t in motions:
        R, t = refine_epipolar(camera, initial, desired, R, t)
        X = triangulate(R, t, ms, mi)
        if np.all(np.isfinite(X)):
            try:
                starts.append(("homography", state_from_points(R, t, X, plane)))
            except DegenerateConfiguration:
                pass
    return starts


def _valid_fits(
    camera: Camera,
    initial: np.ndarray,
    desired: np.ndarray,
    on: np.ndarray,
    starts: list[tuple[str, State]],
    refine: bool,
) -> list[tuple[float, int, str, State]]:
    """``(residual_px, start index, method, state)`` of each start, bundle-adjusted when
    ``refine``, that is physically valid with a finite residual."""
    found: list[tuple[float, int, str, State]] = []
    for k, (method, st) in enumerate(starts):
        if refine:
            st = bundle_adjust(camera, initial, desired, st, on)
        if not is_valid(st):
            continue
        res = residual_px(camera, st.R, st.t, st.points(), initial, desired)
        if math.isfinite(res):
            found.append((res, k, method, st))
    return found


def _homography_motions(
    camera: Camera, initial: np.ndarray, desired: np.ndarray, plane: tuple[int, ...]
) -> list[tuple[np.ndarray, np.ndarray]]:
    """The motions ``(R, t_d)`` of the decompositions of the plane homography, unchecked.

    As the homography route (eqs. 9-12) but without its physical checks: the sign of ``H``
    puts most plane marks in front of the initial camera (the route refuses mixed signs),
    each decomposition with ``det R > 0``, a translation and most plane marks in front of
    ``F*`` is kept.
    """
    on = plane_mask(len(initial), plane)
    G, _ = estimate_homography(desired[on], initial[on])
    ms = homog(camera.normalize(desired))[on]
    H = euclidean_homography(camera, G)
    if float(np.sum(np.sign((ms @ H.T)[:, 2]))) < 0:
        H = -H
    return [
        (R, t_d)
        for R, t_d, nrm in decompose_homography(H)
        if np.linalg.det(R) > 0.5
        and float(np.linalg.norm(t_d)) > 0.0
        and float(np.sum(np.sign(ms @ nrm))) > 0
    ]


def fallback_warning(
    failure: str, method: str, plane: tuple[int, ...], n: int, residual: float
) -> str:
    """The warning of a reconstruction made by :func:`homography_fallback`."""
    how = (
        "the essential-matrix method over all"
        if method == "essential"
        else "the motion of a decomposition of the plane homography refined on the epipolar "
        "geometry of all"
    )
    return (
        f"fallback from the homography method: {failure} (pixel noise does this to a plane "
        f"seen nearly edge-on); used {how} {n} marks, the plane fitted through the plane "
        f"marks {list(plane)}, and a bundle adjustment with the plane marks on the plane, "
        f"which explains the images within {residual:.3g} px RMS"
    )
