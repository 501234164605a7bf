"""Property-based fuzzing of ``POST /plan`` and ``GET /health`` from the service's own
OpenAPI document (schemathesis): no 5xx other than the documented 503, and every response
conforms to the schema (status codes, content types, bodies)."""

from __future__ import annotations

import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.checks import (
    content_type_conformance,
    not_a_server_error,
    response_schema_conformance,
    status_code_conformance,
)

from vsplan.server.app import create_app
from vsplan.server.settings import Settings

APP = create_app(Settings(timeout_s=1.0))
schema = schemathesis.openapi.from_asgi("/openapi.json", APP)


@schema.parametrize()
@settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck))
def test_api_conforms_to_its_schema(case):
    response = case.call()
    # a plan that outlives the (1 s) budget is the documented 503, not a server error
    if response.status_code == 503:
        assert response.json()["detail"]["code"] == "timeout"
        return
    case.validate_response(
        response,
        checks=[
            not_a_server_error,
            status_code_conformance,
            content_type_conformance,
            response_schema_conformance,
        ],
    )
