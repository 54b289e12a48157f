"""Rerun's web viewer served by our backend at ``/rerun/``, and a headless-Chromium look at
a run's recording in it (``/runs/{id}/rerun``), on a real uvicorn server on loopback.

The viewer's files are extracted from the rerun-sdk wheel once per module (a few seconds).
Left to itself the viewer's wasm calls home (tel.rerun.io, api.github.com): the policy
served with ``/rerun/`` blocks it, and the test checks that no request leaves the origin.
The browser test needs Debian's ``/usr/bin/chromium`` and the ``playwright`` package (never
``playwright install``); it is skipped with the reason when either is missing. Its
screenshot goes to ``$TIMR_TEST_ARTIFACTS`` (default ``out/test-artifacts/``).
"""

from __future__ import annotations

import os
import shutil
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from tests.app.helpers import app_settings, finished_run, serve
from tests.browser import CHROMIUM, FLAGS, MISSING

ARTIFACTS = Path(os.environ.get("TIMR_TEST_ARTIFACTS", "out/test-artifacts"))


@pytest.fixture(scope="module")
def server(tmp_path_factory, media) -> Iterator[tuple[str, str]]:
    """(base URL, id of a finished 4-frame run)."""
    data_dir = tmp_path_factory.mktemp("viewer-data")
    with serve(app_settings(data_dir)) as base, httpx.Client(base_url=base, timeout=120) as http:
        yield base, finished_run(http, media["v12"], media["box12"], 4)[1]


def test_viewer_files_are_served_same_origin_with_the_right_types(server):
    base, _ = server
    with httpx.Client(base_url=base, timeout=120) as http:
        index = http.get("/rerun/")
        assert index.status_code == 200, index.text
        assert index.headers["content-type"].startswith("text/html")
        assert "re_viewer.js" in index.text and "fonts.googleapis.com" not in index.text
        assert "default-src 'self'" in index.headers["content-security-policy"]
        wasm = http.get("/rerun/re_viewer_bg.wasm")
        assert wasm.status_code == 200
        assert wasm.headers["content-type"] == "application/wasm"
        assert wasm.content[:4] == b"\x00asm" and len(wasm.content) > 10_000_000
        again = http.get(
            "/rerun/re_viewer_bg.wasm", headers={"If-None-Match": wasm.headers["etag"]}
        )
        assert again.status_code == 304
        js = http.get("/rerun/re_viewer.js")
        assert (
            js.headers["content-type"].startswith("text/javascript") and "wasm_bindgen" in js.text
        )
        assert http.head("/rerun/index.html").status_code == 200
        missing = http.get("/rerun/../timr.sqlite3")
        assert missing.status_code == 404
        assert http.get("/rerun/secret.txt").json()["detail"]


def test_page_embeds_the_viewer_on_the_runs_recording(server):
    base, run_id = server
    with httpx.Client(base_url=base, timeout=120) as http:
        page = http.get(f"/runs/{run_id}/rerun")
        assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
        src = f"/rerun/?url=/api/runs/{run_id}/recording.rrd&hide_welcome_screen&renderer=webgl"
        assert src.replace("&", "&amp;") in page.text
        rrd = http.get(f"/api/runs/{run_id}/recording.rrd")
        assert rrd.status_code == 200 and rrd.content[:4] == b"RRF2"
        unknown = http.get("/runs/0123456789abcdef/rerun")
        assert unknown.status_code == 404 and unknown.json()["detail"].endswith("not found")
        # A foreign Host header (DNS rebinding) is refused here as everywhere.
        assert http.get("/rerun/", headers={"Host": "evil.example"}).status_code == 400


def _playwright():
    if not CHROMIUM.is_file():
        pytest.skip(MISSING)
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("playwright is not installed (pip install playwright; no playwright install)")
    return sync_playwright


@pytest.mark.slow
def test_chromium_shows_the_run_in_the_embedded_viewer(server, tmp_path):
    """Loads the page, waits for the viewer to start inside the iframe, and checks that every
    request stayed on our origin and that the canvas shows something; saves a screenshot."""
    sync_playwright = _playwright()
    base, run_id = server
    requests: list[str] = []
    errors: list[str] = []
    console: list[str] = []
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    shot = ARTIFACTS / "rerun_viewer.png"
    with sync_playwright() as p:
        browser = p.chromium.launch_persistent_context(
            str(tmp_path / "profile"),  # a fresh profile
            executable_path=str(CHROMIUM),
            args=FLAGS,
            viewport={"width": 1400, "height": 860},
        )
        try:
            page = browser.new_page()
            page.on("request", lambda r: requests.append(r.url))
            page.on("pageerror", lambda e: errors.append(str(e)))
            # The viewer's wasm tries to phone home (usage analytics, an update check); the
            # Content-Security-Policy of /rerun/ blocks that in the browser: keep the record.
            page.on("console", lambda m: console.append(m.text))
            page.goto(f"{base}/runs/{run_id}/rerun", wait_until="load")
            frame = page.frame_locator("#rerun")
            frame.locator("#the_canvas_id.visible").wait_for(timeout=180_000)
            rrd = [u for u in requests if u.endswith(f"/api/runs/{run_id}/recording.rrd")]
            deadline = time.monotonic() + 60
            while not rrd and time.monotonic() < deadline:
                page.wait_for_timeout(500)
                rrd = [u for u in requests if u.endswith(f"/api/runs/{run_id}/recording.rrd")]
            page.wait_for_timeout(8000)  # let the viewer load the recording and draw it
            page.screenshot(path=str(ARTIFACTS / "rerun_viewer_first_frame.png"))
            # Move the (paused) time cursor to the last frame: a click on the time ruler
            # near its right end (the time panel sits at the bottom of the viewer).
            box = page.locator("#rerun").bounding_box()
            assert box is not None
            page.mouse.click(box["x"] + box["width"] - 12, box["y"] + box["height"] - 105)
            page.wait_for_timeout(3000)
            page.screenshot(path=str(shot))
            crashed = frame.locator("text=Rerun has crashed").count()
        finally:
            browser.close()
    shutil.copy(shot, tmp_path / shot.name)
    blocked = [m for m in console if "Content Security Policy" in m]
    (ARTIFACTS / "rerun_viewer_csp_blocked.txt").write_text("\n".join(blocked) + "\n")
    assert rrd, f"the viewer never asked for the recording; requests: {requests}"
    foreign = [
        u for u in requests if not u.startswith(base) and not u.startswith(("data:", "blob:"))
    ]
    assert not foreign, f"requests left the origin: {foreign}"
    assert not crashed, "the viewer crashed"
    assert not errors, errors
    assert shot.stat().st_size > 20_000
