"""The OpenAPI document: valid (openapi-spec-validator), every field described, the real
minimums and integer image sizes stated, and its examples real -- requests the planner's
validator accepts, a plan the planner gives for its request, an error the service gives."""

from __future__ import annotations

import functools

import pytest

from vsplan.planner import plan
from vsplan.planner.request import COORDINATES, PlanRequest
from vsplan.server.app import create_app
from vsplan.server.schemas import ErrorModel, PlanRequestModel, PlanResponseModel
from vsplan.server.settings import Settings


@functools.cache
def _doc() -> dict:
    from fastapi.testclient import TestClient

    with TestClient(create_app(Settings())) as c:
        return c.get("/openapi.json").json()


def test_the_document_is_valid_openapi():
    from openapi_spec_validator import validate

    validate(_doc())


def _properties():
    for model, schema in _doc()["components"]["schemas"].items():
        for name, prop in schema.get("properties", {}).items():
            yield model, name, prop


@pytest.mark.parametrize("model, name, prop", list(_properties()), ids=lambda v: str(v)[:40])
def test_every_field_is_described(model, name, prop):
    if "$ref" in prop:  # a model of its own, described there
        ref = prop["$ref"].rsplit("/", 1)[-1]
        assert _doc()["components"]["schemas"][ref].get("description"), ref
        return
    assert prop.get("description"), (model, name)


def test_minimums_integer_sizes_and_coordinates():
    schemas = _doc()["components"]["schemas"]
    req = schemas["PlanRequestModel"]["properties"]
    assert req["initial"]["minItems"] == 4 and req["desired"]["minItems"] == 4
    assert "n >= 8 otherwise" in req["initial"]["description"]
    cam = schemas["CameraModel"]["properties"]
    assert cam["width"]["type"] == "integer" and cam["height"]["type"] == "integer"
    assert tuple(req["coordinates"]["enum"]) == COORDINATES
    reasons = schemas["ErrorDetailModel"]["properties"]["reason"]["anyOf"][0]["enum"]
    assert {"local_minimum", "max_iterations", "timeout", "overloaded"} <= set(reasons)


def _examples():
    post = _doc()["paths"]["/plan"]["post"]
    requests = post["requestBody"]["content"]["application/json"]["examples"]
    plans = post["responses"]["200"]["content"]["application/json"]["examples"]
    errors = post["responses"]["422"]["content"]["application/json"]["examples"]
    return requests, plans, errors


def test_request_examples_are_accepted_by_the_schema_and_the_validator():
    requests, _, _ = _examples()
    assert {"paper-like", "small"} <= set(requests)
    for ex in requests.values():
        PlanRequestModel.model_validate(ex["value"])
        PlanRequest.from_dict(ex["value"])


def test_the_plan_example_is_the_plan_of_its_request():
    requests, plans, _ = _examples()
    got = plans["small"]["value"]
    PlanResponseModel.model_validate(got)
    want = plan(requests["small"]["value"]).to_dict()
    for doc in (got, want):
        doc["diagnostics"].pop("planning_ms")
    assert got == want
    assert len(got["times"]) <= 10  # short enough to read


def test_the_error_example_is_the_services_answer():
    from fastapi.testclient import TestClient

    _, _, errors = _examples()
    body = errors["outside"]["value"]
    ErrorModel.model_validate(body)
    requests, _, _ = _examples()
    bad = dict(requests["small"]["value"])
    bad["initial"] = [[-20.0, 100.0], *bad["initial"][1:]]
    with TestClient(create_app(Settings())) as c:
        r = c.post("/plan", json=bad)
    assert r.status_code == 422 and r.json() == body
