"""The client side: the UR5 model, IK, the control laws and the simulated episodes.

Kinematics are checked against finite differences and round trips; the control laws
against the plan's own camera path; the episodes against the scenes' ground truth (the
true marks projected with scipy's rotations and the scene-format formulas, not the
planner's projection).
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pinocchio as pin
import pytest
from scipy.spatial.transform import Rotation

from vsplan.control.experiments.reference_consistency import reference_consistency
from vsplan.control.laws.tracking_law import Gain, PlannedTracker
from vsplan.control.robot.robot import damped_pinv_solve, inverse_kinematics, load_ur5
from vsplan.control.robot.scene_placement import place_scene
from vsplan.control.robot.servoing import (
    Perturbation,
    SceneTruth,
    fetch_plan,
    simulate_scene,
    straight_poses,
)
from vsplan.control.robot.simulation import SimulationSettings, run_episode
from vsplan.planner.camera import Camera
from vsplan.planner.interaction_matrix import interaction_matrix

from conftest import SCENE_NAMES, load_scene, request_of, scene_precision_px, truth_of


@pytest.fixture(scope="module")
def robot():
    return load_ur5()


def _random_q(rng):
    return np.array([0.0, -1.57, 1.57, -1.57, -1.57, 0.0]) + rng.uniform(-0.6, 0.6, 6)


def test_camera_kinematics_agree_with_forward_kinematics_and_finite_differences(robot):
    rng = np.random.default_rng(0)
    data = robot.create_data()
    for _ in range(5):
        q = _random_q(rng)
        oMc, J = robot.camera_kinematics(data, q)
        ref = robot.camera_placement(robot.create_data(), q)
        assert oMc.isApprox(ref, 1e-12)
        # J_c column i: the camera-frame twist of a unit velocity of joint i
        h = 1e-6
        for i in range(6):
            dq = np.zeros(6)
            dq[i] = h
            plus = robot.camera_placement(robot.create_data(), q + dq)
            minus = robot.camera_placement(robot.create_data(), q - dq)
            fd = (pin.log6(ref.actInv(plus)).vector - pin.log6(ref.actInv(minus)).vector) / (2 * h)
            np.testing.assert_allclose(J[:, i], fd, atol=1e-7)


def test_hand_eye_placement_puts_the_camera_where_asked():
    offset = pin.SE3(
        Rotation.from_euler("z", 30, degrees=True).as_matrix(), np.array([0.01, -0.02, 0.1])
    )
    r0, r1 = load_ur5(), load_ur5(offset)
    q = np.array([0.2, -1.3, 1.4, -1.6, -1.5, 0.3])
    c0 = r0.camera_placement(r0.create_data(), q)
    c1 = r1.camera_placement(r1.create_data(), q)
    default = pin.SE3(np.eye(3), np.array([0.0, 0.0, 0.05]))
    assert (c0 * default.inverse() * offset).isApprox(c1, 1e-12)


def test_ik_round_trip(robot):
    rng = np.random.default_rng(1)
    data = robot.create_data()
    for _ in range(5):
        q_true = _random_q(rng)
        target = robot.camera_placement(data, q_true)
        q, ok = inverse_kinematics(robot, target, q_true + rng.uniform(-0.2, 0.2, 6), data=data)
        assert ok
        assert robot.camera_placement(data, q).isApprox(target, 1e-8)


def test_damped_solve_is_the_pseudo_inverse_away_from_singularities():
    rng = np.random.default_rng(2)
    J = rng.normal(size=(6, 6))
    T = rng.normal(size=6)
    np.testing.assert_allclose(
        damped_pinv_solve(J, T, 1e-8), np.linalg.pinv(J) @ T, rtol=1e-6, atol=1e-9
    )
    # damping shortens the step, never lengthens it
    assert np.linalg.norm(damped_pinv_solve(J, T, 0.5)) < np.linalg.norm(np.linalg.pinv(J) @ T)


def test_adaptive_gain_limits():
    g = Gain(4.0, adaptive=True, lam_inf=0.5, slope=30.0)
    assert g(0.0) == pytest.approx(4.0)
    assert g(1e6) == pytest.approx(0.5)
    assert g(0.01) > g(0.1) > g(1.0)
    assert Gain(3.0)(123.0) == 3.0
    with pytest.raises(ValueError):
        Gain(1.0, adaptive=True, lam_inf=2.0)
    with pytest.raises(ValueError):
        Gain(float("nan"))


def _near_goal_scene(scene: dict, angle_deg: float, shift: np.ndarray) -> dict:
    """``scene`` with the initial pose a small motion away from the goal."""
    near = json.loads(json.dumps(scene))
    R = Rotation.from_rotvec(
        np.radians(angle_deg) * np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    ).as_matrix()
    near["initial_pose"] = {"R": R.tolist(), "t": shift.tolist()}
    return near


def test_classical_ibvs_decays_exponentially_near_the_goal(robot):
    """Closed loop on the robot with the true projection: near the goal the image error of
    IBVS decays as exp(-λ t) (the task-function design of §5)."""
    scene = _near_goal_scene(load_scene("mixed-1-007"), 2.0, np.array([0.01, -0.008, 0.01]))
    lam = 2.0
    run = simulate_scene(
        scene,
        controller="classical",
        gain=Gain(lam),
        robot=robot,
        settings=SimulationSettings(converge_px=0.01),
    )
    ep = run.episode
    err = np.linalg.norm((ep.features - ep.desired).reshape(len(ep.times), -1), axis=1)
    i0, i1 = np.searchsorted(ep.times, [0.4, 1.2])
    rate = -np.log(err[i1] / err[i0]) / (ep.times[i1] - ep.times[i0])
    # the zero-order hold at 25 Hz turns λ into -ln(1 - λT)/T = 2.09 for λ = 2
    assert rate == pytest.approx(-np.log(1 - lam * 0.04) / 0.04, rel=0.05)
    assert ep.metrics.max_tracking_error_px is None  # no reference trajectory


@pytest.mark.parametrize("interaction", ["current", "mean"])
def test_classical_variants_converge_on_a_small_motion(robot, interaction):
    scene = _near_goal_scene(load_scene("mixed-1-007"), 10.0, np.array([0.03, -0.02, 0.03]))
    m = simulate_scene(
        scene, controller="classical", interaction=interaction, robot=robot
    ).episode.metrics
    assert m.converged and m.final_error_px < 0.5


def test_feed_forward_is_the_plans_own_camera_velocity():
    scene = load_scene("mixed-1-004")
    tr = truth_of(scene)
    plan = fetch_plan(request_of(scene))
    cam = Camera.from_dict(scene["camera"])
    law = PlannedTracker(plan, cam, tr.d_star, Gain(2.0), feedforward="instant")
    k = len(plan.times) // 2
    t0, t1 = plan.times[k], plan.times[k + 1]

    # the camera twist between two consecutive planned configurations (scipy rotations)
    def pose(i):
        ups = plan.camera_path[i]
        return pin.SE3(Rotation.from_rotvec(ups[3:]).as_matrix(), ups[:3] * tr.d_star)

    fd = pin.log6(pose(k).actInv(pose(k + 1))).vector / (t1 - t0)
    twist = law.twist(0.5 * (t0 + t1), plan.s(0.5 * (t0 + t1)))  # no error: pure feed-forward
    np.testing.assert_allclose(twist, fd, rtol=0.02, atol=2e-3 * np.abs(fd).max())


def test_a_constant_twist_moves_the_camera_by_its_exponential(robot):
    """The 1 kHz loop: q̇ = J⁺ T_c integrated for 1 s gives ``exp6(T_c)`` (no vision)."""
    scene = load_scene("mixed-1-007")
    truth = SceneTruth.from_scene(scene)
    placement = place_scene(robot, truth.points, straight_poses(truth.initial))
    twist = np.array([0.02, -0.01, 0.03, 0.05, -0.04, 0.1])

    class Constant:
        def twist(self, t, s, t_image=None):
            return twist

        def reference(self, t):
            return truth.desired_px

    settings = SimulationSettings(hold_s=1.0, max_time_s=1.0, frame_period=0.04)
    ep = run_episode(
        robot,
        placement,
        Constant(),
        truth.camera,
        truth.points,
        truth.desired_px,
        [],
        settings,
        reference_end=0.0,
    )
    start = placement.oMstar * truth.initial
    expected = start * pin.exp6(pin.Motion(twist * ep.metrics.duration_s))
    data = robot.create_data()
    reached = robot.camera_placement(data, ep.q[-1])
    err = pin.log6(expected.actInv(reached)).vector
    assert np.linalg.norm(err[:3]) < 1e-4 and np.linalg.norm(err[3:]) < 1e-4


@pytest.fixture(scope="module")
def noise_free_runs(robot):
    return {name: simulate_scene(load_scene(name), robot=robot) for name in SCENE_NAMES}


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_every_scene_is_tracked_without_noise(noise_free_runs, name):
    scene = load_scene(name)
    run = noise_free_runs[name]
    m = run.episode.metrics
    assert m.converged and m.final_error_px < 0.5
    assert m.max_tracking_error_px < 1.0
    assert m.min_border_px >= 0.0
    for got, occ in zip(m.min_occlusion_px, scene["occlusions"], strict=True):
        assert got >= occ["min_distance"]
    assert np.isfinite(m.camera_path_ratio)


@pytest.mark.parametrize("name", SCENE_NAMES[:4])
def test_episode_images_are_the_true_projections(noise_free_runs, name):
    """The recorded images are the true marks seen from the forward-kinematics pose
    (scene-format formulas), and the run ends at the desired image."""
    scene = load_scene(name)
    run = noise_free_runs[name]
    tr = truth_of(scene)
    robot = load_ur5()
    data = robot.create_data()
    ep = run.episode
    per_frame = round(0.04 * 1000)
    for f in (0, len(ep.times) // 2, len(ep.times) - 1):
        oMc = robot.camera_placement(data, ep.q[f * per_frame])
        starMc = run.placement.oMstar.inverse() * oMc
        px, _ = tr.project(starMc.rotation, starMc.translation)
        np.testing.assert_allclose(ep.features[f], px, atol=1e-9)
    np.testing.assert_allclose(ep.features[-1], scene["desired"], atol=0.5)


@pytest.fixture(scope="module")
def perturbed_runs(robot):
    """0.5 px noise and 5 % calibration error (focal length and principal point)."""
    pert = Perturbation(noise_px=0.5, calibration_error=0.05, seed=1)
    return {
        name: simulate_scene(
            load_scene(name),
            robot=robot,
            perturbation=pert,
            settings=SimulationSettings(converge_px=1.5),
        )
        for name in SCENE_NAMES
    }


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_noise_and_calibration_error_still_converge(perturbed_runs, name):
    m = perturbed_runs[name].episode.metrics
    assert m.converged  # final error < converge_px = 1.5 px
    assert m.min_border_px >= 0.0


#: With a 5 % calibration error the planned image trajectories are those of a distorted
#: reconstruction, which no motion of the true target reproduces exactly: on
#: occlusion-3-013 (seed 1) the best least-squares image of the true target is already
#: 5.16 px away from s*(t) somewhere (docs/control.md; checked below), so no
#: least-squares image-based law can stay within 5 px there.
_INCONSISTENT = {"occlusion-3-013"}


@pytest.mark.parametrize(
    "name",
    [
        pytest.param(
            n,
            marks=pytest.mark.xfail(
                strict=True,
                reason="reference not achievable within 5 px with the calibration error",
            ),
        )
        if n in _INCONSISTENT
        else n
        for n in SCENE_NAMES
    ],
)
def test_noise_and_calibration_error_track_within_5_px(perturbed_runs, name):
    assert perturbed_runs[name].episode.metrics.max_tracking_error_px < 5.0


def test_the_exception_is_a_reference_no_rigid_motion_reproduces_within_5_px(perturbed_runs):
    """The xfail above comes from the plan, not from the tracker's tuning: the
    least-squares fit of the true target to some planned sample leaves a mark >= 5 px
    away (the pose a pseudo-inverse law approaches; docs/control.md)."""
    assert _INCONSISTENT <= set(SCENE_NAMES)
    for name in _INCONSISTENT:
        truth = SceneTruth.from_scene(load_scene(name))
        bound = reference_consistency(
            truth.camera,
            truth.points,
            perturbed_runs[name].plan.features,
            truth.initial.rotation,
            truth.initial.translation,
            minimax_from_px=np.inf,
        )
        assert bound.lsq_px >= 5.0
        assert perturbed_runs[name].episode.metrics.max_tracking_error_px >= bound.lsq_px


def test_the_minimax_pose_is_a_local_minimax_and_beats_least_squares():
    """An image of the true target with one mark pushed 12 px: least squares spreads the
    push over every mark; the minimax search from there lowers the worst mark, and no
    small random move of its pose lowers it further (a local min of the max)."""
    from vsplan.control.experiments.reference_consistency import _minimax

    truth = SceneTruth.from_scene(load_scene("occlusion-3-013"))
    t0 = np.array([0.02, -0.01, -0.05])
    px, _ = truth.camera.project(truth.points - t0)
    px[3] += [12.0, 0.0]

    def marks(x, k):
        R = Rotation.from_rotvec(x[:3]).as_matrix()
        return truth.camera.project((truth.points - x[3:]) @ R)[0] - px

    bound = reference_consistency(truth.camera, truth.points, px[None], np.eye(3), t0)
    assert bound.lsq_px > 4.0 and bound.minimax_px < bound.lsq_px - 0.5
    value, pose = _minimax(marks, 0, np.concatenate([np.zeros(3), t0]))
    assert value == pytest.approx(bound.minimax_px, abs=1e-4)
    rng = np.random.default_rng(5)
    moves = rng.normal(size=(2000, 6)) * np.array([1e-4] * 3 + [1e-5] * 3)
    worst = [np.linalg.norm(marks(pose + d, 0), axis=1).max() for d in moves]
    assert min(worst) > value - 1e-3


def test_an_exact_plan_is_reproducible_by_the_true_target(noise_free_runs):
    """Without perturbation every planned sample is an image of the true target: the
    consistency bound is ~0, to the rounding of the scene file's pixels and marks."""
    name = "paper-like"
    scene = load_scene(name)
    truth = SceneTruth.from_scene(scene)
    bound = reference_consistency(
        truth.camera,
        truth.points,
        noise_free_runs[name].plan.features,
        truth.initial.rotation,
        truth.initial.translation,
        every=7,
        minimax_from_px=0.0,
    )  # the minimax search everywhere
    assert bound.lsq_px < 3 * scene_precision_px(scene)
    assert bound.minimax_px <= bound.lsq_px + 1e-12


def test_reference_consistency_refuses_mismatched_shapes():
    truth = SceneTruth.from_scene(load_scene("paper-like"))
    for bad in (np.zeros((3, 2, 2)), np.zeros((0, len(truth.points), 2))):
        with pytest.raises(ValueError, match="features"):
            reference_consistency(
                truth.camera, truth.points, bad, truth.initial.rotation, truth.initial.translation
            )


def test_the_exception_stays_within_8_px(perturbed_runs):
    assert _INCONSISTENT <= set(SCENE_NAMES)
    for name in _INCONSISTENT:
        assert perturbed_runs[name].episode.metrics.max_tracking_error_px < 8.0


def test_one_frame_latency_is_modelled_and_still_tracks(robot):
    run = simulate_scene(
        load_scene("paper-like"), robot=robot, settings=SimulationSettings(latency_frames=1)
    )
    ep = run.episode
    # the controller got the previous frame's image (the first: the camera at rest)
    np.testing.assert_array_equal(ep.measured[1:], ep.features[:-1])
    np.testing.assert_array_equal(ep.measured[0], ep.features[0])
    assert ep.metrics.converged
    assert ep.metrics.max_tracking_error_px < 1.0


def test_depth_error_reaches_the_controller(robot):
    scene = load_scene("paper-like")
    exact = simulate_scene(scene, robot=robot).episode.metrics
    off = simulate_scene(
        scene, robot=robot, perturbation=Perturbation(depth_error=0.3)
    ).episode.metrics
    assert off.converged
    assert off.max_tracking_error_px > 2 * exact.max_tracking_error_px


def test_frame_feedforward_does_not_overshoot_at_the_plan_end(robot):
    """Regression: the paper's instantaneous ∂s*/∂t, held for a frame, pushes the camera on
    after the constant-speed plan stops (1.4 px on paper-like)."""
    scene = load_scene("paper-like")
    frame = simulate_scene(scene, robot=robot).episode.metrics
    instant = simulate_scene(scene, robot=robot, feedforward="instant").episode.metrics
    assert instant.max_tracking_error_px > 1.0 > 0.5 > frame.max_tracking_error_px


def test_image_velocity_is_the_interaction_matrix_times_the_twist(robot, noise_free_runs):
    """The simulated image moves as ``ṡ = L(s, Z) J_c q̇`` (finite differences of the true
    projections along the executed joint motion)."""
    scene = load_scene("mixed-1-004")
    run = noise_free_runs["mixed-1-004"]
    tr = truth_of(scene)
    cam = Camera.from_dict(scene["camera"])
    data = robot.create_data()
    starMo = run.placement.oMstar.inverse()
    for k in (100, 1500, 3000):
        q0, q1 = run.episode.q[k], run.episode.q[k + 1]
        qm = 0.5 * (q0 + q1)  # central difference: compare at the step's midpoint
        s0, _ = tr.project(*_pose(starMo * robot.camera_placement(data, q0)))
        s1, _ = tr.project(*_pose(starMo * robot.camera_placement(data, q1)))
        sm, zm = tr.project(*_pose(starMo * robot.camera_placement(data, qm)))
        twist = robot.camera_jacobian(data, qm) @ ((q1 - q0) * 1000.0)
        L = interaction_matrix(cam, sm, zm, 1.0)  # rho = Z with d* = 1 m
        np.testing.assert_allclose(L @ twist, ((s1 - s0) * 1000.0).ravel(), rtol=1e-5, atol=1e-5)


def _pose(M):
    return M.rotation, M.translation


def test_joint_limits_bind_and_are_reported(robot):
    scene = load_scene("mixed-1-004")
    run = simulate_scene(scene, robot=robot)
    q = run.episode.q
    # a robot whose wrist-3 range ends halfway along the executed motion
    mid = 0.5 * (q[0, 5] + q[-1, 5])
    lo, hi = robot.q_min.copy(), robot.q_max.copy()
    if q[-1, 5] > q[0, 5]:
        hi[5] = mid
    else:
        lo[5] = mid
    narrow = dataclasses.replace(robot, q_min=lo, q_max=hi)
    truth = SceneTruth.from_scene(scene)
    law = PlannedTracker(run.plan, truth.camera, truth.d_star(run.plan.plane))
    ep = run_episode(
        narrow,
        run.placement,
        law,
        truth.camera,
        truth.points,
        truth.desired_px,
        list(truth.occlusions),
        SimulationSettings(),
        run.plan.duration,
    )
    assert ep.metrics.position_limit_steps > 0
    assert abs(ep.metrics.joint_limit_margin_rad) < 1e-9
    assert np.all(ep.q[:, 5] <= hi[5] + 1e-12) and np.all(ep.q[:, 5] >= lo[5] - 1e-12)


def test_classical_ibvs_loses_the_marks_on_the_paper_like_scene(robot):
    """The paper's motivation: with a 128 deg rotation, point-to-point IBVS takes the marks
    out of the image."""
    m = simulate_scene(
        load_scene("paper-like"), controller="classical", robot=robot
    ).episode.metrics
    assert not m.converged and m.min_border_px < 0


def test_bad_settings_are_clear_errors():
    with pytest.raises(ValueError, match="latency_frames"):
        SimulationSettings(latency_frames=2)
    with pytest.raises(ValueError, match="noise_px"):
        Perturbation(noise_px=-1.0)
    with pytest.raises(ValueError, match="calibration_error"):
        Perturbation(calibration_error=0.7)
    with pytest.raises(ValueError, match="controller"):
        simulate_scene(load_scene("mixed-1-007"), controller="pbvs")


def _cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "vsplan.cli", *args], capture_output=True, text=True, timeout=300
    )


def test_cli_simulate_json_prints_exactly_one_object(tmp_path):
    from conftest import SCENE_DIR

    out = _cli(
        "simulate",
        str(SCENE_DIR / "mixed-1-007.json"),
        "--json",
        "--plot",
        str(tmp_path / "ep.png"),
    )
    assert out.returncode == 0, out.stderr
    body = json.loads(out.stdout)
    assert list(body) == [
        "converged",
        "final_error_px",
        "max_tracking_error_px",
        "min_border_px",
        "min_occlusion_px",
        "camera_path_ratio",
        "joint_limit_margin_rad",
        "duration_s",
        "wall_s",
        "max_camera_speed",
        "max_camera_acceleration",
        "filter_active_frames",
        "replans",
        "remeasured",
    ]
    assert body["converged"] is True and body["final_error_px"] < 0.5
    assert body["replans"] == 0 and body["remeasured"] == 0  # no noise: nothing to retake
    assert len(body["max_camera_speed"]) == len(body["max_camera_acceleration"]) == 2
    assert (tmp_path / "ep.png").stat().st_size > 10_000


def test_cli_simulate_errors(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"camera": {}}))
    out = _cli("simulate", str(bad))
    assert out.returncode == 2 and "ground truth" in out.stderr
    out = _cli("simulate", str(tmp_path / "missing.json"))
    assert out.returncode == 2 and "cannot read" in out.stderr


@pytest.mark.parametrize(
    "edit, message",
    [
        (
            lambda s: s["initial_pose"].update(
                R=(1.03 * np.array(s["initial_pose"]["R"])).tolist()
            ),
            "not a rotation",
        ),
        (lambda s: s["occlusions"][0].update(point=99), "occlusions[0].point"),
        (lambda s: s["camera"].update(fx=-5), "camera"),
        (lambda s: s.update(points=[[0, 0, 1]] * 3), "points"),
    ],
)
def test_cli_simulate_rejects_a_bad_scene_naming_the_field(tmp_path, edit, message):
    scene = load_scene("mixed-1-007")
    edit(scene)
    path = tmp_path / "s.json"
    path.write_text(json.dumps(scene))
    out = _cli("simulate", str(path), "--controller", "classical")
    assert out.returncode == 2 and message in out.stderr and "Traceback" not in out.stderr


def test_cli_simulate_rejects_bad_options():
    from conftest import SCENE_DIR

    out = _cli("simulate", str(SCENE_DIR / "mixed-1-007.json"), "--seed", "-1")
    assert out.returncode == 2 and "seed" in out.stderr and "Traceback" not in out.stderr


def test_cli_classical_json_has_no_tracking_error():
    from conftest import SCENE_DIR

    out = _cli(
        "simulate", str(SCENE_DIR / "paper-like.json"), "--controller", "classical", "--json"
    )
    assert out.returncode == 1  # it does not converge

    def no_constants(name):
        raise AssertionError(f"non-standard JSON constant {name}")

    body = json.loads(out.stdout, parse_constant=no_constants)
    assert body["converged"] is False and body["max_tracking_error_px"] is None


def test_importing_the_cli_loads_no_heavy_module():
    code = (
        "import sys, vsplan.cli; print([m for m in ('casadi', 'pinocchio', 'matplotlib', "
        "'fastapi', 'uvicorn', 'vsplan.planner.pipeline') if m in sys.modules])"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_demo_reproduces_the_papers_three_cases(tmp_path):
    from vsplan.control.experiments.demo import run_demo

    rows = {r["case"]: r for r in run_demo(tmp_path, progress=sys.stderr)}
    zeta = load_scene("paper-like")["occlusions"][0]["min_distance"]
    # (a) without repulsive potential the planned trajectories leave the image
    assert rows["a"]["planned_min_border_px"] < 0 and not rows["a"]["converged"]
    # (b) the visibility barrier keeps the marks in view but mark 7 gets occluded
    assert rows["b"]["planned_min_border_px"] >= 0
    assert rows["b"]["planned_min_occlusion_px"][0] < 0
    assert rows["b"]["outcome"] == "occluded" and not rows["b"]["converged"]
    # (c) both: in view, not occluded, tracked to convergence
    assert rows["c"]["planned_min_border_px"] >= 0
    assert rows["c"]["planned_min_occlusion_px"][0] >= zeta
    assert rows["c"]["converged"] and rows["c"]["min_occlusion_px"][0] >= zeta
    for name in (
        "fig5.png",
        "fig6.png",
        "fig7.png",
        "summary.md",
        "summary.json",
        "episode-a.png",
        "episode-b.png",
        "episode-c.png",
    ):
        assert (tmp_path / name).stat().st_size > 100, name


# -- one placement per scene, the closed loop, the executed motion, the acceleration limit


def _scipy_pose(upsilon, d_star):
    """The metric pose ``*M_c`` of a planned configuration (scipy's rotation)."""
    return pin.SE3(Rotation.from_rotvec(upsilon[3:]).as_matrix(), upsilon[:3] * d_star)


def test_placement_is_the_scenes_for_every_controller_and_perturbation(robot):
    """The robot set-up of a scene comes from its noise-free plan (true intrinsics, exact
    images), not from the plan or the controller under test: the same ``oMstar`` and
    ``q_initial`` for the planned law (closed and open loop), classical IBVS and any
    perturbation, and the one found from the noise-free plan's camera path directly."""
    from vsplan.control.robot import servoing

    scene = load_scene("occlusion-3-006")
    servoing._PLACEMENTS.clear()
    noisy = Perturbation(noise_px=0.8, calibration_error=0.08, depth_error=0.2, seed=3)
    runs = [
        simulate_scene(scene, robot=robot),
        simulate_scene(scene, robot=robot, closed_loop=False),
        simulate_scene(scene, robot=robot, perturbation=noisy),
        simulate_scene(
            scene, robot=robot, perturbation=noisy, closed_loop=False, plan_options={"refine": True}
        ),
        simulate_scene(scene, robot=robot, controller="classical"),
        simulate_scene(
            scene, robot=robot, controller="classical", perturbation=noisy, interaction="current"
        ),
    ]
    assert len(servoing._PLACEMENTS) == 1  # placed once, then taken from the cache
    # the independent answer: the noise-free plan of the exact images, true intrinsics
    tr = truth_of(scene)
    px_i, _ = tr.project(tr.R, tr.t)
    px_d, _ = tr.project(np.eye(3), np.zeros(3))
    clean = fetch_plan(
        {
            "camera": scene["camera"],
            "initial": px_i.tolist(),
            "desired": px_d.tolist(),
            "plane": scene["plane"],
            "occlusions": scene["occlusions"],
        }
    )
    d = truth_of(scene, list(clean.plane)).d_star
    ups = clean.camera_path
    idx = sorted(set(range(0, len(ups), 3)) | {len(ups) - 1})
    expected = place_scene(
        robot, tr.X, [pin.SE3(tr.R, tr.t), *[_scipy_pose(ups[k], d) for k in idx]]
    )
    for run in runs:
        np.testing.assert_allclose(
            run.placement.oMstar.homogeneous, expected.oMstar.homogeneous, atol=1e-12
        )
        np.testing.assert_allclose(run.placement.q_initial, expected.q_initial, atol=1e-6)
        np.testing.assert_array_equal(run.episode.q[0], runs[0].episode.q[0])
    # what each would get from its own path: the screw motion for classical IBVS, the
    # perturbed plan's camera path (a distorted reconstruction) -- other set-ups
    own = [
        place_scene(robot, tr.X, straight_poses(pin.SE3(tr.R, tr.t))),
        place_scene(
            robot,
            tr.X,
            [pin.SE3(tr.R, tr.t), *[_scipy_pose(u, d) for u in runs[3].plan.camera_path[::3]]],
        ),
    ]
    for other in own:
        assert not np.allclose(other.q_initial, expected.q_initial, atol=1e-3)


def test_executed_speed_and_acceleration_are_those_of_the_camera_poses(robot):
    """``max_camera_speed`` and ``max_camera_acceleration`` against finite differences of
    the camera poses along the recorded joint motion (``log6`` between consecutive 1 ms
    poses, forward kinematics of ``q``): the twist of each step, its mean over each 40 ms
    frame, the change from frame to frame (from rest) over 40 ms.  ``J_c(q_k) q̇_k`` and
    ``log6(M_k⁻¹ M_{k+1}) / dt`` differ by about ``dt/2 J̇ q̇`` (1e-4 of the speeds here)."""
    run = simulate_scene(
        load_scene("occlusion-3-013"),
        robot=robot,
        perturbation=Perturbation(noise_px=0.5, calibration_error=0.05, seed=2),
    )
    ep, m = run.episode, run.episode.metrics
    data = robot.create_data()
    poses = [robot.camera_placement(data, q).copy() for q in ep.q]
    step_twist = (
        np.array([pin.log6(a.actInv(b)).vector for a, b in zip(poses[:-1], poses[1:], strict=True)])
        * 1000.0
    )
    speed = [
        np.linalg.norm(step_twist[:, :3], axis=1).max(),
        np.linalg.norm(step_twist[:, 3:], axis=1).max(),
    ]
    frames = step_twist.reshape(len(ep.times) - 1, 40, 6).mean(axis=1)
    acc = np.diff(np.vstack([np.zeros(6), frames]), axis=0) / 0.04
    acceleration = [
        np.linalg.norm(acc[:, :3], axis=1).max(),
        np.linalg.norm(acc[:, 3:], axis=1).max(),
    ]
    np.testing.assert_allclose(m.max_camera_speed, speed, rtol=1e-3)
    np.testing.assert_allclose(m.max_camera_acceleration, acceleration, rtol=1e-3)
    np.testing.assert_allclose(ep.executed_twists[:-1], frames, atol=2e-3)
    # the executed twist is the commanded one here (no joint limit bound)
    assert m.velocity_limit_steps == m.position_limit_steps == 0
    np.testing.assert_allclose(ep.executed_twists, ep.twists, atol=1e-4)
    assert m.replans == 0 and m.filter_active_frames > 0


class _Step:
    """A controller asking for one constant twist from the start (a step from rest)."""

    def __init__(self, twist, desired):
        self._twist, self._desired = np.asarray(twist, dtype=float), desired

    def twist(self, t, s, t_image=None):
        return self._twist.copy()

    def reference(self, t):
        return self._desired


def test_the_acceleration_limit_ramps_a_step_of_the_twist(robot):
    """A step from rest to ``T`` with ``max_acceleration = (a, α)``: each part of the
    commanded twist ramps at ``a T_f`` (resp. ``α T_f``) per frame along its own direction
    until it reaches ``T`` -- the linear part in 8 frames, the angular one in 10 -- and the
    executed motion's largest acceleration is ``(a, α)``.  Without the limit the step itself
    is the acceleration: ``|T| / T_f``."""
    truth = SceneTruth.from_scene(load_scene("mixed-1-007"))
    placement = place_scene(robot, truth.points, straight_poses(truth.initial))
    target = np.array([0.02, -0.01, 0.02, 0.05, -0.04, 0.1])
    v, w = np.linalg.norm(target[:3]), np.linalg.norm(target[3:])  # 0.03 m/s, 0.1187 rad/s
    a, alpha, T = 0.1, 0.3, 0.04
    common = dict(hold_s=1.0, max_time_s=1.0, frame_period=T)
    ep = run_episode(
        robot,
        placement,
        _Step(target, truth.desired_px),
        truth.camera,
        truth.points,
        truth.desired_px,
        [],
        SimulationSettings(max_acceleration=(a, alpha), **common),
    )
    k = np.arange(len(ep.times) - 1)[:, None]  # the last frame ends the episode
    expected = np.hstack(
        [
            np.minimum((k + 1) * a * T, v) * target[:3] / v,
            np.minimum((k + 1) * alpha * T, w) * target[3:] / w,
        ]
    )
    np.testing.assert_allclose(ep.twists[:-1], expected, atol=1e-12)
    # limited while a part is still ramping: frames 0-6 (linear), 0-8 (angular)
    assert ep.metrics.acceleration_limited_frames == 9
    np.testing.assert_allclose(ep.metrics.max_camera_acceleration, [a, alpha], rtol=1e-4)
    np.testing.assert_allclose(ep.metrics.max_camera_speed, [v, w], rtol=1e-4)
    free = run_episode(
        robot,
        placement,
        _Step(target, truth.desired_px),
        truth.camera,
        truth.points,
        truth.desired_px,
        [],
        SimulationSettings(**common),
    )
    assert free.metrics.acceleration_limited_frames == 0
    np.testing.assert_allclose(free.metrics.max_camera_acceleration, [v / T, w / T], rtol=1e-4)


def test_the_acceleration_limit_bounds_every_twist_change_of_an_episode(robot):
    """On a tracked plan: no commanded twist differs from the previous frame's (zero before
    the start) by more than ``max_acceleration * frame_period`` in its linear or angular
    part, and the limit binds (the same episode without it changes faster)."""
    scene = load_scene("paper-like")
    lin, ang = 0.2, 0.5
    limited = simulate_scene(
        scene,
        robot=robot,
        closed_loop=False,
        settings=SimulationSettings(max_acceleration=(lin, ang)),
    )
    free = simulate_scene(scene, robot=robot, closed_loop=False)

    def changes(ep):
        d = np.diff(np.vstack([np.zeros(6), ep.twists[:-1]]), axis=0)
        return np.linalg.norm(d[:, :3], axis=1), np.linalg.norm(d[:, 3:], axis=1)

    dv, dw = changes(limited.episode)
    assert dv.max() <= lin * 0.04 * (1 + 1e-12) and dw.max() <= ang * 0.04 * (1 + 1e-12)
    fv, fw = changes(free.episode)
    assert fv.max() > lin * 0.04 * 1.5 or fw.max() > ang * 0.04 * 1.5
    assert limited.episode.metrics.acceleration_limited_frames > 0
    assert free.episode.metrics.acceleration_limited_frames == 0
    # the executed motion follows the commanded one: its accelerations stay at the limit
    a, alpha = limited.episode.metrics.max_camera_acceleration
    assert a <= lin * 1.01 and alpha <= ang * 1.01
    assert limited.episode.metrics.converged
    with pytest.raises(ValueError, match="max_acceleration"):
        SimulationSettings(max_acceleration=(0.5, 0.0))
    with pytest.raises(ValueError, match="max_acceleration"):
        SimulationSettings(max_acceleration=(0.5,))


def test_the_closed_loop_filters_the_planned_law_only(robot, monkeypatch):
    """Closed loop (the default): the plan's tracker runs through the safety filter, which
    changes some twists on a perturbed occlusion scene (counted); open loop it never does,
    and classical IBVS is never filtered."""
    from vsplan.control.laws import safety_filter

    calls = []
    original = safety_filter.SafetyFilter.twist

    def counted(self, t, s, t_image=None):
        calls.append(t)
        return original(self, t, s, t_image)

    scene = load_scene("occlusion-3-000")
    pert = Perturbation(noise_px=0.5, calibration_error=0.05, seed=3)
    monkeypatch.setattr(safety_filter.SafetyFilter, "twist", counted)
    closed = simulate_scene(scene, robot=robot, perturbation=pert).episode
    n_closed = len(calls)
    opened = simulate_scene(scene, robot=robot, perturbation=pert, closed_loop=False).episode
    classical = simulate_scene(
        scene, robot=robot, controller="classical", perturbation=pert
    ).episode
    assert n_closed == len(closed.times) - 1 == len(calls)  # every frame but the last
    assert closed.metrics.filter_active_frames > 0
    assert opened.metrics.filter_active_frames == 0
    assert classical.metrics.filter_active_frames == 0
    changed = np.abs(closed.twists[: len(opened.twists)] - opened.twists[: len(closed.twists)])
    assert changed.max() > 1e-6


def _recording_fetch(monkeypatch, reject=0, code="reconstruction_failed"):
    """Record the requests ``simulate_scene`` sends for its plan (the noise-free request of
    the placement passes through unrecorded); refuse the first ``reject`` ones."""
    from vsplan.control.robot import servoing

    original = servoing.fetch_plan
    sent = []

    def fake(request, server=None, timeout=60.0):
        if "noise_px" not in request:
            return original(request, server, timeout)
        sent.append(json.loads(json.dumps(request)))
        if len(sent) <= reject:
            raise servoing.PlanRefused(code, "no valid reconstruction")
        return original(request, server, timeout)

    monkeypatch.setattr(servoing, "fetch_plan", fake)
    return sent


def test_the_request_declares_the_noise_and_the_believed_distance(robot, monkeypatch):
    scene = load_scene("mixed-1-004")
    sent = _recording_fetch(monkeypatch)
    pert = Perturbation(noise_px=0.4, depth_error=0.25, seed=2)
    simulate_scene(
        scene,
        robot=robot,
        perturbation=pert,
        plan_options={"timing": {"max_acceleration": [0.3, 0.9]}, "step": 0.02},
    )
    (req,) = sent
    assert req["noise_px"] == 0.4 and req["step"] == 0.02
    d_hat = truth_of(scene).d_star * 1.25
    assert req["timing"]["d_star"] == pytest.approx(d_hat, rel=1e-12)
    assert req["timing"]["max_acceleration"] == [0.3, 0.9]


def test_a_refused_reconstruction_is_planned_again_from_a_new_image_at_rest(robot, monkeypatch):
    """Closed loop: the initial image is taken again (a new noise draw, the camera at
    rest) up to 3 times; the desired image is not; open loop, or without noise, or for
    another refusal, the first refusal is final."""
    from vsplan.control.robot.servoing import PlanRefused

    scene = load_scene("mixed-1-007")
    tr = truth_of(scene)
    n = len(scene["points"])
    sigma, seed = 0.7, 4
    sent = _recording_fetch(monkeypatch, reject=2)
    run = simulate_scene(scene, robot=robot, perturbation=Perturbation(noise_px=sigma, seed=seed))
    assert run.episode.metrics.remeasured == 2 and len(sent) == 3
    # the noise draws in order: initial, desired, then each new initial image
    rng = np.random.default_rng(seed)
    draws = [rng.normal(0.0, sigma, (n, 2)) for _ in range(4)]
    px_i, _ = tr.project(tr.R, tr.t)
    px_d, _ = tr.project(np.eye(3), np.zeros(3))
    for k, req in enumerate(sent):
        np.testing.assert_allclose(req["initial"], px_i + draws[0 if k == 0 else k + 1], atol=1e-6)
        np.testing.assert_allclose(req["desired"], px_d + draws[1], atol=1e-6)
    assert run.episode.metrics.converged
    # three new frames at most
    sent = _recording_fetch(monkeypatch, reject=10)
    with pytest.raises(PlanRefused):
        simulate_scene(scene, robot=robot, perturbation=Perturbation(noise_px=sigma))
    assert len(sent) == 4
    for kwargs, pert, code in (
        ({"closed_loop": False}, Perturbation(noise_px=sigma), None),
        ({}, Perturbation(), None),
        ({}, Perturbation(noise_px=sigma), "planning_failed"),
    ):
        sent = _recording_fetch(monkeypatch, reject=10, code=code or "degenerate_configuration")
        with pytest.raises(PlanRefused):
            simulate_scene(scene, robot=robot, perturbation=pert, **kwargs)
        assert len(sent) == 1


def test_an_in_process_refusal_is_plan_refused_with_the_contracts_code(robot):
    """Real refusals of the in-process planner (no fake): the field stopped after 30
    iterations without its rescue, and an occlusion whose influence is not positive."""
    from vsplan.control.robot.servoing import PlanRefused
    from vsplan.planner import InvalidInput, PlanningFailed

    scene = load_scene("mixed-1-004")
    with pytest.raises(PlanRefused) as info:
        simulate_scene(scene, robot=robot, plan_options={"max_iterations": 30, "rescue": False})
    refused = info.value
    assert (refused.code, refused.field) == ("planning_failed", None)
    assert refused.message == "no convergence within max_iterations=30"
    assert str(refused) == "planning_failed: no convergence within max_iterations=30"
    assert isinstance(refused.__cause__, PlanningFailed)
    assert refused.__cause__.reason == "max_iterations"
    bad = [dict(o, influence=-1.0) for o in scene["occlusions"]]
    with pytest.raises(PlanRefused) as info:
        simulate_scene(scene, robot=robot, plan_options={"occlusions": bad})
    refused = info.value
    assert (refused.code, refused.field) == ("invalid_input", "occlusions[0].influence")
    assert str(refused) == "invalid_input: occlusions[0].influence must be positive"
    assert isinstance(refused.__cause__, InvalidInput)


def test_a_believed_camera_beyond_the_planners_range_is_the_planners_invalid_input(robot):
    """A calibration error that takes the believed focal length beyond the planner's range
    is the planner's ``InvalidInput`` from the camera, raised before any plan is asked: not
    a refused plan, not a bad scene file."""
    from vsplan.control.robot.servoing import PlanRefused, SceneError
    from vsplan.planner import InvalidInput

    scene = load_scene("paper-like")
    scene["camera"] = dict(scene["camera"], fx=9.5e5, fy=9.5e5)
    with pytest.raises(InvalidInput) as info:
        simulate_scene(scene, robot=robot, perturbation=Perturbation(calibration_error=0.2))
    assert not isinstance(info.value, PlanRefused | SceneError)
    assert str(info.value).startswith("camera.fx = 1.14e+06 is beyond 1e+06 px")


def test_the_episode_plan_reads_the_planners_and_the_sdks_plan_alike():
    """``EpisodePlan`` of the planner's plan and of the SDK's plan decoded from its JSON:
    the same facts, the same reference trajectory."""
    from vsplan.client import Plan as SdkPlan
    from vsplan.control.laws.tracking_law import ReferenceTrajectory
    from vsplan.control.robot.servoing import EpisodePlan
    from vsplan.planner import plan as make_plan

    made = make_plan(request_of(load_scene("occlusion-3-013")))
    a, b = EpisodePlan.of_planner(made), EpisodePlan.of_sdk(SdkPlan.from_json(made.to_dict()))
    assert a.reference is made and isinstance(a, ReferenceTrajectory)
    assert a.plane == b.plane == tuple(made.reconstruction.plane)
    assert a.method == b.method == made.method
    assert a.planning_ms == b.planning_ms == made.diagnostics.planning_ms
    for name in ("times", "features", "camera_path"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert a.duration == b.duration == made.duration
    t = np.linspace(-0.5, a.duration + 0.5, 41)
    for name in ("s", "s_dot", "s_ddot", "rho_at"):
        np.testing.assert_array_equal(getattr(a, name)(t), getattr(made, name)(t))
        np.testing.assert_allclose(getattr(b, name)(t), getattr(made, name)(t), atol=1e-9)
