"""The reference-trajectory protocol of the control laws: the planner's plan and the SDK's
plan (decoded from the planner's JSON) satisfy it and agree everywhere, and the tracking
law depends on neither the SDK nor the simulator."""

from __future__ import annotations

import ast
import functools
import os
import subprocess
import sys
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


#: The packages whose imports are checked, and what each may import of vsplan besides
#: itself (docs/architecture.md); a name is allowed when it is one of these or inside one.
ALLOW: dict[str, tuple[str, ...]] = {
    "vsplan.control.laws": ("vsplan.planner",),
    "vsplan.control.robot": ("vsplan.control.laws", "vsplan.planner"),
    "vsplan.control.experiments": (
        "vsplan.control.robot",
        "vsplan.control.laws",
        "vsplan.planner",
        "vsplan.scenes",
        "vsplan.client",
    ),
    "vsplan.planner": (),
    "vsplan.client": (),
    "vsplan.scenes": ("vsplan.planner",),
}
#: One module's allowance beyond its package's: (package, file in it) -> names.
ALLOW_MODULE: dict[tuple[str, str], tuple[str, ...]] = {
    ("vsplan.control.robot", "servoing.py"): ("vsplan.client",),  # plans from a service
}
#: Third-party packages a package never imports.
NEVER: dict[str, tuple[str, ...]] = {
    "vsplan.control.laws": ("pinocchio",),
    "vsplan.client": ("pinocchio", "casadi", "fastapi", "uvicorn", "pydantic"),
}
#: Names whose use is a dynamic import (which the static rules cannot follow).
DYNAMIC = ("import_module", "__import__")


@functools.cache
def _parsed(source: str) -> ast.Module:
    """The syntax tree of a module's source (parsed once per distinct source)."""
    return ast.parse(source)


def _folder(root: Path, package: str) -> Path:
    """The folder of ``vsplan.a.b`` under ``root`` (the top-level folders are ``vsplan``'s
    sub-packages): ``root/a/b``."""
    return root.joinpath(*package.split(".")[1:])


def _is_module(root: Path, name: str) -> bool:
    """``name`` (``vsplan....``) is a module or a package of the tree at ``root``."""
    path = _folder(root, name)
    return name.startswith("vsplan.") and (path.with_suffix(".py").is_file() or path.is_dir())


def _module_name(root: Path, path: Path) -> str:
    """``root/control/laws/x.py`` is ``vsplan.control.laws.x`` (``__init__.py``: the
    package)."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    return ".".join(["vsplan", *(parts[:-1] if parts[-1] == "__init__" else parts)])


def _imports(root: Path, path: Path) -> set[str]:
    """Every module name ``path`` imports (at any depth: lazy imports too), relative imports
    resolved against its package; ``from a import b`` is ``a.b`` when that is a module of
    the tree (``from vsplan import scenes``: ``vsplan.scenes``), else ``a``."""
    package = _module_name(root, path)
    if path.name != "__init__.py":
        package = package.rsplit(".", 1)[0]
    names = set()
    for node in ast.walk(_parsed(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join(up + ([base] if base else []))
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                if base.startswith("vsplan"):
                    names.add(sub if _is_module(root, sub) else base)
                else:
                    names.update((base, sub))
        elif isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
    return names


def _dynamic_imports(path: Path) -> list[str]:
    """The uses of ``importlib.import_module`` or ``__import__`` in ``path`` (a name, an
    attribute, or imported by name)."""
    found = []
    for node in ast.walk(_parsed(path.read_text())):
        if isinstance(node, ast.Name) and node.id in DYNAMIC:
            found.append(node.id)
        elif isinstance(node, ast.Attribute) and node.attr in DYNAMIC:
            found.append(node.attr)
        elif isinstance(node, ast.ImportFrom):
            found += [a.name for a in node.names if a.name in DYNAMIC]
    return found


def _within(name: str, *packages: str) -> bool:
    return any(name == p or name.startswith(p + ".") for p in packages)


def _modules(root: Path, package: str) -> list[Path]:
    """Every module of ``package`` under ``root``, its sub-packages' too."""
    return sorted(_folder(root, package).rglob("*.py"))


def import_violations(root: Path) -> list[str]:
    """Every import in the packages of :data:`ALLOW` under ``root`` that breaks a rule, as
    ``"file: name"``: a vsplan module neither of its package nor allowed to it, a
    third-party package of :data:`NEVER`, or a dynamic import."""
    out = []
    for package, allowed in ALLOW.items():
        for path in _modules(root, package):
            where = path.relative_to(root).as_posix()
            extra = ALLOW_MODULE.get((package, path.relative_to(_folder(root, package)).as_posix()))
            ok = (package, *allowed, *(extra or ()))
            for name in sorted(_imports(root, path)):
                vsplan_name = name == "vsplan" or name.startswith("vsplan.")
                if (vsplan_name and not _within(name, *ok)) or _within(
                    name, *NEVER.get(package, ())
                ):
                    out.append(f"{where}: {name}")
            out += [f"{where}: dynamic {d}" for d in _dynamic_imports(path)]
    return out


def test_every_package_imports_only_what_the_architecture_allows():
    assert import_violations(ROOT) == []


def test_the_import_rules_read_every_module():
    """Sub-packages included (``planner/scaled_reconstruction/``)."""
    seen = {p.relative_to(ROOT).as_posix() for pkg in ALLOW for p in _modules(ROOT, pkg)}
    assert {
        "control/laws/tracking_law.py",
        "control/laws/safety_filter.py",
        "control/robot/servoing.py",
        "control/robot/simulation.py",
        "control/experiments/evaluation.py",
        "planner/pipeline.py",
        "planner/scaled_reconstruction/homography.py",
        "client/plan.py",
        "scenes/generator.py",
    } <= seen
    assert _imports(ROOT, ROOT / "control/robot/servoing.py") >= {
        "vsplan.client",
        "vsplan.control.laws.tracking_law",
        "vsplan.control.robot.robot",
        "vsplan.planner",
    }


#: Each rule broken once: (file, the line added to it, the violation it must raise).
INJECTED = [
    (
        "control/laws/tracking_law.py",
        'import importlib\nimportlib.import_module("vsplan.client")',
        "dynamic import_module",
    ),
    (
        "control/laws/tracking_law.py",
        "from importlib import import_module",
        "dynamic import_module",
    ),
    ("control/laws/tracking_law.py", '__import__("vsplan.client")', "dynamic __import__"),
    ("control/laws/tracking_law.py", "from vsplan import scenes, server", "vsplan.scenes"),
    ("control/laws/tracking_law.py", "from vsplan import scenes, server", "vsplan.server"),
    ("control/laws/safety_filter.py", "from vsplan.control import cli", "vsplan.control.cli"),
    (
        "control/laws/safety_filter.py",
        "def f():\n    from vsplan.client import Plan",
        "vsplan.client",
    ),
    (
        "control/laws/__init__.py",
        "from ..robot import simulation",
        "vsplan.control.robot.simulation",
    ),
    ("control/laws/__init__.py", "import pinocchio", "pinocchio"),
    ("control/laws/__init__.py", "from vsplan import nothing_of_it", "vsplan"),
    ("control/robot/simulation.py", "from vsplan.client import Plan", "vsplan.client"),
    (
        "control/robot/servoing.py",
        "from vsplan.control.experiments import evaluation",
        "vsplan.control.experiments.evaluation",
    ),
    ("control/robot/robot.py", "from vsplan import scenes", "vsplan.scenes"),
    ("control/experiments/demo.py", "import vsplan.server.app", "vsplan.server.app"),
    ("control/experiments/figures.py", "from vsplan.control import cli", "vsplan.control.cli"),
    (
        "planner/scaled_reconstruction/homography.py",
        "from vsplan.client import Plan",
        "vsplan.client",
    ),
    ("planner/pipeline.py", "from vsplan import control", "vsplan.control"),
    ("client/plan.py", "from vsplan.planner import Plan", "vsplan.planner"),
    ("client/plan.py", "import fastapi", "fastapi"),
    (
        "scenes/generator.py",
        "from vsplan.control.robot import servoing",
        "vsplan.control.robot.servoing",
    ),
    ("scenes/__init__.py", "from vsplan import client", "vsplan.client"),
]


def _copy_tree(dest: Path) -> Path:
    """The modules of every vsplan package copied under ``dest/vsplan``."""
    for top in ("cli", "client", "control", "planner", "scenes", "server"):
        for path in sorted((ROOT / top).rglob("*.py")):
            target = dest / "vsplan" / path.relative_to(ROOT)
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(path.read_bytes())
    return dest / "vsplan"


@pytest.fixture(scope="module")
def tree_copy(tmp_path_factory):
    """A copy of the tree (its vsplan packages), which the rules find clean."""
    copy = _copy_tree(tmp_path_factory.mktemp("tree"))
    assert import_violations(copy) == []
    return copy


@pytest.mark.parametrize(("file", "line", "violation"), INJECTED)
def test_each_import_rule_catches_its_violation(tree_copy, file, line, violation):
    """The rules on a copy of the tree with one forbidden import added to one module."""
    target = tree_copy / file
    source = target.read_text()
    target.write_text(source + "\n" + line + "\n")
    try:
        assert f"{file}: {violation}" in import_violations(tree_copy)
    finally:
        target.write_text(source)


_LAWS_LOADED = """
import pkgutil, sys
import vsplan.control.laws as laws
for m in pkgutil.walk_packages(laws.__path__, "vsplan.control.laws."):
    __import__(m.name)
print(laws.__file__)
print([m for m in ("vsplan.client", "vsplan.control.robot", "vsplan.control.experiments",
                   "pinocchio") if m in sys.modules])
"""


def _laws_loaded(env: dict[str, str] | None = None) -> tuple[str, list[str]]:
    """(the laws' ``__init__.py``, what of the SDK, the simulator, the experiments and
    Pinocchio is in ``sys.modules``) after importing every module of the laws, in a fresh
    interpreter."""
    out = subprocess.run(
        [sys.executable, "-c", _LAWS_LOADED],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
        check=True,
    )
    where, loaded = out.stdout.strip().splitlines()
    return where, ast.literal_eval(loaded)


def test_importing_the_laws_loads_neither_the_sdk_nor_the_simulator():
    where, loaded = _laws_loaded()
    assert Path(where) == ROOT / "control" / "laws" / "__init__.py"
    assert loaded == []


def test_the_loaded_modules_check_catches_a_law_importing_the_simulator(tmp_path):
    copy = _copy_tree(tmp_path)
    law = copy / "control" / "laws" / "safety_filter.py"
    law.write_text(law.read_text() + "\nimport vsplan.control.robot.robot\n")
    env = os.environ | {"PYTHONPATH": str(tmp_path)}
    where, loaded = _laws_loaded(env)
    assert Path(where) == copy / "control" / "laws" / "__init__.py"  # the copy ran
    assert loaded == ["vsplan.control.robot", "pinocchio"]
