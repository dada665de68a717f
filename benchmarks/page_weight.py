"""Bytes a student's browser transfers to open the lab page: first load and reload.

Starts ``flyingball serve`` on the sim, opens the page in Debian's Chromium twice in one
browser profile (the second time is a reload, with the first load's cache) and sums the
bytes on the wire (compressed bodies and headers, Chrome's ``encodedDataLength``) per
server: the lab's own port and the 3D view's (viser) port. Targets, for the whole page
(both ports): the first load under 2 MB, the reload under 50 kB. The 3D view's client
comes gzipped from viser's own server, which the lab gives an ETag (a reload asks and gets
304). Prints each figure with its target and one summary line; exits 1 on a miss.
"""

from __future__ import annotations

import sys
from collections import defaultdict
from pathlib import Path
from urllib.parse import urlparse

from playwright.sync_api import sync_playwright

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script, too
from benchmarks.serve_process import chromium, served

FIRST_TARGET = 2_000_000  # bytes
RELOAD_TARGET = 50_000


def load(page, cdp, url: str) -> dict[str, int]:
    """Bytes per host:port for one navigation to ``url`` (until the network is idle)."""
    sizes: dict[str, int] = defaultdict(int)
    urls: dict[str, str] = {}
    cdp.on(
        "Network.requestWillBeSent", lambda e: urls.__setitem__(e["requestId"], e["request"]["url"])
    )

    def done(e):
        url = urlparse(urls.get(e["requestId"], ""))
        if url.scheme in ("http", "https"):  # not the data: URLs viser's client decodes
            sizes[url.netloc] += int(e["encodedDataLength"])

    cdp.on("Network.loadingFinished", done)
    page.goto(url, wait_until="networkidle")
    page.wait_for_function("document.querySelector('#viser').src")  # set by the first state
    page.wait_for_load_state("networkidle")
    page.wait_for_timeout(2000)  # the 3D view's client loads inside its iframe
    cdp.remove_listener("Network.loadingFinished", done)
    return dict(sizes)


def main() -> int:
    with served() as base, sync_playwright() as p:
        if base is None:
            print("the server did not start")
            return 1
        browser = chromium(p, webgl=True)
        page = browser.new_page(viewport={"width": 1366, "height": 768})
        cdp = page.context.new_cdp_session(page)
        cdp.send("Network.enable")
        first = load(page, cdp, base)
        again = load(page, cdp, base)
        browser.close()
    lab = urlparse(base).netloc
    ok = True
    summary = []
    for name, sizes, target in (
        ("first load", first, FIRST_TARGET),
        ("reload", again, RELOAD_TARGET),
    ):
        own = sizes.get(lab, 0)
        view = sum(n for h, n in sizes.items() if h != lab)
        ok &= own + view < target
        verdict = "ok" if own + view < target else "MISS"
        print(f"{name}: {own + view} bytes, target < {target}: {verdict} "
              f"(lab port {own}, 3D view's port {view})")  # fmt: skip
        summary.append(f"{name} {own + view} B (lab {own} B + 3D view {view} B)")
    print(f"page weight: {', '.join(summary)}: {'all targets met' if ok else 'target missed'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
