"""The page: ``/`` with its assets' URLs versioned, and the webui/ files.

A versioned URL (``?v=``, what the pages link) is cached for a year; the page itself is
revalidated on every load (ETag, 304), so a new version reaches every browser at once.
"""

from __future__ import annotations

import functools
import hashlib
import re
from pathlib import Path
from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse, Response
from fastapi.staticfiles import StaticFiles

WEBUI = Path(__file__).resolve().parents[3] / "webui"
_IMMUTABLE = "public, max-age=31536000, immutable"
_ASSET = re.compile(r'(src|href)="(/static/[\w.-]+)"')

router = APIRouter()


class VersionedStatic(StaticFiles):
    """webui/ files (mounted at ``/static``); a URL with ``?v=`` is cached for a year."""

    def file_response(self, full_path: Any, stat_result: Any, scope: Any, status_code: int = 200):
        response = super().file_response(full_path, stat_result, scope, status_code)
        if b"v=" in scope.get("query_string", b""):
            response.headers["Cache-Control"] = _IMMUTABLE
        return response


@router.get("/", response_class=HTMLResponse)
async def index(request: Request):
    return _page(request, "index.html")


@functools.cache
def asset_version() -> str:
    """A hash of the page's files: changes when any of them does."""
    digest = hashlib.sha256()
    for path in sorted(WEBUI.glob("*")):
        digest.update(path.name.encode() + path.read_bytes())
    return digest.hexdigest()[:12]


def _page(request: Request, name: str) -> Response:
    """A page with its assets' URLs versioned; revalidated on every load (ETag, 304)."""
    version = asset_version()
    etag = f'"{version}"'
    headers = {"Cache-Control": "no-cache", "ETag": etag}
    if request.headers.get("if-none-match") == etag:
        return Response(status_code=304, headers=headers)
    text = (WEBUI / name).read_text()
    text = _ASSET.sub(lambda m: f'{m.group(1)}="{m.group(2)}?v={version}"', text)
    return HTMLResponse(text, headers=headers)
