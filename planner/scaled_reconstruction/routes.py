"""Route selection: from checked inputs to a :class:`Reconstruction`.

Coincident images -> the identity.  >= 4 plane marks -> the homography route, or its
fallback.  Otherwise (3 plane marks or none, n >= 8) -> the homography route over all marks
if one homography transfers them all within ``ALL_PLANAR_TOL_PX`` (coplanar target, pure
rotation), else the essential-matrix route.  Then the final bundle adjustment (unless the
route already made it) and the result.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..camera import Camera
from ..errors import DegenerateConfiguration, PlanningError, ReconstructionFailed
from .bundle_adjustment import bundle_adjust
from .checks import check_inputs
from .epipolar import choose_triple, essential_route
from .fallback import fallback_warning, homography_fallback
from .geometry import homog, plane_mask
from .homography import compose_homography, estimate_homography
from .homography_route import homography_route
from .result import Reconstruction, State, residual_px
from .tolerances import ALL_PLANAR_TOL_PX, COINCIDE_TOL_PX, FALLBACK_MAX_PX, MIN_MARKS_GENERAL


@dataclass(frozen=True)
class _Route:
    """What a route gave: ``method`` (``Reconstruction.method``), ``state``, whether it is
    already ``refined`` (bundle-adjusted, or exact), the ``plane`` reported and the marks
    ``on_plane`` held on ``Pi`` by the final bundle adjustment."""

    method: str
    state: State
    refined: bool
    plane: tuple[int, ...]
    on_plane: tuple[int, ...]


def dispatch(
    camera: Camera,
    initial: np.ndarray,
    desired: np.ndarray,
    plane: Sequence[int] | None,
    refine: bool,
) -> Reconstruction:
    """``reconstruct`` with the final bundle adjustment optional (for measurements).

    initial, desired: (n, 2) pixels; plane: indices of marks of ``Pi`` or ``None``; see
    :func:`~vsplan.planner.scaled_reconstruction.reconstruct`.
    """
    initial, desired, plane_t, near_collinear = check_inputs(camera, initial, desired, plane)
    if np.max(np.abs(initial - desired)) <= COINCIDE_TOL_PX:
        return _coincident_images(camera, initial, desired, plane_t)
    warnings: list[str] = []
    if plane_t is not None and len(plane_t) >= 4:
        route = _plane_route(camera, initial, desired, plane_t, near_collinear, warnings, refine)
    else:
        route = _general_route(camera, initial, desired, plane_t, warnings, refine)
    state = route.state
    if refine and not route.refined and float(np.linalg.norm(state.t)) > 0.0:
        on = plane_mask(len(initial), route.on_plane)
        state = bundle_adjust(camera, initial, desired, state, on)
    return _result(camera, initial, desired, state, route, warnings)


def _coincident_images(
    camera: Camera, initial: np.ndarray, desired: np.ndarray, plane: tuple[int, ...] | None
) -> Reconstruction:
    """``R = I``, ``t_d = 0``, ``n* = (0, 0, 1)``, marks at unit depth, with a warning; the
    plane is the best-conditioned triple when none is given."""
    ms = camera.normalize(desired)
    if plane is None:
        X = homog(ms)
        plane = choose_triple(X, X, initial, desired)
    return Reconstruction(
        rotation=np.eye(3),
        translation=np.zeros(3),
        normal=np.array([0.0, 0.0, 1.0]),
        homography=np.eye(3),
        parallax=np.zeros(len(initial)),
        points=homog(ms),
        plane=plane,
        residual_px=0.0,
        method="homography",
        warnings=(
            "initial and desired images coincide: R = I, t_d = 0; the plane normal "
            "is undetermined and set to (0, 0, 1), marks placed at unit depth",
        ),
    )


def _plane_route(
    camera: Camera,
    initial: np.ndarray,
    desired: np.ndarray,
    plane: tuple[int, ...],
    near_collinear: str | None,
    warnings: list[str],
    refine: bool,
) -> _Route:
    """>= 4 plane marks: the homography route, or (no physically valid solution, or plane
    marks nearly collinear) its fallback, whose warning replaces the route's notes."""
    notes: list[str] = []
    failure: PlanningError | None = None
    if near_collinear is not None:
        failure = DegenerateConfiguration(near_collinear)
    else:
        try:
            state, done = homography_route(camera, initial, desired, plane, notes, refine)
        except ReconstructionFailed as exc:
            failure = exc
    if failure is None:
        warnings += notes
        return _Route("homography", state, done, plane, plane)
    res, method, state = _fallback_or_raise(camera, initial, desired, plane, refine, failure)
    warnings.append(fallback_warning(failure.message, method, plane, len(initial), res))
    return _Route(method, state, True, plane, plane)


def _fallback_or_raise(
    camera: Camera,
    initial: np.ndarray,
    desired: np.ndarray,
    plane: tuple[int, ...],
    refine: bool,
    failure: PlanningError,
) -> tuple[float, str, State]:
    """:func:`homography_fallback`, or ``failure`` raised (extended, with n >= 8, by why the
    fallback did not help)."""
    fallback = homography_fallback(camera, initial, desired, plane, refine)
    if fallback is not None:
        return fallback
    if len(initial) < MIN_MARKS_GENERAL:
        raise failure  # no fallback with fewer than 8 marks
    raise type(failure)(
        f"{failure.message}; no fallback (the essential-matrix method over all "
        f"marks, the motions of the plane homography refined on the epipolar "
        f"geometry) explains the images within {FALLBACK_MAX_PX:g} px RMS either",
        **failure.details,
    ) from None


def _general_route(
    camera: Camera,
    initial: np.ndarray,
    desired: np.ndarray,
    plane: tuple[int, ...] | None,
    warnings: list[str],
    refine: bool,
) -> _Route:
    """3 plane marks or none (n >= 8): the homography route over all marks when one
    homography transfers them all within ``ALL_PLANAR_TOL_PX``, else the essential route."""
    n = len(initial)
    if n < MIN_MARKS_GENERAL:
        raise DegenerateConfiguration(
            f"with {'3 plane marks' if plane else 'no plane marks given'} the general "
            f"(essential-matrix) method needs at least {MIN_MARKS_GENERAL} marks, got {n}; "
            f"give 4 or more coplanar marks as the plane instead"
        )
    try:
        _, rms_all = estimate_homography(desired, initial)
    except DegenerateConfiguration:
        rms_all = math.inf
    if rms_all <= ALL_PLANAR_TOL_PX:
        warnings.append(
            f"all marks fit one homography within {rms_all:.3g} px (coplanar target or "
            f"pure rotation): used the homography method with every mark on the plane"
        )
        all_idx = tuple(range(n))
        state, done = homography_route(
            camera, initial, desired, all_idx, warnings, refine, check_coplanar=False
        )
        return _Route("homography", state, done, all_idx if plane is None else plane, all_idx)
    state, plane = essential_route(camera, initial, desired, plane, refine)
    return _Route("essential", state, False, plane, plane)


def _result(
    camera: Camera,
    initial: np.ndarray,
    desired: np.ndarray,
    state: State,
    route: _Route,
    warnings: list[str],
) -> Reconstruction:
    """The :class:`Reconstruction` of ``state``: ``G = K H K^-1`` (eq. 13), the scaled marks,
    the reprojection residual, the warnings without repeats."""
    P = state.points()
    H = compose_homography(state.R, state.t, state.n)
    return Reconstruction(
        rotation=state.R,
        translation=state.t,
        normal=state.n,
        homography=camera.K @ H @ camera.K_inv,
        parallax=state.kappa,
        points=P,
        plane=tuple(route.plane),
        residual_px=residual_px(camera, state.R, state.t, P, initial, desired),
        method=route.method,
        warnings=tuple(dict.fromkeys(warnings)),
    )
