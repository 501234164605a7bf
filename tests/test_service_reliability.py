"""A hostile client against a real ``vsplan serve --workers 2`` on loopback, run under an
address-space limit of 6 GiB per process (``ulimit -v``), so that a regression fails these
tests rather than the machine.

Every case is bounded in requests and time.  None may get a 5xx other than 503; each
answers within the time budget plus a generous slack; no response is above the documented
cap; the workers' peak memory stays under the documented figure; ``/health`` keeps
answering.  The parity corpus gets the same decision from ``plan(dict)``, ``vsplan plan``
and ``POST /plan``.
"""

from __future__ import annotations

import json
import os
import socket
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import pytest

from vsplan.cli import main
from vsplan.planner.cost_model import MAX_RESPONSE_BYTES
from vsplan.planner.errors import PlanningError
from vsplan.planner.pipeline import plan
from vsplan.scenes.stress import circle_request, refine_request, repeated_occlusions
from vsplan.server.process_memory import descendants, peak_mib

from conftest import load_scene, request_of, start_serve, stop_serve

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")

#: The server's time budget here, and the slack allowed on top of it for any answer.
BUDGET_S, SLACK_S = 2.0, 5.0
#: Address space per server process (KiB), as `ulimit -v` takes it: 6 GiB.
ULIMIT_KIB = 6 * 1024 * 1024
#: The documented bound on a worker's peak resident memory (docs/service.md), MiB.
WORKER_PEAK_MIB = 2048


def _serve(env_extra: dict[str, str], workers: int):
    env = {k: v for k, v in os.environ.items() if not k.startswith("VSPLAN_")}
    env |= {"VSPLAN_LOG_LEVEL": "warning", **env_extra}
    return start_serve(["--workers", str(workers)], env, ulimit_kib=ULIMIT_KIB)


_stop = stop_serve


@pytest.fixture(scope="module")
def server():
    proc, url = _serve(
        {
            "VSPLAN_TIMEOUT_S": str(BUDGET_S),
            "VSPLAN_HEADER_TIMEOUT_S": "1",
            "VSPLAN_BODY_TIMEOUT_S": "1",
            "VSPLAN_KEEPALIVE_S": "1",
        },
        workers=2,
    )
    yield url, proc
    _stop(proc)


def _post(url: str, body=None, *, content=None, headers=None, timeout=60.0) -> httpx.Response:
    """POST /plan, checking what every answer must satisfy: no 5xx but 503, within the
    budget plus the slack, under the response cap."""
    t0 = time.perf_counter()
    if content is None:
        r = httpx.post(url + "/plan", json=body, headers=headers, timeout=timeout)
    else:
        r = httpx.post(url + "/plan", content=content, headers=headers, timeout=timeout)
    took = time.perf_counter() - t0
    assert r.status_code < 500 or r.status_code == 503, (r.status_code, r.text[:300])
    assert took < BUDGET_S + SLACK_S, took
    assert len(r.content) <= MAX_RESPONSE_BYTES
    if r.status_code != 200:
        detail = r.json()["detail"]
        assert set(detail) >= {"code", "message", "field", "reason"}, detail
        assert len(r.content) < 8192  # an error never echoes the input
    return r


# -- bounded work ---------------------------------------------------------------------------
def test_the_request_that_exhausted_memory_is_refused_before_planning(server):
    url, _ = server
    body = circle_request(step=1e-4)
    assert len(json.dumps(body)) < 100_000  # 81 kB, within every documented limit
    r = _post(url, body)
    assert r.status_code == 422
    d = r.json()["detail"]
    assert d["code"] == "too_expensive" and d["limit"] == "samples"
    assert d["value"] > d["maximum"] == 259 and "samples" in d["message"]


@pytest.mark.parametrize(
    "body",
    [
        pytest.param(lambda: circle_request(step=1e-3), id="circle-256-marks-12800-edges"),
        pytest.param(
            lambda: repeated_occlusions("occlusion-3-013", 1e-3), id="occlusion-3-013-x64"
        ),
        pytest.param(lambda: repeated_occlusions("paper-like", 1e-3), id="paper-like-x64"),
        pytest.param(
            lambda: circle_request(step=1e-3, occlusions=64) | {"refine": True},
            id="refine-too-large",
        ),
    ],
)
def test_heavy_requests_within_the_limits_answer_within_the_budget(server, body):
    url, _ = server
    r = _post(url, body())
    if r.status_code != 200:
        assert r.json()["detail"]["code"] in ("timeout", "too_expensive", "planning_failed")


def test_paper_like_at_the_finest_step_is_too_expensive_not_136_mb(server):
    url, _ = server
    r = _post(url, request_of(load_scene("paper-like"), step=1e-4))
    assert r.status_code == 422 and r.json()["detail"]["code"] == "too_expensive"


def test_the_largest_accepted_plans_stay_under_the_cap(server):
    """A plan of 256 marks near the sample cap (about 240 of at most 259 samples: ~20 MB of
    JSON lists), in all three encodings."""
    url, _ = server
    body = circle_request(step=5.5e-4, occlusions=0)
    sizes = {}
    for name, headers, params in (
        ("lists", None, ""),
        ("base64", None, "?arrays=base64"),
        ("msgpack", {"accept": "application/msgpack"}, ""),
    ):
        r = httpx.post(url + "/plan" + params, json=body, headers=headers, timeout=60)
        assert r.status_code in (200, 503), r.text[:300]
        assert len(r.content) <= MAX_RESPONSE_BYTES
        if r.status_code == 200:
            sizes[name] = len(r.content)
    if "lists" in sizes:
        assert sizes["lists"] > 16 * 1024 * 1024  # near the cap indeed


# -- what used to be a 500 --------------------------------------------------------------------
@pytest.mark.parametrize(
    "raw",
    [
        b'{"\\ud800": 1}',  # a lone surrogate escape in a key
        b'{"camera": "\\udfff"}',  # ... in a value
        b'{"\xed\xa0\x80": 1}',  # raw WTF-8 bytes of a surrogate
        b"\xff\xfe{}",  # not UTF-8
        b"not json",
        b'{"camera": NaN}',
        b"[" * 5000 + b"]" * 5000,  # nesting beyond the parser's depth
    ],
    ids=["surrogate-key", "surrogate-value", "wtf8", "not-utf8", "not-json", "nan", "deep"],
)
def test_what_is_not_json_is_400(server, raw):
    url, _ = server
    r = _post(url, content=raw, headers={"content-type": "application/json"})
    assert r.status_code == 400 and r.json()["detail"]["code"] == "invalid_json"


@pytest.mark.parametrize(
    "key, value", [("fx", 1e-310), ("fy", 2e-308), ("fx", 0.5), ("width", 1e-300)]
)
def test_degenerate_intrinsics_are_422_not_500(server, key, value):
    url, _ = server
    body = request_of(load_scene("mixed-1-007"))
    body["camera"][key] = value
    r = _post(url, body)
    assert r.status_code == 422 and r.json()["detail"]["field"] == f"camera.{key}"


def test_a_body_of_60000_unknown_keys_is_a_short_422_and_health_answers(server):
    url, _ = server
    body = request_of(load_scene("mixed-1-007")) | {f"k{i:05d}": i for i in range(60_000)}
    text = json.dumps(body).encode()
    assert 900_000 < len(text) < 1 << 20
    with ThreadPoolExecutor(4) as pool:
        futures = [
            pool.submit(_post, url, content=text, headers={"content-type": "application/json"})
            for _ in range(4)
        ]
        for _ in range(5):
            assert httpx.get(url + "/health", timeout=5).status_code == 200
        for f in futures:
            r = f.result()
            assert r.status_code == 422 and "60000 in all" in r.json()["detail"]["message"]


def test_a_megabyte_of_wrong_input_is_not_echoed(server):
    url, _ = server
    body = request_of(load_scene("mixed-1-007"))
    body["camera"]["fx"] = "8" * 900_000
    r = _post(url, body)
    assert r.status_code == 422 and r.json()["detail"]["field"] == "camera.fx"


# -- status codes -------------------------------------------------------------------------
def test_a_chunked_body_over_the_limit_is_413(server):
    url, _ = server

    def chunks():
        for _ in range(40):
            yield b" " * 65536

    r = _post(url, content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 413 and r.json()["detail"]["code"] == "payload_too_large"


def test_a_declared_body_over_the_limit_is_413(server):
    url, _ = server
    r = _post(url, content=b" " * ((1 << 20) + 1), headers={"content-type": "application/json"})
    assert r.status_code == 413


@pytest.mark.parametrize(
    "ctype", ["text/plain", "application/x-www-form-urlencoded", "multipart/form-data; boundary=x"]
)
def test_a_wrong_content_type_is_415(server, ctype):
    url, _ = server
    r = _post(
        url,
        content=json.dumps(request_of(load_scene("mixed-1-007"))),
        headers={"content-type": ctype},
    )
    assert r.status_code == 415 and r.json()["detail"]["code"] == "unsupported_media_type"


def test_no_content_type_is_read_as_json(server):
    url, _ = server
    r = _post(url, content=json.dumps(request_of(load_scene("mixed-1-007"))).encode())
    assert r.status_code == 200


def test_unknown_paths_and_methods_have_the_one_error_shape(server):
    url, _ = server
    r = httpx.get(url + "/nowhere")
    assert r.status_code == 404 and r.json()["detail"]["code"] == "not_found"
    r = httpx.get(url + "/plan")
    assert r.status_code == 405 and r.json()["detail"]["code"] == "method_not_allowed"


# -- connections --------------------------------------------------------------------------
def _connect(url: str) -> socket.socket:
    host, port = url.removeprefix("http://").split(":")
    s = socket.create_connection((host, int(port)), timeout=10)
    return s


def _read_all(s: socket.socket, limit_s: float) -> tuple[bytes, float]:
    """Everything the server sends until it closes (or ``limit_s`` passes)."""
    t0, data = time.perf_counter(), b""
    s.settimeout(limit_s)
    try:
        while chunk := s.recv(65536):
            data += chunk
    except TimeoutError:
        pass
    return data, time.perf_counter() - t0


def test_a_client_that_never_finishes_its_headers_gets_408_and_is_closed(server):
    url, _ = server
    with _connect(url) as s:
        s.sendall(b"POST /plan HTTP/1.1\r\nHost: x\r\n")  # and then nothing
        data, took = _read_all(s, 10)
    assert data.startswith(b"HTTP/1.1 408") and b"request_timeout" in data
    assert took < 1 + SLACK_S


def test_a_connection_that_sends_nothing_is_closed(server):
    url, _ = server
    with _connect(url) as s:
        data, took = _read_all(s, 10)
    assert took < 1 + SLACK_S and (data == b"" or data.startswith(b"HTTP/1.1 408"))


def test_a_body_that_never_arrives_is_closed(server):
    url, _ = server
    with _connect(url) as s:
        s.sendall(
            b"POST /plan HTTP/1.1\r\nHost: x\r\ncontent-type: application/json\r\n"
            b'content-length: 1000\r\n\r\n{"camera"'
        )
        data, took = _read_all(s, 10)
    assert took < 1 + SLACK_S and b"HTTP/1.1 200" not in data


def test_an_idle_keep_alive_connection_is_closed(server):
    url, _ = server
    with _connect(url) as s:
        s.sendall(b"GET /health HTTP/1.1\r\nHost: x\r\n\r\n")
        data, took = _read_all(s, 10)
    assert data.startswith(b"HTTP/1.1 200") and took < 1 + SLACK_S


def test_health_answers_while_heavy_requests_run(server):
    url, _ = server
    heavy = [repeated_occlusions("occlusion-3-013", 1e-3), circle_request(step=1e-3)] * 2
    with ThreadPoolExecutor(len(heavy)) as pool:
        futures = [pool.submit(_post, url, b) for b in heavy]
        time.sleep(0.2)
        answered = 0
        while not all(f.done() for f in futures):
            assert httpx.get(url + "/health", timeout=5).status_code == 200
            answered += 1
            time.sleep(0.1)
        for f in futures:
            f.result()
    assert answered >= 1


# -- one validator ------------------------------------------------------------------------
def _base() -> dict:
    return request_of(load_scene("mixed-1-007"))


def _variant(change) -> dict:
    body = json.loads(json.dumps(_base()))
    change(body)
    return body


def _set(path: str, value):
    def change(body):
        *keys, last = path.split(".")
        node = body
        for k in keys:
            node = node[int(k)] if isinstance(node, list) else node.setdefault(k, {})
        if isinstance(node, list):
            node[int(last)] = value
        else:
            node[last] = value

    return change


#: Request variants: the documents on which the service and the planner once disagreed,
#: and their neighbors.  Each is planned by plan(dict), `vsplan plan FILE` and POST /plan.
PARITY = {
    "as-is": lambda b: None,
    "fx-string": _set("camera.fx", "800"),
    "fx-int": _set("camera.fx", 800),
    "fx-bool": _set("camera.fx", True),
    "fx-null": _set("camera.fx", None),
    "pixel-strings": _set("initial.0", ["314.0", "285.7"]),
    "pixel-triple": _set("initial.0", [314.0, 285.7, 1.0]),
    "pixel-object": _set("initial.0", {"u": 314.0, "v": 285.7}),
    "plane-string-index": _set("plane", [0, 1, 2, "3"]),
    "plane-float-index": _set("plane", [0, 1, 2, 3.0]),
    "plane-fractional-index": _set("plane", [0, 1, 2, 3.5]),
    "plane-bool-index": _set("plane", [0, 1, 2, True]),
    "plane-null": _set("plane", None),
    "max-iterations-string": _set("max_iterations", "100"),
    "max-iterations-float": _set("max_iterations", 100.0),
    "max-iterations-huge": _set("max_iterations", 2**70),
    "seed-float": _set("seed", 1.5),
    "seed-bool": _set("seed", True),
    "seed-negative": _set("seed", -1),
    "seed-2-63": _set("seed", 2**63),
    "visibility-enabled-yes": _set("visibility.enabled", "yes"),
    "visibility-enabled-1": _set("visibility.enabled", 1),
    "visibility-enabled-false-string": _set("visibility.enabled", "false"),
    "visibility-off-margin-0": _set("visibility", {"enabled": False, "margin": 0}),
    "visibility-off-margin-string": _set("visibility", {"enabled": False, "margin": "a"}),
    "visibility-null": _set("visibility", None),
    "visibility-margin-int": _set("visibility.margin", 40),
    "step-string": _set("step", "0.01"),
    "step-int": _set("step", 0),
    "frame-period-int": _set("frame_period", 1),
    "boundary-upper": _set("boundary", "NATURAL"),
    "boundary-number": _set("boundary", 1),
    "boundary-list": _set("boundary", ["natural"]),
    "refine-1": _set("refine", 1),
    "rescue-string": _set("rescue", "true"),
    "occlusion-point-float": _set("occlusions.0.point", 1.0),
    "occlusion-point-string": _set("occlusions.0.point", "1"),
    "occlusion-extra-key": _set("occlusions.0.color", "red"),
    "occlusions-65": lambda b: b.update(occlusions=b["occlusions"] * 65),
    "occlusions-object": _set("occlusions", {"point": 1}),
    "camera-extra-key": _set("camera.k1", 0.1),
    "camera-skew-null": _set("camera.skew", None),
    "extra-key": _set("color", "red"),
    "initial-object": _set("initial", {"0": [1, 2]}),
    "initial-empty": lambda b: b.update(initial=[], desired=[]),
    "too-many-marks": lambda b: b.update(
        initial=[[1.0 + i % 600, 1.0 + i // 600] for i in range(257)],
        desired=[[1.0 + i % 600, 1.0 + i // 600] for i in range(257)],
    ),
    "max-residual-zero": _set("max_residual_px", 0),
    "mark-outside": _set("initial.3", [-5.0, 100.0]),
}


def _decision_in_process(body: dict) -> str:
    try:
        plan(body)
        return "ok"
    except PlanningError as exc:
        return exc.code


def _decision_cli(body: dict, tmp_path: Path, capsys) -> str:
    f = tmp_path / "request.json"
    f.write_text(json.dumps(body))
    status = main(["plan", str(f)])
    out = json.loads(capsys.readouterr().out)
    return "ok" if status == 0 and out.get("status") == "ok" else out["code"]


def _decision_http(body: dict, url: str) -> str:
    r = _post(url, body)
    return "ok" if r.status_code == 200 else r.json()["detail"]["code"]


@pytest.mark.parametrize("name", sorted(PARITY))
def test_every_entry_point_decides_alike(server, tmp_path, capsys, name):
    url, _ = server
    body = _variant(PARITY[name])
    decisions = (
        _decision_in_process(body),
        _decision_cli(body, tmp_path, capsys),
        _decision_http(body, url),
    )
    assert len(set(decisions)) == 1, decisions


@pytest.mark.parametrize(
    "raw",
    [
        b'{"camera": NaN}',
        b'{"\\ud800": 1}',
        b"\xff\xfe",
        b"[1, 2",
        b"",
        b'"a string"',
        b"[]",
        b"null",
    ],
)
def test_the_cli_and_the_service_read_documents_alike(server, tmp_path, capsys, raw):
    url, _ = server
    f = tmp_path / "request.json"
    f.write_bytes(raw)
    main(["plan", str(f)])
    cli = json.loads(capsys.readouterr().out)["code"]
    r = _post(url, content=raw, headers={"content-type": "application/json"})
    assert r.json()["detail"]["code"] == cli


@pytest.mark.parametrize(
    "raw",
    [
        b"BREW /plan HTTP/1.1\r\nHost: x\r\n\r\n",
        b"POST /plan HTTP/1.1\r\nHost: x\r\ncontent-length: -5\r\n\r\n",
        b"POST /plan HTTP/1.1\r\nHost: x\r\ntransfer-encoding: chunked\r\n\r\nzz\r\n",
        b"GET /health HTTP/9.9\r\nHost: x\r\n\r\n",
    ],
    ids=["method", "negative-length", "bad-chunk", "version"],
)
def test_what_is_not_http_gets_the_one_error_shape(server, raw):
    """Regression: uvicorn's parser answered these with a plain-text 400."""
    url, _ = server
    with _connect(url) as s:
        s.sendall(raw)
        data, _ = _read_all(s, 10)
    head, _, body = data.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 400") and b"application/json" in head
    assert json.loads(body)["detail"]["code"] == "bad_request"


def test_a_trailing_slash_is_404_not_a_redirect(server):
    url, _ = server
    r = httpx.post(url + "/plan/", json={}, timeout=10)
    assert r.status_code == 404 and r.json()["detail"]["code"] == "not_found"


# -- wrong geometry, over HTTP ---------------------------------------------------------
@pytest.mark.parametrize("offset", [0.05, 0.10])
def test_a_false_plane_claim_is_refused_over_http(server, offset):
    """12 marks, plane [0, 1, 2, 3] with mark 3 5-10 % of d* off that plane: once a 200
    with the rotation 1.8 deg and the translation direction 5.7 deg off the truth."""
    from test_plane_claims import _off_plane

    url, _ = server
    r = _post(url, request_of(_off_plane("paper-like", 12, offset)))
    assert r.status_code == 422
    d = r.json()["detail"]
    assert d["code"] == "degenerate_configuration" and d["field"] == "plane"
    assert "mark 3" in d["message"] and "coplanar" in d["message"]


def test_a_small_plane_offset_and_a_face_seen_from_both_sides_are_warned_over_http(server):
    from test_plane_claims import _face_between_the_cameras, _off_plane

    url, _ = server
    r = _post(url, request_of(_off_plane("paper-like", 12, 0.005)))
    assert r.status_code == 200
    assert any("coplanar" in w and "mark 3" in w for w in r.json()["warnings"])
    r = _post(url, request_of(_face_between_the_cameras("paper-like")))
    assert r.status_code == 200
    assert any("opposite sides" in w for w in r.json()["warnings"])


# -- the workers' memory, after everything above -------------------------------------------
def test_z_worker_peak_memory_is_under_the_documented_figure(server):
    """Runs last in this module (pytest keeps file order): the peak resident memory of each
    worker after every heavy request above."""
    url, proc = server
    # the worst accepted requests once more, concurrently, on both workers
    heavy = [
        circle_request(step=1e-3),
        circle_request(step=1e-3, occlusions=32),
        repeated_occlusions("occlusion-3-013", 1e-3),
        repeated_occlusions("paper-like", 1e-3),
        refine_request(128),
        refine_request(64, 32),
        refine_request(96, 16),
    ]
    # the bodies encoded before they are sent: this server reads a body within 1 s
    # (VSPLAN_BODY_TIMEOUT_S), and seven threads encoding up to 1 MB of JSON each at once
    # on a loaded machine could take longer (seen once: "Server disconnected")
    bodies = [json.dumps(b).encode() for b in heavy]
    headers = {"content-type": "application/json"}
    with ThreadPoolExecutor(len(heavy)) as pool:
        list(pool.map(lambda c: _post(url, content=c, headers=headers), bodies))
    peaks = {pid: m for pid in descendants(proc.pid) if (m := peak_mib(pid)) is not None}
    assert peaks and max(peaks.values()) < WORKER_PEAK_MIB, peaks
    for pid in peaks:  # every worker runs under the address-space limit
        limits = Path(f"/proc/{pid}/limits").read_text()
        line = next(x for x in limits.splitlines() if x.startswith("Max address space"))
        assert line.split()[3] == str(ULIMIT_KIB * 1024), line
    print(f"worker peaks (MiB): {peaks}")
