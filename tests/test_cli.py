"""The ``vsplan plan`` command: request file, scene files, exit codes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from vsplan.cli import main
from vsplan.server.cli import request_from_scene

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
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "vsplan.cli"]
    out = subprocess.run([*cmd, "--version"], capture_output=True, text=True, check=True,
                         env=os.environ | {"PYTHONWARNINGS": "ignore"})
    assert out.stdout.startswith("vsplan ")
    out = subprocess.run([*cmd, "plan", "--help"], capture_output=True, text=True, check=True)
    assert "--scene" in out.stdout


def test_missing_request_file_is_an_error_object(tmp_path, capsys):
    assert main(["plan", str(tmp_path / "nope.json")]) == 1
    body = json.loads(capsys.readouterr().out)
    assert body["code"] == "invalid_input" and "cannot read" in body["message"]


def test_bad_json_is_an_error_object(tmp_path, capsys):
    f = tmp_path / "bad.json"
    f.write_text("{not json")
    assert main(["plan", str(f)]) == 1
    assert "not valid JSON" in json.loads(capsys.readouterr().out)["message"]


def test_scene_names_cannot_escape_the_output_folder(tmp_path):
    """Regression (review): a scene named '../../escape' was written outside --out."""
    scene = load_scene("mixed-1-007")
    files = []
    for k, name in enumerate(["../../escape", "/abs/evil", "mixed-1-007"]):
        f = tmp_path / f"s{k}.json"
        f.write_text(json.dumps(dict(scene, name=name)))
        files.append(str(f))
    out = tmp_path / "a" / "b"
    assert main(["plan", "--scene", *files, "--out", str(out)]) == 0
    written = sorted(p.name for p in out.iterdir())
    assert written == ["escape.json", "evil.json", "mixed-1-007.json"]
    assert not (tmp_path / "escape.json").exists()


def test_duplicate_scene_names_do_not_overwrite(tmp_path):
    f = tmp_path / "s.json"
    f.write_text(json.dumps(load_scene("mixed-1-007")))
    assert main(["plan", "--scene", str(f), str(f), "--out", str(tmp_path / "o")]) == 0
    assert sorted(p.name for p in (tmp_path / "o").iterdir()) == ["mixed-1-007-2.json",
                                                                  "mixed-1-007.json"]


def test_unreadable_scene_does_not_abandon_the_batch(tmp_path):
    good = tmp_path / "good.json"
    good.write_text(json.dumps(load_scene("mixed-1-007")))
    broken = tmp_path / "broken.json"
    broken.write_text("[1, 2")
    out = tmp_path / "o"
    code = main(["plan", "--scene", str(tmp_path / "missing.json"), str(broken), str(good),
                 "--out", str(out)])
    assert code == 1
    assert json.loads((out / "missing.json").read_text())["code"] == "invalid_input"
    assert json.loads((out / "broken.json").read_text())["code"] == "invalid_input"
    assert json.loads((out / "mixed-1-007.json").read_text())["status"] == "ok"


def test_out_is_a_file(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["plan", "--scene", str(SCENE_FILES[0]), "--out", str(f)]) == 2
    assert "output folder" in capsys.readouterr().err
