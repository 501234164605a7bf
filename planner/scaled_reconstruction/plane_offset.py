"""Coplanarity of the plane marks: how far one lies off the plane of the others (in ``d*``).

The reconstruction is redone with one plane mark off ``Pi`` and compared with the coplanar
one by an F test (:class:`PlaneOffset`); ``planner/plane_check.py`` turns it into warnings.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from ..camera import Camera, to_camera_frame
from ..errors import DegenerateConfiguration, ReconstructionFailed
from .bundle_adjustment import bundle_adjust
from .epipolar import (
    decompose_essential,
    estimate_essential,
    refine_epipolar,
    sampson_px,
    state_from_points,
    triangulate,
)
from .geometry import dehomog, homog, plane_mask
from .homography import estimate_homography
from .homography_route import homography_route
from .result import Reconstruction, State, residual_px
from .tolerances import COINCIDE_TOL_PX, EXACT_RMS_PX, FAST_PX, MIN_MARKS_GENERAL


@dataclass(frozen=True)
class PlaneOffset:
    """How far one of the marks given as the plane lies off the plane of the others.

    mark:        index of the mark measured.
    others:      the other plane marks; they define the plane ``Pi'`` it is measured against.
    offset:      signed ``d_j / d*'``: distance of the mark to ``Pi'`` over the distance
                 ``d*'`` of ``Pi'`` to the desired camera center (dimensionless; > 0 on the far
                 side of ``Pi'`` from that center).
    residual_px: RMS reprojection residual (pixels, both images, as ``residual_px`` of a
                 :class:`Reconstruction`) of the reconstruction with ``mark`` off the plane;
                 with 4 plane marks its first-order value, the RMS Sampson distance.
    coplanar_px: that residual with every plane mark on the plane: of the reconstruction
                 given to :func:`measure_plane_offset`, else of one made here (homography
                 route without the transfer-error check); ``inf`` if none is physically valid.
    dof:         redundancy ``n + len(others) - 8`` of the model with ``mark`` off the plane
                 (4 n pixel coordinates, ``3 n + 8 - len(others)`` unknowns).
    f_ratio:     ``dof (coplanar_px^2 - residual_px^2) / residual_px^2``, the F statistic of
                 the one constraint "``mark`` on the plane": under Gaussian pixel noise and
                 coplanar marks it follows F(1, dof); ``nan`` when ``dof < 1``, ``inf`` when
                 ``coplanar_px`` is.  ``residual_px`` is floored at 1e-9 px in the
                 denominator (round-off of noise-free images).
    significant: ``f_ratio`` is above the F(1, dof) quantile ``1 - PLANE_FALSE_ALARM /
                 candidates``: pixel noise alone would explain the misfit of the coplanar
                 reconstruction with probability below ``PLANE_FALSE_ALARM``.
    candidates:  how many plane marks the test chose ``mark`` from (the largest of that many
                 F statistics is tested: the false-alarm probability is divided by it,
                 Bonferroni's bound, so that large planes are not refused for noise).
    """

    mark: int
    others: tuple[int, ...]
    offset: float
    residual_px: float
    coplanar_px: float
    dof: int
    f_ratio: float
    significant: bool
    candidates: int = 1

    def resolved_at(self, false_alarm: float) -> bool:
        """The F test at false-alarm probability ``false_alarm`` over all the candidates
        (``significant`` is the test at ``PLANE_FALSE_ALARM``)."""
        q = 1.0 - false_alarm / max(1, self.candidates)
        return bool(self.dof >= 1 and self.f_ratio > _f_quantile(self.dof, q))


#: False-alarm probability of the coplanarity test (``PlaneOffset.significant``) under pixel
#: noise when the plane marks are coplanar (one test per request).
PLANE_FALSE_ALARM = 1e-4
#: Plane marks tried in turn off the plane by the leave-one-out test: those of largest
#: transfer error under the homography of all the plane marks (a mark off the plane has the
#: largest, or nearly so); a bound on the test's cost for large planes.
LEAVE_ONE_OUT_CANDIDATES = 8


def measure_plane_offset(
    camera: Camera,
    initial: np.ndarray,
    desired: np.ndarray,
    plane: Sequence[int] | None,
    coplanar: Reconstruction | None = None,
    budget: Any = None,
) -> PlaneOffset | None:
    """Distance of a ``plane`` mark to the plane of the other ``plane`` marks, in units of d*.

    camera: intrinsics; initial, desired: (n, 2) pixels; plane: >= 4 mark indices (valid,
    distinct: as ``reconstruct`` checks them); coplanar: ``reconstruct(camera, initial,
    desired, plane)`` when it succeeded (its motion is a start, its residual the coplanar
    fit of the test), else ``None`` (the coplanar fit is then made here).

    The reconstruction is redone with one plane mark ``j`` *off* the plane, the others on it:

    * 4 plane marks: the general route (the plane of the three others imposes nothing):
      the motion minimizing the Sampson distances of all marks, refined from the better of
      ``coplanar``'s motion and (n >= 8) the 8-point solution; triangulation; ``Pi'``
      through ``plane[:3]``, ``j = plane[3]``.  Needs n >= 5 (n >= 8 without ``coplanar``);
      with n = 5 the model has no redundancy (``dof = 0``): the offset is that of an exact
      solution, but pixel noise could explain it as well.
    * 5 or more: leaving each plane mark out in turn (at most ``LEAVE_ONE_OUT_CANDIDATES``,
      those of largest transfer error), the homography of the others and the parallax of
      the mark left out (eqs. 15-16); ``j`` is the mark whose removal leaves the smallest
      residual; that model is then bundle-adjusted (unless it already reprojects within
      ``FAST_PX``: noise-free images).  The test of the largest of these is corrected for
      their number (``PlaneOffset.candidates``).

    budget: a :class:`~vsplan.planner.cost_model.Budget` (or None), checked between the
    candidates.

    The fit is compared with the coplanar one (``f_ratio``).  Returns ``None`` when nothing
    can be measured: fewer than 4 plane marks or 5 marks, coincident images, a pure rotation
    (``coplanar`` with ``t_d = 0``), or no physically valid reconstruction with ``j`` off
    the plane.
    """
    initial = np.asarray(initial, dtype=float)
    desired = np.asarray(desired, dtype=float)
    n = len(initial)
    if plane is None or len(plane) < 4 or n < 5:
        return None
    plane_t = tuple(int(i) for i in plane)
    if np.max(np.abs(initial - desired)) <= COINCIDE_TOL_PX:
        return None
    if coplanar is not None and float(np.linalg.norm(coplanar.translation)) == 0.0:
        return None
    with np.errstate(all="ignore"):
        fit = _off_plane_fit(camera, initial, desired, plane_t, coplanar, budget)
        if fit is None:
            return None
        mark, others, state, res = fit
        P = state.points()
        offset = float(P[mark] @ state.n - 1.0)  # (n*'^T X*_j - d*') / d*'
    if not (math.isfinite(offset) and math.isfinite(res)):
        return None
    r0 = _coplanar_fit_px(camera, initial, desired, plane_t, coplanar)
    return _tested(mark, others, offset, res, r0, n + len(others) - 8, len(plane_t))


def _tested(
    mark: int,
    others: tuple[int, ...],
    offset: float,
    res: float,
    r0: float,
    dof: int,
    n_plane: int,
) -> PlaneOffset:
    """The :class:`PlaneOffset` of the fit with ``mark`` off the plane (residual ``res``)
    against the coplanar one (``r0``), F-tested at ``PLANE_FALSE_ALARM`` (``n_plane`` plane
    marks: one candidate with 4 of them, else ``n_plane``)."""
    check = PlaneOffset(
        mark=mark,
        others=others,
        offset=offset,
        residual_px=res,
        coplanar_px=r0,
        dof=dof,
        f_ratio=_f_ratio(dof, r0, res),
        significant=False,
        candidates=1 if n_plane == 4 else n_plane,
    )
    return replace(check, significant=check.resolved_at(PLANE_FALSE_ALARM))


def _off_plane_fit(
    camera: Camera,
    initial: np.ndarray,
    desired: np.ndarray,
    plane: tuple[int, ...],
    coplanar: Reconstruction | None,
    budget: Any,
) -> tuple[int, tuple[int, ...], State, float] | None:
    """``(j, others, state, residual_px)`` of the reconstruction with the plane mark ``j``
    off the plane of ``others``: the general route with 4 plane marks, the leave-one-out
    test (then bundle-adjusted unless within ``FAST_PX``) with more; ``None`` if there is no
    physically valid one."""
    try:
        if len(plane) == 4:
            return _off_plane_general(camera, initial, desired, plane, coplanar)
        loo = _off_plane_leave_one_out(camera, initial, desired, plane, budget)
        if loo is None:
            return None
        mark, others, state = loo
        on = plane_mask(len(initial), others)
        res = residual_px(camera, state.R, state.t, state.points(), initial, desired)
        if res > FAST_PX:
            state = bundle_adjust(camera, initial, desired, state, on)
            res = residual_px(camera, state.R, state.t, state.points(), initial, desired)
        return mark, others, state, res
    except (DegenerateConfiguration, ReconstructionFailed, np.linalg.LinAlgError):
        return None


def _coplanar_fit_px(
    camera: Camera,
    initial: np.ndarray,
    desired: np.ndarray,
    plane: tuple[int, ...],
    coplanar: Reconstruction | None,
) -> float:
    """``PlaneOffset.coplanar_px``: the residual of ``coplanar``, else of one made here."""
    if coplanar is not None:
        return float(coplanar.residual_px)
    with np.errstate(all="ignore"):
        return _coplanar_residual_px(camera, initial, desired, plane)


def _f_ratio(dof: int, r0: float, res: float) -> float:
    """``PlaneOffset.f_ratio`` of the coplanar residual ``r0`` and the off-plane one ``res``
    (pixels) at redundancy ``dof``."""
    if dof < 1 or math.isnan(r0):
        return math.nan
    if math.isinf(r0):
        return math.inf
    # residuals below EXACT_RMS_PX are floating-point round-off, not evidence
    floor = max(res, EXACT_RMS_PX)
    return dof * (r0 * r0 - res * res) / (floor * floor)


def _coplanar_residual_px(
    camera: Camera, initial: np.ndarray, desired: np.ndarray, plane: tuple[int, ...]
) -> float:
    """RMS reprojection residual (pixels) of the reconstruction with every ``plane`` mark on
    the plane (homography route and bundle adjustment, without the transfer-error check);
    ``inf`` when it has no physically valid solution."""
    try:
        state, done = homography_route(
            camera, initial, desired, plane, [], refine=True, check_coplanar=False
        )
    except (DegenerateConfiguration, ReconstructionFailed):
        return math.inf
    if not done and float(np.linalg.norm(state.t)) > 0.0:
        on = plane_mask(len(initial), plane)
        state = bundle_adjust(camera, initial, desired, state, on)
    return residual_px(camera, state.R, state.t, state.points(), initial, desired)


def _f_quantile(dof: int, q: float) -> float:
    """Quantile ``q`` of Fisher's F(1, dof) distribution."""
    from scipy.special import fdtri

    return float(fdtri(1.0, float(dof), q))


def _off_plane_general(
    camera: Camera,
    initial: np.ndarray,
    desired: np.ndarray,
    plane: tuple[int, ...],
    coplanar: Reconstruction | None,
) -> tuple[int, tuple[int, ...], State, float] | None:
    """Four plane marks: the general reconstruction with ``Pi'`` through ``plane[:3]``.

    The motion minimizes the Sampson distances (pixels) of all marks, refined from the start
    of least Sampson cost (``coplanar``'s motion; with n >= 8 the 8-point solution, skipped
    when ``coplanar``'s motion already has an RMS Sampson distance within ``FAST_PX``), the
    next start if the marks triangulated with it are not all in front of both cameras.
    Returns ``(plane[3], plane[:3], state, rms)``, ``rms`` the RMS Sampson distance over the
    2 n image points (first-order reprojection residual of the general model), or ``None``.
    """
    n = len(initial)
    ms = camera.normalize(desired)
    mi = camera.normalize(initial)

    def rms_of(R: np.ndarray, t: np.ndarray) -> float:
        return math.sqrt(float(np.sum(sampson_px(camera, R, t, initial, desired) ** 2)) / (2 * n))

    starts = []
    if coplanar is not None:
        R, t = np.array(coplanar.rotation), np.array(coplanar.translation)
        starts.append((rms_of(R, t), R, t))
    if n >= MIN_MARKS_GENERAL and not (starts and starts[0][0] <= FAST_PX):
        motion = _eight_point_motion(ms, mi)
        if motion is not None:
            starts.append((rms_of(*motion), *motion))
    for rms, R, t in sorted(starts, key=lambda s: s[0]):
        if rms > FAST_PX:
            R, t = refine_epipolar(camera, initial, desired, R, t)
            rms = rms_of(R, t)
        X = triangulate(R, t, ms, mi)
        if (
            np.all(np.isfinite(X))
            and np.all(X[:, 2] > 0)
            and np.all(to_camera_frame(X, R, t)[:, 2] > 0)
        ):
            return plane[3], plane[:3], state_from_points(R, t, X, plane[:3]), rms
    return None


def _eight_point_motion(ms: np.ndarray, mi: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The decomposition ``(R, t)`` of the 8-point ``E`` of the normalized marks ``ms``, ``mi``
    (n, 2) putting the most marks in front of both cameras; ``None`` if ``E`` is degenerate."""
    try:
        E = estimate_essential(ms, mi)
    except DegenerateConfiguration:
        return None
    best = None
    for R, t in decompose_essential(E):
        X = triangulate(R, t, ms, mi)
        front = int(np.sum((X[:, 2] > 0) & (to_camera_frame(X, R, t)[:, 2] > 0)))
        if best is None or front > best[0]:
            best = (front, R, t)
    assert best is not None
    return best[1], best[2]


def _leave_one_out_candidates(
    initial: np.ndarray, desired: np.ndarray, plane: tuple[int, ...]
) -> tuple[int, ...]:
    """At most ``LEAVE_ONE_OUT_CANDIDATES`` plane marks, largest transfer error first."""
    if len(plane) <= LEAVE_ONE_OUT_CANDIDATES:
        return plane
    idx = list(plane)
    try:
        G, _ = estimate_homography(desired[idx], initial[idx])
        err = np.linalg.norm(dehomog(homog(desired[idx]) @ G.T) - initial[idx], axis=1)
    except (DegenerateConfiguration, np.linalg.LinAlgError):
        return plane
    order = np.argsort(-np.nan_to_num(err, nan=np.inf), kind="stable")
    return tuple(idx[k] for k in order[:LEAVE_ONE_OUT_CANDIDATES])


def _off_plane_leave_one_out(
    camera: Camera,
    initial: np.ndarray,
    desired: np.ndarray,
    plane: tuple[int, ...],
    budget: Any = None,
) -> tuple[int, tuple[int, ...], State] | None:
    """Five or more plane marks: each candidate (:func:`_leave_one_out_candidates`) left out
    in turn, the linear homography route over the others.  Returns ``(j, others, state)``
    for the mark ``j`` whose removal best explains the images (least reprojection residual;
    a mark off the plane spoils every homography it takes part in), or ``None`` when no such
    reconstruction is physically valid.  budget: checked before each candidate."""
    found = None
    for j in _leave_one_out_candidates(initial, desired, plane):
        if budget is not None:
            budget.check("checking the plane claim")
        others = tuple(k for k in plane if k != j)
        try:
            state, _ = homography_route(
                camera, initial, desired, others, [], refine=False, check_coplanar=False
            )
        except (DegenerateConfiguration, ReconstructionFailed):
            continue
        res = residual_px(camera, state.R, state.t, state.points(), initial, desired)
        if math.isfinite(res) and (found is None or res < found[0]):
            found = (res, j, others, state)
    if found is None:
        return None
    return found[1], found[2], found[3]
