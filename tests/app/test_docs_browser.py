"""``/docs`` (Swagger UI) works offline: their assets come from the
``fastapi-offline`` package through our origin. Headless Chromium with every request off
the origin aborted (as without internet) must still render the API, and no request may
leave the origin. Screenshot: ``out/test-artifacts/docs.png``."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.app.helpers import app_settings, serve
from tests.browser import CHROMIUM, FLAGS, MISSING

sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
if not CHROMIUM.exists():
    pytest.skip(MISSING, allow_module_level=True)

ARTIFACTS = Path(__file__).resolve().parents[2] / "out" / "test-artifacts"


def test_docs_render_with_no_request_off_the_origin(tmp_path):
    with serve(app_settings(tmp_path)) as base, sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=FLAGS)
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        foreign: list[str] = []

        def only_ours(route):
            url = route.request.url
            if url.startswith(base) or url.startswith(("data:", "blob:")):
                route.continue_()
            else:
                foreign.append(url)
                route.abort()

        page.route("**/*", only_ours)
        page.set_default_timeout(120_000)  # a 1.5 MB bundle from a loaded test machine
        try:
            page.goto(base + "/docs", wait_until="commit")
            page.locator(".swagger-ui .info .title").wait_for()
            assert "TIMR Studio" in page.locator(".swagger-ui .info .title").inner_text()
            page.get_by_text("/api/videos", exact=True).first.wait_for()
            page.get_by_text("POST").first.wait_for()
            ARTIFACTS.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(ARTIFACTS / "docs.png"))
        finally:
            browser.close()
    assert not foreign, f"requests left the origin: {foreign}"
