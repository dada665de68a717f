"""The twin's "α model" trace on the plots, in Debian's Chromium: with the rounded-end
balance running on the simulated rig and the preset's twin off, the trace has no data
and draws nothing; the teacher switches the twin on in the page's preset editor (the
run goes on) and the trace fills with the model's ball angle and draws in the model's
colour beside the camera's, on the teacher's page and on a student's page open beside
it."""

from __future__ import annotations

import functools

import pytest

from server.lab import LabCore
from server.presets import Preset
from server.rigs import make_rig
from sim.params import IDENTIFIED_B2, Params
from tests.conftest import TEACHER_PASSWORD, serve_lab
from tests.test_browser_teacher import ARGS, CHROMIUM, _field

pytestmark = pytest.mark.skipif(
    CHROMIUM is None, reason="Debian's chromium is not installed (apt-get install chromium)"
)
#: the rounded end's exercise with the twin off
PRESET = """
name = "tip-no-twin"
title = "Rounded end, no model beside the rig"
pipeline = "lqr"
modes = ["hold", "balance_round", "stop"]
initial_mode = "balance_round"
twin = false
"""
#: the model's colour's pixels (plot.js's MODEL_COLOR, #f59e0b) in a canvas
MODEL_PIXELS = """canvas => {
  const {data} = canvas.getContext("2d").getImageData(0, 0, canvas.width, canvas.height);
  let n = 0;
  for (let i = 0; i < data.length; i += 4) {
    const [r, g, b] = [data[i], data[i + 1], data[i + 2]];
    const close = Math.abs(r - 245) + Math.abs(g - 158) + Math.abs(b - 11);
    if (data[i + 3] > 200 && close < 30) n++;
  }
  return n;
}"""
#: finite values of a plotted column in the page's live buffer
FINITE = "k => app.buf[k].filter(Number.isFinite).length"


def tip_core(preset: dict) -> LabCore:
    """The lab on the simulated rig with the ball friction of chapter 4, model and ball
    alike: there the LQR holds the ball on the tip (lab_exercises/balance-round.toml)."""
    config = Preset.from_dict(preset)
    params = Params.thesis().replace(b2=IDENTIFIED_B2)
    return LabCore(config, rig=make_rig("sim", config, params, compiled=False), params=params)


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    from server.api.app import ServerConfig

    root = tmp_path_factory.mktemp("twin-alpha")
    (root / "presets").mkdir()
    (root / "presets" / "tip-no-twin.toml").write_text(PRESET)
    config = ServerConfig(data_dir=root / "data", presets_dir=root / "presets",
                          preset="tip-no-twin", viser_port=None,
                          core_factory=functools.partial(functools.partial, tip_core))  # fmt: skip
    with serve_lab(config) as (url, _):
        yield url


def test_the_alpha_model_trace_switched_on_shows_the_model_on_the_tip(lab):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
        page = browser.new_page(viewport={"width": 1280, "height": 1100}, device_scale_factor=2)
        errors: list[str] = []
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        page.goto(lab)
        page.wait_for_selector("#conn.on")
        page.fill("#password", TEACHER_PASSWORD)
        page.click("#login-form button")
        page.wait_for_selector("#teacher-tools:not([hidden])")
        # a student's page beside the teacher's (another browser context, not logged in)
        other = browser.new_context(viewport={"width": 1280, "height": 1100}).new_page()
        other.on("pageerror", lambda exc: errors.append(str(exc)))
        other.goto(lab)
        other.wait_for_selector("#conn.on")
        # the ball on the tip: the camera's alpha flows, the model's is switched off
        page.wait_for_function(f"({FINITE})('alpha_measured') > 200", timeout=60_000)
        other.wait_for_function(f"({FINITE})('alpha_measured') > 200", timeout=60_000)
        off = {"model": page.evaluate(f"({FINITE})('alpha_twin')"),
               "pixels": page.locator("#plot-alpha canvas").evaluate(MODEL_PIXELS),
               "other": other.evaluate(f"({FINITE})('alpha_twin')")}  # fmt: skip
        page.select_option("#preset-select", "tip-no-twin")
        page.click("#preset-edit")
        assert not page.is_checked(_field("twin"))
        page.check(_field("twin"))
        page.click("#editor-save")  # restart unchecked: the run goes on with the twin
        page.wait_for_selector("#editor-title:has-text('saved')")
        page.wait_for_function(f"({FINITE})('alpha_twin') > 200", timeout=60_000)
        canvas = page.locator("#plot-alpha canvas")
        page.wait_for_function(f"({MODEL_PIXELS})(document.querySelector('#plot-alpha canvas'))"
                               " > 100")  # fmt: skip
        on = {"pixels": canvas.evaluate(MODEL_PIXELS),
              "state": page.evaluate("app.state.mode"),
              "alpha": page.evaluate("[app.buf.alpha_measured.at(-1), app.buf.alpha_twin.at(-1)]"),
              "legend": page.inner_text("#plot-alpha .plot-legend").split("\n")}  # fmt: skip
        # the student's page, not reloaded, draws the model's trace too
        other.wait_for_function(f"({FINITE})('alpha_twin') > 200", timeout=60_000)
        other.wait_for_function(f"({MODEL_PIXELS})(document.querySelector('#plot-alpha canvas'))"
                                " > 100")  # fmt: skip
        seen = {"role": other.inner_text("#role"),
                "legend": other.inner_text("#plot-alpha .plot-legend").split("\n")}  # fmt: skip
        browser.close()
    assert errors == []
    assert off == {"model": 0, "pixels": 0, "other": 0}, off
    assert seen == {"role": "observer", "legend": ["α camera", "α true (sim)", "α model"]}
    assert on["state"] == "balance_round", on
    assert on["legend"] == ["α camera", "α true (sim)", "α model"]
    camera, model = on["alpha"]
    assert abs(model) < 20.0 and abs(camera) < 20.0, on  # deg: both near the tip's top
