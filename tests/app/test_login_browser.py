"""Token mode in a real browser (headless Debian Chromium), on a real uvicorn server: open
the landing page, get sent to the login page, type the token, use the library (the video
list, a frame image, a run's live event stream), open the debugger (proxied on the same
origin: its page and WebSocket carry the cookie) and the Rerun viewer page; log out and
find every door shut again. Screenshots: ``out/test-artifacts/login/``.
"""

from __future__ import annotations

import re
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from app.main import create_app
from tests.app.helpers import app_settings, finished_run, free_port, serve
from tests.browser import CHROMIUM, FLAGS, MISSING

sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
if not CHROMIUM.exists():
    pytest.skip(MISSING, allow_module_level=True)

ARTIFACTS = Path(__file__).resolve().parents[2] / "out" / "test-artifacts" / "login"
TOKEN = "browser-test-token-42"


@pytest.fixture(scope="module")
def server(tmp_path_factory, media) -> Iterator[tuple[str, str, str, object]]:
    """(base URL, video id, finished run id, app)."""
    settings = app_settings(
        tmp_path_factory.mktemp("login-data"), token=TOKEN, viser_port=free_port()
    )
    app = create_app(settings)
    auth = {"Authorization": f"Bearer {TOKEN}"}
    with (
        serve(settings, app) as base,
        httpx.Client(base_url=base, timeout=120, headers=auth) as http,
    ):
        video_id, run_id = finished_run(http, media["v12"], media["box12"], 3)
        yield base, video_id, run_id, app


def test_login_then_library_debugger_and_viewer(server, tmp_path):
    base, video_id, run_id, app = server
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    with sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=FLAGS)
        context = browser.new_context(viewport={"width": 1280, "height": 800})
        page = context.new_page()
        failed: list[str] = []
        page.on(
            "response",
            lambda r: failed.append(f"{r.status} {r.url}") if r.status >= 400 else None,
        )
        try:
            page.goto(base + "/")
            assert page.url == f"{base}/login?next=/"
            page.fill("#token", "not-the-token")
            page.click("button[type=submit]")
            page.get_by_text("wrong token").wait_for(timeout=10_000)
            failed.clear()  # that 401 was the point
            page.fill("#token", TOKEN)
            page.click("button[type=submit]")
            page.wait_for_url(base + "/", timeout=10_000)
            cookie = next(c for c in context.cookies() if c["name"] == "timr_session")
            assert cookie["httpOnly"] and cookie["sameSite"] == "Strict"
            assert page.evaluate("document.cookie") == ""  # HttpOnly: scripts cannot read it

            # The library: the video list (fetch), a frame (an <img>/canvas load), SSE.
            page.locator("#videos tbody tr").first.wait_for(timeout=20_000)
            assert "clip.mp4" in page.locator("#videos").inner_text()
            frame_ok = page.evaluate(
                """async (url) => new Promise((done) => {
                    const img = new Image();
                    img.onload = () => done(img.naturalWidth);
                    img.onerror = () => done(0);
                    img.src = url;
                })""",
                f"/api/videos/{video_id}/frames/0.jpg",
            )
            assert frame_ok == 160
            events = page.evaluate(
                """async (url) => new Promise((done) => {
                    const es = new EventSource(url);
                    const seen = [];
                    es.addEventListener("frame", () => seen.push("frame"));
                    es.addEventListener("done", () => { es.close(); done(seen.length); });
                    es.onerror = () => { es.close(); done(-1); };
                })""",
                f"/api/runs/{run_id}/events",
            )
            assert events == 3
            link = page.locator("#debugger-link")
            link.wait_for(state="visible", timeout=10_000)
            assert link.get_attribute("href") == f"{base}/debugger/"
            assert page.locator("#logout-form").is_visible()
            page.screenshot(path=str(ARTIFACTS / "landing.png"))

            # The debugger, through the backend (page + WebSocket with the cookie).
            debugger = context.new_page()
            debugger.goto(base + "/debugger/")
            debugger.get_by_text(re.compile(r"^frame \d+ / 11")).wait_for(timeout=60_000)
            sessions = app.state.debugger.session_list()  # type: ignore[attr-defined]
            assert sessions and sessions[-1].video.id == video_id
            debugger.wait_for_timeout(500)
            debugger.screenshot(path=str(ARTIFACTS / "debugger.png"))

            # The Rerun viewer page and the files its wasm fetches, with the cookie.
            viewer = context.new_page()
            rrd_status: list[int] = []
            viewer.on(
                "response",
                lambda r: rrd_status.append(r.status) if "/recording.rrd" in r.url else None,
            )
            viewer.goto(f"{base}/runs/{run_id}/rerun")
            viewer.locator("iframe#rerun").wait_for(timeout=20_000)
            for path in ("/rerun/", "/rerun/re_viewer.js", f"/api/runs/{run_id}/recording.rrd"):
                status = viewer.evaluate("async (u) => (await fetch(u)).status", path)
                assert status == 200, path
            # The viewer's wasm fetches the recording itself (without cookies: a grant).
            deadline = time.monotonic() + 240
            while not rrd_status and time.monotonic() < deadline:
                viewer.wait_for_timeout(500)
            assert rrd_status and rrd_status[0] == 200, rrd_status
            failed[:] = [f for f in failed if "favicon" not in f]
            assert not failed, failed

            # Log out: the cookie goes, pages lead to the login page, the API says 401.
            page.bring_to_front()
            page.click("#logout-form button")
            page.wait_for_url(re.compile(r"/login$"), timeout=10_000)
            assert not [c for c in context.cookies() if c["name"] == "timr_session"]
            page.goto(base + "/debugger/")
            assert page.url.startswith(f"{base}/login")
            assert page.evaluate("async () => (await fetch('/api/videos')).status") == 401
            closed = page.evaluate(
                """async (url) => new Promise((done) => {
                    const ws = new WebSocket(url, ["viser-v1.1.1"]);
                    ws.onopen = () => { ws.close(); done("open"); };
                    ws.onerror = () => done("refused");
                })""",
                base.replace("http", "ws") + "/debugger",
            )
            assert closed == "refused"
        finally:
            context.close()
            browser.close()
