"""The one geometry kernel: the frame transform ``X_c = *R_c^T (X* - *t_c)`` and the
projection through it, against Pinocchio's ``SE3.actInv``; the one end-point check the
pipeline and the potential field share, against brute-force clearances."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from vsplan.planner import plan
from vsplan.planner.barriers import (
    ON_LIMIT_PX,
    OcclusionConstraint,
    border_clearances,
    endpoint_clearances,
)
from vsplan.planner.camera import Camera, to_camera_frame
from vsplan.planner.errors import PlanningFailed

from conftest import boundary_distance_brute, load_scene, request_of

CAM = Camera(fx=800.0, fy=780.0, cx=320.0, cy=240.0, width=640.0, height=480.0)


def _poses(rng, k):
    return [pin.SE3(pin.exp3(rng.normal(0.0, 0.8, 3)), rng.normal(0.0, 0.3, 3)) for _ in range(k)]


def test_the_frame_transform_is_pinocchios_act_inv():
    rng = np.random.default_rng(13)
    X = rng.normal(0.0, 0.2, (7, 3)) + [0.0, 0.0, 1.0]
    poses = _poses(rng, 5)
    for M in poses:
        expected = np.array([M.actInv(x) for x in X])
        np.testing.assert_allclose(
            to_camera_frame(X, M.rotation, M.translation), expected, atol=1e-14
        )
    batched = to_camera_frame(
        X, np.array([M.rotation for M in poses]), np.array([M.translation for M in poses])
    )
    assert batched.shape == (5, 7, 3)
    for k, M in enumerate(poses):
        np.testing.assert_allclose(
            batched[k], to_camera_frame(X, M.rotation, M.translation), atol=1e-15
        )


def test_project_pose_is_the_projection_of_the_transformed_marks():
    rng = np.random.default_rng(5)
    X = rng.normal(0.0, 0.1, (6, 3)) + [0.0, 0.0, 1.0]
    M = pin.SE3(pin.exp3(np.array([0.1, -0.2, 0.05])), np.array([0.05, -0.02, -0.1]))
    px, z = CAM.project_pose(X, M.rotation, M.translation)
    Xc = np.array([M.actInv(x) for x in X])
    # the pinhole model written out: u = fx X/Z + cx, v = fy Y/Z + cy
    np.testing.assert_allclose(px[:, 0], 800.0 * Xc[:, 0] / Xc[:, 2] + 320.0, atol=1e-10)
    np.testing.assert_allclose(px[:, 1], 780.0 * Xc[:, 1] / Xc[:, 2] + 240.0, atol=1e-10)
    np.testing.assert_allclose(z, Xc[:, 2], atol=1e-15)


def _square(c=(320.0, 240.0), h=50.0):
    cx, cy = c
    return np.array(
        [[cx - h, cy - h], [cx + h, cy - h], [cx + h, cy + h], [cx - h, cy + h], [cx + 2 * h, cy]]
    )


def test_end_clearances_are_the_brute_force_ones():
    ends = np.stack([_square(), _square((300.0, 250.0))])
    occ = [OcclusionConstraint(4, (0, 1, 2, 3), 5.0)]
    clear, d = endpoint_clearances(ends, 640.0, 480.0, occ)
    np.testing.assert_array_equal(clear, border_clearances(ends, 640.0, 480.0))
    for e in range(2):
        brute = boundary_distance_brute(ends[e, 4], ends[e, :4])
        assert d[e, 0] == pytest.approx(brute, abs=1e-3)  # the mark is outside: d > 0
    clear, _ = endpoint_clearances(ends, 640.0, 480.0, occ, visibility=False)
    assert not clear.any()


@pytest.mark.parametrize("gap, refused", [(0.5 * ON_LIMIT_PX, True), (2 * ON_LIMIT_PX, False)])
def test_a_mark_on_the_image_limit_at_an_end_is_refused(gap, refused):
    ends = np.stack([_square(), _square()])
    ends[1, 0, 0] = gap  # mark 0 of the desired image, ``gap`` px right of u = 0
    if refused:
        with pytest.raises(PlanningFailed, match="mark 0 lies on the image limit") as info:
            endpoint_clearances(ends, 640.0, 480.0, [])
        assert info.value.reason == "infeasible_endpoint"
        assert "desired image" in str(info.value)
    else:
        endpoint_clearances(ends, 640.0, 480.0, [])
    endpoint_clearances(ends, 640.0, 480.0, [], visibility=False)  # no barrier: accepted


def test_a_mark_at_its_min_distance_at_an_end_is_refused():
    ends = np.stack([_square(), _square()])
    d = 50.0  # mark 4 at (420, 240), the square's right edge at u = 370
    endpoint_clearances(ends, 640.0, 480.0, [OcclusionConstraint(4, (0, 1, 2, 3), d - 1e-6)])
    with pytest.raises(PlanningFailed, match="not more than min_distance") as info:
        endpoint_clearances(ends, 640.0, 480.0, [OcclusionConstraint(4, (0, 1, 2, 3), d)])
    assert info.value.reason == "infeasible_endpoint"


def test_a_zero_length_plan_with_a_mark_inside_its_zeta_is_refused():
    """The camera already at the goal, one occlusion constraint broken there: the zero-length
    plan goes through the same end-point check as the potential field."""
    scene = load_scene("occlusion-3-000")
    req = request_of(scene)
    req["initial"] = req["desired"]
    o = dict(req["occlusions"][0])
    o["min_distance"] = 1e4
    req["occlusions"] = [o]
    with pytest.raises(PlanningFailed, match="not more than min_distance") as info:
        plan(req)
    assert info.value.reason == "infeasible_endpoint"


def test_poses_that_do_not_pair_up_are_refused():
    X = np.zeros((4, 3))
    with pytest.raises(ValueError, match="rotation"):
        to_camera_frame(X, np.eye(3), np.zeros((4, 3)))  # one rotation, four translations
    with pytest.raises(ValueError, match="rotation"):
        to_camera_frame(X, np.stack([np.eye(3)] * 2), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="rotation"):
        to_camera_frame(X, np.eye(3)[:2], np.zeros(3))


@pytest.mark.parametrize("above, refused", [(1e-6, False), (0.0, True)])
def test_the_zero_length_plan_refuses_a_mark_exactly_at_its_zeta(above, refused):
    """The camera at the goal, a constraint's ζ set to the goal's distance (minus ``above``
    px): refused at equality (the barrier is infinite there), planned just above it."""
    from vsplan.planner.barriers import occlusion_distances
    from vsplan.planner.request import PlanRequest

    scene = load_scene("occlusion-3-000")
    req = request_of(scene)
    req["initial"] = req["desired"]
    parsed = PlanRequest.from_dict(req)
    d = float(occlusion_distances(parsed.desired, parsed.occlusions[:1])[0])
    o = dict(req["occlusions"][0])
    o["min_distance"] = d - above
    req["occlusions"] = [o]
    if refused:
        with pytest.raises(PlanningFailed, match="not more than min_distance"):
            plan(req)
    else:
        assert len(plan(req).times) == 2
