"""A plain (non-editable) install carries every sub-package and the shipped scenes."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    # build from a copy of the tracked tree, so that the build writes nothing into the source
    src = tmp_path_factory.mktemp("src")
    files = (
        subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True)
        .stdout.decode()
        .split("\0")
    )
    for rel in filter(None, files):
        if (ROOT / rel).is_file():
            (src / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / rel, src / rel)
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(out), str(src)],
        check=True,
        capture_output=True,
    )
    (whl,) = out.glob("vsplan-*.whl")
    return whl


def test_wheel_contains_the_namespace_sub_packages(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for must in (
        "vsplan/planner/pipeline.py",
        "vsplan/server/cli.py",
        "vsplan/cli/__init__.py",
        "vsplan/control/__init__.py",
        "vsplan/control/laws/tracking_law.py",
        "vsplan/control/robot/robot.py",
        "vsplan/control/experiments/evaluation.py",
        "vsplan/client/__init__.py",
        "vsplan/scenes/paper-like.json",
        "vsplan/server/static/viewer/index.html",
        "vsplan/server/static/viewer/viewer.js",
        "vsplan/server/static/viewer/viewer.css",
    ):
        assert must in names, must
    assert not any(n.startswith(("planner/", "server/", "control/", "tests/")) for n in names)
    # every module of every sub-package (a sub-package missing from pyproject's list of
    # packages would be left out of the wheel although the editable install imports it)
    for folder in ("planner", "server", "control", "client", "scenes", "cli"):
        for module in (ROOT / folder).rglob("*.py"):
            rel = module.relative_to(ROOT).as_posix()
            if "__pycache__" not in rel and not rel.startswith("client/build/"):
                assert f"vsplan/{rel}" in names, rel
    entry = [n for n in names if n.endswith("entry_points.txt")]
    text = zipfile.ZipFile(wheel).read(entry[0]).decode()
    assert "vsplan = vsplan.cli:main" in text


def test_installed_wheel_plans_a_scene(wheel, tmp_path):
    target = tmp_path / "site"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "--no-deps",
            "-q",
            "--target",
            str(target),
            str(wheel),
        ],
        check=True,
        capture_output=True,
    )
    code = (
        "import vsplan.planner.pipeline as m, vsplan.scenes as s; "
        "p = m.plan(s.planner_view(s.load('mixed-1-007'))); "
        "print(m.__file__); print(len(p.times))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        check=True,
        env={"PYTHONPATH": str(target)},
    )
    file, n = out.stdout.split()
    assert file.startswith(str(target)) and int(n) > 10


def test_the_type_checker_reads_every_sub_package_under_its_installed_name():
    """mypy reads the library as ``vsplan.*`` through ``.mypy_links/vsplan`` (pyproject's
    [tool.mypy]); a package folder without its link would go unchecked."""
    import tomllib

    config = tomllib.loads((ROOT / "pyproject.toml").read_text())
    mapping = config["tool"]["setuptools"]["package-dir"]
    links = ROOT / config["tool"]["mypy"]["mypy_path"] / "vsplan"
    assert {p.name for p in links.iterdir()} == {name.split(".")[1] for name in mapping}
    for name, folder in mapping.items():
        link = links / name.split(".")[1]
        assert link.is_symlink() and link.resolve() == (ROOT / folder).resolve(), name


IMPORT_PROBE = r"""
import gc, json, sys
from numba.core.registry import CPUDispatcher

def signatures():
    return {
        f"{d.py_func.__module__}.{d.py_func.__qualname__}": {str(s) for s in d.signatures}
        for d in gc.get_objects()
        if isinstance(d, CPUDispatcher) and d.py_func.__module__.startswith("vsplan.")
    }

import vsplan.planner.errors, vsplan.planner.request, vsplan.planner.camera
light = "vsplan.planner.pipeline" not in sys.modules
from vsplan.planner import plan
from vsplan.scenes import load, planner_view
before = signatures()
req = planner_view(load("paper-like"))
for extra in ({}, {"refine": True}, {"max_iterations": 5}, {"noise_px": 1.0}):
    plan(dict(req, **extra))
after = signatures()
new = {k: sorted(v - before.get(k, set())) for k, v in after.items() if v - before.get(k, set())}
print(json.dumps({"light": light, "loaded": sum(map(len, before.values())), "new": new}))
"""


def test_the_import_of_plan_loads_every_compiled_function_a_plan_calls():
    """In a fresh interpreter: importing the request's modules does not load the compiled
    code; ``from vsplan.planner import plan`` does, for every function and signature that
    a plan, a refine, a rescue and a plan with noise then call (none is loaded after)."""
    import json

    out = subprocess.run(
        [sys.executable, "-c", IMPORT_PROBE], capture_output=True, text=True, check=True
    )
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["light"], "importing errors/request/camera imported the pipeline"
    assert got["loaded"] >= 10
    assert got["new"] == {}
