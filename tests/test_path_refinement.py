"""The CasADi NLP: its symbolic model against the planner's numpy geometry, its derivatives
against finite differences, the smooth occlusion distance against the exact one, and the
refined and rescued plans of every scene against the ground truth."""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest

from vsplan.planner.barriers import polygon_distance
from vsplan.planner.errors import PlanningFailed
from vsplan.planner.image_trajectories import image_features
from vsplan.planner.path_refinement import (
    KNOTS,
    MIN_DEPTH,
    OCC_SHARPNESS,
    _orientations,
    _solver,
    densify,
    resample,
    smoothness_cost,
    soft_polygon_distance,
    solve_path,
)
from vsplan.planner.pipeline import plan
from vsplan.planner.request import PlanRequest

from conftest import SCENE_NAMES, assert_constraints_hold, load_scene, request_of, truth_of


def test_straight_evenly_spaced_line_costs_w_times_length_squared():
    rng = np.random.default_rng(0)
    a = rng.normal(size=6)
    knots = np.linspace(a, np.zeros(6), KNOTS + 2)
    length = np.linalg.norm(a)
    assert smoothness_cost(knots, 0.1) == pytest.approx(0.1 * length**2, rel=1e-12)
    bent = knots.copy()
    bent[KNOTS // 2] += 0.05
    assert smoothness_cost(bent, 0.1) > smoothness_cost(knots, 0.1)


def test_resample_is_even_by_arc_length_and_keeps_the_ends():
    path = np.array([[0, 0, 0, 0, 0, 0], [1, 0, 0, 0, 0, 0], [1, 2, 0, 0, 0, 0]], float)
    r = resample(path, 7)
    np.testing.assert_allclose(r[[0, -1]], path[[0, -1]])
    steps = np.linalg.norm(np.diff(r, axis=0), axis=1)
    assert np.sum(steps) == pytest.approx(3.0, abs=0.3)  # corner cut at most one step
    np.testing.assert_allclose(r[2], [1.0, 0, 0, 0, 0, 0], atol=1e-12)  # s = 1 exactly


def test_densify_passes_through_the_knots_with_small_steps():
    rng = np.random.default_rng(1)
    knots = np.cumsum(rng.normal(scale=0.05, size=(10, 6)), axis=0)
    dense = densify(knots, 0.01)
    for k in knots:
        assert np.min(np.linalg.norm(dense - k, axis=1)) < 1e-12
    assert np.linalg.norm(np.diff(dense, axis=0), axis=1).max() < 0.02


def _convex_polygon(rng, m):
    ang = np.sort(rng.uniform(0, 2 * np.pi, m))
    r = rng.uniform(40, 80)
    return np.column_stack([300 + r * np.cos(ang), 200 + r * np.sin(ang)])


@pytest.mark.parametrize("m", [3, 4, 6])
@pytest.mark.parametrize("reverse", [False, True])
def test_soft_distance_is_a_lower_bound_close_in_front_of_an_edge(m, reverse):
    rng = np.random.default_rng(m)
    checked = 0
    for _ in range(200):
        poly = _convex_polygon(rng, m)
        if reverse:
            poly = poly[::-1]
        p = rng.uniform([150, 50], [450, 350])
        exact, _, _ = polygon_distance(p, poly)
        soft, _ = soft_polygon_distance(p, poly)
        if exact <= 0:
            continue
        assert soft <= exact + 1e-9
        # in front of an edge (the nearest boundary point is inside an edge) the gap is at
        # most the soft maximum's log(m)/β
        for e in range(m):
            a, b = poly[e], poly[(e + 1) % m]
            t = np.dot(p - a, b - a) / np.dot(b - a, b - a)
            foot = a + t * (b - a)
            if 0.05 < t < 0.95 and abs(np.linalg.norm(p - foot) - exact) < 1e-9:
                assert soft >= exact - np.log(m) / OCC_SHARPNESS - 1e-9
                checked += 1
    assert checked > 10


def test_soft_distance_gradient_matches_finite_differences():
    rng = np.random.default_rng(7)
    poly = _convex_polygon(rng, 5)
    for p in rng.uniform([150, 50], [450, 350], size=(10, 2)):
        _, g = soft_polygon_distance(p, poly)
        h = 1e-5
        fd = [
            (soft_polygon_distance(p + h * e, poly)[0] - soft_polygon_distance(p - h * e, poly)[0])
            / (2 * h)
            for e in np.eye(2)
        ]
        np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-8)


@functools.cache
def _problem(name: str, skew: bool = False):
    """The NLP of a scene at its potential-field path: solver, parameters, start knots."""
    scene = load_scene(name)
    req = PlanRequest.from_dict(request_of(scene))
    p = plan(req)
    P = p.reconstruction.points
    occ = req.occlusions
    structure = tuple((c.point, *c.polygon) for c in occ)
    solver, _ = _solver(len(P), KNOTS, structure, 300, 1e-6)
    knots = resample(p.camera_path, KNOTS + 2)
    rng = np.random.default_rng(3)
    margins = rng.uniform(1, 10, size=(len(P), 4))
    zeta = np.array([c.min_distance for c in occ])
    orient = _orientations(req.camera, P, knots[[0, -1]], occ, KNOTS)
    cam = dataclasses.replace(req.camera, skew=7.5) if skew else req.camera
    params = solver.pack(cam, P, margins, knots[[0, -1]], zeta, orient, 0.1, 0.05)
    return req, cam, P, solver, knots, margins, zeta, orient, params


@pytest.mark.parametrize(
    "name, skew", [("paper-like", False), ("mixed-1-004", False), ("paper-like", True)]
)
def test_nlp_constraints_are_the_planners_geometry(name, skew):
    """Border, depth and occlusion rows at each knot, recomputed with the planner's numpy
    projection (an independent implementation of the same formulas), also with skew."""
    req, cam, P, solver, knots, margins, zeta, orient, params = _problem(name, skew)
    g = np.asarray(solver.g_fn(knots[1:-1].ravel(), params)).ravel()
    n, K = len(P), len(req.occlusions)
    rows = solver.rows_per_knot
    for k in (0, KNOTS // 3, KNOTS - 1):
        px, rho = image_features(cam, P, knots[k + 1])
        gk = g[k * rows : (k + 1) * rows]
        clear = np.column_stack([px[:, 0], cam.width - px[:, 0], px[:, 1], cam.height - px[:, 1]])
        want = (clear - margins).T * rho  # rows are (clearance - m) Z, limit by limit
        np.testing.assert_allclose(gk[: 4 * n], want.ravel(), rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(gk[4 * n : 5 * n], rho - MIN_DEPTH, atol=1e-12)
        for q, c in enumerate(req.occlusions):
            # the orientation is the soft distance's own default (from the polygon's area)
            soft, _ = soft_polygon_distance(px[c.point], px[list(c.polygon)])
            assert gk[5 * n + q] == pytest.approx(soft - zeta[q], abs=1e-9)
        assert K == rows - 5 * n
    steps = g[KNOTS * rows :]
    d = np.sum(np.diff(knots, axis=0) ** 2, axis=1) - 0.05**2
    np.testing.assert_allclose(steps, d, atol=1e-12)


def _random_point(solver, knots, seed):
    """Knots near the scene's path and positive multipliers of every row."""
    rng = np.random.default_rng(seed)
    x0 = knots[1:-1].ravel() + rng.normal(scale=1e-3, size=6 * KNOTS)
    lam_g = rng.uniform(0.1, 2.0, size=solver.lbg.shape[0])
    return x0, 0.7, lam_g


def _full(m) -> np.ndarray:
    return np.asarray(m.full() if hasattr(m, "full") else m, dtype=float)


def test_nlp_derivatives_match_finite_differences():
    """The gradient, Jacobian and Hessian that IPOPT is given (assembled from one knot's)
    against central differences of the cost, of the rows and of the Lagrangian's gradient."""
    req, cam, P, solver, knots, *_, params = _problem("paper-like")
    x0, lam_f, lam_g = _random_point(solver, knots, 4)
    _, grad = solver.grad_fn(x0, params)
    _, jac = solver.jac_fn(x0, params)
    G, J = _full(grad).ravel(), _full(jac)
    H = _full(solver.hess_fn(x0, params, lam_f, lam_g))
    H = H + np.triu(H, 1).T  # the upper triangle is what IPOPT reads

    def lagrangian_gradient(x):
        _, gr = solver.grad_fn(x, params)
        _, jc = solver.jac_fn(x, params)
        return lam_f * _full(gr).ravel() + _full(jc).T @ lam_g

    h = 1e-6
    for i in np.random.default_rng(5).choice(6 * KNOTS, 12, replace=False):
        e = np.zeros(6 * KNOTS)
        e[i] = h
        fd_g = (_full(solver.g_fn(x0 + e, params)) - _full(solver.g_fn(x0 - e, params))).ravel()
        np.testing.assert_allclose(J[:, i], fd_g / (2 * h), rtol=1e-5, atol=1e-5)
        fd_f = (float(solver.f_fn(x0 + e, params)) - float(solver.f_fn(x0 - e, params))) / (2 * h)
        assert G[i] == pytest.approx(fd_f, rel=1e-5, abs=1e-6)
        fd_h = (lagrangian_gradient(x0 + e) - lagrangian_gradient(x0 - e)) / (2 * h)
        np.testing.assert_allclose(H[:, i], fd_h, rtol=1e-5, atol=1e-4 * np.abs(H).max())


@pytest.mark.parametrize(
    "name, skew", [("paper-like", False), ("mixed-1-004", False), ("paper-like", True)]
)
def test_nlp_equals_the_written_out_problem(name, skew):
    """Values, gradient, Jacobian and Hessian of the Lagrangian of the assembled NLP against
    CasADi's own differentiation of the problem written out as one expression
    (tests/refinement_reference.py), entry by entry, sparsity included."""
    from refinement_reference import derivatives, written_out

    req, cam, P, solver, knots, *_, params = _problem(name, skew)
    ref = derivatives(written_out(len(P), KNOTS, solver.structure))
    x0, lam_f, lam_g = _random_point(solver, knots, 6)
    f_r, g_r, grad_r, jac_r, hess_r = (_full(a) for a in ref(x0, params, lam_f, lam_g))
    f, g = float(solver.f_fn(x0, params)), _full(solver.g_fn(x0, params))
    _, grad = solver.grad_fn(x0, params)
    g_j, jac = solver.jac_fn(x0, params)
    hess = _full(solver.hess_fn(x0, params, lam_f, lam_g))
    assert f == pytest.approx(f_r.item(), rel=1e-12)
    scale = np.abs(g_r).max()
    np.testing.assert_allclose(g, g_r, rtol=1e-11, atol=1e-11 * scale)
    np.testing.assert_allclose(_full(g_j), g_r, rtol=1e-11, atol=1e-11 * scale)
    np.testing.assert_allclose(_full(grad), grad_r, rtol=1e-11, atol=1e-11)
    np.testing.assert_allclose(_full(jac), jac_r, rtol=1e-9, atol=1e-10 * np.abs(jac_r).max())
    np.testing.assert_allclose(hess, hess_r, rtol=1e-9, atol=1e-10 * np.abs(hess_r).max())
    assert np.all(np.tril(hess, -1) == 0)  # the upper triangle only, as IPOPT reads it


def test_ipopt_is_given_the_assembled_derivatives():
    """The solver's Hessian, Jacobian and gradient are the assembled functions, not ones
    CasADi would generate by differentiating the whole problem."""
    *_, solver, _knots, _m, _z, _o, _p = _problem("paper-like")
    for internal, ours in (
        ("nlp_hess_l", solver.hess_fn),
        ("nlp_jac_g", solver.jac_fn),
        ("nlp_grad_f", solver.grad_fn),
    ):
        assert solver.solver.get_function(internal).name() == ours.name()


@pytest.mark.parametrize("name", ["paper-like", "occlusion-3-013"])
def test_solutions_equal_the_written_out_problems(name):
    """IPOPT on the assembled NLP and on the written-out one (CasADi's derivatives), same
    options, from the same start: the same status, iterations and knots."""
    from refinement_reference import reference_solver, written_out

    from vsplan.planner.path_refinement import (
        RefinementSettings,
        _knot_margins,
        _knot_thresholds,
        ipopt_options,
    )
    from vsplan.planner.pipeline import field_settings

    req, cam, P, solver, knots, _, _, orient, _ = _problem(name)
    path = plan(req).camera_path  # the refine of the scene, as solve_path poses it
    margins = _knot_margins(cam, P, path, field_settings(req), RefinementSettings())
    zeta = _knot_thresholds(cam, P, path, req.occlusions, RefinementSettings())
    h_max = 2.0 * np.sum(np.linalg.norm(np.diff(knots, axis=0), axis=1)) / (KNOTS + 1)
    params = solver.pack(cam, P, margins, knots[[0, -1]], zeta, orient, 0.1, h_max)
    ref = reference_solver(written_out(len(P), KNOTS, solver.structure), ipopt_options(300, 1e-6))
    x0 = knots[1:-1].ravel()
    ours_x, status, iters, _ = solver.solve(x0, params)
    got = ref(x0=x0, p=params, lbg=solver.lbg, ubg=solver.ubg)
    assert status == ref.stats()["return_status"] and status == "Solve_Succeeded"
    assert iters == ref.stats()["iter_count"]
    np.testing.assert_allclose(ours_x, _full(got["x"]).ravel(), atol=1e-8)


def test_the_solver_is_built_once_per_shape():
    scene = load_scene("mixed-1-004")
    req = PlanRequest.from_dict(request_of(scene))
    P = plan(req).reconstruction.points
    line = np.stack([plan(req).camera_path[0], np.zeros(6)])
    margins = np.full((len(P), 4), 5.0)
    # a polygon order no other test uses: a shape of its own
    (c,) = req.occlusions
    occ = (dataclasses.replace(c, polygon=c.polygon[1:] + c.polygon[:1]),)
    zeta = np.array([c.min_distance + 1])
    first = solve_path(req.camera, P, line, margins, occ, zeta)
    again = solve_path(req.camera, P, line, margins, occ, zeta)
    assert first.build_ms > 0.0 and again.build_ms == 0.0 and again.success


@functools.cache
def _planned(name: str, **options):
    return plan(request_of(load_scene(name), **options))


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_refine_lowers_the_cost_where_a_barrier_bends_the_path(name):
    scene = load_scene(name)
    base = _planned(name)
    p = _planned(name, refine=True)
    r = p.diagnostics.refinement
    assert r.kind == "refine" and r.solve.success
    straight = smoothness_cost(np.linspace(base.camera_path[0], np.zeros(6), KNOTS + 2), 0.1)
    bent = r.solve.cost_before > straight * (1 + 1e-6)
    if bent:
        assert p.method == "refined" and r.accepted
        assert r.solve.cost_after < r.solve.cost_before
    else:  # already the straight, evenly spaced line: nothing to lower
        assert p.method == "potential_field" and not r.accepted
    assert_constraints_hold(p, scene, factor=4)
    _assert_true_projections(p, scene)


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_rescue_plans_every_scene_when_the_field_runs_out(name):
    scene = load_scene(name)
    p = _planned(name, max_iterations=5)
    assert p.method == "rescued" and p.diagnostics.refinement.accepted
    assert any("rescue" in w for w in p.warnings)
    assert_constraints_hold(p, scene, factor=4)
    _assert_true_projections(p, scene)
    np.testing.assert_allclose(
        p.features[[0, -1]], np.array([scene["initial"], scene["desired"]]), atol=1e-9
    )


def _assert_true_projections(p, scene):
    """Every sample is the image of the true marks from its configuration (to the scene
    file's precision), so the NLP's path is a real camera path."""
    tr = truth_of(scene)
    worst = max(
        float(np.abs(f - tr.project(*tr.pose_of(u))[0]).max())
        for u, f in zip(p.camera_path[1:-1], p.features[1:-1], strict=True)
    )
    assert worst < 5e-3


def test_the_json_says_how_the_path_was_planned():
    d = _planned("mixed-1-007", max_iterations=5).to_dict()
    assert d["method"] == "rescued" and d["diagnostics"]["refinement"]["kind"] == "rescue"
    d = plan(request_of(load_scene("mixed-1-007"))).to_dict()
    assert d["method"] == "potential_field" and d["diagnostics"]["refinement"] is None


def test_rescue_off_keeps_the_failure():
    with pytest.raises(PlanningFailed) as info:
        plan(request_of(load_scene("mixed-1-007"), max_iterations=5, rescue=False))
    assert info.value.reason == "max_iterations" and "rescue" not in info.value.details


def test_a_failed_rescue_reports_both_failures(monkeypatch):
    from vsplan.planner import pipeline
    from vsplan.planner.path_refinement import PathOutcome, Refinement

    def failing(camera, points, start, settings, **kw):
        ref = Refinement(
            resample(start, KNOTS + 2), False, "Infeasible_Problem_Detected", 7, 1.0, 1.0, 5.0, 0.0
        )
        return PathOutcome(None, ref, "the solver did not converge (Infeasible)")

    monkeypatch.setattr(pipeline, "optimize_camera_path", failing)
    with pytest.raises(PlanningFailed) as info:
        plan(request_of(load_scene("mixed-1-007"), max_iterations=5))
    err = info.value
    assert err.reason == "max_iterations" and "rescue NLP failed" in err.message
    assert err.details["rescue"]["status"] == "Infeasible_Problem_Detected"
    assert err.details["iterations"] == 5


def test_a_local_minimum_is_rescued(monkeypatch):
    from vsplan.planner import pipeline

    def stuck(*args, **kw):
        raise PlanningFailed("stuck", reason="local_minimum", iterations=123, escapes=12)

    monkeypatch.setattr(pipeline, "plan_camera_path", stuck)
    scene = load_scene("paper-like")
    p = plan(request_of(scene))
    assert p.method == "rescued" and p.diagnostics.iterations == 123
    assert p.diagnostics.escapes == 12
    assert_constraints_hold(p, scene, factor=4)


def test_the_time_budget_covers_the_nlp(monkeypatch):
    """The field gives up at once; the rescue (about 0.35 s, more if its solver is built)
    then exceeds a 0.1 s budget: a timeout, not a late plan."""
    from vsplan.planner import pipeline

    def gives_up(*args, **kw):
        raise PlanningFailed("no", reason="max_iterations", iterations=1, escapes=0)

    monkeypatch.setattr(pipeline, "plan_camera_path", gives_up)
    with pytest.raises(PlanningFailed) as info:
        plan(request_of(load_scene("paper-like")), timeout=0.1)
    assert info.value.reason == "timeout" and "NLP" in info.value.message
