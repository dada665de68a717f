"""The calibration page in Debian's Chromium through ``flyingball serve --rig emulated``
(the command a teacher rehearses with): log in as the teacher, start, see the camera
image, move the threshold slider, capture the 12 steps on the page, fit, save, finish.

The screenshot goes to docs/img/calibration.png (docs/calibration.md shows it).
"""

from __future__ import annotations

import pytest

from tests.conftest import TEACHER_PASSWORD
from tests.test_browser_teacher import ARGS, CHROMIUM, IMG
from tests.test_serve_emulated import served

pytestmark = pytest.mark.skipif(
    CHROMIUM is None, reason="Debian's chromium is not installed (apt-get install chromium)"
)


def open_as_teacher(page, url: str) -> None:
    """The calibration page at ``url``, logged in as the teacher with its own form."""
    page.goto(url)
    page.wait_for_selector("#login-card:not([hidden])")
    page.fill("#password", TEACHER_PASSWORD)
    page.click("#login-form button")
    page.wait_for_selector("#login-card[hidden]", state="attached")


def test_teacher_calibrates_on_the_page(tmp_path):
    from playwright.sync_api import TimeoutError as PlaywrightTimeout
    from playwright.sync_api import sync_playwright

    data = tmp_path / "data"
    with served(data, "--viser-port", "0") as (http, _), sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
        page = browser.new_page(viewport={"width": 1100, "height": 1000})
        errors: list[str] = []
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        open_as_teacher(page, f"{http.base_url}/calibration")
        assert page.inner_text("#role") == "teacher"
        page.wait_for_function("document.getElementById('rig').textContent !== 'rig ?'")
        assert page.inner_text("#rig") == "emulated rig (no hardware)"

        page.click("#start-btn")  # the lab is balancing: the page puts it in hold first
        page.wait_for_function("document.getElementById('cam').naturalWidth === 240")
        page.wait_for_function("!document.getElementById('next-btn').disabled")
        student = browser.new_page()  # a student's lab page meanwhile: it says why
        viser = http.get("/api/state").json()["viser_port"]
        student.route(f"**:{viser}/**", lambda route: route.abort())  # no 3D view needed
        student.goto(f"{http.base_url}/")
        student.wait_for_function(
            "document.getElementById('mode-hint').textContent.includes('calibrating the camera')"
        )
        assert "calibrate" in student.inner_text("#mode")
        student.close()

        page.eval_on_selector(
            "#threshold",
            "el => { el.value = '80'; el.dispatchEvent(new Event('input', {bubbles: true})); }",
        )
        page.wait_for_function("document.getElementById('threshold-value').textContent === '80'")
        for step in range(1, 13):
            page.click("#next-btn")
            try:
                page.wait_for_function(
                    f"(() => {{ const td = document.querySelector("
                    f"'#steps-table tr[data-step=\"{step}\"] td.pixel');"
                    f" return td && td.textContent !== '-'; }})()",
                    timeout=30_000,
                )
            except PlaywrightTimeout:  # say what the page said (a refused or failed capture)
                said = [page.inner_text(f"#{i}") for i in ("cal-message", "step-error", "messages")]
                raise AssertionError(f"step {step} captured nothing: {said}") from None
            page.wait_for_function("!document.getElementById('next-btn').disabled")
        assert page.inner_text("#step-error") == ""
        page.wait_for_function(
            "document.getElementById('detection').textContent.startsWith('found')"
        )
        token = http.post("/api/login", json={"password": TEACHER_PASSWORD}).json()["token"]
        status = http.get("/api/calibration", headers={"Authorization": f"Bearer {token}"}).json()
        page.wait_for_function("!document.getElementById('fit-btn').disabled")
        page.click("#fit-btn")
        page.wait_for_function(
            "document.getElementById('result-figures').textContent.startsWith('Reprojection')"
        )
        rms = float(page.inner_text("#result-figures b"))
        page.add_style_tag(content="header, #messages { position: static !important; }")
        page.screenshot(path=str(IMG / "calibration.png"), full_page=True)
        page.click("#save-btn")
        page.wait_for_function("document.getElementById('saved').textContent.startsWith('Saved')")
        saved = page.inner_text("#saved")
        page.click("#finish-btn")
        page.wait_for_function(
            "document.getElementById('cal-message').textContent.startsWith('Not calibrating')",
            timeout=30_000,
        )
        state = http.get("/api/state").json()
        browser.close()
    assert errors == []
    assert status["settings"]["threshold"] == 80.0
    for s in status["steps"]:  # the beam was where each step asked (the encoder's angle)
        assert (s["theta_deg"] - s["angle_deg"] + 180) % 360 - 180 == pytest.approx(0.0, abs=1.0)
    assert 0 < rms < 0.15  # mm, as the API test measures (the camera shakes 0.25 mm)
    assert str(data / "emulated-rig.toml") in saved
    # the calibration ended in hold with the ball back on the level beam
    assert not state["calibrating"] and state["mode"] == "hold"
    assert state["sample"]["contact"] == "flat" and abs(state["sample"]["theta"]) < 0.02
