"""The potential field's walk, compiled (numba): eqs. 1, 6-8, 17-22 at machine speed.

:mod:`.potential_field` defines the field (its settings, the zones narrowed at the ends, the
result) and runs the walk through this module, which holds the per-step work -- the
configuration's pixels and clearances, the barriers' image gradients (eqs. 18, 22 as their
text defines them, :mod:`.barriers`), the modified forces (eqs. 6, 8), the backtracking
step, the attraction modes and the escape (the rules are documented in
:mod:`.potential_field`) -- as compiled loops over plain arrays.  The geometry is the
kernel's own compiled functions (:func:`~.parameterization.rodrigues_into`,
:func:`~.camera.frame_into`, :func:`~.camera.project_into`,
:func:`~.interaction_matrix.blocks_into`, :func:`~.interaction_matrix.feature_jacobian_into`).

The walk runs in chunks: it returns to Python every ``BUDGET_CHECK_EVERY`` steps (the time
budget), when its sample buffers are full (they grow), when it needs more of the escape's
random directions (drawn in Python from the seeded generator, in order) and when it ends.
The slow reference of the same rules in numpy is kept in ``tests/field_reference.py`` as
the oracle of this module (``tests/test_field_kernel.py``).

Compiled code is cached on disk (:mod:`.jit`): a process loads it in about half a second;
the first process after an install or a change compiles it (about 30-40 s on 2 cores):
``vsplan serve`` does that once, in a process of its own, before its workers start
(:func:`~.pipeline.warm_up`), and the Dockerfile at the image's build.
"""

from __future__ import annotations

import math

import numpy as np

from .barriers import nearest_edge, occlusion_distances_into, profile_slope
from .camera import frame_into, project_into
from .interaction_matrix import blocks_into, feature_jacobian_into
from .jit import njit
from .parameterization import rodrigues_into, rotation_jacobian_into

#: Attraction modes (the ``mode`` of the walk's state).
CARTESIAN, CENTERED, REPULSE = 0, 1, 2
#: What a chunk of the walk ended with.
DONE, NEED_BUDGET, NEED_SPACE, NEED_RANDOM, SAMPLE_CAP, LOCAL_MINIMUM, MAX_ITERATIONS = range(7)
#: Indices into the walk's integer state.
IT, COUNT, MODE, ESCAPES, REPULSE_LEFT, BEST_IT, CHECKED, DRAWS = range(8)
#: Indices into the walk's float state (``REPULSE_DIR`` is the first of 6).
BEST, FAIL_DIST, REPULSE_DIR = 0, 1, 2
#: The time budget is checked every this many steps (and configurations checked).
BUDGET_CHECK_EVERY = 64
#: Backtracking halves an infeasible step down to ε over this before giving up the step.
BACKTRACK_DIVISOR = 256
#: A step counts as progress when the progress metric falls by this fraction of ε.
PROGRESS_FRACTION = 0.25
#: In the centered mode, every this many steps the field tries the straight segment to the
#: goal (back to the Cartesian mode when it is free).
LINE_CHECK_EVERY = 5

# Layout of the real parameters ``fp`` (one array, built by potential_field.Field):
# camera fx, fy, cx, cy, skew, width, height; the mean focal length; visibility on (1/0),
# the largest margin, the safety clearance, γ; the step ε; the goal's centered features
# f* (6); the marks' centroid (3).
FX, FY, CX, CY, SK, W, H, SCALE, VIS, MARGIN_MAX, SAFETY, GAMMA, STEP = range(13)
F_GOAL, CENTROID = 13, 19
N_FP = 22
# Layout of the integer parameters ``ip``: max_iterations, max_samples (-1: none),
# stall_window, max_escapes, escape on (1/0).
MAX_ITER, MAX_SAMPLES, STALL_WINDOW, MAX_ESCAPES, ESCAPE = range(5)


@njit(cache=True, error_model="numpy")
def evaluate(P, fp, ups, R, Xc, px, rho, xn):
    """Pixels ``px`` (n, 2), depth ratios ``rho`` (n,) and normalized coordinates ``xn``
    (n, 2) of the configuration ``ups`` (6,) (``R``, ``Xc`` scratch (3, 3), (n, 3), also
    written); returns the smallest border clearance (pixels; NaN if a pixel is NaN)."""
    rodrigues_into(ups[3], ups[4], ups[5], R)
    frame_into(P, R, ups[:3], Xc)
    project_into(Xc, fp[FX], fp[FY], fp[CX], fp[CY], fp[SK], px, rho, xn)
    border = np.inf
    for j in range(px.shape[0]):
        u, v = px[j, 0], px[j, 1]
        if u != u or v != v:
            return np.nan
        border = min(border, u, v, fp[W] - u, fp[H] - v)
    return border


@njit(cache=True)
def feasible(fp, rho, border, occ_d, zeta_safe):
    """Every mark in front of the camera, in the image (at least the safety clearance
    inside it with V1 on) and at least ``zeta_safe`` (K,) from every polygon."""
    if not (rho.min() > 1e-9 and math.isfinite(border)):
        return False
    if fp[VIS] != 0.0 and border < fp[SAFETY]:
        return False
    for k in range(len(occ_d)):
        if occ_d[k] < zeta_safe[k]:
            return False
    return True


@njit(cache=True)
def image_gradient(fp, margins, px, border, occ_d, occ, g):
    """γ ∇V1 + Σ χ ∇V2 (n, 2) into ``g``, dimensionless; whether a barrier is active (the
    configuration inside a zone of influence; ``g`` is left at zero otherwise).

    margins: (n, 4) α per mark and image limit; occ: the occlusion arrays (``pt, ea, eb,
    bounds, zeta, influence, weight``).
    """
    pt, ea, eb, bounds, zeta, infl, weight = occ
    g[:] = 0.0
    active = False
    if fp[VIS] != 0.0 and border < fp[MARGIN_MAX]:
        active = True
        gamma = fp[GAMMA]
        for j in range(px.shape[0]):
            u, v = px[j, 0], px[j, 1]
            c0 = profile_slope(u, margins[j, 0])
            c1 = profile_slope(fp[W] - u, margins[j, 1])
            c2 = profile_slope(v, margins[j, 2])
            c3 = profile_slope(fp[H] - v, margins[j, 3])
            g[j, 0] = gamma * (c0 - c1)
            g[j, 1] = gamma * (c2 - c3)
    g2 = np.zeros(g.shape)  # V2's gradient, added to V1's at the end
    occluded = False
    for k in range(len(zeta)):
        if occ_d[k] - zeta[k] < infl[k]:
            active = occluded = True
            dpsi = profile_slope(occ_d[k] - zeta[k], infl[k])
            if not math.isfinite(dpsi):  # at or past ζ: V2 = +inf, no gradient
                continue
            dk, e, tau, dx, dy = nearest_edge(px, pt, ea, eb, bounds[k], bounds[k + 1])
            if dk == 0.0:
                continue
            s = weight[k] * dpsi / dk  # times the unit offset (sign of d included)
            gx, gy = s * dx, s * dy
            g2[pt[e], 0] += gx
            g2[pt[e], 1] += gy
            g2[ea[e], 0] -= (1.0 - tau) * gx
            g2[ea[e], 1] -= (1.0 - tau) * gy
            g2[eb[e], 0] -= tau * gx
            g2[eb[e], 1] -= tau * gy
    if occluded:
        g += g2
    return active


@njit(cache=True)
def repulsive_force(fp, ups, px, rho, xn, R, g, out):
    """``-(∂s/∂Υ)^+ f ∇_s V`` (6,) into ``out`` (eq. 8, ``f`` the mean focal length) for the
    image gradient ``g`` (n, 2), through the 6x6 normal equations (least squares where they
    are singular)."""
    n = px.shape[0]
    S, Q, J = np.empty((2 * n, 3)), np.empty((2 * n, 3)), np.empty((2 * n, 6))
    Jr = np.empty((3, 3))
    blocks_into(xn, rho, fp[FX], fp[FY], fp[SK], S, Q)
    rotation_jacobian_into(ups[3], ups[4], ups[5], False, Jr)
    feature_jacobian_into(S, Q, R, Jr, J)
    rhs = fp[SCALE] * g.reshape(2 * n)
    A = J.T @ J
    b = J.T @ rhs
    try:
        x = np.linalg.solve(A, b)
    except Exception:  # noqa: BLE001 -- numba raises a plain exception for a singular A
        x = np.linalg.lstsq(J, rhs)[0]
    for i in range(6):
        out[i] = -x[i]


@njit(cache=True, error_model="numpy")
def centered_features(fp, P_centroid, ups, R, out):
    """``f = (x_g, y_g, log ρ_g, uθ)`` (6,) of the marks' centroid at ``ups`` into ``out``
    (``R`` (3, 3) scratch, written); returns the centroid in the camera frame (3,)."""
    rodrigues_into(ups[3], ups[4], ups[5], R)
    gc = np.empty((1, 3))
    frame_into(P_centroid, R, ups[:3], gc)
    out[0], out[1], out[2] = gc[0, 0] / gc[0, 2], gc[0, 1] / gc[0, 2], math.log(gc[0, 2])
    out[3], out[4], out[5] = ups[3], ups[4], ups[5]
    return gc[0]


@njit(cache=True, error_model="numpy")
def centered_jacobian(fp, P_centroid, ups, J, e):
    """``∂f/∂Υ = L_f M`` (6, 6) into ``J`` and ``f - f*`` (6,) into ``e``, for the centroid
    features (``M``: eq. 20; ``L_f``: the point interaction matrix of eq. 9 in normalized
    coordinates for ``(x_g, y_g)``, ``d log Z/dt`` and ``J_r^-1`` for ``uθ``)."""
    R, Jr, Ji = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
    gc = centered_features(fp, P_centroid, ups, R, e)
    for i in range(6):
        e[i] -= fp[F_GOAL + i]
    x, y, Z = gc[0] / gc[2], gc[1] / gc[2], gc[2]
    Lf = np.zeros((6, 6))
    Lf[0, 0], Lf[0, 2], Lf[0, 3], Lf[0, 4], Lf[0, 5] = -1 / Z, x / Z, x * y, -(1 + x * x), y
    Lf[1, 1], Lf[1, 2], Lf[1, 3], Lf[1, 4], Lf[1, 5] = -1 / Z, y / Z, 1 + y * y, -x * y, -x
    Lf[2, 2], Lf[2, 3], Lf[2, 4] = -1 / Z, -y, x
    rotation_jacobian_into(ups[3], ups[4], ups[5], True, Ji)
    Lf[3:, 3:] = Ji
    rotation_jacobian_into(ups[3], ups[4], ups[5], False, Jr)
    M = np.zeros((6, 6))
    M[:3, :3] = R.T
    M[3:, 3:] = Jr
    J[:, :] = Lf @ M


@njit(cache=True, error_model="numpy")
def centered_attraction(fp, P_centroid, ups, out):
    """``-(∂f/∂Υ)^-1 (f - f*)`` (6,) into ``out``: the modified force (eq. 6) of
    ``½||f - f*||²``."""
    J, e = np.empty((6, 6)), np.empty(6)
    centered_jacobian(fp, P_centroid, ups, J, e)
    x = np.linalg.solve(J, e)
    for i in range(6):
        out[i] = -x[i]


@njit(cache=True, error_model="numpy")
def _try(P, fp, margins, occ, zeta_safe, ups, R, Xc, px, rho, xn, occ_d, clear):
    """Evaluate ``ups`` into the scratch; feasible (and, with ``clear``, outside every zone
    of influence)?"""
    border = evaluate(P, fp, ups, R, Xc, px, rho, xn)
    if len(occ_d):
        pt, ea, eb, bounds = occ[0], occ[1], occ[2], occ[3]
        occupied = rho.min() > 1e-9 and math.isfinite(border)
        if occupied:
            occlusion_distances_into(px, pt, ea, eb, bounds, occ_d)
        else:
            occ_d[:] = np.nan
    if not feasible(fp, rho, border, occ_d, zeta_safe):
        return False
    if clear:
        g = np.empty(px.shape)
        if image_gradient(fp, margins, px, border, occ_d, occ, g):
            return False
    return True


@njit(cache=True, error_model="numpy")
def segment_free(P, fp, margins, occ, zeta_safe, a, b, samples, clear):
    """Is the straight segment from ``a`` to ``b`` (Υ, (6,)) feasible at ``samples`` points
    (coarse to fine: the odd points first) -- and, with ``clear``, outside every barrier's
    zone of influence there too?"""
    n = P.shape[0]
    R, Xc = np.empty((3, 3)), np.empty((n, 3))
    px, rho, xn = np.empty((n, 2)), np.empty(n), np.empty((n, 2))
    occ_d = np.empty(len(zeta_safe))
    ups = np.empty(6)
    step = 1.0 / samples
    for first in (2, 1):  # lams[1::2] then lams[0::2] of linspace(0, 1, samples + 1)[1:]
        for i in range(first, samples + 1, 2):
            lam = i * step
            for c in range(6):
                ups[c] = (1.0 - lam) * a[c] + lam * b[c]
            if not _try(P, fp, margins, occ, zeta_safe, ups, R, Xc, px, rho, xn, occ_d, clear):
                return False
    return True


@njit(cache=True, error_model="numpy")
def feasible_batch(P, fp, occ, zeta_safe, configurations, out):
    """:func:`feasible` of every configuration (M, 6) into ``out`` (M,) bools."""
    n = P.shape[0]
    R, Xc = np.empty((3, 3)), np.empty((n, 3))
    px, rho, xn = np.empty((n, 2)), np.empty(n), np.empty((n, 2))
    occ_d = np.empty(len(zeta_safe))
    margins = np.empty((0, 4))
    for k in range(configurations.shape[0]):
        ups = np.ascontiguousarray(configurations[k])
        out[k] = _try(P, fp, margins, occ, zeta_safe, ups, R, Xc, px, rho, xn, occ_d, False)


@njit(cache=True, error_model="numpy")
def _metric(fp, P_centroid, mode, ups):
    """The progress metric: ``|f - f*|`` in the centered mode, ``|Υ|`` otherwise."""
    if mode == CENTERED:
        f, R = np.empty(6), np.empty((3, 3))
        centered_features(fp, P_centroid, ups, R, f)
        s = 0.0
        for i in range(6):
            d = f[i] - fp[F_GOAL + i]
            s += d * d
        return math.sqrt(s)
    return math.sqrt(
        ups[0] ** 2 + ups[1] ** 2 + ups[2] ** 2 + ups[3] ** 2 + ups[4] ** 2 + ups[5] ** 2
    )


@njit(cache=True, error_model="numpy")
def walk(P, fp, ip, margins, occ, zeta_safe, directions, U, PX, RHO, st, fs):
    """Run the walk (eq. 1) until it ends or must return to Python; returns the reason.

    P (n, 3) scaled marks; fp, ip: the real and integer parameters (layouts above);
    margins (n, 4); occ: the occlusion arrays; zeta_safe (K,); directions (D, 6): the
    escape's random directions, in the order they are drawn; U (C, 6), PX (C, n, 2),
    RHO (C, n): the samples so far (``st[COUNT]`` of them) and room for more; st, fs: the
    walk's integer and float state (indices above), updated in place.

    Returns ``DONE`` (the goal is the last sample), ``NEED_BUDGET`` (the next step is a
    multiple of ``BUDGET_CHECK_EVERY``: check the time budget and call again),
    ``NEED_SPACE`` (grow the buffers), ``NEED_RANDOM`` (more escape directions),
    ``SAMPLE_CAP`` (the next sample would exceed ``ip[MAX_SAMPLES]``), ``LOCAL_MINIMUM``
    (escapes off or used up; ``fs[FAIL_DIST]`` is ``|Υ|`` there) or ``MAX_ITERATIONS``.
    """
    n = P.shape[0]
    K = len(zeta_safe)
    P_centroid = fp[CENTROID : CENTROID + 3].reshape(1, 3).copy()
    eps = fp[STEP]
    zero = np.zeros(6)
    R, Xc = np.empty((3, 3)), np.empty((n, 3))
    xn = np.empty((n, 2))
    occ_d = np.empty(K)
    g = np.empty((n, 2))
    Fr, Fa, F, cand = np.empty(6), np.empty(6), np.empty(6), np.empty(6)
    while st[IT] < ip[MAX_ITER]:
        it = st[IT] + 1
        if it % BUDGET_CHECK_EVERY == 0 and st[CHECKED] != it:
            st[CHECKED] = it
            return NEED_BUDGET
        if ip[MAX_SAMPLES] >= 0 and st[COUNT] >= ip[MAX_SAMPLES]:
            return SAMPLE_CAP
        if st[COUNT] + 2 > U.shape[0]:
            return NEED_SPACE
        if st[MODE] == CENTERED and st[DRAWS] >= directions.shape[0]:
            return NEED_RANDOM
        st[IT] = it
        last = st[COUNT] - 1
        ups = U[last]
        dist = math.sqrt(
            ups[0] ** 2 + ups[1] ** 2 + ups[2] ** 2 + ups[3] ** 2 + ups[4] ** 2 + ups[5] ** 2
        )
        if dist <= eps and segment_free(P, fp, margins, occ, zeta_safe, ups, zero, 4, False):
            c = st[COUNT]
            U[c] = 0.0
            evaluate(P, fp, U[c], R, Xc, PX[c], RHO[c], xn)
            st[COUNT] = c + 1
            return DONE
        # -- the direction of the force of the current mode at the last sample
        # (the last sample's pixels are re-evaluated: R and xn are not stored)
        border = evaluate(P, fp, ups, R, Xc, PX[last], RHO[last], xn)
        if K:
            occlusion_distances_into(PX[last], occ[0], occ[1], occ[2], occ[3], occ_d)
        if image_gradient(fp, margins, PX[last], border, occ_d, occ, g):
            repulsive_force(fp, ups, PX[last], RHO[last], xn, R, g, Fr)
        else:
            Fr[:] = 0.0
        mode = st[MODE]
        if mode == CARTESIAN:
            for i in range(6):
                F[i] = -ups[i] + Fr[i]
        elif mode == CENTERED:
            centered_attraction(fp, P_centroid, ups, Fa)
            nFa = max(math.sqrt(np.sum(Fa * Fa)), 1e-12)
            for i in range(6):
                F[i] = Fa[i] * (dist / nFa) + Fr[i]
        else:
            nFr = max(1.0, math.sqrt(np.sum(Fr * Fr)))
            for i in range(6):
                F[i] = fs[REPULSE_DIR + i] + Fr[i] / nFr
        nF = math.sqrt(np.sum(F * F))
        if not math.isfinite(nF) or nF < 1e-12:
            for i in range(6):
                F[i] = -ups[i]
            nF = dist
        for i in range(6):
            F[i] = F[i] / nF
        # -- the step, halved until its sample is feasible
        c = st[COUNT]
        step = min(eps, dist)
        added = False
        while True:
            for i in range(6):
                cand[i] = ups[i] + step * F[i]
            U[c] = cand
            if _try(P, fp, margins, occ, zeta_safe, U[c], R, Xc, PX[c], RHO[c], xn, occ_d, False):
                added = True
                break
            step *= 0.5
            if step < eps / BACKTRACK_DIVISOR:
                break
        if added:
            st[COUNT] = c + 1
        stalled = not added
        # -- the mode after the step (the escape)
        last_ups = U[st[COUNT] - 1]
        if mode == REPULSE:
            st[REPULSE_LEFT] -= 1
            if st[REPULSE_LEFT] <= 0 or stalled:
                st[MODE] = CENTERED
                fs[BEST], st[BEST_IT] = _metric(fp, P_centroid, CENTERED, last_ups), it
            continue
        metric = _metric(fp, P_centroid, mode, last_ups)
        if metric < fs[BEST] - PROGRESS_FRACTION * eps:
            fs[BEST], st[BEST_IT] = metric, it
        elif it - st[BEST_IT] > ip[STALL_WINDOW]:
            stalled = True
        if (
            mode == CENTERED
            and it % LINE_CHECK_EVERY == 0
            and segment_free(P, fp, margins, occ, zeta_safe, last_ups, zero, 16, True)
        ):
            st[MODE] = CARTESIAN
            fs[BEST], st[BEST_IT] = _metric(fp, P_centroid, CARTESIAN, last_ups), it
            continue
        if stalled:
            if ip[ESCAPE] == 0 or st[ESCAPES] >= ip[MAX_ESCAPES]:
                fs[FAIL_DIST] = dist
                return LOCAL_MINIMUM
            st[ESCAPES] += 1
            if mode == CARTESIAN:
                st[MODE] = CENTERED
            else:
                st[MODE] = REPULSE
                st[REPULSE_LEFT] = ip[STALL_WINDOW] // 2
                fs[REPULSE_DIR : REPULSE_DIR + 6] = directions[st[DRAWS]]
                st[DRAWS] += 1
            fs[BEST], st[BEST_IT] = _metric(fp, P_centroid, st[MODE], last_ups), it
    return MAX_ITERATIONS
