"""One browser tab of the debugger: its state (video, frame, iteration, runs, selected
box) and the wiring of its panel's callbacks (``client.gui/scene`` are per tab).

The jobs live in their own modules: :mod:`~app.debugger.panel` (the widgets),
:mod:`~app.debugger.scene` (frame, overlays, camera), :mod:`~app.debugger.render` (what a
frame shows), :mod:`~app.debugger.playback` (Play/Pause), :mod:`~app.debugger.control`
(runs and exports). The session talks to the debugger that owns it through the
:class:`~app.debugger.host.Host` protocol.

Everything a tab changes goes through :func:`app.debugger.render.render` under the tab's
lock, so the callbacks viser runs on its thread pool (sliders, buttons) and the debugger's
live ticker never interleave half-drawn views. Values set from code fire the widgets' own
callbacks synchronously in viser; ``quiet`` marks those so they do not re-enter.
"""

from __future__ import annotations

import contextlib
import logging
import threading
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import viser

from app.db import ACTIVE, RunOptions, RunRecord, VideoRecord
from app.debugger import control
from app.debugger.geometry import XYWH, FrameGeometry
from app.debugger.host import Host
from app.debugger.model import (
    GROUNDTRUTH_FILE,
    Failure,
    LiveTrace,
    find_failures,
    load_groundtruth,
)
from app.debugger.panel import NO_COMPARE, NO_RUN, build_panel
from app.debugger.playback import Player
from app.debugger.render import WHITE, render, update_curve
from app.debugger.review_panel import ReviewPanel
from app.debugger.scene import FrameScene
from app.errors import ApiError
from app.schemas import RunOut
from tracker_core.models import RANDOM_WEIGHTS

log = logging.getLogger(__name__)

MAX_FAILURE_BUTTONS = 40


def _run_label(run: RunRecord, options: RunOptions | None) -> str:
    """A run in the dropdown: id, tracker (MT/ST mode for TIMR), status, its frames in the
    order it tracked them (a backward pass runs down: "23-1")."""
    out = RunOut.from_record(run, options)
    tracker = run.mode if out.tracker.startswith("timr") else out.tracker
    return f"{run.id[:8]} · {tracker} · {run.status} · {run.start_frame}-{out.final_frame}"


class Session:
    def __init__(self, host: Host, client: viser.ClientHandle) -> None:
        self.host = host
        self.services = host.services
        self.client = client
        self.lock = threading.RLock()
        self._quiet = 0
        self.video: VideoRecord | None = None
        self.groundtruth: np.ndarray | None = None
        self.frame = 0
        self.iteration = 0
        self.run: RunRecord | None = None
        self.trace: LiveTrace | None = None
        self.compare: RunRecord | None = None
        self.compare_trace: LiveTrace | None = None
        self.selection: XYWH | None = None
        self.failures: list[Failure] = []
        self.render_seconds: list[float] = []  # server-side time of each render (bench)
        self.iteration_shown: Any = None  # the IterationView drawn last
        self.curve_data: tuple[np.ndarray, ...] | None = None
        self._gt_seen: float | None = None  # mtime of the ground truth file last loaded
        self._video_labels: dict[str, str] = {}
        self._run_labels: dict[str, str] = {}
        self._runs_seen: tuple[tuple[str, str, int], ...] = ()
        self._failure_buttons: list[Any] = []
        self._failure_labels: tuple[str, ...] | None = None  # None: no trace shown
        self._ticks = 0
        self.player = Player(self.lock, self._advance, host.stopping)
        self.scene = FrameScene(client, self.lock)
        self.panel = build_panel(client.gui, host.backend_url)
        self._wire()
        self._refresh_videos()

    # ------------------------------------------------------------------ helpers
    @property
    def geom(self) -> FrameGeometry | None:
        return self.scene.geom

    @property
    def overlay(self) -> dict[str, XYWH | None]:
        return self.scene.overlay

    @property
    def playing(self) -> bool:
        return self.player.playing

    @playing.setter
    def playing(self, value: bool) -> None:
        if value:
            self.player.start()
        else:
            self.player.stop()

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
        self.panel.message.content = ("**Error:** " if error else "") + message
        with contextlib.suppress(Exception):
            self.client.add_notification(
                "Error" if error else "TIMR",
                message,
                color="red" if error else "blue",
                auto_close_seconds=6.0,
            )

    def render(self) -> None:
        render(self)

    def _wire(self) -> None:
        p, g = self.panel, self._guarded
        p.video_dd.on_update(g(self._on_video))
        p.frame_slider.on_update(g(self._on_frame))
        p.iter_slider.on_update(g(self._on_iteration))
        p.play.on_click(g(self._on_play))
        p.reset_view.on_click(g(self.scene.fit_camera))
        for field in p.box_fields:
            field.on_update(g(self._on_box_fields))
        p.start.on_click(g(lambda: control.start_run(self)))
        p.correct_btn.on_click(g(lambda: control.correct(self)))
        p.run_dd.on_update(g(self._on_run))
        p.compare_dd.on_update(g(self._on_compare))
        p.cancel.on_click(g(lambda: control.cancel(self)))
        p.dl_track.on_click(g(lambda: control.download_track(self)))
        p.dl_trace.on_click(g(lambda: control.download_trace(self)))
        self.review = ReviewPanel(self)  # wires the "Review list" folder

    # ------------------------------------------------------------------ library
    def _refresh_videos(self) -> None:
        with self.lock:
            videos = [v for v in self.services.store.list_videos() if v.state == "ready"]
            labels = {f"{v.name} · {v.id[:6]}": v.id for v in videos}
            self._video_labels = labels
            files = sorted(p.name for p in self.services.data.weights.glob("*") if p.is_file())
            weights = ["default", *RANDOM_WEIGHTS, *files]  # as POST /api/runs takes them
            with self.quiet():
                self.panel.weights.options = tuple(weights)
                if labels:
                    self.panel.video_dd.options = tuple(labels)
            gone = self.video is not None and self.video.id not in labels.values()
            if labels and (self.video is None or gone):
                self.select_video(videos[0].id)
            elif self.video is not None and self._gt_stamp() != self._gt_seen:
                self._load_groundtruth()  # attached, replaced or removed meanwhile
                self._after_trace_change()
                self.render()

    def label_of_video(self, video_id: str) -> str | None:
        return next((k for k, v in self._video_labels.items() if v == video_id), None)

    def select_video(self, video_id: str, run_id: str | None = None) -> None:
        """Show a library video (frame 0, with ``run_id`` or else its newest run)."""
        with self.lock:
            video = self.services.store.get_video(video_id)
            if video is None:
                raise ApiError(404, f"no video {video_id}")
            label = self.label_of_video(video_id)
            panel = self.panel
            if label is not None and panel.video_dd.value != label:
                with self.quiet():
                    panel.video_dd.value = label
            self.video = video
            self._load_groundtruth()
            self.frame = 0
            self.selection = video.init_box
            self.scene.reset(video.width, video.height, self._on_drag)
            with self.quiet():
                panel.frame_slider.max = max(1, video.frames - 1)
                panel.frame_slider.value = 0
                panel.frame_slider.disabled = video.frames <= 1
            self._set_box_fields(self.selection)
            self._runs_seen = ()
            self.run, self.trace, self.compare, self.compare_trace = None, None, None, None
            self.refresh_runs(select_newest=run_id is None, select=run_id)
            if self.run is None:  # a video without runs: clear what the last one showed
                self._after_trace_change()
                self._update_run_info()
                self._update_links()
            self.scene.fit_camera()
            self.render()

    def _gt_stamp(self) -> float | None:
        assert self.video is not None
        path = self.services.data.video_dir(self.video.id) / GROUNDTRUTH_FILE
        try:
            return path.stat().st_mtime_ns
        except OSError:
            return None

    def _load_groundtruth(self) -> None:
        assert self.video is not None
        self._gt_seen = self._gt_stamp()
        folder = self.services.data.video_dir(self.video.id)
        self.groundtruth = load_groundtruth(folder, self.video.frames)

    def gt_box(self, i: int) -> XYWH | None:
        if self.groundtruth is None or not 0 <= i < len(self.groundtruth):
            return None
        row = self.groundtruth[i]
        return None if not np.isfinite(row).all() else tuple(float(v) for v in row)  # type: ignore[return-value]

    # ------------------------------------------------------------------ runs
    def _runs(self) -> list[RunRecord]:
        if self.video is None:
            return []
        return self.services.store.list_runs(video_id=self.video.id, limit=200)

    def refresh_runs(self, select_newest: bool = False, select: str | None = None) -> None:
        runs = self._runs()
        seen = tuple((r.id, r.status, r.frames_done) for r in runs)
        if seen == self._runs_seen and select is None and not select_newest:
            return
        self._runs_seen = seen
        labels = {_run_label(r, self.services.store.get_run_options(r.id)): r.id for r in runs}
        self._run_labels = labels
        current = select or (runs[0].id if select_newest and runs else None)
        if current is None and self.run is not None and self.run.id in labels.values():
            current = self.run.id
        panel = self.panel
        with self.quiet():
            panel.run_dd.options = (NO_RUN, *labels)
            panel.compare_dd.options = (NO_COMPARE, *labels)
            if current is not None:
                panel.run_dd.value = self._label_of_run(current)
            else:
                panel.run_dd.value = NO_RUN
            if self.compare is not None and self.compare.id in labels.values():
                panel.compare_dd.value = self._label_of_run(self.compare.id)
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
                run_dd = self.panel.run_dd
                if run_dd.value != label and label in run_dd.options:
                    with self.quiet():
                        run_dd.value = label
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
            compare_dd = self.panel.compare_dd
            if compare_dd.value != label and label in compare_dd.options:
                with self.quiet():
                    compare_dd.value = label
            update_curve(self)
            self.render()

    def _traced(self) -> list[int]:
        return [] if self.trace is None else self.trace.indices

    def _after_trace_change(self) -> None:
        """Recompute what depends on the whole trace: failures, the curve."""
        if self.trace is None:
            self.failures = []
        else:
            header = self.trace.header
            self.failures = find_failures(
                self.trace.frames,
                self.trace.threshold,
                self.groundtruth,
                start_frame=None if header is None else header.start_frame,
            )
        self._update_failures()
        update_curve(self)

    def _update_run_info(self) -> None:
        run = self.run
        if run is None:
            self.panel.run_info.content = "no run selected"
            return
        fps = f" · {run.fps:.1f} fps" if run.fps else ""
        err = f"\n\n{run.error}" if run.error else ""
        options = self.services.store.get_run_options(run.id)
        changed = ", ".join(f"{k}={v}" for k, v in options.params) if options else ""
        params = f"\n\nparameters: `{changed}`" if changed else ""
        self.panel.run_info.content = (
            f"`{run.id}` **{run.status}** · {run.mode.upper()} seed {run.seed} · "
            f"{run.frames_done}/{run.frames_total} frames{fps}{params}{err}"
        )

    def _update_links(self) -> None:
        """Links to the backend's downloads and the Rerun viewer page (new browser tabs)."""
        base = self.host.backend_url
        if self.video is None:
            self.panel.links.content = ""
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
        self.panel.links.content = (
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
        panel = self.panel
        if self.trace is None:
            panel.failure_info.content = "no run selected"
            return
        n = len(self.failures)
        shown = self.failures[:MAX_FAILURE_BUTTONS]
        more = f" (first {len(shown)} listed)" if n > len(shown) else ""
        panel.failure_info.content = f"{n} frame(s) to look at{more}" if n else "no failures"
        with panel.failure_folder:
            for failure in shown:
                button = self.client.gui.add_button(failure.label)
                button.on_click(self._guarded(lambda f=failure.frame: self.set_frame(f)))
                self._failure_buttons.append(button)

    # ------------------------------------------------------------------ callbacks
    def _on_video(self) -> None:
        video_id = self._video_labels.get(self.panel.video_dd.value)
        if video_id is not None and (self.video is None or self.video.id != video_id):
            self.select_video(video_id)

    def _on_frame(self) -> None:
        self.frame = int(self.panel.frame_slider.value)
        self.iteration = -1  # a new frame opens on its last iteration
        self.render()

    def _on_iteration(self) -> None:
        self.iteration = int(self.panel.iter_slider.value)
        self.render()

    def _on_play(self) -> None:
        choice = self.panel.play.value
        if choice == "◀":
            self.step(-1)
        elif choice == "▶":
            self.step(1)
        elif choice == "Play":
            self.start_playing()
        else:
            self.player.stop()

    def step(self, delta: int) -> None:
        if self.video is not None:
            self.set_frame(min(max(self.frame + delta, 0), self.video.frames - 1))

    def start_playing(self) -> None:
        if self.video is not None:
            self.player.start()

    def _advance(self) -> bool:
        """The player's step: the next frame; False at the end of the video."""
        if self.video is None or self.frame >= self.video.frames - 1:
            return False
        self.set_frame(self.frame + 1)
        return True

    def set_frame(self, index: int) -> None:
        """Show frame ``index`` (as if the slider moved there)."""
        with self.lock:
            self.frame = index
            self.iteration = -1
            with self.quiet():
                self.panel.frame_slider.value = index
            self.render()

    def set_iteration(self, k: int) -> None:
        with self.lock:
            self.iteration = k
            with self.quiet():
                self.panel.iter_slider.value = k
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
            self.scene.draw("selection", [box], WHITE, 2.0)
            if phase == "end":
                self._set_box_fields(box)
                self.panel.message.content = (
                    f"box x={box[0]:.1f} y={box[1]:.1f} w={box[2]:.1f} h={box[3]:.1f} "
                    f"on frame {self.frame}: start a run or correct the selected one"
                )

    def _set_box_fields(self, box: XYWH | None) -> None:
        if box is None:
            return
        fields = self.panel.box_fields
        with self.quiet():
            for field, value in zip(fields, box, strict=True):
                field.value = round(float(value), 2)
        self.selection = tuple(float(f.value) for f in fields)  # type: ignore[assignment]

    def _on_box_fields(self) -> None:
        box: XYWH = tuple(float(f.value) for f in self.panel.box_fields)  # type: ignore[assignment]
        self.selection = box if box[2] > 0 and box[3] > 0 else None
        self.scene.draw("selection", [] if self.selection is None else [box], WHITE, 2.0)

    def _on_run(self) -> None:
        run_id = self._run_labels.get(self.panel.run_dd.value)
        if (run_id or None) != (self.run.id if self.run else None):
            self.select_run(run_id)

    def _on_compare(self) -> None:
        self.select_compare(self._run_labels.get(self.panel.compare_dd.value))

    # ------------------------------------------------------------------ live
    def tick(self) -> None:
        """Called by the debugger's ticker: follow the selected run while it runs."""
        with self.lock:
            self._ticks += 1
            if self.video is None or self._ticks % 5 == 0:
                self._refresh_videos()
            if self.video is None:
                return
            self.review.tick()
            self.refresh_runs()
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
            follow = (live or at_head) and self.panel.follow.value and not self.playing
            if follow and indices and indices[-1] != self.frame:
                self.set_frame(indices[-1])
                return
            self.render()
