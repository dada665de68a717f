"""The teacher's page in Debian's Chromium: duplicate and edit a preset (a 422 shows next to
its field), save and activate it, record a run and see its criteria table.

The screenshots go to docs/img/ (teacher-presets.png, criteria.png) for the guides.
"""

from __future__ import annotations

import shutil
import tomllib
from pathlib import Path

import httpx
import pytest

from server import tomlio
from server.presets import Preset
from tests.conftest import TEACHER_PASSWORD

CHROMIUM = shutil.which("chromium")
pytestmark = pytest.mark.skipif(
    CHROMIUM is None, reason="Debian's chromium is not installed (apt-get install chromium)"
)
IMG = Path(__file__).resolve().parents[1] / "docs" / "img"
ARGS = ["--no-sandbox", "--disable-background-networking"]


def _field(name: str) -> str:
    return f'#preset-editor [data-field="{name}"]'


def _error(name: str) -> str:
    return f'#preset-editor [data-error-for="{name}"]'


def test_teacher_edits_a_preset_and_sees_the_run_graded(lab_server):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
        page = browser.new_page(viewport={"width": 1100, "height": 900})
        page.route(f"**:{lab_server.viser_port}/**", lambda route: route.abort())  # no 3D
        page.goto(lab_server.url)
        page.wait_for_selector("#conn.on")
        page.fill("#password", TEACHER_PASSWORD)
        page.click("#login-form button")
        page.wait_for_selector("#teacher-tools:not([hidden])")
        assert page.inner_text("#role") == "teacher"

        page.select_option("#preset-select", "test-balance")
        page.click("#preset-duplicate")
        assert page.input_value(_field("name")) == "test-balance-copy"
        page.fill(_field("name"), "class-pid")
        page.fill(_field("reference.max"), "0.2")  # beyond the beam's 0.08 m
        page.fill(_field("gains.kp.max"), "0.008")
        page.select_option(_field("criteria.ball_lost"), "false")
        page.fill(_field("criteria.rms_error"), "0.02")
        page.fill(_field("criteria.settling_time"), "3")
        page.click("#editor-save")
        page.wait_for_function(
            f"document.querySelector('{_error('reference.max')}').textContent.length > 0"
        )
        message = page.inner_text(_error("reference.max"))
        assert "[0, 0.08]" in message and "0.2" in message
        assert "invalid" in page.get_attribute(_field("reference.max"), "class")
        assert not (lab_server.data_dir / "presets" / "class-pid.toml").exists()
        page.add_style_tag(content="header, #messages { position: static !important; }")
        box = page.evaluate(  # in page coordinates, as full_page's clip wants
            "() => { const r = document.querySelector('#teacher').getBoundingClientRect();"
            " return {x: r.x + scrollX, y: r.y + scrollY, width: r.width, height: r.height}; }"
        )
        page.screenshot(
            path=str(IMG / "teacher-presets.png"),
            full_page=True,
            clip={**box, "height": min(box["height"], 760)},
        )

        page.fill(_field("reference.max"), "0.05")
        page.click("#editor-save")
        page.wait_for_selector("#editor-title:has-text('saved')")
        assert page.inner_text(_error("reference.max")) == ""
        saved = Preset.load(lab_server.data_dir / "presets" / "class-pid.toml")
        assert saved.d_max == 0.05 and saved.gains["kp"].max == 0.008
        assert saved.gains["ki"].locked is True  # the copy keeps the lock
        assert saved.criteria == {"ball_lost": False, "rms_error": 0.02, "settling_time": 3.0}
        assert page.input_value("#preset-select") == "class-pid"
        assert page.get_attribute("#preset-export", "href") == "/api/presets/class-pid.toml"

        exported = tomllib.loads(httpx.get(f"{lab_server.url}/api/presets/class-pid.toml").text)
        exported["name"] = "class-b"
        exported["reference"]["max"] = 0.5
        broken = tomlio.dumps(exported)
        page.set_input_files(
            "#import-file",
            files=[
                {"name": "class-b.toml", "mimeType": "application/toml", "buffer": broken.encode()}
            ],
        )
        page.click("#import-btn")
        page.wait_for_selector("#import-error:has-text('reference.max')")
        assert "class-b.toml: reference.max: must be within [0, 0.08]" in page.inner_text(
            "#import-error"
        )
        assert not (lab_server.data_dir / "presets" / "class-b.toml").exists()

        page.click("#preset-activate")
        state = lab_server.wait_for(lambda s: s["preset"] == "class-pid")
        assert state["preset"] == "class-pid" and state["limits"]["d_max"] == 0.05

        page.wait_for_selector("#rec-start:not([disabled])")
        page.click("#rec-start")
        lab_server.wait_for(lambda s: s["recording"])
        page.eval_on_selector(
            "#ref-slider", "el => { el.value = 30; el.dispatchEvent(new Event('change')); }"
        )
        lab_server.wait_for(lambda s: s["reference"]["d"] == 0.03)
        with httpx.Client(base_url=lab_server.url) as http:
            end_state = lab_server.wait_for(
                lambda s: (http.get("/api/recordings").json()[0]["samples"] or 0) >= 800
            )
            assert end_state["recording"]
            page.click("#rec-stop")
            page.wait_for_selector("#criteria-table tbody tr >> nth=2")
            rec = http.get("/api/recordings").json()[0]
            meta = http.get(f"/api/recordings/{rec['id']}.json").json()
        rows = page.locator("#criteria-table tbody tr")
        shown = {
            rows.nth(i).get_attribute("data-criterion"): rows.nth(i).locator("td").all_inner_texts()
            for i in range(rows.count())
        }
        results = {c["name"]: c for c in meta["summary"]["criteria"]}
        assert set(shown) == set(results) == {"ball_lost", "rms_error", "settling_time"}
        for name, cells in shown.items():
            assert cells[3] == ("PASS" if results[name]["pass"] else "FAIL")
        assert shown["rms_error"][1] == "≤ 20.00 mm"
        assert shown["rms_error"][2] == f"{results['rms_error']['value'] * 1000:.2f} mm"
        assert shown["ball_lost"][1:] == ["false", "false", "PASS"]
        assert rec["id"] in page.inner_text("#results-id")
        page.locator("#results").screenshot(path=str(IMG / "criteria.png"))

        # another exercise: the panel no longer shows class-pid's table as if it were its own
        page.select_option("#preset-select", "test-balance")
        page.click("#preset-activate")
        lab_server.wait_for(lambda s: s["preset"] == "test-balance")
        page.wait_for_selector("#results-id:has-text('no finished recording of this exercise')")
        assert page.locator("#criteria-table tbody tr").count() == 0
        page.select_option("#preset-select", "class-pid")  # back: its own results again
        page.click("#preset-activate")
        lab_server.wait_for(lambda s: s["preset"] == "class-pid")
        page.wait_for_selector(f"#results-id:has-text('{rec['id']}')")
        assert page.locator("#criteria-table tbody tr").count() == 3
        browser.close()
