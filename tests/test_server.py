"""The HTTP service, started for real (``vsplan serve`` on a free loopback port), and the SDK.

Every shared scene is planned through the service and checked against the ground truth; each
error case of the contract gets its status and body checked; 8 clients x 25 requests against
2 workers all get the sequential answers.
"""

from __future__ import annotations

import json
import os
import subprocess
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import msgpack
import numpy as np
import pytest

from vsplan.client import PlannerClient, PlanRejected, PlanTimeout, decode_array
from vsplan.server.schemas import PlanResponseModel

from conftest import (
    SCENE_NAMES,
    free_port,
    load_scene,
    plan_speeds,
    quick_request,
    request_of,
    scene_precision_px,
    slow_request,
    start_serve,
    stop_serve,
    truth_of,
)

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


_free_port, _start_serve, _stop = free_port, start_serve, stop_serve


@pytest.fixture(scope="module")
def server():
    """``vsplan serve --workers 2`` with a 60 s planning budget (a plan the tests expect
    answered must not meet the budget on a loaded machine); yields its base URL."""
    env = os.environ | {"VSPLAN_TIMEOUT_S": "60", "VSPLAN_LOG_LEVEL": "warning"}
    proc, url = _start_serve(["--workers", "2"], env, subprocess.PIPE)
    yield url
    _stop(proc)


@pytest.fixture(scope="module")
def tight_server():
    """``vsplan serve --workers 2`` with the planning budget of ``plan_speeds()`` (which
    :func:`slow_request` exceeds and a quick plan keeps, both by a wide factor), for the
    tests of what happens at the budget; yields its base URL."""
    budget = plan_speeds().budget_s
    env = os.environ | {"VSPLAN_TIMEOUT_S": f"{budget:.4f}", "VSPLAN_LOG_LEVEL": "warning"}
    proc, url = _start_serve(["--workers", "2"], env, subprocess.PIPE)
    yield url
    _stop(proc)


@pytest.mark.parametrize("workers", [1, 2])
def test_serve_applies_its_options_and_logs_in_every_worker(tmp_path, workers):
    """Regression: with one worker the app was built from the environment before the
    command line's options were exported (``--timeout`` ignored), and with several the
    worker processes had no log handler (no access lines)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("VSPLAN_")}
    log = tmp_path / "serve.log"
    with log.open("w") as err:
        proc, url = _start_serve(["--workers", str(workers), "--timeout", "3"], env, err)
        try:
            r = _post(url, request_of(load_scene("mixed-1-007")))
            assert r.status_code == 200
            planning_ms = r.json()["diagnostics"]["planning_ms"]
            time.sleep(0.5)
        finally:
            _stop(proc)
    text = log.read_text()
    started = [
        line
        for line in text.splitlines()
        if "vsplan.server" in line and "serving with settings" in line
    ]
    assert len(started) == workers, text
    assert all('"timeout_s": 3.0' in line and f'"workers": {workers}' in line for line in started)
    access = [
        json.loads(line[line.index("{") :]) for line in text.splitlines() if "vsplan.access" in line
    ]
    plan_lines = [a for a in access if a["path"] == "/plan"]
    assert len(plan_lines) == 1 and plan_lines[0]["status"] == 200
    assert plan_lines[0]["planning_ms"] == pytest.approx(planning_ms, abs=1e-3)


def _post(url, body, **kw):
    return httpx.post(url + "/plan", json=body, timeout=30, **kw)


def test_health(server):
    r = httpx.get(server + "/health")
    assert r.status_code == 200 and r.json()["status"] == "ok" and r.json()["version"]


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_every_scene_plans_through_the_service(server, name):
    scene = load_scene(name)
    r = _post(server, request_of(scene))
    assert r.status_code == 200
    body = r.json()
    PlanResponseModel.model_validate(body)  # the documented response schema
    tr = truth_of(scene)
    tol = 3 * scene_precision_px(scene)
    from scipy.spatial.transform import Rotation

    for ups, feats in zip(body["camera_path"], body["features"], strict=True):
        R = Rotation.from_rotvec(ups[3:]).as_matrix()
        px, _ = tr.project(R, np.array(ups[:3]) * tr.d_star)
        assert np.abs(np.array(feats) - px).max() <= tol
    f = np.array(body["features"])
    W, H = scene["camera"]["width"], scene["camera"]["height"]
    assert f[..., 0].min() >= 0 and f[..., 0].max() <= W
    assert f[..., 1].min() >= 0 and f[..., 1].max() <= H


@pytest.mark.parametrize("encoding", ["base64", "msgpack"])
def test_compact_encodings_carry_bit_identical_values(server, encoding):
    scene = load_scene("mixed-1-004")
    r0 = _post(server, request_of(scene))
    if encoding == "base64":
        r = _post(server, request_of(scene), params={"arrays": "base64"})
        assert r.headers["content-type"] == "application/json"
        packed = r.json()
        PlanResponseModel.model_validate(packed)
    else:
        r = _post(server, request_of(scene), headers={"accept": "application/msgpack"})
        assert r.headers["content-type"] == "application/msgpack"
        assert r.headers["vary"].lower() == "accept"
        prefers_json = _post(
            server,
            request_of(scene),
            headers={"accept": "application/json, application/msgpack;q=0.5"},
        )
        assert prefers_json.headers["content-type"] == "application/json"
        packed = msgpack.unpackb(r.content)
    assert r.status_code == 200 and len(r.content) < 0.6 * len(r0.content)
    lists = r0.json()
    for path in (
        ("times",),
        ("features",),
        ("rho",),
        ("camera_path",),
        ("spline", "breaks"),
        ("spline", "features_coefficients"),
        ("spline", "rho_coefficients"),
    ):
        a, b = lists, packed
        for key in path:
            a, b = a[key], b[key]
        assert isinstance(b, dict) and b["dtype"] == "<f8"
        assert isinstance(b["data"], str if encoding == "base64" else bytes)
        decoded = decode_array(b)
        assert decoded.shape == np.shape(a) and decoded.flags.writeable
        np.testing.assert_array_equal(decoded, np.array(a))  # exact, not approximate
    assert packed["reconstruction"] == lists["reconstruction"]
    assert packed["method"] == lists["method"] and packed["warnings"] == lists["warnings"]
    assert {k: v for k, v in packed["diagnostics"].items() if k != "planning_ms"} == {
        k: v for k, v in lists["diagnostics"].items() if k != "planning_ms"
    }


def test_errors_stay_json_when_msgpack_is_asked_for(server):
    scene = load_scene("paper-like")
    bad = request_of(scene) | {"initial": scene["initial"][:-1]}
    r = _post(server, bad, headers={"accept": "application/msgpack"})
    assert r.status_code == 422 and r.headers["content-type"] == "application/json"
    assert r.json()["detail"]["code"] == "invalid_input"


def test_refine_and_rescue_over_http(server, good):
    scene = load_scene("paper-like")
    r = _post(server, request_of(scene, refine=True))
    assert r.status_code == 200
    body = r.json()
    PlanResponseModel.model_validate(body)
    assert body["method"] == "refined"
    ref = body["diagnostics"]["refinement"]
    assert ref["kind"] == "refine" and ref["accepted"] and ref["cost_after"] < ref["cost_before"]
    r = _post(server, {**good, "max_iterations": 3})
    assert r.status_code == 200 and r.json()["method"] == "rescued"
    r = _post(server, {**good, "refine": "yes"})
    assert r.status_code == 422 and r.json()["detail"]["field"] == "refine"


def test_unknown_array_encoding_is_422(server, good):
    r = _post(server, good, params={"arrays": "npz"})
    assert r.status_code == 422 and r.json()["detail"]["field"] == "arrays"
    assert r.json()["detail"]["code"] == "invalid_input"


def test_sdk_against_the_server(server):
    scene = load_scene("paper-like")
    with PlannerClient(server, timeout=30) as c:
        assert c.health()["status"] == "ok"
        plan = c.plan(
            scene["camera"],
            scene["initial"],
            scene["desired"],
            plane=scene["plane"],
            occlusions=scene["occlusions"],
        )
    np.testing.assert_allclose(plan.s(plan.times), plan.features, atol=1e-6)
    np.testing.assert_allclose(plan.rho_at(plan.times), plan.rho, atol=1e-9)
    # s_dot is the derivative of s: central differences at interior times
    t = np.linspace(0.1, plan.duration - 0.1, 7)
    fd = (plan.s(t + 1e-5) - plan.s(t - 1e-5)) / 2e-5
    np.testing.assert_allclose(plan.s_dot(t), fd, rtol=1e-4, atol=1e-3)
    # after the end: the desired image, at rest
    np.testing.assert_allclose(plan.s(plan.duration + 5), scene["desired"], atol=1e-6)
    assert not np.any(plan.s_dot(plan.duration + 5))


def test_sdk_rejection_is_typed(server):
    scene = load_scene("paper-like")
    with PlannerClient(server) as c:
        with pytest.raises(PlanRejected) as info:
            c.plan(scene["camera"], scene["initial"], scene["desired"][:-1])
    assert info.value.status == 422 and info.value.code == "invalid_input"
    assert info.value.field == "desired"


# -- error cases: one test each ----------------------------------------------------------
@pytest.fixture
def good():
    return request_of(load_scene("mixed-1-007"))


def test_a_missing_field_is_422_in_the_one_error_shape(server, good):
    del good["camera"]
    r = _post(server, good)
    assert r.status_code == 422
    assert r.json() == {
        "detail": {
            "code": "invalid_input",
            "field": "camera",
            "reason": None,
            "message": "the request needs 'camera'",
        }
    }


@pytest.mark.parametrize(
    "literal, key, j, k", [("NaN", "initial", 0, 0), ("Infinity", "desired", 2, 1)]
)
def test_non_finite_numbers_are_400_not_json(server, good, literal, key, j, k):
    """NaN and Infinity are not JSON (RFC 8259): 400 invalid_json, as from ``vsplan plan``.
    Regression: the 422 body echoed the NaN and could not be encoded (a 500)."""
    text = json.dumps(good).replace(str(good[key][j][k]), literal, 1)
    r = httpx.post(server + "/plan", content=text, headers={"content-type": "application/json"})
    assert r.status_code == 400 and r.json()["detail"]["code"] == "invalid_json"


def test_mark_outside_the_image_is_422_naming_the_field(server, good):
    good["initial"][3] = [-5.0, 100.0]
    r = _post(server, good)
    assert r.status_code == 422
    assert r.json()["detail"]["code"] == "invalid_input"
    assert r.json()["detail"]["field"] == "initial[3]"


def test_mismatched_lengths_is_422(server, good):
    good["desired"] = good["desired"][:-2]
    r = _post(server, good)
    assert r.status_code == 422 and r.json()["detail"]["field"] == "desired"


def test_index_out_of_range_is_422(server, good):
    good["plane"] = [0, 1, 2, 30]
    r = _post(server, good)
    assert r.status_code == 422 and r.json()["detail"]["field"] == "plane"


def test_too_many_marks_is_422(server, good):
    good["initial"] = [[1.0 + i % 600, 1.0 + i // 600] for i in range(257)]
    good["desired"] = good["initial"]
    r = _post(server, good)
    assert r.status_code == 422 and r.json()["detail"]["field"] == "initial"


def test_too_many_iterations_is_422(server, good):
    good["max_iterations"] = 100_001
    r = _post(server, good)
    assert r.status_code == 422 and r.json()["detail"]["field"] == "max_iterations"


def test_body_over_1_mib_is_413(server, good):
    good["padding"] = "x" * (1 << 20)
    r = _post(server, good)
    assert r.status_code == 413 and r.json()["detail"]["code"] == "payload_too_large"


def test_domain_failure_is_422_with_reason(server, good):
    good["occlusions"][0]["min_distance"] = 400.0
    r = _post(server, good)
    assert r.status_code == 422
    d = r.json()["detail"]
    assert d["code"] == "planning_failed" and d["reason"] == "infeasible_endpoint"


#: The slack allowed on top of the budget for an answer (generous: the check must not
#: depend on the machine's speed).
SLACK_S = 5.0


def test_timeout_is_503_and_the_worker_is_free_again(tight_server):
    slow = slow_request()
    t0 = time.perf_counter()
    r = _post(tight_server, slow)
    assert r.status_code == 503 and r.json()["detail"]["code"] == "timeout"
    assert time.perf_counter() - t0 < plan_speeds().budget_s + SLACK_S
    with PlannerClient(tight_server) as c:
        with pytest.raises(PlanTimeout):
            c.plan_request(slow)
        # the workers plan again.  A busy worker answers 503 overloaded, which no attempt
        # here survives; a quick plan that outlives the budget because the machine is
        # loaded (seen: beyond 9x its quiet time while a Docker image was built)
        # answers timeout, and is tried again
        for attempt in range(5):
            try:
                assert c.plan_request(quick_request()).method
                break
            except PlanTimeout:
                if attempt == 4:
                    raise


def test_concurrent_clients_get_the_sequential_answers(server):
    """8 clients x 25 requests against 2 workers: every answer equals the sequential one
    (up to the planning time it reports)."""
    names = ["mixed-1-007", "hard-2-000", "mixed-1-000", "occlusion-3-000", "mixed-1-005"]

    def strip(body):
        body["diagnostics"].pop("planning_ms")
        return body

    reference = {n: strip(_post(server, request_of(load_scene(n))).json()) for n in names}

    def client(k):
        out = []
        with httpx.Client(base_url=server, timeout=60) as c:
            for i in range(25):
                n = names[(k + i) % len(names)]
                r = c.post("/plan", json=request_of(load_scene(n)))
                out.append((n, r.status_code, strip(r.json())))
        return out

    with ThreadPoolExecutor(8) as pool:
        results = [x for chunk in pool.map(client, range(8)) for x in chunk]
    assert len(results) == 200
    for n, status, body in results:
        assert status == 200 and body == reference[n]


def test_cli_plan_through_the_server(server, tmp_path, capsys):
    from vsplan.cli import main

    scene_file = tmp_path / "s.json"
    scene_file.write_text(json.dumps(load_scene("mixed-1-007")))
    assert (
        main(["plan", "--scene", str(scene_file), "--out", str(tmp_path / "o"), "--server", server])
        == 0
    )
    body = json.loads((tmp_path / "o" / "mixed-1-007.json").read_text())
    assert body["status"] == "ok"
    bad = request_of(load_scene("mixed-1-007"))
    bad["desired"] = bad["desired"][:3]
    req = tmp_path / "bad.json"
    req.write_text(json.dumps(bad))
    capsys.readouterr()
    assert main(["plan", str(req), "--server", server]) == 1
    assert json.loads(capsys.readouterr().out)["code"] == "invalid_input"


def test_simulate_through_the_server_equals_in_process(server, tmp_path, capsys):
    """``vsplan simulate --server`` fetches the plan through the SDK: bit-identical arrays,
    so the episode is the in-process one."""
    from vsplan.cli import main
    from vsplan.control.robot.servoing import simulate_scene

    scene = load_scene("mixed-1-004")
    scene_file = tmp_path / "s.json"
    scene_file.write_text(json.dumps(scene))
    capsys.readouterr()
    assert main(["simulate", str(scene_file), "--server", server, "--json"]) == 0
    remote = json.loads(capsys.readouterr().out)
    local = simulate_scene(scene).episode.metrics.to_dict()
    for key, value in remote.items():
        if key != "wall_s":
            assert value == local[key], key


def test_cli_without_a_server_is_a_clear_error(tmp_path, capsys):
    from vsplan.cli import main

    req = tmp_path / "r.json"
    req.write_text(json.dumps(request_of(load_scene("mixed-1-007"))))
    assert main(["plan", str(req), "--server", f"http://127.0.0.1:{_free_port()}"]) == 1
    assert json.loads(capsys.readouterr().out)["code"] == "server_unavailable"


def test_a_long_plan_does_not_block_the_event_loop(tight_server):
    """While a worker plans (up to its budget), /health keeps answering at once."""
    slow = slow_request()
    with ThreadPoolExecutor(2) as pool:
        futures = [pool.submit(_post, tight_server, slow) for _ in range(2)]  # both busy
        time.sleep(plan_speeds().budget_s / 4)
        for _ in range(5):
            assert httpx.get(tight_server + "/health", timeout=5).status_code == 200
        assert all(f.result().status_code == 503 for f in futures)
