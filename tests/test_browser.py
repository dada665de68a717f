"""The page in Debian's Chromium (Playwright): live view, lease, commands, STOP, lease race."""

from __future__ import annotations

import shutil
from pathlib import Path

import httpx
import pytest

CHROMIUM = shutil.which("chromium")
pytestmark = pytest.mark.skipif(
    CHROMIUM is None, reason="Debian's chromium is not installed (apt-get install chromium)"
)
ARTIFACTS = Path(__file__).resolve().parents[1] / "test-artifacts"
DOCS_IMG = Path(__file__).resolve().parents[1] / "docs" / "img"  # the README's screenshot
ARGS = [
    "--no-sandbox",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
]


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
        context = b.new_context(viewport={"width": 1280, "height": 1100})
        yield context  # one context: its tabs share the driver's lease (localStorage), as
        b.close()  # a student's tabs do


def _points(page) -> int:
    return int(page.get_attribute("#plot-d", "data-points") or 0)


def test_page_drives_the_lab(lab_server, browser):
    ARTIFACTS.mkdir(exist_ok=True)
    page = browser.new_page()
    page.goto(lab_server.url)
    page.wait_for_selector("#conn.on")
    page.wait_for_function("Number(document.querySelector('#plot-d').dataset.points) > 200")
    first = _points(page)
    page.wait_for_function(f"Number(document.querySelector('#plot-d').dataset.points) > {first}")
    frame = page.frame_locator("#viser")
    frame.locator("canvas").first.wait_for(timeout=20000)  # the viser client rendered
    assert f":{lab_server.viser_port}/" in page.get_attribute("#viser", "src")
    assert "reference" in page.inner_text("#handout-body")

    page.click("#driver-btn")
    page.wait_for_selector("#role.on")
    assert page.inner_text("#role") == "driver"
    page.click("#mode-buttons button[data-mode=hold]")  # re-arms after any earlier trip
    page.click("#sim-reset")
    page.click("#mode-buttons button[data-mode=balance]")
    page.eval_on_selector(
        "#ref-slider", "el => { el.value = 30; el.dispatchEvent(new Event('change')); }"
    )
    state = lab_server.wait_for(lambda s: s["reference"]["d"] == 0.03 and s["mode"] == "balance")
    assert state["reference"]["d"] == 0.03 and state["mode"] == "balance"
    page.evaluate("window.scrollTo(0, 0)")  # clicks scrolled down to the controls
    page.wait_for_timeout(1500)
    page.screenshot(path=str(DOCS_IMG / "lab-page.png"), full_page=False)
    page.eval_on_selector("#viser", "el => el.remove()")  # software WebGL is slow here

    page.click("#stop-btn")
    state = lab_server.wait_for(lambda s: s["mode"] == "stop")
    assert state["mode"] == "stop"
    page.wait_for_selector("#mode:has-text('stop')")
    page.click("#driver-btn")  # release
    page.wait_for_selector("#role:not(.on)")
    assert httpx.get(f"{lab_server.url}/api/state").json()["driver"] is None
    page.close()


def test_a_drivers_second_tab_drives_too_and_the_class_sees_their_name(lab_server, browser):
    """Issue 14: a student's own second tab was told someone else drives, and the class saw
    an IP address. The tabs of one browser share the lease; the name typed is shown."""
    context = browser.browser.new_context()  # a browser of its own
    context.route(f"**:{lab_server.viser_port}/**", lambda route: route.abort())
    first = context.new_page()
    first.goto(lab_server.url)
    first.wait_for_selector("#conn.on")
    first.fill("#driver-name", "Anna")
    first.click("#driver-btn")
    first.wait_for_function("document.querySelector('#role').textContent === 'driver'")
    assert lab_server.state()["driver"] == {"owner": "Anna"}
    second = context.new_page()  # the same student opens the lab again
    second.goto(lab_server.url)
    second.wait_for_function("document.querySelector('#role').textContent === 'driver'")
    assert second.input_value("#driver-name") == "Anna"
    other = browser.browser.new_context()  # a classmate's browser asks and is told who
    other.route(f"**:{lab_server.viser_port}/**", lambda route: route.abort())
    classmate = other.new_page()
    classmate.goto(lab_server.url)
    classmate.wait_for_selector("#conn.on")
    classmate.click("#driver-btn")
    classmate.wait_for_function(
        "document.querySelector('#messages').textContent.includes('Anna is driving')"
    )
    assert classmate.inner_text("#role") == "observer"
    other.close()
    first.close()  # one tab goes: the lease stays with the other
    second.wait_for_timeout(500)
    assert lab_server.state()["driver"] == {"owner": "Anna"}
    second.click("#driver-btn")  # release
    lab_server.wait_for(lambda s: s["driver"] is None)
    context.close()


def test_two_browsers_race_for_the_lease(lab_server, browser):
    # two browsers (contexts): the tabs of one share the lease through localStorage
    contexts = [browser.browser.new_context() for _ in range(2)]
    pages = [context.new_page() for context in contexts]
    for page in pages:  # no 3D view here: two software-rendered WebGL views starve 2 cores
        page.route(f"**:{lab_server.viser_port}/**", lambda route: route.abort())
        page.goto(lab_server.url)
        page.wait_for_selector("#conn.on")
    for page in pages:  # both click before either answer can arrive
        page.evaluate("document.querySelector('#driver-btn').click()")
    for page in pages:
        page.wait_for_function(
            "document.querySelector('#role').textContent === 'driver'"
            " || document.querySelector('#messages').textContent.includes('driving')"
        )
    roles = [page.inner_text("#role") for page in pages]
    assert sorted(roles) == ["driver", "observer"]
    loser = pages[roles.index("observer")]
    assert "is driving" in loser.inner_text("#messages")
    assert httpx.get(f"{lab_server.url}/api/state").json()["driver"] is not None
    pages[roles.index("driver")].close()  # the winner's tab goes away
    state = lab_server.wait_for(lambda s: s["driver"] is None)
    assert state["driver"] is None  # the lease ended with its WebSocket
    for context in contexts:
        context.close()


def test_a_click_on_the_beam_strip_sets_the_reference_there(lab_server, browser):
    """The strip spans the flat face, d1/2 each side, as /api/state's ball range says."""
    page = browser.new_page()
    page.goto(lab_server.url)
    page.wait_for_selector("#conn.on")
    page.click("#driver-btn")
    page.wait_for_selector("#role.on")
    page.click("#mode-buttons button[data-mode=hold]")  # re-arms after any earlier trip
    lab_server.wait_for(lambda s: s["mode"] == "hold")
    page.wait_for_selector("#mode-buttons button[data-mode=balance]:not([disabled])")
    page.click("#mode-buttons button[data-mode=balance]")
    half = lab_server.state()["limits"]["ball"]["max"]  # m
    box = page.locator("#beam-strip").bounding_box()
    page.mouse.click(box["x"] + 0.75 * box["width"], box["y"] + box["height"] / 2)
    expected = round(0.5 * half * 1000) / 1000  # a quarter of the strip right of the pivot
    state = lab_server.wait_for(lambda s: s["reference"]["d"] == expected)
    assert state["reference"]["d"] == expected == 0.043
    left = page.eval_on_selector("#strip-ref", "el => parseFloat(el.style.left)")
    assert left == pytest.approx(75.0, abs=1.0)  # drawn where it was clicked
    page.click("#driver-btn")  # release
    page.wait_for_selector("#role:not(.on)")
    page.close()
