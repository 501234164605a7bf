"""The scene generator (checked against the scene format and the truth it claims) and the
evaluation (per-scene function, the parallel map, the report)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vsplan.control.experiments.evaluation import METHODS, evaluate, evaluate_scene, summarise
from vsplan.planner.pipeline import plan
from vsplan.scenes import GENERATOR_KINDS, planner_view
from vsplan.scenes.generator import generate, write

from conftest import SCENE_FILES, boundary_distance_brute, truth_of


@pytest.mark.parametrize("kind", GENERATOR_KINDS)
def test_generated_scenes_follow_the_scene_format_and_their_truth(kind):
    scenes = generate(5, 11, kind)
    for s in scenes:
        tr = truth_of(s)  # the test suite's own projection (scipy, K matrix)
        px_i, z_i = tr.project(tr.R, tr.t)
        px_d, z_d = tr.project(np.eye(3), np.zeros(3))
        np.testing.assert_allclose(s["initial"], px_i, atol=1e-9)
        np.testing.assert_allclose(s["desired"], px_d, atol=1e-9)
        assert z_i.min() > 0 and z_d.min() > 0
        W, H = s["camera"]["width"], s["camera"]["height"]
        for px in (px_i, px_d):
            assert px[:, 0].min() >= 15 and px[:, 0].max() <= W - 15
            assert px[:, 1].min() >= 15 and px[:, 1].max() <= H - 15
        # the reference plane's marks are coplanar
        P = tr.X[s["plane"]]
        assert np.abs((P - P.mean(0)) @ tr.normal).max() < 1e-12
        assert np.allclose(tr.R.T @ tr.R, np.eye(3), atol=1e-12)
        # the occlusion constraint holds at both ends (independent brute-force distance)
        (o,) = s["occlusions"]
        for px in (px_i, px_d):
            d = boundary_distance_brute(px[o["point"]], px[o["polygon"]])
            assert d >= o["min_distance"] - 1e-3
        angle = np.degrees(np.arccos(np.clip((np.trace(tr.R) - 1) / 2, -1, 1)))
        assert angle == pytest.approx(s["truth"]["rotation_deg"], abs=1e-6)
        if kind == "hard":
            assert angle >= 100
        # the constrained mark lies behind the plane of its polygon's face from both cameras
        Q = tr.X[o["polygon"]]
        n = np.linalg.svd(Q - Q.mean(0))[2][-1]
        side_mark = np.sign(n @ (tr.X[o["point"]] - Q.mean(0)))
        for center in (np.zeros(3), tr.t):
            assert np.sign(n @ (center - Q.mean(0))) == -side_mark
        if kind == "occlusion":
            # independently of the generator's own check: the planner without barriers (the
            # straight line) takes the mark within ζ of the polygon
            p = plan({**planner_view(s), "visibility": {"enabled": False}, "occlusions": []})
            d = [
                boundary_distance_brute(f[o["point"]], f[o["polygon"]], samples=2000)
                if not _inside(f[o["point"]], f[o["polygon"]])
                else -1.0
                for f in p.features[::3]
            ]
            assert min(d) < o["min_distance"]


def _inside(p, poly):
    from matplotlib.path import Path as MplPath

    return bool(MplPath(poly).contains_point(p))


def test_generation_is_reproducible_and_seeds_differ(tmp_path):
    a, b, c = generate(3, 5), generate(3, 5), generate(3, 6)
    assert a == b and a != c
    paths = write(a, tmp_path)
    assert [json.loads(p.read_text()) for p in paths] == a


def test_generated_scenes_plan():
    for s in generate(4, 21, "mixed") + generate(2, 21, "hard"):
        assert plan(planner_view(s)).method in ("potential_field", "rescued")


def test_evaluate_scene_rows_and_success_definition():
    (scene,) = generate(1, 4, "occlusion")
    rows = {m: evaluate_scene(scene, m).to_dict() for m in ("straight_line", "planner_rescue")}
    good = rows["planner_rescue"]
    assert good["success"] and good["converged"] and good["in_view"] and good["occlusion_free"]
    assert good["min_occlusion_px"][0] >= scene["occlusions"][0]["min_distance"]
    bad = rows["straight_line"]
    # the straight line breaks the constraint or loses a mark: never a success
    assert not bad["success"] and not (bad["in_view"] and bad["occlusion_free"])
    with pytest.raises(ValueError, match="method"):
        evaluate_scene(scene, "pbvs")


def test_occlusion_margin_is_planned_but_success_judged_on_the_scenes_zeta():
    (scene,) = generate(1, 4, "occlusion")
    zeta = scene["occlusions"][0]["min_distance"]
    plain = evaluate_scene(scene, "planner_rescue").to_dict()
    wide = evaluate_scene(scene, "planner_rescue", occlusion_margin_px=4.0).to_dict()
    assert plain["success"] and wide["success"]
    # the executed motion keeps (about) the extra margin: tracking errors are ~0.2 px here
    assert wide["min_occlusion_px"][0] >= zeta + 3.0
    assert wide["min_occlusion_px"][0] > plain["min_occlusion_px"][0] + 2.0


def test_parallel_evaluation_equals_the_sequential_one(tmp_path):
    paths = write(generate(2, 8, "mixed"), tmp_path)
    methods = ("ibvs_desired", "planner_rescue")
    seq = evaluate(paths, methods, jobs=1)
    par = evaluate(paths, methods, jobs=2)
    strip = [{k: v for k, v in r.to_dict().items() if k not in ("wall_s", "plan_ms")} for r in seq]
    assert strip == [
        {k: v for k, v in r.to_dict().items() if k not in ("wall_s", "plan_ms")} for r in par
    ]
    summary = summarise(seq)
    total = [s for s in summary if s["kind"] == "all" and s["method"] == "planner_rescue"][0]
    assert total["scenes"] == 2 and total["success"] == sum(
        r.success for r in seq if r.method == "planner_rescue"
    )


def test_scene_seeds_pair_the_methods_and_differ_between_scenes():
    from vsplan.control.experiments.evaluation import scene_seed

    assert scene_seed(0, "mixed-1-000") == scene_seed(0, "mixed-1-000")
    assert len({scene_seed(0, f"mixed-1-{k:03d}") for k in range(50)}) == 50
    assert scene_seed(0, "a") != scene_seed(1, "a")


def test_evaluation_survives_bad_files_and_writes_strict_json(tmp_path):
    scenes = tmp_path / "s"
    write(generate(1, 4, "occlusion"), scenes)
    (scenes / "notes.json").write_text(json.dumps({"hello": 1}))  # not a scene: skipped
    (scenes / "broken.json").write_text("{not json")  # unreadable: a failed row
    out = tmp_path / "r.md"
    ev = subprocess.run(
        [
            sys.executable,
            "-m",
            "vsplan.cli",
            "evaluate",
            str(scenes),
            "--jobs",
            "2",
            "--quiet",
            "--methods",
            "straight_line",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    # the report is written and the bad file is one of its rows, but the exit status says
    # that an input was bad
    assert ev.returncode == 1, ev.stderr
    assert "skipping 1 JSON files" in ev.stderr
    assert "1 scene file(s) could not be read" in ev.stderr

    def no_constants(name):
        raise AssertionError(f"non-standard JSON constant {name}")

    body = json.loads(out.with_suffix(".json").read_text(), parse_constant=no_constants)
    runs = {r["scene"]: r for r in body["runs"]}
    assert set(runs) == {"broken", "occlusion-4-000"}
    assert runs["broken"]["error"].startswith("unreadable") and not runs["broken"]["success"]
    # the report lists every failed run with its reason (the occlusion kind is made so that
    # the straight line breaks its constraint)
    report = out.read_text()
    assert "## Failed runs (2)" in report
    assert "| broken | straight_line | error | unreadable" in report
    assert not runs["occlusion-4-000"]["success"]
    (line,) = [ln for ln in report.splitlines() if ln.startswith("| occlusion-4-000 |")]
    assert "occlusion distance below its ζ" in line or "final error" in line
    # the straight line never succeeds on an occlusion scene: NaN statistics become null
    assert not runs["occlusion-4-000"]["success"]
    bad = subprocess.run(
        [
            sys.executable,
            "-m",
            "vsplan.cli",
            "evaluate",
            str(scenes),
            "--out",
            str(tmp_path / "r.json"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode == 2 and "--out" in bad.stderr


def test_cli_generate_and_evaluate(tmp_path):
    gen = subprocess.run(
        [
            sys.executable,
            "-m",
            "vsplan.cli",
            "scenes",
            "generate",
            "--count",
            "2",
            "--seed",
            "1",
            "--out",
            str(tmp_path / "s"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert gen.returncode == 0, gen.stderr
    out = tmp_path / "r.md"
    ev = subprocess.run(
        [
            sys.executable,
            "-m",
            "vsplan.cli",
            "evaluate",
            str(tmp_path / "s"),
            "--jobs",
            "1",
            "--quiet",
            "--methods",
            "planner_rescue",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert ev.returncode == 0, ev.stderr
    body = json.loads(out.with_suffix(".json").read_text())
    assert len(body["runs"]) == 2 and "| all (2) | planner_rescue |" in out.read_text()
    bad = subprocess.run(
        [sys.executable, "-m", "vsplan.cli", "evaluate", str(tmp_path / "x")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode == 2 and "no scene files" in bad.stderr
    assert set(METHODS) >= {"straight_line", "planner_refine"}


def _scaled(scene: dict, k: float) -> dict:
    """``scene`` with every length times ``k``: the same images (so the same plans), a
    target ``k`` times farther from the camera."""
    out = json.loads(json.dumps(scene))
    out["name"] = f"{scene['name']}-x{k:g}"
    out["points"] = (k * np.asarray(scene["points"])).tolist()
    out["initial_pose"]["t"] = (k * np.asarray(scene["initial_pose"]["t"])).tolist()
    return out


def test_a_placement_failure_is_its_own_outcome():
    """A target 5 times farther (the same images, so the same plans) is out of the UR5's
    reach: every method of that scene fails as ``no_placement``, not ``no_plan``."""
    from vsplan.control.experiments.evaluation import report_markdown
    from vsplan.control.robot.servoing import PlacementFailed, simulate_scene

    from conftest import load_scene

    far = _scaled(load_scene("mixed-1-007"), 5.0)
    assert plan(planner_view(far)).method in ("potential_field", "rescued")  # a plan exists
    with pytest.raises(PlacementFailed):
        simulate_scene(far)
    rows = [
        evaluate_scene(far, m) for m in ("planner_rescue", "ibvs_desired", "planner_closed_loop")
    ]
    for r in rows:
        assert r.outcome == "no_placement" and r.error.startswith("placement:")
        assert not r.success
    near = evaluate_scene(load_scene("mixed-1-007"), "planner_rescue")
    assert near.success and near.outcome == "converged" and near.error is None
    summary = summarise([*rows, near])
    total = {s["method"]: s for s in summary if s["kind"] == "all"}
    assert total["planner_rescue"]["no_placement"] == 1
    assert total["planner_rescue"]["no_plan"] == 0
    assert total["planner_rescue"]["success"] == 1
    assert total["ibvs_desired"]["no_placement"] == 1
    table = report_markdown(summary)
    assert "| no plan | no placement |" in table
    assert "| all (2) | planner_rescue | 1/2 (50.0 %) | 1 | 1 | 1 | 0 | 1 |" in table


def test_planner_closed_loop_on_a_shipped_scene():
    """The closed-loop method: the filter acts on a perturbed occlusion scene and the run
    succeeds, judged against the scene file itself (ζ, the image, 0.5 + 2σ px); the
    open-loop methods never filter."""
    from conftest import load_scene

    scene = load_scene("occlusion-3-000")
    rows = {
        m: evaluate_scene(scene, m, noise_px=0.5, calibration_error=0.05, seed=1).to_dict()
        for m in ("planner_rescue", "planner_closed_loop")
    }
    closed = rows["planner_closed_loop"]
    assert closed["method"] == "planner_closed_loop" and closed["error"] is None
    assert closed["outcome"] == "converged" and closed["success"]
    assert closed["final_error_px"] < 0.5 + 2 * 0.5
    assert closed["min_border_px"] >= 0
    assert closed["min_occlusion_px"][0] >= scene["occlusions"][0]["min_distance"]
    assert closed["filter_active_frames"] > 0 and closed["replans"] == 0
    assert rows["planner_rescue"]["filter_active_frames"] == 0
    assert "planner_closed_loop" in METHODS


def test_a_refused_plan_is_no_plan_and_an_out_of_range_camera_a_scene_error():
    """paper-like with ``fx = 9.5e5`` px and a 20 % calibration error: the evaluation's seed
    0 maps the initial image far outside the image (the planner refuses the request: "no
    plan: code: message", the code once); seeds 1-3 take the believed focal length beyond
    the planner's 1e6 px (the camera's ``InvalidInput``, a scene error)."""
    from conftest import load_scene

    scene = load_scene("paper-like")
    scene["camera"] = dict(scene["camera"], fx=9.5e5, fy=9.5e5)
    rows = [
        evaluate_scene(scene, "planner_closed_loop", calibration_error=0.2, seed=seed)
        for seed in range(4)
    ]
    refused = rows[0]
    assert refused.outcome == "no_plan" and not refused.success
    assert refused.error.startswith("no plan: invalid_input: initial[0] = [")
    assert refused.error.endswith(
        "] lies outside the 640x480 image (pixels: 0 <= u <= width, 0 <= v <= height)"
    )
    assert refused.error.count("invalid_input") == 1
    for row in rows[1:]:
        assert row.outcome == "error" and row.error == (
            "scene: InvalidInput: camera.fx = 1.14e+06 is beyond 1e+06 px: not a camera this "
            "planner supports"
        )
    (total,) = [s for s in summarise(rows) if s["kind"] == "all"]
    assert total["no_plan"] == 4 and total["no_placement"] == 0


_COMPARED = ("scene", "method", "success", "outcome", "final_error_px", "error")


def _compared(rows) -> list[tuple]:
    return [tuple(r.to_dict().get(k) for k in _COMPARED) for r in rows]


def test_a_local_dask_cluster_gives_the_rows_of_the_process_pool(tmp_path):
    """The same pure per-scene function on a LocalCluster: the same rows, in the same
    order, as ``jobs=2`` (an unreadable file included, read on the client)."""
    pytest.importorskip("distributed")
    paths = list(SCENE_FILES)[:6]
    (tmp_path / "broken.json").write_text("{not json")
    paths.append(tmp_path / "broken.json")
    methods = ("ibvs_current", "planner_closed_loop")
    pool = evaluate(paths, methods, jobs=2, noise_px=0.5, seed=3)
    dask = evaluate(paths, methods, jobs=2, noise_px=0.5, seed=3, scheduler="local")
    assert _compared(dask) == _compared(pool)
    assert sum(r.success for r in dask) >= 6 and dask[-1].error.startswith("unreadable")


def test_a_running_dask_scheduler_serves_an_address(tmp_path):
    """``scheduler=ADDRESS``: a ``dask scheduler`` and a ``dask worker`` started as a user
    would (docs/evaluation.md), on this machine."""
    pytest.importorskip("distributed")
    import shutil
    import socket
    import time

    exe = shutil.which("dask") or str(Path(sys.executable).with_name("dask"))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    address = f"tcp://127.0.0.1:{port}"
    procs = [
        subprocess.Popen(
            [exe, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
    ]
    try:
        time.sleep(1.0)
        procs.append(
            subprocess.Popen(
                [exe, "worker", address, "--nworkers", "1", "--nthreads", "1", "--no-dashboard"],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
        )
        paths = list(SCENE_FILES)[:2]
        got = evaluate(paths, ("straight_line",), scheduler=address)
        want = evaluate(paths, ("straight_line",), jobs=1)
        assert _compared(got) == _compared(want)
    finally:
        for p in procs[::-1]:
            p.terminate()
            p.wait(timeout=30)


def test_a_scheduler_without_workers_is_an_error_not_a_hang():
    """Regression: with no worker (none started, or all dead) the evaluation waited
    forever, silently."""
    pytest.importorskip("distributed")
    import shutil
    import socket
    import time

    from vsplan.control.experiments.evaluation import EvaluationError

    exe = shutil.which("dask") or str(Path(sys.executable).with_name("dask"))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen(
        [exe, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        time.sleep(1.0)
        t0 = time.monotonic()
        with pytest.raises(EvaluationError, match="no worker for 3 s"):
            evaluate(
                list(SCENE_FILES)[:1],
                ("straight_line",),
                scheduler=f"tcp://127.0.0.1:{port}",
                no_worker_s=3.0,
            )
        assert time.monotonic() - t0 < 60
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    with pytest.raises(EvaluationError, match="cannot reach the dask scheduler"):
        evaluate(list(SCENE_FILES)[:1], ("straight_line",), scheduler=f"tcp://127.0.0.1:{port}")


@pytest.mark.parametrize(
    "value", ["cluster", "tcp://", "http://host", "host", "tcp://127.0.0.1:99999", "h:0"]
)
def test_cli_refuses_a_scheduler_that_is_not_one(tmp_path, value):
    ev = _vsplan("evaluate", "scenes", "--scheduler", value, "--out", str(tmp_path / "r.md"))
    assert ev.returncode == 2 and "--scheduler local or an address" in ev.stderr


def _vsplan(*args: str) -> subprocess.CompletedProcess:
    """``vsplan ARGS`` in a subprocess, its output captured."""
    return subprocess.run(
        [sys.executable, "-m", "vsplan.cli", *args], capture_output=True, text=True, timeout=300
    )


def test_no_progress_bar_frames_off_a_terminal(tmp_path):
    """Regression: the progress bar wrote its \\r frames into a log file (stderr not a
    terminal)."""
    scenes = tmp_path / "s"
    scenes.mkdir()
    src = list(SCENE_FILES)[0]
    (scenes / src.name).write_text(src.read_text())
    ev = _vsplan(
        "evaluate",
        str(scenes),
        "--jobs",
        "1",
        "--methods",
        "straight_line",
        "--out",
        str(tmp_path / "r.md"),
    )
    assert ev.returncode == 0, ev.stderr
    assert "\r" not in ev.stderr and "eta" not in ev.stderr
