"""Scaled Euclidean reconstruction from the initial and desired images (paper §3.1-3.3).

Given the pixels of the same ``n`` marks in the initial and in the desired image, recover what
the paper needs to plan a path without a model of the target:

* the rotation ``*R_i`` and the scaled translation ``t_d = *t_i / d*`` of the initial camera,
  placed in the desired camera frame ``F*`` (``X* = R @ X_c + t``);
* the unit normal ``n*`` of the reference plane ``Pi: n*^T X* = d*`` (``d* > 0``);
* the parallax ``kappa_j = d_j / Z*_j`` of every mark (eq. 16), ``d_j = n*^T X*_j - d*``;
* the scaled marks ``P_j = X*_j / d* = m*_j / (n*^T m*_j - kappa_j)``;
* the pixel homography ``G = K H K^-1`` of ``Pi`` with ``H = R^T - R^T t_d n*^T`` (eqs. 11-13).

One entry point, :func:`reconstruct`.  Two routes (``docs/reconstruction.md``):

``"homography"`` (``homography_route``, algebra in ``homography``)
    four or more marks of ``Pi`` are given: normalized DLT for ``G`` (eq. 9 with ``beta_j=0``),
    ``H = K^-1 G K`` (eq. 11), analytic decomposition of ``H`` (eq. 12) into up to four
    ``(R, t_d, n*)``, physical validity (positive depths), and the parallax of the other marks
    from eq. 15/16 picks the right solution.
``"essential"`` (``epipolar``)
    three marks of ``Pi`` (or none: the best-conditioned triple is chosen): normalized
    8-point essential matrix, cheirality, linear triangulation, ``Pi`` through the three marks,
    everything divided by ``d*``.

Both routes end with a bundle adjustment (``bundle_adjustment``: Gaussian maximum likelihood)
of the reprojection error in both images over ``(R, t_d, n*, desired-image positions,
off-plane depths)`` with the marks of ``Pi`` kept on ``Pi``; it is kept only when it lowers
the error and keeps every depth positive, and skipped on the homography route when the linear
solution is decisive and already reprojects within ``FAST_PX`` (noise-free images).  The
essential route first refines ``(R, t/|t|)`` on the Sampson distances; the homography route
bundle-adjusts from every valid decomposition and (n >= 8) from the essential-matrix solution,
and keeps the lowest optimum.

Fallback (``fallback``): pixel noise on a plane seen nearly edge-on in an image can leave the
homography route without a physically valid solution, or three of four plane marks nearly
collinear.  With n >= 8 marks the reconstruction then falls back to the essential-matrix
solution over all marks (or the homography's motions refined on the epipolar geometry) with
``Pi`` fitted through the plane marks, bundle-adjusted with them on ``Pi``, if it explains the
images within ``FALLBACK_MAX_PX``; ``method`` names the start used and a warning says why.

:func:`measure_plane_offset` (``plane_offset``) measures how far one of the marks given as
``Pi`` lies off the plane of the others (the coplanarity F test of ``plane_check``).

Modules, one idea each (each imports only those listed after it; no cycles):

=====================  ===================================================================
``tolerances``         the thresholds (pixels unless said); imports nothing
``geometry``           homogeneous coordinates, Hartley normalization, collinearity,
                       rotation angle, plane mask; imports nothing
``result``             ``Reconstruction``, the working ``State``, validity, reprojection
                       residual; <- geometry
``checks``             input checks (shapes, indices, duplicates, plane shape);
                       <- tolerances, geometry
``homography``         estimate / compose / decompose ``G``, ``H`` (eqs. 9, 11-13), parallax
                       (eq. 15); <- tolerances, geometry
``bundle_adjustment``  the bundle adjustment; <- tolerances, geometry, result
``epipolar``           essential matrix, triangulation, Sampson refinement, ``Pi`` through
                       triangulated marks, triple choice, the essential route;
                       <- tolerances, geometry, result
``homography_route``   the homography route (eqs. 9-12, 15-16); <- tolerances, geometry,
                       result, homography, bundle_adjustment, epipolar
``fallback``           the homography route's fallback; <- tolerances, geometry, result,
                       homography, bundle_adjustment, epipolar
``routes``             route selection (``dispatch``): checks, coincident images, the routes,
                       final bundle adjustment, the result; <- all of the above
``plane_offset``       ``PlaneOffset``, ``measure_plane_offset``; <- tolerances, geometry,
                       result, homography, bundle_adjustment, epipolar, homography_route
=====================  ===================================================================
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..camera import Camera
from .geometry import plane_through
from .homography import compose_homography, decompose_homography, estimate_homography
from .plane_offset import PLANE_FALSE_ALARM, PlaneOffset, measure_plane_offset
from .result import Reconstruction
from .routes import dispatch
from .tolerances import (
    ALL_PLANAR_TOL_PX,
    COINCIDE_TOL_PX,
    COLLINEAR_EXACT_TOL,
    COLLINEAR_TOL,
    COPLANAR_TOL_PX,
    DUPLICATE_TOL,
    FALLBACK_MAX_PX,
)

__all__ = [
    "Reconstruction",
    "reconstruct",
    "estimate_homography",
    "compose_homography",
    "decompose_homography",
    "COPLANAR_TOL_PX",
    "COLLINEAR_TOL",
    "COLLINEAR_EXACT_TOL",
    "DUPLICATE_TOL",
    "COINCIDE_TOL_PX",
    "ALL_PLANAR_TOL_PX",
    "PLANE_FALSE_ALARM",
    "FALLBACK_MAX_PX",
    "PlaneOffset",
    "measure_plane_offset",
    "plane_through",
]


def reconstruct(
    camera: Camera, initial: np.ndarray, desired: np.ndarray, plane: Sequence[int] | None = None
) -> Reconstruction:
    """Scaled Euclidean reconstruction of the initial camera and the marks (paper §3.1-3.2).

    camera:  intrinsics ``K`` (the paper's ``A``).
    initial: (n, 2) pixels of the marks in the initial image.
    desired: (n, 2) pixels of the same marks, same order, in the desired image (``F*``).
    plane:   indices of marks on the reference plane ``Pi``: >= 4 -> homography route
             (eqs. 9-12, parallax eq. 15-16); exactly 3 or ``None`` (chosen) -> essential-matrix
             route (needs n >= 8).  When the homography route finds no physically valid
             solution, or three of four plane marks are nearly (not exactly) collinear in an
             image, and n >= 8: the fallback (:func:`.fallback.homography_fallback`, with a
             warning).
    Returns a :class:`Reconstruction` (rotation ``*R_i``, ``t_d = *t_i/d*``, ``n*``, ``G``,
    ``kappa_j = d_j/Z*_j``, ``P_j = X*_j/d*``, ...).  Coincident images give ``R = I``,
    ``t_d = 0``, ``n* = (0, 0, 1)`` with a warning (zero-length plan).

    Raises ``InvalidInput`` (shapes, non-finite pixels, bad plane indices),
    ``DegenerateConfiguration`` (too few / duplicated / collinear marks, plane marks not
    coplanar) and ``ReconstructionFailed`` (no physically valid solution, and no fallback
    within ``FALLBACK_MAX_PX``).
    """
    return dispatch(camera, initial, desired, plane, refine=True)
