"""The class's journeys in Debian's Chromium, on every shipped preset: the page as a
teacher, a student (the driver) and an observer use it at once, on one real server.

Per preset: the teacher activates it on their page; the student takes the driver role,
changes each unlocked gain in its field and presses Apply (the loop's state then has the
values and the loop ticks on), moves the reference, presses every mode button the
exercise allows, presses STOP and gets back to a running exercise by doing what the page
says. The observer's page shows the same gains, reference, mode and phase, and its
controls are disabled. Apart: the teacher edits the active preset while the student
drives (the student's page updates, the run goes on), and the page's screenshots at
1366x768, 1920x1080 and 390x844 go to docs/img/.
"""

from __future__ import annotations

import contextlib
import math
import re
import shutil
import tomllib
from pathlib import Path

import httpx
import pytest
from playwright.sync_api import TimeoutError as PlaywrightTimeout

from server.presets import load_presets, shipped_presets_dir
from tests.conftest import TEACHER_PASSWORD, serve_lab

CHROMIUM = shutil.which("chromium")
pytestmark = pytest.mark.skipif(
    CHROMIUM is None, reason="Debian's chromium is not installed (apt-get install chromium)"
)
ARGS = ["--no-sandbox", "--disable-background-networking"]
SHIPPED, _ = load_presets(shipped_presets_dir())
IMG = Path(__file__).resolve().parents[1] / "docs" / "img"
SOLUTIONS = tomllib.loads((shipped_presets_dir() / "solutions.toml").read_text())
DEG = 180 / math.pi
#: the page's units for the API's (SI) ones
PAGE_SCALE = {"m": 1000.0, "rad": DEG, "m/s": 1000.0}
RUNNING = ("balance", "balance_round", "throw", "revolve")


def _presets() -> list:
    return [pytest.param(name, id=name) for name in sorted(SHIPPED)]


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """The real server on the shipped presets with its 3D view running (the pages here do
    not load it: software WebGL is slow here)."""
    from server.api.app import ServerConfig

    config = ServerConfig(
        data_dir=tmp_path_factory.mktemp("journeys"), viser_host="127.0.0.1", viser_port=0
    )
    with serve_lab(config) as (url, _):
        yield url


@pytest.fixture(scope="module")
def pages(lab):
    """One Chromium; the teacher's, the student's and an observer's tab on the lab page."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
        out = {}
        for who in ("teacher", "student", "observer"):
            context = browser.new_context(viewport={"width": 1366, "height": 768})
            page = context.new_page()
            page.route("**/?hideViserLogo*", lambda r: r.abort())  # no 3D view
            page.goto(lab)
            page.wait_for_selector("#conn.on")
            out[who] = page
        teacher = out["teacher"]
        teacher.fill("#password", TEACHER_PASSWORD)
        teacher.click("#login-form button")
        teacher.wait_for_selector("#teacher-tools:not([hidden])")
        student = out["student"]
        student.click("#driver-btn")
        student.wait_for_selector("#role.on")
        yield out
        browser.close()


def _state(lab: str) -> dict:
    return httpx.get(f"{lab}/api/state", timeout=10).json()


def _wait(lab: str, predicate, timeout: float = 20.0) -> dict:
    """/api/state once ``predicate`` holds (the last state if it never does)."""
    import time

    end = time.monotonic() + timeout
    state = _state(lab)
    while not predicate(state) and time.monotonic() < end:
        time.sleep(0.05)
        state = _state(lab)
    return state


def _new_value(name: str, preset_name: str, spec: dict, current: float) -> float:
    """A different value within the gain's range: the reference solution's if it has one
    (ex04 starts from gains that lose the ball), else 5 % more (or a step above zero)."""
    solution = SOLUTIONS.get(preset_name, {}).get(name)
    if solution is not None and not math.isclose(solution, current):
        return float(solution)
    new = current * 1.05 if current else spec["min"] + 0.02 * (spec["max"] - spec["min"])
    return min(new, spec["max"]) if new != current else spec["min"]


def _follow_the_page(page, lab: str) -> str:
    """Press what the page's hint names until a press answers with a running mode (at
    most 4 presses); that mode."""
    for _ in range(4):
        state = _state(lab)
        if state["mode"] in RUNNING and state["safety"]["ok"]:
            return state["mode"]
        page.wait_for_function("m => app.state && app.state.mode === m", arg=state["mode"])
        hint = page.inner_text("#mode-hint")
        match = re.search(r"[Pp]ress ([A-Za-z ]+?)(?: to |\.)", hint)
        assert match, f"the page does not say what to do: {hint!r} (state {state['mode']})"
        if match.group(1) == "Reset ball":
            target, url = "#sim-reset", "**/api/sim/reset"
        else:
            target = f"#mode-buttons button[data-mode={match.group(1).replace(' ', '_')}]"
            url = "**/api/mode"
        try:
            with page.expect_response(url, timeout=5000) as response:
                page.click(target, timeout=3000)
        except PlaywrightTimeout:  # the ball fell again meanwhile: the page says anew
            continue
        mode = (response.value.json().get("result") or {}).get("mode")
        if mode in RUNNING:
            return mode
        page.wait_for_timeout(300)  # hold: the beam levels before the next press
    raise AssertionError(f"4 presses of what the page said did not run the exercise: {hint!r}")


def _to_balance(page, lab: str) -> None:
    """Into balance as a student would: press it while the page offers it; a manoeuvre
    under way (the program's throw, whose button is off meanwhile) ends in balance by
    itself, and balance cannot be pressed again once it runs."""
    button = "#mode-buttons button[data-mode=balance]"
    for _ in range(20):
        if _state(lab)["mode"] == "balance":
            return
        if not page.is_disabled(button):
            # switched off between the look and the press: look again
            with contextlib.suppress(PlaywrightTimeout):
                page.click(button, timeout=2000)
        page.wait_for_timeout(300)
    state = _state(lab)
    assert state["mode"] == "balance", (state["mode"], state["allowed_modes"], state["safety"])


@pytest.mark.parametrize("name", _presets())
def test_journey_through_the_preset(lab, pages, name):
    teacher, student, observer = pages["teacher"], pages["student"], pages["observer"]
    preset = SHIPPED[name]
    teacher.select_option("#preset-select", name)
    teacher.click("#preset-activate")
    state = _wait(lab, lambda s: s["preset"] == name)
    assert state["preset"] == name
    student.wait_for_function(
        "t => document.querySelector('#preset-title').textContent.includes(t)", arg=preset.title
    )
    assert student.inner_text("#role") == "driver"  # activation kept the student's lease

    # -- gains: type each unlocked one into its field, Apply ------------------------------
    limits = state["limits"]["gains"]
    student.wait_for_function(  # the form is the new preset's
        "names => names.every(n => document.querySelector('#gain-' + n))", arg=list(limits)
    )
    expected: dict[str, float | bool] = {}
    switches: list[str] = []
    for gain, spec in limits.items():
        if spec.get("locked"):
            assert student.is_disabled(f"#gain-{gain}")
            continue
        if isinstance(spec["value"], bool):
            student.click(f"#gain-{gain}")
            expected[gain] = not state["gains"][gain]
            switches.append(gain)
            continue
        scale = PAGE_SCALE.get(spec.get("unit", ""), 1.0)
        new = _new_value(gain, name, spec, state["gains"][gain])
        student.fill(f"#gain-{gain}", f"{new * scale:.9g}")
        expected[gain] = new
    numbers = [g for g in expected if g not in switches]
    if numbers:  # a value out of range is refused next to its field, in the page's units
        first, spec = numbers[0], limits[numbers[0]]
        scale = PAGE_SCALE.get(spec.get("unit", ""), 1.0)
        student.fill(f"#gain-{first}", f"{spec['max'] * scale * 2 + 1:.9g}")
        layout = [student.locator(s).bounding_box() for s in ("#messages", "#controls")]
        student.click("#gains-apply")
        error = student.inner_text(f'[data-error-for="gains.{first}"]')
        assert "must be within" in error and (spec.get("label") or first) in error, error
        assert _state(lab)["gains"] == state["gains"]  # nothing was sent
        student.click("#gains-apply")  # a second press: still one message, nothing moves
        assert student.locator("#gains-form .field-error:not(:empty)").count() == 1
        assert [student.locator(s).bounding_box() for s in ("#messages", "#controls")] == layout
        student.fill(f"#gain-{first}", f"{expected[first] * scale:.9g}")
    if expected:
        t_apply = _state(lab)["t"]
        student.click("#gains-apply")
        applied = _wait(lab, lambda s: all(_same(s["gains"][g], v) for g, v in expected.items()))
        for gain, value in expected.items():
            assert _same(applied["gains"][gain], value), (gain, applied["gains"][gain], value)
        student.wait_for_function(
            f"app.buf.t.length && app.buf.t[app.buf.t.length - 1] > {t_apply}"
        )
        _observer_shows_gains(observer, expected, limits)
        if switches:  # switches back: a blind estimator should not cost the ball
            for gain in switches:
                student.click(f"#gain-{gain}")
            student.click("#gains-apply")
            back = _wait(lab, lambda s: all(s["gains"][g] is state["gains"][g] for g in switches))
            assert all(back["gains"][g] is state["gains"][g] for g in switches)
    else:
        assert not numbers

    # -- recover whatever the start did (ex01: the motor is off; ex04: its printed gains) --
    assert _follow_the_page(student, lab) in RUNNING

    # -- reference: the slider, seen by the observer ----------------------------------------
    if "balance" in preset.modes:
        _to_balance(student, lab)
        mm = round(min(max(20.0, preset.d_min * 1000), preset.d_max * 1000))
        student.fill("#ref-slider", str(mm))
        state = _wait(lab, lambda s: math.isclose(s["reference"]["d"], mm / 1000))
        assert math.isclose(state["reference"]["d"], mm / 1000)
        observer.wait_for_function(
            "mm => document.querySelector('#ref-slider').value === String(mm)", arg=mm
        )

    # -- every mode the exercise allows -------------------------------------------------------
    for mode in preset.modes:
        if mode in ("stop", "revolve"):
            continue
        if mode == "throw":
            _throw(student, observer, lab, preset)
            continue
        if _state(lab)["mode"] == mode:
            continue  # already there (a mode may not be re-entered)
        disabled = student.is_disabled(f"#mode-buttons button[data-mode={mode}]")
        if disabled and _follow_the_page(student, lab) == mode:
            continue
        with student.expect_response("**/api/mode") as response:
            student.click(f"#mode-buttons button[data-mode={mode}]")
        answer = response.value.json()
        if "result" not in answer:  # the ball moved on meanwhile (it left the tip in hold)
            assert answer["field"] == "mode", answer  # refused, naming why
            assert _follow_the_page(student, lab) == mode  # the page's advice gets there
        elif mode == "hold" and answer["result"]["mode"] == "balance_round":
            # the ball fell off the tip meanwhile and the loop stopped; hold from stop
            # re-arms a rounded-end exercise with the ball back on the tip (lab.py: in hold
            # the level beam would drop it), as the page's hint then says
            assert preset.initial_mode == "balance_round", answer
        else:
            assert answer["result"]["mode"] == mode  # the loop entered it
        _observer_shows_mode(observer, lab)

    # -- STOP, then back to a running exercise by following the page ---------------------------
    student.click("#stop-btn")
    state = _wait(lab, lambda s: s["mode"] == "stop")
    assert state["mode"] == "stop"
    student.wait_for_function("document.querySelector('#mode-hint').textContent.includes('hold')")
    _observer_shows_mode(observer, lab)
    assert _follow_the_page(student, lab) in RUNNING
    if preset.initial_mode != "balance_round":
        # (balance-round: the served sim has the thesis's tuned ball friction, with which
        # no controller holds the ball on the tip, solutions.toml; it falls in 0.5 s)
        student.wait_for_timeout(500)
        state = _state(lab)
        assert state["mode"] in RUNNING and state["sample"]["contact"] != "lost", state["safety"]

    # -- the observer cannot command ----------------------------------------------------------
    assert observer.inner_text("#role") == "observer"
    assert observer.is_disabled("#gains-apply")
    assert all(b.is_disabled() for b in observer.query_selector_all("#mode-buttons button"))
    assert "HTTP 5" not in student.inner_text("#messages")


def _same(a, b) -> bool:
    if isinstance(b, bool):
        return a is b
    return math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-12)


def _observer_shows_gains(observer, expected: dict, limits: dict) -> None:
    """The observer's gain fields come to show ``expected`` (SI) in the page's units."""
    shown = {
        g: v if isinstance(v, bool) else v * PAGE_SCALE.get(limits[g].get("unit", ""), 1.0)
        for g, v in expected.items()
    }
    observer.wait_for_function(
        """want => Object.entries(want).every(([g, v]) => {
          const el = document.querySelector('#gain-' + g);
          return typeof v === 'boolean' ? el.checked === v
            : Math.abs(Number(el.value) - v) <= 1e-5 * Math.max(1, Math.abs(v)); })""",
        arg=shown,
    )


def _observer_shows_mode(observer, lab: str) -> None:
    """The observer's badge comes to show the loop's mode (asked again if it moved on)."""
    for _ in range(5):
        mode = _state(lab)["mode"]
        try:
            observer.wait_for_function(
                "m => document.querySelector('#mode').textContent.startsWith('mode ' + m)",
                arg=mode,
                timeout=2000,
            )
            return
        except PlaywrightTimeout:
            continue
    raise AssertionError(f"the observer's page does not show the mode {mode!r}")


def _throw(student, observer, lab: str, preset) -> None:
    """An empty target is refused in the page; a planned throw shows its phases to all."""
    state = _state(lab)
    if state["mode"] != "balance":
        student.click("#mode-buttons button[data-mode=balance]")
        _wait(lab, lambda s: s["mode"] == "balance")
    student.fill("#throw-target", "")
    student.click("#mode-buttons button[data-mode=throw]")
    assert "enter a number" in student.inner_text('[data-error-for="target"]')
    assert _state(lab)["mode"] == "balance"  # nothing was sent
    release, target = preset.d_min * 1000 + 20, preset.d_max * 1000 - 20
    student.fill("#throw-release", f"{release:.0f}")
    student.fill("#throw-target", f"{target:.0f}")
    observer.evaluate(  # the observer's mode badge, every text it shows
        """() => { window.seen = []; new MutationObserver(() => seen.push(
          document.querySelector('#mode').textContent)).observe(document.querySelector('#mode'),
          {childList: true, characterData: true, subtree: true}); }"""
    )
    student.click("#mode-buttons button[data-mode=throw]")
    state = _wait(lab, lambda s: s["mode"] == "throw" and s["phase"] not in ("", "balancing"))
    assert state["mode"] == "throw" and state["phase"], state["phase"]
    state = _wait(lab, lambda s: s["mode"] != "throw", timeout=30)
    assert state["mode"] in ("balance", "stop", "hold")
    seen = observer.evaluate("window.seen")
    phases = {s.split(" / ", 1)[1] for s in seen if s.startswith("mode throw / ")}
    assert phases, seen  # the observer saw the throw's phases
    assert phases <= {"approach", "wind-up", "launch", "flight", "catch", "balance"}, phases


def test_the_teacher_edits_the_running_preset_while_a_student_drives(lab, pages):
    teacher, student = pages["teacher"], pages["student"]
    teacher.select_option("#preset-select", "thesis-pid")
    teacher.click("#preset-activate")
    _wait(lab, lambda s: s["preset"] == "thesis-pid")
    student.wait_for_selector("#gain-kp")
    assert _follow_the_page(student, lab) == "balance"
    recordings = len(httpx.get(f"{lab}/api/recordings").json())
    before = _state(lab)
    teacher.click("#preset-edit")
    teacher.fill('#preset-editor [data-field="gains.kp.value"]', "0.005")
    teacher.click("#editor-save")
    state = _wait(lab, lambda s: s["gains"]["kp"] == 0.005)
    assert state["gains"]["kp"] == 0.005 and state["limits"]["gains"]["kp"]["value"] == 0.005
    student.wait_for_function("document.querySelector('#gain-kp').value === '0.005'")
    assert state["mode"] == before["mode"] == "balance"  # the run goes on
    assert state["t"] > before["t"]
    assert len(httpx.get(f"{lab}/api/recordings").json()) == recordings  # no program restart
    events = [e["message"] for e in httpx.get(f"{lab}/api/events").json()]
    assert any("updated by the teacher (the run goes on)" in m for m in events), events[-3:]
    assert student.inner_text("#role") == "driver"


def test_a_student_records_replays_and_downloads_a_run(lab, pages):
    """Record on the page, stop, replay it in the plots (the slider moves through it, Back
    to live leaves it), download its CSV through the page's link: the contract columns,
    as many rows as the list says."""
    from server.telemetry import COLUMNS

    student = pages["student"]
    assert _follow_the_page(student, lab) in RUNNING
    student.click("#rec-start")
    state = _wait(lab, lambda s: bool(s["recording"]))
    rec_id, t0 = state["recording"], state["t"]
    _wait(lab, lambda s: s["t"] > t0 + 2.0)  # two seconds of the run
    student.click("#rec-stop")
    _wait(lab, lambda s: not s["recording"])
    item = student.locator("#rec-list li", has_text=f"{rec_id}.csv")
    item.locator("button", has_text="replay").click()
    student.wait_for_selector("#replay-bar:not([hidden])")
    student.wait_for_function("Number(document.querySelector('#plot-d').dataset.points) > 300")
    duration = float(student.get_attribute("#replay-slider", "max"))
    samples = {r["id"]: r for r in httpx.get(f"{lab}/api/recordings").json()}[rec_id]["samples"]
    # the replay spans the recording from its start: its samples at 200 Hz (how long the
    # stop took to press depends on the machine's load, so no wall-clock bound)
    assert duration >= 1.9 and abs(duration - samples * 0.005) < 0.05, (duration, samples)
    student.fill("#replay-slider", f"{duration / 2:.2f}")
    student.wait_for_function(
        "t => document.querySelector('#replay-time').textContent.startsWith(t)",
        arg=f"{duration / 2:.2f}",
    )
    student.click("#replay-live")
    student.wait_for_selector("#replay-bar", state="hidden")
    with student.expect_download() as download:
        item.locator("a", has_text=f"{rec_id}.csv").click()
    lines = Path(download.value.path()).read_text().strip().splitlines()
    listed = {r["id"]: r for r in httpx.get(f"{lab}/api/recordings").json()}[rec_id]
    assert lines[0].split(",") == list(COLUMNS)
    assert len(lines) - 1 == listed["samples"] >= 380  # 200 Hz for about 2 s


def test_goal_line_controls_above_the_fold_and_screenshots(lab, pages):
    """Each size's screenshot goes to docs/img/; at 1366x768 the goal, the mode buttons,
    the reference, every unlocked gain with Apply, and STOP need no scrolling."""
    teacher = pages["teacher"]
    teacher.select_option("#preset-select", "thesis-pid")  # the most unlocked gains
    teacher.click("#preset-activate")
    _wait(lab, lambda s: s["preset"] == "thesis-pid")
    browser = teacher.context.browser
    for width, height in ((1366, 768), (1920, 1080), (390, 844)):
        context = browser.new_context(viewport={"width": width, "height": height})
        page = context.new_page()
        page.route("**/?hideViserLogo*", lambda r: r.abort())
        page.goto(lab)
        page.wait_for_selector("#conn.on")
        page.wait_for_function("Number(document.querySelector('#plot-d').dataset.points) > 300")
        assert page.inner_text("#goal") == f"Goal: {SHIPPED['thesis-pid'].description}"
        labels = page.eval_on_selector_all("#gains-form label", "ls => ls.map(l => l.textContent)")
        assert "Kp, proportional" in labels and not any("_" in text for text in labels)
        if (width, height) == (1366, 768):
            for selector in ("#goal", "#mode-buttons button", "#ref-slider", "#gains-apply",
                             "#stop-btn", "#gain-kp", "#gain-position_mode"):  # fmt: skip
                box = page.locator(selector).first.bounding_box()
                assert box and box["y"] >= 0 and box["y"] + box["height"] <= height, (
                    selector, box)  # fmt: skip
        # without the 3D view: software WebGL starves the page here (fonts, clicks wait a
        # minute); test_browser.py pictures and tests the 3D view (docs/img/lab-page.png)
        page.screenshot(path=str(IMG / f"lab-{width}x{height}.png"))
        context.close()
