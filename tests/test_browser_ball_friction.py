"""The b2 measurement on the calibration page in Debian's Chromium, on a simulated rig
whose ball has the friction the test set: log in, Start, watch the prompt, see b2 and
the releases, try to write it (the simulated rig has no rig config), Done; Cancel during
the releases stops them, and another teacher's page and an observer's (other browser
contexts) see the measurement run and stop. On the emulated rig, Write puts the measured
b2 in use in the running lab, and a second page shows it and how far the planning for it
is."""

from __future__ import annotations

import contextlib
import functools
import re
import threading
from collections.abc import Iterator

import pytest

from sim.params import Params
from tests.conftest import _lab
from tests.test_ball_friction_page import TILTS, TRUE_B2, sim_core
from tests.test_browser_calibration import open_as_teacher
from tests.test_browser_teacher import ARGS, CHROMIUM

pytestmark = pytest.mark.skipif(
    CHROMIUM is None, reason="Debian's chromium is not installed (apt-get install chromium)"
)
#: the text of an element of the page, for wait_for_function
TEXT = "([id, text]) => document.getElementById(id).textContent.startsWith(text)"
#: the simulated rig whose ball has the friction the test set
SIM = {"core_factory": functools.partial(functools.partial, sim_core)}


@contextlib.contextmanager
def _lab_and_browser(tmp_path, **options) -> Iterator[tuple]:
    """The lab server of ``options`` (no 3D view) and Chromium: ``(lab, browser)``."""
    from playwright.sync_api import sync_playwright

    with _lab(tmp_path, viser_port=None, **options) as lab, sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
        try:
            yield lab, browser
        finally:
            browser.close()


def _pages(browser, n: int, errors: list[str]) -> list:
    """``n`` pages, each in its own browser context (its own login), page errors kept."""
    pages = []
    for _ in range(n):
        page = browser.new_context(viewport={"width": 1100, "height": 1000}).new_page()
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        pages.append(page)
    return pages


def test_teacher_measures_b2_on_the_page(tmp_path):
    with _lab_and_browser(tmp_path, **SIM) as (lab, browser):
        page = browser.new_page(viewport={"width": 1100, "height": 1000})
        errors: list[str] = []
        page.on("pageerror", lambda exc: errors.append(str(exc)))

        open_as_teacher(page, f"{lab.url}/calibration")
        page.fill("#b2-tilts", "0.5")  # refused, naming the field and the range
        page.click("#b2-start-btn")
        page.wait_for_function("document.getElementById('b2-error').textContent !== ''")
        refused = page.inner_text("#b2-error")
        page.fill("#b2-tilts", ", ".join(str(t) for t in TILTS))
        page.click("#b2-start-btn")  # the lab is balancing: the page puts it in hold first
        page.wait_for_function(
            "document.getElementById('b2-prompt').textContent.startsWith('Release 1 of 2')"
        )
        hands = page.inner_text("#b2-hands")
        page.wait_for_function(
            "document.getElementById('b2-result').textContent.startsWith('b2 =')", timeout=60_000
        )
        result = page.inner_text("#b2-result")
        rows = page.locator("#b2-releases tbody tr").count()
        page.click("#b2-save-btn")
        page.wait_for_function(  # past "Writing b2 ...": the server's answer
            "/^(?!Writing).+/.test(document.getElementById('b2-saved').textContent)"
        )
        saved = page.inner_text("#b2-saved")
        in_use = page.inner_text("#b2-in-use")
        page.click("#b2-cancel-btn")  # Done: the measurement is forgotten
        page.wait_for_function(
            "document.getElementById('b2-result').textContent === 'not measured yet'"
        )
        state = lab.state()
        with lab.client() as http:  # why, if the lab is not where it should be
            events = [e["message"] for e in http.get("/api/events").json()]
    assert errors == []
    assert refused.startswith("tilts.0: must be within [-0.15, 0.15] rad"), refused
    assert "simulated rig the lab's own hands place and lift the ball" in hands
    b2 = float(re.match(r"b2 = (\S+) N m s/rad", result).group(1))
    assert b2 == pytest.approx(TRUE_B2, rel=0.10)
    assert "R² 0.99" in result and rows == 2
    assert "no rig config" in saved
    used = re.fullmatch(r"The lab's model uses b2 = (\S+) N m s/rad\.", in_use)
    assert float(used.group(1)) == pytest.approx(Params.thesis().b2, rel=1e-3), in_use  # kept
    assert state["mode"] == "hold" and not state["measuring"], events


def test_cancel_stops_the_measurement_and_every_page_sees_it(tmp_path):
    with _lab_and_browser(tmp_path, **SIM) as (lab, browser):
        errors: list[str] = []
        # the measuring teacher, another teacher, an observer
        teacher, other, observer = _pages(browser, 3, errors)
        open_as_teacher(teacher, f"{lab.url}/calibration")
        open_as_teacher(other, f"{lab.url}/calibration")
        observer.goto(f"{lab.url}/calibration")
        observer.wait_for_selector("#login-card:not([hidden])")
        teacher.click("#b2-start-btn")  # the page's four default tilts
        teacher.wait_for_function(TEXT, arg=["b2-prompt", "Release 1 of 4"])
        other.wait_for_function(TEXT, arg=["b2-prompt", "Release "])
        watching = {"prompt": other.inner_text("#b2-prompt"),
                    "start": other.is_disabled("#b2-start-btn"),
                    "cancel": other.inner_text("#b2-cancel-btn")}  # fmt: skip
        observer.wait_for_function(TEXT, arg=["b2-prompt", "The teacher is measuring"])
        buttons = [observer.is_disabled(f"#b2-{b}-btn") for b in ("start", "cancel")]
        seen = {"prompt": observer.inner_text("#b2-prompt"), "buttons": buttons}
        teacher.click("#b2-cancel-btn")
        stopped = "Stopped: ball-friction measurement cancelled on the page."
        for page in (teacher, other):
            page.wait_for_function(TEXT, arg=["b2-prompt", stopped])
        observer.wait_for_function("document.getElementById('b2-prompt').textContent === ''")
        shown = {"result": teacher.inner_text("#b2-result"),
                 "start": teacher.is_disabled("#b2-start-btn"),
                 "done": teacher.inner_text("#b2-cancel-btn")}  # fmt: skip
        state = lab.state()
        with lab.client() as http:  # why, if the lab is not where it should be
            events = [e["message"] for e in http.get("/api/events").json()]
    assert errors == []
    assert watching["prompt"].startswith("Release ") and " of 4 (tilt " in watching["prompt"]
    assert watching["start"] and watching["cancel"] == "Cancel", watching
    assert "the lab is in calibrate until it ends" in seen["prompt"]
    assert seen["buttons"] == [True, True], seen
    assert shown["result"] == "No b2: the measurement stopped before its last release.", shown
    assert not shown["start"] and shown["done"] == "Done", shown
    assert state["mode"] == "hold" and not state["measuring"] and state["safety"]["ok"], events


def _held_planner(monkeypatch, release: threading.Event) -> None:
    """The web side's planning for a preset reports a first step of seven and waits for
    ``release`` (a revolve's turns take half a minute to plan), then plans as it does."""
    import server.commands

    real = server.commands.warm_revolve

    def held(preset, params, progress=None):
        if progress is not None:  # the web side's, not the loop's own configure
            progress(1, 7, "revolve: planning the turn for 0.5 b2")
            assert release.wait(60)
        return real(preset, params, progress)

    monkeypatch.setattr(server.commands, "warm_revolve", held)


def test_on_the_emulated_rig_write_puts_b2_in_use_and_every_page_shows_it(tmp_path, monkeypatch):
    """The real moteus library over the virtual CAN bus, the rendered camera: the teacher
    measures b2 and presses Write; while the exercise is planned for it both pages say how
    far (the planner held at its first step), then the page says the running lab uses it,
    and an observer's page (no login) shows the lab's model on the new b2, without a
    restart."""
    release = threading.Event()
    with _lab_and_browser(tmp_path, rig="emulated") as (lab, browser):
        errors: list[str] = []
        teacher, observer = _pages(browser, 2, errors)
        open_as_teacher(teacher, f"{lab.url}/calibration")
        observer.goto(f"{lab.url}/calibration")
        observer.wait_for_function(TEXT, arg=["b2-in-use", "The lab's model uses b2 = "])
        before = observer.inner_text("#b2-in-use")
        teacher.fill("#b2-tilts", ", ".join(str(t) for t in TILTS))
        teacher.click("#b2-start-btn")
        teacher.wait_for_function(TEXT, arg=["b2-result", "b2 ="], timeout=120_000)
        result = teacher.inner_text("#b2-result")
        _held_planner(monkeypatch, release)
        try:
            teacher.click("#b2-save-btn")
            step = "revolve: planning the turn for 0.5 b2 (1/7)"
            writing = f"Writing b2 and planning the exercise's manoeuvres for it: {step}"
            teacher.wait_for_function(TEXT, arg=["b2-saved", writing])
            observer.wait_for_function(
                "t => document.getElementById('b2-in-use').textContent.includes(t)",
                arg=f"Planning the exercise for it: {step}.",
            )
            planning = {"teacher": teacher.inner_text("#b2-saved"),
                        "observer": observer.inner_text("#b2-in-use")}  # fmt: skip
        finally:
            release.set()
        teacher.wait_for_function(  # past "Writing b2 ...": the server's answer
            "/^(?!Writing).+/.test(document.getElementById('b2-saved').textContent)",
            timeout=60_000,
        )
        saved = teacher.inner_text("#b2-saved")
        observer.wait_for_function(  # its next refresh: the lab's new model, planned
            "old => { const t = document.getElementById('b2-in-use').textContent;"
            " return t !== old && !t.includes('Planning'); }",
            arg=before,
        )
        after = observer.inner_text("#b2-in-use")
        state = lab.state()
        with lab.client() as http:  # why, if the lab is not where it should be
            events = [e["message"] for e in http.get("/api/events").json()]
    assert errors == []
    assert planning["observer"].startswith("The lab's model uses b2 = "), planning
    b2 = float(re.match(r"b2 = (\S+) N m s/rad", result).group(1))
    assert b2 == pytest.approx(Params.thesis().b2, rel=0.10)  # the emulated ball's
    in_use = r"The lab's model uses b2 = (\S+) N m s/rad\."
    assert float(re.fullmatch(in_use, before).group(1)) == pytest.approx(Params.thesis().b2)
    assert float(re.fullmatch(in_use, after).group(1)) == pytest.approx(b2, rel=1e-3), after
    used = re.search(r"the running lab uses b2 = (\S+) N m s/rad now", saved)
    assert used and float(used.group(1)) == pytest.approx(b2, rel=1e-3), saved
    assert state["b2"] == pytest.approx(b2, rel=1e-3) and state["mode"] == "hold", events
