"""Issue 14's journey through the revolve and issue 16's model check, in Debian's
Chromium, as a student presses them on the page: the revolve over the right end, the
ball balanced on the face now up (the page's strip shows the beam as seen, and a click
on it puts the ball where it was clicked), and back over the left end; the drop of
Fig. 5.6 from its button, recorded, with the model beside the measurement. An observer's
page (another browser context) shows each of these as it happens: the revolve's end,
the modes and phases, the drop's events; the teacher's page runs the drop too."""

from __future__ import annotations

import math
import shutil
import time
import warnings

import httpx
import pytest
from playwright.sync_api import TimeoutError as PlaywrightTimeout

from tests.conftest import TEACHER_PASSWORD, serve_lab
from tests.test_browser_journeys import _state, _wait

CHROMIUM = shutil.which("chromium")
pytestmark = pytest.mark.skipif(
    CHROMIUM is None, reason="Debian's chromium is not installed (apt-get install chromium)"
)


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    from server.api.app import ServerConfig

    config = ServerConfig(data_dir=tmp_path_factory.mktemp("revolve"), viser_port=None,
                          preset="revolve")  # fmt: skip
    with serve_lab(config) as (url, _):
        yield url


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        chromium = p.chromium.launch(executable_path=CHROMIUM, headless=True,
                                     args=["--no-sandbox"])  # fmt: skip
        yield chromium
        chromium.close()


def _open(browser, lab: str):
    """The lab page in a browser context of its own (its own storage: another person),
    noting every text its mode badge and message line show (:data:`SHOWN`)."""
    page = browser.new_context(viewport={"width": 1366, "height": 768}).new_page()
    page.goto(lab)
    page.wait_for_selector("#conn.on")
    page.evaluate(SHOWN)
    return page


#: Keeps what ``#mode`` and ``#messages`` showed, in order, in ``window.shown``: a message
#: stays 5 s, the next event replaces it sooner.
SHOWN = """() => {
  window.shown = [];
  for (const id of ["mode", "messages"]) {
    const el = document.getElementById(id);
    const note = () => { if (el.textContent) window.shown.push(`${id}: ${el.textContent}`); };
    new MutationObserver(note).observe(el, { childList: true, characterData: true, subtree: true });
  }
}"""


def _shown(page, text: str) -> None:
    """Wait until ``page`` has shown a mode or message containing ``text``."""
    page.wait_for_function("t => window.shown.some(s => s.includes(t))", arg=text)


@pytest.fixture(scope="module")
def student(browser, lab):
    page = _open(browser, lab)
    page.click("#driver-btn")
    page.wait_for_selector("#role.on")
    return page


@pytest.fixture(scope="module")
def observer(browser, lab):
    page = _open(browser, lab)
    assert page.inner_text("#role") == "observer"
    return page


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
    # the lease lasts as long as the page's connection (a page too slow under load loses it)
    assert page.inner_text("#role") == "driver", _events(lab)
    try:
        page.wait_for_selector("#mode-buttons button[data-mode=revolve]:not([disabled])")
    except PlaywrightTimeout:
        st = _state(lab)
        raise AssertionError(
            (st["mode"], st["allowed_modes"], st["safety"], _events(lab))
        ) from None
    page.select_option("#revolve-end", end)
    _press_until_taken(page, "revolve")


def _press_until_taken(page, mode: str, tries: int = 3) -> None:
    """Press ``mode`` until the lab takes it, a second apart: each refusal must name its
    field (the ball not yet still for a revolve, the beam mid-turn for balance)."""
    refusals = []
    for _ in range(tries):
        with page.expect_response("**/api/mode") as response:
            page.click(f"#mode-buttons button[data-mode={mode}]")
        answer = response.value.json()
        if answer.get("result", {}).get("mode") == mode:
            return
        assert answer.get("field"), answer  # refused, naming why
        refusals.append(answer)
        page.wait_for_timeout(1000)
    raise AssertionError(f"{mode} refused {tries} times: {refusals}")


def _click_strip(page, fraction: float) -> None:
    """Click the beam strip ``fraction`` of its width from the viewer's left."""
    box = page.locator("#beam-strip").bounding_box()
    with page.expect_response("**/api/reference") as response:
        page.mouse.click(box["x"] + fraction * box["width"], box["y"] + box["height"] / 2)
    assert response.value.status == 200, response.value.json()


def _settled_at(x: float, level: float):
    """Balanced with the ball still at world ``x`` (within 3 mm) on the level beam."""

    def check(s: dict) -> bool:
        sample = s["sample"]
        return (
            s["mode"] == "balance"
            and abs(sample["ball_x"] - x) < 0.003
            and abs(sample["theta"] - level) < 0.05
            and abs(sample["theta_dot"]) < 0.1
        )

    return check


def _strip_click_puts_the_ball_there(lab: str, student, level: float) -> None:
    """On the turned-over beam: a click 30 % from the strip's left sets the reference to
    the beam's d there as seen (its d grows to the viewer's left now), the ball goes to
    that place (world x, the viewer's left negative) and the strip's mark sits there."""
    before = _state(lab)
    half = before["limits"]["ball"]["max"]
    x_seen = (2 * 0.3 - 1) * half  # where the click is along the seen beam, m
    _click_strip(student, 0.3)
    clicked = _wait(lab, lambda s: s["reference"]["d"] != before["reference"]["d"], 10)
    assert clicked["reference"]["d"] == pytest.approx(-x_seen, abs=0.001)  # d = -x: turned
    there = _wait(lab, _settled_at(x_seen, level), 20)
    assert _settled_at(x_seen, level)(there), there["sample"]
    mark = student.evaluate("parseFloat(document.getElementById('strip-ref').style.left)")
    assert mark == pytest.approx(30, abs=1)  # percent of the strip, where it was clicked
    student.evaluate("mm => setReference(mm)", 1000 * before["reference"]["d"])  # back
    x_before = before["reference"]["d"] * math.cos(level)  # where the ball was put back
    back = _wait(lab, _settled_at(x_before, level), 20)
    assert _settled_at(x_before, level)(back), back["sample"]


def test_the_revolve_there_and_back_from_the_page(lab, student, observer):
    student.wait_for_selector("#revolve-args:not([hidden])")
    # the program stops here; refused while its revolve turns the beam past the limit
    _press_until_taken(student, "balance", tries=8)
    start = _wait(lab, lambda s: s["mode"] == "balance" and s["safety"]["ok"], 20)
    assert start["mode"] == "balance" and start["safety"]["ok"], _events(lab)
    # the exercise's program may have turned the beam already: balance on the face up
    level = math.pi * round(start["sample"]["theta"] / math.pi)
    _wait(lab, lambda s: abs(s["sample"]["theta"] - level) < 0.1, 20)
    assert observer.is_disabled("#mode-buttons button[data-mode=revolve]")
    failed = []  # a revolve loses the ball in 2-5 % of runs (benchmarks/revolve_success.py)
    for end in ("right", "left"):
        observer.evaluate("window.shown = []")
        _press_revolve(student, lab, end)  # right: anticlockwise; left: clockwise
        _shown(observer, f"-> revolve: user request over the {end} end")  # the end chosen
        _sees_the_revolve(observer, lab)
        then = level + (math.pi if end == "right" else -math.pi)
        turned = _wait(lab, lambda s, at=then: _balanced_at(at)(s) or _ended(s), 60)
        why = (end, turned["mode"], turned["phase"], turned["sample"]["theta"], turned["safety"],
               _events(lab)[-6:])  # fmt: skip
        if not _balanced_at(then)(turned) and not failed:  # once: re-arm as the page says
            failed.append(why)
            warnings.warn(f"a revolve failed, the second try goes on: {why}", stacklevel=1)
            _press(student, "hold")  # the simulator puts the ball back where it starts
            _press(student, "balance")
            level = 0.0
            _wait(lab, lambda s: s["mode"] == "balance" and abs(s["sample"]["theta"]) < 0.1, 20)
            _press_revolve(student, lab, end)
            then = level + (math.pi if end == "right" else -math.pi)
            turned = _wait(lab, _balanced_at(then), 60.0)
            why = (end, turned["mode"], turned["phase"], turned["sample"]["theta"], failed)
        assert _balanced_at(then)(turned), why
        level = then
        _shown(observer, f"mode {turned['mode']} / {turned['phase']}")
        seen = -1 if math.cos(then) < 0 else 1
        student.wait_for_function(f"app.stripSeen === {seen}")  # the strip: the beam as seen
        observer.wait_for_function(f"app.stripSeen === {seen}")
        with student.expect_response("**/api/mode"):  # the student's balance on this face
            student.click("#mode-buttons button[data-mode=balance]")
        balanced = _wait(
            lab,
            lambda s, at=then: s["mode"] == "balance" and abs(s["sample"]["theta"] - at) < 0.15,
            10,
        )
        events = [e["message"] for e in httpx.get(f"{lab}/api/events", timeout=10).json()[-6:]]
        assert abs(balanced["sample"]["theta"] - then) < 0.15, (balanced["safety"], events)
        assert balanced["safety"]["ok"], events
        _shown(observer, "mode balance")
        if seen == -1:
            _strip_click_puts_the_ball_there(lab, student, then)


def _ended(state: dict) -> bool:
    """The revolve ended without balancing on the other face: stopped, or left for hold
    (it lost the ball, its driver's page went, the loop's watchdog tripped)."""
    return not state["safety"]["ok"] or state["mode"] not in ("revolve", "balance")


def _sees_the_revolve(observer, lab: str) -> None:
    """The observer's page shows the revolve under way, or the event that ended it (a
    revolve stopped within the half second between two state messages is never in one)."""
    try:
        observer.wait_for_function(
            "() => (app.state && app.state.mode === 'revolve')"
            " || window.shown.some(s => / revolve -> (stop|hold)/.test(s))"
        )
    except PlaywrightTimeout:
        shown = observer.evaluate("window.shown")
        raise AssertionError((_state(lab)["mode"], _events(lab), shown)) from None


def _press(page, mode: str) -> None:
    with page.expect_response("**/api/mode") as response:
        page.click(f"#mode-buttons button[data-mode={mode}]")
    assert response.value.status == 200, response.value.json()


def _events(lab: str) -> list[str]:
    return [e["message"] for e in httpx.get(f"{lab}/api/events", timeout=10).json()[-20:]]


def _drop_from_the_page(page, lab: str, mm: int) -> str:
    """The drop from ``mm`` on the page's Model check; the recording's id. Hold first
    (it re-arms a stop and ends the exercise's program, whose revolve would move the
    beam), then the simulator's Reset ball puts the ball at rest in the middle, so the
    hold the drop starts from (the ball not controlled) does not roll it off the beam
    while the page is pressed."""
    if not page.is_visible("#drop-start"):
        page.click("#model-check summary")  # a commissioning tool: folded away by default
    page.fill("#drop-d", "100")  # beyond the face: said next to the field, nothing sent
    page.click("#drop-start")
    assert "drop position" in page.inner_text('[data-error-for="drop_d"]')
    _press(page, "hold")  # from any mode (a stop re-arms): the preset's program stops too
    with page.expect_response("**/api/sim/reset") as response:
        page.click("#sim-reset")
    assert response.value.status == 200, (response.value.json(), _events(lab))
    held = _wait(lab, lambda s: s["mode"] == "hold" and s["phase"] == "level", 20)
    level = math.pi * round(held["sample"]["theta"] / math.pi)  # the face up, held level
    _wait(lab, lambda s: abs(s["sample"]["theta"] - level) < 0.05, 20)
    page.fill("#drop-d", str(mm))
    with page.expect_response("**/api/drop") as response:
        page.click("#drop-start")
    answer = response.value.json()
    assert response.value.status == 200, (answer, _events(lab))
    rec_id = answer["recording"]
    assert rec_id and rec_id.endswith("drop")
    page.wait_for_function(
        "id => [...document.querySelectorAll('#rec-list a')]"
        ".some(a => a.textContent === id + '.csv')",
        arg=rec_id,
    )
    return rec_id


def _drop_report(lab: str, after: int = 0) -> list[str]:
    """The drop's closing messages (the model's residual) in the event log, beyond the
    first ``after`` of them."""
    end = time.monotonic() + 30
    report: list[str] = []
    while len(report) <= after and time.monotonic() < end:
        events = httpx.get(f"{lab}/api/events", timeout=10).json()
        report = [
            e["message"] for e in events if e.get("kind") == "drop" and "after" in e["message"]
        ]
        time.sleep(0.2)
    return report[after:]


def test_the_drop_from_its_button_is_recorded_with_the_model_beside_it(lab, student, observer):
    observer.evaluate("window.shown = []")
    _drop_from_the_page(student, lab, 30)
    report = _drop_report(lab)
    assert report and "residual" in report[-1], report
    residual = float(report[-1].split("(residual ")[1].split(" rad")[0])
    assert abs(residual) < 0.03
    # the observer saw it happen: the ball placed, the motor off, the model's verdict
    _shown(observer, "drop (Fig. 5.6): the ball at 30 mm")
    _shown(observer, "mode stop")
    _shown(observer, "drop: after")
    assert observer.is_disabled("#drop-start") and observer.is_disabled("#drop-d")


def test_the_teacher_s_model_check_drops_the_ball_too(browser, lab, student):
    """The teacher's page (logged in beside the student driving) has the Model check
    working: its field's range, the drop, its recording and the model's residual."""
    teacher = _open(browser, lab)
    teacher.fill("#password", TEACHER_PASSWORD)
    teacher.click("#login-form button")
    teacher.wait_for_selector("#teacher-tools:not([hidden])")
    assert teacher.inner_text("#role") == "teacher"
    assert teacher.inner_text("#model-check summary") == "Model check: the drop of Fig. 5.6"
    done = len(_drop_report(lab))
    _drop_from_the_page(teacher, lab, -30)
    _shown(teacher, "drop (Fig. 5.6): the ball at -30 mm")
    report = _drop_report(lab, done)
    assert report and "residual" in report[-1], report
    _shown(teacher, report[-1])
