"""The page's 3D view in Debian's Chromium with software WebGL (issue 14).

At 1366x768, 1920x1080 and a 390x844 phone: the beam spans at least 60 % of the frame's
width, and the beam on end (a revolve) and a throw's ball 0.1 m above the beam stay in
the frame and off viser's panel (a rail beside the canvas, or its status sheet at the
bottom in a narrow frame). The figures come from the camera the page asks viser for
(vertical field of view, as three.js takes it) and the boxes viser lays out; the
screenshots go to docs/img/view-*.png. The page's replay moves its own view: its
requests name the viewer id of its own frame's WebSocket, with the slider's time.
"""

from __future__ import annotations

import math
import re
import shutil
import time
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

import httpx
import numpy as np
import pytest

from sim import Params

CHROMIUM = shutil.which("chromium")
pytestmark = pytest.mark.skipif(
    CHROMIUM is None, reason="Debian's chromium is not installed (apt-get install chromium)"
)
DOCS_IMG = Path(__file__).resolve().parents[1] / "docs" / "img"
SIZES = {"1366": (1366, 768, False), "1920": (1920, 1080, False), "phone": (390, 844, True)}


@pytest.fixture(scope="module")
def playwright():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        yield p


def _project(src: str, width: float, height: float, points: np.ndarray) -> np.ndarray:
    """Pixel (x, y) in a ``width`` x ``height`` canvas of world ``points`` (N, 3), seen by
    the camera the frame's URL asks for (z up; vertical field of view in rad)."""
    q = {k: v[0] for k, v in parse_qs(urlsplit(src).query, keep_blank_values=True).items()}
    eye = np.array([float(v) for v in q["initialCameraPosition"].split(",")])
    at = np.array([float(v) for v in q["initialCameraLookAt"].split(",")])
    fov = float(q["initialCameraFov"])
    f = (at - eye) / np.linalg.norm(at - eye)
    r = np.cross(f, (0.0, 0.0, 1.0))
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    rel = points - eye
    depth = rel @ f
    y_ndc = (rel @ u) / (depth * math.tan(fov / 2))
    x_ndc = (rel @ r) / (depth * math.tan(fov / 2) * width / height)
    return np.stack([(x_ndc + 1) / 2 * width, (1 - y_ndc) / 2 * height], axis=1)


def _what_must_show() -> tuple[np.ndarray, np.ndarray]:
    """The level beam's two ends; the beam on end and a throw's ball (world x, y, z)."""
    p = Params.thesis()
    half = p.d1 / 2 + p.r1
    ends = np.array([(-half, -p.w1 / 2, 0.0), (half, -p.w1 / 2, 0.0)])
    on_end = half + 2 * p.r2  # the ball on the rounded end, its top
    throw_top = p.r1 + 0.1 + 2 * p.r2  # 0.1 m above the beam, the ball's top
    extent = [(0, -p.w1 / 2, on_end), (0, -p.w1 / 2, -on_end), (0, -p.w1 / 2, -half)]
    extent += [(x, 0.0, throw_top) for x in (-p.d1 / 2, 0.0, p.d1 / 2)]
    return ends, np.array(extent, dtype=float)


@pytest.mark.parametrize("size", list(SIZES))
def test_the_beam_fills_the_view_and_nothing_covers_a_revolve_or_a_throw(
    lab_server, playwright, size
) -> None:
    from benchmarks.serve_process import chromium

    width, height, phone = SIZES[size]
    browser = chromium(playwright, webgl=True)
    try:
        context = browser.new_context(
            viewport={"width": width, "height": height}, is_mobile=phone, has_touch=phone
        )
        page = context.new_page()
        page.goto(lab_server.url)
        frame = page.frame_locator("#viser")
        frame.locator("canvas").first.wait_for(timeout=60000)
        panel = frame.get_by_text(re.compile(r"^(Connected|Control panel)$")).first
        panel.wait_for(timeout=60000)  # the status sheet (narrow frame) or the rail
        warning = frame.locator(".mantine-Notification-root button")  # software WebGL's
        page.wait_for_timeout(3000)
        if warning.count():
            warning.first.click(timeout=60000)  # a student's GPU shows no such notice
        page.wait_for_timeout(2000)
        src = page.get_attribute("#viser", "src")
        box = page.locator("#viser").bounding_box()
        canvas = frame.locator("canvas").first.bounding_box()
        page.screenshot(path=str(DOCS_IMG / f"view-{size}.png"), clip=box, timeout=120000)
        status, rail = panel.bounding_box(), panel.inner_text() == "Control panel"
        context.close()
    finally:
        browser.close()
    cw, ch = canvas["width"], canvas["height"]
    ends, extent = _what_must_show()
    (x0, _), (x1, _) = _project(src, cw, ch, ends)
    assert (x1 - x0) / box["width"] >= 0.6, f"the beam spans {(x1 - x0) / box['width']:.0%}"
    px = _project(src, cw, ch, extent)
    assert (px[:, 0] > 0).all() and (px[:, 0] < cw).all(), px
    assert (px[:, 1] > 0).all() and (px[:, 1] < ch).all(), px
    # viser's panel: a rail beside the canvas (the canvas ends before it), or the status
    # sheet at the bottom of a narrow frame, below all that must show
    if rail:
        assert status["x"] >= canvas["x"] + cw - 1, (status, canvas)
        return
    sheet_top = status["y"] - canvas["y"] - 12  # the sheet's row is 3.5 em, text centred
    overlaps = status["x"] < canvas["x"] + cw and status["x"] + status["width"] > canvas["x"]
    if overlaps and status["y"] < canvas["y"] + ch:
        assert (px[:, 1] < sheet_top).all(), (px, sheet_top)


def test_the_page_replay_names_its_own_view(lab_server, playwright) -> None:
    """Replay on the page: every request it sends for its 3D view names the viewer id in
    its own frame's WebSocket path, the recording and the slider's time; Back to live
    sends none. The server side of it: test_view_replay.py."""
    from benchmarks.serve_process import chromium

    with httpx.Client(base_url=lab_server.url, timeout=10) as http:
        auth = {"Authorization": f"Bearer {http.post('/api/driver', json={}).json()['token']}"}
        rec_id = http.post("/api/recordings", json={"name": "view"}, headers=auth).json()["id"]
        time.sleep(1.5)
        http.post("/api/recordings/stop", headers=auth)
        http.delete("/api/driver", headers=auth)
    browser = chromium(playwright)
    try:
        page = browser.new_page()
        page.route(f"**:{lab_server.viser_port}/**", lambda route: route.abort())  # no WebGL
        sent: list[tuple[dict, int]] = []
        page.on(
            "requestfinished",
            lambda r: (
                "/api/view/replay" in r.url and sent.append((r.post_data_json, r.response().status))
            ),
        )
        page.goto(lab_server.url)
        page.wait_for_function("document.querySelector('#viser').src")
        ws = parse_qs(urlsplit(page.get_attribute("#viser", "src")).query)["websocket"][0]
        viewer = urlsplit(ws).path.removeprefix("/viewer/")
        assert len(viewer) == 32
        item = page.locator("#rec-list li", has_text=f"{rec_id}.csv")
        item.locator("button", has_text="replay").click()
        page.wait_for_selector("#replay-bar:not([hidden])")
        page.fill("#replay-slider", "0.7")
        page.wait_for_function("document.querySelector('#replay-time').textContent === '0.70 s'")
        page.wait_for_timeout(500)
        page.click("#replay-live")
        page.wait_for_timeout(1000)
    finally:
        browser.close()
    assert [status for _, status in sent] == [200] * len(sent) and len(sent) >= 3, sent
    assert {body["viewer"] for body, _ in sent} == {viewer}
    assert sent[0][0] == {"viewer": viewer, "recording": rec_id, "t": 0}
    assert {"viewer": viewer, "recording": rec_id, "t": 0.7} in [body for body, _ in sent]
    assert sent[-1][0] == {"viewer": viewer, "recording": None, "t": 0}
