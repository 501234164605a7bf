"""The ``vsplan plan`` command: request file, scene files, exit codes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from vsplan.server.cli import main, request_from_scene

from conftest import SCENE_FILES, load_scene, request_of


def test_plan_request_file_prints_the_response(tmp_path, capsys):
    f = tmp_path / "req.json"
    f.write_text(json.dumps(request_of(load_scene("mixed-1-007"))))
    assert main(["plan", str(f)]) == 0
    body = json.loads(capsys.readouterr().out)
    assert body["status"] == "ok" and body["method"] == "potential_field"
    assert len(body["features"]) == len(body["times"]) == len(body["rho"])


def test_plan_error_prints_the_error_object_and_fails(tmp_path, capsys):
    req = request_of(load_scene("mixed-1-007"))
    req["desired"] = req["desired"][:4]
    f = tmp_path / "req.json"
    f.write_text(json.dumps(req))
    assert main(["plan", str(f)]) == 1
    body = json.loads(capsys.readouterr().out)
    assert body["code"] == "invalid_input" and body["field"] == "desired"


def test_plan_scenes_writes_one_file_each(tmp_path):
    files = [str(p) for p in SCENE_FILES[:3]]
    assert main(["plan", "--scene", *files, "--out", str(tmp_path / "out")]) == 0
    for p in SCENE_FILES[:3]:
        name = json.loads(p.read_text())["name"]
        body = json.loads((tmp_path / "out" / f"{name}.json").read_text())
        assert body["status"] == "ok"


def test_scene_request_reads_only_the_planner_fields():
    scene = load_scene("paper-like")
    req = request_from_scene(scene)
    assert set(req) == {"camera", "initial", "desired", "plane", "occlusions"}


def test_a_failing_scene_gives_a_non_zero_exit_and_an_error_file(tmp_path):
    scene = load_scene("mixed-1-000")
    scene["occlusions"][0]["min_distance"] = 400.0
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(scene))
    assert main(["plan", "--scene", str(bad), "--out", str(tmp_path)]) == 1
    body = json.loads((tmp_path / "mixed-1-000.json").read_text())
    assert body["code"] == "planning_failed" and body["reason"] == "infeasible_endpoint"


def test_console_script_version_and_help():
    exe = Path(sys.executable).with_name("vsplan")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "vsplan.server.cli"]
    out = subprocess.run([*cmd, "--version"], capture_output=True, text=True, check=True,
                         env=os.environ | {"PYTHONWARNINGS": "ignore"})
    assert out.stdout.startswith("vsplan ")
    out = subprocess.run([*cmd, "plan", "--help"], capture_output=True, text=True, check=True)
    assert "--scene" in out.stdout
