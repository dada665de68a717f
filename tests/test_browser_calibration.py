"""The calibration page in Debian's Chromium on the emulated rig: log in as the teacher,
start, see the camera image, move the threshold slider, capture the first three steps on
the page (the other nine through the API, to keep the test short), fit and save.

The screenshot goes to docs/img/calibration.png (docs/calibration.md shows it).
"""

from __future__ import annotations

import httpx
import pytest

from tests.conftest import TEACHER_PASSWORD
from tests.test_browser_teacher import ARGS, CHROMIUM, IMG

pytestmark = pytest.mark.skipif(
    CHROMIUM is None, reason="Debian's chromium is not installed (apt-get install chromium)"
)

STEPS = 3  # steps 1-2 at 0 deg, step 3 turns the beam to 60 deg


def test_teacher_calibrates_on_the_page(emulated_server):
    from playwright.sync_api import TimeoutError as PlaywrightTimeout
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
        page = browser.new_page(viewport={"width": 1100, "height": 1000})
        errors: list[str] = []
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        page.goto(f"{emulated_server.url}/calibration")
        page.wait_for_selector("#login-card:not([hidden])")
        page.fill("#password", TEACHER_PASSWORD)
        page.click("#login-form button")
        page.wait_for_selector("#login-card[hidden]", state="attached")
        assert page.inner_text("#role") == "teacher"

        page.click("#start-btn")  # the lab is balancing: the page puts it in hold first
        page.wait_for_function("document.getElementById('cam').naturalWidth === 240")
        page.wait_for_function("!document.getElementById('next-btn').disabled")

        page.eval_on_selector(
            "#threshold",
            "el => { el.value = '80'; el.dispatchEvent(new Event('input', {bubbles: true})); }",
        )
        page.wait_for_function("document.getElementById('threshold-value').textContent === '80'")
        for step in range(1, STEPS + 1):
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
        assert page.inner_text("#step-error") == ""
        page.wait_for_function(
            "document.getElementById('detection').textContent.startsWith('found')"
        )

        with httpx.Client(base_url=emulated_server.url, timeout=30) as http:
            token = http.post("/api/login", json={"password": TEACHER_PASSWORD}).json()["token"]
            teacher = {"Authorization": f"Bearer {token}"}
            for step in range(STEPS + 1, 13):
                http.post("/api/calibration/move", json={"step": step}, headers=teacher)
                r = http.post("/api/calibration/capture", json={"step": step}, headers=teacher)
                assert r.status_code == 200, r.text
            status = http.get("/api/calibration", headers=teacher).json()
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
        browser.close()
    assert errors == []
    assert status["settings"]["threshold"] == 80.0
    assert status["steps"][2]["theta_deg"] == pytest.approx(60.0, abs=1.0)
    assert 0 < rms < 0.15  # mm, as the API test measures (the camera shakes 0.25 mm)
    assert str(emulated_server.data_dir / "emulated-rig.toml") in saved
