"""The SDK without a network: the async client on the ASGI app, retries on a mock transport,
and the import-weight promise."""

from __future__ import annotations

import asyncio
import subprocess
import sys

import httpx
import numpy as np
import pytest

from vsplan.client import (
    AsyncPlannerClient,
    PlannerClient,
    PlanRejected,
    PlanTimeout,
    ServerUnavailable,
    build_request,
    decode_array,
)
from vsplan.planner.pipeline import plan as plan_in_process
from vsplan.server.app import create_app
from vsplan.server.settings import Settings

from conftest import load_scene, request_of


def test_importing_the_sdk_loads_no_heavy_module():
    code = ("import sys, vsplan.client; "
            "print([m for m in ('casadi', 'pinocchio', 'fastapi', 'matplotlib', "
            "'vsplan.planner', 'vsplan.server') if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "[]"


def test_async_client_on_the_asgi_app_matches_the_in_process_plan():
    scene = load_scene("hard-2-001")
    app = create_app(Settings())

    async def go():
        transport = httpx.ASGITransport(app=app)
        async with AsyncPlannerClient("http://vsplan", transport=transport) as c:
            assert (await c.health())["status"] == "ok"
            return await c.plan(scene["camera"], scene["initial"], scene["desired"],
                                plane=scene["plane"], occlusions=scene["occlusions"])

    p = asyncio.run(go())
    ref = plan_in_process(request_of(scene))
    np.testing.assert_array_equal(p.features, ref.features)
    np.testing.assert_array_equal(p.times, ref.times)
    t = np.linspace(0, p.duration, 50)
    np.testing.assert_allclose(p.s(t).reshape(50, -1), ref.timing.features(t), atol=1e-9)


@pytest.mark.parametrize("bad", [
    {"dtype": "<f4", "shape": [2], "data": "AAAAAAAAAAA="},  # not float64
    {"dtype": "<f8", "shape": [2], "data": "AAAAAAAA8D8="},  # 8 bytes for 2 floats
    {"dtype": "<f8", "shape": [1], "data": "not base64!"},
    {"dtype": "<f8", "data": "AAAAAAAA8D8="},  # no shape
    {"dtype": "<f8", "shape": [2], "data": bytes(8)},  # raw bytes, too few
    {"dtype": "<f8", "shape": [1], "data": [0.0]},  # neither text nor bytes
])
def test_malformed_encoded_arrays_are_errors_not_garbage(bad):
    with pytest.raises((ValueError, KeyError)):
        decode_array(bad)


def test_decode_array_round_trips_any_float64_array():
    import base64

    a = np.random.default_rng(3).normal(size=(4, 5, 6)) * 10.0 ** np.arange(6)
    enc = {"dtype": "<f8", "shape": list(a.shape),
           "data": base64.b64encode(a.astype("<f8").tobytes()).decode()}
    np.testing.assert_array_equal(decode_array(enc), a)
    np.testing.assert_array_equal(decode_array(a.tolist()), a)
    raw = decode_array(enc | {"data": a.astype("<f8").tobytes()})  # MessagePack's bin
    np.testing.assert_array_equal(raw, a)
    assert raw.flags.writeable


def test_plan_json_refuses_an_unknown_encoding():
    with PlannerClient("http://vsplan", transport=httpx.MockTransport(
            lambda r: httpx.Response(500))) as c, pytest.raises(ValueError, match="arrays"):
        c.plan_json({}, arrays="hex")


def test_build_request_accepts_arrays_and_camera_objects():
    from vsplan.planner.camera import Camera

    scene = load_scene("paper-like")
    body = build_request(Camera.from_dict(scene["camera"]), np.array(scene["initial"]),
                         np.array(scene["desired"]), plane=np.array([0, 1, 2, 3]), step=0.02)
    assert body["plane"] == [0, 1, 2, 3] and body["step"] == 0.02
    assert body["initial"] == scene["initial"] and body["camera"]["fx"] == 800.0


def _counting(handler):
    calls = []

    def wrapped(request):
        calls.append(request)
        return handler(request)

    return httpx.MockTransport(wrapped), calls


def test_no_answer_is_retried_then_server_unavailable():
    def refuse(request):
        raise httpx.ConnectError("refused", request=request)

    transport, calls = _counting(refuse)
    with PlannerClient("http://x", transport=transport, retries=2, backoff=0.0) as c:
        with pytest.raises(ServerUnavailable):
            c.plan_request({"camera": {}})
    assert len(calls) == 3


def test_a_502_is_retried_and_can_succeed():
    body = plan_in_process(request_of(load_scene("mixed-1-007"))).to_dict()
    answers = iter([httpx.Response(502), httpx.Response(200, json=body)])
    transport, calls = _counting(lambda request: next(answers))
    with PlannerClient("http://x", transport=transport, backoff=0.0) as c:
        p = c.plan_request({})
    assert len(calls) == 2 and len(p.times) == len(body["times"])


def test_the_sdk_asks_for_msgpack_and_decodes_it_after_a_retry():
    import msgpack

    from vsplan.server.app import _binary_arrays

    ref = plan_in_process(request_of(load_scene("mixed-1-007")))
    packed = msgpack.packb(_binary_arrays(ref.to_dict(arrays=True)))
    answers = iter([httpx.Response(502),
                    httpx.Response(200, content=packed,
                                   headers={"content-type": "Application/MsgPack"})])
    transport, calls = _counting(lambda request: next(answers))
    with PlannerClient("http://x", transport=transport, backoff=0.0) as c:
        p = c.plan_request(request_of(load_scene("mixed-1-007")))
    assert [r.headers["accept"] for r in calls] == ["application/msgpack"] * 2
    assert "arrays" not in calls[0].url.params
    np.testing.assert_array_equal(p.features, ref.features)
    np.testing.assert_array_equal(p.times, ref.times)


def test_a_garbled_msgpack_plan_is_an_error_not_garbage():
    transport, calls = _counting(lambda request: httpx.Response(
        200, content=b"\xc1\x00", headers={"content-type": "application/msgpack"}))
    with PlannerClient("http://x", transport=transport, retries=0) as c:
        with pytest.raises(ServerUnavailable):
            c.plan_request({})


def test_rejections_and_plan_timeouts_are_not_retried():
    reject = httpx.Response(422, json={"detail": {"code": "planning_failed",
                                                   "reason": "local_minimum",
                                                   "message": "stuck"}})
    transport, calls = _counting(lambda request: reject)
    with PlannerClient("http://x", transport=transport, backoff=0.0) as c:
        with pytest.raises(PlanRejected) as info:
            c.plan_request({})
    assert len(calls) == 1 and info.value.reason == "local_minimum"

    timeout = httpx.Response(503, json={"detail": {"code": "timeout", "message": "slow"}})
    transport, calls = _counting(lambda request: timeout)
    with PlannerClient("http://x", transport=transport, backoff=0.0) as c:
        with pytest.raises(PlanTimeout):
            c.plan_request({})
    assert len(calls) == 1


def test_schema_errors_become_plan_rejected_with_the_location():
    err = httpx.Response(422, json={"detail": [{"loc": ["body", "camera", "fx"],
                                                "msg": "Input should be greater than 0"}]})
    with PlannerClient("http://x", transport=httpx.MockTransport(lambda r: err)) as c:
        with pytest.raises(PlanRejected) as info:
            c.plan_request({})
    assert info.value.code == "schema_violation" and "camera.fx" in info.value.message


def _openapi():
    from fastapi.testclient import TestClient

    with TestClient(create_app(Settings())) as c:
        return c.get("/openapi.json").json()


def test_openapi_describes_every_request_field_with_its_default():
    doc = _openapi()
    schemas = doc["components"]["schemas"]
    for model in ("PlanRequestModel", "CameraModel", "VisibilityModel", "OcclusionModel"):
        for name, prop in schemas[model]["properties"].items():
            described = "description" in prop or "$ref" in prop or "allOf" in prop
            assert described, (model, name)
    req = schemas["PlanRequestModel"]["properties"]
    assert req["step"]["default"] == 0.01 and req["frame_period"]["default"] == 0.04
    assert req["max_iterations"]["maximum"] == 100_000
    assert req["initial"]["maxItems"] == 256
    assert "pixels" in schemas["VisibilityModel"]["properties"]["margin"]["description"]
    responses = doc["paths"]["/plan"]["post"]["responses"]
    assert {"200", "400", "413", "422", "503"} <= set(responses)


@pytest.mark.parametrize("accept, msgpack_wanted", [
    ("application/msgpack", True),
    ("Application/MsgPack", True),  # media types are case-insensitive
    ("application/x-msgpack", True),
    ("application/json, application/msgpack;q=0.5", False),
    ("application/msgpack, application/json;q=0.9", True),
    ("application/msgpack;q=0", False),
    ("application/msgpack; q=bad", False),
    ("application/msgpack2", False),
    ("*/*", False),
    ("", False),
])
def test_accept_header_negotiation(accept, msgpack_wanted):
    from vsplan.server.app import wants_msgpack

    assert wants_msgpack(accept) is msgpack_wanted


def test_arrays_of_any_shape_and_dtype_pack_faithfully():
    import msgpack

    from vsplan.server.app import _binary_arrays

    for a in (np.float64(2.5) * np.ones(()), np.arange(6).reshape(2, 3),
              np.asfortranarray(np.random.default_rng(1).normal(size=(3, 4))),
              np.arange(12.0)[::3], np.array([1.0, 2.0], dtype=">f8"), np.zeros((0, 2))):
        back = decode_array(msgpack.unpackb(msgpack.packb(_binary_arrays(a))))
        assert back.shape == a.shape
        np.testing.assert_array_equal(back, a)


def test_access_log_lines_carry_the_planning_time(caplog):
    import json
    import logging

    from fastapi.testclient import TestClient

    caplog.set_level(logging.INFO, logger="vsplan")
    with TestClient(create_app(Settings(timeout_s=3.0))) as c:
        r = c.post("/plan", json=request_of(load_scene("mixed-1-007")))
    assert r.status_code == 200
    started = [rec.getMessage() for rec in caplog.records if rec.name == "vsplan.server"]
    assert any('"timeout_s": 3.0' in m for m in started)  # settings logged at start
    lines = [json.loads(rec.getMessage()) for rec in caplog.records
             if rec.name == "vsplan.access"]
    plan_line = next(x for x in lines if x["path"] == "/plan")
    assert plan_line["status"] == 200 and plan_line["method"] == "POST"
    assert plan_line["planning_ms"] == pytest.approx(r.json()["diagnostics"]["planning_ms"],
                                                     abs=1e-3)
    assert plan_line["duration_ms"] >= plan_line["planning_ms"]


def test_settings_come_from_vsplan_environment_variables():
    from vsplan.server.settings import SettingsError

    s = Settings.from_env({"VSPLAN_PORT": "9001", "VSPLAN_TIMEOUT_S": "2.5",
                           "VSPLAN_WORKERS": "3", "OTHER": "x"})
    assert (s.port, s.timeout_s, s.workers, s.host) == (9001, 2.5, 3, "127.0.0.1")
    assert Settings.from_env(s.to_env()) == s
    for bad in ({"VSPLAN_PORT": "eighty"}, {"VSPLAN_WORKERS": "0"},
                {"VSPLAN_LOG_LEVEL": "loud"}):
        with pytest.raises(SettingsError):
            Settings.from_env(bad)


def test_dockerfile_installs_like_the_readme_and_serves_on_0_0_0_0():
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    docker = (root / "Dockerfile").read_text()
    readme = (root / "README.md").read_text()
    install = 'python3 -m venv .venv && .venv/bin/pip install -e ".[test]"'
    assert install in readme and install in docker
    assert "FROM python:3.11-slim" in docker and "\nUSER vsplan" in docker
    assert "EXPOSE 8000" in docker and "HEALTHCHECK" in docker and "/health" in docker
    assert 'CMD ["vsplan", "serve", "--host", "0.0.0.0"]' in docker
