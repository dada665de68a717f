"""A preset's title is text on the page, never HTML (issue 15, finding 5), in Debian's
Chromium: a teacher imports a preset titled ``<img src=x onerror=...>`` without a
handout (the page then shows the title in the handout box) and activates it; the page
shows the title literally and no script from it runs.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator

import httpx
import pytest

from tests.conftest import TEACHER_PASSWORD, LabServer, _lab

CHROMIUM = shutil.which("chromium")
pytestmark = pytest.mark.skipif(
    CHROMIUM is None, reason="Debian's chromium is not installed (apt-get install chromium)"
)
ARGS = ["--no-sandbox", "--disable-background-networking"]
HOSTILE = """<img src=x onerror="window.__pwned = sessionStorage.length + 1">"""


@pytest.fixture(scope="module")
def own_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LabServer]:
    """A server of its own: activating the hostile preset must not change other tests'."""
    with _lab(tmp_path_factory.mktemp("title"), viser_port=None) as lab:
        yield lab


def test_a_hostile_preset_title_is_shown_as_text(own_server: LabServer) -> None:
    from playwright.sync_api import sync_playwright

    with httpx.Client(base_url=own_server.url, timeout=30) as http:
        token = http.post("/api/login", json={"password": TEACHER_PASSWORD}).json()["token"]
        teacher = {"Authorization": f"Bearer {token}"}
        toml = f"name = \"hostile\"\ntitle = '{HOSTILE}'\n".encode()
        imported = http.post("/api/presets/import", content=toml, headers=teacher)
        assert imported.status_code == 200, imported.text
        assert http.post("/api/presets/hostile/activate", headers=teacher).status_code == 200
        assert http.get("/api/handout").json() == {"preset": "hostile", "title": HOSTILE,
                                                    "html": ""}  # fmt: skip
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
        page = browser.new_page()
        page.goto(own_server.url)
        page.wait_for_selector("#conn.on")
        page.wait_for_function("document.querySelector('#handout-body').textContent.length > 0")
        assert page.inner_text("#handout-body") == f"{HOSTILE}: no handout for this exercise."
        assert page.locator("#handout-body img").count() == 0
        page.wait_for_function("document.querySelector('#preset-title').textContent.length > 0")
        assert HOSTILE in page.inner_text("#preset-title")
        assert page.locator("img[src='x']").count() == 0
        assert page.evaluate("window.__pwned") is None
        browser.close()
