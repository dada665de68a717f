"""The schemathesis fuzzing of ``test_fuzz_api.py`` with the teacher's token.

The token reaches the validation behind the role checks (presets, recordings, commands).
Its own server, so this file runs beside the observer's under ``-n auto``.
"""

from __future__ import annotations

import httpx
import pytest
from schemathesis import GenerationMode

from tests.conftest import TEACHER_PASSWORD
from tests.test_fuzz_api import assert_the_server_survived, fuzz, schema_operations


@pytest.fixture(scope="module")
def operations(lab_server) -> list:
    """The schema's operations but logout (it would end the session mid-run)."""
    ops = schema_operations(lab_server.url)
    return [op for op in ops if (op.method, op.path) != ("delete", "/api/login")]


@pytest.mark.parametrize(
    ("mode", "codes"),
    [
        (GenerationMode.POSITIVE, {200, 404, 422}),
        (GenerationMode.NEGATIVE, {400, 422}),
    ],
)
def test_teacher_requests_get_no_5xx_and_match_the_schema(operations, lab_server, mode, codes):
    lab_server.app.state.lab.auth.failures.clear()  # the other run's wrong passwords
    r = httpx.post(f"{lab_server.url}/api/login", json={"password": TEACHER_PASSWORD})
    teacher = {"Authorization": f"Bearer {r.json()['token']}"}
    failures, seen = fuzz(operations, mode, lab_server.url, teacher)
    assert failures == []
    assert codes <= seen  # error answers were among those checked (any test order)
    assert_the_server_survived(lab_server)
