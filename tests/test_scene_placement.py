"""Placing a scene's target in the UR5's workspace (``place_scene``).

The placements are checked independently of the search: pinocchio's forward kinematics of
the returned joint configurations must reproduce ``oMstar * starMc``, and the IK chain along
the whole path is redone here with the margins recomputed from the model.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from vsplan.control.robot import scene_placement as sp
from vsplan.control.robot.robot import RobotError, inverse_kinematics, load_ur5
from vsplan.control.robot.servoing import SceneTruth, straight_poses

from conftest import load_scene

#: The marks of hard-1202-031 in F* (m).
MARKS = np.array(
    [
        [-0.05452, 0.07293, 0.68645],
        [0.08024, 0.09142, 0.67669],
        [0.09089, -0.05844, 0.66693],
        [-0.04584, -0.07082, 0.6772],
        [-0.14412, 0.00836, 0.61729],
        [-0.08358, 0.0071, 0.60753],
        [-0.07911, -0.05795, 0.62491],
        [-0.14105, -0.05442, 0.63426],
        [0.05657, -0.00552, 0.68825],
        [0.11113, -0.03509, 0.70528],
        [0.07177, -0.06679, 0.70185],
    ]
)
#: Every 4th camera pose of its noise-free plan, ``[t (m), u theta (rad)]`` in F*.
PATH = np.array(
    [
        [0.29323, 0.42126, 0.33134, -0.43095, -1.25689, 2.29602],
        [0.28381, 0.40774, 0.3207, -0.41712, -1.21654, 2.22231],
        [0.27207, 0.39057, 0.30796, -0.39952, -1.1661, 2.12333],
        [0.27105, 0.38463, 0.31363, -0.39346, -1.15933, 2.02214],
        [0.28463, 0.39173, 0.34219, -0.4044, -1.20635, 1.92842],
        [0.30962, 0.39956, 0.36438, -0.43878, -1.24445, 1.84473],
        [0.35054, 0.40831, 0.3523, -0.50621, -1.23185, 1.79692],
        [0.39329, 0.41847, 0.31199, -0.56107, -1.18318, 1.77727],
        [0.43197, 0.42627, 0.25973, -0.59316, -1.12309, 1.76488],
        [0.46733, 0.42774, 0.20354, -0.61629, -1.05998, 1.75357],
        [0.49916, 0.42252, 0.14533, -0.63496, -0.99563, 1.74258],
        [0.52669, 0.41101, 0.08571, -0.64997, -0.93051, 1.732],
        [0.54917, 0.39354, 0.02534, -0.66181, -0.86483, 1.72193],
        [0.56571, 0.37076, -0.03527, -0.6702, -0.79876, 1.71242],
        [0.57571, 0.3434, -0.09555, -0.67509, -0.73251, 1.70336],
        [0.57862, 0.31238, -0.15492, -0.6763, -0.6663, 1.69468],
        [0.57383, 0.27882, -0.21289, -0.67339, -0.60036, 1.68636],
        [0.56063, 0.24423, -0.269, -0.66554, -0.53506, 1.67838],
        [0.53981, 0.21557, -0.32292, -0.64783, -0.47464, 1.66596],
        [0.52499, 0.22915, -0.36453, -0.60337, -0.45194, 1.62818],
        [0.52328, 0.28244, -0.38655, -0.54585, -0.46896, 1.57816],
        [0.52103, 0.34267, -0.40511, -0.48829, -0.48881, 1.53482],
        [0.51044, 0.40507, -0.42269, -0.4292, -0.50449, 1.50281],
        [0.48824, 0.46681, -0.4391, -0.36859, -0.51385, 1.48231],
        [0.45457, 0.52499, -0.45424, -0.30786, -0.51607, 1.47126],
        [0.41132, 0.57793, -0.46698, -0.24787, -0.51205, 1.46767],
        [0.36601, 0.62838, -0.46712, -0.18592, -0.51032, 1.46749],
        [0.32224, 0.67526, -0.44813, -0.1207, -0.51345, 1.46295],
        [0.27516, 0.7078, -0.42003, -0.05267, -0.50774, 1.44846],
        [0.23661, 0.70705, -0.38828, 0.0079, -0.48424, 1.4092],
        [0.23449, 0.66308, -0.36374, 0.03038, -0.45302, 1.34353],
        [0.25059, 0.60652, -0.34291, 0.0303, -0.42787, 1.27254],
        [0.2635, 0.54935, -0.32217, 0.02857, -0.40343, 1.19988],
        [0.27124, 0.49232, -0.30166, 0.0268, -0.3784, 1.12544],
        [0.27378, 0.43598, -0.28125, 0.02499, -0.35277, 1.04922],
        [0.27119, 0.38091, -0.2608, 0.02313, -0.32655, 0.97123],
        [0.26305, 0.32841, -0.24002, 0.02122, -0.29961, 0.89111],
        [0.24417, 0.28632, -0.2174, 0.01918, -0.27081, 0.80544],
        [0.21729, 0.25343, -0.19308, 0.01703, -0.24046, 0.71519],
        [0.18975, 0.22131, -0.16861, 0.01487, -0.20999, 0.62455],
        [0.16221, 0.1892, -0.14414, 0.01271, -0.17952, 0.53392],
        [0.13468, 0.15708, -0.11967, 0.01056, -0.14904, 0.44328],
        [0.10714, 0.12496, -0.09521, 0.0084, -0.11857, 0.35265],
        [0.07961, 0.09285, -0.07074, 0.00624, -0.0881, 0.26202],
        [0.05207, 0.06073, -0.04627, 0.00408, -0.05762, 0.17138],
        [0.02458, 0.02867, -0.02184, 0.00193, -0.0272, 0.0809],
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    ]
)


@pytest.fixture(scope="module")
def robot():
    return load_ur5()


def _wide_path() -> list[pin.SE3]:
    return [pin.SE3(pin.exp3(row[3:]), row[:3]) for row in PATH]


def _camera(robot, q: np.ndarray) -> pin.SE3:
    data = robot.model.createData()
    pin.framesForwardKinematics(robot.model, data, q)
    return data.oMf[robot.camera_frame]


def _check_placement(robot, placement: sp.Placement, points: np.ndarray, poses) -> None:
    """Everything ``place_scene`` promises, recomputed from the model."""
    oMstar = placement.oMstar
    model = robot.model
    lo, hi = model.lowerPositionLimit, model.upperPositionLimit
    # forward kinematics of the returned configurations reproduce the required poses
    assert _camera(robot, placement.q_initial).isApprox(oMstar * poses[0], 1e-6)
    assert _camera(robot, placement.q_desired).isApprox(oMstar, 1e-6)
    # the target stands above the mounting plane, the camera 5 cm above it
    marks = points @ oMstar.rotation.T + oMstar.translation
    assert marks[:, 2].min() >= 0.0
    cams = np.array([(oMstar * p).translation for p in poses])
    assert cams[:, 2].min() >= 0.05
    # the IK chain along the path: no branch jump, margins to the limits and singularities
    data = model.createData()
    q = placement.q_initial
    sigmas, margins = [], []
    for pose in [*poses, pin.SE3.Identity()]:
        q_new, ok = inverse_kinematics(robot, oMstar * pose, q, data=data, tol=1e-8)
        assert ok
        assert np.max(np.abs(q_new - q)) <= sp.MAX_JOINT_JUMP
        q = q_new
        assert _camera(robot, q).isApprox(oMstar * pose, 1e-6)
        J = pin.computeFrameJacobian(model, data, q, robot.camera_frame, pin.LOCAL)
        sigmas.append(np.linalg.svd(J, compute_uv=False)[-1])
        margins.append(min(np.min(q - lo), np.min(hi - q)))
    np.testing.assert_allclose(q, placement.q_desired, atol=1e-9)
    assert min(sigmas) >= sp.MIN_SINGULAR
    assert min(margins) >= sp.MIN_LIMIT_MARGIN
    assert placement.min_singular == pytest.approx(min(sigmas), rel=1e-6)
    assert placement.limit_margin == pytest.approx(min(margins), abs=1e-9)


def test_the_embedded_path_is_wide_and_far_from_the_target():
    """The path embedded above (every 4th pose of hard-1202-031's noise-free plan) reaches
    1.2-1.35 m from the target and is ~0.8 m wide: what the grid cannot place."""
    cams = np.array([p.translation for p in _wide_path()])
    dist = np.linalg.norm(cams - MARKS.mean(axis=0), axis=1)
    assert 1.2 <= dist.max() <= 1.4
    span = np.linalg.norm(cams[:, None] - cams[None], axis=2).max()
    assert 0.75 <= span <= 0.95


def test_a_path_spanning_0_8_m_at_1_3_m_from_the_target_is_placed(robot, monkeypatch):
    """hard-1202-031: no grid candidate works (the arm over-stretched or through the wrist
    singularity wherever the camera-position band lets it), the optimized fallback places it
    and the placement passes every check."""
    poses = _wide_path()
    with monkeypatch.context() as m:
        m.setattr(sp, "_fallback", lambda *args: [])
        with pytest.raises(RobotError, match="no placement"):
            sp.place_scene(robot, MARKS, poses)
    placement = sp.place_scene(robot, MARKS, poses)
    _check_placement(robot, placement, MARKS, poses)
    # deterministic
    again = sp.place_scene(robot, MARKS, poses)
    np.testing.assert_array_equal(again.oMstar.homogeneous, placement.oMstar.homogeneous)
    np.testing.assert_array_equal(again.q_initial, placement.q_initial)


def test_a_placement_the_grid_finds_does_not_use_the_fallback(robot, monkeypatch):
    scene = load_scene("mixed-1-007")
    truth = SceneTruth.from_scene(scene)
    poses = straight_poses(truth.initial)

    def no_fallback(*args):
        raise AssertionError("the fallback ran although the grid found a placement")

    monkeypatch.setattr(sp, "_fallback", no_fallback)
    placement = sp.place_scene(robot, truth.points, poses)
    _check_placement(robot, placement, truth.points, poses)


def test_an_unreachable_path_still_raises(robot):
    """Camera positions 2.6 m apart fit in no placement of a UR5 (the camera reaches ~1 m
    from the shoulder): the fallback must not fake one."""
    poses = [pin.SE3(np.eye(3), np.array([2.6, 0.0, 0.0])), pin.SE3(np.eye(3), np.zeros(3))]
    with pytest.raises(RobotError, match="the optimized fallback found none"):
        sp.place_scene(robot, MARKS, poses)


def test_a_robot_without_the_ur_structure_says_the_fallback_did_not_run(robot, monkeypatch):
    monkeypatch.setattr(sp, "_arm_geometry", lambda robot: None)
    with pytest.raises(RobotError, match="not a UR-type arm"):
        sp.place_scene(robot, MARKS, _wide_path())


def test_the_closed_form_branches_match_forward_kinematics(robot):
    """For random configurations, one of the four branches gives the pan angle and the
    in-plane distance shoulder lift -> wrist 1 of pinocchio's kinematics, and the sign of
    ``sin q5`` names it."""
    arm = sp._arm_geometry(robot)
    assert arm is not None
    rng = np.random.default_rng(3)
    model = robot.model
    data = model.createData()
    for _ in range(50):
        q = rng.uniform(-3.0, 3.0, 6)
        pin.framesForwardKinematics(model, data, q)
        oMw = data.oMf[robot.camera_frame] * arm.cMw
        np.testing.assert_allclose(oMw.translation, data.oMi[6].translation, atol=1e-9)
        lift, wrist1 = data.oMi[2], data.oMi[4]
        d = wrist1.translation - lift.translation
        y = lift.rotation[:, 1]
        rho_true = np.linalg.norm(d - (d @ y) * y)
        wrist = int(np.sign(np.sin(q[4])))
        matches = []
        for branch in sp.BRANCHES:
            rho, _, sin5, q1 = sp._branch_kinematics(
                arm, oMw.translation[None], (oMw.rotation @ arm.w_axis)[None], branch
            )
            if abs(rho[0] - rho_true) < 1e-9 and abs(np.angle(np.exp(1j * (q1[0] - q[0])))) < 1e-9:
                matches.append(branch)
                assert sin5[0] == pytest.approx(abs(np.sin(q[4])), abs=1e-9)
        assert any(b[1] == wrist for b in matches), (q, matches)
