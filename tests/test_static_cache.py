"""The page is served compressed and cached: a first load under 2 MB on the wire, a
reload revalidates only the page itself (304) since its assets' URLs are versioned."""

from __future__ import annotations

import re

import httpx

GZIP = {"Accept-Encoding": "gzip"}


def test_first_load_is_compressed_and_a_reload_is_a_304(lab_server):
    with httpx.Client(base_url=lab_server.url, timeout=20) as http:
        page = http.get("/", headers=GZIP)
        assert page.status_code == 200 and page.headers["cache-control"] == "no-cache"
        assets = re.findall(r'(?:src|href)="(/static/[^"]+)"', page.text)
        assert {a.split("?")[0] for a in assets} >= {
            "/static/plot.js", "/static/app.js", "/static/common.js", "/static/style.css"
        }  # fmt: skip
        assert all("?v=" in a for a in assets), assets
        wire = page.num_bytes_downloaded
        for url in assets:
            r = http.get(url, headers=GZIP)
            assert r.status_code == 200, url
            assert r.headers["content-encoding"] == "gzip", url
            assert "max-age=31536000" in r.headers["cache-control"], url
            wire += r.num_bytes_downloaded
        unversioned = http.get("/static/plot.js", headers=GZIP)  # a stale link revalidates
        assert "max-age=31536000" not in unversioned.headers.get("cache-control", "")
        print(f"first load: {wire} bytes on the wire")
        assert wire < 2_000_000  # 25 students: < 50 MB, not 140 MB
        again = http.get("/", headers={**GZIP, "If-None-Match": page.headers["etag"]})
        assert again.status_code == 304 and again.num_bytes_downloaded == 0
