"""Schemathesis: requests generated from the OpenAPI spec never get a server error.

The default run keeps a few examples per operation (seconds); ``-m slow`` runs many more.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error

from app.main import create_app
from tests.app.helpers import app_settings

# One library for the module, with a demo video in it (the fuzzer mostly sends ids that do
# not exist, which is the point: unknown and malformed input). The schema is read from the
# app object; the app itself (its lifespan) starts with the first generated request.
_APP = create_app(
    app_settings(
        Path(tempfile.mkdtemp(prefix="timr-fuzz-")),
        seed_demo=True,
        demo_frames=4,
        demo_size=(160, 120),
        torch_threads=None,
        max_upload_bytes=200_000,
    )
)
schema = schemathesis.openapi.from_dict(_APP.openapi())
_QUICK = settings(max_examples=8, deadline=None, suppress_health_check=list(HealthCheck))
_THOROUGH = settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck))


@schema.parametrize()
@_QUICK
def test_api_fuzz_quick(case):
    case.call_and_validate(app=_APP, checks=[not_a_server_error])


@pytest.mark.slow
@schema.parametrize()
@_THOROUGH
def test_api_fuzz_thorough(case):
    case.call_and_validate(app=_APP, checks=[not_a_server_error])
