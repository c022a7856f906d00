"""Property-based fuzzing of the API against its own OpenAPI document (schemathesis).

Every generated request, valid or not, must get a declared status, a declared content type and a body
that matches the declared schema; none may get a 5xx.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import pytest
import schemathesis
from conftest import service_settings
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from service.app import create_app

CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_headers_conformance,
          response_schema_conformance]

_app = create_app(service_settings(Path(tempfile.mkdtemp(prefix="probebake-fuzz-")), max_upload_bytes=1 << 16))
# the multiplexed stream never ends by design; a bake's stream is fuzzed (unknown ids end it at once)
schema = schemathesis.openapi.from_asgi("/openapi.json", _app).exclude(operation_id="stream_events")


@schema.parametrize()
@settings(max_examples=5, deadline=None, suppress_health_check=list(HealthCheck))
def test_every_operation_answers_within_its_declared_schema(case):
    case.call_and_validate(checks=CHECKS)


@pytest.mark.slow
@schema.parametrize()
@settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck))
def test_every_operation_answers_within_its_declared_schema_at_length(case):
    case.call_and_validate(checks=CHECKS)
