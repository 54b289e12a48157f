"""The debugger shows real-sized videos: what a person sees, checked on the screenshot.

Headless Debian Chromium (playwright) on one app, one viser server and one browser page for
the whole module. For each video size (640x480, 1280x720, 1920x1080, 3840x2160, a portrait
phone video: landscape pixels with a 90 degree display rotation) and viewport (1280x800,
1400x900, switched by resizing the page):

- the frame's on-screen rectangle is found **from the screenshot's pixels** (the rows and
  columns of the canvas that are not background), and must be where a fitted 2-D view puts
  it: centred in the canvas, the whole frame visible, ~4 % margin;
- the pixels inside it must correlate with the frame the API serves (both downscaled);
- a box dragged with the mouse on that rectangle must become the run box in frame pixels,
  and its outline must appear on the screenshot where the mouse went (the pixels that
  changed between a screenshot before and after the drag).

Nothing here reads the camera pose the server set. Screenshots: ``out/test-artifacts/
debugger/sizes/``. Before this test existed, every frame taller than ~340 px was white
(beyond viser's default far clipping plane).
"""

from __future__ import annotations

import re
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from tests.app.helpers import chromium_page, free_port, running_app, upload
from tests.browser import CHROMIUM, MISSING
from tracker_core.synthetic import SyntheticConfig, make_sequence, write_video

av = pytest.importorskip("av")
sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
if not CHROMIUM.exists():
    pytest.skip(MISSING, allow_module_level=True)

ARTIFACTS = Path(__file__).resolve().parents[2] / "out" / "test-artifacts" / "debugger" / "sizes"
N_FRAMES = 3
MARGIN = 1.04  # the debugger's fit leaves this much room around the frame
#: name -> (encoded width, height, display rotation in degrees)
VIDEOS = {
    "640x480": (640, 480, 0),
    "1280x720": (1280, 720, 0),
    "1920x1080": (1920, 1080, 0),
    "3840x2160": (3840, 2160, 0),
    "portrait": (1920, 1080, 90),  # a phone held upright: shown 1080 wide, 1920 high
}
VIEWPORTS = [(1280, 800), (1400, 900)]
POS_TOLERANCE_PX = 3.0  # screen pixels: line width, rounding, the frame's soft edge


def _encode(path: Path, width: int, height: int, rotation: int) -> None:
    side = min(width, height)
    seq = make_sequence(
        SyntheticConfig(
            width=width,
            height=height,
            n_frames=N_FRAMES,
            target_size=(0.1 * side, 0.25 * side),
            seed=width + rotation,
        )
    )
    if rotation == 0:
        write_video(seq.frames, path, fps=25.0)
        return
    with av.open(str(path), mode="w") as container:
        stream = container.add_stream("libx264", rate=25)
        if not hasattr(stream, "set_display_rotation"):
            pytest.skip("this PyAV cannot write a display matrix (rotated phone video)")
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        stream.options = {"crf": "18"}
        stream.set_display_rotation(rotation)
        for frame in seq.frames:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")))
        container.mux(stream.encode(None))


class Env:
    def __init__(self, client: Any, page: Any, videos: dict[str, dict[str, Any]]) -> None:
        self.client = client
        self.page = page
        self.debugger = client.app.state.debugger
        self.videos = videos

    def session(self) -> Any:
        sessions = self.debugger.session_list()
        assert sessions, "no debugger session"
        return sessions[-1]

    def frame_rgb(self, video_id: str) -> np.ndarray:
        jpeg = self.client.get(f"/api/videos/{video_id}/frames/0.jpg").content
        return cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]

    def screenshot(self) -> np.ndarray:
        png = self.page.screenshot()
        return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]

    def stable_screenshot(self, tries: int = 20) -> np.ndarray:
        """A screenshot once two in a row are the same (software WebGL renders late)."""
        last = self.screenshot()
        for _ in range(tries):
            self.page.wait_for_timeout(150)
            shot = self.screenshot()
            if np.array_equal(shot, last):
                return shot
            last = shot
        return last

    def canvas(self) -> dict[str, float]:
        return self.page.locator("canvas").first.bounding_box()

    def dismiss_notifications(self) -> None:
        """The "software WebGL" notice covers the canvas' top-left corner."""
        for button in self.page.locator(".mantine-Notification-closeButton").all():
            if button.is_visible():
                button.click()


def expected_rect(canvas: dict[str, float], width: int, height: int) -> tuple[float, ...]:
    """Where a fitted 2-D view shows a ``width x height`` frame: centred, whole, margin."""
    scale = min(canvas["width"] / width, canvas["height"] / height) / MARGIN
    cx, cy = canvas["x"] + canvas["width"] / 2, canvas["y"] + canvas["height"] / 2
    return (
        cx - width * scale / 2,
        cy - height * scale / 2,
        cx + width * scale / 2,
        cy + height * scale / 2,
    )


def found_rect(shot: np.ndarray, canvas: dict[str, float]) -> tuple[float, ...] | None:
    """The frame's extent on the screenshot: the canvas rows and columns where most pixels
    are not the (white) background (a coarse pass, then the same within its result, so a
    portrait frame in a landscape canvas counts too). None for a white canvas."""
    x0, y0 = int(round(canvas["x"])), int(round(canvas["y"]))
    x1, y1 = x0 + int(canvas["width"]), y0 + int(canvas["height"])
    content = (shot[y0:y1, x0:x1].astype(int) < 235).any(axis=2)
    top, left = 0, 0
    for threshold in (0.25, 0.5):
        rows = np.nonzero(content.mean(axis=1) > threshold)[0]
        cols = np.nonzero(content.mean(axis=0) > threshold)[0]
        if len(rows) < 10 or len(cols) < 10:
            return None
        top, left = top + rows[0], left + cols[0]
        content = content[rows[0] : rows[-1] + 1, cols[0] : cols[-1] + 1]
    return (x0 + left, y0 + top, x0 + left + content.shape[1], y0 + top + content.shape[0])


def correlation(shot: np.ndarray, rect: tuple[float, ...], frame: np.ndarray) -> float:
    """Pearson correlation of the screenshot inside ``rect`` and the frame, both grey and
    downscaled to 96 px wide (the screen shows the frame scaled; JPEG, texture filtering)."""
    x0, y0, x1, y1 = (int(round(v)) for v in rect)
    crop = shot[y0:y1, x0:x1]
    w = 96
    h = max(8, round(w * frame.shape[0] / frame.shape[1]))

    def small(img: np.ndarray) -> np.ndarray:
        grey = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)
        return cv2.resize(grey, (w, h), interpolation=cv2.INTER_AREA).astype(float).ravel()

    a, b = small(crop), small(frame)
    if a.std() == 0 or b.std() == 0:
        return 0.0
    return float(np.corrcoef(a, b)[0, 1])


@pytest.fixture(scope="module")
def env() -> Iterator[Env]:
    tmp = Path(tempfile.mkdtemp(prefix="timr-debugger-sizes-"))
    try:
        with running_app(tmp / "data", viser_port=free_port()) as client:
            videos: dict[str, dict[str, Any]] = {}
            for name, (width, height, rotation) in VIDEOS.items():
                path = tmp / f"{name}.mp4"
                _encode(path, width, height, rotation)
                resp = upload(client, path.read_bytes(), filename=f"{name}.mp4", name=name)
                assert resp.status_code == 201, resp.text
                videos[name] = resp.json()
            portrait = videos["portrait"]
            assert (portrait["width"], portrait["height"]) == (1080, 1920), portrait
            with chromium_page(client.app.state.debugger.url, *VIEWPORTS[0]) as page:
                page.get_by_text(re.compile(rf"^frame 0 / {N_FRAMES - 1}$")).wait_for(
                    timeout=60_000
                )
                yield Env(client, page, videos)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def wait_for_frame(env: Env, video: dict[str, Any], name: str, timeout: float = 30.0) -> Any:
    """Until the screenshot shows ``video``'s frame 0 in the fitted place; -> (screenshot,
    rect). Fails with the last screenshot saved when it never does."""
    frame = env.frame_rgb(video["id"])
    deadline_ms = timeout * 1000
    waited = 0
    shot, rect, r = None, None, 0.0
    while waited <= deadline_ms:
        env.dismiss_notifications()
        canvas = env.canvas()
        shot = env.screenshot()
        rect = found_rect(shot, canvas)
        if rect is not None:
            want = expected_rect(canvas, video["width"], video["height"])
            r = correlation(shot, rect, frame)
            if np.allclose(rect, want, atol=POS_TOLERANCE_PX) and r > 0.9:
                return shot, rect
        env.page.wait_for_timeout(250)
        waited += 250 + 100
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(ARTIFACTS / f"{name}_FAILED.png"), shot[:, :, ::-1])
    raise AssertionError(
        f"{name}: frame not shown where expected: found {rect}, want "
        f"{expected_rect(env.canvas(), video['width'], video['height'])}, correlation {r:.3f}"
    )


#: The default run covers these; the others run with ``-m slow``.
DEFAULT = {"640x480", "1920x1080", "portrait"}


@pytest.mark.parametrize("viewport", VIEWPORTS, ids=lambda v: f"{v[0]}x{v[1]}")
@pytest.mark.parametrize(
    "name", [n if n in DEFAULT else pytest.param(n, marks=pytest.mark.slow) for n in VIDEOS]
)
def test_frame_and_box_where_a_person_sees_them(env, name, viewport):
    video = env.videos[name]
    width, height = video["width"], video["height"]
    env.page.set_viewport_size({"width": viewport[0], "height": viewport[1]})
    session = env.session()
    with session.lock:
        session.select_video(video["id"])  # what picking it in the Video dropdown does
        session.selection = None
        session.render()
    shot, rect = wait_for_frame(env, video, f"{name}_{viewport[0]}")
    rx0, ry0, rx1, ry1 = rect
    # Nothing else on the canvas: no overlay left over from the last video, no stray frame.
    canvas = env.canvas()
    cx0, cy0 = int(canvas["x"]), int(canvas["y"])
    cx1, cy1 = cx0 + int(canvas["width"]), cy0 + int(canvas["height"])
    outside = (shot.astype(int) < 235).any(axis=2)
    outside[int(ry0) - 2 : int(ry1) + 2, int(rx0) - 2 : int(rx1) + 2] = False
    outside[cy1 - 90 : cy1, cx0 : cx0 + 90] = False  # viser's axes gizmo
    assert outside[cy0:cy1, cx0:cx1].sum() < 20, "something is drawn outside the frame"
    sx, sy = (rx1 - rx0) / width, (ry1 - ry0) / height  # screen px per frame px
    assert sx == pytest.approx(sy, rel=0.02), "the frame is shown distorted"
    shot = env.stable_screenshot()

    # Drag a box on the frame where the person sees it; the run box is in frame pixels.
    target = (0.3 * width, 0.35 * height, 0.2 * width, 0.25 * height)
    p0 = (rx0 + target[0] * sx, ry0 + target[1] * sy)
    p1 = (rx0 + (target[0] + target[2]) * sx, ry0 + (target[1] + target[3]) * sy)
    mouse = env.page.mouse
    mouse.move(*p0)
    mouse.down()
    for k in range(1, 11):
        mouse.move(p0[0] + (p1[0] - p0[0]) * k / 10, p0[1] + (p1[1] - p0[1]) * k / 10)
        env.page.wait_for_timeout(20)
    mouse.up()
    tolerance = POS_TOLERANCE_PX / sx  # in frame pixels
    deadline = 100
    fields = session.panel.box_fields
    while deadline and (  # the fields are written when the drag ends
        session.selection is None
        or not np.allclose(session.selection, target, atol=tolerance, rtol=0)
        or not np.allclose([f.value for f in fields], target, atol=tolerance, rtol=0)
    ):
        env.page.wait_for_timeout(100)
        deadline -= 1
    assert session.selection == pytest.approx(target, abs=tolerance)
    assert [f.value for f in fields] == pytest.approx(target, abs=tolerance)

    # The outline appears on the pixels the mouse went over (changed pixels, before/after).
    after = env.stable_screenshot()
    changed = (np.abs(after.astype(int) - shot.astype(int)) > 40).any(axis=2)
    # ... and are now light, as the outline is: a frame image re-sent between the two
    # screenshots changed the (dark) target's pixels too (CI, 1920x1080 in 1280x800)
    changed &= after.min(axis=2) > 150
    inside = np.zeros_like(changed)
    edge = 4  # the frame's own border may shift by a pixel of anti-aliasing
    inside[int(ry0) + edge : int(ry1) - edge, int(rx0) + edge : int(rx1) - edge] = True
    ys, xs = np.nonzero(changed & inside)
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(ARTIFACTS / f"{name}_{viewport[0]}x{viewport[1]}.png"), after[:, :, ::-1])
    assert len(xs) > 50, "no box outline appeared on the frame"
    drawn = (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
    assert drawn == pytest.approx((*p0, *p1), abs=POS_TOLERANCE_PX + 1)


def test_page_opened_on_a_big_video_shows_it(env):
    """Right after the page opens (a new tab: a new session picks the first video)."""
    env.page.set_viewport_size({"width": VIEWPORTS[1][0], "height": VIEWPORTS[1][1]})
    env.page.reload()
    env.page.get_by_text(re.compile(rf"^frame 0 / {N_FRAMES - 1}$")).wait_for(timeout=60_000)
    first = env.videos["640x480"]  # the library's oldest: what a new tab opens on
    wait_for_frame(env, first, "reloaded")
