"""The SDK without a network: the async client on the ASGI app, retries on a mock transport,
and the import-weight promise."""

from __future__ import annotations

import asyncio
import base64
import json
import socket
import subprocess
import sys

import httpx
import msgpack
import numpy as np
import pytest
from scipy.interpolate import CubicSpline

from vsplan.client import (
    AsyncPlannerClient,
    MalformedResponse,
    Plan,
    PlannerClient,
    PlannerError,
    PlanRejected,
    PlanTimeout,
    ResponseLost,
    ServerUnavailable,
    build_request,
    camera_from_matrix,
    decode_array,
)
from vsplan.client import planner_client as sdk

from conftest import load_scene, request_of


def plan_in_process(request):
    """The in-process plan (imported late: the SDK's own tests need neither the planner nor
    the server)."""
    from vsplan.planner.pipeline import plan

    return plan(request)


def create_app(settings=None):
    from vsplan.server.app import create_app as factory

    return factory(settings if settings is not None else Settings())


def Settings(**kwargs):  # the server's settings, imported late
    from vsplan.server.settings import Settings as cls

    return cls(**kwargs)


def test_importing_the_sdk_loads_no_heavy_module():
    code = (
        "import sys, vsplan.client; "
        "print([m for m in ('casadi', 'pinocchio', 'fastapi', 'matplotlib', "
        "'vsplan.planner', 'vsplan.server') if m in sys.modules])"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_async_client_on_the_asgi_app_matches_the_in_process_plan():
    scene = load_scene("hard-2-001")
    app = create_app(Settings())

    async def go():
        transport = httpx.ASGITransport(app=app)
        async with AsyncPlannerClient("http://vsplan", transport=transport) as c:
            assert (await c.health())["status"] == "ok"
            return await c.plan(
                scene["camera"],
                scene["initial"],
                scene["desired"],
                plane=scene["plane"],
                occlusions=scene["occlusions"],
            )

    p = asyncio.run(go())
    ref = plan_in_process(request_of(scene))
    np.testing.assert_array_equal(p.features, ref.features)
    np.testing.assert_array_equal(p.times, ref.times)
    t = np.linspace(0, p.duration, 50)
    np.testing.assert_allclose(p.s(t).reshape(50, -1), ref.timing.features(t), atol=1e-9)


@pytest.mark.parametrize(
    "bad",
    [
        {"dtype": "<f4", "shape": [2], "data": "AAAAAAAAAAA="},  # not float64
        {"dtype": "<f8", "shape": [2], "data": "AAAAAAAA8D8="},  # 8 bytes for 2 floats
        {"dtype": "<f8", "shape": [1], "data": "not base64!"},
        {"dtype": "<f8", "data": "AAAAAAAA8D8="},  # no shape
        {"dtype": "<f8", "shape": [2], "data": bytes(8)},  # raw bytes, too few
        {"dtype": "<f8", "shape": [1], "data": [0.0]},  # neither text nor bytes
    ],
)
def test_malformed_encoded_arrays_are_errors_not_garbage(bad):
    with pytest.raises((ValueError, KeyError)):
        decode_array(bad)


def test_decode_array_round_trips_any_float64_array():
    import base64

    a = np.random.default_rng(3).normal(size=(4, 5, 6)) * 10.0 ** np.arange(6)
    enc = {
        "dtype": "<f8",
        "shape": list(a.shape),
        "data": base64.b64encode(a.astype("<f8").tobytes()).decode(),
    }
    np.testing.assert_array_equal(decode_array(enc), a)
    np.testing.assert_array_equal(decode_array(a.tolist()), a)
    raw = decode_array(enc | {"data": a.astype("<f8").tobytes()})  # MessagePack's bin
    np.testing.assert_array_equal(raw, a)
    assert raw.flags.writeable


def test_plan_json_refuses_an_unknown_encoding():
    with (
        PlannerClient(
            "http://vsplan", transport=httpx.MockTransport(lambda r: httpx.Response(500))
        ) as c,
        pytest.raises(ValueError, match="arrays"),
    ):
        c.plan_json({}, arrays="hex")


def test_build_request_accepts_arrays_and_camera_objects():
    from vsplan.planner.camera import Camera

    scene = load_scene("paper-like")
    body = build_request(
        Camera.from_dict(scene["camera"]),
        np.array(scene["initial"]),
        np.array(scene["desired"]),
        plane=np.array([0, 1, 2, 3]),
        step=0.02,
    )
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


def test_a_502_with_retry_after_is_retried_and_can_succeed():
    body = plan_document(arrays="lists")
    answers = iter(
        [httpx.Response(502, headers={"retry-after": "0"}), httpx.Response(200, json=body)]
    )
    transport, calls = _counting(lambda request: next(answers))
    with PlannerClient("http://x", transport=transport, backoff=0.0) as c:
        p = c.plan_request({})
    assert len(calls) == 2 and len(p.times) == len(body["times"])


def test_the_sdk_asks_for_msgpack_and_decodes_it_after_a_retry():
    import msgpack

    from vsplan.server.app import _binary_arrays

    ref = plan_in_process(request_of(load_scene("mixed-1-007")))
    packed = msgpack.packb(_binary_arrays(ref.to_dict(arrays=True)))
    answers = iter(
        [
            httpx.Response(
                503,
                headers={"retry-after": "0"},
                json={"detail": {"code": "overloaded", "message": "busy"}},
            ),
            httpx.Response(200, content=packed, headers={"content-type": "Application/MsgPack"}),
        ]
    )
    transport, calls = _counting(lambda request: next(answers))
    with PlannerClient("http://x", transport=transport, backoff=0.0) as c:
        p = c.plan_request(request_of(load_scene("mixed-1-007")))
    assert [r.headers["accept"] for r in calls] == ["application/msgpack"] * 2
    assert "arrays" not in calls[0].url.params
    np.testing.assert_array_equal(p.features, ref.features)
    np.testing.assert_array_equal(p.times, ref.times)


def test_a_garbled_msgpack_plan_is_an_error_not_garbage():
    transport, calls = _counting(
        lambda request: httpx.Response(
            200, content=b"\xc1\x00", headers={"content-type": "application/msgpack"}
        )
    )
    with PlannerClient("http://x", transport=transport) as c:
        with pytest.raises(MalformedResponse):  # a ServerUnavailable, never retried
            c.plan_request({})
    assert len(calls) == 1


def test_rejections_and_plan_timeouts_are_not_retried():
    reject = httpx.Response(
        422,
        json={"detail": {"code": "planning_failed", "reason": "local_minimum", "message": "stuck"}},
    )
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
    err = httpx.Response(
        422,
        json={
            "detail": [{"loc": ["body", "camera", "fx"], "msg": "Input should be greater than 0"}]
        },
    )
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


@pytest.mark.parametrize(
    "accept, msgpack_wanted",
    [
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
    ],
)
def test_accept_header_negotiation(accept, msgpack_wanted):
    from vsplan.server.app import wants_msgpack

    assert wants_msgpack(accept) is msgpack_wanted


def test_arrays_of_any_shape_and_dtype_pack_faithfully():
    import msgpack

    from vsplan.server.app import _binary_arrays

    for a in (
        np.float64(2.5) * np.ones(()),
        np.arange(6).reshape(2, 3),
        np.asfortranarray(np.random.default_rng(1).normal(size=(3, 4))),
        np.arange(12.0)[::3],
        np.array([1.0, 2.0], dtype=">f8"),
        np.zeros((0, 2)),
    ):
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
    lines = [json.loads(rec.getMessage()) for rec in caplog.records if rec.name == "vsplan.access"]
    plan_line = next(x for x in lines if x["path"] == "/plan")
    assert plan_line["status"] == 200 and plan_line["method"] == "POST"
    assert plan_line["planning_ms"] == pytest.approx(
        r.json()["diagnostics"]["planning_ms"], abs=1e-3
    )
    assert plan_line["duration_ms"] >= plan_line["planning_ms"]


def test_settings_come_from_vsplan_environment_variables():
    from vsplan.server.settings import Settings, SettingsError

    s = Settings.from_env(
        {"VSPLAN_PORT": "9001", "VSPLAN_TIMEOUT_S": "2.5", "VSPLAN_WORKERS": "3", "OTHER": "x"}
    )
    assert (s.port, s.timeout_s, s.workers, s.host) == (9001, 2.5, 3, "127.0.0.1")
    assert Settings.from_env(s.to_env()) == s
    for bad in ({"VSPLAN_PORT": "eighty"}, {"VSPLAN_WORKERS": "0"}, {"VSPLAN_LOG_LEVEL": "loud"}):
        with pytest.raises(SettingsError):
            Settings.from_env(bad)


def test_dockerfile_stages_and_arguments():
    """The Dockerfile's shape (its real build and run are .ci/docker_image's): every stage
    from ``BASE_IMAGE`` (default the slim Python 3.11 image), a ``WHEELHOUSE`` argument
    installed with --no-index, a final stage that copies only the environment, runs as
    ``vsplan`` and serves on 0.0.0.0 at ``VSPLAN_PORT``, no test extras anywhere."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    docker = (root / "Dockerfile").read_text()
    lines = [ln.strip() for ln in docker.splitlines() if ln.strip() and not ln.startswith("#")]
    froms = [ln for ln in lines if ln.startswith("FROM ")]
    assert lines.index("ARG BASE_IMAGE=python:3.11-slim") < lines.index(froms[0])
    assert froms == ["FROM ${BASE_IMAGE} AS build", "FROM ${BASE_IMAGE}"]
    final = lines[lines.index(froms[1]) :]
    assert "COPY --from=build /opt/vsplan /opt/vsplan" in final
    assert not [ln for ln in final if ln.startswith("COPY") and "--from=build" not in ln]
    assert final.index("USER vsplan") < final.index('CMD ["vsplan", "serve"]')
    assert any("VSPLAN_HOST=0.0.0.0" in ln for ln in final)
    assert "ARG WHEELHOUSE=" in lines and '--no-index --find-links "/src/$WHEELHOUSE"' in docker
    assert "[test]" not in "\n".join(lines) and "VSPLAN_PORT" in docker.split("HEALTHCHECK")[1]


# -- the SDK's hardening: mock transports only, no planner, no server ---------------------
def _encode(a, arrays):
    a = np.ascontiguousarray(a, dtype="<f8")
    if arrays == "numpy":
        return a
    if arrays == "lists":
        return a.tolist()
    data = a.tobytes()
    return {
        "dtype": "<f8",
        "shape": list(a.shape),
        "data": data if arrays == "binary" else base64.b64encode(data).decode(),
    }


def plan_document(n_samples=5, n_marks=3, seed=0, arrays="lists"):
    """A plan document of the contract, built without the planner: random samples and the
    natural cubic splines through them (scipy), in the ``arrays`` encoding (or "numpy")."""
    rng = np.random.default_rng(seed)
    times = np.cumsum(np.r_[0.0, rng.uniform(0.02, 0.1, n_samples - 1)])
    features = rng.uniform(50.0, 450.0, (n_samples, n_marks, 2))
    rho = rng.uniform(0.5, 2.0, (n_samples, n_marks))
    path = rng.normal(size=(n_samples, 6)) * np.linspace(1.0, 0.0, n_samples)[:, None]
    s = CubicSpline(times, features.reshape(n_samples, -1), bc_type="natural")
    r = CubicSpline(times, rho, bc_type="natural")
    return {
        "status": "ok",
        "method": "potential_field",
        "times": _encode(times, arrays),
        "features": _encode(features, arrays),
        "rho": _encode(rho, arrays),
        "camera_path": _encode(path, arrays),
        "spline": {
            "breaks": _encode(s.x, arrays),
            "features_coefficients": _encode(s.c, arrays),
            "rho_coefficients": _encode(r.c, arrays),
        },
        "reconstruction": {
            "rotation": np.eye(3).tolist(),
            "translation": [0.1, 0, 0],
            "plane": [0, 1, 2],
            "residual_px": 0.1,
            "method": "essential",
        },
        "diagnostics": {"iterations": 12, "planning_ms": 3.5, "refinement": None},
        "warnings": ["a warning"],
    }


def _msgpack_answer(doc, status=200, **headers):
    return httpx.Response(
        status,
        content=msgpack.packb(doc),
        headers={"content-type": "application/msgpack", **headers},
    )


@pytest.fixture
def sleeps(monkeypatch):
    """The pauses the client takes between attempts, recorded instead of slept."""
    taken = []

    async def async_sleep(seconds):
        taken.append(seconds)

    monkeypatch.setattr(sdk, "_sleep", taken.append)
    monkeypatch.setattr(sdk, "_async_sleep", async_sleep)
    return taken


def test_the_exception_tree():
    for cls in (PlanRejected, PlanTimeout, ServerUnavailable):
        assert issubclass(cls, PlannerError)
    for cls in (ResponseLost, MalformedResponse):
        assert issubclass(cls, ServerUnavailable)
    assert not issubclass(PlanTimeout, ServerUnavailable)


_NOT_SENT = [
    lambda r: httpx.ConnectError("refused", request=r),
    lambda r: httpx.ConnectTimeout("connect timed out", request=r),
    lambda r: httpx.PoolTimeout("no free connection", request=r),
    lambda r: ConnectionRefusedError(111, "Connection refused"),
]
_SENT = [
    lambda r: httpx.ReadTimeout("read timed out", request=r),
    lambda r: httpx.ReadError("reset by peer", request=r),
    lambda r: httpx.RemoteProtocolError("server disconnected", request=r),
    lambda r: httpx.WriteError("broken pipe", request=r),
    lambda r: httpx.WriteTimeout("write timed out", request=r),
    lambda r: httpx.CloseError("close failed", request=r),
    lambda r: ConnectionResetError(104, "Connection reset by peer"),
    lambda r: OSError("the transport failed"),
]


def _raising(make):
    def handler(request):
        raise make(request)

    return handler


@pytest.mark.parametrize("make", _NOT_SENT)
def test_a_request_that_never_left_is_retried_with_backoff(make, sleeps):
    transport, calls = _counting(_raising(make))
    with PlannerClient("http://x", transport=transport, retries=2, backoff=0.25) as c:
        with pytest.raises(ServerUnavailable) as info:
            c.plan_request({})
    assert not isinstance(info.value, ResponseLost)
    assert len(calls) == 3 and sleeps == [0.25, 0.5]


@pytest.mark.parametrize("make", _SENT)
def test_a_lost_answer_is_never_retried(make, sleeps):
    """The plan may be running: a second copy would double the load of a busy server."""
    transport, calls = _counting(_raising(make))
    with PlannerClient("http://x", transport=transport, retries=3, backoff=0.0) as c:
        with pytest.raises(ResponseLost, match="answer was lost"):
            c.plan_request({})
    assert len(calls) == 1 and sleeps == []


@pytest.mark.parametrize(
    "header, pause",
    [
        ("2", 2.0),
        ("0.5", 0.5),
        ("0", 0.0),
        ("30", 5.0),  # capped at max_retry_after
        ("Wed, 21 Oct 2015 07:28:00 GMT", 0.1),  # a date: exponential back-off
        ("-1", 0.1),
        ("soon", 0.1),
        ("9" * 400, 0.1),
    ],
)
def test_retry_after_is_honored_up_to_the_cap(header, pause, sleeps):
    answers = iter(
        [
            httpx.Response(
                503,
                headers={"retry-after": header},
                json={"detail": {"code": "overloaded", "message": "busy"}},
            ),
            _msgpack_answer(plan_document(arrays="binary")),
        ]
    )
    transport, calls = _counting(lambda r: next(answers))
    with PlannerClient("http://x", transport=transport, backoff=0.1) as c:
        p = c.plan_request({})
    assert len(calls) == 2 and sleeps == [pause] and len(p.times) == 5


@pytest.mark.parametrize("status", [502, 503, 504])
def test_gateway_errors_with_retry_after_are_retried_until_the_retries_run_out(status, sleeps):
    transport, calls = _counting(lambda r: httpx.Response(status, headers={"retry-after": "1"}))
    with PlannerClient("http://x", transport=transport, retries=2) as c:
        with pytest.raises(ServerUnavailable) as info:
            c.plan_request({})
    assert len(calls) == 3 and sleeps == [1.0, 1.0]
    assert info.value.status == status and info.value.retry_after == 1.0


def test_an_overloaded_503_without_retry_after_backs_off(sleeps):
    busy = httpx.Response(503, json={"detail": {"code": "overloaded", "message": "busy"}})
    transport, calls = _counting(lambda r: busy)
    with PlannerClient("http://x", transport=transport, retries=1, backoff=0.2) as c:
        with pytest.raises(ServerUnavailable) as info:
            c.plan_request({})
    assert len(calls) == 2 and sleeps == [0.2]
    assert info.value.code == "overloaded" and "busy" in str(info.value)


@pytest.mark.parametrize(
    "answer",
    [
        httpx.Response(502),
        httpx.Response(503, text="Service Unavailable"),
        httpx.Response(504),
        httpx.Response(500, json={"detail": "crash"}),
        httpx.Response(501),
        httpx.Response(307, headers={"location": "https://elsewhere/plan"}),
    ],
)
def test_other_server_failures_are_not_retried(answer, sleeps):
    """Without Retry-After a gateway error may hide a plan that ran, or still runs."""
    transport, calls = _counting(lambda r: answer)
    with PlannerClient("http://x", transport=transport, retries=3) as c:
        with pytest.raises(ServerUnavailable) as info:
            c.plan_request({})
    assert len(calls) == 1 and sleeps == [] and info.value.status == answer.status_code
    assert not isinstance(info.value, ResponseLost | MalformedResponse)


@pytest.mark.parametrize(
    "answer, error",
    [
        (
            httpx.Response(
                503,
                headers={"retry-after": "1"},
                json={"detail": {"code": "timeout", "message": "over budget"}},
            ),
            PlanTimeout,
        ),
        (
            httpx.Response(429, headers={"retry-after": "1"}, json={"detail": "slow down"}),
            PlanRejected,
        ),
        (
            httpx.Response(
                422,
                headers={"retry-after": "1"},
                json={"detail": {"code": "invalid_input", "message": "m"}},
            ),
            PlanRejected,
        ),
    ],
)
def test_plan_timeouts_and_4xx_are_never_retried_even_with_retry_after(answer, error, sleeps):
    transport, calls = _counting(lambda r: answer)
    with PlannerClient("http://x", transport=transport, retries=3) as c:
        with pytest.raises(error):
            c.plan_request({})
    assert len(calls) == 1 and sleeps == []


def test_the_async_client_follows_the_same_retry_policy(sleeps):
    async def go(handler, **kwargs):
        transport, calls = _counting(handler)
        async with AsyncPlannerClient("http://x", transport=transport, **kwargs) as c:
            try:
                return await c.plan_request({}), len(calls)
            except PlannerError as exc:
                return exc, len(calls)

    err, n = asyncio.run(go(_raising(_NOT_SENT[0]), retries=2, backoff=0.5))
    assert type(err) is ServerUnavailable and n == 3 and sleeps == [0.5, 1.0]
    sleeps.clear()
    err, n = asyncio.run(go(_raising(_SENT[0]), retries=2))
    assert isinstance(err, ResponseLost) and n == 1 and sleeps == []
    answers = iter(
        [
            httpx.Response(503, headers={"retry-after": "3"}),
            _msgpack_answer(plan_document(arrays="binary")),
        ]
    )
    p, n = asyncio.run(go(lambda r: next(answers)))
    assert n == 2 and sleeps == [3.0] and len(p.times) == 5
    timeout = httpx.Response(503, json={"detail": {"code": "timeout", "message": "slow"}})
    err, n = asyncio.run(go(lambda r: timeout))
    assert isinstance(err, PlanTimeout) and n == 1


def _answer(status, body=None, content=None, media="application/json"):
    if content is None:
        content = msgpack.packb(body) if "msgpack" in media else json.dumps(body).encode()
    return httpx.Response(status, content=content, headers={"content-type": media})


@pytest.mark.parametrize(
    "answer, code, message",
    [
        (_answer(422, {"detail": [1]}), "schema_violation", "invalid request"),
        (_answer(422, {"detail": ["bad"]}), "schema_violation", "invalid request"),
        (_answer(422, {"detail": [{"loc": 3, "msg": "no"}]}), "schema_violation", "[3]: no"),
        (_answer(422, {"detail": [{"loc": None, "msg": "no"}]}), "schema_violation", "no"),
        (_answer(422, {"detail": [{"loc": "camera", "msg": 7}]}), "schema_violation", "camera: 7"),
        (_answer(422, {"detail": []}), "schema_violation", "invalid request"),
        (_answer(400, {"detail": "Expecting value: line 1"}), "error", "Expecting value"),
        (_answer(400, {"detail": 42}), "error", "42"),
        (_answer(400, {"detail": None}), "error", "null"),
        (_answer(422, [1, 2]), "error", "[1, 2]"),
        (
            _answer(413, content=b"<html>Request Entity Too Large</html>", media="text/html"),
            "error",
            "Too Large",
        ),
        (_answer(413, content=b""), "error", "HTTP 413"),
        (
            _answer(
                422,
                {"detail": {"code": "invalid_input", "message": "m", "field": "initial[2]"}},
                media="application/msgpack",
            ),
            "invalid_input",
            "m",
        ),
        (_answer(422, content=b"\xc1", media="application/msgpack"), "error", ""),
        (_answer(422, {"detail": {"code": 5, "message": None, "field": 3}}), "error", "HTTP 422"),
        (
            _answer(415, {"detail": {"code": "unsupported_media_type", "message": "JSON only"}}),
            "unsupported_media_type",
            "JSON only",
        ),
        (_answer(400, {"code": "invalid_json", "message": "bare"}), "invalid_json", "bare"),
    ],
)
def test_any_4xx_body_becomes_plan_rejected(answer, code, message):
    with PlannerClient("http://x", transport=httpx.MockTransport(lambda r: answer)) as c:
        for call in (c.plan_request, c.plan_json):
            with pytest.raises(PlanRejected) as info:
                call({})
            e = info.value
            assert e.status == answer.status_code and e.code == code and message in e.message
            assert e.field is None or isinstance(e.field, str)
            assert e.reason is None or isinstance(e.reason, str)


def test_rejections_keep_every_key_of_the_error_object():
    detail = {
        "code": "too_expensive",
        "message": "too many samples",
        "field": None,
        "reason": None,
        "limit": "samples",
        "value": 2.0e6,
        "maximum": 1.0e6,
    }
    answer = httpx.Response(422, json={"detail": detail})
    with PlannerClient("http://x", transport=httpx.MockTransport(lambda r: answer)) as c:
        with pytest.raises(PlanRejected) as info:
            c.plan_request({})
    e = info.value
    assert (e.code, e.status, e.field, e.reason) == ("too_expensive", 422, None, None)
    assert (e.details["limit"], e.details["value"], e.details["maximum"]) == (
        "samples",
        2.0e6,
        1.0e6,
    )


def test_a_schema_violation_names_the_field_as_the_contract_does():
    err = httpx.Response(
        422,
        json={
            "detail": [{"loc": ["body", "initial", 4, 0], "msg": "Input should be a finite number"}]
        },
    )
    with PlannerClient("http://x", transport=httpx.MockTransport(lambda r: err)) as c:
        with pytest.raises(PlanRejected) as info:
            c.plan_request({})
    assert info.value.field == "initial[4][0]"
    assert info.value.message == "initial[4][0]: Input should be a finite number"


@pytest.mark.parametrize(
    "answer",
    [
        _answer(200, content=b"<html>ok</html>", media="text/html"),
        _answer(200, content=b""),
        _answer(200, [1, 2, 3]),
        _answer(200, "a plan"),
        _answer(200, None),
        _answer(200, content=b"\xc1\x00", media="application/msgpack"),
        _answer(200, [1, 2], media="application/msgpack"),
        _answer(200, content=msgpack.packb({"a": 1}) + b"extra", media="application/msgpack"),
        _answer(200, content=b"\x81\x01\x02", media="application/msgpack"),  # an int key
        _answer(201, {"status": "ok"}),
        _answer(204, content=b""),
    ],
)
def test_a_success_that_is_not_a_plan_is_malformed(answer):
    with PlannerClient("http://x", transport=httpx.MockTransport(lambda r: answer)) as c:
        for call in (c.plan_request, c.plan_json):
            with pytest.raises(MalformedResponse):
                call({})


@pytest.mark.parametrize(
    "answer",
    [
        _answer(200, content=b"not json", media="text/plain"),
        _answer(200, {"status": "ok"}, media="application/msgpack"),
        _answer(200, ["ok"]),
        _answer(200, "ok"),
        _answer(200, content=b'{"status": "ok"', media="application/json"),
    ],
)
def test_health_on_a_body_that_is_not_a_json_object_is_malformed(answer):
    with PlannerClient("http://x", transport=httpx.MockTransport(lambda r: answer)) as c:
        with pytest.raises(MalformedResponse, match="health"):
            c.health()


def test_health_answers():
    answers = {
        "ok": _answer(200, {"status": "ok", "version": "1"}),
        "busy": _answer(503, {"detail": {"code": "overloaded", "message": "busy"}}),
    }
    for name, expected in (("ok", None), ("busy", 503)):
        transport = httpx.MockTransport(lambda r, name=name: answers[name])
        with PlannerClient("http://x", transport=transport) as c:
            if expected is None:
                assert c.health() == {"status": "ok", "version": "1"}
            else:
                with pytest.raises(ServerUnavailable) as info:
                    c.health()
                assert info.value.status == 503 and info.value.code == "overloaded"


_ODD_FAILURES = [
    lambda r: httpx.DecodingError("bad gzip", request=r),
    lambda r: httpx.TooManyRedirects("loop", request=r),
    lambda r: httpx.InvalidURL("bad url"),
    lambda r: httpx.UnsupportedProtocol("gopher", request=r),
    lambda r: httpx.LocalProtocolError("bad header", request=r),
    lambda r: httpx.ProxyError("proxy down", request=r),
    lambda r: httpx.HTTPError("anything"),
    lambda r: httpx.StreamConsumed(),
    lambda r: httpx.CookieConflict("two cookies"),
    lambda r: OSError(5, "I/O error"),
    lambda r: socket.gaierror(-2, "Name or service not known"),
    lambda r: TimeoutError("timed out"),
    *_NOT_SENT,
    *_SENT,
]


@pytest.mark.parametrize("make", _ODD_FAILURES)
def test_whatever_the_network_does_only_planner_errors_escape(make, sleeps):
    handler = _raising(make)
    with PlannerClient("http://x", transport=httpx.MockTransport(handler), retries=1) as c:
        for call in (c.plan_request, c.plan_json, lambda _: c.health()):
            with pytest.raises(PlannerError):
                call({})

    async def go():
        async with AsyncPlannerClient(
            "http://x", transport=httpx.MockTransport(handler), retries=1
        ) as c:
            for call in (c.plan_request, c.plan_json, lambda _: c.health()):
                with pytest.raises(PlannerError):
                    await call({})

    asyncio.run(go())


def test_a_decoding_error_is_a_malformed_answer_not_retried(sleeps):
    transport, calls = _counting(_raising(_ODD_FAILURES[0]))
    with PlannerClient("http://x", transport=transport) as c, pytest.raises(MalformedResponse):
        c.plan_request({})
    assert len(calls) == 1


@pytest.mark.parametrize("arrays", ["lists", "base64", "binary"])
def test_a_plan_of_the_contract_in_any_encoding_becomes_a_plan(arrays):
    doc = plan_document(n_samples=7, n_marks=4, seed=5, arrays=arrays)
    answer = _msgpack_answer(doc) if arrays == "binary" else httpx.Response(200, json=doc)
    with PlannerClient("http://x", transport=httpx.MockTransport(lambda r: answer)) as c:
        p = c.plan_request({})
    assert p.times.shape == (7,) and p.features.shape == (7, 4, 2) and p.n_marks == 4
    np.testing.assert_allclose(p.s(p.times), p.features, atol=1e-9)
    np.testing.assert_allclose(p.rho_at(p.times), p.rho, atol=1e-12)
    assert p.warnings == ("a warning",) and p.method == "potential_field"


def _reverse_breaks(d):
    d["spline"]["breaks"] = d["spline"]["breaks"][::-1]


def _shift_breaks(d):
    d["spline"]["breaks"] = [t + 1e-3 for t in d["spline"]["breaks"]]


def _flatten_features(d):
    d["features"] = np.ravel(d["features"]).tolist()


def _set(path, value):
    def mutate(d):
        *head, last = path
        for k in head:
            d = d[k]
        if value is _DELETE:
            del d[last]
        else:
            d[last] = value(d[last]) if callable(value) else value

    return mutate


_DELETE = object()


@pytest.mark.parametrize(
    "mutate",
    [
        _reverse_breaks,
        _shift_breaks,
        _flatten_features,
        _set(["times"], lambda t: t[::-1]),
        _set(["times"], lambda t: [0.0] * len(t)),
        _set(["times"], lambda t: t[:1]),
        _set(["times"], lambda t: [[x] for x in t]),
        _set(["features"], lambda f: [[[u, v, 0.0] for u, v in row] for row in f]),
        _set(["features"], lambda f: f[:-1]),
        _set(["rho"], lambda r: [row[:-1] for row in r]),
        _set(["camera_path"], lambda c: [row[:5] for row in c]),
        _set(["features", 2, 1, 0], float("nan")),
        _set(["rho", 0, 0], float("inf")),
        _set(["spline", "features_coefficients", 0, 0, 0], float("nan")),
        _set(["spline", "features_coefficients"], lambda c: c[:3]),
        _set(["spline", "rho_coefficients"], lambda c: [p[:-1] for p in c]),
        _set(["spline", "rho_coefficients"], "AAAA"),
        _set(["spline", "breaks"], _DELETE),
        _set(["spline"], _DELETE),
        _set(["spline"], [1, 2]),
        _set(["times"], _DELETE),
        _set(["times"], None),
        _set(["times"], {"dtype": "<f8", "shape": [5], "data": "AAAA"}),
        _set(["features"], "pixels"),
        _set(["method"], "magic"),
        _set(["method"], _DELETE),
        _set(["method"], ["potential_field"]),
        _set(["warnings"], "careful"),
        _set(["warnings"], [1]),
        _set(["reconstruction"], None),
        _set(["diagnostics"], [1]),
        _set(["status"], "error"),
    ],
)
def test_a_plan_that_breaks_the_contract_is_refused(mutate):
    doc = plan_document()
    mutate(doc)
    with pytest.raises(MalformedResponse):
        Plan.from_json(doc)
    answer = _answer(200, doc)  # json.dumps writes NaN and Infinity, orjson refuses them
    with PlannerClient("http://x", transport=httpx.MockTransport(lambda r: answer)) as c:
        with pytest.raises(MalformedResponse):
            c.plan_request({})


def test_a_plan_without_warnings_has_none():
    doc = plan_document()
    del doc["warnings"]
    assert Plan.from_json(doc).warnings == ()


# -- mistakes of the caller: refused before anything is sent -----------------------------
_CAMERA = {
    "fx": 800.0,
    "fy": 800.0,
    "cx": 320.0,
    "cy": 240.0,
    "skew": 0.0,
    "width": 640,
    "height": 480,
}
_PIXELS = [[100.0, 100.0], [200.0, 120.0], [300.0, 200.0], [150.0, 300.0], [400.0, 350.0]]


@pytest.mark.parametrize(
    "change, error, match",
    [
        (
            {"initial": [[100.0, 100.0], [float("nan"), 120.0]] + _PIXELS[2:]},
            ValueError,
            r"initial\[1\]\[0\] is nan: pixels must be finite",
        ),
        ({"desired": np.array(_PIXELS) + [[0.0, np.inf]]}, ValueError, r"desired\[0\]\[1\] is inf"),
        (
            {"initial": np.array(_PIXELS).T},
            ValueError,
            r"^initial must be an \(n, 2\) array of pixels, got shape \(2, 5\); .*transpose",
        ),
        (
            {"desired": [[1.0, 2.0], [3.0]]},
            ValueError,
            r"desired must be an \(n, 2\) array of pixels: the rows have different lengths",
        ),
        ({"initial": [1.0, 2.0]}, ValueError, r"got shape \(2,\)"),
        ({"initial": [["a", "b"]]}, TypeError, "initial must be an"),
        ({"initial": "pixels"}, TypeError, "initial must be an"),
        ({"initial": [[1.0, None]]}, ValueError, "initial must be an"),
        (
            {"camera": np.array([[800.0, 0, 320], [0, 800, 240], [0, 0, 1]])},
            TypeError,
            r"camera_from_matrix\(K, width, height\)",
        ),
        ({"camera": [[800.0, 0, 320], [0, 800, 240], [0, 0, 1]]}, TypeError, "camera_from_matrix"),
        ({"camera": "intrinsics"}, TypeError, "camera must be a dict"),
        ({"camera": _CAMERA | {"fx": float("nan")}}, ValueError, r"camera\.fx must be a finite"),
        ({"plane": [0, 1, 2.5]}, TypeError, r"plane\[2\] must be a mark index"),
        ({"plane": 4}, TypeError, "plane must be a list"),
        ({"occlusions": {"point": 1}}, TypeError, "occlusions must be a list"),
        ({"occlusions": [5]}, TypeError, r"occlusions\[0\] must be a dict"),
        (
            {"occlusions": [{"point": 4, "polygon": [0, 1, 2], "min_distance": np.float64("nan")}]},
            ValueError,
            r"occlusions\[0\]\.min_distance must be a finite number",
        ),
        ({"step": float("inf")}, ValueError, "step must be a finite number"),
        ({"visibility": {"margin": object()}}, TypeError, r"visibility\.margin must be a number"),
        ({"seed": 1j}, TypeError, "seed must be a number"),
    ],
)
def test_caller_mistakes_are_refused_before_sending(change, error, match):
    transport, calls = _counting(lambda r: httpx.Response(500))
    args = {"camera": _CAMERA, "initial": _PIXELS, "desired": _PIXELS} | change
    with PlannerClient("http://x", transport=transport) as c, pytest.raises(error, match=match):
        c.plan(**args)
    assert calls == []


@pytest.mark.parametrize(
    "request_, error",
    [
        ("not a dict", TypeError),
        ([1, 2], TypeError),
        ({"step": float("nan")}, ValueError),
        ({"camera": {"fx": object()}}, TypeError),
    ],
)
def test_plan_request_refuses_what_json_cannot_carry(request_, error):
    transport, calls = _counting(lambda r: httpx.Response(500))
    with PlannerClient("http://x", transport=transport) as c:
        for call in (c.plan_request, c.plan_json):
            with pytest.raises(error):
                call(request_)
    assert calls == []


@pytest.mark.parametrize(
    "kwargs, error",
    [
        ({"base_url": "localhost:8000"}, ValueError),
        ({"base_url": "127.0.0.1:8000"}, ValueError),
        ({"base_url": "ftp://host"}, ValueError),
        ({"base_url": "http://"}, ValueError),
        ({"base_url": ""}, ValueError),
        ({"base_url": 8000}, TypeError),
        ({"timeout": 0}, ValueError),
        ({"timeout": -1.0}, ValueError),
        ({"timeout": float("nan")}, ValueError),
        ({"timeout": "30"}, TypeError),
        ({"timeout": True}, TypeError),
        ({"retries": -1}, ValueError),
        ({"retries": 1.5}, TypeError),
        ({"retries": True}, TypeError),
        ({"backoff": -0.1}, ValueError),
        ({"max_retry_after": -1}, ValueError),
    ],
)
def test_client_arguments_are_checked_at_construction(kwargs, error):
    args = {"base_url": "http://127.0.0.1:8000"} | kwargs
    base_url = args.pop("base_url")
    for cls in (PlannerClient, AsyncPlannerClient):
        with pytest.raises(error, match=next(iter(kwargs))):
            cls(base_url, **args)


def test_good_client_arguments_are_accepted():
    for base in ("http://127.0.0.1:8000", "HTTPS://planner.example/api", "http://[::1]:80"):
        with PlannerClient(base, timeout=None, retries=0, backoff=0) as c:
            assert c.retries == 0
    with PlannerClient("http://x", timeout=float("inf")) as c:
        assert c._http.timeout.read is None


def _plain_types(value):
    """Every leaf of a JSON-like value is a plain Python scalar."""
    if isinstance(value, dict):
        return all(type(k) is str and _plain_types(v) for k, v in value.items())
    if isinstance(value, list):
        return all(_plain_types(v) for v in value)
    return value is None or type(value) in (bool, int, float, str)


def test_numpy_values_become_plain_numbers():
    body = build_request(
        {k: np.float32(v) if isinstance(v, float) else np.int64(v) for k, v in _CAMERA.items()},
        np.array(_PIXELS, dtype=np.float32),
        np.array(_PIXELS, dtype=np.int32),
        plane=np.arange(4),
        step=np.float64(0.02),
        max_iterations=np.int32(500),
        refine=np.bool_(True),
        boundary="clamped",
        visibility={"enabled": np.bool_(True), "margin": np.float64(30.0)},
        occlusions=[
            {
                "point": np.int64(4),
                "polygon": np.array([0, 1, 2]),
                "min_distance": np.float64(5.5),
                "influence": np.array(20.0),
                "weight": (np.float16(1.0),),
            }
        ],
    )
    assert _plain_types(body)
    json.dumps(body, allow_nan=False)
    assert body["plane"] == [0, 1, 2, 3] and body["max_iterations"] == 500
    assert body["occlusions"] == [
        {"point": 4, "polygon": [0, 1, 2], "min_distance": 5.5, "influence": 20.0, "weight": [1.0]}
    ]
    assert body["refine"] is True and body["visibility"] == {"enabled": True, "margin": 30.0}
    assert body["desired"] == _PIXELS and body["camera"]["width"] == 640


def test_camera_from_matrix_projects_as_the_contract_does():
    K = np.array([[812.5, 1.5, 319.0], [0.0, 790.0, 241.5], [0.0, 0.0, 1.0]])
    cam = camera_from_matrix(K, 640, 480)
    assert cam == {
        "fx": 812.5,
        "fy": 790.0,
        "cx": 319.0,
        "cy": 241.5,
        "skew": 1.5,
        "width": 640.0,
        "height": 480.0,
    }
    x, y = np.random.default_rng(7).normal(size=(2, 20))
    u = cam["fx"] * x + cam["skew"] * y + cam["cx"]  # docs/api.md
    v = cam["fy"] * y + cam["cy"]
    np.testing.assert_allclose(np.stack([u, v]), (K @ np.stack([x, y, np.ones(20)]))[:2])
    assert _plain_types(cam)
    no_skew = camera_from_matrix(K * [[1, 0, 1], [1, 1, 1], [1, 1, 1]], 640, 480, skew=2.0)
    assert no_skew["skew"] == 2.0
    assert build_request(cam, _PIXELS, _PIXELS)["camera"] == cam


@pytest.mark.parametrize(
    "K, kwargs, match",
    [
        ([[800, 0, 320], [0, 800, 240], [0, 0, 2]], {}, "last row"),
        ([[800, 0, 320], [0, 800, 240], [0, 1e-3, 1]], {}, "last row"),
        ([[0, 0, 320], [0, 800, 240], [0, 0, 1]], {}, "focal lengths"),
        ([[800, 0, 320], [0, -800, 240], [0, 0, 1]], {}, "focal lengths"),
        ([[800, 0, 320], [5, 800, 240], [0, 0, 1]], {}, r"K\[1, 0\]"),
        ([[800, 0, 320], [0, 800, 240]], {}, "3x3"),
        ([[800, 0, np.nan], [0, 800, 240], [0, 0, 1]], {}, "finite"),
        ([[800, 1, 320], [0, 800, 240], [0, 0, 1]], {"skew": 2.0}, "contradicts"),
        ([[800, 0, 320], [0, 800, 240], [0, 0, 1]], {"width": 0}, "width"),
        ([[800, 0, 320], [0, 800, 240], [0, 0, 1]], {"height": -480}, "height"),
    ],
)
def test_camera_from_matrix_refuses_what_is_not_an_intrinsic_matrix(K, kwargs, match):
    args = {"width": 640, "height": 480} | kwargs
    with pytest.raises(ValueError, match=match):
        camera_from_matrix(K, **args)


def _sdk_plan():
    from vsplan.client import Plan
    from vsplan.planner import plan

    p = plan(request_of(load_scene("mixed-1-007")))
    return p, Plan.from_json(p.to_dict())


def test_sdk_splines_are_the_planners_ppolys():
    from scipy.interpolate import PPoly

    p, sdk = _sdk_plan()
    s, rho = sdk.features_spline, sdk.rho_spline
    assert isinstance(s, PPoly) and isinstance(rho, PPoly)
    np.testing.assert_array_equal(s.c, p.timing.features.c)
    np.testing.assert_array_equal(s.x, p.times)
    np.testing.assert_array_equal(rho.c, p.timing.rho.c)
    s.c[:] = 0.0  # a copy: the plan is untouched
    assert np.abs(sdk.s(0.5)).max() > 0


def test_sdk_evaluation_inside_and_outside_the_plan():
    p, sdk = _sdk_plan()
    T = sdk.duration
    t = np.array([0.0, 0.3 * T, T])
    np.testing.assert_allclose(sdk.s(t), p.s(t), atol=1e-12)
    np.testing.assert_allclose(sdk.s_dot(t), p.s_dot(t), atol=1e-9)
    np.testing.assert_allclose(sdk.s_ddot(t), p.s_ddot(t), atol=1e-6)
    np.testing.assert_allclose(sdk.rho_at(t), p.rho_at(t), atol=1e-12)
    n = sdk.n_marks
    # s_ddot against central differences of s_dot (independent of the derivative PPoly)
    h = 1e-6
    fd = (sdk.s_dot(0.4 * T + h) - sdk.s_dot(0.4 * T - h)) / (2 * h)
    np.testing.assert_allclose(sdk.s_ddot(0.4 * T), fd, rtol=1e-4, atol=1e-3)
    after = np.array([T + 1.0, T + 5.0])
    held = sdk.s(after)
    assert held.shape == (2, n, 2)
    np.testing.assert_allclose(held, np.broadcast_to(sdk.features[-1], held.shape), atol=1e-9)
    assert np.all(sdk.s_dot(after) == 0) and np.all(sdk.s_ddot(-1.0) == 0)
    ext = sdk.s(T + 1.0, outside="extrapolate")
    np.testing.assert_allclose(ext.ravel(), sdk.features_spline(T + 1.0), atol=1e-12)
    assert np.abs(ext - sdk.features[-1]).max() > 1e-6  # scipy's cubic goes on
    np.testing.assert_allclose(
        sdk.rho_at(-0.5, outside="extrapolate"), sdk.rho_spline(-0.5), atol=1e-12
    )
    with pytest.raises(ValueError, match="outside"):
        sdk.s(1.0, outside="clamp")
