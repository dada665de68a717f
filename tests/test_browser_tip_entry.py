"""Issue 16's entry into rounded-end balancing, in Debian's Chromium, as a student presses
it: balance_round from hold, the page saying what the beam does and what to do, the
simulator's hand placing the ball from the page's button, the camera starting the
balancing."""

from __future__ import annotations

import shutil
import time

import httpx
import pytest

from server.control.tip_entry import SEEN
from tests.conftest import serve_lab
from tests.test_browser_journeys import _wait

CHROMIUM = shutil.which("chromium")
pytestmark = pytest.mark.skipif(
    CHROMIUM is None, reason="Debian's chromium is not installed (apt-get install chromium)"
)

PRESET = """\
name = "tip-entry"
title = "Onto the rounded end"
pipeline = "lqr"
modes = ["hold", "balance", "balance_round", "stop"]
initial_mode = "hold"
"""


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    from server.api.app import ServerConfig

    presets = tmp_path_factory.mktemp("presets")
    (presets / "tip-entry.toml").write_text(PRESET)
    config = ServerConfig(data_dir=tmp_path_factory.mktemp("tip"), viser_port=None,
                          presets_dir=presets, preset="tip-entry")  # fmt: skip
    with serve_lab(config) as (url, _):
        yield url


def test_balance_round_from_hold_presents_the_tip_and_the_placed_ball_is_balanced(lab):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True,
                                    args=["--no-sandbox"])  # fmt: skip
        page = browser.new_page(viewport={"width": 1366, "height": 768})
        page.goto(lab)
        page.wait_for_selector("#conn.on")
        page.click("#driver-btn")
        page.wait_for_selector("#role.on")
        observer = browser.new_context(viewport={"width": 1366, "height": 768}).new_page()
        observer.goto(lab)  # a classmate's page: sees the wait, cannot place the ball
        observer.wait_for_selector("#conn.on")
        assert page.is_hidden("#tip-entry")  # nothing to place in hold
        with page.expect_response("**/api/mode") as response:
            page.click("#mode-buttons button[data-mode=balance_round]")
        assert response.value.status == 200, response.value.json()
        waiting = _wait(lab, lambda s: s["phase"] == "wait_ball", 20)
        assert waiting["mode"] == "balance_round" and waiting["safety"]["ok"], waiting
        page.wait_for_selector("#tip-entry:not([hidden])")
        assert "balancing starts when the camera sees it" in page.inner_text("#mode-hint")
        observer.wait_for_function(
            "() => document.getElementById('mode').textContent.includes('wait_ball')"
        )
        assert "balancing starts when the camera sees it" in observer.inner_text("#mode-hint")
        assert observer.is_disabled("#place-tip")  # only the driver places it
        with page.expect_response("**/api/place_tip") as response:
            page.click("#place-tip")
        assert response.value.status == 200, response.value.json()
        end, seen = time.monotonic() + 20, []
        while not seen and time.monotonic() < end:
            events = httpx.get(f"{lab}/api/events", timeout=10).json()
            seen = [e for e in events if e.get("message") == SEEN]
            time.sleep(0.1)
        assert seen, events[-5:]
        page.wait_for_selector("#tip-entry", state="hidden")  # the wait is over
        observer.wait_for_selector("#tip-entry", state="hidden")
        browser.close()
