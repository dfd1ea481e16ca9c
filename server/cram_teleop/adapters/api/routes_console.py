"""The operator console: `/` (web_assets/index.html) and `/assets/*`, no token needed.

The page itself reads the token from its URL (`/?token=...`) and sends it with each call.
It is served with a Content-Security-Policy that allows only this origin (and the viser
scene in the iframe) and with `Referrer-Policy: no-referrer`, so the token in the URL does
not leak to other sites.

It is also served with `Origin-Agent-Cluster: ?1`. The scene comes from the same host on
another port: the same *site*, which Chromium would render in the console's own renderer
process, on its one main thread. A software-rendered (or slow) scene frame then blocks the
console's key handlers for over a second, and the worker that holds a jog drops it (a page
silent that long is hung). Keyed by origin, the console gets a process of its own and the
scene's frames no longer stop its keys (`tests/app/test_console_scene_browser.py`).
"""

from __future__ import annotations

from pathlib import Path
from urllib.parse import urlsplit

from fastapi import APIRouter, FastAPI
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles


def _frame_source(viser_url: str) -> str:
    """The CSP source of the scene; any host when viser binds a wildcard address (the page
    then loads it from the host name the browser used)."""
    parts = urlsplit(viser_url)
    if parts.hostname in ("0.0.0.0", "::"):
        return f"{parts.scheme}://*:{parts.port or 80}"
    return f"{parts.scheme}://{parts.netloc}"


def content_security_policy(viser_url: str | None) -> str:
    """The console's CSP: this origin only, plus the viser scene in a frame."""
    frames = "'self'" + (f" {_frame_source(viser_url)}" if viser_url else "")
    return (
        "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
        f"connect-src 'self'; frame-src {frames}; object-src 'none'; base-uri 'none'; "
        "form-action 'none'; frame-ancestors 'self'"
    )


def mount_console(app: FastAPI, web_assets: Path, viser_url: str | None) -> None:
    """Serve `web_assets/index.html` at `/` and the directory under `/assets`."""
    index = web_assets / "index.html"
    headers = {
        "Content-Security-Policy": content_security_policy(viser_url),
        "Referrer-Policy": "no-referrer",
        "X-Content-Type-Options": "nosniff",
        "Cache-Control": "no-store",
        # own process for the console's origin, apart from the scene's (see the module doc)
        "Origin-Agent-Cluster": "?1",
    }
    router = APIRouter(include_in_schema=False)

    @router.get("/")
    def console() -> FileResponse:
        return FileResponse(index, media_type="text/html", headers=headers)

    app.include_router(router)
    app.mount("/assets", StaticFiles(directory=web_assets), name="assets")
