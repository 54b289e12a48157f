"""The landing page in a real browser (headless Debian Chromium, a real uvicorn server, the
640x480 demo video): a run started from its form with tracker parameters; a typo in them
is named under the form and queues nothing. Screenshots: ``out/test-artifacts/landing/``.
"""

from __future__ import annotations

from pathlib import Path

import httpx
import pytest

from app.main import create_app
from tests.app.helpers import app_settings, serve
from tests.browser import CHROMIUM, FLAGS, MISSING

sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
if not CHROMIUM.exists():
    pytest.skip(MISSING, allow_module_level=True)

ARTIFACTS = Path(__file__).resolve().parents[2] / "out" / "test-artifacts" / "landing"


def test_run_form_sends_parameters_and_names_a_bad_one(tmp_path):
    settings = app_settings(tmp_path / "data", seed_demo=True, demo_frames=12)
    app = create_app(settings)
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    with (
        serve(settings, app) as base,
        httpx.Client(base_url=base, timeout=60) as http,
        sync_api.sync_playwright() as pw,
    ):
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=FLAGS)
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        try:
            page.goto(base + "/")
            page.locator("#videos tbody tr").first.wait_for(timeout=30_000)
            page.wait_for_function("document.querySelector('#box-w').value > 0", timeout=20_000)
            page.fill("#run-max", "3")
            page.fill("#run-params", "lost_folow=0.3")
            page.get_by_role("button", name="Start run").click()
            status = page.locator("#run-status")
            status.get_by_text("did you mean lost_follow").wait_for(timeout=20_000)
            assert http.get("/api/runs").json() == []  # nothing queued
            page.fill("#run-params", "lost_follow=0.3, proposals=8")
            page.get_by_role("button", name="Start run").click()
            status.get_by_text("queued").wait_for(timeout=20_000)
            (run,) = http.get("/api/runs").json()
            assert run["params"] == {"lost_follow": 0.3, "proposals": 8}
            cell = page.get_by_text("mt / 0 *")
            cell.wait_for(timeout=20_000)
            assert cell.get_attribute("title") == "parameters: lost_follow=0.3, proposals=8"
            page.screenshot(path=str(ARTIFACTS / "run_parameters.png"), full_page=True)
        finally:
            browser.close()
