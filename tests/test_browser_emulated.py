"""A preset's journey in Debian's Chromium on the emulated rig (``flyingball serve --rig
emulated --preset throw``): the hardware path (moteus driver over the virtual CAN bus,
rendered frames through the detector) under the page, as tests/test_browser.py drives
the simulated one. Take the driver role, apply a gain, balance, throw, STOP."""

from __future__ import annotations

import pytest

from tests.test_browser import ARGS, CHROMIUM
from tests.test_serve_emulated import _settled_at, _wait, served

pytestmark = pytest.mark.skipif(
    CHROMIUM is None, reason="Debian's chromium is not installed (apt-get install chromium)"
)


#: The shipped throw preset without its program (which would throw before the page loads).
BY_HAND = """
name = "throw-by-hand"
title = "The throw, by hand"
pipeline = "lqr"
modes = ["hold", "balance", "throw", "stop"]
initial_mode = "balance"

[reference]
d = -0.05
ball = -0.05
"""


def test_throw_journey_on_the_emulated_rig(tmp_path):
    from playwright.sync_api import sync_playwright

    data = tmp_path / "data"
    (data / "presets").mkdir(parents=True)
    (data / "presets" / "throw-by-hand.toml").write_text(BY_HAND)
    with served(data, "--preset", "throw-by-hand") as (http, _), sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
        page = browser.new_page(viewport={"width": 1280, "height": 1100})
        errors: list[str] = []
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        viser = http.get("/api/state").json()["viser_port"]
        page.route(f"**:{viser}/**", lambda route: route.abort())  # software WebGL: too slow
        page.goto(str(http.base_url))
        page.wait_for_selector("#conn.on")
        page.wait_for_function("document.getElementById('rig').textContent !== 'rig ?'")
        assert page.inner_text("#rig") == "emulated rig (no hardware)"
        assert page.is_hidden("#sim-reset")  # the simulated rig's controls are not offered

        page.click("#driver-btn")
        page.wait_for_selector("#role.on")
        assert page.inner_text("#role") == "driver"

        page.fill("#gain-ref_rate", "200")  # the page shows m/s as mm/s
        page.click("#gains-apply")
        page.wait_for_function("document.getElementById('messages').textContent !== ''")
        said = page.inner_text("#messages")
        state = _wait(http, lambda s: s["gains"]["ref_rate"] == 0.2)
        assert state["gains"]["ref_rate"] == 0.2 and state["gains"]["q_d"] == 200000.0, said
        assert state["gains"]["kalman"] is True  # the page sends the on/off gain as it is

        page.click("#mode-buttons button[data-mode=balance]")
        state = _wait(
            http, lambda s: s["mode"] == "balance" and abs(s["sample"]["d"] + 0.05) < 0.003
        )
        said = [e["message"] for e in http.get("/api/events").json()]
        assert state["mode"] == "balance" and abs(state["sample"]["d"] + 0.05) < 0.003, said

        page.fill("#throw-release", "-50")
        page.fill("#throw-target", "50")
        page.click("#mode-buttons button[data-mode=throw]")
        state = _wait(http, lambda s: s["mode"] == "throw", timeout=10.0)
        assert state["mode"] == "throw"
        # the balance after the catch keeps the reference: move it to the target meanwhile
        page.eval_on_selector(
            "#ref-slider", "el => { el.value = 50; el.dispatchEvent(new Event('change')); }"
        )
        state = _wait(http, _settled_at(0.05))  # caught and balanced at the target
        sample = state["sample"]
        assert state["mode"] == "balance" and state["safety"]["ok"]
        said = [e["message"] for e in http.get("/api/events").json() if e["kind"] != "physics"]
        assert abs(sample["d"] - 0.05) < 0.003 and sample["contact"] == "flat", said
        assert abs(sample["d_measured"] - sample["d"]) < 0.002  # and seen by the camera
        assert any("throw finished" in m for m in said)  # caught, not failed or stopped

        page.click("#stop-btn")
        state = _wait(http, lambda s: s["mode"] == "stop")
        page.wait_for_selector("#mode:has-text('stop')")
        assert state["mode"] == "stop"
        browser.close()
    assert errors == []


def test_the_teacher_page_says_why_a_revolve_is_disabled(tmp_path, monkeypatch):
    """A rig whose ball friction no turn can carry (twice the model's): the teacher presses
    Activate on the revolve preset and the page's status line says the revolve is
    disabled and why; the exercise runs on."""
    from playwright.sync_api import sync_playwright

    from tests.conftest import TEACHER_PASSWORD

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    config = tmp_path / "rig.toml"
    config.write_text("[model]\nb2 = 2e-4\n")
    with served(tmp_path / "data", "--config", str(config)) as (http, _), sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
        page = browser.new_page(viewport={"width": 1280, "height": 1100})
        viser = http.get("/api/state").json()["viser_port"]
        page.route(f"**:{viser}/**", lambda route: route.abort())
        page.goto(str(http.base_url))
        page.wait_for_selector("#conn.on")
        page.fill("#password", TEACHER_PASSWORD)
        page.click("#login-form button")
        page.wait_for_selector("#teacher-tools:not([hidden])")
        page.select_option("#preset-select", "revolve")
        page.evaluate(  # every text the status line shows: a later message may replace one
            """() => { window.said = []; const el = document.getElementById('messages');
              new MutationObserver(() => said.push(el.textContent)).observe(el,
              {childList: true, characterData: true, subtree: true}); }"""
        )
        page.click("#preset-activate")
        said = page.wait_for_function(  # planning the rig's turns first: slow on a busy machine
            "() => window.said.find(t => t.includes('revolve is disabled'))", timeout=240_000
        ).json_value()
        assert "no half turn for b2=0.0002" in said
        state = http.get("/api/state").json()
        assert state["preset"] == "revolve" and state["loop_running"]
        browser.close()
