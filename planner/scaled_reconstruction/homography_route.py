"""The homography route (paper eqs. 9-12, 15-16): four or more marks of ``Pi`` given.

Normalized DLT for ``G`` over the plane marks (eq. 9 with ``beta_j = 0``), the transfer-error
coplanarity check, ``H = K^-1 G K`` with its physical sign (eq. 11), the analytic
decompositions of ``H`` (eq. 12), physical validity (positive depths), the parallax of the
other marks (eqs. 15-16) and the choice between the valid decompositions: by the parallax
residual, or, when refining, by the lowest bundle-adjusted optimum over every valid
decomposition and (n >= 8) the essential-matrix solution.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ..camera import Camera
from ..errors import DegenerateConfiguration, ReconstructionFailed
from .bundle_adjustment import bundle_adjust
from .epipolar import essential_state
from .geometry import angle_deg, homog, plane_mask
from .homography import decompose_homography, estimate_homography, euclidean_homography, parallax
from .result import State, is_valid, residual_px
from .tolerances import (
    AMBIGUOUS_RATIO,
    COPLANAR_TOL_PX,
    DECISIVE_PX,
    DECISIVE_RATIO,
    EXACT_RMS_PX,
    FAST_PX,
    MIN_MARKS_GENERAL,
)


class _Candidate(NamedTuple):
    """A physically valid decomposition of ``H``: its linear reprojection residual (pixels),
    ``-n*_z`` (the tilt of ``Pi`` from the desired optical axis), decomposition order."""

    residual: float
    tilt: float
    order: int
    state: State


def homography_route(
    camera: Camera,
    initial: np.ndarray,
    desired: np.ndarray,
    plane: tuple[int, ...],
    warnings: list[str],
    refine: bool,
    check_coplanar: bool = True,
) -> tuple[State, bool]:
    """Homography route (eqs. 9-12, 15-16).  Returns ``(state, already_refined)``.

    initial, desired: (n, 2) pixels; plane: >= 4 indices of marks of ``Pi``; warnings: the
    route's notes are appended to it.  Raises ``DegenerateConfiguration`` (plane marks not
    coplanar within ``COPLANAR_TOL_PX``, when ``check_coplanar``) and ``ReconstructionFailed``
    (no physically valid decomposition).
    """
    on = plane_mask(len(initial), plane)
    G = _plane_homography(initial, desired, on, plane, check_coplanar)
    ms = homog(camera.normalize(desired))
    mi = homog(camera.normalize(initial))
    H = _with_physical_sign(euclidean_homography(camera, G), ms[on])
    cands = _valid_decompositions(camera, H, ms, mi, on, initial, desired, warnings)
    if np.linalg.norm(cands[0].state.t) == 0.0:
        warnings.append(
            "pure rotation between the images: the scaled translation is 0, the "
            "plane normal (set to (0, 0, 1)) and the parallax of off-plane marks "
            "(set to 0) are undetermined"
        )
        return cands[0].state, False
    if not (~on).any():
        return _planar_only_choice(cands, warnings), False
    return _parallax_choice(camera, initial, desired, plane, on, cands, warnings, refine)


def _plane_homography(
    initial: np.ndarray,
    desired: np.ndarray,
    on: np.ndarray,
    plane: tuple[int, ...],
    check_coplanar: bool,
) -> np.ndarray:
    """Pixel homography ``G`` (3, 3) of the plane marks ``on`` (eq. 9); refuses (when
    ``check_coplanar``) an RMS transfer error above ``COPLANAR_TOL_PX``."""
    G, rms = estimate_homography(desired[on], initial[on])
    if check_coplanar and rms > COPLANAR_TOL_PX:
        raise DegenerateConfiguration(
            f"the marks given as the plane {list(plane)} are not coplanar: the best homography "
            f"leaves an RMS transfer error of {rms:.3g} px (tolerance {COPLANAR_TOL_PX} px)",
            field="plane",
        )
    return G


def _with_physical_sign(H: np.ndarray, ms_on: np.ndarray) -> np.ndarray:
    """``H`` or ``-H``: the sign putting the plane marks (``ms_on`` (m, 3), homogeneous
    normalized desired coordinates) in front of the initial camera, ``(H m*)_3 > 0``."""
    z = (ms_on @ H.T)[:, 2]
    if np.all(z < 0):
        H = -H
    elif not np.all(z > 0):
        raise ReconstructionFailed(
            "no physically valid reconstruction: the plane homography puts some plane marks "
            "behind the initial camera"
        )
    return H


def _valid_decompositions(
    camera: Camera,
    H: np.ndarray,
    ms: np.ndarray,
    mi: np.ndarray,
    on: np.ndarray,
    initial: np.ndarray,
    desired: np.ndarray,
    warnings: list[str],
) -> list[_Candidate]:
    """The physically valid decompositions of ``H`` (eq. 12) with their parallax, in
    decomposition order; ``ReconstructionFailed`` if there is none."""
    cands: list[_Candidate] = []
    for R, t_d, nrm in decompose_homography(H):
        st = _decomposition_state(H, R, t_d, nrm, ms, mi, on, warnings)
        if st is None:
            continue
        res = residual_px(camera, R, t_d, st.points(), initial, desired)
        cands.append(_Candidate(res, -nrm[2], len(cands), st))
    if not cands:
        raise ReconstructionFailed(
            "no physically valid reconstruction: every decomposition of the plane homography "
            "puts some mark behind a camera"
        )
    return cands


def _decomposition_state(
    H: np.ndarray,
    R: np.ndarray,
    t_d: np.ndarray,
    nrm: np.ndarray,
    ms: np.ndarray,
    mi: np.ndarray,
    on: np.ndarray,
    warnings: list[str],
) -> State | None:
    """The state of one decomposition ``(R, t_d, n*)``, the off-plane marks placed by their
    parallax (eqs. 15-16); ``None`` unless ``R`` is a rotation, the plane marks are in front
    of ``F*`` (``d* > 0``) and every mark is at positive depth in both cameras.

    ms, mi: (n, 3) homogeneous normalized coordinates, desired and initial images.
    """
    if np.linalg.det(R) < 0.5:
        return None
    if not np.all(ms[on] @ nrm > 0):  # plane marks in front of F* (d* > 0)
        return None
    off = ~on
    kappa = np.zeros(len(ms))
    pure = float(np.linalg.norm(t_d)) == 0.0
    if off.any() and not pure:
        k_off, ok = parallax(H, R, t_d, ms[off], mi[off])
        kappa[off] = k_off
        if not ok.all():
            warnings.append(
                "some marks are imaged at the epipole: their parallax is "
                "undetermined and was set to 0"
            )
    st = State(R, t_d, nrm, ms[:, :2].copy(), kappa)
    return st if is_valid(st) else None


def _planar_only_choice(cands: list[_Candidate], warnings: list[str]) -> State:
    """Every mark on ``Pi`` (no parallax to tell the decompositions apart): the one whose
    plane normal is most aligned with the desired optical axis, with a warning if two are
    valid."""
    cands.sort(key=lambda c: (c.tilt, c.order))
    if len(cands) > 1:
        warnings.append(
            "the homography decomposition is ambiguous for a planar-only target: two "
            "physically valid solutions; kept the one whose plane normal is most aligned "
            "with the desired optical axis"
        )
    return cands[0].state


def _parallax_choice(
    camera: Camera,
    initial: np.ndarray,
    desired: np.ndarray,
    plane: tuple[int, ...],
    on: np.ndarray,
    cands: list[_Candidate],
    warnings: list[str],
    refine: bool,
) -> tuple[State, bool]:
    """Marks off ``Pi``: the decomposition of least linear residual when it is decisive and
    exact (within ``FAST_PX``) or when not refining (with a warning if not decisive), else
    the lowest bundle-adjusted optimum over every valid decomposition and, with >= 8 marks,
    the essential-matrix solution.  Returns ``(state, already_refined)``."""
    cands.sort(key=lambda c: (c.residual, c.order))
    best = cands[0]
    decisive = len(cands) == 1 or cands[1].residual >= max(
        DECISIVE_RATIO * best.residual, best.residual + DECISIVE_PX
    )
    if decisive and best.residual < FAST_PX:
        return best.state, True
    if not refine or best.residual < EXACT_RMS_PX:
        if not decisive:
            warnings.append(
                f"the homography decomposition is ambiguous: the parallax of the off-plane "
                f"marks fits two solutions almost equally ({best.residual:.3g} px vs "
                f"{cands[1].residual:.3g} px); kept the better one"
            )
        return best.state, False
    starts = [c.state for c in cands]
    if len(initial) >= MIN_MARKS_GENERAL:
        try:
            starts.append(essential_state(camera, initial, desired, plane))
        except (DegenerateConfiguration, ReconstructionFailed):
            pass
    return _lowest_optimum(camera, initial, desired, on, starts, warnings), True


def _lowest_optimum(
    camera: Camera,
    initial: np.ndarray,
    desired: np.ndarray,
    on: np.ndarray,
    starts: list[State],
    warnings: list[str],
) -> State:
    """Bundle-adjust from every start (plane marks ``on`` kept on ``Pi``), keep the lowest
    reprojection residual; warn when another, distinct optimum is within
    ``AMBIGUOUS_RATIO`` of it."""
    refined = []
    for k, st0 in enumerate(starts):
        st = bundle_adjust(camera, initial, desired, st0, on)
        refined.append((residual_px(camera, st.R, st.t, st.points(), initial, desired), k, st))
    refined.sort(key=lambda r: (r[0], r[1]))
    e0, _, s0 = refined[0]
    for e1, _, s1 in refined[1:]:
        if e1 >= AMBIGUOUS_RATIO * e0:
            break
        if _distinct(s0, s1):
            warnings.append(
                f"the reconstruction is ambiguous: two distinct solutions fit the images almost "
                f"equally ({e0:.3g} px vs {e1:.3g} px RMS, rotations "
                f"{angle_deg(s0.R, s1.R):.1f} deg apart); kept the better one"
            )
            break
    return s0


def _distinct(s0: State, s1: State) -> bool:
    """The rotations or the plane normals of two states differ by more than 0.5 deg."""
    return (
        angle_deg(s0.R, s1.R) > 0.5
        or math.degrees(math.acos(min(1.0, abs(float(s0.n @ s1.n))))) > 0.5
    )
