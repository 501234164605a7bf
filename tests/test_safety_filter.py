"""The safety filter (``vsplan.control.laws.safety_filter``).

The rows are checked against the barriers' own clearances (finite differences, a brute
force step along the predicted image motion), the QP against scipy's SLSQP on the same
problem, and the closed loop on a kinematic camera (no robot): the camera pose is
integrated with the twist, the true marks projected with ``Camera.project``, and their
clearances computed by ``border_clearances`` / ``occlusion_distances``.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize

from vsplan.control.laws.safety_filter import FilterSettings, SafetyFilter, solve_filter_qp
from vsplan.control.laws.tracking_law import ClassicalIBVS, Gain
from vsplan.planner.barriers import (
    OcclusionConstraint,
    OcclusionGeometry,
    border_clearances,
    occlusion_distances,
)
from vsplan.planner.camera import Camera
from vsplan.planner.interaction_matrix import interaction_matrix
from vsplan.planner.parameterization import rotation_from_utheta

CAM = Camera(fx=800.0, fy=800.0, cx=320.0, cy=240.0, width=640.0, height=480.0)
W, H = CAM.width, CAM.height
D_STAR = 0.8
#: point 0 outside the quadrilateral (1, 2, 3, 4); point 5 outside the triangle (6, 7, 8)
OCCLUSIONS = (OcclusionConstraint(0, (1, 2, 3, 4), 6.0), OcclusionConstraint(5, (6, 7, 8), 4.0))
ZETA = np.array([c.min_distance for c in OCCLUSIONS])


class FixedNominal:
    """A nominal controller with a given twist (6,) and reference (n, 2)."""

    def __init__(self, twist: np.ndarray, reference: np.ndarray) -> None:
        self._twist = twist
        self._reference = reference

    def twist(self, t, s, t_image=None):
        return self._twist

    def reference(self, t):
        return self._reference


def clearances(s: np.ndarray) -> np.ndarray:
    """Every clearance of the filter, in its row order, from the barriers' functions."""
    return np.concatenate(
        [border_clearances(s, W, H).ravel(), occlusion_distances(s, OCCLUSIONS) - ZETA]
    )


def _place_at_distance(center, polygon, direction, target):
    """A point on the ray ``center + r direction`` at signed distance ``target`` (pixels)
    from the convex ``polygon`` (m, 2) around ``center`` (bisection: the distance grows
    along the ray)."""
    geo = OcclusionGeometry([OcclusionConstraint(len(polygon), tuple(range(len(polygon))), 0.0)])
    lo, hi = 0.0, 500.0
    for _ in range(60):
        r = 0.5 * (lo + hi)
        d = geo.distances(np.vstack([polygon, center + r * direction]))[0]
        lo, hi = (r, hi) if d < target else (lo, r)
    return center + 0.5 * (lo + hi) * direction


def random_image(rng: np.random.Generator) -> np.ndarray:
    """(9, 2) pixels: the occlusion marks within a few pixels of their ``ζ``, the triangle
    (6, 7, 8) astride an image border."""
    s = np.empty((9, 2))
    c = rng.uniform([150, 120], [490, 360])
    a = rng.uniform(0, 2 * np.pi)
    r = rng.uniform(30, 60)
    ang = a + np.array([0.0, 0.5, 1.0, 1.5]) * np.pi + rng.uniform(-0.2, 0.2, 4)
    s[1:5] = c + r * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    b = rng.uniform(0, 2 * np.pi)
    s[0] = _place_at_distance(
        c, s[1:5], np.array([np.cos(b), np.sin(b)]), ZETA[0] + rng.uniform(-3.0, 8.0)
    )
    side = rng.integers(4)
    inward = rng.uniform(10, 30)
    along = rng.uniform(60, 400)
    ct = [
        np.array([inward, along * H / W]),
        np.array([W - inward, along * H / W]),
        np.array([along, inward]),
        np.array([along, H - inward]),
    ][side]
    rt = rng.uniform(12, 25)
    ang = rng.uniform(0, 2 * np.pi) + np.array([0.0, 2.0, 4.0]) * np.pi / 3
    s[6:9] = ct + rt * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    b = rng.uniform(0, 2 * np.pi)
    s[5] = _place_at_distance(
        ct, s[6:9], np.array([np.cos(b), np.sin(b)]), ZETA[1] + rng.uniform(-2.0, 6.0)
    )
    return s


def random_case(
    rng: np.random.Generator, noise_px: float = 0.5, settings: FilterSettings | None = None
):
    """A measured image, a nominal twist, a reference near the image and a filter."""
    settings = FilterSettings() if settings is None else settings
    s = random_image(rng)
    rho = rng.uniform(0.7, 1.6, len(s))
    twist = np.concatenate([rng.normal(0.0, 0.15, 3), rng.normal(0.0, 0.4, 3)])
    reference = s + rng.normal(0.0, 6.0, s.shape)
    f = SafetyFilter(
        FixedNominal(twist, reference),
        CAM,
        D_STAR,
        lambda t: rho,
        OCCLUSIONS,
        noise_px=noise_px,
        settings=settings,
    )
    return s, rho, twist, reference, f


@pytest.mark.parametrize("seed", range(5))
def test_rows_are_the_barriers_clearances_and_their_gradients(seed):
    rng = np.random.default_rng(seed)
    s, rho, twist, _, f = random_case(rng)
    rows = f.rows(0.0, s, twist)
    n = len(s)
    assert rows.gradient.shape == (4 * n + len(OCCLUSIONS), 2 * n)
    np.testing.assert_allclose(rows.clearance, clearances(s), rtol=0, atol=1e-9)
    # central differences of the barriers' clearances with respect to each pixel
    step = 1e-6
    fd = np.empty_like(rows.gradient)
    flat = s.ravel()
    for i in range(2 * n):
        e = np.zeros(2 * n)
        e[i] = step
        fd[:, i] = (clearances((flat + e).reshape(n, 2)) - clearances((flat - e).reshape(n, 2))) / (
            2 * step
        )
    np.testing.assert_allclose(rows.gradient, fd, rtol=0, atol=1e-6)
    L = interaction_matrix(CAM, s, rho, D_STAR)
    np.testing.assert_allclose(rows.interaction, L, rtol=1e-14, atol=0)
    np.testing.assert_allclose(rows.A, fd @ L, rtol=1e-6, atol=1e-6)
    gamma = f.settings.gamma
    np.testing.assert_allclose(rows.b, -gamma * (rows.clearance - rows.margin), atol=1e-9)


def _nearest_boundary(point, polygon):
    """Brute force: the nearest edge ``(a, b)`` of ``polygon`` (m, 2) to ``point`` and the
    parameter ``τ`` of the nearest point ``(1 - τ) P_a + τ P_b``."""
    best = (np.inf, 0, 0, 0.0)
    m = len(polygon)
    for a in range(m):
        b = (a + 1) % m
        e = polygon[b] - polygon[a]
        tau = float(np.clip((point - polygon[a]) @ e / (e @ e), 0.0, 1.0))
        dist = np.linalg.norm(point - polygon[a] - tau * e)
        if dist < best[0]:
            best = (dist, a, b, tau)
    return best[1:]


@pytest.mark.parametrize("seed", range(4))
def test_margins_follow_the_rule(seed):
    rng = np.random.default_rng(100 + seed)
    sigma = 0.7
    settings = FilterSettings(
        base_margin_px=1.5, noise_factor=3.0, speed_factor=0.15, reference_fraction=0.5
    )
    s, rho, twist, reference, f = random_case(rng, noise_px=sigma, settings=settings)
    rows = f.rows(0.0, s, twist)
    n = len(s)
    sdot = (interaction_matrix(CAM, s, rho, D_STAR) @ twist).reshape(n, 2)
    speed = np.repeat(np.linalg.norm(sdot, axis=1), 4)
    rel = []
    for c in OCCLUSIONS:
        a, b, tau = _nearest_boundary(s[c.point], s[list(c.polygon)])
        va, vb = sdot[c.polygon[a]], sdot[c.polygon[b]]
        rel.append(np.linalg.norm(sdot[c.point] - (1 - tau) * va - tau * vb))
    speed = np.concatenate([speed, rel])
    wanted = 1.5 + 3.0 * sigma + 0.15 * speed
    cap = 0.5 * np.maximum(clearances(reference), 0.0)
    np.testing.assert_allclose(rows.margin, np.minimum(wanted, cap), rtol=1e-9, atol=1e-9)
    # the case exercises both branches of the rule
    assert np.any(wanted < cap) and np.any(wanted > cap)


def test_filtered_twists_keep_every_row_and_the_rows_predict_the_clearances():
    rng = np.random.default_rng(7)
    active = feasible = 0
    for _ in range(60):
        s, rho, twist, _, f = random_case(rng)
        T = f.twist(0.0, s)
        rows = f.rows(0.0, s, twist)
        active += f.active_frames
        if f.infeasible_frames:
            continue
        feasible += 1
        assert np.all(rows.A @ T - rows.b >= -1e-7)
        # brute force: step the measured marks along the predicted image motion
        # (first order: the residual of h + dt ∇h L̂ T falls 100-fold for a 10-fold dt)
        sdot = (interaction_matrix(CAM, s, rho, D_STAR) @ T).reshape(-1, 2)
        h0, rate = clearances(s), rows.A @ T
        dt = 1e-5
        h1, h2 = clearances(s + dt * sdot), clearances(s + 0.1 * dt * sdot)
        res1 = np.abs(h1 - (h0 + dt * rate))
        res2 = np.abs(h2 - (h0 + 0.1 * dt * rate))
        assert np.all(res2 <= 0.02 * res1 + 1e-11)
        assert np.all((h2 - h0) / (0.1 * dt) >= rows.b - 1e-3 * (1 + np.abs(rate)))
    assert feasible >= 50
    assert active >= 30  # most random nominal twists needed the filter


def test_a_safe_nominal_twist_is_returned_unchanged():
    rng = np.random.default_rng(3)
    s = rng.uniform([200, 150], [440, 330], (9, 2))
    s[1:5] = [[380, 200], [440, 200], [440, 260], [380, 260]]  # mark 0's polygon
    s[0] = [250.0, 300.0]
    rho = np.ones(9)
    twist = np.array([0.01, -0.02, 0.015, 0.02, -0.01, 0.03])
    occ = [OcclusionConstraint(0, (1, 2, 3, 4), 0.5)]
    assert occlusion_distances(s, occ)[0] > 100.0
    f = SafetyFilter(FixedNominal(twist, s.copy()), CAM, D_STAR, lambda t: rho, occ)
    for k in range(5):
        out = f.twist(0.04 * k, s)
        assert out.tobytes() == twist.tobytes()
    assert (f.frames, f.active_frames, f.infeasible_frames) == (5, 0, 0)
    rows = f.rows(0.0, s, twist)
    assert np.all(rows.margin > 0) and np.all(rows.A @ twist >= rows.b)
    # the same filter changes an unsafe twist (mark 0 half a pixel from the border) and
    # counts it
    unsafe = s.copy()
    unsafe[0, 0] = 0.5
    assert f.twist(0.2, unsafe).tobytes() != twist.tobytes()
    assert (f.frames, f.active_frames) == (6, 1)


def _objective_matrix(L, damping, d_star):
    """``Lᵀ L + μ D²`` as the module docstring defines ``μ`` (plus its 1e-9 ridge)."""
    trace_scaled = d_star**2 * np.sum(L[:, :3] ** 2) + np.sum(L[:, 3:] ** 2)
    mu = damping * trace_scaled / 6.0 + 1e-9 * np.sum(L**2)
    return L.T @ L + mu * np.diag([1 / d_star**2] * 3 + [1.0] * 3)


@pytest.mark.parametrize("damping", [0.0, 1e-3])
def test_the_qp_solution_is_optimal(damping):
    rng = np.random.default_rng(11)
    checked = 0
    for _ in range(25):
        s, rho, twist, _, f = random_case(rng, settings=FilterSettings(damping=damping))
        rows = f.rows(0.0, s, twist)
        if np.all(rows.A @ twist >= rows.b):
            continue
        T, slack = solve_filter_qp(
            rows.interaction, rows.A, rows.b, twist, damping=damping, d_star=D_STAR
        )
        if slack > 0:
            continue
        Hm = _objective_matrix(rows.interaction, damping, D_STAR)
        # SLSQP in the variables y = R (T - T_nom), Hm = RᵀR: the same problem, well scaled
        R = np.linalg.cholesky(Hm).T
        Ri = np.linalg.inv(R)
        Ay = rows.A @ Ri
        by = rows.b - rows.A @ twist
        res = minimize(
            lambda y: y @ y,
            np.zeros(6),
            jac=lambda y: 2 * y,
            method="SLSQP",
            constraints=[
                {"type": "ineq", "fun": lambda y, A=Ay, b=by: A @ y - b, "jac": lambda y, A=Ay: A}
            ],
            options={"ftol": 1e-15, "maxiter": 500},
        )
        T_ref = twist + Ri @ res.x
        assert np.all(rows.A @ T_ref - rows.b >= -1e-6 * (1 + np.abs(rows.b)))
        assert np.all(rows.A @ T - rows.b >= -1e-7)
        cost = (T - twist) @ Hm @ (T - twist)
        cost_ref = (T_ref - twist) @ Hm @ (T_ref - twist)
        assert cost == pytest.approx(cost_ref, rel=1e-6)
        checked += 1
    assert checked >= 15


def test_inconsistent_rows_use_the_slack():
    # one mark, margins on both sides wider than half the image: |u̇| cannot serve both
    s = np.array([[300.0, 240.0]])
    twist = np.zeros(6)
    settings = FilterSettings(base_margin_px=400.0, reference_fraction=10.0)
    f = SafetyFilter(
        FixedNominal(twist, s.copy()), CAM, D_STAR, lambda t: np.ones(1), settings=settings
    )
    T = f.twist(0.0, s)
    assert (f.frames, f.active_frames, f.infeasible_frames) == (1, 1, 1)
    rows = f.rows(0.0, s, twist)
    violation = rows.b - rows.A @ T
    # the rows of v and H - v have opposite A: the least common violation of the pair is
    # the half-sum of their b, γ (400 - H/2) = 800 px/s (the pair of u needs only 400)
    least = 0.5 * (rows.b[2] + rows.b[3])
    assert least == pytest.approx(5.0 * (400.0 - H / 2))
    assert violation[2:] == pytest.approx([least, least], rel=1e-3)
    assert np.max(violation) == pytest.approx(least, rel=1e-3)


# -- closed loop on a kinematic camera -------------------------------------------------------

BELIEVED = Camera(fx=820.0, fy=785.0, cx=325.0, cy=236.0, width=640.0, height=480.0)
FRAME = 0.04
SUBSTEPS = 8


def _back(u, v, Z):
    """The point at depth Z (m) seen at pixel (u, v) by the goal camera (the true ``CAM``)."""
    return np.array([(u - CAM.cx) / CAM.fx * Z, (v - CAM.cy) / CAM.fy * Z, Z])


def _target(cu, cv, half):
    """A square of four marks at 1 m around pixel (cu, cv) and a fifth mark at 1.3 m."""
    return np.array(
        [
            _back(cu - half, cv - half, 1.0),
            _back(cu + half, cv - half, 1.0),
            _back(cu + half, cv + half, 1.0),
            _back(cu - half, cv + half, 1.0),
            _back(cu, cv + 0.3 * half, 1.3),
        ]
    )


def _project(R, p, X):
    """True pixels (n, 2) and depths (n,) of the marks X (n, 3) from the camera pose
    ``R`` (3, 3), ``p`` (3,) in the goal camera's frame."""
    return CAM.project((X - p) @ R)


def _rotated_about_target(X, angle_deg):
    """The initial pose: the goal camera rotated about the line through the target's
    center (the square's) by ``angle_deg``."""
    c = X[:4].mean(axis=0)
    R0 = rotation_from_utheta(np.radians(angle_deg) * c / np.linalg.norm(c))
    return R0, c - R0 @ c


def _loop(X, R, p, controller, duration, occlusions=(), noise_px=0.0, seed=0):
    """Run the closed loop: a twist per vision frame (held, scaled down to 0.5 m/s and
    1.5 rad/s as the simulation's robot controller does), the camera pose integrated in
    SUBSTEPS steps per frame.  Returns the smallest true border clearance and occlusion
    clearance ``d - ζ`` over every step (pixels), and the true image error per frame (the
    largest mark distance to the goal image, pixels)."""
    rng = np.random.default_rng(seed)
    zeta = np.array([c.min_distance for c in occlusions])
    goal = controller.reference(0.0)
    min_border, min_occ, errors = np.inf, np.inf, []
    dt = FRAME / SUBSTEPS
    for k in range(int(round(duration / FRAME))):
        px, depth = _project(R, p, X)
        seen = px + rng.normal(0.0, noise_px, px.shape) if noise_px else px
        T = controller.twist(k * FRAME, seen)
        scale = max(np.linalg.norm(T[:3]) / 0.5, np.linalg.norm(T[3:]) / 1.5)
        if scale > 1.0:
            T = T / scale
        dR = rotation_from_utheta(T[3:] * dt)
        for _ in range(SUBSTEPS):
            p = p + R @ (T[:3] * dt)
            R = R @ dR
            px, depth = _project(R, p, X)
            assert np.all(depth > 0)
            min_border = min(min_border, float(border_clearances(px, W, H).min()))
            if occlusions:
                d = occlusion_distances(px, occlusions) - zeta
                min_occ = min(min_occ, float(d.min()))
        errors.append(float(np.max(np.linalg.norm(px - goal, axis=1))))
    return min_border, min_occ, np.array(errors)


def _ibvs(goal, X):
    """Classical IBVS to ``goal`` with ``L`` at the goal, the believed intrinsics and
    depths 10 % off: the nominal controller of the closed-loop checks."""
    rho = 1.1 * X[:, 2]
    return ClassicalIBVS(goal, rho, BELIEVED, 1.0, Gain(1.0)), rho


def test_closed_loop_keeps_the_marks_in_the_image():
    # a target near the top border, the camera turned by 90° about it: IBVS's curved
    # image paths cross the border
    X = _target(320.0, 70.0, 45.0)
    goal, _ = _project(np.eye(3), np.zeros(3), X)
    R0, p0 = _rotated_about_target(X, 90.0)
    start, _ = _project(R0, p0, X)
    assert border_clearances(start, W, H).min() > 20
    nominal, rho = _ibvs(goal, X)
    free, _, free_err = _loop(X, R0, p0, nominal, 6.0)
    assert free < -10.0
    f = SafetyFilter(nominal, BELIEVED, 1.0, lambda t: rho)
    safe, _, err = _loop(X, R0, p0, f, 6.0)
    assert safe >= 0.0
    assert f.active_frames > 0 and f.infeasible_frames == 0
    assert err[-1] < 1.0  # the filtered loop still converges


def test_closed_loop_keeps_a_mark_out_of_its_polygon():
    # the far mark (1.5 m) crosses behind the near square face (0.6 m) on the straight
    # image path of a sideways camera motion (parallax)
    X = np.array(
        [
            _back(430, 200, 0.6),
            _back(510, 200, 0.6),
            _back(510, 280, 0.6),
            _back(430, 280, 0.6),
            _back(360, 225, 1.5),
        ]
    )
    occ = [OcclusionConstraint(4, (0, 1, 2, 3), 5.0)]
    goal, _ = _project(np.eye(3), np.zeros(3), X)
    p0 = np.array([0.25, 0.0, 0.0])
    start, _ = _project(np.eye(3), p0, X)
    assert occlusion_distances(start, occ)[0] > 30 and occlusion_distances(goal, occ)[0] > 30
    nominal, rho = _ibvs(goal, X)
    _, free, _ = _loop(X, np.eye(3), p0, nominal, 4.0, occ)
    assert free < -20.0  # the unfiltered mark goes behind the face
    f = SafetyFilter(nominal, BELIEVED, 1.0, lambda t: rho, occ)
    border, safe, _ = _loop(X, np.eye(3), p0, f, 4.0, occ)
    assert safe >= 0.0 and border >= 0.0
    assert f.active_frames > 0


def test_closed_loop_reaches_a_goal_near_the_border_with_noise():
    # the goal's left marks are 2 px from the image border; σ = 1 px measurement noise
    X = _target(47.0, 245.0, 45.0)
    goal, _ = _project(np.eye(3), np.zeros(3), X)
    assert border_clearances(goal, W, H).min() == pytest.approx(2.0)
    R0, p0 = _rotated_about_target(X, 15.0)
    p0 = p0 + [-0.05, 0.02, -0.05]
    start, _ = _project(R0, p0, X)
    assert border_clearances(start, W, H).min() > 20
    nominal, rho = _ibvs(goal, X)
    f = SafetyFilter(nominal, BELIEVED, 1.0, lambda t: rho, noise_px=1.0)
    border, _, err = _loop(X, R0, p0, f, 8.0, noise_px=1.0, seed=5)
    assert f.active_frames > 0
    assert border >= 0.0
    # the loop x⁺ = (1 - a) x - a n with a = λΔ = 0.04 and noise n of σ = 1 px jitters by
    # σ √(a / (2 - a)) ≈ 0.14 px per coordinate; the filter's push-backs bias the marks
    # near the border by a fraction of a pixel: 1 px on the mean of the last second
    assert np.mean(err[-25:]) < 1.0
    assert np.max(err[-25:]) < 1.5
