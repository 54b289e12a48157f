"""The viser debugger in a real browser: headless Debian Chromium driven by playwright.

One app (with its viser server) and one page for the module. Screenshots go to
``out/test-artifacts/debugger/`` (git-ignored). Positions on the page are computed from the
camera the debugger set (pinhole: the frame's pixel ``(u, v)`` is at
``centre + (u - W/2, v - H/2) * f / d`` with ``f = (canvas height / 2) / tan(fov / 2)``), so
the drag test also checks the debugger's pixel <-> scene mapping end to end.
"""

from __future__ import annotations

import math
import re
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.db import RunRecord
from app.debugger.geometry import cxcywh_to_xywh
from app.debugger.model import GROUNDTRUTH_FILE
from app.storage import new_id
from tests.app.helpers import chromium_page, free_port, running_app, synthetic, upload, video_bytes
from tests.app.test_debugger_units import HEADER, crafted_frames
from tests.browser import CHROMIUM, MISSING
from tracker_core.trace import write_trace

ARTIFACTS = Path(__file__).resolve().parents[2] / "out" / "test-artifacts" / "debugger"
N_FRAMES = 12
RUN_FRAMES = 4  # frames the browser-started run tracks

sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
if not CHROMIUM.exists():
    pytest.skip(MISSING, allow_module_level=True)


def wait_until(predicate: Callable[[], Any], timeout: float = 20.0, what: str = "") -> Any:
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what or predicate}")
        time.sleep(0.05)


class Env:
    def __init__(self, client: Any, page: Any, video_id: str, crafted_id: str) -> None:
        self.client = client
        self.page = page
        self.services = client.app.state.services
        self.debugger = client.app.state.debugger
        self.video_id = video_id
        self.crafted_id = crafted_id

    @property
    def session(self) -> Any:
        return wait_until(lambda: self.debugger.session_list(), what="a debugger session")[0]

    def shot(self, name: str) -> Path:
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        path = ARTIFACTS / f"{name}.png"
        self.page.screenshot(path=str(path))
        return path

    def wait_status(self, frame: int, timeout: float = 20.0) -> None:
        """Until the page shows ``frame N / 11`` (written last in every view update)."""
        status = re.compile(rf"^frame {frame} / {N_FRAMES - 1}( · iteration \d+ / \d+)?$")
        self.page.get_by_text(status).wait_for(timeout=timeout * 1000)

    def camera_fitted(self) -> bool:
        """The browser's camera is where the debugger put it (it re-fits a stale pose)."""
        s = self.session
        cam = s.client.camera
        d = s.geom.camera_distance(cam.aspect, cam.fov)
        return bool(np.allclose(cam.position, (0.0, 0.0, -d), rtol=1e-3, atol=1e-3))

    def canvas_box(self) -> dict[str, float]:
        return self.page.locator("canvas").first.bounding_box()

    def to_screen(self, u: float, v: float) -> tuple[float, float]:
        s = self.session
        cam = s.client.camera
        box = self.canvas_box()
        f = (box["height"] / 2) / math.tan(cam.fov / 2)
        d = abs(float(cam.position[2]))
        w, h = s.video.width, s.video.height
        return (
            box["x"] + box["width"] / 2 + (u - w / 2) * f / d,
            box["y"] + box["height"] / 2 + (v - h / 2) * f / d,
        )

    def drag(self, p0: tuple[float, float], p1: tuple[float, float], steps: int = 12) -> None:
        x0, y0 = self.to_screen(*p0)
        x1, y1 = self.to_screen(*p1)
        mouse = self.page.mouse
        mouse.move(x0, y0)
        mouse.down()
        for k in range(1, steps + 1):
            mouse.move(x0 + (x1 - x0) * k / steps, y0 + (y1 - y0) * k / steps)
            self.page.wait_for_timeout(25)
        mouse.up()

    def click_slider(self, label: str, value: int, maximum: int) -> None:
        """Click a viser slider's track where ``value`` lies (as a user would; arrow keys
        on a focused slider also reach viser's keyboard camera controls)."""
        index = {"Frame": 0, "Iteration": 1}[label]
        track = self.page.locator(".mantine-Slider-track").nth(index)
        box = track.bounding_box()
        x = box["x"] + box["width"] * value / maximum
        self.page.mouse.click(x, box["y"] + box["height"] / 2)

    def new_runs(self, known: set[str]) -> list[RunRecord]:
        return [r for r in self.services.store.list_runs(limit=100) if r.id not in known]


@pytest.fixture(scope="module")
def env() -> Iterator[Env]:
    tmp = Path(tempfile.mkdtemp(prefix="timr-debugger-"))
    try:
        data, _ = video_bytes(tmp, N_FRAMES)
        with running_app(tmp / "data", viser_port=free_port()) as client:
            services = client.app.state.services
            video_id = upload(client, data).json()["id"]
            gt = synthetic(N_FRAMES).groundtruth
            np.savetxt(services.data.video_dir(video_id) / GROUNDTRUTH_FILE, gt, delimiter=",")
            crafted_id = _crafted_run(services, video_id)
            with chromium_page(client.app.state.debugger.url) as page:
                e = Env(client, page, video_id, crafted_id)
                e.wait_status(0, timeout=60)
                wait_until(lambda: e.session.run is not None, what="the newest run selected")
                wait_until(e.camera_fitted, what="the camera facing the frame")
                yield e
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _crafted_run(services: Any, video_id: str) -> str:
    """A finished run whose trace is hand-made (known iterations, a failure, a jump)."""
    run_id = new_id()
    frames = crafted_frames(N_FRAMES)
    write_trace(services.data.trace_path(run_id), HEADER, frames)
    now = time.time()
    services.store.add_run(
        RunRecord(
            id=run_id,
            video_id=video_id,
            status="done",
            mode="mt",
            seed=0,
            weights="default",
            start_frame=0,
            box=frames[0].box_xywh(),
            frames_total=N_FRAMES,
            frames_done=N_FRAMES,
            last_frame=N_FRAMES - 1,
            fps=None,
            error=None,
            parent_id=None,
            resumed_at=(),
            created_at=now,
            started_at=now,
            finished_at=now,
        )
    )
    return run_id


def _magenta_box(png: bytes, near: tuple[float, float, float, float]) -> tuple[float, ...]:
    """Bounding box (screen px) of the magenta overlay pixels inside ``near`` (x0, y0, x1,
    y1 in screen px)."""
    import cv2

    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]
    x0, y0, x1, y1 = (int(round(v)) for v in near)
    window = img[y0:y1, x0:x1].astype(int)
    mask = (window[..., 0] > 200) & (window[..., 1] < 70) & (window[..., 2] > 200)
    ys, xs = np.nonzero(mask)
    assert len(xs) > 20, "no magenta overlay near the expected box"
    return (x0 + xs.min(), y0 + ys.min(), x0 + xs.max(), y0 + ys.max())


def test_step_iterations_overlay_matches_trace(env):
    env.session.select_run(env.crafted_id)
    env.session.set_frame(0)
    env.wait_status(0)
    frames = crafted_frames(N_FRAMES)
    env.click_slider("Frame", 2, N_FRAMES - 1)
    env.wait_status(2)
    assert env.session.frame == 2
    probs = env.page.locator("[data-testid=probabilities]")
    wait_until(lambda: probs.get_attribute("data-iteration") == "2", what="last iteration")
    for k in (1, 0):
        env.click_slider("Iteration", k, 2)
        wait_until(lambda k=k: probs.get_attribute("data-iteration") == str(k), what=f"it {k}")
        expected = cxcywh_to_xywh(frames[2].iterations[k].box_out)
        assert env.session.overlay["iter_out"] == pytest.approx(expected, abs=1e-6)
        assert env.session.overlay["iter_in"] == pytest.approx(
            cxcywh_to_xywh(frames[2].iterations[k].box_in), abs=1e-6
        )
        # What the browser drew: the magenta outline's extent on the screenshot.
        env.page.wait_for_timeout(300)  # software WebGL: let the frame render
        png = env.page.screenshot()
        (env.shot(f"iteration_{k}"))
        x, y, w, h = expected
        sx0, sy0 = env.to_screen(x, y)
        sx1, sy1 = env.to_screen(x + w, y + h)
        found = _magenta_box(png, (sx0 - 15, sy0 - 15, sx1 + 15, sy1 + 15))
        scale = (sx1 - sx0) / w  # screen px per image px
        tolerance = 4 + 0.5 * scale  # line thickness plus half an image pixel
        assert found == pytest.approx((sx0, sy0, sx1, sy1), abs=tolerance)
    assert "right" in probs.inner_text()


def test_drag_box_starts_run_with_that_box(env):
    env.session.select_run(env.crafted_id)
    env.session.set_frame(0)
    env.wait_status(0)
    known = {r.id for r in env.services.store.list_runs(limit=100)}
    target = (30.0, 25.0, 45.0, 70.0)  # x, y, w, h in frame pixels
    env.drag((target[0], target[1]), (target[0] + target[2], target[1] + target[3]))
    wait_until(lambda: env.session.selection is not None, what="the dragged box")
    wait_until(
        lambda: env.session.selection == pytest.approx(target, abs=2.0),
        timeout=5,
        what=f"selection {env.session.selection} ~ {target}",
    )
    env.shot("drag_box")
    env.session.panel.max_frames.value = RUN_FRAMES  # a short run (CPU time on shared machines)
    env.page.get_by_role("button", name="Start run from this frame").click()
    run = wait_until(lambda: env.new_runs(known), what="a new run")[0]
    assert run.start_frame == 0 and run.frames_total == RUN_FRAMES
    assert run.box == pytest.approx(target, abs=2.0)
    # Live: the page follows the run to its last frame without being touched.
    env.wait_status(RUN_FRAMES - 1, timeout=90)
    final = wait_until(
        lambda: (
            env.services.store.get_run(run.id).status in ("done", "failed")
            and env.services.store.get_run(run.id)
        ),
        timeout=90,
    )
    assert final.status == "done"
    assert env.session.run.id == run.id and env.session.frame == RUN_FRAMES - 1
    env.shot("live_run_done")


def test_parameters_field_reaches_the_run_and_names_a_bad_one(env):
    env.session.select_run(env.crafted_id)
    env.session.set_frame(0)
    env.wait_status(0)
    env.session.selection = (30.0, 25.0, 45.0, 70.0)
    env.session.panel.max_frames.value = RUN_FRAMES
    known = {r.id for r in env.services.store.list_runs(limit=100)}
    # viser's label does not point at its input (for= another id): the input in its row
    row = "//label[text()='Parameters']/ancestor::div[contains(@class, 'mantine-Flex-root')][1]"
    field = env.page.locator(f"xpath={row}//input")
    field.fill("lost_folow=0.3")  # a typo: named in the notice, nothing queued
    field.press("Enter")
    wait_until(lambda: env.session.panel.params.value == "lost_folow=0.3", what="the typed text")
    env.page.get_by_role("button", name="Start run from this frame").click()
    wait_until(
        lambda: "did you mean lost_follow" in env.page.inner_text("body"), what="the error notice"
    )
    assert env.new_runs(known) == []
    field.fill("lost_follow=0.3, proposals=8")
    field.press("Enter")
    wait_until(lambda: "proposals=8" in str(env.session.panel.params.value), what="the new text")
    env.page.get_by_role("button", name="Start run from this frame").click()
    run = wait_until(lambda: env.new_runs(known), what="a new run")[0]
    options = env.services.store.get_run_options(run.id)
    assert dict(options.params) == {"lost_follow": 0.3, "proposals": 8}
    wait_until(
        lambda: "parameters: lost_follow=0.3, proposals=8" in env.page.inner_text("body"),
        timeout=30,
        what="the run line listing its parameters",
    )
    env.shot("run_parameters")
    wait_until(lambda: env.services.store.get_run(run.id).status == "done", timeout=90)
    env.session.panel.params.value = ""


def test_jump_to_failure(env):
    env.session.select_run(env.crafted_id)
    env.session.set_frame(0)
    env.wait_status(0)
    button = env.page.get_by_role("button", name=re.compile(r"^frame 6: low confidence"))
    button.click()
    env.wait_status(6)
    assert env.session.frame == 6
    red = crafted_frames(N_FRAMES)[6].redetection
    assert env.session.overlay["chosen"] == pytest.approx(
        cxcywh_to_xywh(red.candidates[red.chosen]), abs=1e-6
    )
    assert env.page.get_by_role("button", name=re.compile(r"^frame 9: box jump")).count() == 1
    env.page.wait_for_timeout(300)
    env.shot("failure_redetection")


def test_correct_and_rerun_from_a_frame(env):
    env.session.select_run(env.crafted_id)
    env.session.set_frame(0)
    env.wait_status(0)
    env.page.get_by_role("button", name="▶").click()
    env.wait_status(1)
    env.session.set_frame(4)
    env.wait_status(4)
    known = {r.id for r in env.services.store.list_runs(limit=100)}
    target = (60.0, 40.0, 30.0, 45.0)
    env.drag((target[0] + target[2], target[1] + target[3]), (target[0], target[1]))  # up-left
    wait_until(
        lambda: env.session.selection == pytest.approx(target, abs=2.0),
        what=f"selection {env.session.selection} ~ {target}",
    )
    env.page.get_by_role("button", name="Correct run here").click()
    run = wait_until(lambda: env.new_runs(known), what="the corrected run")[0]
    assert run.parent_id == env.crafted_id and run.start_frame == 4
    assert run.box == pytest.approx(target, abs=2.0)
    keyframes = env.services.store.list_annotations(env.video_id)
    assert [k.frame for k in keyframes] == [4]
    wait_until(lambda: env.session.run.id == run.id, what="the tab on the new run")
    env.page.wait_for_timeout(300)
    env.shot("corrected_run")
    env.services.runs.request_stop(run.id)  # no need to track the rest


def test_compare_runs_and_exports(env):
    env.session.select_run(env.crafted_id)
    runs = env.services.store.list_runs(limit=100)
    other = next(r for r in runs if r.id != env.crafted_id and r.start_frame == 0)
    env.session.set_frame(2)
    env.wait_status(2)
    # Pick the run started by the drag test (frames 0-3) in the "Compare with" dropdown.
    dropdown = env.page.locator(f"[id='{env.session.panel.compare_dd._impl.uuid}']")
    dropdown.click()
    env.page.get_by_role("option", name=re.compile(rf"^{other.id[:8]} ")).click()
    wait_until(lambda: env.session.compare is not None, what="the compared run")
    assert env.session.compare.id == other.id
    wait_until(lambda: env.session.overlay.get("compare") is not None, what="its box drawn")
    env.wait_status(2)
    assert "IoU between runs" in env.page.get_by_text(re.compile("compared run")).inner_text()
    env.shot("compare_runs")
    with env.page.expect_download(timeout=20_000) as info:
        env.page.get_by_role("button", name="Download track").click()
    lines = Path(info.value.path()).read_text().splitlines()
    assert len(lines) == N_FRAMES and info.value.suggested_filename.endswith("otb.txt")
    with env.page.expect_download(timeout=20_000) as info:
        env.page.get_by_role("button", name="Download trace").click()
    trace_lines = Path(info.value.path()).read_text().splitlines()
    assert len(trace_lines) == N_FRAMES + 1  # the header, then one line per frame
    links = env.page.get_by_role("link", name="open in the Rerun viewer")
    assert links.get_attribute("href").endswith(f"/runs/{env.crafted_id}/rerun")


def test_play_and_pause(env):
    env.session.select_run(env.crafted_id)
    env.session.set_frame(0)
    env.wait_status(0)
    env.page.get_by_role("button", name="Play", exact=True).click()
    wait_until(lambda: env.session.frame >= 3, what="playback to advance")
    env.page.get_by_role("button", name="Pause", exact=True).click()
    wait_until(lambda: not env.session.playing, what="playback to stop")
    stopped = env.session.frame
    env.page.wait_for_timeout(500)
    assert env.session.frame == stopped
    env.wait_status(stopped)
