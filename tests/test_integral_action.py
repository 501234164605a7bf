"""The tracker's integral action: the sum it keeps against closed forms, its anti-windup
rules, and what it buys on the UR5 -- the lag a wrong ``L̂`` leaves behind a proportional
law, judged against the distance of the plan from every image of the true target."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vsplan.control.experiments.evaluation import scene_seed
from vsplan.control.experiments.reference_consistency import reference_consistency
from vsplan.control.laws.safety_filter import SafetyFilter
from vsplan.control.laws.tracking_law import Gain, PlannedTracker
from vsplan.control.robot import ur5
from vsplan.control.robot.servoing import (
    Perturbation,
    SceneTruth,
    closed_loop_integral,
    fetch_plan,
    simulate_scene,
)
from vsplan.control.robot.simulation import SimulationSettings
from vsplan.planner.camera import Camera
from vsplan.planner.interaction_matrix import interaction_matrix

from conftest import load_scene, request_of, truth_of

LAM, KI, T = 4.0, 4.0, 0.04
#: A small constant task error ``L̂⁺ (s - s*)`` (m, rad: a pose error).
DELTA = np.array([2e-3, -1e-3, 1.5e-3, 4e-3, -3e-3, 2e-3])


@pytest.fixture(scope="module")
def setup():
    scene = load_scene("mixed-1-004")
    plan = fetch_plan(request_of(scene))
    return plan, Camera.from_dict(scene["camera"]), truth_of(scene).d_star


def _tracker(setup, **kw) -> PlannedTracker:
    plan, cam, d = setup
    return PlannedTracker(plan, cam, d, Gain(LAM), T, **kw)


def _offset(setup, t: float, delta: np.ndarray = DELTA) -> np.ndarray:
    """Features off ``s*(t)`` by ``L̂ delta``: the tracker's task error is then exactly
    ``delta`` (``L̂`` has full column rank)."""
    plan, cam, d = setup
    L = interaction_matrix(cam, plan.s(t), plan.rho_at(t), d)
    return plan.s(t) + (L @ delta).reshape(-1, 2)


def _papers_law(setup, t: float, s: np.ndarray) -> np.ndarray:
    """``-λ L̂⁺ (s - s*(t)) + L̂⁺ (s*(t + T) - s*(t)) / T``, written out here."""
    plan, cam, d = setup
    L_pinv = np.linalg.pinv(interaction_matrix(cam, plan.s(t), plan.rho_at(t), d))
    ff = (plan.s(t + T) - plan.s(t)) / T
    return -LAM * L_pinv @ (s - plan.s(t)).ravel() + L_pinv @ ff.ravel()


def test_without_integral_the_law_is_the_papers(setup):
    law = _tracker(setup)
    for k in range(5):
        t = k * T
        s = _offset(setup, t)
        np.testing.assert_allclose(law.twist(t, s), _papers_law(setup, t, s), rtol=1e-9, atol=1e-12)
    # with an integral gain but no error, the feed-forward alone
    law = _tracker(setup, integral=KI)
    for k in range(3):
        t = k * T
        np.testing.assert_allclose(
            law.twist(t, setup[0].s(t)), _papers_law(setup, t, setup[0].s(t)), rtol=1e-9, atol=1e-12
        )


def test_the_integral_sums_a_constant_error_frame_by_frame(setup):
    law, p_law = _tracker(setup, integral=KI), _tracker(setup)
    for k in range(12):
        t = k * T
        s = _offset(setup, t)
        assert np.max(np.linalg.norm(s - setup[0].s(t), axis=1)) < 10.0  # inside the band
        expected = p_law.twist(t, s) - KI * (k + 1) * T * DELTA
        np.testing.assert_allclose(law.twist(t, s), expected, rtol=1e-9, atol=1e-12)
        # asking again about the same frame does not add to the sum
        np.testing.assert_allclose(law.twist(t, s), expected, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(law.integral_twist, KI * 12 * T * DELTA, rtol=1e-9)


def test_frames_weigh_by_their_length(setup):
    """A frame missed (t = 0, then 3T): the second frame counts 3T, not T."""
    law = _tracker(setup, integral=KI)
    law.twist(0.0, _offset(setup, 0.0))
    law.twist(3 * T, _offset(setup, 3 * T))
    np.testing.assert_allclose(law.integral_twist, KI * 4 * T * DELTA, rtol=1e-9)


def test_a_held_frame_adds_nothing(setup):
    law, p_law = _tracker(setup, integral=KI), _tracker(setup)
    for k in range(3):
        law.twist(k * T, _offset(setup, k * T))
    law.hold_integral()  # frame 2 taken back: 2 frames summed
    np.testing.assert_allclose(law.integral_twist, KI * 2 * T * DELTA, rtol=1e-9)
    # asking again about the held frame does not grow it back
    law.twist(2 * T, _offset(setup, 2 * T))
    np.testing.assert_allclose(law.integral_twist, KI * 2 * T * DELTA, rtol=1e-9)
    t = 3 * T
    s = _offset(setup, t)
    np.testing.assert_allclose(
        law.twist(t, s), p_law.twist(t, s) - KI * 3 * T * DELTA, rtol=1e-9, atol=1e-12
    )


def test_a_held_frame_keeps_fading_after_the_plan(setup):
    plan = setup[0]
    law = _tracker(setup, integral=KI)
    t0 = plan.duration - 0.5 * T
    law.twist(t0, _offset(setup, t0))
    before = law.integral_twist.copy()
    law.twist(t0 + T, plan.s(t0 + T))
    law.hold_integral()
    np.testing.assert_allclose(law.integral_twist, before * math.exp(-0.5 * LAM * T), rtol=1e-12)


@pytest.mark.parametrize("offset_px, grows", [((6.0, 6.0), True), ((7.5, 7.5), False)])
def test_the_band_is_the_distance_of_each_mark(setup, offset_px, grows):
    """One mark off by (6, 6) px (8.5 px away: inside the 10 px band), or (7.5, 7.5) px
    (10.6 px: outside, though each coordinate is inside)."""
    plan = setup[0]
    law = _tracker(setup, integral=KI, integral_band_px=10.0)
    law.twist(0.0, _offset(setup, 0.0))
    summed = law.integral_twist.copy()
    s = plan.s(T).copy()
    s[2] += offset_px
    law.twist(T, s)
    if grows:
        assert not np.allclose(law.integral_twist, summed)
        assert not np.allclose(law.integral_twist, summed * math.exp(-0.5 * LAM * T))
    else:
        np.testing.assert_allclose(
            law.integral_twist, summed * math.exp(-0.5 * LAM * T), rtol=1e-12
        )


def test_outside_the_band_the_integral_fades(setup):
    law, p_law = _tracker(setup, integral=KI, integral_band_px=10.0), _tracker(setup)
    law.twist(0.0, _offset(setup, 0.0))  # one frame summed
    big = 400.0 * DELTA  # marks hundreds of pixels off their reference
    s = _offset(setup, T, big)
    assert np.max(np.linalg.norm(s - setup[0].s(T), axis=1)) > 10.0
    faded = KI * T * DELTA * math.exp(-0.5 * LAM * T)
    np.testing.assert_allclose(law.twist(T, s), p_law.twist(T, s) - faded, rtol=1e-9, atol=1e-12)


def test_the_integral_fades_after_the_plan(setup):
    plan = setup[0]
    law = _tracker(setup, integral=KI)
    t0 = plan.duration - 0.5 * T
    law.twist(t0, _offset(setup, t0))
    before = law.integral_twist.copy()
    t1 = t0 + T  # past the end: the reference holds the goal
    law.twist(t1, plan.s(t1))
    np.testing.assert_allclose(law.integral_twist, before * math.exp(-0.5 * LAM * T), rtol=1e-12)


def test_frames_out_of_order_and_bad_gains_are_refused(setup):
    law = _tracker(setup, integral=KI)
    law.twist(0.2, setup[0].s(0.2))
    with pytest.raises(ValueError, match="time order"):
        law.twist(0.1, setup[0].s(0.1))
    for bad in (-1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="integral"):
            _tracker(setup, integral=bad)
    with pytest.raises(ValueError, match="integral_band_px"):
        _tracker(setup, integral=KI, integral_band_px=-1.0)


class _Recorder:
    """A nominal controller with a fixed twist that counts ``hold_integral`` calls."""

    def __init__(self, plan, twist):
        self.plan, self._twist, self.holds = plan, twist, 0

    def reference(self, t):
        return self.plan.s(t)

    def twist(self, t, s, t_image=None):
        return self._twist

    def hold_integral(self):
        self.holds += 1


def test_the_filter_holds_the_integral_only_in_frames_it_changes(setup):
    plan, cam, d = setup
    s = plan.s(0.0)
    # toward the left border fast: the filter must change it; at rest: it must not
    for twist, changed in ((np.array([-5.0, 0, 0, 0, 0, 0]), True), (np.zeros(6), False)):
        nominal = _Recorder(plan, twist)
        out = SafetyFilter(nominal, cam, d, plan.rho_at).twist(0.0, s)
        assert (not np.allclose(out, twist)) is changed
        assert nominal.holds == int(changed)


def test_the_real_tracker_inside_the_filter_is_held(setup):
    """Three frames offset by ``L̂ δ``, then one the filter changes (every mark 1.5 px from
    the left border, the band wide enough for it to count): the tracker's integral keeps
    only the three frames before it."""
    plan, cam, d = setup
    law = _tracker(setup, integral=KI, integral_band_px=1e6)
    guarded = SafetyFilter(law, cam, d, plan.rho_at)
    for k in range(3):
        guarded.twist(k * T, _offset(setup, k * T))
    assert guarded.active_frames == 0
    np.testing.assert_allclose(law.integral_twist, KI * 3 * T * DELTA, rtol=1e-9)
    t = 3 * T
    s = plan.s(t).copy()
    s[:, 0] = 1.5  # every mark at the left border: only a move to the right is allowed
    out = guarded.twist(t, s)
    assert guarded.active_frames == 1
    assert not np.allclose(out, law.twist(t, s))
    np.testing.assert_allclose(law.integral_twist, KI * 3 * T * DELTA, rtol=1e-9)


def test_the_closed_loop_gain_has_a_double_pole():
    """``ë + λ ė + k_i e = 0`` with ``k_i = closed_loop_integral``: a double root (the
    discriminant vanishes) at ``-λ/2``."""
    for lam in (2.0, 4.0, 6.0):
        k = closed_loop_integral(Gain(lam))
        roots = np.roots([1.0, lam, k])
        np.testing.assert_allclose(roots, [-lam / 2, -lam / 2], atol=1e-6)


def test_integral_action_removes_the_lag_of_a_wrong_interaction_matrix():
    """occlusion-3-013, 0.5 px noise, 5 % calibration error (the evaluation's seed 3): the
    proportional law lags ~1.8 px behind the least-squares floor of the plan's distance from
    the true target's images (the pose a pseudo-inverse law approaches at rest); with the
    integral the tracking error sits on that floor."""
    scene = load_scene("occlusion-3-013")
    pert = Perturbation(0.5, 0.05, seed=scene_seed(3, "occlusion-3-013"))
    settings = SimulationSettings(converge_px=1.5)
    runs = {
        ki: simulate_scene(scene, robot=ur5(), perturbation=pert, settings=settings, integral=ki)
        for ki in (0.0, None)
    }
    truth = SceneTruth.from_scene(scene)
    plan = runs[None].plan
    floor = reference_consistency(
        truth.camera,
        truth.points,
        plan.features,
        truth.initial.rotation,
        truth.initial.translation,
        every=2,
        minimax_from_px=np.inf,
    ).lsq_px
    p_err = runs[0.0].episode.metrics.max_tracking_error_px
    pi_err = runs[None].episode.metrics.max_tracking_error_px
    assert p_err > floor + 1.0
    assert pi_err < floor + 0.5
    for run in runs.values():
        assert run.episode.metrics.converged and run.episode.metrics.min_border_px > 0
