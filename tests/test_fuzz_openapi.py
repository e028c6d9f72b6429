"""Schemathesis against the service's own OpenAPI document, on a real process.

Every operation of /openapi.json gets generated requests (valid and invalid), checked with all
of Schemathesis' default checks (no 5xx, status codes / content types / bodies / headers as
documented, 405 with `Allow` for undeclared methods, ...). Beyond those:
- no crash (the process stays up, `/readyz` stays 200, no `internal` error counted);
- a rejected request (4xx) changes nothing: about half of the generated session ids are
  replaced by a live session's id, whose version and last seq must be the same afterwards.
Examples per operation are bounded so the file runs in well under a minute.
"""

from __future__ import annotations

import zlib

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.specs.openapi.checks import positive_data_acceptance

from api.app import create_app
from api.settings import Settings

from helpers.fuzz import base_session
from helpers.processes import Replica

EXAMPLES_PER_OPERATION = 30
# Excluded, so that everything else is checked: "schema-valid data must be accepted" cannot
# hold: OpenAPI cannot say "these bytes are a JPEG", so schema-valid random bytes are rightly
# refused with 415/422.
KNOWN_GAPS = [positive_data_acceptance]


@pytest.fixture(scope="module")
def svc():
    replica = Replica({"TRACKER_REDIS_URL": "", "TRACKER_MAX_BATCH_FRAMES": 4})
    yield replica
    assert replica.proc.poll() is None, "the service crashed during fuzzing"
    replica.stop()


@pytest.fixture(scope="module")
def live(svc):
    """A real session (128x96 frames) that generated requests are aimed at half the time."""
    return {"sid": base_session(svc.url)}


def _snapshot(svc, sid):
    r = httpx.get(f"{svc.url}/v1/sessions/{sid}", timeout=10)
    if r.status_code != 200:
        return r.status_code, None, None
    body = r.json()
    return 200, body["version"], body["last_seq"]


# The document the app serves, built in-process at collection time (no server needed yet);
# test_served_document_is_the_fuzzed_one checks that the running process serves the same.
OPENAPI = create_app(Settings(redis_url="")).openapi()
schema = schemathesis.openapi.from_dict(OPENAPI)


def test_served_document_is_the_fuzzed_one(svc):
    assert httpx.get(f"{svc.url}/openapi.json").json() == OPENAPI


@schema.parametrize()
@settings(max_examples=EXAMPLES_PER_OPERATION, deadline=None, suppress_health_check=list(HealthCheck))
def test_generated_requests(case, svc, live):
    aimed = (
        "session_id" in (case.path_parameters or {})
        and zlib.crc32(repr(case.path_parameters).encode()) % 2 == 0
    )
    if aimed:
        case.path_parameters["session_id"] = live["sid"]
    before = _snapshot(svc, live["sid"])
    response = case.call_and_validate(base_url=svc.url, excluded_checks=KNOWN_GAPS, timeout=30)
    after = _snapshot(svc, live["sid"])
    if response.status_code >= 400:
        assert after == before, (case.method, case.path, response.status_code, before, after)
    elif aimed and case.method.upper() == "DELETE":
        live["sid"] = base_session(svc.url)


def test_service_healthy_after_fuzzing(svc):
    assert httpx.get(f"{svc.url}/readyz").status_code == 200
    text = httpx.get(f"{svc.url}/metrics").text
    assert 'tracker_errors_total{code="internal"}' not in text
    assert "Traceback" not in svc.log_tail(500_000)
