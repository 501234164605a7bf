"""The reference-trajectory protocol of the control laws: the planner's plan and the SDK's
plan (decoded from the planner's JSON) satisfy it and agree everywhere, and the tracking
law depends on neither the SDK nor the simulator."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

from vsplan.client import Plan as SdkPlan
from vsplan.control.laws.tracking_law import Gain, PlannedTracker, ReferenceTrajectory
from vsplan.planner import plan
from vsplan.planner.camera import Camera

from conftest import load_scene, request_of, truth_of

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module", params=["paper-like", "mixed-1-004", "occlusion-3-013"])
def plans(request):
    scene = load_scene(request.param)
    p = plan(request_of(scene))
    return scene, p, SdkPlan.from_json(p.to_dict())


def test_both_plans_satisfy_the_protocol(plans):
    _, p, q = plans
    assert isinstance(p, ReferenceTrajectory) and isinstance(q, ReferenceTrajectory)


def test_both_plans_agree_inside_and_outside_the_plan(plans):
    _, p, q = plans
    T = p.duration
    assert q.duration == T
    t = np.concatenate([np.linspace(-1.0, T + 1.0, 301), p.times])
    for name in ("s", "s_dot", "s_ddot", "rho_at"):
        a, b = getattr(p, name)(t), getattr(q, name)(t)
        assert a.shape == b.shape
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-9, err_msg=name)
    # at the samples the reference is the planned features; outside it holds the ends
    np.testing.assert_allclose(p.s(p.times), p.features, atol=1e-9)
    np.testing.assert_allclose(p.s(-1.0), p.features[0], atol=1e-9)
    np.testing.assert_allclose(p.s(T + 1.0), p.features[-1], atol=1e-9)
    for name in ("s_dot", "s_ddot"):
        assert not getattr(p, name)(T + 0.5).any() and not getattr(p, name)(-0.5).any()


def test_the_derivatives_are_those_of_s(plans):
    """Central differences of ``s`` and ``s_dot`` inside one spline interval."""
    _, p, _ = plans
    k = len(p.times) // 2
    t = 0.5 * (p.times[k] + p.times[k + 1])
    h = 1e-4 * (p.times[k + 1] - p.times[k])
    np.testing.assert_allclose(
        p.s_dot(t), (p.s(t + h) - p.s(t - h)) / (2 * h), rtol=1e-5, atol=1e-6
    )
    np.testing.assert_allclose(
        p.s_ddot(t), (p.s_dot(t + h) - p.s_dot(t - h)) / (2 * h), rtol=1e-4, atol=1e-4
    )


def test_the_tracker_follows_the_planners_plan_without_the_sdk(plans):
    scene, p, q = plans
    cam = Camera.from_dict(scene["camera"])
    d = truth_of(scene).d_star
    a, b = PlannedTracker(p, cam, d, Gain(4.0)), PlannedTracker(q, cam, d, Gain(4.0))
    rng = np.random.default_rng(7)
    for t in np.linspace(0.0, p.duration, 7):
        s = p.s(t) + rng.normal(0.0, 1.0, p.s(t).shape)
        np.testing.assert_allclose(a.twist(t, s), b.twist(t, s), rtol=1e-9, atol=1e-12)


def _package(path: Path) -> str:
    """The package a module file belongs to: ``control/laws/x.py`` is in
    ``vsplan.control.laws`` (the top-level folders are ``vsplan``'s sub-packages)."""
    return ".".join(["vsplan", *path.relative_to(ROOT).parent.parts])


def _imports(path: Path) -> set[str]:
    """Every module name ``path`` imports, relative imports resolved against its package;
    ``from a import b`` counts as ``a`` and ``a.b`` (``b`` may be a module)."""
    package = _package(path).split(".")
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package[: len(package) - (node.level - 1)]
                base = ".".join(up + ([base] if base else []))
            names.add(base)
            names.update(f"{base}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
    return names


def _within(name: str, *packages: str) -> bool:
    return any(name == p or name.startswith(p + ".") for p in packages)


def test_the_control_laws_import_neither_the_sdk_nor_the_simulator():
    laws = sorted((ROOT / "control" / "laws").glob("*.py"))
    assert {p.name for p in laws} >= {"__init__.py", "tracking_law.py", "safety_filter.py"}
    for law in laws:
        for n in _imports(law):
            assert not _within(n, "vsplan.client"), (law, n)
            assert not _within(
                n, "vsplan.control.robot", "vsplan.control.experiments", "pinocchio"
            ), (law, n)


def test_the_simulated_robot_imports_no_experiment():
    robot = sorted((ROOT / "control" / "robot").glob("*.py"))
    assert {p.name for p in robot} >= {"__init__.py", "simulation.py", "servoing.py"}
    for path in robot:
        for n in _imports(path):
            assert not _within(
                n, "vsplan.control.experiments", "vsplan.control.cli", "vsplan.server"
            ), (path, n)


def test_the_planner_imports_no_other_vsplan_package():
    for path in sorted((ROOT / "planner").glob("*.py")):
        for n in _imports(path):
            assert not _within(n, "vsplan") or _within(n, "vsplan.planner"), (path, n)
