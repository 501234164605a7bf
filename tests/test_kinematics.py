"""The compiled chain kinematics and frame integration (``control/robot/kinematics.py``)
against Pinocchio and the Pinocchio loop of the simulator."""

from __future__ import annotations

import dataclasses

import numpy as np
import pinocchio as pin
import pytest

import vsplan.control.robot.simulation as simulation
from vsplan.control.robot.kinematics import SerialChain
from vsplan.control.robot.robot import ur5
from vsplan.control.robot.servoing import simulate_scene

from conftest import load_scene


def test_the_camera_placement_and_jacobian_are_pinocchios():
    robot = ur5()
    chain = SerialChain.of(robot.model, robot.camera_frame)
    assert chain is not None
    data = robot.create_data()
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.uniform(robot.q_min, robot.q_max)
        oMc, J = robot.camera_kinematics(data, q)
        M, Jc = chain.kinematics(q)
        np.testing.assert_allclose(M, oMc.homogeneous, rtol=0, atol=1e-13)
        np.testing.assert_allclose(Jc, J, rtol=0, atol=1e-13)


def test_a_model_that_is_not_a_chain_of_revolute_joints_has_no_chain():
    model = pin.Model()
    j = model.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "base")
    frame = model.addFrame(pin.Frame("cam", j, 0, pin.SE3.Identity(), pin.FrameType.OP_FRAME))
    assert SerialChain.of(model, frame) is None
    model = pin.Model()
    j = model.addJoint(0, pin.JointModelPZ(), pin.SE3.Identity(), "slide")
    frame = model.addFrame(pin.Frame("cam", j, 0, pin.SE3.Identity(), pin.FrameType.OP_FRAME))
    assert SerialChain.of(model, frame) is None
    model = pin.Model(ur5().model)  # a frame on an inner joint: not the end of the chain
    inner = model.addFrame(pin.Frame("inner", 3, 0, pin.SE3.Identity(), pin.FrameType.OP_FRAME))
    assert SerialChain.of(model, inner) is None


@pytest.mark.parametrize("joint_speed", [1.0, 0.1])  # 0.1: ~3000 steps at a velocity limit
@pytest.mark.parametrize("closed_loop", [True, False])
@pytest.mark.parametrize("name", ["paper-like", "occlusion-3-013"])
def test_an_episode_is_the_pinocchio_loops(name, closed_loop, joint_speed, monkeypatch):
    scene = load_scene(name)
    robot = dataclasses.replace(ur5(), v_max=ur5().v_max * joint_speed)
    fast = simulate_scene(scene, closed_loop=closed_loop, robot=robot).episode
    monkeypatch.setattr(simulation._EpisodeLoop, "run", simulation._EpisodeLoop.run_pinocchio)
    slow = simulate_scene(scene, closed_loop=closed_loop, robot=robot).episode
    assert fast.q.shape == slow.q.shape  # the same number of steps: the same frames
    # one Euler step's rounding (a Cholesky of our own against LAPACK's) is all that differs
    np.testing.assert_allclose(fast.q, slow.q, rtol=0, atol=1e-12)
    a, b = fast.metrics.to_dict(), slow.metrics.to_dict()
    assert a["outcome"] == b["outcome"]
    for key in ("final_error_px", "max_tracking_error_px", "min_border_px"):
        assert a[key] == pytest.approx(b[key], rel=1e-9, abs=1e-9), key
    for key in ("velocity_limit_steps", "position_limit_steps", "steps"):
        assert a[key] == b[key], key
    assert (a["velocity_limit_steps"] > 0) == (joint_speed < 1.0)


def test_the_trackers_pseudo_inverse_is_numpys():
    from vsplan.control.laws.tracking_law import pseudo_inverse

    rng = np.random.default_rng(4)
    for _ in range(100):
        L = rng.normal(size=(int(rng.integers(6, 40)), 6)) * rng.uniform(0.1, 1000.0, 6)
        want = np.linalg.pinv(L)
        np.testing.assert_allclose(pseudo_inverse(L), want, rtol=0, atol=1e-12 * abs(want).max())
    L = rng.normal(size=(8, 6))
    L[:, 5] = L[:, 4]  # rank-deficient: the SVD's answer
    np.testing.assert_array_equal(pseudo_inverse(L), np.linalg.pinv(L))
    L = rng.normal(size=(8, 6)) * np.array([1, 1, 1, 1, 1, 1e-5])  # cond(L^T L) ~ 1e10
    np.testing.assert_array_equal(pseudo_inverse(L), np.linalg.pinv(L))
    L = rng.normal(size=(8, 6)) * np.array([1, 1, 1, 1, 1, 1e-3])  # ~ 1e6: normal equations
    assert not np.array_equal(pseudo_inverse(L), np.linalg.pinv(L))
    np.testing.assert_allclose(pseudo_inverse(L), np.linalg.pinv(L), rtol=1e-9, atol=0)
    # regression: graded singular values in rotated axes, where the Cholesky pivots'
    # ratio underestimated cond(L^T L) by orders (accepted 1e12, lost 4.5e-5)
    worst = 0.0
    for _ in range(1000):
        U, _s, Vt = np.linalg.svd(rng.normal(size=(8, 6)), full_matrices=False)
        s = np.sort(10.0 ** -rng.uniform(0, 7, 6))[::-1]
        L = U @ np.diag(s) @ Vt
        want = np.linalg.pinv(L)
        worst = max(worst, np.abs(pseudo_inverse(L) - want).max() / np.abs(want).max())
    assert worst < 1e-7, worst  # the pivots' ratio: 2.6e-5 on these
