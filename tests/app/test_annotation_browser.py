"""The landing page's segment-workflow panel (app/static/review.js) in headless Chromium,
on a real loopback server with a 640x480 video: add a keyframe, watch the segments track,
jump to a review-list frame with one click, accept it as a keyframe; the panel's tracker
parameters; the debugger's review folder (jump, accept, box size).

Needs Debian's ``/usr/bin/chromium`` and ``playwright`` (skipped with the reason when
either is missing). Screenshot: ``$TIMR_TEST_ARTIFACTS/annotation_review.png``."""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx
import pytest

from tests.app.helpers import app_settings, free_port, running_app, serve, upload
from tests.browser import CHROMIUM, FLAGS, MISSING
from tracker_core.synthetic import SyntheticConfig, make_sequence, write_video

ARTIFACTS = Path(os.environ.get("TIMR_TEST_ARTIFACTS", "out/test-artifacts"))
N = 24


@pytest.fixture
def browser() -> Iterator[object]:
    """Headless Debian Chromium through playwright (skipped when either is missing)."""
    if not CHROMIUM.exists():
        pytest.skip(MISSING)
    playwright = pytest.importorskip("playwright.sync_api", reason="needs playwright")
    with playwright.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=FLAGS)
        try:
            yield browser
        finally:
            browser.close()


def _clip(tmp_path: Path, seed: int) -> tuple[bytes, list[list[float]]]:
    """An N-frame 640x480 H.264 clip and its ground truth."""
    seq = make_sequence(
        SyntheticConfig(width=640, height=480, n_frames=N, seed=seed, target_size=(60.0, 110.0))
    )
    path = tmp_path / "clip.mp4"
    write_video(seq.frames, path, fps=25.0)
    return path.read_bytes(), [[float(v) for v in row] for row in seq.groundtruth]


def _wait_idle(get: Callable[[str], httpx.Response], vid: str) -> None:
    deadline = time.monotonic() + 300  # a loaded machine
    while get(f"/api/videos/{vid}/segments").json()["busy"]:
        assert time.monotonic() < deadline
        time.sleep(0.1)


def _wait_keyframe(get: Callable[[str], httpx.Response], vid: str, frame: int) -> None:
    deadline = time.monotonic() + 120
    while frame not in [k["frame"] for k in get(f"/api/videos/{vid}/keyframes").json()]:
        assert time.monotonic() < deadline, "accept did not make a keyframe"
        time.sleep(0.1)


def _wait_for(condition: Callable[[], bool], seconds: float = 60) -> None:
    deadline = time.monotonic() + seconds
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.1)


def _open_panel(browser, base: str) -> tuple[object, list[str]]:
    """A page on the landing page with the workflow panel shown, and its script errors."""
    page = browser.new_page(viewport={"width": 1280, "height": 1000})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(base + "/")
    page.wait_for_selector("#review-section:not([hidden])", timeout=120_000)
    return page, errors


@contextmanager
def _panel_on_clip(
    tmp_path: Path, browser, seed: int
) -> Iterator[tuple[object, list[str], httpx.Client, str]]:
    """A server with an N-frame 640x480 clip uploaded, the landing page's workflow panel open
    on it and the clip's first ground-truth box typed in: (page, script errors, client, id)."""
    data, gt = _clip(tmp_path, seed=seed)
    with (
        serve(app_settings(tmp_path / "data")) as base,
        httpx.Client(base_url=base, timeout=60) as http,
    ):
        vid = http.post("/api/videos?wait=true", files={"file": ("clip.mp4", data)}).json()["id"]
        page, errors = _open_panel(browser, base)
        for key, value in zip(("x", "y", "w", "h"), gt[0], strict=True):
            page.fill(f"#box-{key}", str(value))
        yield page, errors, http, vid


def test_review_panel_keyframe_jump_and_accept(tmp_path, browser):
    with _panel_on_clip(tmp_path, browser, seed=7) as (page, errors, http, vid):
        page.select_option("#wf-tracker", "csrt")
        page.click("#add-keyframe")
        page.wait_for_function(
            "document.querySelector('#segments tbody') && "
            "document.querySelector('#segments tbody').textContent.includes('done')",
            timeout=300_000,
        )
        assert "csrt" in page.inner_text("#segments tbody")
        # A wrong keyframe on the last frame makes the passes disagree before it.
        wrong = [20.0, 20.0, 60.0, 110.0]
        r = http.post(f"/api/videos/{vid}/keyframes", json={"frame": N - 1, "box": wrong})
        assert r.status_code == 201
        _wait_idle(http.get, vid)
        items = http.get(f"/api/videos/{vid}/review").json()["items"]
        assert items, "the disagreement should be listed"
        frame = items[0]["frame"]
        # the page polls every second: it lists the same top frame once it has
        # seen the finished segments
        page.wait_for_function(
            "(f) => { const li = document.querySelector('#review-list li[data-frame]');"
            " return li && li.dataset.frame === String(f); }",
            arg=frame,
            timeout=120_000,
        )
        first = page.locator("#review-list li[data-frame]").first
        first.locator("a").click()  # one click jumps there
        page.wait_for_function(
            f"document.getElementById('frame-label').textContent.startsWith('{frame} /')",
            timeout=120_000,
        )
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "annotation_review.png"), full_page=True)
        first.locator("button").click()  # accept: a keyframe
        _wait_keyframe(http.get, vid, frame)
        page.wait_for_function(
            "document.getElementById('review-status').textContent.includes('accepted')",
            timeout=120_000,
        )
        assert not errors, errors


def test_debugger_review_folder_jumps_and_accepts(tmp_path, browser):
    """The debugger's "Review list" folder: one button per review item; a click jumps the
    tab to that frame, "Accept this frame" stores it as a keyframe."""
    data, gt = _clip(tmp_path, seed=8)
    with running_app(tmp_path / "data", viser_port=free_port()) as client:
        vid = upload(client, data).json()["id"]
        client.put(f"/api/videos/{vid}/workflow", json={"tracker": "csrt"})
        client.post(f"/api/videos/{vid}/keyframes", json={"frame": 0, "box": gt[0]})
        client.post(
            f"/api/videos/{vid}/keyframes", json={"frame": N - 1, "box": [20.0, 20.0, 60.0, 110.0]}
        )
        _wait_idle(client.get, vid)
        items = client.get(f"/api/videos/{vid}/review").json()["items"]
        assert items
        debugger = client.app.state.debugger
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        page.goto(debugger.url)
        top = items[0]
        label = f"{top['frame']}: {top['score']:.2f} · {', '.join(top['reasons'])}"
        button = page.get_by_role("button", name=label)
        button.wait_for(timeout=300_000)
        page.get_by_text("most suspicious first").first.wait_for(timeout=120_000)
        button.click(timeout=120_000)
        deadline = time.monotonic() + 120
        session = debugger.session_list()[0]
        while session.frame != top["frame"]:
            assert time.monotonic() < deadline, "the click did not jump to the frame"
            time.sleep(0.05)
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "annotation_review_debugger.png"))
        # CSRT has no confidence: its frames are not all "low confidence (q=nan)" failures
        assert session.trace is not None and len(session.trace.frames) > 1
        assert not [f for f in session.failures if "low confidence" in f.reasons]
        assert page.get_by_text("low confidence").count() == 0
        page.get_by_role("button", name="Accept this frame").click(timeout=120_000)
        _wait_keyframe(client.get, vid, top["frame"])
        # "Box size" sets the workflow's size; a change by another client shows up in it
        panel = session.panel
        page.locator(f"[id='{panel.review_size._impl.uuid}']").click()
        page.get_by_role("option", name="keyframes").click()
        _wait_for(lambda: client.get(f"/api/videos/{vid}/workflow").json()["size"] == "keyframes")
        client.put(f"/api/videos/{vid}/workflow", json={"size": "track"})
        _wait_for(lambda: panel.review_size.value == "track")


def test_review_panel_parameters_reach_the_passes_and_a_typo_is_named(tmp_path, browser):
    """The panel's "parameters" field: a misspelt name is named under the panel and stores
    nothing; a right one becomes the workflow's ``params``, its TIMR passes' too, and the
    field shows the workflow's own after a reload; changing only the tracker keeps them.
    The "box size" select changes the workflow's ``size`` at once."""
    with _panel_on_clip(tmp_path, browser, seed=9) as (page, errors, http, vid):
        page.fill("#wf-params", "lost_folow=0.3")
        page.click("#add-keyframe")
        page.locator("#review-status").get_by_text("did you mean lost_follow").wait_for(
            timeout=60_000
        )
        assert http.get(f"/api/videos/{vid}/workflow").status_code == 404
        assert http.get(f"/api/videos/{vid}/keyframes").json() == []
        page.fill("#wf-params", "lost_follow=0.3, proposals=16")
        page.click("#add-keyframe")
        page.locator("#review-status").get_by_text("re-tracking").wait_for(timeout=60_000)
        want = {"lost_follow": 0.3, "proposals": 16}
        assert http.get(f"/api/videos/{vid}/workflow").json()["params"] == want
        _wait_idle(http.get, vid)
        runs = http.get("/api/runs").json()
        assert runs and all(r["params"] == want for r in runs)
        page.reload()
        page.wait_for_selector("#review-section:not([hidden])", timeout=120_000)
        page.wait_for_function(
            "document.getElementById('wf-params').value === 'lost_follow=0.3, proposals=16'",
            timeout=60_000,
        )
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "annotation_parameters.png"), full_page=True)
        page.select_option("#wf-tracker", "timr-st")  # sent with the next keyframe
        assert http.get(f"/api/videos/{vid}/workflow").json()["tracker"] == "timr-mt"
        page.click("#add-keyframe")
        page.locator("#review-status").get_by_text("re-tracking").wait_for(timeout=60_000)
        wf = http.get(f"/api/videos/{vid}/workflow").json()
        assert (wf["tracker"], wf["params"]) == ("timr-st", want)
        _wait_idle(http.get, vid)
        # the box size applies at once: every frame takes the one keyframe's size
        page.select_option("#wf-size", "keyframes")
        page.locator("#review-status").get_by_text("the keyframes'").wait_for(timeout=60_000)
        assert http.get(f"/api/videos/{vid}/workflow").json()["size"] == "keyframes"
        track = http.get(f"/api/videos/{vid}/track", params={"format": "json"}).json()["track"]
        assert len(track) == N
        (key,) = http.get(f"/api/videos/{vid}/keyframes").json()
        assert all(abs(e["box"][2] - key["box"][2]) < 1e-3 for e in track)
        assert not errors, errors
