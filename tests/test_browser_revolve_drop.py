"""Issue 14's journey through the revolve and issue 16's model check, in Debian's
Chromium, as a student presses them on the page: the revolve over the right end, the
ball balanced on the face now up (the page's strip shows the beam as seen), and back
over the left end; the drop of Fig. 5.6 from its button, recorded, with the model
beside the measurement."""

from __future__ import annotations

import math
import shutil
import time

import httpx
import pytest

from tests.conftest import TEACHER_PASSWORD, serving
from tests.test_browser_journeys import _wait

CHROMIUM = shutil.which("chromium")
pytestmark = pytest.mark.skipif(
    CHROMIUM is None, reason="Debian's chromium is not installed (apt-get install chromium)"
)


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    from server.api.app import ServerConfig, create_app

    mp = pytest.MonkeyPatch()
    mp.setenv("FLYINGBALL_TEACHER_PASSWORD", TEACHER_PASSWORD)
    config = ServerConfig(data_dir=tmp_path_factory.mktemp("revolve"), viser_port=None,
                          preset="revolve")  # fmt: skip
    app = create_app(config)
    mp.undo()
    with serving(app) as port:
        yield f"http://127.0.0.1:{port}"


@pytest.fixture(scope="module")
def student(lab):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True,
                                    args=["--no-sandbox"])  # fmt: skip
        page = browser.new_page(viewport={"width": 1366, "height": 768})
        page.goto(lab)
        page.wait_for_selector("#conn.on")
        page.click("#driver-btn")
        page.wait_for_selector("#role.on")
        yield page
        browser.close()


def _balanced_at(level: float):
    """The ball balanced on the face whose level angle is ``level`` (after the turn)."""

    def check(s: dict) -> bool:
        theta = s["sample"].get("theta")
        return (
            s["mode"] in ("balance", "revolve")
            and s["phase"] in ("balance", "balancing")
            and theta is not None
            and abs(theta - level) < 0.15
            and s["safety"]["ok"]
        )

    return check


def _press_revolve(page, lab: str, end: str) -> None:
    """Press revolve over ``end``; a refusal (the ball not yet still after the last
    move, say) must name its field, and a second press a moment later goes."""
    page.select_option("#revolve-end", end)
    refusals = []
    for _ in range(3):
        with page.expect_response("**/api/mode") as response:
            page.click("#mode-buttons button[data-mode=revolve]")
        answer = response.value.json()
        if answer.get("result", {}).get("mode") == "revolve":
            return
        assert answer.get("field"), answer  # refused, naming why
        refusals.append(answer)
        page.wait_for_timeout(1000)
    raise AssertionError(f"revolve refused three times: {refusals}")


def test_the_revolve_there_and_back_from_the_page(lab, student):
    student.wait_for_selector("#revolve-args:not([hidden])")
    with student.expect_response("**/api/mode"):
        student.click("#mode-buttons button[data-mode=balance]")  # the program stops here
    start = _wait(lab, lambda s: s["mode"] == "balance" and s["safety"]["ok"], 20)
    # the exercise's program may have turned the beam already: balance on the face up
    level = math.pi * round(start["sample"]["theta"] / math.pi)
    _wait(lab, lambda s: abs(s["sample"]["theta"] - level) < 0.1, 20)
    for end, then in (("right", level + math.pi), ("left", level)):
        _press_revolve(student, lab, end)  # right: anticlockwise; left: clockwise
        turned = _wait(lab, _balanced_at(then), 60.0)
        why = (end, turned["mode"], turned["phase"], turned["sample"]["theta"], turned["safety"])
        assert _balanced_at(then)(turned), why
        seen = -1 if math.cos(then) < 0 else 1
        student.wait_for_function(f"app.stripSeen === {seen}")  # the strip: the beam as seen
        with student.expect_response("**/api/mode"):  # the student's balance on this face
            student.click("#mode-buttons button[data-mode=balance]")
        balanced = _wait(
            lab,
            lambda s, at=then: s["mode"] == "balance" and abs(s["sample"]["theta"] - at) < 0.15,
            10,
        )
        assert abs(balanced["sample"]["theta"] - then) < 0.15 and balanced["safety"]["ok"]


def test_the_drop_from_its_button_is_recorded_with_the_model_beside_it(lab, student):
    with student.expect_response("**/api/mode"):
        student.click("#mode-buttons button[data-mode=hold]")
    held = _wait(lab, lambda s: s["mode"] == "hold" and s["phase"] == "level", 20)
    level = math.pi * round(held["sample"]["theta"] / math.pi)  # the face up, held level
    _wait(lab, lambda s: abs(s["sample"]["theta"] - level) < 0.05, 20)
    student.click("#model-check summary")  # a commissioning tool: folded away by default
    student.fill("#drop-d", "100")  # beyond the face: said next to the field, nothing sent
    student.click("#drop-start")
    assert "drop position" in student.inner_text('[data-error-for="drop_d"]')
    student.fill("#drop-d", "30")
    with student.expect_response("**/api/drop") as response:
        student.click("#drop-start")
    answer = response.value.json()
    assert response.value.status == 200, answer
    rec_id = answer["recording"]
    assert rec_id and rec_id.endswith("drop")
    student.wait_for_function(
        "id => [...document.querySelectorAll('#rec-list a')]"
        ".some(a => a.textContent === id + '.csv')",
        arg=rec_id,
    )
    end = time.monotonic() + 30
    report = []
    while not report and time.monotonic() < end:
        events = httpx.get(f"{lab}/api/events", timeout=10).json()
        report = [
            e["message"] for e in events if e.get("kind") == "drop" and "after" in e["message"]
        ]
        time.sleep(0.2)
    assert report and "residual" in report[-1], report
    residual = float(report[-1].split("(residual ")[1].split(" rad")[0])
    assert abs(residual) < 0.03
