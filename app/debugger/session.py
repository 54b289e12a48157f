"""One browser tab of the debugger: its own GUI, scene and state (``client.gui/scene``).

Everything a tab changes goes through :meth:`Session.render` under the tab's lock, so the
callbacks viser runs on its thread pool (sliders, buttons) and the debugger's live ticker
never interleave half-drawn views. Values set from code fire the widgets' own callbacks
synchronously in viser; ``_quiet`` marks those so they do not re-enter.

Colours on the frame: cyan the run's final box, orange the selected iteration's input box
and magenta its output box (thin grey: every step of the frame), green ground truth,
yellow the compared run, white the box you dragged (the one a run or correction uses),
re-detection candidates blue (low score) to red (high) with the chosen one in white.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import viser
import viser.uplot

from app.db import ACTIVE, RunRecord, VideoRecord
from app.debugger.geometry import (
    XYWH,
    FrameGeometry,
    clip_planes,
    cxcywh_to_xywh,
    cxcywh_to_xywh_array,
    iou_xywh,
    score_colors,
)
from app.debugger.model import (
    Failure,
    LiveTrace,
    find_failures,
    iteration_view,
    load_groundtruth,
    probability_html,
)
from app.errors import ApiError
from app.tracks import TrackFormat, export, merge_track
from tracker_core.models import RANDOM

if TYPE_CHECKING:
    from app.debugger.server import Debugger

log = logging.getLogger(__name__)

FOV = math.radians(20)  # a narrow lens: close to an orthographic 2-D view
PLAY_FPS = 12.0
MAX_FAILURE_BUTTONS = 40
SCORE_BINS = 5  # colour classes of re-detection candidates
NO_RUN = "(no run)"
NO_COMPARE = "(none)"

CYAN = (0, 200, 255)
ORANGE = (255, 150, 0)
MAGENTA = (255, 0, 255)
GREY = (170, 170, 170)
GREEN = (40, 220, 60)
YELLOW = (255, 230, 0)
WHITE = (255, 255, 255)


@dataclass
class _Lines:
    handle: Any | None = None
    style: tuple[int, tuple[int, int, int], float] | None = None  # (boxes, colour, width)


class Session:
    def __init__(self, debugger: Debugger, client: viser.ClientHandle) -> None:
        self.debugger = debugger
        self.services = debugger.services
        self.client = client
        self.lock = threading.RLock()
        self._quiet = 0
        self.video: VideoRecord | None = None
        self.geom: FrameGeometry | None = None
        self.groundtruth: np.ndarray | None = None
        self.frame = 0
        self.iteration = 0
        self.run: RunRecord | None = None
        self.trace: LiveTrace | None = None
        self.compare: RunRecord | None = None
        self.compare_trace: LiveTrace | None = None
        self.selection: XYWH | None = None
        self.failures: list[Failure] = []
        self.playing = False
        self.render_seconds: list[float] = []  # server-side time of each render (bench)
        self.overlay: dict[str, XYWH | None] = {}  # what is drawn, by layer (tests)
        self._image: Any | None = None
        self._lines: dict[str, _Lines] = {}
        self._video_labels: dict[str, str] = {}
        self._run_labels: dict[str, str] = {}
        self._runs_seen: tuple[tuple[str, str, int], ...] = ()
        self._failure_buttons: list[Any] = []
        self._failure_labels: tuple[str, ...] | None = ()
        self._ticks = 0
        self._aspect = 0.0
        self._fit_distance = 1.0  # the camera distance of the last fit (scene units)
        self._iteration_shown: Any = None  # the IterationView drawn last
        self._shown: tuple[str, int] | None = None  # (video, frame) in the image node
        self._build_gui()
        self._refresh_videos()

    # ------------------------------------------------------------------ helpers
    @contextlib.contextmanager
    def quiet(self) -> Iterator[None]:
        """Set widget values without running their callbacks' effects."""
        self._quiet += 1
        try:
            yield
        finally:
            self._quiet -= 1

    def _guarded(self, fn: Callable[[], None]) -> Callable[[Any], None]:
        def callback(_event: Any) -> None:
            if self._quiet:
                return
            with self.lock:
                try:
                    fn()
                except ApiError as exc:
                    self.notify(str(exc.detail), error=True)
                except Exception:
                    log.exception("debugger callback failed")
                    self.notify("internal error (see the server log)", error=True)

        return callback

    def notify(self, message: str, error: bool = False) -> None:
        self.message.content = ("**Error:** " if error else "") + message
        with contextlib.suppress(Exception):
            self.client.add_notification(
                "Error" if error else "TIMR",
                message,
                color="red" if error else "blue",
                auto_close_seconds=6.0,
            )

    # ------------------------------------------------------------------ GUI
    def _build_gui(self) -> None:
        gui = self.client.gui
        gui.main_panel.dock_right()
        gui.add_markdown(
            "**TIMR debugger** — drag on the frame to draw a box · [library]("
            f"{self.debugger.backend_url}/)"
        )
        self.video_dd = gui.add_dropdown("Video", ("(no videos)",))
        self.frame_slider = gui.add_slider("Frame", 0, 1, 1, 0)
        self.play = gui.add_button_group("Playback", ("◀", "Play", "Pause", "▶"))
        self.iter_slider = gui.add_slider("Iteration", 0, 1, 1, 0, disabled=True)
        self.status = gui.add_markdown("")  # "frame i / n": written last by every render
        self.message = gui.add_markdown("")  # what the last action did
        self.frame_info = gui.add_markdown("")
        self.probabilities = gui.add_html(probability_html(None))
        self.curve = gui.add_uplot(
            (np.zeros(2), *(np.full(2, np.nan) for _ in range(4))),
            (
                viser.uplot.Series(label="frame"),
                viser.uplot.Series(label="confidence", stroke="#1c7ed6", width=1.5),
                viser.uplot.Series(label="compared", stroke="#f59f00", width=1.0),
                viser.uplot.Series(label="IoU (truth)", stroke="#2f9e44", width=1.0),
                viser.uplot.Series(
                    label="current",
                    stroke="#e03131",
                    width=0,
                    points={"show": True, "size": 9, "fill": "#e03131"},
                ),
            ),
            scales={
                "x": viser.uplot.Scale(time=False, auto=True),
                "y": viser.uplot.Scale(range=(0.0, 1.0)),
            },
            title="confidence per frame",
            aspect=2.0,
        )
        self.reset_view = gui.add_button("Reset view")

        with gui.add_folder("Target & run"):
            self.box_x = gui.add_number("x", 0.0, step=0.5)
            self.box_y = gui.add_number("y", 0.0, step=0.5)
            self.box_w = gui.add_number("w", 0.0, min=0.0, step=0.5)
            self.box_h = gui.add_number("h", 0.0, min=0.0, step=0.5)
            self.mode = gui.add_dropdown("Mode", ("mt", "st"), initial_value="mt")
            self.seed = gui.add_number("Seed", 0, min=0, step=1)
            self.weights = gui.add_dropdown("Weights", ("default",))
            self.max_frames = gui.add_number(
                "Max frames", 0, min=0, step=1, hint="0: to the end of the video"
            )
            self.start = gui.add_button("Start run from this frame")
            self.correct_btn = gui.add_button(
                "Correct run here", hint="keyframe this box and re-run the run from this frame"
            )

        with gui.add_folder("Run"):
            self.run_dd = gui.add_dropdown("Run", (NO_RUN,))
            self.follow = gui.add_checkbox("Follow live", True)
            self.compare_dd = gui.add_dropdown("Compare with", (NO_COMPARE,))
            self.run_info = gui.add_markdown("")
            self.cancel = gui.add_button("Cancel run")

        with gui.add_folder("Failures"):
            self.failure_info = gui.add_markdown("no run selected")
            self.failure_folder = gui.add_folder("Jump to", expand_by_default=True)

        with gui.add_folder("Export"):
            self.track_format = gui.add_dropdown(
                "Track format", ("otb", "got10k", "csv", "json"), initial_value="otb"
            )
            self.dl_track = gui.add_button("Download track")
            self.dl_trace = gui.add_button("Download trace")
            self.links = gui.add_html("")

        self.video_dd.on_update(self._guarded(self._on_video))
        self.frame_slider.on_update(self._guarded(self._on_frame))
        self.iter_slider.on_update(self._guarded(self._on_iteration))
        self.play.on_click(self._guarded(self._on_play))
        self.reset_view.on_click(self._guarded(self.fit_camera))
        for field in (self.box_x, self.box_y, self.box_w, self.box_h):
            field.on_update(self._guarded(self._on_box_fields))
        self.start.on_click(self._guarded(self._on_start))
        self.correct_btn.on_click(self._guarded(self._on_correct))
        self.run_dd.on_update(self._guarded(self._on_run))
        self.compare_dd.on_update(self._guarded(self._on_compare))
        self.cancel.on_click(self._guarded(self._on_cancel))
        self.dl_track.on_click(self._guarded(self._on_download_track))
        self.dl_trace.on_click(self._guarded(self._on_download_trace))
        self.client.camera.on_update(self._on_camera)

    # ------------------------------------------------------------------ library
    def _refresh_videos(self) -> None:
        with self.lock:
            videos = self.services.store.list_videos()
            labels = {f"{v.name} · {v.id[:6]}": v.id for v in videos}
            self._video_labels = labels
            files = sorted(p.name for p in self.services.data.weights.glob("*") if p.is_file())
            weights = ["default", RANDOM, *files]  # as POST /api/runs takes them
            with self.quiet():
                self.weights.options = tuple(weights)
                if labels:
                    self.video_dd.options = tuple(labels)
            gone = self.video is not None and self.video.id not in labels.values()
            if labels and (self.video is None or gone):
                self.select_video(videos[0].id)

    def label_of_video(self, video_id: str) -> str | None:
        return next((k for k, v in self._video_labels.items() if v == video_id), None)

    def select_video(self, video_id: str, run_id: str | None = None) -> None:
        """Show a library video (frame 0, with ``run_id`` or else its newest run)."""
        with self.lock:
            video = self.services.store.get_video(video_id)
            if video is None:
                raise ApiError(404, f"no video {video_id}")
            label = self.label_of_video(video_id)
            if label is not None and self.video_dd.value != label:
                with self.quiet():
                    self.video_dd.value = label
            self.video = video
            self.geom = FrameGeometry(video.width, video.height)
            self.groundtruth = load_groundtruth(
                self.services.data.video_dir(video.id), video.frames
            )
            self.frame = 0
            self.selection = video.init_box
            self._make_scene()
            with self.quiet():
                self.frame_slider.max = max(1, video.frames - 1)
                self.frame_slider.value = 0
                self.frame_slider.disabled = video.frames <= 1
            self._set_box_fields(self.selection)
            self._runs_seen = ()
            self.run, self.trace, self.compare, self.compare_trace = None, None, None, None
            self._refresh_runs(select_newest=run_id is None, select=run_id)
            if self.run is None:  # a video without runs: clear what the last one showed
                self._after_trace_change()
                self._update_run_info()
                self._update_links()
            self.fit_camera()
            self.render()

    def _make_scene(self) -> None:
        assert self.video is not None
        scene = self.client.scene
        scene.set_up_direction("-y")
        # The last video's overlays are children of the old image node, which a new node
        # of the same name does not take away in the browser: remove them first.
        for lines in self._lines.values():
            if lines.handle is not None:
                lines.handle.remove()
        self._lines = {}
        blank = np.zeros((self.video.height, self.video.width, 3), np.uint8)
        self._image = scene.add_image(
            "/frame", blank, self.video.width, self.video.height, format="jpeg"
        )
        self._shown = None
        image = self._image

        @image.on_drag("left")
        async def _drag(event: viser.SceneNodeDragEvent) -> None:  # ordered on viser's loop
            self._on_drag(event.phase, event.start_position, event.end_position)

    def fit_camera(self) -> None:
        if self.geom is None:
            return
        cam = self.client.camera
        aspect = cam.aspect if cam.aspect > 0 else 1.5
        self._aspect = aspect
        d = self.geom.camera_distance(aspect, FOV)
        self._fit_distance = d
        near, far = clip_planes(d)
        with self.client.atomic():
            cam.near, cam.far = near, far
            cam.min_orbit_distance = 2 * near  # no zooming through the near plane
            cam.up_direction = (0.0, -1.0, 0.0)
            cam.fov = FOV
            cam.position = (0.0, 0.0, -d)  # the position first: it drags look_at along
            cam.look_at = (0.0, 0.0, 0.0)

    def _on_camera(self, camera: viser.CameraHandle) -> None:
        """Re-fit when the canvas changes shape, and keep the view 2-D: zoom and pan are
        the user's, but a camera that no longer faces the frame (an orbit: a drag off the
        frame, the arrow keys; or a pose from before the first fit) is re-fitted (viser
        cannot lock the camera)."""
        if self.geom is None:
            return
        view = np.asarray(camera.look_at, dtype=np.float64) - np.asarray(
            camera.position, dtype=np.float64
        )
        dist = float(np.linalg.norm(view))
        up = np.asarray(camera.up_direction, dtype=np.float64)
        facing = dist > 0 and view[2] / dist > math.cos(math.radians(0.5))
        facing = facing and bool(np.allclose(up, (0.0, -1.0, 0.0), atol=1e-3))
        if facing and abs(camera.aspect - self._aspect) <= 1e-3:
            if dist > camera.far / 2:  # zoomed far out: keep the frame inside the far plane
                camera.far = clip_planes(self._fit_distance, dist)[1]
            return
        with self.lock:
            self.fit_camera()

    # ------------------------------------------------------------------ runs
    def _runs(self) -> list[RunRecord]:
        if self.video is None:
            return []
        return self.services.store.list_runs(video_id=self.video.id, limit=200)

    def _refresh_runs(self, select_newest: bool = False, select: str | None = None) -> None:
        runs = self._runs()
        seen = tuple((r.id, r.status, r.frames_done) for r in runs)
        if seen == self._runs_seen and select is None and not select_newest:
            return
        self._runs_seen = seen
        labels = {
            f"{r.id[:8]} · {r.mode} · {r.status} · {r.start_frame}-{r.end_frame - 1}": r.id
            for r in runs
        }
        self._run_labels = labels
        current = select or (runs[0].id if select_newest and runs else None)
        if current is None and self.run is not None and self.run.id in labels.values():
            current = self.run.id
        with self.quiet():
            self.run_dd.options = (NO_RUN, *labels)
            self.compare_dd.options = (NO_COMPARE, *labels)
            if current is not None:
                self.run_dd.value = self._label_of_run(current)
            else:
                self.run_dd.value = NO_RUN
            if self.compare is not None and self.compare.id in labels.values():
                self.compare_dd.value = self._label_of_run(self.compare.id)
        if current is not None and (self.run is None or self.run.id != current):
            self.select_run(current)
        elif current is None and self.run is not None:
            self.select_run(None)
        elif self.run is not None:
            self.run = next((r for r in runs if r.id == self.run.id), self.run)
            self._update_run_info()

    def _label_of_run(self, run_id: str) -> str:
        return next((k for k, v in self._run_labels.items() if v == run_id), NO_RUN)

    def select_run(self, run_id: str | None) -> None:
        with self.lock:
            if run_id is None:
                self.run, self.trace = None, None
            else:
                run = self.services.store.get_run(run_id)
                if run is None:
                    raise ApiError(404, f"no run {run_id}")
                self.run = run
                self.trace = LiveTrace(self.services.data.trace_path(run.id))
                self.trace.refresh()
                if self.video is None or run.video_id != self.video.id:
                    self.select_video(run.video_id, run.id)
                    return
                label = self._label_of_run(run.id)
                if self.run_dd.value != label and label in self.run_dd.options:
                    with self.quiet():
                        self.run_dd.value = label
            self._after_trace_change()
            self._update_run_info()
            self._update_links()
            if self.run is not None and self.frame not in self._traced():
                indices = self._traced()
                if indices:
                    start = self.run.start_frame
                    self.set_frame(start if start in indices else indices[0])
                    return
            self.render()

    def select_compare(self, run_id: str | None) -> None:
        with self.lock:
            if run_id is None:
                self.compare, self.compare_trace = None, None
            else:
                self.compare = self.services.store.get_run(run_id)
                self.compare_trace = (
                    None
                    if self.compare is None
                    else LiveTrace(self.services.data.trace_path(self.compare.id))
                )
                if self.compare_trace is not None:
                    self.compare_trace.refresh()
            label = NO_COMPARE if self.compare is None else self._label_of_run(self.compare.id)
            if self.compare_dd.value != label and label in self.compare_dd.options:
                with self.quiet():
                    self.compare_dd.value = label
            self._update_curve()
            self.render()

    def _traced(self) -> list[int]:
        return [] if self.trace is None else self.trace.indices

    def _after_trace_change(self) -> None:
        """Recompute what depends on the whole trace: failures, the curve."""
        if self.trace is None:
            self.failures = []
        else:
            self.failures = find_failures(self.trace.frames, self.trace.threshold, self.groundtruth)
        self._update_failures()
        self._update_curve()

    def _update_run_info(self) -> None:
        run = self.run
        if run is None:
            self.run_info.content = "no run selected"
            return
        fps = f" · {run.fps:.1f} fps" if run.fps else ""
        err = f"\n\n{run.error}" if run.error else ""
        self.run_info.content = (
            f"`{run.id}` **{run.status}** · {run.mode.upper()} seed {run.seed} · "
            f"{run.frames_done}/{run.frames_total} frames{fps}{err}"
        )

    def _update_links(self) -> None:
        """Links to the backend's downloads and the Rerun viewer page (new browser tabs)."""
        base = self.debugger.backend_url
        if self.video is None:
            self.links.content = ""
            return
        links = [("track (OTB) via the API", f"/api/videos/{self.video.id}/track?format=otb")]
        if self.run is not None:
            rid = self.run.id
            links += [
                ("trace", f"/api/runs/{rid}/trace"),
                ("recording (.rrd)", f"/api/runs/{rid}/recording.rrd"),
                ("open in the Rerun viewer", f"/runs/{rid}/rerun"),
            ]
        anchors = [
            f"<a href='{base}{path}' target='_blank' rel='noopener'>{text}</a>"
            for text, path in links
        ]
        self.links.content = (
            "<div style='font-size:0.85em;padding:0 0.75em'>" + " · ".join(anchors) + "</div>"
        )

    def _update_failures(self) -> None:
        labels = tuple(f.label for f in self.failures) if self.trace is not None else None
        if labels == self._failure_labels:
            return
        self._failure_labels = labels
        for button in self._failure_buttons:
            button.remove()
        self._failure_buttons = []
        if self.trace is None:
            self.failure_info.content = "no run selected"
            return
        n = len(self.failures)
        shown = self.failures[:MAX_FAILURE_BUTTONS]
        more = f" (first {len(shown)} listed)" if n > len(shown) else ""
        self.failure_info.content = f"{n} frame(s) to look at{more}" if n else "no failures"
        with self.failure_folder:
            for failure in shown:
                button = self.client.gui.add_button(failure.label)
                button.on_click(self._guarded(lambda f=failure.frame: self.set_frame(f)))
                self._failure_buttons.append(button)

    def _update_curve(self) -> None:
        if self.video is None:
            return
        n = max(2, self.video.frames)
        x = np.arange(n, dtype=np.float64)
        conf = np.full(n, np.nan)
        if self.trace is not None:
            for i, ft in self.trace.frames.items():
                if 0 <= i < n:
                    conf[i] = ft.confidence
        other = np.full(n, np.nan)
        if self.compare_trace is not None:
            for i, ft in self.compare_trace.frames.items():
                if 0 <= i < n:
                    other[i] = ft.confidence
        iou = np.full(n, np.nan)
        if self.trace is not None and self.groundtruth is not None:
            for i, ft in self.trace.frames.items():
                if (
                    0 <= i < min(n, len(self.groundtruth))
                    and np.isfinite(self.groundtruth[i]).all()
                ):
                    iou[i] = iou_xywh(cxcywh_to_xywh(ft.box), self.groundtruth[i])
        self._curve_data = (x, conf, other, iou)
        self._move_curve_marker()

    def _move_curve_marker(self) -> None:
        data = getattr(self, "_curve_data", None)
        if data is None:
            self._update_curve()
            return
        x, conf, other, iou = data
        marker = np.full(len(x), np.nan)
        if 0 <= self.frame < len(x):
            marker[self.frame] = conf[self.frame] if np.isfinite(conf[self.frame]) else 0.0
        self.curve.data = (x, conf, other, iou, marker)

    # ------------------------------------------------------------------ callbacks
    def _on_video(self) -> None:
        video_id = self._video_labels.get(self.video_dd.value)
        if video_id is not None and (self.video is None or self.video.id != video_id):
            self.select_video(video_id)

    def _on_frame(self) -> None:
        self.frame = int(self.frame_slider.value)
        self.iteration = -1  # a new frame opens on its last iteration
        self.render()

    def _on_iteration(self) -> None:
        self.iteration = int(self.iter_slider.value)
        self.render()

    def _on_play(self) -> None:
        choice = self.play.value
        if choice == "◀":
            self.step(-1)
        elif choice == "▶":
            self.step(1)
        elif choice == "Play":
            self.start_playing()
        else:
            self.playing = False

    def step(self, delta: int) -> None:
        if self.video is not None:
            self.set_frame(min(max(self.frame + delta, 0), self.video.frames - 1))

    def start_playing(self) -> None:
        if self.playing or self.video is None:
            return
        self.playing = True
        threading.Thread(target=self._play_loop, name="timr-debugger-play", daemon=True).start()

    def _play_loop(self) -> None:
        while self.playing and not self.debugger.stopping.is_set():
            with self.lock:
                if self.video is None or self.frame >= self.video.frames - 1:
                    self.playing = False
                    break
                self.set_frame(self.frame + 1)
            time.sleep(1.0 / PLAY_FPS)

    def set_frame(self, index: int) -> None:
        """Show frame ``index`` (as if the slider moved there)."""
        with self.lock:
            self.frame = index
            self.iteration = -1
            with self.quiet():
                self.frame_slider.value = index
            self.render()

    def set_iteration(self, k: int) -> None:
        with self.lock:
            self.iteration = k
            with self.quiet():
                self.iter_slider.value = k
            self.render()

    def _on_drag(
        self, phase: str, start: tuple[float, float, float], end: tuple[float, float, float]
    ) -> None:
        if self.geom is None:
            return
        box = self.geom.box_from_drag(start, end)
        if box is None:
            return
        with self.lock:
            self.selection = box
            self._draw("selection", [box], WHITE, 2.0)
            if phase == "end":
                self._set_box_fields(box)
                self.message.content = (
                    f"box x={box[0]:.1f} y={box[1]:.1f} w={box[2]:.1f} h={box[3]:.1f} "
                    f"on frame {self.frame}: start a run or correct the selected one"
                )

    def _set_box_fields(self, box: XYWH | None) -> None:
        if box is None:
            return
        with self.quiet():
            self.box_x.value = round(float(box[0]), 2)
            self.box_y.value = round(float(box[1]), 2)
            self.box_w.value = round(float(box[2]), 2)
            self.box_h.value = round(float(box[3]), 2)
        self.selection = (
            float(self.box_x.value),
            float(self.box_y.value),
            float(self.box_w.value),
            float(self.box_h.value),
        )

    def _on_box_fields(self) -> None:
        box = (
            float(self.box_x.value),
            float(self.box_y.value),
            float(self.box_w.value),
            float(self.box_h.value),
        )
        self.selection = box if box[2] > 0 and box[3] > 0 else None
        self._draw("selection", [] if self.selection is None else [box], WHITE, 2.0)

    def _require_selection(self) -> XYWH:
        if self.selection is None:
            raise ApiError(422, "drag a box on the frame first (or type x, y, w, h)")
        return self.selection

    def _on_start(self) -> None:
        if self.video is None:
            raise ApiError(422, "no video selected")
        from app.routers.runs import start_run

        box = self._require_selection()
        max_frames = int(self.max_frames.value) or None
        weights = None if self.weights.value == "default" else str(self.weights.value)
        run = self.debugger.call(
            start_run,
            self.services,
            self.video.id,
            box,
            self.frame,
            self.mode.value,
            int(self.seed.value),
            weights,
            max_frames,
        )
        self.notify(f"run {run.id} queued from frame {self.frame}")
        self._refresh_runs(select=run.id)

    def _on_correct(self) -> None:
        if self.run is None:
            raise ApiError(422, "select the run to correct first")
        from app.routers.runs import correct

        box = self._require_selection()
        run = self.debugger.call(correct, self.services, self.run.id, self.frame, box)
        self.notify(f"keyframe stored on frame {self.frame}; run {run.id} continues from it")
        self._refresh_runs(select=run.id)

    def _on_run(self) -> None:
        run_id = self._run_labels.get(self.run_dd.value)
        if (run_id or None) != (self.run.id if self.run else None):
            self.select_run(run_id)

    def _on_compare(self) -> None:
        self.select_compare(self._run_labels.get(self.compare_dd.value))

    def _on_cancel(self) -> None:
        if self.run is None:
            raise ApiError(422, "no run selected")
        self.services.runs.request_stop(self.run.id, "cancel")
        self.notify(f"run {self.run.id}: stop requested")

    def _on_download_track(self) -> None:
        if self.video is None:
            raise ApiError(422, "no video selected")
        fmt: TrackFormat = self.track_format.value  # type: ignore[assignment]
        body = self.track_bytes(fmt)
        suffix = {"otb": "otb.txt", "got10k": "got10k.txt", "csv": "csv", "json": "json"}[fmt]
        self.client.send_file_download(
            f"{self.video.id}_track.{suffix}", body, save_immediately=True
        )

    def track_bytes(self, fmt: TrackFormat) -> bytes:
        """The video's merged annotation track, as ``GET /api/videos/{id}/track`` makes it."""
        assert self.video is not None
        video = self.video
        track = merge_track(
            video,
            self.services.store.list_annotations(video.id),
            self.services.store.list_runs(video_id=video.id, limit=1_000_000),
            self.services.data,
        )
        return export(track, video, fmt, self.services.data.tmp)

    def _on_download_trace(self) -> None:
        if self.run is None:
            raise ApiError(422, "no run selected")
        path = self.services.data.trace_path(self.run.id)
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            raise ApiError(404, f"run {self.run.id} has no trace yet") from None
        data = data[: data.rfind(b"\n") + 1]  # a live trace: complete lines only
        self.client.send_file_download(f"{self.run.id}_trace.jsonl", data, save_immediately=True)

    # ------------------------------------------------------------------ live
    def tick(self) -> None:
        """Called by the debugger's ticker: follow the selected run while it runs."""
        with self.lock:
            self._ticks += 1
            if self.video is None or self._ticks % 5 == 0:
                self._refresh_videos()
            if self.video is None:
                return
            self._refresh_runs()
            compare_changed = self.compare_trace is not None and self.compare_trace.refresh()
            if self.trace is None:
                return
            before = self._traced()
            changed = self.trace.refresh()
            if not (changed or compare_changed):
                return
            self._after_trace_change()
            indices = self._traced()
            # Follow the newest frame while the run is live, and also for its last frames
            # when the tab was still showing the previous newest one.
            live = self.run is not None and self.run.status in ACTIVE
            at_head = not before or self.frame == before[-1]
            follow = (live or at_head) and self.follow.value and not self.playing
            if follow and indices and indices[-1] != self.frame:
                self.set_frame(indices[-1])
                return
            self.render()

    # ------------------------------------------------------------------ drawing
    def _draw(
        self, layer: str, boxes: list[XYWH], color: tuple[int, int, int], width: float
    ) -> None:
        """Draw ``boxes`` as the overlay ``layer`` (a child of the image node), moving the
        existing line segments when only the boxes changed."""
        if self.geom is None or self._image is None:
            return
        lines = self._lines.setdefault(layer, _Lines())
        self.overlay[layer] = boxes[0] if len(boxes) == 1 else None
        if not boxes:
            if lines.handle is not None and lines.handle.visible:
                lines.handle.visible = False
            return
        points = self.geom.outline(np.asarray(boxes, dtype=np.float64))
        style = (len(boxes), color, width)
        if lines.handle is not None and lines.style == style:
            lines.handle.points = points
            if not lines.handle.visible:
                lines.handle.visible = True
            return
        lines.handle = self.client.scene.add_line_segments(
            f"/frame/{layer}", points, color, thickness=width, thickness_units="screen"
        )
        lines.style = style

    def render(self) -> None:
        """Bring the tab's view up to date with (video, frame, iteration, runs)."""
        if self.video is None or self.geom is None or self._image is None:
            return
        t0 = time.perf_counter()
        with self.lock, self.client.atomic():
            video, i = self.video, self.frame
            if self._shown != (video.id, i):  # iteration steps keep the frame
                self._show_jpeg(self.services.frames.jpeg(video, i))
                self._shown = (video.id, i)
            ft = None if self.trace is None else self.trace.frames.get(i)
            self._draw_run(ft)
            gt = self._gt_box(i)
            self._draw("groundtruth", [] if gt is None else [gt], GREEN, 1.5)
            cmp_ft = None if self.compare_trace is None else self.compare_trace.frames.get(i)
            cmp_box = None if cmp_ft is None else cxcywh_to_xywh(cmp_ft.box)
            self._draw("compare", [] if cmp_box is None else [cmp_box], YELLOW, 2.0)
            self._draw("selection", [] if self.selection is None else [self.selection], WHITE, 1.0)
            self._update_frame_info(ft, gt, cmp_ft, cmp_box)
            self._move_curve_marker()
            # Written last: the page shows "frame N" once the whole update has arrived.
            shown = self._iteration_shown if ft is not None else None
            step = "" if shown is None else f" · iteration {shown.index + 1} / {shown.count}"
            self.status.content = f"frame {i} / {video.frames - 1}{step}"
        self.render_seconds.append(time.perf_counter() - t0)
        del self.render_seconds[:-1000]

    def _show_jpeg(self, jpeg: bytes) -> None:
        """The frame server's cached JPEG straight into the image node (the node's own
        ``.image`` setter would decode and re-encode it: ~10 ms a 640x480 frame here)."""
        assert self._image is not None
        try:
            self._image._format = "jpeg"
            self._image._data = jpeg
        except AttributeError:  # a viser without these props: the public, slower way
            image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
            self._image.image = image[:, :, ::-1]

    def _gt_box(self, i: int) -> XYWH | None:
        if self.groundtruth is None or not 0 <= i < len(self.groundtruth):
            return None
        row = self.groundtruth[i]
        return None if not np.isfinite(row).all() else tuple(float(v) for v in row)  # type: ignore[return-value]

    def _draw_run(self, ft: Any) -> None:
        if ft is None:
            for layer in ("final", "steps", "iter_in", "iter_out"):
                self._draw(layer, [], WHITE, 1.0)
            self._draw_candidates(None)
            with self.quiet():
                self.iter_slider.disabled = True
            self.probabilities.content = probability_html(None)
            return
        self._draw("final", [cxcywh_to_xywh(ft.box)], CYAN, 2.0)
        header = None if self.trace is None else self.trace.header
        n = len(ft.iterations)
        k = n - 1 if self.iteration < 0 or self.iteration >= n else self.iteration
        view = iteration_view(header, ft, k)
        with self.quiet():
            self.iter_slider.max = max(1, n - 1)
            self.iter_slider.value = max(0, k)
            self.iter_slider.disabled = n <= 1
        if view is None:
            self._draw("steps", [], GREY, 1.0)
            self._draw("iter_in", [], ORANGE, 1.5)
            self._draw("iter_out", [], MAGENTA, 2.5)
        else:
            steps = [cxcywh_to_xywh(it.box_out) for it in ft.iterations]
            self._draw("steps", steps, GREY, 1.0)
            self._draw("iter_in", [view.box_in], ORANGE, 1.5)
            self._draw("iter_out", [view.box_out], MAGENTA, 2.5)
        self.probabilities.content = probability_html(view)
        self._draw_candidates(ft.redetection)
        self._iteration_shown = view

    def _draw_candidates(self, red: Any) -> None:
        """Re-detection candidates in :data:`SCORE_BINS` layers, one colour each (blue: low
        score, red: high; per-vertex colours came out washed-out), the chosen one white."""
        if red is None or len(red.scores) == 0:
            for b in range(SCORE_BINS):
                self._draw(f"candidates{b}", [], WHITE, 1.5)
            self._draw("chosen", [], WHITE, 3.0)
            return
        boxes = cxcywh_to_xywh_array(red.candidates)
        scores = np.nan_to_num(np.asarray(red.scores, dtype=np.float64), nan=0.0)
        bins = np.clip((scores * SCORE_BINS).astype(int), 0, SCORE_BINS - 1)
        colours = score_colors((np.arange(SCORE_BINS) + 0.5) / SCORE_BINS)
        for b in range(SCORE_BINS):
            members = [tuple(float(v) for v in box) for box in boxes[bins == b]]
            colour = tuple(int(c) for c in colours[b])
            self._draw(f"candidates{b}", members, colour, 1.5)  # type: ignore[arg-type]
        chosen = boxes[min(max(red.chosen, 0), len(boxes) - 1)]
        self._draw("chosen", [tuple(float(v) for v in chosen)], WHITE, 3.0)  # type: ignore[list-item]

    def _update_frame_info(
        self, ft: Any, gt: XYWH | None, cmp_ft: Any, cmp_box: XYWH | None
    ) -> None:
        lines: list[str] = []
        if ft is None:
            lines.append("not traced by the selected run" if self.trace is not None else "")
        else:
            box = cxcywh_to_xywh(ft.box)
            view = self._iteration_shown
            lines.append(
                f"q={ft.confidence:.3f} · {len(ft.iterations)} iteration(s)"
                + (" · **FAILED**" if ft.failed else "")
                + (" · re-detection" if ft.redetection is not None else "")
            )
            lines.append("box " + ", ".join(f"{v:.1f}" for v in box))
            if view is not None:
                pairs = zip(view.groups, view.chosen_names, strict=True)
                chosen = ", ".join(f"{g}={a}" for g, a in pairs)
                lines.append(
                    f"iteration {view.index + 1}/{view.count}: {chosen}"
                    f" (q_in={view.confidence:.2f})"
                )
            if ft.redetection is not None and len(ft.redetection.scores):
                red = ft.redetection
                best = min(max(red.chosen, 0), len(red.scores) - 1)
                lines.append(
                    f"re-detection: {len(red.scores)} candidates, chosen #{best} "
                    f"score {float(red.scores[best]):.2f}, search x{red.search_scale:.2f}"
                )
            if ft.update is not None:
                u = ft.update
                lines.append(
                    f"update: {u.reason} from {u.memory} memory ({u.memory_frames} frames, "
                    f"{u.positives}+/{u.negatives}-)"
                )
            if gt is not None:
                lines.append(f"IoU with ground truth {iou_xywh(box, gt):.2f}")
            if cmp_ft is not None and cmp_box is not None:
                lines.append(
                    f"compared run: q={cmp_ft.confidence:.3f}, IoU between runs "
                    f"{iou_xywh(box, cmp_box):.2f}"
                )
        self.frame_info.content = "  \n".join(x for x in lines if x)
