"""The tolerances and thresholds of the scaled Euclidean reconstruction (pixels unless said).

Shared by the input checks, both routes, the fallback and the plane-offset measurement; a
table with the reasons is in ``docs/reconstruction.md``.
"""

from __future__ import annotations

#: RMS symmetric transfer error (pixels) above which the marks given as ``plane`` are declared
#: not coplanar.  0.5 px image noise gives ~0.5 px; a mark 1 cm off a plane 0.5 m away seen
#: with a 0.5 m baseline gives tens of pixels.
COPLANAR_TOL_PX = 2.0
#: Collinearity measure (smallest / largest singular value of the centered pixels of a set of
#: marks, ~ height / base of a triangle) below which the marks are declared collinear.
COLLINEAR_TOL = 1e-3
#: Plane marks (>= 4, or three of four) with a collinearity measure below ``COLLINEAR_TOL``
#: but above this are *nearly* collinear: with n >= 8 marks they are not refused, the
#: reconstruction falls back (``FALLBACK_MAX_PX``).  Pixel noise leaves a triangle whose true
#: height is a few pixels below ``COLLINEAR_TOL`` (~0.1 px over a base of 100 px) in a few
#: percent of the images, but below this (~1e-7 px) with probability ~1e-7: marks that
#: collinear are noise-free images of collinear marks, whose homography is undetermined.
COLLINEAR_EXACT_TOL = 1e-9
#: Two marks closer than ``DUPLICATE_TOL`` times the image diagonal (pixels) are duplicates.
DUPLICATE_TOL = 1e-6
#: All marks within this many pixels in both images: the images coincide (zero-length plan).
COINCIDE_TOL_PX = 1e-9
#: General route: if one homography transfers *all* marks within this RMS (pixels), the
#: 8-point method is degenerate (coplanar target or pure rotation) and the homography route
#: over all marks is used instead.
ALL_PLANAR_TOL_PX = 0.5
#: Relative spread ``(sigma_1 - sigma_3)`` of the singular values of a normalized Euclidean
#: homography below which it is taken as a pure rotation (``t_d = 0``).
PURE_ROTATION_TOL = 1e-9
#: Homography route with off-plane marks, without refinement (exact data): the parallax test
#: (linear residuals) is decisive when the second valid decomposition's residual is
#: >= max(DECISIVE_RATIO * best, best + DECISIVE_PX), else an ambiguity warning is given.
#: With refinement, every start is bundle-adjusted and the lowest optimum kept; a warning is
#: given when another, distinct (> 0.5 deg) optimum is within AMBIGUOUS_RATIO of it.
DECISIVE_RATIO = 3.0
DECISIVE_PX = 1.0
AMBIGUOUS_RATIO = 1.5
#: Homography route without a physically valid solution (pixel noise on a plane seen nearly
#: edge-on): the fallback (the essential-matrix solution over all marks, or the homography's
#: motions refined on the epipolar geometry, then a bundle adjustment) is kept only when it
#: explains the images within this RMS reprojection residual (pixels), the transfer error that
#: ``COPLANAR_TOL_PX`` still ascribes to noise; 1 px noise gives 0.5-0.9 px, wrong
#: correspondences several pixels.
FALLBACK_MAX_PX = COPLANAR_TOL_PX
#: Homography route: when the best linear solution is decisive and already reprojects within
#: this RMS residual (pixels) -- noise-free images, up to their rounding -- the bundle
#: adjustment is skipped (it could only move the answer by ~1e-9 and costs ~20 ms).
FAST_PX = 1e-4

#: Fewest marks of any reconstruction.
MIN_MARKS = 4
#: Fewest marks of the general (essential-matrix) model: the 8-point method, and the
#: homography route's fallback.
MIN_MARKS_GENERAL = 8
#: RMS residual (pixels) below which a fit is exact up to floating-point round-off: the
#: refinements are skipped, and the plane-offset F test floors its residual there.
EXACT_RMS_PX = 1e-9
