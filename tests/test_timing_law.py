"""Timing law (§4): sample times, C2 splines, the Bernstein bounds used to prove them, the
splines checked against the barriers between the samples (against dense brute-force
sampling and hand-computed distances), the zero-length plan's law, and the rest-to-rest
law brought within its limits (against hand-computed peaks)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import CubicSpline

from vsplan.planner.barriers import OcclusionConstraint
from vsplan.planner.camera import Camera
from vsplan.planner.errors import PlanningFailed
from vsplan.planner.timing_law import (
    OCCLUSION_CHECK_POINTS,
    FeasibleTiming,
    SplineBarriers,
    bernstein_bounds,
    check_splines,
    sample_times,
    stationary_timing,
    timing_law,
    within_limits,
)
from vsplan.planner.timing_spec import TimingLimits, TimingReport, TimingSpec

CAMERA = Camera(fx=500.0, fy=500.0, cx=320.0, cy=240.0, width=640.0, height=480.0)
#: The square of marks 1-4 (pixels), held still in every test image.
SQUARE = np.array([[300.0, 200.0], [340.0, 200.0], [340.0, 240.0], [300.0, 240.0]])
DENSE = 50001  # brute-force points over the whole law


def test_constant_steps_give_t_k_equal_k_T():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(50, 6))
    d *= 0.01 / np.linalg.norm(d, axis=1, keepdims=True)
    path = np.vstack([np.zeros(6), np.cumsum(d, axis=0)])
    np.testing.assert_allclose(sample_times(path, 0.01, 0.04), 0.04 * np.arange(51), atol=1e-12)


def test_a_short_step_lasts_proportionally_less():
    path = np.array([[0.0] * 6, [0.01, 0, 0, 0, 0, 0], [0.015, 0, 0, 0, 0, 0]])
    np.testing.assert_allclose(np.diff(sample_times(path, 0.01, 0.04)), [0.04, 0.02])


def test_bernstein_bounds_enclose_each_piece_and_are_tight_at_its_ends():
    rng = np.random.default_rng(1)
    t = np.cumsum(rng.uniform(0.01, 0.1, 30))
    y = rng.normal(size=(30, 3)) * 100
    sp = CubicSpline(t, y, bc_type="natural")
    lo, hi = bernstein_bounds(sp)
    assert lo.shape == hi.shape == (29, 3)
    for i in range(29):
        tt = np.linspace(t[i], t[i + 1], 400)
        v = sp(tt)
        assert np.all(v.min(axis=0) >= lo[i] - 1e-9) and np.all(v.max(axis=0) <= hi[i] + 1e-9)
        ends = sp(np.array([t[i], t[i + 1]]))
        assert np.all(lo[i] <= ends.min(axis=0) + 1e-9)
    # a monotone cubic piece: the hull is exactly the end values
    mono = CubicSpline([0.0, 1.0], [[0.0], [3.0]], bc_type="clamped")  # 9t² - 6t³
    lo, hi = bernstein_bounds(mono)
    assert lo[0, 0] == pytest.approx(0.0) and hi[0, 0] == pytest.approx(3.0)


def test_boundaries():
    t = np.linspace(0, 1, 6)
    f = np.random.default_rng(2).normal(size=(6, 2, 2))
    law = timing_law(t, f, np.ones((6, 2)), "clamped")
    np.testing.assert_allclose(law.features.derivative()(t[[0, -1]]), 0, atol=1e-12)
    law = timing_law(t, f, np.ones((6, 2)), "natural")
    np.testing.assert_allclose(law.features.derivative(2)(t[[0, -1]]), 0, atol=1e-9)
    with pytest.raises(ValueError):
        timing_law(t, f, np.ones((6, 2)), "periodic")


def _dense(law, marks: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The law's pixels (DENSE, marks, 2) at DENSE evenly spaced times, and the index of
    the interval (DENSE,) each time lies in."""
    tt = np.linspace(law.times[0], law.times[-1], DENSE)
    px = law.features(tt).reshape(DENSE, marks, 2)
    return tt, px, np.clip(np.searchsorted(law.times, tt, side="right") - 1, 0, len(law.times) - 2)


def _square_distance(p: np.ndarray) -> np.ndarray:
    """Distance (pixels) of points (..., 2) outside the axis-aligned SQUARE to it."""
    (x0, y0), (x1, y1) = SQUARE.min(axis=0), SQUARE.max(axis=0)
    dx = np.maximum(np.maximum(x0 - p[..., 0], p[..., 0] - x1), 0.0)
    dy = np.maximum(np.maximum(y0 - p[..., 1], p[..., 1] - y1), 0.0)
    return np.hypot(dx, dy)


def test_check_splines_flags_every_piece_that_leaves_the_image_between_samples():
    """Every sample inside the image, yet the natural spline overshoots the right limit on
    two pieces (found by dense brute-force sampling): both are flagged (the Bernstein hull
    is a proof), the piece that stays inside is not, and with V1 off nothing is."""
    t = np.arange(6.0)
    F = np.zeros((6, 1, 2))
    F[:, 0, 0] = [400.0, 630.0, 636.0, 636.0, 630.0, 400.0]
    F[:, 0, 1] = [100.0, 150.0, 200.0, 250.0, 300.0, 350.0]
    law = timing_law(t, F, np.ones((6, 1)), "natural")
    _, px, interval = _dense(law, 1)
    outside = (px[:, 0, 0] > CAMERA.width) | (px[:, 0, 0] < 0.0)
    crossing = np.zeros(5, dtype=bool)
    crossing[interval[outside]] = True
    assert np.all((F[..., 0] >= 0.0) & (F[..., 0] <= CAMERA.width))
    assert crossing.tolist() == [False, True, False, True, False]

    check = check_splines(CAMERA, law, F, SplineBarriers(visibility=True))
    assert check.bad.tolist() == crossing.tolist()
    assert check.min_border_px < 0.0  # the check points see the overshoot too
    assert check.min_border_px >= float(CAMERA.width - px[:, 0, 0].max()) - 1e-9
    assert check.min_occlusion_px == ()
    assert not check_splines(CAMERA, law, F, SplineBarriers(visibility=False)).bad.any()


def test_check_splines_flags_a_piece_that_cuts_into_an_occlusion_zone_between_samples():
    """Mark 0 passes above the square of marks 1-4: at every sample at least 25 px from it,
    but the spline between two samples comes within 9.3 px (brute force against the
    hand-computed distance to the square); with ζ = 15 px that piece, and only it, is
    flagged, and the smallest distance is measured at the check points."""
    t = np.arange(6.0)
    F = np.zeros((6, 5, 2))
    F[:, 0] = [[120, 120], [200, 150], [280, 185], [360, 185], [440, 150], [520, 120]]
    F[:, 1:] = SQUARE
    law = timing_law(t, F, np.ones((6, 5)), "natural")
    tt, px, interval = _dense(law, 5)
    d = _square_distance(px[:, 0])
    zeta = 15.0
    assert _square_distance(F[:, 0]).min() == pytest.approx(25.0)
    truly = np.array([d[interval == i].min() for i in range(5)])
    assert truly[2] < zeta - 5.0 and np.all(np.delete(truly, 2) > zeta + 5.0)

    occlusion = OcclusionConstraint(point=0, polygon=(1, 2, 3, 4), min_distance=zeta)
    check = check_splines(CAMERA, law, F, SplineBarriers(visibility=True, occlusions=(occlusion,)))
    assert check.bad.tolist() == [False, False, True, False, False]
    # the check points of piece 2, OCCLUSION_CHECK_POINTS - 1 inside it, miss the true
    # minimum by little; they never go below it
    sub = np.linspace(0.0, 1.0, OCCLUSION_CHECK_POINTS + 1)[1:-1]
    at_checks = _square_distance(law.features(2.0 + sub).reshape(-1, 5, 2)[:, 0]).min()
    (min_occ,) = check.min_occlusion_px
    assert min_occ == pytest.approx(at_checks, abs=1e-9)
    assert d.min() - 1e-9 <= min_occ <= d.min() + 0.5
    # V1: every mark far inside the image (mark 0 at least 120 px from a limit)
    assert check.min_border_px == pytest.approx(120.0)


def _spec(law: str = "rest_to_rest", limits: TimingLimits | None = None) -> TimingSpec:
    limits = limits or TimingLimits(
        d_star=0.5,
        max_speed=(0.25, 1.0),
        max_acceleration=(0.5, 2.0),
        max_image_speed=300.0,
        max_path_speed=1.0,
    )
    return TimingSpec(law=law, boundary="natural", step=0.01, frame_period=0.04, limits=limits)


def test_stationary_timing_holds_the_image_for_one_frame_period():
    """Two equal samples: times [0, T], splines constant, nothing inserted, no rate
    measured (the report has no peaks); a mark on the wrong side of ζ or outside the image
    is a ``spline_violation`` (no sample can be inserted)."""
    F = np.zeros((2, 5, 2))
    F[:, 0] = [250.0, 180.0]
    F[:, 1:] = SQUARE
    rho = np.full((2, 5), 1.3)
    path = np.zeros((2, 6))
    for law in ("rest_to_rest", "constant_speed"):
        spec = _spec(law)
        got = stationary_timing(CAMERA, path, F, rho, spec, SplineBarriers(visibility=True))
        np.testing.assert_array_equal(got.law.times, [0.0, 0.04])
        tt = np.linspace(-0.01, 0.05, 13)
        np.testing.assert_allclose(got.law.features(tt).reshape(-1, 5, 2), F[[0] * 13])
        np.testing.assert_allclose(got.law.rho(tt), 1.3)
        assert got.inserted_samples == 0 and got.min_occlusion_px == ()
        assert got.min_border_px == pytest.approx(180.0)  # mark 0: v = 180 px
        assert got.report.peaks is None and "peaks" not in got.report.to_dict()
        assert got.report.boundary == ("clamped" if law == "rest_to_rest" else "natural")
        assert (got.report.limits is None) == (law == "constant_speed")
    near = OcclusionConstraint(point=0, polygon=(1, 2, 3, 4), min_distance=60.0)  # d = 53.9
    barriers = SplineBarriers(visibility=True, occlusions=(near,))
    with pytest.raises(PlanningFailed) as info:
        stationary_timing(CAMERA, path, F, rho, _spec(), barriers)
    assert info.value.details["reason"] == "spline_violation"
    out = F.copy()
    out[:, 0] = [-5.0, 180.0]
    with pytest.raises(PlanningFailed):
        stationary_timing(CAMERA, path, out, rho, _spec(), SplineBarriers(visibility=True))
    stationary_timing(CAMERA, path, out, rho, _spec(), SplineBarriers(visibility=False))


def _one_move(duration: float) -> FeasibleTiming:
    """A clamped move of ``duration`` s: Υ from 0 to [0.2, 0, 0, 0, 0, 0] (no rotation) and
    one mark from (100, 100) to (160, 180) px (100 px).  Each piece is ``Δ (3τ² - 2τ³)``:
    its speed peaks at ``τ = 1/2`` at ``1.5 |Δ| / T``, its acceleration at the ends at
    ``6 |Δ| / T²``."""
    t = np.array([0.0, duration])
    path = np.array([np.zeros(6), [0.2, 0.0, 0.0, 0.0, 0.0, 0.0]])
    F = np.array([[[100.0, 100.0]], [[160.0, 180.0]]])
    rho = np.ones((2, 1))
    law = timing_law(t, F, rho, "clamped", path=path)
    report = TimingReport(law="rest_to_rest", boundary="clamped", limits=_spec().limits)
    return FeasibleTiming(
        path=path,
        features=F,
        rho=rho,
        law=law,
        min_border_px=100.0,
        min_occlusion_px=(),
        inserted_samples=0,
        report=report,
    )


def test_within_limits_measures_the_hand_computed_peaks():
    """T = 2 s, d* = 0.5 m: linear speed 0.5 * 1.5 * 0.2 / 2 = 0.075 m/s, acceleration
    0.5 * 6 * 0.2 / 4 = 0.15 m/s², image speed 1.5 * 100 / 2 = 75 px/s, path speed 0.15
    Υ/s, no rotation.  Within the limits: no stretch, the law unchanged."""
    timed = _one_move(2.0)
    got = within_limits(timed, _spec())
    peaks = got.report.peaks
    assert peaks is not None and got.report.stretch == 1.0
    assert peaks.speed == pytest.approx((0.075, 0.0), rel=1e-12, abs=1e-15)
    assert peaks.acceleration == pytest.approx((0.15, 0.0), rel=1e-12, abs=1e-15)
    assert peaks.image_speed == pytest.approx(75.0, rel=1e-12)
    assert peaks.path_speed == pytest.approx(0.15, rel=1e-12)
    assert got.law is timed.law
    assert list(got.report.to_dict()) == ["law", "boundary", "stretch", "limits", "peaks"]
    assert within_limits(timed, _spec("constant_speed")) is timed


def test_within_limits_stretches_to_the_tightest_limit():
    """With max_speed 0.05 m/s the linear speed (0.075) is 1.5x over -- the tightest ratio
    (acceleration sqrt(0.15 / 0.5) = 0.55, image 0.25, path 0.15): the law is slowed down
    by k = 1.5 (1 + 1e-9), speeds divided by k and accelerations by k², the curve kept."""
    tight = TimingLimits(
        d_star=0.5,
        max_speed=(0.05, 1.0),
        max_acceleration=(0.5, 2.0),
        max_image_speed=300.0,
        max_path_speed=1.0,
    )
    timed = _one_move(2.0)
    got = within_limits(timed, _spec(limits=tight))
    k = 1.5 * (1.0 + 1e-9)
    assert got.report.stretch == pytest.approx(k, rel=1e-12)
    assert got.law.duration == pytest.approx(2.0 * k, rel=1e-12)
    peaks = got.report.peaks
    assert peaks is not None
    assert peaks.speed[0] == pytest.approx(0.075 / k, rel=1e-12) and peaks.speed[0] < 0.05
    assert peaks.acceleration[0] == pytest.approx(0.15 / k**2, rel=1e-12)
    assert peaks.image_speed == pytest.approx(75.0 / k, rel=1e-12)
    assert peaks.path_speed == pytest.approx(0.15 / k, rel=1e-12)
    tau = np.linspace(0.0, 1.0, 11)
    np.testing.assert_allclose(
        got.law.features(tau * got.law.duration), timed.law.features(tau * 2.0), atol=1e-9
    )


@pytest.mark.parametrize("spacing", [(0.01, 1.0), (1e-3, 1.0), (1.0, 1e3), (1e-3, 1e3)])
@pytest.mark.parametrize("n", [2, 3, 4, 5, 9, 60, 500])
def test_the_not_a_knot_coefficients_are_scipys_cubic_spline(spacing, n):
    """The geometric path's spline (compiled Thomas algorithm for N >= 4) against scipy's
    pivoted banded solve, on knot spacings spread over up to six decades: every value and
    first two derivatives within 1e-11 of the curve's own size.  For N = 2 and 3 (scipy's
    own fit) also the line and the parabola through the points, independently of scipy."""
    from scipy.interpolate import CubicSpline, PPoly

    from vsplan.planner.timing_law import not_a_knot_coefficients

    rng = np.random.default_rng([n, int(spacing[0] * 1e3)])
    x = np.cumsum(np.exp(rng.uniform(np.log(spacing[0]), np.log(spacing[1]), n)))
    y = rng.normal(size=(n, 6)) * rng.uniform(0.1, 100.0, (1, 6))
    want = CubicSpline(x, y)
    c = not_a_knot_coefficients(x, y)
    assert c.shape == want.c.shape == (4, n - 1, 6)
    got = PPoly.construct_fast(c, x, True, 0)
    xx = np.concatenate([x, np.linspace(x[0], x[-1], 777)])
    for nu in range(3):
        w = want(xx, nu)
        np.testing.assert_allclose(got(xx, nu), w, rtol=0, atol=1e-11 * np.abs(w).max())
    if n == 2:  # the line through the two points (independent of scipy)
        np.testing.assert_allclose(c[:2], 0.0, atol=0)
        np.testing.assert_allclose(c[2, 0], (y[1] - y[0]) / (x[1] - x[0]), rtol=1e-14)
    if n == 3:  # the parabola through the three points
        for col in range(6):
            coef = np.polyfit(x - x[0], y[:, col], 2)
            np.testing.assert_allclose(
                got(x[0] + 0.3 * (x[2] - x[0]))[col],
                np.polyval(coef, 0.3 * (x[2] - x[0])),
                rtol=0,
                atol=1e-9 * np.abs(y[:, col]).max(),
            )


def test_the_compiled_piecewise_evaluation_takes_scipys_piece_at_every_point():
    """``_values_and_slopes`` against scipy's PPoly on a piecewise cubic that jumps at every
    break (random coefficients, not a spline), so that a wrong choice of piece shows: at
    the breaks, just beside them, between them and beyond both ends."""
    from scipy.interpolate import PPoly

    from vsplan.planner.timing_law import _values_and_slopes

    rng = np.random.default_rng(5)
    x = np.cumsum(rng.uniform(0.1, 2.0, 12))
    c = rng.normal(size=(4, 11, 3))
    pp = PPoly(c, x)
    s = np.concatenate(
        [
            x,
            np.nextafter(x, -np.inf),
            np.nextafter(x, np.inf),
            rng.uniform(x[0], x[-1], 50),
            [x[0] - 1.0, x[-1] + 1.0],
        ]
    )
    value, slope = np.empty((len(s), 3)), np.empty((len(s), 3))
    _values_and_slopes(c, x, s, value, slope)
    for out, nu in ((value, 0), (slope, 1)):
        w = pp(s, nu)
        np.testing.assert_allclose(out, w, rtol=1e-13, atol=1e-13 * np.abs(w).max())


@pytest.mark.parametrize("x", [[0.0, 1.0, 1.0, 2.0], [0.0, 2.0, 1.0, 3.0], [1.0]])
def test_a_spline_refuses_knots_that_do_not_increase(x):
    from vsplan.planner.timing_law import interpolating_spline, not_a_knot_coefficients

    y = np.arange(len(x), dtype=float)[:, None]
    with pytest.raises(ValueError, match="strictly increasing"):
        interpolating_spline(np.array(x), y, "natural")
    with pytest.raises(ValueError, match="strictly increasing"):
        not_a_knot_coefficients(np.array(x), y)


@pytest.mark.parametrize("boundary", ["natural", "clamped"])
@pytest.mark.parametrize("n", [2, 3, 4, 7, 60, 500])
def test_the_interpolating_spline_is_scipys_cubic_spline(boundary, n):
    from scipy.interpolate import CubicSpline

    from vsplan.planner.timing_law import interpolating_spline

    rng = np.random.default_rng(n)
    x = np.cumsum(rng.uniform(0.01, 1.0, n))
    y = rng.normal(size=(n, 3, 2)) * rng.uniform(0.1, 100.0, (1, 3, 2))
    want, got = CubicSpline(x, y, bc_type=boundary), interpolating_spline(x, y, boundary)
    assert got.c.shape == want.c.shape and got.extrapolate
    xx = np.linspace(x[0] - 0.2, x[-1] + 0.2, 777)
    for nu in range(4):
        scale = np.abs(y).max() / np.diff(x).min() ** nu  # the size of a nu-th derivative
        np.testing.assert_allclose(got(xx, nu), want(xx, nu), rtol=0, atol=1e-12 * scale)
