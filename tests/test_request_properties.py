"""Property-based tests of the one request validator (hypothesis, derandomized).

- Whatever a document holds, ``parse_json`` either returns a value or raises
  ``InvalidJSON``, and ``PlanRequest.from_dict`` either returns a request or raises a
  ``PlanningError`` -- never another exception.
- Nothing is coerced: a number replaced by a string, a boolean, null, a list or an object
  is refused naming that field; a boolean replaced by anything but a boolean likewise; an
  index replaced by a non-integral or non-number value likewise.
- ``parse_json`` agrees with Python's JSON reader on every strict-JSON document.
"""

from __future__ import annotations

import copy
import json
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vsplan.planner.errors import InvalidInput, InvalidJSON, PlanningError
from vsplan.planner.request import PlanRequest, parse_json

from conftest import load_scene, request_of

BASE = request_of(
    load_scene("mixed-1-007"),
    visibility={"enabled": True, "margin": 40.0, "weight": 1.0},
    step=0.01,
    frame_period=0.04,
    boundary="natural",
    max_iterations=20000,
    seed=0,
    max_residual_px=1.0,
    refine=False,
    rescue=True,
    noise_px=0.5,
    timing={
        "law": "constant_speed",
        "d_star": 1.0,
        "max_speed": [0.25, 1.0],
        "max_acceleration": [0.5, 2.0],
        "max_image_speed": 300.0,
    },
)
SETTINGS = settings(
    max_examples=100, derandomize=True, deadline=None, suppress_health_check=list(HealthCheck)
)

json_leaf = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**70), 2**70),
    st.floats(allow_nan=False, allow_infinity=False),
    st.text(max_size=8),
)
json_value = st.recursive(
    json_leaf,
    lambda inner: st.one_of(
        st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=6), inner, max_size=4)
    ),
    max_leaves=12,
)


def _paths(node: Any, prefix: tuple = ()) -> list[tuple]:
    """Every path to a leaf or a container of ``node``."""
    out = [prefix] if prefix else []
    if isinstance(node, dict):
        for k, v in node.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out += _paths(v, prefix + (i,))
    return out


PATHS = _paths(BASE)


def _get(doc: Any, path: tuple) -> Any:
    for k in path:
        doc = doc[k]
    return doc


def _replace(doc: Any, path: tuple, value: Any) -> Any:
    out = copy.deepcopy(doc)
    node = out
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value
    return out


def _field_name(path: tuple) -> str:
    """The validator's name of the field at ``path`` (``initial[3][0]``, ``camera.fx``)."""
    out = ""
    for k in path:
        out += f"[{k}]" if isinstance(k, int) else (f".{k}" if out else k)
    return out


@SETTINGS
@given(path=st.sampled_from(PATHS), value=json_value)
def test_any_value_anywhere_is_a_request_or_a_planning_error(path, value):
    try:
        PlanRequest.from_dict(_replace(BASE, path, value))
    except PlanningError:
        pass


@SETTINGS
@given(data=st.binary(max_size=200))
def test_any_bytes_are_a_value_or_invalid_json(data):
    try:
        parse_json(data)
    except InvalidJSON:
        pass


json_leaf_64 = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**63), 2**64 - 1),
    st.floats(allow_nan=False, allow_infinity=False),
    st.text(max_size=8),
)
json_value_64 = st.recursive(
    json_leaf_64,
    lambda inner: st.one_of(
        st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=6), inner, max_size=4)
    ),
    max_leaves=12,
)


@SETTINGS
@given(value=json_value_64)
def test_parse_json_reads_strict_json_as_python_does(value):
    text = json.dumps(value)
    assert parse_json(text.encode()) == json.loads(text)


def test_integers_beyond_64_bits_become_floats_and_are_refused_as_integers():
    assert parse_json(b"[18446744073709551616]") == [float(2**64)]
    doc = json.dumps(BASE | {"seed": 2**64}).encode()
    with pytest.raises(InvalidInput) as info:
        PlanRequest.from_dict(parse_json(doc))
    assert info.value.details["field"] == "seed"


NUMBER_PATHS = [
    p
    for p in PATHS
    if isinstance(_get(BASE, p), float | int) and not isinstance(_get(BASE, p), bool)
]
BOOL_PATHS = [p for p in PATHS if isinstance(_get(BASE, p), bool)]
not_a_number = st.one_of(
    st.none(),
    st.booleans(),
    st.text(max_size=6),
    st.lists(st.integers(), max_size=2),
    st.dictionaries(st.text(max_size=3), st.integers(), max_size=2),
)


@SETTINGS
@given(path=st.sampled_from(NUMBER_PATHS), value=not_a_number)
def test_a_number_is_never_coerced_from_anything_else(path, value):
    with pytest.raises(InvalidInput) as info:
        PlanRequest.from_dict(_replace(BASE, path, value))
    name = _field_name(path)
    # the field named is the one replaced, or the container that holds it
    assert name.startswith(info.value.details["field"]) or info.value.details["field"].startswith(
        name.split("[")[0]
    ), (name, info.value.details)


@SETTINGS
@given(
    path=st.sampled_from(BOOL_PATHS),
    value=st.one_of(
        st.none(),
        st.integers(),
        st.floats(allow_nan=False),
        st.sampled_from(["true", "false", "yes", "0", "1"]),
    ),
)
def test_a_boolean_is_never_coerced_from_anything_else(path, value):
    with pytest.raises(InvalidInput) as info:
        PlanRequest.from_dict(_replace(BASE, path, value))
    assert info.value.details["field"] == _field_name(path)


INDEX_PATHS = [
    p
    for p in PATHS
    if p[0] in ("plane", "occlusions")
    and isinstance(_get(BASE, p), int)
    and not isinstance(_get(BASE, p), bool)
    and p[-1] != "min_distance"
]


@SETTINGS
@given(
    path=st.sampled_from(INDEX_PATHS),
    value=st.one_of(
        st.floats(allow_nan=False, allow_infinity=False), st.booleans(), st.text(max_size=3)
    ),
)
def test_an_index_is_never_coerced_from_a_float_a_boolean_or_a_string(path, value):
    with pytest.raises(InvalidInput) as info:
        PlanRequest.from_dict(_replace(BASE, path, value))
    assert info.value.details["field"] == _field_name(path)


def test_the_paths_cover_every_kind_of_field():
    assert len(NUMBER_PATHS) > 40 and len(BOOL_PATHS) == 3 and len(INDEX_PATHS) >= 8
