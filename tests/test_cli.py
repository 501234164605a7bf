"""The ``vsplan plan`` command: request file, scene files, exit codes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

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
    out = subprocess.run(
        [*cmd, "--version"],
        capture_output=True,
        text=True,
        check=True,
        env=os.environ | {"PYTHONWARNINGS": "ignore"},
    )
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
    body = json.loads(capsys.readouterr().out)
    assert body["code"] == "invalid_json" and "not valid JSON" in body["message"]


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
    assert sorted(p.name for p in (tmp_path / "o").iterdir()) == [
        "mixed-1-007-2.json",
        "mixed-1-007.json",
    ]


def test_unreadable_scene_does_not_abandon_the_batch(tmp_path):
    good = tmp_path / "good.json"
    good.write_text(json.dumps(load_scene("mixed-1-007")))
    broken = tmp_path / "broken.json"
    broken.write_text("[1, 2")
    out = tmp_path / "o"
    code = main(
        [
            "plan",
            "--scene",
            str(tmp_path / "missing.json"),
            str(broken),
            str(good),
            "--out",
            str(out),
        ]
    )
    assert code == 1
    assert json.loads((out / "missing.json").read_text())["code"] == "invalid_input"
    assert json.loads((out / "broken.json").read_text())["code"] == "invalid_json"
    assert json.loads((out / "mixed-1-007.json").read_text())["status"] == "ok"


def test_out_is_a_file(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["plan", "--scene", str(SCENE_FILES[0]), "--out", str(f)]) == 2
    assert "output folder" in capsys.readouterr().err


# Bad files and names: one error (line or object) each, never a traceback, and a batch
# goes on past them.


def _scene_file(tmp_path, stem, **changes):
    f = tmp_path / f"{stem}.json"
    f.write_text(json.dumps(dict(load_scene("mixed-1-007"), **changes)))
    return f


def _lines(out):
    return [line for line in out.splitlines() if line.strip()]


def test_non_utf8_request_file_is_invalid_json(tmp_path, capsys):
    f = tmp_path / "req.json"
    f.write_bytes(b'{"camera": "\xff\xfe"}')
    assert main(["plan", str(f)]) == 1
    out = capsys.readouterr()
    assert json.loads(out.out)["code"] == "invalid_json" and out.err == ""


@pytest.mark.parametrize(
    "text",
    ['{"camera": NaN}', '{"camera": {"fx": Infinity}}', '{"camera": "\\ud800"}'],
    ids=["nan", "infinity", "lone-surrogate"],
)
def test_non_strict_json_request_is_invalid_json(tmp_path, capsys, text):
    f = tmp_path / "req.json"
    f.write_text(text)
    assert main(["plan", str(f)]) == 1
    body = json.loads(capsys.readouterr().out)
    assert body["status"] == "error" and body["code"] == "invalid_json"


def test_request_from_stdin_is_read_as_bytes(monkeypatch, capsys):
    import io

    stdin = io.TextIOWrapper(io.BytesIO(b'{"a": "\xff"}'), encoding="utf-8")
    monkeypatch.setattr(sys, "stdin", stdin)
    assert main(["plan", "-"]) == 1
    assert json.loads(capsys.readouterr().out)["code"] == "invalid_json"


def test_non_utf8_scene_does_not_stop_the_batch(tmp_path, capsys):
    bad = tmp_path / "latin1.json"
    bad.write_bytes(b'{"name": "caf\xe9"}')
    good = _scene_file(tmp_path, "good")
    out = tmp_path / "o"
    assert main(["plan", "--scene", str(bad), str(good), "--out", str(out)]) == 1
    lines = _lines(capsys.readouterr().out)
    assert len(lines) == 2 and lines[0].startswith("latin1: invalid_json: ")
    assert lines[1].startswith("mixed-1-007: ok")
    assert json.loads((out / "latin1.json").read_text())["code"] == "invalid_json"
    assert json.loads((out / "mixed-1-007.json").read_text())["status"] == "ok"


def test_scene_named_with_300_characters_gets_a_capped_file_name(tmp_path, capsys):
    files = [
        _scene_file(tmp_path, "long", name="x" * 300),
        _scene_file(tmp_path, "long2", name="x" * 300),
    ]
    out = tmp_path / "o"
    assert main(["plan", "--scene", *map(str, files), "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["x" * 100 + "-2.json", "x" * 100 + ".json"]
    assert all(": ok" in line for line in _lines(capsys.readouterr().out))


def test_scene_name_of_multibyte_characters_fits_a_file_name(tmp_path):
    f = _scene_file(tmp_path, "wide", name="\U0001f600" * 300)
    out = tmp_path / "o"
    assert main(["plan", "--scene", str(f), "--out", str(out)]) == 0
    (written,) = out.iterdir()
    assert len(os.fsencode(written.name)) <= 255 and written.stem.startswith("\U0001f600")


def test_scene_named_with_a_nul_and_control_characters(tmp_path, capsys):
    files = [
        _scene_file(tmp_path, "nul", name="a\x00b"),
        _scene_file(tmp_path, "ctl", name="c\nd\x1b[31m\u202e"),
        _scene_file(tmp_path, "only", name="\x00\x01/.."),
    ]
    out = tmp_path / "o"
    assert main(["plan", "--scene", *map(str, files), "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["ab.json", "cd[31m.json", "only.json"]
    assert len(_lines(capsys.readouterr().out)) == 3


def test_scene_name_that_is_not_a_string_falls_back_to_the_file_stem(tmp_path):
    files = [_scene_file(tmp_path, "number", name=5), _scene_file(tmp_path, "list", name=[1])]
    out = tmp_path / "o"
    assert main(["plan", "--scene", *map(str, files), "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["list.json", "number.json"]


def test_scene_without_a_camera_does_not_stop_the_batch(tmp_path, capsys):
    scene = load_scene("mixed-1-007")
    del scene["camera"]
    bad = tmp_path / "nocam.json"
    bad.write_text(json.dumps(dict(scene, name="nocam")))
    not_object = tmp_path / "list.json"
    not_object.write_text("[1, 2]")
    good = _scene_file(tmp_path, "good")
    out = tmp_path / "o"
    assert main(["plan", "--scene", str(bad), str(not_object), str(good), "--out", str(out)]) == 1
    lines = _lines(capsys.readouterr().out)
    assert lines[0].startswith("nocam: invalid_input: ") and "camera" in lines[0]
    assert lines[1].startswith("list: invalid_input: ")
    assert lines[2].startswith("mixed-1-007: ok")
    assert json.loads((out / "nocam.json").read_text())["code"] == "invalid_input"


def test_scene_with_a_subnormal_focal_length_does_not_stop_the_batch(tmp_path, capsys):
    scene = load_scene("mixed-1-007")
    scene["camera"]["fx"] = 1e-310
    tiny = tmp_path / "tiny.json"
    tiny.write_text(json.dumps(dict(scene, name="tiny")))
    good = _scene_file(tmp_path, "good")
    out = tmp_path / "o"
    code = main(["plan", "--scene", str(tiny), str(good), "--out", str(out)])
    lines = _lines(capsys.readouterr().out)
    body = json.loads((out / "tiny.json").read_text())
    assert code == (0 if body["status"] == "ok" else 1)
    assert len(lines) == 2 and lines[1].startswith("mixed-1-007: ok")


def test_unexpected_planner_exception_is_an_internal_error_and_the_batch_goes_on(
    tmp_path, capsys, monkeypatch
):
    import vsplan.planner.pipeline as pipeline

    real_plan, calls = pipeline.plan, []

    def plan_once_broken(request, **kw):
        calls.append(1)
        if len(calls) == 1:
            raise ZeroDivisionError("boom")
        return real_plan(request, **kw)

    monkeypatch.setattr(pipeline, "plan", plan_once_broken)
    files = [_scene_file(tmp_path, "a", name="first"), _scene_file(tmp_path, "b")]
    out = tmp_path / "o"
    assert main(["plan", "--scene", *map(str, files), "--out", str(out)]) == 1
    lines = _lines(capsys.readouterr().out)
    assert lines[0] == "first: internal_error: ZeroDivisionError: boom"
    assert lines[1].startswith("mixed-1-007: ok")
    body = json.loads((out / "first.json").read_text())
    assert body["code"] == "internal_error" and body["exception"] == "ZeroDivisionError"


def test_unwritable_response_file_does_not_stop_the_batch(tmp_path, capsys):
    out = tmp_path / "o"
    (out / "first.json").mkdir(parents=True)  # a folder where the response should go
    files = [_scene_file(tmp_path, "a", name="first"), _scene_file(tmp_path, "b")]
    assert main(["plan", "--scene", *map(str, files), "--out", str(out)]) == 1
    lines = _lines(capsys.readouterr().out)
    assert lines[0].startswith("first: cannot write ") and lines[1].startswith("mixed-1-007: ok")


def test_plan_rejects_a_server_that_is_not_a_url(tmp_path, capsys):
    assert main(["plan", str(tmp_path / "r.json"), "--server", "localhost:8000"]) == 2
    assert len(_lines(capsys.readouterr().err)) == 1


def test_simulate_non_utf8_scene_is_one_line_and_exit_2(tmp_path, capsys):
    f = tmp_path / "scene.json"
    f.write_bytes(b'{"name": "caf\xe9"}')
    assert main(["simulate", str(f)]) == 2
    out = capsys.readouterr()
    assert out.out == "" and len(_lines(out.err)) == 1 and "not valid JSON" in out.err


@pytest.mark.parametrize(
    "content",
    [None, b"[1, 2]", b'{"camera": NaN}', b"{}"],
    ids=["folder", "not-an-object", "nan", "no-fields"],
)
def test_simulate_bad_scene_file_is_one_line_and_exit_2(tmp_path, capsys, content):
    f = tmp_path / "scene.json"
    if content is None:
        f.mkdir()
    else:
        f.write_bytes(content)
    assert main(["simulate", str(f)]) == 2
    out = capsys.readouterr()
    assert out.out == "" and len(_lines(out.err)) == 1


def test_simulate_plot_into_a_folder_or_a_missing_one_is_refused_before_running(tmp_path, capsys):
    scene = str(SCENE_FILES[0])
    for plot in (tmp_path, tmp_path / "missing" / "ep.png", tmp_path / "ep.unknown"):
        assert main(["simulate", scene, "--plot", str(plot)]) == 2
        assert len(_lines(capsys.readouterr().err)) == 1


def test_demo_and_evaluate_refuse_an_output_they_cannot_write(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["demo", "--out", str(f)]) == 2
    assert len(_lines(capsys.readouterr().err)) == 1
    scenes = str(SCENE_FILES[0].parent)
    for out in (tmp_path, f / "report.md"):
        assert main(["evaluate", scenes, "--out", str(out), "--quiet"]) == 2
        assert len(_lines(capsys.readouterr().err)) == 1


def test_scenes_generate_into_a_file_is_one_line(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["scenes", "generate", "--count", "1", "--out", str(f)]) == 2
    assert len(_lines(capsys.readouterr().err)) == 1


def test_bad_files_never_print_a_traceback(tmp_path):
    """The console script on a batch of bad scene files, a bad request, a bad simulate."""
    (tmp_path / "latin1.json").write_bytes(b'{"name": "caf\xe9"}')
    _scene_file(tmp_path, "nul", name="a\x00b" + "y" * 300)
    (tmp_path / "nan.json").write_text('{"camera": NaN}')
    (tmp_path / "folder.json").mkdir()
    files = [str(tmp_path / f"{k}.json") for k in ("latin1", "nul", "nan", "folder", "gone")]
    exe = Path(sys.executable).with_name("vsplan")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "vsplan.cli"]
    runs = [
        ([*cmd, "plan", "--scene", *files, "--out", str(tmp_path / "o")], 1),
        ([*cmd, "plan", files[0]], 1),
        ([*cmd, "simulate", files[0]], 2),
    ]
    for args, code in runs:
        out = subprocess.run(args, capture_output=True, text=True, timeout=120)
        assert out.returncode == code and "Traceback" not in out.stderr, out.stderr
    assert len(list((tmp_path / "o").iterdir())) == len(files)


def _big_focal_length_scene(tmp_path):
    """paper-like with ``fx = fy = 9.5e5`` px: a calibration error of 20 % takes the focal
    length the controller believes beyond the planner's 1e6 px, or (the other sign) maps
    the initial image far outside the image."""
    scene = load_scene("paper-like")
    scene["camera"] = dict(scene["camera"], fx=9.5e5, fy=9.5e5)
    f = tmp_path / "big-fx.json"
    f.write_text(json.dumps(scene))
    return str(f)


def test_simulate_a_refused_plan_is_no_plan_and_exit_1(tmp_path, capsys):
    """Real refusals of the in-process planner: one line ``no plan: code: message``."""
    scene = load_scene("paper-like")
    scene["occlusions"] = [dict(o, influence=-1.0) for o in scene["occlusions"]]
    f = tmp_path / "bad-influence.json"
    f.write_text(json.dumps(scene))
    assert main(["simulate", str(f)]) == 1
    out = capsys.readouterr()
    assert out.out == ""
    assert out.err == (
        "vsplan simulate: no plan: invalid_input: occlusions[0].influence must be positive\n"
    )
    big = _big_focal_length_scene(tmp_path)
    assert main(["simulate", big, "--calibration-error", "0.2", "--seed", "1"]) == 1
    (line,) = _lines(capsys.readouterr().err)
    assert line.startswith("vsplan simulate: no plan: invalid_input: initial[0] = [")
    assert line.endswith(
        "] lies outside the 640x480 image (pixels: 0 <= u <= width, 0 <= v <= height)"
    )


def test_simulate_a_believed_camera_beyond_the_planners_range_is_a_bad_input(tmp_path, capsys):
    big = _big_focal_length_scene(tmp_path)
    assert main(["simulate", big, "--calibration-error", "0.2", "--seed", "0"]) == 2
    assert capsys.readouterr().err == (
        "vsplan simulate: camera.fx = 1.14e+06 is beyond 1e+06 px: not a camera this "
        "planner supports\n"
    )


def test_the_json_keys_are_the_first_fourteen_metrics():
    from dataclasses import fields

    from vsplan.control.cli import JSON_KEYS
    from vsplan.control.robot.simulation import EpisodeMetrics

    assert JSON_KEYS == tuple(f.name for f in fields(EpisodeMetrics))[:14]


def _sent_plans(monkeypatch):
    """The plan requests of ``vsplan simulate`` (not the placement's noise-free one)."""
    from vsplan.control.robot import servoing

    original, sent = servoing.fetch_plan, []

    def record(request, server=None, timeout=60.0):
        if "noise_px" in request:
            sent.append(json.loads(json.dumps(request)))
        return original(request, server, timeout)

    monkeypatch.setattr(servoing, "fetch_plan", record)
    return sent


def test_simulate_max_acceleration_plans_and_tracks_with_the_limit(capsys, monkeypatch):
    from vsplan.control.cli import JSON_KEYS

    sent = _sent_plans(monkeypatch)
    scene = str(SCENE_FILES[0].parent / "paper-like.json")
    assert (
        main(["simulate", scene, "--max-acceleration", "0.2", "0.5", "--noise", "0.3", "--json"])
        == 0
    )
    body = json.loads(capsys.readouterr().out)
    assert tuple(body) == JSON_KEYS
    (req,) = sent
    assert req["timing"]["max_acceleration"] == [0.2, 0.5] and req["noise_px"] == 0.3
    assert req["timing"]["d_star"] > 0
    lin, ang = body["max_camera_acceleration"]
    assert lin <= 0.2 * 1.01 and ang <= 0.5 * 1.01  # the robot controller's limit
    assert body["replans"] == 0 and body["remeasured"] == 0
    sent.clear()
    assert main(["simulate", scene, "--json"]) == 0
    free = json.loads(capsys.readouterr().out)
    assert "max_acceleration" not in sent[0]["timing"]  # the planner's default
    assert (
        free["max_camera_acceleration"][0] > 0.2 * 1.5
        or free["max_camera_acceleration"][1] > 0.5 * 1.5
    )
    for bad in (["0.2", "0"], ["nan", "1"]):
        assert main(["simulate", scene, "--max-acceleration", *bad]) == 2
        assert len(_lines(capsys.readouterr().err)) == 1


def test_simulate_is_closed_loop_unless_open_loop_is_asked(capsys):
    scene = str(SCENE_FILES[0].parent / "occlusion-3-000.json")
    noisy = ["--noise", "0.5", "--calibration-error", "0.05", "--seed", "3", "--json"]
    assert main(["simulate", scene, *noisy]) == 0  # converged: error < 0.5 + 2σ px
    closed = json.loads(capsys.readouterr().out)
    assert main(["simulate", scene, *noisy, "--open-loop"]) in (0, 1)
    opened = json.loads(capsys.readouterr().out)
    assert closed["filter_active_frames"] > 0 and opened["filter_active_frames"] == 0
    assert main(["simulate", scene, "--noise", "0.5", "--seed", "3", "--open-loop"]) in (0, 1)
    human = capsys.readouterr().out
    assert "open loop" in human and "max camera speed" in human


def test_simulate_integral_option(capsys):
    """--integral 0 is the proportional law through the filter: on the run where the lag
    matters (occlusion-3-013, evaluation seed 3) it tracks worse than the default; a
    negative gain is refused in one line."""
    from vsplan.control.experiments.evaluation import scene_seed

    scene = str(SCENE_FILES[0].parent / "occlusion-3-013.json")
    noisy = [
        "--noise",
        "0.5",
        "--calibration-error",
        "0.05",
        "--converge-px",
        "1.5",
        "--seed",
        str(scene_seed(3, "occlusion-3-013")),
        "--json",
    ]
    assert main(["simulate", scene, *noisy]) == 0
    pi = json.loads(capsys.readouterr().out)["max_tracking_error_px"]
    assert main(["simulate", scene, *noisy, "--integral", "0"]) == 0
    p = json.loads(capsys.readouterr().out)["max_tracking_error_px"]
    assert p > pi + 1.0  # the integral reached the tracker (6.47 against 4.90 px)
    assert main(["simulate", scene, "--integral", "-1"]) == 2
    assert "integral" in capsys.readouterr().err


def test_evaluate_planner_closed_loop_writes_the_report(tmp_path, capsys):
    scenes = tmp_path / "s"
    scenes.mkdir()
    (scenes / "occlusion-3-000.json").write_text(
        (SCENE_FILES[0].parent / "occlusion-3-000.json").read_text()
    )
    out = tmp_path / "r.md"
    assert (
        main(
            [
                "evaluate",
                str(scenes),
                "--methods",
                "planner_closed_loop",
                "--jobs",
                "1",
                "--noise",
                "0.5",
                "--calibration-error",
                "0.05",
                "--seed",
                "1",
                "--quiet",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    body = json.loads(out.with_suffix(".json").read_text())
    (row,) = body["runs"]
    assert {
        "scene",
        "method",
        "success",
        "outcome",
        "error",
        "final_error_px",
        "max_tracking_error_px",
    } <= set(row)
    assert row["method"] == "planner_closed_loop" and row["outcome"] == "converged"
    assert row["success"] and row["filter_active_frames"] > 0
    (total,) = [s for s in body["summary"] if s["kind"] == "all"]
    assert total["no_placement"] == 0 and total["no_plan"] == 0
    assert "| all (1) | planner_closed_loop | 1/1 (100.0 %) |" in out.read_text()
    capsys.readouterr()


def test_plan_options_parse_into_the_request_fields():
    from vsplan.control.cli import _plan_options

    got = _plan_options(
        ["rescue=false", "boundary=clamped", "step=0.005", "timing.max_speed=[0.2, 1]"], True
    )
    assert got == {
        "refine": True,
        "rescue": False,
        "boundary": "clamped",
        "step": 0.005,
        "timing": {"max_speed": [0.2, 1]},
    }
    for bad in ("refine", "=1", "timing..x=1"):
        with pytest.raises(ValueError, match="KEY=VALUE"):
            _plan_options([bad], False)
    with pytest.raises(ValueError, match="not an object"):
        _plan_options(["step=1", "step.x=2"], False)


def test_simulate_passes_planner_options(capsys):
    scene = str(SCENE_FILES[[p.stem for p in SCENE_FILES].index("paper-like")])
    assert main(["simulate", scene, "--json"]) == 0
    plain = json.loads(capsys.readouterr().out)
    assert main(["simulate", scene, "--json", "--refine"]) == 0
    refined = json.loads(capsys.readouterr().out)
    # the NLP's smoothing shortens the camera path (2.1 -> 1.05 here)
    assert refined["camera_path_ratio"] < 0.8 * plain["camera_path_ratio"]
    assert main(["simulate", scene, "--plan-option", "bogus=1"]) == 1
    assert "unknown request fields ['bogus']" in capsys.readouterr().err
    assert main(["simulate", scene, "--plan-option", "refine"]) == 2
    assert "KEY=VALUE" in capsys.readouterr().err
