"""Rounding the corners of the potential field's camera path (before the timing law).

The potential field's path is a polyline of steps of length ε in Υ; an escape from a local
minimum (§3.4) or a backtracking step turns it abruptly.  A time law along a corner must
stop there (the centripetal acceleration ``|Υ''| σ̇²`` is unbounded at a kink), so the
rest-to-rest law rounds them first: the path is smoothed by a Gaussian kernel over
``ROUNDING_SAMPLES`` samples (the path reflected through its ends, so both ends and the
direction of travel there stay put), and every moved sample must pass the same test as a
sample of the field (:func:`~.potential_field.feasible_configurations`: in front of the
camera, the safety clearance inside the image and from every ζ).  A sample that fails is
moved less (half, a quarter of the way) or not at all: the rounding never trades a
constraint for smoothness.  Between samples the splines are checked afterwards as for any
path (:mod:`.pipeline`).
"""

from __future__ import annotations

import numpy as np

from .camera import Camera
from .potential_field import Field, FieldSettings, feasible_configurations, field_of

#: Standard deviation of the smoothing kernel, in samples of the path.
ROUNDING_SAMPLES = 6.0
#: Fractions of the smoothing move tried for a sample, in order, before leaving it.
BLEND = (1.0, 0.5, 0.25)


def smooth_path(path: np.ndarray, width: float = ROUNDING_SAMPLES) -> np.ndarray:
    """The path (N, 6) convolved with a Gaussian of ``width`` samples; the path is extended
    past each end by its point reflection through that end (``2 Υ_0 - Υ_k``), so a straight
    end stays straight and both ends are kept exactly."""
    U = np.asarray(path, dtype=float)
    n = len(U)
    if n < 3 or width <= 0:
        return U.copy()
    r = int(np.ceil(3.0 * width))
    k = np.arange(-r, r + 1)
    w = np.exp(-0.5 * (k / width) ** 2)
    w /= w.sum()

    # point reflections through both ends, repeated if the path is shorter than the kernel
    def reflected(j: int) -> np.ndarray:
        q, sign, base = j, 1.0, np.zeros(U.shape[1])
        while q < 0 or q > n - 1:
            if q < 0:
                base, q = base + sign * 2.0 * U[0], -q
            else:
                base, q = base + sign * 2.0 * U[-1], 2 * (n - 1) - q
            sign = -sign
        return base + sign * U[q]

    if r <= n - 1:  # one reflection each side: 2 Υ_0 - Υ_k, 2 Υ_{N-1} - Υ_k (the same values)
        before, after = 2.0 * U[0] - U[r:0:-1], 2.0 * U[-1] - U[-2 : -r - 2 : -1]
    else:
        before = np.array([reflected(j) for j in range(-r, 0)])
        after = np.array([reflected(j) for j in range(n, n + r)])
    padded = np.concatenate([before, U, after])
    out = np.stack([np.convolve(padded[:, c], w, mode="valid") for c in range(U.shape[1])], axis=1)
    out[0], out[-1] = U[0], U[-1]
    return out


def round_corners(
    camera: Camera,
    points: np.ndarray,
    path: np.ndarray,
    settings: FieldSettings,
    width: float = ROUNDING_SAMPLES,
    field: Field | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The path (N, 6) with its corners rounded, which samples moved (N,) bools, and which
    to keep (N,) bools: a sample that comes closer than ``1e-6 ε`` to the previous one is
    dropped (a smoothed back-and-forth); the ends are kept.

    camera, points (n, 3) ``X*/d*``, settings: as for the potential field (the feasibility
    test of its samples); field: that field, from ``path[0]`` (the one the path was planned
    in, :attr:`~.potential_field.CameraPath.field`), built here when None.
    """
    U = np.asarray(path, dtype=float)
    target = smooth_path(U, width)
    out = U.copy()
    todo = np.flatnonzero(np.linalg.norm(target - U, axis=1) > 1e-12)
    todo = todo[(todo > 0) & (todo < len(U) - 1)]
    moved = np.zeros(len(U), dtype=bool)
    if field is None and len(todo):
        field = field_of(camera, points, U[0], settings)
    for a in BLEND:
        if not len(todo):
            break
        cand = U[todo] + a * (target[todo] - U[todo])
        ok = feasible_configurations(camera, points, U[0], settings, cand, field=field)
        out[todo[ok]] = cand[ok]
        moved[todo[ok]] = True
        todo = todo[~ok]
    step = np.linalg.norm(np.diff(out, axis=0), axis=1)
    keep = np.concatenate([[True], step > 1e-6 * settings.step])
    if not keep[-1]:  # keep the goal, drop the sample before it instead
        keep[-1], keep[-2] = True, len(out) == 2
    return out, moved, keep
