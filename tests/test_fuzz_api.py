"""Property-based fuzzing of the REST API against its own OpenAPI schema (schemathesis).

A real server on the sim (the ``lab_server`` fixture) gets schema-generated requests for
every operation as an anonymous observer (``test_fuzz_api_teacher.py`` does the same
with the teacher's token, on its own server, so the two run side by side). Checked on
every answer: no 5xx, the status code is one the operation documents, the body matches
the response schema of that code (the error bodies of ``server.api.errors`` too), the
content type is the declared one. After each run the server still runs its loop.
"""

from __future__ import annotations

import pytest
import requests
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode
from schemathesis.checks import not_a_server_error
from schemathesis.errors import FailureGroup
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from tests.conftest import LabServer

CHECKS = [
    not_a_server_error,
    status_code_conformance,
    response_schema_conformance,
    content_type_conformance,
]
EXAMPLES = 15  # per operation, role and mode


def schema_operations(url: str) -> list:
    """Every operation of the running server's own schema."""
    schema = schemathesis.openapi.from_url(f"{url}/openapi.json")
    return [result.ok() for result in schema.get_all_operations()]


@pytest.fixture(scope="module")
def operations(lab_server) -> list:
    return schema_operations(lab_server.url)


def fuzz(
    operations: list, mode: GenerationMode, url: str, headers: dict | None
) -> tuple[list[str], set[int]]:
    """Run each operation's strategy: the failures ('METHOD path: what'), the codes seen."""
    failures: list[str] = []
    seen: set[int] = set()
    with requests.Session() as session:  # one keep-alive connection for every request
        for op in operations:

            @given(case=op.as_strategy(generation_mode=mode))
            @settings(
                max_examples=EXAMPLES,
                deadline=None,
                suppress_health_check=list(HealthCheck),
                derandomize=True,  # the same requests every run: a failure reproduces
                database=None,
            )
            def run(case) -> None:
                response = case.call_and_validate(
                    base_url=url, session=session, headers=headers, checks=CHECKS, timeout=15
                )
                seen.add(response.status_code)

            try:
                run()
            except Unsatisfiable:  # nothing to make invalid (no parameters, no body)
                continue
            except (FailureGroup, Exception) as exc:  # FailureGroup is a BaseExceptionGroup
                failures.append(f"{op.method.upper()} {op.path}: {str(exc)[:600]}")
    return failures, seen


def assert_the_server_survived(lab_server: LabServer) -> None:
    """The loop and the API are still up, with no loop failure."""
    with lab_server.client() as http:
        health = http.get("/healthz").json()
        state = http.get("/api/state").json()
        timing = http.get("/api/loop").json()
    assert health["ok"] is True and state["loop_running"] is True
    assert state["loop_failure"] == ""
    assert timing["ticks"] > 0


@pytest.mark.parametrize(
    ("mode", "codes"),
    [
        (GenerationMode.POSITIVE, {200, 401, 404, 422}),
        (GenerationMode.NEGATIVE, {400, 422}),
    ],
)
def test_observer_requests_get_no_5xx_and_match_the_schema(operations, lab_server, mode, codes):
    assert len(operations) >= 20
    failures, seen = fuzz(operations, mode, lab_server.url, None)
    assert failures == []
    assert codes <= seen  # error answers were among those checked (any test order)
    assert_the_server_survived(lab_server)
