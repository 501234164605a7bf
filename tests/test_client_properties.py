"""Property-based tests of the SDK (hypothesis, derandomized): ``decode_array`` round-trips
every float64 array in the three encodings and fails only with ``ValueError`` on anything
else; a plan document, however mutated, becomes a Plan that keeps the contract's
invariants or a ``PlannerError``; and no answer of a server makes the client raise
anything but a ``PlannerError``."""

from __future__ import annotations

import base64
import json
import math
from unittest import mock

import httpx
import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from test_client import plan_document

from vsplan.client import (
    MalformedResponse,
    Plan,
    PlannerClient,
    PlannerError,
    PlanRejected,
    PlanTimeout,
    ServerUnavailable,
    decode_array,
)
from vsplan.client import planner_client as sdk
from vsplan.client.plan import METHODS

FAST = settings(
    max_examples=100, derandomize=True, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
FEWER = settings(FAST, max_examples=60)

ARRAY_KEYS = (
    ("times",),
    ("features",),
    ("rho",),
    ("camera_path",),
    ("spline", "breaks"),
    ("spline", "features_coefficients"),
    ("spline", "rho_coefficients"),
)


def _encoded(a: np.ndarray, data: str) -> dict:
    raw = np.ascontiguousarray(a, dtype="<f8").tobytes()
    return {
        "dtype": "<f8",
        "shape": list(a.shape),
        "data": raw if data == "bytes" else base64.b64encode(raw).decode(),
    }


float64_arrays = hnp.arrays(
    np.float64,
    hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=5),
    elements=st.floats(allow_nan=True, allow_infinity=True, width=64),
)


@FAST
@given(float64_arrays)
def test_decode_array_round_trips_every_float64_array_in_the_three_encodings(a):
    for data in ("base64", "bytes"):
        back = decode_array(_encoded(a, data))
        assert back.dtype == np.float64 and back.shape == a.shape
        assert back.tobytes() == a.tobytes()  # bit-identical: NaN payloads, -0.0
        assert back.flags.writeable
    # nested lists cannot carry an empty axis before the last one
    if all(k > 0 for k in a.shape[:-1]):
        back = decode_array(a.tolist())
        assert back.dtype == np.float64 and back.shape == a.shape
        np.testing.assert_array_equal(back, a)


json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats() | st.text(max_size=5),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=4), inner, max_size=3)
    ),
    max_leaves=12,
)
junk = json_values | st.binary(max_size=24)


@st.composite
def mutated_encoded_arrays(draw):
    a = draw(hnp.arrays(np.float64, hnp.array_shapes(min_dims=0, max_dims=3, max_side=4)))
    enc = _encoded(a, draw(st.sampled_from(["base64", "bytes"])))
    raw = np.ascontiguousarray(a, dtype="<f8").tobytes()
    for _ in range(draw(st.integers(1, 3))):
        key = draw(st.sampled_from(["dtype", "shape", "data", "extra"]))
        how = draw(st.sampled_from(["drop", "junk", "tweak"]))
        if how == "drop":
            enc.pop(key, None)
        elif how == "junk":
            enc[key] = draw(junk)
        elif key == "dtype":
            enc[key] = draw(st.sampled_from(["<f4", ">f8", "<i8", "f8", "<F8", "<f8 "]))
        elif key == "shape":
            enc[key] = draw(
                st.sampled_from(
                    [
                        list(a.shape)[::-1],
                        [*a.shape, 1],
                        [*a.shape, 0],
                        [-1] * len(a.shape),
                        [float(k) for k in a.shape],
                        [True] * len(a.shape),
                        [2**63, 0],
                        [0, 2**64],
                        [1] * 40,
                        str(list(a.shape)),
                        {"0": 1},
                    ]
                )
            )
        elif key == "data":
            enc[key] = draw(
                st.sampled_from(
                    [
                        raw[:-1],
                        raw + b"\0",
                        raw[::-1],
                        bytearray(raw),
                        base64.b64encode(raw).decode() + "!",
                        base64.b64encode(raw).decode()[:-1],
                        "é" * 8,
                        base64.b64encode(raw + b"\0" * 8).decode(),
                        memoryview(raw),
                    ]
                )
            )
        else:
            enc[key] = draw(junk)
    return enc


@FAST
@given(st.one_of(mutated_encoded_arrays(), junk))
def test_decode_array_fails_only_with_value_errors(value):
    try:
        out = decode_array(value)
    except ValueError:  # the documented failure: never KeyError, TypeError, OverflowError...
        return
    assert isinstance(out, np.ndarray) and out.dtype == np.float64
    if isinstance(value, dict):
        assert list(out.shape) == list(value["shape"])
        assert 8 * out.size == len(
            value["data"] if not isinstance(value["data"], str) else base64.b64decode(value["data"])
        )


# -- mutated plan documents -------------------------------------------------------------
def _get(doc, path):
    for k in path:
        doc = doc[k]
    return doc


def _put(doc, path, value):
    *head, last = path
    for k in head:
        doc = doc[k]
    doc[last] = value


def _mutate_array(a: np.ndarray, how: str, draw) -> object:
    if how == "reverse":
        return a[::-1]
    if how == "flatten":
        return a.ravel()
    if how == "truncate":
        return a[:-1]
    if how == "drop_axis_item" and a.ndim:
        return np.delete(a, -1, axis=draw(st.integers(0, a.ndim - 1)))
    if how == "expand":
        return a[..., None]
    if how == "transpose":
        return a.T
    if how in ("nan", "inf", "-inf") and a.size:
        b = a.astype(float).copy()
        b.flat[draw(st.integers(0, a.size - 1))] = float(how)
        return b
    if how == "negate":
        return -a
    if how == "nudge" and a.size:
        b = a.astype(float).copy()
        b.flat[draw(st.integers(0, a.size - 1))] += draw(st.sampled_from([1e-15, 1e-6, -0.5]))
        return b
    if how == "repeat" and a.size > 1:
        b = a.copy()
        b[1] = b[0]
        return b
    return a


ARRAY_MUTATIONS = [
    "reverse",
    "flatten",
    "truncate",
    "drop_axis_item",
    "expand",
    "transpose",
    "nan",
    "inf",
    "-inf",
    "negate",
    "nudge",
    "repeat",
    "drop",
    "junk",
]


@st.composite
def mutated_plans(draw):
    """(a plan document in an encoding, with 1-3 mutations, the encoding)."""
    n_samples, n_marks = draw(st.integers(2, 6)), draw(st.integers(1, 4))
    doc = plan_document(n_samples, n_marks, seed=draw(st.integers(0, 3)), arrays="numpy")
    for _ in range(draw(st.integers(1, 3))):
        if draw(st.booleans()):
            path = draw(st.sampled_from(ARRAY_KEYS))
            how = draw(st.sampled_from(ARRAY_MUTATIONS))
            try:
                current = _get(doc, path)
            except (KeyError, TypeError, IndexError):
                continue
            if how == "drop":
                _get(doc, path[:-1]).pop(path[-1], None)
            elif how == "junk":
                _put(doc, path, draw(json_values))
            elif isinstance(current, np.ndarray):
                _put(doc, path, _mutate_array(current, how, draw))
        else:
            key = draw(
                st.sampled_from(
                    ["method", "warnings", "reconstruction", "diagnostics", "status", "spline"]
                )
            )
            if draw(st.booleans()):
                doc.pop(key, None)
            else:
                doc[key] = draw(
                    st.one_of(
                        json_values, st.sampled_from([*METHODS, "ok", "error", ["w"], [], {}])
                    )
                )
    arrays = draw(st.sampled_from(["lists", "base64", "binary"]))
    return _encode_all(doc, arrays), arrays


def _encode_all(value, arrays):
    if isinstance(value, np.ndarray):
        if arrays == "lists":
            return value.tolist()
        return _encoded(value, "bytes" if arrays == "binary" else "base64")
    if isinstance(value, dict):
        return {k: _encode_all(v, arrays) for k, v in value.items()}
    return value


def _check_invariants(p: Plan) -> None:
    n_samples = len(p.times)
    assert p.times.shape == (n_samples,) and n_samples >= 2
    assert np.isfinite(p.times).all() and (np.diff(p.times) > 0).all()
    n = p.features.shape[1]
    assert n >= 1 and p.features.shape == (n_samples, n, 2)
    assert p.rho.shape == (n_samples, n) and p.camera_path.shape == (n_samples, 6)
    for a in (p.features, p.rho, p.camera_path):
        assert np.isfinite(a).all()
    assert p.method in METHODS and all(isinstance(w, str) for w in p.warnings)
    assert isinstance(p.reconstruction, dict) and isinstance(p.diagnostics, dict)
    t = np.linspace(-1.0, p.duration + 1.0, 9)
    assert p.s(t).shape == (9, n, 2) and np.isfinite(p.s(t)).all()
    assert p.s_dot(t).shape == (9, n, 2) and p.rho_at(t).shape == (9, n)


@FAST
@given(mutated_plans())
def test_a_mutated_plan_document_is_a_valid_plan_or_a_planner_error(case):
    doc, _ = case
    try:
        p = Plan.from_json(doc)
    except PlannerError as exc:
        assert isinstance(exc, MalformedResponse)
        return
    _check_invariants(p)


@FEWER
@given(mutated_plans())
def test_the_client_answers_a_mutated_plan_with_a_plan_or_a_planner_error(case):
    doc, arrays = case
    if arrays == "binary":
        answer = httpx.Response(
            200, content=msgpack.packb(doc), headers={"content-type": "application/msgpack"}
        )
    else:  # json.dumps writes NaN / Infinity literals: not JSON, which the SDK must refuse
        answer = httpx.Response(
            200, content=json.dumps(doc).encode(), headers={"content-type": "application/json"}
        )
    with PlannerClient("http://x", transport=httpx.MockTransport(lambda r: answer)) as c:
        try:
            p = c.plan_request({})
        except PlannerError as exc:
            assert isinstance(exc, MalformedResponse)
            return
    _check_invariants(p)


def test_the_unmutated_documents_are_plans():
    for arrays in ("lists", "base64", "binary"):
        for n_samples in (2, 3, 8):
            _check_invariants(Plan.from_json(plan_document(n_samples, 2, arrays=arrays)))


# -- any answer at all ------------------------------------------------------------------
CODES = ["timeout", "overloaded", "invalid_input", "too_expensive", "planning_failed", ""]


@st.composite
def answers(draw):
    status = draw(
        st.sampled_from([200, 201, 204, 301, 400, 404, 413, 415, 422, 429, 500, 502, 503, 504])
    )
    shape = draw(st.sampled_from(["detail_object", "detail_any", "any", "bytes"]))
    if shape == "detail_object":
        detail = {
            "code": draw(st.sampled_from(CODES) | json_values),
            "message": draw(json_values),
            "field": draw(json_values),
            "reason": draw(json_values),
        }
        body = {"detail": detail}
    elif shape == "detail_any":
        body = {"detail": draw(json_values)}
    else:
        body = draw(json_values)
    media = draw(
        st.sampled_from(
            [
                "application/json",
                "application/msgpack",
                "text/html",
                "",
                "application/json; charset=latin-9",
            ]
        )
    )
    if shape == "bytes":
        content = draw(st.binary(max_size=40))
    elif "msgpack" in media:
        content = msgpack.packb(body)
    else:
        content = json.dumps(body).encode()
    headers = {"content-type": media} if media else {}
    retry_after = draw(
        st.sampled_from(
            [
                None,
                "0",
                "1",
                "7",
                "-1",
                "abc",
                "1.5",
                "1e3",
                "Wed, 21 Oct 2015 07:28:00 GMT",
                "9" * 400,
            ]
        )
    )
    if retry_after is not None:
        headers["retry-after"] = retry_after
    return status, content, headers


@FAST
@given(answers())
def test_no_answer_makes_the_client_raise_anything_but_planner_errors(answer):
    status, content, headers = answer
    pauses: list[float] = []
    transport = httpx.MockTransport(
        lambda r: httpx.Response(status, content=content, headers=headers)
    )
    with (
        mock.patch.object(sdk, "_sleep", pauses.append),
        PlannerClient("http://x", transport=transport, retries=1, backoff=0.01) as c,
    ):
        for name, call in (
            ("plan_request", c.plan_request),
            ("plan_json", c.plan_json),
            ("health", lambda _: c.health()),
        ):
            try:
                out = call({})
            except PlanRejected as exc:
                assert name != "health" and 400 <= status < 500 and exc.status == status
                assert isinstance(exc.code, str) and isinstance(exc.message, str)
            except PlanTimeout:
                assert name != "health" and status == 503
            except ServerUnavailable as exc:
                assert name == "health" or not 400 <= status < 500
                assert exc.status == status
            else:
                assert status == 200 and isinstance(out, dict | Plan)
    assert all(0.0 <= p <= sdk.MAX_RETRY_AFTER_S and math.isfinite(p) for p in pauses)


@pytest.mark.parametrize("status", [400, 422])
def test_a_4xx_health_answer_is_server_unavailable(status):
    answer = httpx.Response(status, json={"detail": "no"})
    with PlannerClient("http://x", transport=httpx.MockTransport(lambda r: answer)) as c:
        with pytest.raises(ServerUnavailable) as info:
            c.health()
    assert info.value.status == status


# -- the request's encoding: the fast walk of plain JSON values against the general one
_json_leaves = (
    st.none()
    | st.booleans()
    | st.integers(-(2**70), 2**70)
    | st.floats()  # NaN and infinities included: both walks must refuse them alike
    | st.text(max_size=5)
    | st.sampled_from([np.float64(1.5), np.int64(3), np.bool_(True), np.float32(0.1)])
)
_json_values = st.recursive(
    _json_leaves,
    lambda inner: (
        st.lists(inner, max_size=4)
        | st.lists(inner, max_size=3).map(tuple)
        | st.dictionaries(st.text(max_size=3), inner, max_size=4)
    ),
    max_leaves=20,
)


@FAST
@given(st.dictionaries(st.text(max_size=3), _json_values, max_size=4))
def test_encoding_a_request_is_the_general_walks_json_or_its_error(doc):
    """``encode_request`` (a fast walk for plain JSON values, the general ``plain`` walk
    otherwise) writes what ``json.dumps`` of the general walk writes, and refuses what it
    refuses with the same error and message (naming where)."""
    from vsplan.client.request import encode_request, plain

    try:
        expected = json.dumps(
            plain(doc, "request"), ensure_ascii=False, separators=(",", ":"), allow_nan=False
        ).encode()
    except (TypeError, ValueError) as exc:
        with pytest.raises(type(exc)) as got:
            encode_request(doc)
        assert str(got.value) == str(exc)
    else:
        assert encode_request(doc) == expected


@pytest.mark.parametrize("kind", ["list", "dict"])
def test_a_request_nested_too_deeply_is_a_value_error_at_every_depth(kind):
    """Around the interpreter's recursion limit (where the fast walk, the general walk and
    json.dumps each run out at their own depth) the encoding returns bytes or raises
    ValueError, never RecursionError."""
    import sys

    from vsplan.client.request import encode_request

    limit = sys.getrecursionlimit()
    # every depth where a walk or json.dumps may run out (a list level costs the walks one
    # frame and json two, a dict level the walks two)
    depths = [*range(limit // 2 - 30, limit // 2 + 30), *range(limit - 60, limit + 30)]
    for depth in depths:
        value: object = 1.0
        for _ in range(depth):
            value = [value] if kind == "list" else {"k": value}
        try:
            encode_request({"x": value})
        except ValueError as exc:
            assert "nested too deeply" in str(exc)
