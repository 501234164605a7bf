"""The compiled potential field against its numpy reference (``tests/field_reference.py``).

The compiled walk (``planner/field_kernel.py``) and the reference apply the same rules with
the same kernel functions; their paths must agree bit for bit: every sample, pixel and depth
ratio, the iterations and the escapes, and the failures with their reasons.
"""

from __future__ import annotations

import dataclasses
import threading

import field_reference as ref
import numpy as np
import pytest

from vsplan.planner import potential_field as pf
from vsplan.planner.barriers import OcclusionConstraint, OcclusionGeometry
from vsplan.planner.camera import Camera, to_camera_frame
from vsplan.planner.cost_model import UNLIMITED, Budget
from vsplan.planner.errors import PlanningFailed, TooExpensive
from vsplan.planner.interaction_matrix import feature_jacobian, interaction_blocks
from vsplan.planner.parameterization import (
    right_jacobian,
    right_jacobian_inverse,
    rotation_from_utheta,
    skew,
    upsilon_from_pose,
)
from vsplan.planner.pipeline import field_settings
from vsplan.planner.potential_field import FieldSettings
from vsplan.planner.reconstruction_stage import accepted_reconstruction
from vsplan.planner.request import PlanRequest
from vsplan.scenes import load, names, planner_view
from vsplan.scenes.generator import generate

#: generated scenes (seed 1): occlusion-4 and occlusion-10 escape 5 and 11 times (their walks use
#: the repulsive mode), the others from every sixth scene
GENERATED = {
    f"{k}-{i}": (k, i)
    for k, idx in (("hard", (0, 6, 12, 18, 24)), ("occlusion", (0, 4, 6, 10, 18, 24)))
    for i in idx
}


def _problem(name: str):
    if name in GENERATED:
        kind, i = GENERATED[name]
        scene = planner_view(generate(i + 1, 1, kind)[i])
    else:
        scene = planner_view(load(name))
    req = PlanRequest.from_dict(scene)
    rec = accepted_reconstruction(req, UNLIMITED)
    return req, rec, upsilon_from_pose(rec.rotation, rec.translation)


def _outcome(fn, *args):
    try:
        return fn(*args)
    except PlanningFailed as exc:
        return exc


def _assert_same(a, b) -> None:
    if isinstance(a, PlanningFailed) or isinstance(b, PlanningFailed):
        assert isinstance(a, PlanningFailed) and isinstance(b, PlanningFailed), (a, b)
        assert a.details == b.details and a.message == b.message
        return
    for field in ("path", "features", "rho"):
        x, y = getattr(a, field), getattr(b, field)
        assert x.shape == y.shape and np.array_equal(x, y), field
    assert (a.iterations, a.escapes, a.margin, a.influences, a.warnings) == (
        b.iterations,
        b.escapes,
        b.margin,
        b.influences,
        b.warnings,
    )


@pytest.mark.parametrize("name", [*names(), *GENERATED])
def test_the_compiled_walk_is_the_reference_walk_bit_for_bit(name):
    req, rec, ups0 = _problem(name)
    s = field_settings(req)
    _assert_same(
        _outcome(ref.plan_camera_path, req.camera, rec.points, ups0, s),
        _outcome(pf.plan_camera_path, req.camera, rec.points, ups0, s),
    )


@pytest.mark.parametrize(
    "change",
    [
        {"escape": False},
        {"max_escapes": 1},
        {"stall_window": 8},
        {"step": 0.002},  # longer than the walk's first buffers: they grow
        {"visibility": False},
        {"margin": 120.0, "visibility_weight": 3.0},
        {"max_iterations": 50},
        {"seed": 7},
    ],
    ids=lambda c: ",".join(f"{k}={v}" for k, v in c.items()),
)
@pytest.mark.parametrize("name", ["paper-like", "occlusion-6"])
def test_the_compiled_walk_follows_every_setting_as_the_reference_does(name, change):
    req, rec, ups0 = _problem(name)
    s = dataclasses.replace(field_settings(req), **change)
    a = _outcome(ref.plan_camera_path, req.camera, rec.points, ups0, s)
    b = _outcome(pf.plan_camera_path, req.camera, rec.points, ups0, s)
    _assert_same(a, b)


def test_the_repulsive_escape_is_exercised_by_the_cases_above():
    # the bit-for-bit cases mean something for the repulsive mode only if one of them uses it
    req, rec, ups0 = _problem("occlusion-10")
    got = pf.plan_camera_path(req.camera, rec.points, ups0, field_settings(req))
    assert got.escapes >= 2  # Cartesian -> centered, then at least one repulsive motion


def test_the_sample_cap_and_the_budget_stop_the_compiled_walk():
    req, rec, ups0 = _problem("paper-like")
    s = dataclasses.replace(field_settings(req), max_samples=20)
    with pytest.raises(TooExpensive):
        pf.plan_camera_path(req.camera, rec.points, ups0, s)
    stop = threading.Event()
    stop.set()
    budget = Budget(None, stop)
    with pytest.raises(PlanningFailed) as exc:
        pf.plan_camera_path(req.camera, rec.points, ups0, field_settings(req, budget))
    assert exc.value.reason == "cancelled"


class _StopAtCheck(Budget):
    """A budget that cancels the plan at its ``n``-th check in the potential field."""

    def __init__(self, n: int) -> None:
        super().__init__(None, threading.Event())
        self.left = n

    def check(self, stage: str, **details: object) -> None:
        if stage == "potential field":
            self.left -= 1
            if self.left == 0:
                self.cancel.set()
        super().check(stage, **details)


@pytest.mark.parametrize("checks", [1, 3])
def test_the_walk_checks_its_budget_every_64_steps_from_inside(checks):
    req, rec, ups0 = _problem("paper-like")  # 434 steps: 6 checks
    with pytest.raises(PlanningFailed) as exc:
        pf.plan_camera_path(req.camera, rec.points, ups0, field_settings(req, _StopAtCheck(checks)))
    assert exc.value.reason == "cancelled" and "potential field" in exc.value.message
    assert exc.value.details["iterations"] == 64 * checks


@pytest.mark.parametrize("name", ["paper-like", "occlusion-3-013", "occlusion-6"])
def test_feasible_configurations_is_the_reference_test_of_every_sample(name):
    req, rec, ups0 = _problem(name)
    s = field_settings(req)
    rng = np.random.default_rng(3)
    configs = ups0[None, :] * rng.uniform(0, 1.2, (400, 1)) + rng.normal(0, 0.15, (400, 6))
    fld = ref.field_of(req.camera, rec.points, ups0, s)
    want = np.array([fld.feasible(fld.evaluate(u)) for u in configs])
    got = pf.feasible_configurations(req.camera, rec.points, ups0, s, configs)
    assert 0 < want.sum() < len(want)  # both outcomes are exercised
    np.testing.assert_array_equal(got, want)


# -- the compiled kernel functions against their matrix forms ------------------------------
def test_the_compiled_rotation_and_jacobians_are_their_matrix_forms():
    rng = np.random.default_rng(0)
    for w in [*rng.normal(0, 1.0, (50, 3)), np.array([1e-7, -2e-7, 3e-8]), np.zeros(3)]:
        W = skew(w)
        th = float(np.linalg.norm(w))
        if th > 1e-5:
            R = np.eye(3) + np.sin(th) / th * W + (1 - np.cos(th)) / th**2 * (W @ W)
            Jr = np.eye(3) - (1 - np.cos(th)) / th**2 * W + (th - np.sin(th)) / th**3 * (W @ W)
            c = 1 / th**2 - (1 + np.cos(th)) / (2 * th * np.sin(th))
            Ji = np.eye(3) + 0.5 * W + c * (W @ W)
        else:
            R = np.eye(3) + W + 0.5 * (W @ W)
            Jr = np.eye(3) - 0.5 * W + (W @ W) / 6
            Ji = np.eye(3) + 0.5 * W + (W @ W) / 12
        np.testing.assert_allclose(rotation_from_utheta(w), R, rtol=0, atol=1e-14)
        np.testing.assert_allclose(right_jacobian(w), Jr, rtol=0, atol=1e-14)
        np.testing.assert_allclose(right_jacobian_inverse(w), Ji, rtol=0, atol=1e-13)
        np.testing.assert_allclose(
            right_jacobian(w) @ right_jacobian_inverse(w), np.eye(3), atol=1e-12
        )


def test_the_compiled_transform_projection_and_jacobian_are_their_matrix_forms():
    rng = np.random.default_rng(1)
    cam = Camera(810.0, 790.0, 401.0, 299.0, 800, 600, skew=2.5)
    P = rng.uniform(-0.5, 0.5, (9, 3)) + [0, 0, 3]
    for _ in range(20):
        ups = rng.normal(0, 0.3, 6)
        R = rotation_from_utheta(ups[3:])
        Xc = to_camera_frame(P, R, ups[:3])
        np.testing.assert_allclose(Xc, (P - ups[:3]) @ R, rtol=1e-15, atol=1e-15)
        px, Z = cam.project(Xc)
        np.testing.assert_allclose(px, (Xc @ cam.K.T)[:, :2] / Xc[:, 2:], rtol=1e-14)
        np.testing.assert_array_equal(Z, Xc[:, 2])
        S, Q = interaction_blocks(cam, px, Z)
        J = feature_jacobian(cam, px, Z, ups)
        np.testing.assert_allclose(J[:, :3], S @ R.T, rtol=1e-14, atol=1e-12)
        np.testing.assert_allclose(J[:, 3:], Q @ right_jacobian(ups[3:]), rtol=1e-14, atol=1e-12)


# -- the numpy API at the compiled kernel's boundary ------------------------------------------
def test_the_api_checks_what_the_compiled_kernel_does_not():
    # regression: the compiled functions do not check their indices, so the API must: a
    # scalar ρ read past its end, a short ρ returned -inf rows, a (3,) point failed
    cam = Camera(800.0, 800.0, 320.0, 240.0, 640, 480)
    px = np.array([[100.0, 100.0], [200.0, 120.0], [300.0, 300.0], [400.0, 200.0]])
    S1, Q1 = interaction_blocks(cam, px, 2.0)
    S4, Q4 = interaction_blocks(cam, px, np.full(4, 2.0))
    np.testing.assert_array_equal(S1, S4)
    np.testing.assert_array_equal(Q1, Q4)
    with pytest.raises(ValueError):
        interaction_blocks(cam, px, np.ones(3))
    S0, _ = interaction_blocks(cam, px, np.array([1.0, 0.0, 1.0, 1.0]))
    assert S0[2, 0] == -np.inf  # numpy's division by zero, not an exception
    R = rotation_from_utheta(np.array([0.1, 0.2, 0.3]))
    one = to_camera_frame(np.array([0.1, 0.2, 1.0]), R, np.array([0.0, 0.1, -1.0]))
    many = to_camera_frame(np.array([[0.1, 0.2, 1.0]]), R, np.array([0.0, 0.1, -1.0]))
    assert one.shape == (3,)
    np.testing.assert_array_equal(one, many[0])
    geo = OcclusionGeometry([OcclusionConstraint(4, (0, 1, 2), 1.0)])
    with pytest.raises(ValueError):
        geo.distances(px)  # mark 4 of 4 marks
    with pytest.raises(ValueError):
        dataclasses.replace(FieldSettings(), max_samples=-1)


# -- the disk cache of the compiled code -----------------------------------------------------
def test_every_compiled_planner_function_is_cached_under_the_planners_stamp():
    # regression: numba keys a cached function on its own file only, so the compiled walk
    # kept a stale copy of the kernel's distance after barriers.py changed
    import importlib
    import pathlib

    from numba.core.registry import CPUDispatcher

    from vsplan.planner import jit

    here = pathlib.Path(jit.__file__).parent
    compiled = sorted(p.name for p in here.glob("*.py") if "@njit" in p.read_text())
    assert set(compiled) <= set(jit.COMPILED_MODULES), compiled
    seen = 0
    for name in jit.COMPILED_MODULES:
        module = importlib.import_module(f"vsplan.planner.{name[:-3]}")
        for obj in vars(module).values():
            if isinstance(obj, CPUDispatcher) and obj.__module__ == module.__name__:
                locator = obj._cache._impl._locator
                assert isinstance(locator, jit.InTreeLocator | jit.UserWideLocator), obj
                assert locator.get_source_stamp()[1] == jit.planner_stamp()
                seen += 1
    assert seen >= 20


def test_the_planners_stamp_changes_with_any_compiled_module(tmp_path, monkeypatch):
    from vsplan.planner import jit

    for name in jit.COMPILED_MODULES:
        (tmp_path / name).write_bytes((jit.HERE / name).read_bytes())
    monkeypatch.setattr(jit, "HERE", tmp_path)
    jit.planner_stamp.cache_clear()
    try:
        before = jit.planner_stamp()
        for name in ("barriers.py", "camera.py"):
            path = tmp_path / name
            path.write_bytes(path.read_bytes() + b"\n# changed\n")
            jit.planner_stamp.cache_clear()
            assert jit.planner_stamp() != before
            before = jit.planner_stamp()
    finally:
        jit.planner_stamp.cache_clear()


# -- why plans differ from the numpy planner's ------------------------------------------------
@pytest.mark.parametrize(
    ("name", "chaotic"), [("occlusion-10", True), ("occlusion-4", True), ("paper-like", False)]
)
def test_one_ulp_of_the_start_moves_a_walk_of_many_escapes_by_pixels(name, chaotic):
    # the compiled kernel's sums differ from numpy's (OpenBLAS) in the last bit; a walk
    # through the centered and repulsive modes amplifies that into a different path, a walk
    # of one escape does not (docs/performance.md)
    req, rec, ups0 = _problem(name)
    s = field_settings(req)
    a = pf.plan_camera_path(req.camera, rec.points, ups0, s)
    nudged = ups0.copy()
    nudged[0] = np.nextafter(nudged[0], np.inf)
    b = pf.plan_camera_path(req.camera, rec.points, nudged, s)
    m = min(len(a.features), len(b.features))
    moved = float(np.abs(a.features[:m] - b.features[:m]).max())
    if chaotic:
        assert a.escapes >= 5 and moved > 1.0
    else:
        assert a.escapes <= 1 and moved < 1e-9 and len(a.features) == len(b.features)
