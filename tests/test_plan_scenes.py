"""Plans for every shared scene, checked against ground truth the planner never sees."""

from __future__ import annotations

import functools
import json

import numpy as np
import pytest
from scipy.interpolate import PPoly

from vsplan.planner.camera import Camera
from vsplan.planner.errors import PlanningFailed
from vsplan.planner.image_trajectories import image_features
from vsplan.planner.pipeline import plan

from conftest import (
    SCENE_NAMES,
    assert_constraints_hold,
    boundary_distance_brute,
    exact_scene,
    load_scene,
    request_of,
    scene_precision_px,
    truth_of,
)


@functools.cache
def _scene(name: str, exact: bool) -> dict:
    return exact_scene(load_scene(name)) if exact else load_scene(name)


@functools.cache
def _plan(name: str, exact: bool = False):
    """The plan of a scene as shipped, or of its exactly consistent version."""
    try:
        return plan(request_of(_scene(name, exact)))
    except PlanningFailed as exc:
        return exc


def _ok(name: str, exact: bool = False):
    p = _plan(name, exact)
    if isinstance(p, PlanningFailed):
        pytest.skip(f"{name} did not plan: {p.details.get('reason')}")
    return p


def test_every_shipped_scene_plans_with_both_barriers():
    """The issue asks for >= 14 of 16; all 16 plan, and this guards that."""
    results = {n: _plan(n) for n in SCENE_NAMES}
    failed = {n: r.details["reason"] for n, r in results.items() if isinstance(r, PlanningFailed)}
    assert not failed, failed
    # the scenes whose straight line leaves the image needed the escape
    for n, p in results.items():
        if load_scene(n)["truth"]["straight_line_leaves_image"] and n != "mixed-1-001":
            assert p.diagnostics.escapes >= 1, n


def test_regression_goal_inside_an_occlusion_zone_no_longer_stalls():
    """mixed-1-000: the mark is 31.4 px (initial) and 31.5 px (desired) from its polygon,
    inside ζ + l = 38.9 px, so V2 did not vanish at the goal and the field stalled at
    |Υ| = 0.26.  The zone is now narrowed to half the clearance at the ends."""
    scene = load_scene("mixed-1-000")
    p = _ok("mixed-1-000")
    o = scene["occlusions"][0]
    clearance = min(
        boundary_distance_brute(np.array(scene[k])[o["point"]], np.array(scene[k])[o["polygon"]])
        for k in ("initial", "desired")
    )
    assert clearance - o["min_distance"] < 20.0
    assert p.diagnostics.influence_px[0] == pytest.approx(
        0.5 * (clearance - o["min_distance"]), abs=1e-3
    )
    np.testing.assert_allclose(p.camera_path[-1], 0.0)


def test_large_steps_get_samples_inserted_so_the_splines_stay_feasible():
    """step = 0.1: the natural spline through sparse samples can overshoot the image limits
    (seen in review); the planner inserts exact samples until every piece is proven inside.
    Checked on every scene at 256 points per interval, against the truth."""
    inserted = 0
    for name in SCENE_NAMES:
        scene = load_scene(name)
        p = plan(request_of(scene, step=0.1))
        inserted += p.diagnostics.inserted_samples
        assert_constraints_hold(p, scene, factor=256)
        tr = truth_of(scene)
        for ups, feats in zip(p.camera_path, p.features, strict=True):
            assert np.abs(feats - tr.project(*tr.pose_of(ups))[0]).max() < 5e-3
    assert inserted > 0  # the repair was exercised


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_samples_are_the_projections_of_the_true_marks(name):
    """Images exactly consistent with the truth: every sample to 1e-6 px, ρ to 1e-9."""
    p = _ok(name, exact=True)
    tr = truth_of(_scene(name, True))
    for ups, feats, rho in zip(p.camera_path, p.features, p.rho, strict=True):
        px, Z = tr.project(*tr.pose_of(ups))
        np.testing.assert_allclose(feats, px, atol=1e-6)
        np.testing.assert_allclose(rho, Z / tr.d_star, atol=1e-9)


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_shipped_scene_samples_match_the_truth_to_the_scene_precision(name):
    """The shipped pixels agree with the stored marks only to ~1e-3 px (rounding of the
    file): the plan must agree with the truth to that precision (x3), no worse."""
    p = _ok(name)
    scene = load_scene(name)
    tol = 3 * scene_precision_px(scene)
    assert tol < 5e-3
    tr = truth_of(scene)
    worst = 0.0
    for ups, feats in zip(p.camera_path, p.features, strict=True):
        worst = max(worst, float(np.abs(feats - tr.project(*tr.pose_of(ups))[0]).max()))
    assert worst <= tol, (worst, tol)


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_ends_are_the_initial_and_desired_images(name):
    p = _ok(name)
    scene = load_scene(name)
    np.testing.assert_allclose(p.features[0], scene["initial"], atol=1e-9)
    np.testing.assert_allclose(p.features[-1], scene["desired"], atol=1e-9)
    np.testing.assert_allclose(p.camera_path[-1], 0.0, atol=0)
    np.testing.assert_allclose(
        p.timing.features(p.times[[0, -1]]).reshape(2, -1, 2), p.features[[0, -1]], atol=1e-9
    )
    # the ends are not just copied in: the reconstruction projected at the first and last
    # configurations gives the same images (to the precision of the scene file)
    P = p.reconstruction.points
    cam = Camera.from_dict(scene["camera"])
    for k, key in ((0, "initial"), (-1, "desired")):
        px, _ = image_features(cam, P, p.camera_path[k])
        np.testing.assert_allclose(px, scene[key], atol=1e-5)


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_every_sample_and_the_spline_at_4x_stay_in_the_image_and_clear_of_occlusions(name):
    p = _ok(name)
    scene = load_scene(name)
    assert_constraints_hold(p, scene, factor=4)
    assert p.diagnostics.min_border_px >= 0


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_splines_are_c2_at_the_breaks(name):
    p = _ok(name)
    for spline in (p.timing.features, p.timing.rho):
        c, x = spline.c, spline.x
        # value, first and second derivative of each left piece at its right end ...
        a3, a2, a1, a0 = (c[k][:-1] for k in range(4))
        h = np.diff(x)[:-1, None]
        v_left = ((a3 * h + a2) * h + a1) * h + a0
        d1_left = (3 * a3 * h + 2 * a2) * h + a1
        d2_left = 6 * a3 * h + 2 * a2
        # ... equal those of the right piece at its left end (local variable 0)
        _, b2, b1, b0 = (c[k][1:] for k in range(4))
        np.testing.assert_allclose(v_left, b0, rtol=0, atol=1e-9 * (1 + np.abs(b0).max()))
        np.testing.assert_allclose(d1_left, b1, rtol=0, atol=1e-9 * (1 + np.abs(b1).max()))
        np.testing.assert_allclose(d2_left, 2 * b2, rtol=0, atol=1e-8 * (1 + np.abs(2 * b2).max()))


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_json_spline_coefficients_rebuild_the_trajectory(name):
    p = _ok(name)
    body = p.to_dict()
    json.loads(json.dumps(body, allow_nan=False))  # strict JSON: no NaN or infinity
    sp = body["spline"]
    n = len(body["features"][0])
    c = np.array(sp["features_coefficients"])
    assert c.shape == (4, len(body["times"]) - 1, 2 * n)
    pp = PPoly(c, np.array(sp["breaks"]))
    np.testing.assert_allclose(
        pp(np.array(body["times"])).reshape(-1, n, 2), np.array(body["features"]), atol=1e-6
    )
    rr = PPoly(np.array(sp["rho_coefficients"]), np.array(sp["breaks"]))
    np.testing.assert_allclose(rr(np.array(body["times"])), np.array(body["rho"]), atol=1e-9)
    assert len(body["diagnostics"]["min_occlusion_px"]) == len(load_scene(name)["occlusions"])


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_without_barriers_the_camera_center_moves_on_a_straight_line(name):
    scene = load_scene(name)
    p = plan(request_of(scene, visibility={"enabled": False}, occlusions=[]))
    tr = truth_of(scene)
    centers = np.array([tr.pose_of(u)[1] for u in p.camera_path])  # *t_c, meters
    u0 = centers[0] / np.linalg.norm(centers[0])
    off_line = np.linalg.norm(centers - np.outer(centers @ u0, u0), axis=1)
    assert off_line.max() < 1e-12
    # monotone progress along it, and the rotation vector on its own line too
    along = centers @ u0
    assert np.all(np.diff(along) < 0)
    r = p.camera_path[:, 3:]
    r0 = r[0] / np.linalg.norm(r[0])
    assert np.linalg.norm(r - np.outer(r @ r0, r0), axis=1).max() < 1e-12


def test_barriers_that_never_act_leave_the_straight_line():
    # hard-2-001: the straight line keeps >= 83 px from the border and >= 22.6 px from the
    # polygon (truth block); with alpha = 30 and zeta + l = 13.58 + 5 the barriers never act.
    scene = load_scene("hard-2-001")
    occ = [dict(o, influence=5.0) for o in scene["occlusions"]]
    p = plan(request_of(scene, visibility={"enabled": True, "margin": 30.0}, occlusions=occ))
    ref = plan(request_of(scene, visibility={"enabled": False}, occlusions=[]))
    np.testing.assert_allclose(p.camera_path, ref.camera_path, atol=1e-12)


@pytest.mark.parametrize("name", ["paper-like", "occlusion-3-013", "mixed-1-006"])
def test_the_straight_line_breaks_constraints_that_the_plan_keeps(name):
    scene = load_scene(name)
    straight = plan(request_of(scene, visibility={"enabled": False}, occlusions=[]))
    W, H = scene["camera"]["width"], scene["camera"]["height"]
    f = straight.features
    assert min(f[..., 0].min(), f[..., 1].min(), W - f[..., 0].max(), H - f[..., 1].max()) < 0
    p = _ok(name)
    assert p.diagnostics.min_border_px > 0 and p.diagnostics.escapes >= 1
    zeta = [o["min_distance"] for o in scene["occlusions"]]
    assert all(d >= z for d, z in zip(p.diagnostics.min_occlusion_px, zeta, strict=True))


CONSTANT_SPEED = {"law": "constant_speed"}


@pytest.mark.parametrize("name", ["paper-like", "mixed-1-000"])
def test_sample_times_follow_the_camera_displacement(name):
    """The paper's constant-speed law, by name."""
    p = plan(request_of(load_scene(name), timing=CONSTANT_SPEED))
    step, T = 0.01, 0.04
    dU = np.linalg.norm(np.diff(p.camera_path, axis=0), axis=1)
    np.testing.assert_allclose(np.diff(p.times), T * dU / step, rtol=1e-12)
    # full steps last exactly one frame period: t_k = k T while the step is constant
    full = np.isclose(dU, step, rtol=1e-9)
    assert full.mean() > 0.5
    np.testing.assert_allclose(np.diff(p.times)[full], T, rtol=1e-9)


def test_clamped_boundary_starts_and_stops_at_rest():
    scene = load_scene("mixed-1-000")
    p = plan(request_of(scene, boundary="clamped", timing=CONSTANT_SPEED))
    v = p.timing.features.derivative()(p.times[[0, -1]])
    np.testing.assert_allclose(v, 0.0, atol=1e-9)
    nat = plan(request_of(scene, timing=CONSTANT_SPEED))
    a = nat.timing.features.derivative(2)(nat.times[[0, -1]])
    np.testing.assert_allclose(a, 0.0, atol=1e-6)


def test_initial_equal_to_desired_is_a_zero_length_plan():
    scene = load_scene("paper-like")
    req = request_of(scene, initial=scene["desired"])
    p = plan(req)
    assert p.camera_path.shape == (2, 6) and not np.any(p.camera_path)
    np.testing.assert_allclose(p.features[0], scene["desired"])
    np.testing.assert_allclose(
        p.timing.features(0.5 * p.times[-1]).reshape(-1, 2), scene["desired"]
    )
    assert p.diagnostics.iterations == 0


@pytest.mark.parametrize("name", ["paper-like", "mixed-1-001", "occlusion-3-000", "hard-2-002"])
@pytest.mark.parametrize("plane", ["three", "omitted"])
def test_general_target_routes_plan_physically_valid_paths(name, plane):
    """plane of 3 marks, or omitted: the essential-matrix route, checked at 1e-6 px."""
    scene = _scene(name, True)
    req = request_of(scene, plane=scene["plane"][:3] if plane == "three" else None)
    p = plan(req)
    used = list(p.reconstruction.plane)
    assert len(used) == 3 and p.reconstruction.method == "essential"
    if plane == "three":
        assert used == scene["plane"][:3]
    tr = truth_of(scene, plane=used)
    np.testing.assert_allclose(p.reconstruction.translation, tr.t_scaled, atol=1e-6)
    for ups, feats, rho in zip(p.camera_path[::10], p.features[::10], p.rho[::10], strict=True):
        px, Z = tr.project(*tr.pose_of(ups))
        np.testing.assert_allclose(feats, px, atol=1e-6)
        np.testing.assert_allclose(rho, Z / tr.d_star, atol=1e-9)


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_noisy_images_still_give_feasible_plans(name):
    """0.5 px noise on both images: the plan (of the reconstructed scene) keeps every
    constraint on its samples and splines, and starts and ends at the measured images."""
    scene = load_scene(name)
    rng = np.random.default_rng(7)
    req = request_of(scene)
    for key in ("initial", "desired"):
        req[key] = (np.array(scene[key]) + rng.normal(0, 0.5, (len(scene[key]), 2))).tolist()
    p = plan(req)
    assert_constraints_hold(p, scene, factor=4)
    np.testing.assert_allclose(p.features[0], req["initial"], atol=1e-9)
    np.testing.assert_allclose(p.features[-1], req["desired"], atol=1e-9)
    assert 0.05 < p.reconstruction.residual_px < 0.75


@pytest.mark.parametrize("name", ["paper-like", "mixed-1-005", "hard-2-001"])
def test_omitted_plane_reports_the_best_conditioned_triple(name):
    """The documented criterion (docs/reconstruction.md), evaluated on the true marks:
    the reported triple minimizes max(cond[X*_a X*_b X*_c], cond[X_a X_b X_c])."""
    import itertools

    scene = _scene(name, True)
    p = plan(request_of(scene, plane=None))
    tr = truth_of(scene)
    Xi = (tr.X - tr.t) @ tr.R

    def cost(tri):
        return max(np.linalg.cond(tr.X[list(tri)]), np.linalg.cond(Xi[list(tri)]))

    best = min(itertools.combinations(range(len(tr.X)), 3), key=cost)
    assert cost(p.reconstruction.plane) == pytest.approx(cost(best), rel=1e-6)
    assert p.to_dict()["reconstruction"]["plane"] == list(p.reconstruction.plane)


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_swapped_scenes_plan_and_keep_every_constraint(name):
    """The way back: initial and desired images exchanged (the goal frame changes)."""
    scene = load_scene(name)
    p = plan(request_of(scene, initial=scene["desired"], desired=scene["initial"]))
    assert_constraints_hold(p, scene, factor=4)
    np.testing.assert_allclose(p.features[-1], scene["initial"], atol=1e-9)
