"""Property-based fuzzing of the REST API against its own OpenAPI schema (schemathesis).

A real server on the sim (the ``lab_server`` fixture) gets schema-generated requests for
every operation, first as an anonymous observer, then with the teacher's token (which
reaches the validation behind the role checks). Checked on every answer: no 5xx, the
body matches the response schema of its status code, the content type is the declared
one. Afterwards the server still runs its loop.
"""

from __future__ import annotations

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
)

from tests.conftest import TEACHER_PASSWORD

CHECKS = [not_a_server_error, response_schema_conformance, content_type_conformance]
EXAMPLES = 15  # per operation and role: the file stays well under a minute
SKIPPED = ("/vendor/plotly.min.js",)  # a 4.6 MB static file, no input


@pytest.fixture(scope="module")
def operations(lab_server) -> list:
    """Every operation of the running server's own schema (but the static bundle)."""
    schema = schemathesis.openapi.from_url(f"{lab_server.url}/openapi.json")
    ops = [result.ok() for result in schema.get_all_operations()]
    return [op for op in ops if op.path not in SKIPPED]


def _fuzz(operations: list, mode: GenerationMode, url: str, headers: dict | None) -> list[str]:
    """Run each operation's strategy; the failures as 'METHOD path: what' lines."""
    failures: list[str] = []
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
            case.call_and_validate(base_url=url, headers=headers, checks=CHECKS, timeout=15)

        try:
            run()
        except Unsatisfiable:  # nothing to make invalid (no parameters, no body)
            continue
        except Exception as exc:
            failures.append(f"{op.method.upper()} {op.path}: {str(exc)[:600]}")
    return failures


@pytest.mark.parametrize("mode", [GenerationMode.POSITIVE, GenerationMode.NEGATIVE])
def test_observer_requests_get_no_5xx_and_match_the_schema(operations, lab_server, mode):
    assert len(operations) >= 20
    assert _fuzz(operations, mode, lab_server.url, None) == []


@pytest.mark.parametrize("mode", [GenerationMode.POSITIVE, GenerationMode.NEGATIVE])
def test_teacher_requests_get_no_5xx_and_match_the_schema(operations, lab_server, mode):
    lab_server.app.state.lab.auth.failures.clear()  # the observer run's wrong passwords
    r = httpx.post(f"{lab_server.url}/api/login", json={"password": TEACHER_PASSWORD})
    teacher = {"Authorization": f"Bearer {r.json()['token']}"}
    keep = [op for op in operations if (op.method, op.path) != ("delete", "/api/login")]
    assert _fuzz(keep, mode, lab_server.url, teacher) == []  # (logout would end the run)


def test_the_server_survived_the_fuzzing(lab_server):
    """Runs after the fuzz tests in this module: the loop and the API are still up."""
    with lab_server.client() as http:
        health = http.get("/healthz").json()
        state = http.get("/api/state").json()
        timing = http.get("/api/loop").json()
    assert health["ok"] is True and state["loop_running"] is True
    assert state["loop_failure"] == ""
    assert timing["ticks"] > 0
