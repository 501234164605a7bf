"""Timing law (§4): sample times, C2 splines, and the Bernstein bounds used to prove them."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import CubicSpline

from vsplan.planner.timing_law import bernstein_bounds, sample_times, timing_law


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
