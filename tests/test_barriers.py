"""The repulsive potentials V1, V2 (§3.5): properties the text requires, and FD gradients."""

from __future__ import annotations

import numpy as np
import pytest

from vsplan.planner.barriers import (
    OcclusionConstraint,
    OcclusionGeometry,
    barrier_profile,
    polygon_distance,
    visibility_potential,
)

from conftest import boundary_distance_brute

W, HGT = 640.0, 480.0


def test_profile_is_zero_outside_c1_at_the_edge_and_infinite_at_the_constraint():
    w = 40.0
    psi, dpsi = barrier_profile(np.array([40.0, 41.0, 100.0]), w)
    assert np.all(psi == 0) and np.all(dpsi == 0)
    psi, dpsi = barrier_profile(np.array([0.0, -1.0]), w)
    assert np.all(np.isinf(psi))
    # continuity of value and slope at δ = w, from inside
    psi, dpsi = barrier_profile(np.array([w - 1e-6]), w)
    assert psi[0] < 1e-10 and abs(dpsi[0]) < 1e-6
    # decreasing and unbounded as δ -> 0
    d = np.array([30.0, 10.0, 1.0, 1e-3])
    psi, dpsi = barrier_profile(d, w)
    assert np.all(np.diff(psi) > 0) and np.all(dpsi < 0) and psi[-1] > 1e5
    # derivative by finite differences
    for x in (0.5, 5.0, 20.0, 39.0):
        h = 1e-6
        fd = barrier_profile(np.array([x + h]), w)[0] - barrier_profile(np.array([x - h]), w)[0]
        assert barrier_profile(np.array([x]), w)[1][0] == pytest.approx(fd[0] / (2 * h), rel=1e-5)


def test_visibility_potential_zero_inside_acceptable_set():
    rng = np.random.default_rng(0)
    px = np.column_stack([rng.uniform(40, W - 40, 20), rng.uniform(40, HGT - 40, 20)])
    V, g = visibility_potential(px, W, HGT, 40.0)
    assert V == 0.0 and not np.any(g)


def test_visibility_gradient_matches_finite_differences():
    rng = np.random.default_rng(1)
    px = np.column_stack([rng.uniform(2, W - 2, 12), rng.uniform(2, HGT - 2, 12)])
    px[0] = [3.0, 200.0]
    px[1] = [630.0, 470.0]
    _check_visibility_gradient(px, 40.0)


def _check_visibility_gradient(px, margin):
    """dV1/ds against central finite differences, for a configuration where V1 acts."""
    V, g = visibility_potential(px, W, HGT, margin)
    assert V > 0
    h = 1e-6
    for j in range(len(px)):
        for k in range(2):
            e = np.zeros_like(px)
            e[j, k] = h
            fd = (
                visibility_potential(px + e, W, HGT, margin)[0]
                - visibility_potential(px - e, W, HGT, margin)[0]
            ) / (2 * h)
            assert g[j, k] == pytest.approx(fd, rel=1e-5, abs=1e-6)


@pytest.mark.parametrize(
    "p, inside",
    [
        ([50.0, 50.0], True),
        ([150.0, 40.0], False),
        ([-30.0, -30.0], False),
        ([99.0, 10.0], True),
        ([60.0, 140.0], False),
    ],
)
def test_polygon_distance_value_and_sign(p, inside):
    poly = np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 100.0], [20.0, 120.0]])
    d, _, _ = polygon_distance(np.array(p), poly)
    ref = boundary_distance_brute(np.array(p), poly)
    assert abs(abs(d) - ref) < 1e-2
    assert (d < 0) == inside


def test_polygon_distance_gradient_matches_finite_differences():
    rng = np.random.default_rng(2)
    poly = np.array([[0.0, 0.0], [100.0, 0.0], [110.0, 90.0], [10.0, 100.0]])
    for _ in range(20):
        p = rng.uniform(-60, 170, 2)
        d, gp, gpoly = polygon_distance(p, poly)
        h = 1e-6
        for k in range(2):
            e = np.zeros(2)
            e[k] = h
            fd = (polygon_distance(p + e, poly)[0] - polygon_distance(p - e, poly)[0]) / (2 * h)
            assert gp[k] == pytest.approx(fd, abs=1e-5)
        for i in range(4):
            for k in range(2):
                e = np.zeros_like(poly)
                e[i, k] = h
                fd = (polygon_distance(p, poly + e)[0] - polygon_distance(p, poly - e)[0]) / (2 * h)
                assert gpoly[i, k] == pytest.approx(fd, abs=1e-5)


def test_occlusion_potential_gradient_and_zone():
    px = np.array(
        [[0.0, 0.0], [100.0, 0.0], [100.0, 100.0], [0.0, 100.0], [125.0, 50.0], [50.0, 160.0]]
    )
    cons = [
        OcclusionConstraint(4, (0, 1, 2, 3), 10.0, influence=20.0, weight=2.0),
        OcclusionConstraint(5, (0, 1, 2, 3), 30.0, influence=40.0, weight=1.0),
    ]
    geo = OcclusionGeometry(cons)
    V, g, d = geo.potential(px, [c.influence for c in cons])
    np.testing.assert_allclose(d, [25.0, 60.0])
    assert V > 0 and np.any(g)
    h = 1e-6
    for j in range(len(px)):
        for k in range(2):
            e = np.zeros_like(px)
            e[j, k] = h
            fd = (
                geo.potential(px + e, [20.0, 40.0])[0] - geo.potential(px - e, [20.0, 40.0])[0]
            ) / (2 * h)
            assert g[j, k] == pytest.approx(fd, rel=1e-5, abs=1e-7)
    # outside every zone: V2 = 0
    V, g, _ = geo.potential(px, [10.0, 20.0])
    assert V == 0.0 and not np.any(g)
    # at ζ: infinite
    px2 = px.copy()
    px2[4] = [110.0, 50.0]
    assert np.isinf(geo.potential(px2, [20.0, 40.0])[0])


def test_batched_distances_equal_the_single_image_ones():
    rng = np.random.default_rng(3)
    cons = [OcclusionConstraint(4, (0, 1, 2, 3), 5.0), OcclusionConstraint(5, (3, 2, 1), 1.0)]
    geo = OcclusionGeometry(cons)
    batch = rng.uniform(0, 300, (50, 6, 2))
    single = np.array([geo.distances(b) for b in batch])
    np.testing.assert_allclose(geo.distances(batch), single, atol=1e-9)
    for b, row in zip(batch[:10], single[:10], strict=True):
        for c, d in zip(cons, row, strict=True):
            ref = boundary_distance_brute(b[c.point], b[list(c.polygon)], samples=5000)
            assert abs(abs(d) - ref) < 0.1


def test_visibility_gradient_with_per_mark_margins():
    """The planner narrows α per mark and image limit: (n, 4) margins."""
    rng = np.random.default_rng(4)
    px = np.column_stack([rng.uniform(2, W - 2, 8), rng.uniform(2, HGT - 2, 8)])
    px[0] = [5.0, 7.0]
    px[1] = [635.0, 300.0]
    _check_visibility_gradient(px, rng.uniform(5, 60, (8, 4)))
    # each mark's own margin decides whether it is in the zone
    one = np.array([[20.0, 240.0]])
    assert visibility_potential(one, W, HGT, np.array([[19.0, 40, 40, 40]]))[0] == 0.0
    assert visibility_potential(one, W, HGT, np.array([[21.0, 40, 40, 40]]))[0] > 0.0


def test_scalar_and_vector_profiles_agree():
    from vsplan.planner.barriers import _profile

    d = np.array([-1.0, 0.0, 1e-3, 3.0, 19.9, 20.0, 50.0])
    psi, dpsi = barrier_profile(d, 20.0)
    for x, p, dp in zip(d, psi, dpsi, strict=True):
        assert _profile(float(x), 20.0) == (p, dp)
