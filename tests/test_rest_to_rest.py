"""The rest-to-rest timing law: time-optimal under camera and image limits, starting and
ending at rest, with the corners of the path rounded -- checked against closed-form
profiles, scalar oracles and dense sampling of the plans' own splines."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vsplan.planner.barriers import OcclusionConstraint, OcclusionGeometry
from vsplan.planner.camera import Camera
from vsplan.planner.corner_rounding import smooth_path
from vsplan.planner.errors import InvalidInput
from vsplan.planner.interaction_matrix import interaction_matrix
from vsplan.planner.parameterization import (
    camera_twists,
    right_jacobian,
    right_jacobians,
    rotation_from_utheta,
    rotations_from_utheta,
    velocity_jacobian,
)
from vsplan.planner.pipeline import field_settings, plan
from vsplan.planner.request import PlanRequest
from vsplan.planner.timing_law import acceleration_polytope, rest_to_rest_times
from vsplan.planner.timing_spec import TimingLimits

from conftest import SCENE_NAMES, assert_constraints_hold, load_scene, request_of

HUGE = 1e9
_DIRS, _COVER = acceleration_polytope()


def _trapezoid_duration(length: float, v: float, a: float) -> float:
    """Rest-to-rest time along a straight segment under |velocity| <= v, |accel| <= a."""
    if length >= v * v / a:
        return length / v + v / a
    return 2.0 * math.sqrt(length / a)


def _line(n: int, direction: np.ndarray, length: float) -> np.ndarray:
    s = np.linspace(0.0, 1.0, n)[:, None]
    return s * length * direction[None, :]


@pytest.mark.parametrize("length,v,a", [(0.5, 0.2, 0.5), (0.05, 0.2, 0.5), (1.0, 0.1, 2.0)])
def test_a_straight_translation_takes_the_trapezoid_time(length, v, a):
    d_star = 0.5
    path = _line(400, np.array([1.0, 0, 0, 0, 0, 0]), length / d_star)
    feats = np.zeros((400, 1, 2))
    lim = TimingLimits(
        d_star=d_star,
        max_speed=(v, HUGE),
        max_acceleration=(a, HUGE),
        max_image_speed=HUGE,
        max_path_speed=HUGE,
    )
    t = rest_to_rest_times(path, feats, lim)
    # the acceleration ball is replaced by a polytope inside it: the optimum lies between
    # the trapezoids of a and of a times the polytope's covering cosine (grid error 1 %)
    fastest = _trapezoid_duration(length, v, a)
    slowest = _trapezoid_duration(length, v, a * _COVER)
    assert 0.99 * fastest <= t[-1] <= 1.01 * slowest, (t[-1], fastest, slowest)
    speed = d_star * np.diff(path[:, 0]) / np.diff(t)  # mean speed per interval, m/s
    assert speed.max() <= v * (1 + 1e-6)


def test_a_pure_rotation_takes_the_angular_trapezoid_time():
    theta, w, alpha = 1.2, 0.5, 1.5
    path = _line(300, np.array([0, 0, 0, 0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8]), theta)
    lim = TimingLimits(
        d_star=1.0,
        max_speed=(HUGE, w),
        max_acceleration=(HUGE, alpha),
        max_image_speed=HUGE,
        max_path_speed=HUGE,
    )
    t = rest_to_rest_times(path, np.zeros((300, 1, 2)), lim)
    fastest = _trapezoid_duration(theta, w, alpha)
    slowest = _trapezoid_duration(theta, w, alpha * _COVER)
    assert 0.99 * fastest <= t[-1] <= 1.01 * slowest, (t[-1], fastest, slowest)


def test_the_image_speed_limit_bounds_the_fastest_mark():
    path = _line(200, np.array([1.0, 0, 0, 0, 0, 0]), 0.5)
    feats = np.zeros((200, 2, 2))
    feats[:, 1, 0] = np.linspace(0.0, 300.0, 200)  # mark 1 moves 300 px, mark 0 stays
    lim = TimingLimits(
        d_star=1.0,
        max_speed=(HUGE, HUGE),
        max_acceleration=(HUGE, HUGE),
        max_image_speed=50.0,
        max_path_speed=HUGE,
    )
    t = rest_to_rest_times(path, feats, lim)
    assert (np.diff(feats[:, 1, 0]) / np.diff(t)).max() <= 50.0 * (1 + 1e-6)
    # at full speed throughout, except the first and last intervals, which start and end
    # at rest with an unbounded acceleration (mean speed: half)
    assert t[-1] == pytest.approx(300.0 / 50.0 * (1 + 2 / 199), rel=1e-6)


@pytest.mark.parametrize("scale", [1e-8, 1e-6, 3e-6, 1e-3, 1.0, 3.1])
def test_batched_geometry_matches_the_scalar_oracles(scale):
    rng = np.random.default_rng(int(scale * 1e9) % 2**32)
    W = rng.normal(size=(40, 3))
    W *= scale / np.linalg.norm(W, axis=1, keepdims=True)
    U = np.concatenate([rng.normal(size=(40, 3)), W], axis=1)
    Ud = rng.normal(size=(40, 6))
    R, J, T = rotations_from_utheta(W), right_jacobians(W), camera_twists(U, Ud, 0.7)
    for k in range(40):
        np.testing.assert_allclose(R[k], rotation_from_utheta(W[k]), atol=1e-14)
        np.testing.assert_allclose(J[k], right_jacobian(W[k]), atol=1e-14)
        np.testing.assert_allclose(T[k], velocity_jacobian(U[k], 0.7) @ Ud[k], atol=1e-13)


# -- plans ---------------------------------------------------------------------------------
@pytest.mark.parametrize("name", SCENE_NAMES)
def test_default_plans_start_and_end_at_rest(name):
    scene = load_scene(name)
    p = plan(request_of(scene))
    assert p.diagnostics.timing.law == "rest_to_rest"
    v = p.timing.features(p.times[[0, -1]], 1)
    assert np.abs(v).max() <= 1e-6, np.abs(v).max()
    r = p.timing.rho(p.times[[0, -1]], 1)
    assert np.abs(r).max() <= 1e-9
    assert_constraints_hold(p, scene, 8)


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_the_splines_keep_the_limits_sampled_densely(name):
    """The camera twist the feed-forward will command, ``L⁺ ṡ*`` from the image spline and
    ρ* (not the camera spline the planner measured itself with), sampled at 10 points per
    interval, and its rate by finite differences, against the limits."""
    scene = load_scene(name)
    acc = [0.3, 1.0]
    p = plan(request_of(scene, timing={"max_acceleration": acc}))
    lim = p.diagnostics.timing.limits
    cam = Camera.from_dict(scene["camera"])
    t = np.linspace(0.0, p.times[-1], 10 * len(p.times))
    S, Sd, rho = p.timing.features(t), p.timing.features(t, 1), p.timing.rho(t)
    n = S.shape[1] // 2
    T = np.array(
        [
            np.linalg.pinv(interaction_matrix(cam, S[k].reshape(n, 2), rho[k], lim.d_star)) @ Sd[k]
            for k in range(len(t))
        ]
    )
    A = np.gradient(T, t[1] - t[0], axis=0)
    tol = 1.01  # finite differences and the two interpolants (image, camera) differ slightly
    assert np.linalg.norm(T[:, :3], axis=1).max() <= tol * lim.max_speed[0]
    assert np.linalg.norm(T[:, 3:], axis=1).max() <= tol * lim.max_speed[1]
    assert np.linalg.norm(A[:, :3], axis=1).max() <= tol * acc[0]
    assert np.linalg.norm(A[:, 3:], axis=1).max() <= tol * acc[1]
    img = np.linalg.norm(Sd.reshape(len(t), n, 2), axis=2).max()
    assert img <= tol * lim.max_image_speed


def _turning(path: np.ndarray) -> np.ndarray:
    d = np.diff(path, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.sum(d[1:] * d[:-1], axis=1), -1.0, 1.0)))


def test_smoothing_keeps_a_straight_path_and_its_ends_and_rounds_a_corner():
    line = _line(50, np.array([1.0, 2, 0, 0, 0, -1]), 0.3)
    np.testing.assert_allclose(smooth_path(line), line, atol=1e-15)
    corner = np.concatenate(
        [
            _line(40, np.array([1.0, 0, 0, 0, 0, 0]), 0.39),
            0.39 * np.array([1.0, 0, 0, 0, 0, 0])
            + _line(40, np.array([0, 1.0, 0, 0, 0, 0]), 0.39)[1:],
        ]
    )
    out = smooth_path(corner)
    np.testing.assert_array_equal(out[[0, -1]], corner[[0, -1]])
    assert _turning(corner).max() == pytest.approx(90.0)
    assert _turning(out).max() < 15.0


@pytest.mark.parametrize("width", [6.0, 1.7])
@pytest.mark.parametrize("n", [3, 4, 6, 7, 10, 18, 19, 20, 37, 120])
def test_smoothing_is_the_gaussian_average_of_the_path_point_reflected_through_its_ends(n, width):
    """The oracle: the path extended by its definition (``E(j) = 2 Υ_0 - E(-j)`` before
    the start, ``2 Υ_{N-1} - E(2 (N-1) - j)`` past the end, recursively: several
    reflections when the kernel is longer than the path) and averaged term by term."""
    U = np.random.default_rng(n).normal(size=(n, 6))

    def extended(j: int) -> np.ndarray:
        if j < 0:
            return 2.0 * U[0] - extended(-j)
        if j > n - 1:
            return 2.0 * U[-1] - extended(2 * (n - 1) - j)
        return U[j]

    r = int(np.ceil(3.0 * width))
    w = np.exp(-0.5 * (np.arange(-r, r + 1) / width) ** 2)
    w /= w.sum()
    want = np.array([sum(w[k] * extended(i - r + k) for k in range(2 * r + 1)) for i in range(n)])
    want[0], want[-1] = U[0], U[-1]
    np.testing.assert_allclose(smooth_path(U, width), want, rtol=0, atol=1e-13)


@pytest.mark.parametrize("name", ["paper-like", "occlusion-3-013", "mixed-1-006"])
def test_the_escapes_corners_are_rounded(name):
    scene = load_scene(name)
    kinked = plan(request_of(scene, timing={"law": "constant_speed"}))
    p = plan(request_of(scene))
    assert kinked.diagnostics.escapes >= 1 and p.diagnostics.rounded_samples > 0
    assert _turning(p.camera_path).max() < 0.5 * _turning(kinked.camera_path).max()
    np.testing.assert_array_equal(p.camera_path[[0, -1]], kinked.camera_path[[0, -1]])
    assert_constraints_hold(p, scene, 8)


def test_the_declared_noise_widens_the_safety_clearance_and_the_residual():
    """occlusion-3-003: without noise the plan passes 2.46 px above ζ; with noise_px = 1
    every sample keeps the clearance 0.5 + 3 px above ζ (the field is not stuck there)."""
    scene = load_scene("occlusion-3-003")
    req = PlanRequest.from_dict(request_of(scene, noise_px=1.0))
    assert field_settings(req).safety_px == pytest.approx(0.5 + 3 * 1.0)
    assert req.max_residual_px == pytest.approx(2.5)
    geo = OcclusionGeometry(
        [
            OcclusionConstraint(o["point"], tuple(o["polygon"]), o["min_distance"])
            for o in scene["occlusions"]
        ]
    )
    zeta = np.array([o["min_distance"] for o in scene["occlusions"]])
    ends = geo.distances(np.stack([np.array(scene["initial"]), np.array(scene["desired"])]))
    wanted = np.minimum(3.5, 0.5 * (ends.min(axis=0) - zeta))

    def clearance(p):
        return (geo.distances(p.features[1:-1]) - zeta).min(axis=0)

    quiet = plan(request_of(scene))
    noisy = plan(req)
    assert not any("base clearance" in w for w in noisy.warnings)
    assert (clearance(quiet) < wanted).any()  # the test can fail
    assert (clearance(noisy) >= wanted - 1e-9).all()
    assert (
        PlanRequest.from_dict(request_of(scene, noise_px=1.0, max_residual_px=1.0)).max_residual_px
        == 1.0
    )


@pytest.mark.parametrize("shift", [0.5, 2.0, 8.0, 12.0])
def test_a_move_shorter_than_a_step_starts_and_ends_at_rest(shift):
    """A one-interval path (a correction of a few pixels) is timed on a split grid."""
    scene = load_scene("paper-like")
    desired = np.array(scene["desired"])
    p = plan(request_of(scene, initial=(desired + [shift, 0.0]).tolist()))
    assert len(p.times) <= 3
    assert np.abs(p.timing.features(p.times[[0, -1]], 1)).max() <= 1e-6
    lim = p.diagnostics.timing.limits
    t = np.linspace(0.0, p.times[-1], 400)
    acc = np.abs(p.timing.features(t, 2)).max()
    assert acc > 0 and np.abs(p.timing.features(t, 1)).max() <= lim.max_image_speed


def test_the_acceleration_polytope_lies_inside_the_unit_ball():
    """Every vertex of {x: |d·x| <= c for the 48 directions d} has norm <= 1 (the exact
    vertices, by half-space intersection)."""
    from scipy.spatial import HalfspaceIntersection

    A = np.vstack([_DIRS, -_DIRS])
    halfspaces = np.hstack([A, -_COVER * np.ones((len(A), 1))])  # A x - c <= 0
    vertices = HalfspaceIntersection(halfspaces, np.zeros(3)).intersections
    assert np.linalg.norm(vertices, axis=1).max() <= 1.0
    assert np.linalg.norm(vertices, axis=1).max() >= 0.99  # and not needlessly small


def test_the_schemas_defaults_are_accepted_by_the_validator():
    """A client that sends every field of the OpenAPI model at its default gets a plan."""
    from vsplan.server.schemas import PlanRequestModel

    body = request_of(load_scene("mixed-1-000"))
    full = PlanRequestModel.model_validate(body).model_dump()
    assert "boundary" in full and "timing" in full
    PlanRequest.from_dict(full)
    assert PlanRequest.from_dict(dict(full, boundary="clamped")).boundary == "clamped"


@pytest.mark.parametrize(
    "change,field",
    [
        ({"boundary": "natural"}, "boundary"),
        ({"timing": {"law": "fast"}}, "timing.law"),
        ({"timing": {"max_speed": [0.1]}}, "timing.max_speed"),
        ({"timing": {"max_acceleration": [0.1, -1.0]}}, "timing.max_acceleration[1]"),
        ({"timing": {"d_star": 0}}, "timing.d_star"),
        ({"timing": {"max_image_speed": "fast"}}, "timing.max_image_speed"),
        ({"timing": {"jerk": 1}}, "timing"),
        ({"timing": []}, "timing"),
        ({"noise_px": -1}, "noise_px"),
    ],
)
def test_bad_timing_fields_are_refused_naming_the_field(change, field):
    with pytest.raises(InvalidInput) as info:
        PlanRequest.from_dict(request_of(load_scene("mixed-1-000"), **change))
    assert info.value.details["field"] == field


def test_constant_speed_keeps_the_boundary_field():
    req = PlanRequest.from_dict(
        request_of(load_scene("mixed-1-000"), boundary="clamped", timing={"law": "constant_speed"})
    )
    assert req.boundary == "clamped" and req.timing.law == "constant_speed"


def test_a_noise_clearance_that_blocks_the_field_falls_back_to_the_base_clearance():
    """paper-like with noise_px = 2 (clearance 6.5 px): the field is stuck in a local
    minimum; the plan is made with the base 0.5 px clearance, and says so."""
    scene = load_scene("paper-like")
    req = PlanRequest.from_dict(request_of(scene, noise_px=2.0))
    from vsplan.planner.errors import PlanningFailed
    from vsplan.planner.parameterization import upsilon_from_pose
    from vsplan.planner.potential_field import plan_camera_path
    from vsplan.planner.reconstruction_stage import accepted_reconstruction

    rec = accepted_reconstruction(req)
    with pytest.raises(PlanningFailed) as info:
        plan_camera_path(
            req.camera,
            rec.points,
            upsilon_from_pose(rec.rotation, rec.translation),
            field_settings(req),
        )
    assert info.value.details["reason"] == "local_minimum"
    p = plan(req)
    assert p.method == "potential_field"
    assert any("base clearance 0.5 px" in w for w in p.warnings)
    assert_constraints_hold(p, scene, 8)


def test_the_base_clearance_warning_survives_the_rescue():
    """A generated occlusion scene (seed 3, index 24) with noise_px = 1: the field is stuck
    with the noise's clearance and again with the base one, so the rescue plans it; the
    plan still says that it keeps only the base clearance."""
    from vsplan.scenes.generator import generate

    scene = generate(25, 3, "occlusion")[24]
    p = plan(PlanRequest.from_dict(request_of(scene, noise_px=1.0)))
    assert p.method == "rescued"
    assert any("base clearance 0.5 px" in w for w in p.warnings)
    assert_constraints_hold(p, scene, 8)


def _peak_rates_numpy(law, d_star, points=5):
    """The rates of a law measured the slow way: scipy's PPoly and the batched kernel at every
    point (the oracle of the compiled ``peak_rates``)."""
    t = law.times
    tau = np.linspace(0.0, 1.0, points)
    tt = (t[:-1, None] + tau[None, :] * np.diff(t)[:, None]).ravel()
    U, Ud, Udd = law.camera(tt), law.camera(tt, 1), law.camera(tt, 2)
    twist = camera_twists(U, Ud, d_star)
    eps = 1e-6 / np.maximum(np.linalg.norm(Ud, axis=1), 1e-12)
    dM = (
        camera_twists(U + eps[:, None] * Ud, Ud, d_star)
        - camera_twists(U - eps[:, None] * Ud, Ud, d_star)
    ) / (2.0 * eps[:, None])
    acc = camera_twists(U, Udd, d_star) + dM
    img = np.linalg.norm(law.features(tt, 1).reshape(len(tt), -1, 2), axis=2)
    return (
        np.linalg.norm(twist[:, :3], axis=1).max(),
        np.linalg.norm(twist[:, 3:], axis=1).max(),
        np.linalg.norm(acc[:, :3], axis=1).max(),
        np.linalg.norm(acc[:, 3:], axis=1).max(),
        img.max(),
        np.linalg.norm(Ud, axis=1).max(),
    )


@pytest.mark.parametrize("name", ["paper-like", "occlusion-3-013", "mixed-1-007"])
def test_the_compiled_peak_rates_are_the_numpy_ones(name):
    from vsplan.planner.timing_law import peak_rates, timing_law

    p = plan(request_of(load_scene(name)))
    law = timing_law(p.times, p.features, p.rho, "clamped", path=p.camera_path)
    got = peak_rates(law, 0.7)
    want = _peak_rates_numpy(law, 0.7)
    have = (*got.speed, *got.acceleration, got.image_speed, got.path_speed)
    np.testing.assert_allclose(have, want, rtol=1e-7)


@pytest.mark.parametrize("name", ["paper-like", "occlusion-3-013"])
def test_the_rounding_in_the_planned_field_is_the_rounding_in_a_field_built_again(name):
    """``round_corners`` given the field its path was planned in (``CameraPath.field``, what
    the pipeline passes) moves, keeps and drops the same samples, bit for bit, as when it
    builds the field from the path's start itself."""
    from vsplan.planner.corner_rounding import round_corners
    from vsplan.planner.parameterization import upsilon_from_pose
    from vsplan.planner.potential_field import plan_camera_path
    from vsplan.planner.reconstruction_stage import accepted_reconstruction

    req = PlanRequest.from_dict(request_of(load_scene(name)))
    rec = accepted_reconstruction(req)
    s = field_settings(req)
    cp = plan_camera_path(
        req.camera, rec.points, upsilon_from_pose(rec.rotation, rec.translation), s
    )
    assert cp.field is not None and cp.escapes >= 1  # corners to round
    given = round_corners(req.camera, rec.points, cp.path, s, field=cp.field)
    built = round_corners(req.camera, rec.points, cp.path, s)
    assert given[1].any()
    for a, b in zip(given, built, strict=True):
        np.testing.assert_array_equal(a, b)
