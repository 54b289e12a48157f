"""Tracking runs as background jobs: a queue, a fixed number of worker threads, cooperative
cancellation between frames, progress in the database, events to :class:`EventHub`.

The tracker is CPU-bound torch code: threads (not processes) are enough, since torch
releases the GIL inside its kernels, and they share the decoded model. ``concurrency``
workers take runs off one FIFO queue.

**Resume.** A run that stopped early (``interrupted`` by a server stop or crash, or
``cancelled``) can be resumed under the same id. Its trace is rewritten with the frames
before the last traced frame ``k``, and tracking continues from ``k``: the tracker is
re-initialised on frame ``k`` with the box it had there (a fresh tracker: the online
memories and adapted weights of the first attempt are gone), so frame ``k`` appears in the
trace as an initialisation (an ``update`` with reason ``first_frame``), and ``k`` is
recorded in the run's ``resumed_at``. A run stopped before its first frame was traced starts
over. A *re-run* is a new run with the same inputs.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import queue
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from app.db import XYWH, Direction, RunOptions, RunRecord, Store, VideoRecord
from app.events import EventHub, frame_events, terminal_event
from app.media import open_sequence
from app.recording.recorder import FrameTap
from app.recording.runs import LiveRecording, Recordings
from app.settings import Settings
from app.storage import DataDir
from app.tracks import read_run_trace
from tracker_core.actions import Mode
from tracker_core.boxes import Box
from tracker_core.datasets import Sequence, write_otb_boxes
from tracker_core.models import RANDOM_WEIGHTS
from tracker_core.params import FIXED_FIELDS, TrackerParams, with_changes
from tracker_core.peers import SingleObjectTracker, make_peer
from tracker_core.runner import create_tracker, trace_header
from tracker_core.trace import FrameTrace, Timings, TraceHeader, TraceWriter
from tracker_core.tracker import TIMRTracker

log = logging.getLogger(__name__)

StopReason = Literal["cancel", "shutdown", "deleted"]


@dataclass
class _Job:
    run_id: str
    resume_from: int | None = None  # the frame a resume re-initialises on
    stop: threading.Event = field(default_factory=threading.Event)
    reason: StopReason = "cancel"
    started: bool = False


class RunManager:
    def __init__(self, store: Store, data: DataDir, hub: EventHub, settings: Settings) -> None:
        self._store = store
        self._data = data
        self._hub = hub
        self._settings = settings
        self.recordings = Recordings(data, store)  # each run's Rerun recording
        self._queue: queue.Queue[_Job | None] = queue.Queue()
        self._jobs: dict[str, _Job] = {}
        self._lock = threading.Lock()
        self._threads: list[threading.Thread] = []

    # ------------------------------------------------------------------ control
    def start(self) -> None:
        self._threads = []
        for i in range(self._settings.concurrency):
            t = threading.Thread(target=self._work, name=f"timr-run-{i}", daemon=True)
            t.start()
            self._threads.append(t)

    def submit(self, run_id: str, resume_from: int | None = None) -> None:
        """Queue a run whose row says ``queued`` (call on the event loop after hub.open)."""
        job = _Job(run_id, resume_from)
        with self._lock:
            self._jobs[run_id] = job
        self._queue.put(job)

    def active(self, run_id: str) -> bool:
        with self._lock:
            return run_id in self._jobs

    def request_stop(self, run_id: str, reason: StopReason = "cancel") -> RunRecord | None:
        """Ask a queued or running run to stop; a queued one stops at once.

        Returns the run as it now stands (still ``running`` until the worker notices,
        between frames), or None when it is not active.
        """
        with self._lock:
            job = self._jobs.get(run_id)
            if job is None:
                return None
            job.reason = reason
            job.stop.set()
            started = job.started
            if not started:
                del self._jobs[run_id]
        if not started and reason != "deleted":
            return self._finish(run_id, "cancelled" if reason == "cancel" else "interrupted")
        return self._store.get_run(run_id)

    def stop(self) -> bool:
        """Server shutdown: running runs end ``interrupted`` at their next frame boundary;
        waits up to ``shutdown_grace_seconds`` for them. False if some are still busy (the
        next start-up marks them interrupted)."""
        with self._lock:
            jobs = list(self._jobs.values())
        for job in jobs:
            self.request_stop(job.run_id, "shutdown")
        for _ in self._threads:
            self._queue.put(None)
        deadline = time.monotonic() + self._settings.shutdown_grace_seconds
        for t in self._threads:
            t.join(max(0.0, deadline - time.monotonic()))
        alive = [t.name for t in self._threads if t.is_alive()]
        if alive:
            log.warning("runs still busy at shutdown (%s): they will read 'interrupted'", alive)
        return not alive

    # ------------------------------------------------------------------ workers
    def _work(self) -> None:
        while True:
            job = self._queue.get()
            if job is None:
                return
            with self._lock:
                if job.stop.is_set() or self._jobs.get(job.run_id) is not job:
                    continue  # cancelled while queued: already finished by request_stop
                job.started = True
            try:
                self._execute(job)
            except Exception:  # never let a worker die
                log.exception("run %s crashed", job.run_id)
                self._finish(job.run_id, "failed", "internal error (see the server log)")
            finally:
                with self._lock:
                    self._jobs.pop(job.run_id, None)

    def _finish(self, run_id: str, status: str, error: str | None = None) -> RunRecord | None:
        run = self._store.update_run(run_id, status=status, error=error, finished_at=time.time())
        if run is not None:
            end = terminal_event(run)
            if end is not None:
                self._hub.publish(run_id, [end])
        return run

    def _execute(self, job: _Job) -> None:
        run = self._store.get_run(job.run_id)
        video = None if run is None else self._store.get_video(run.video_id)
        if run is None or video is None:
            return
        run = self._store.update_run(run.id, status="running", started_at=time.time(), error=None)
        assert run is not None
        try:
            status, error = self._track(run, job, video)
        except Exception as exc:
            log.exception("run %s failed", run.id)
            # Messages from the core name files: keep the data dir's location private.
            message = str(exc).replace(str(self._data.root), "DATA")
            status, error = "failed", f"{type(exc).__name__}: {message}"
        if job.reason == "deleted" and job.stop.is_set():
            self._data.remove_run(run.id)
            return
        self._finish(run.id, status, error)

    def _track(self, run: RunRecord, job: _Job, video: VideoRecord) -> tuple[str, str | None]:
        """Track the run's frames; (final status, error)."""
        options = self._store.get_run_options(run.id) or RunOptions(
            run.id, "timr-mt" if run.mode == "mt" else "timr-st", "forward"
        )
        weights: Path | str | None = None  # None: the shipped model
        if run.weights in RANDOM_WEIGHTS:
            weights = run.weights
        elif run.weights != "default":
            weights = self._data.weights_path(run.weights)
            if weights is None:
                return "failed", f"weights {run.weights!r} are no longer in the weights folder"
        sequence = open_sequence(self._data, video)
        try:
            stepper, header = _make_stepper(options, run, weights, self._settings, video, sequence)
            trace = self._data.trace_path(run.id)
            boxes: list[tuple[float, float, float, float]] = []
            start, box = run.start_frame, Box.from_xywh(*run.box)
            writer: TraceWriter | None = None
            earlier: list[FrameTrace] = []  # the frames a resume keeps
            if job.resume_from is not None:
                old_header, frames = read_run_trace(trace)
                at = [i for i, f in enumerate(frames) if f.index == job.resume_from]
                if old_header is not None and at:
                    header = old_header
                    start, box = job.resume_from, Box.from_array(frames[at[-1]].box)
                    earlier = frames[: at[-1]]  # in trace order: forward or backward
                    writer = _rewrite(trace, header, earlier)
                    boxes = [f.box_xywh() for f in earlier]
            if writer is None:
                header = dataclasses.replace(header, start_frame=start)
                writer = TraceWriter(trace, header)
            indices = run_frames(run, options.direction, len(sequence))
            todo = [
                i for i in indices if (i >= start if options.direction == "forward" else i <= start)
            ]
            recording: LiveRecording | None = None
            if isinstance(stepper, _TimrStepper) and options.direction == "forward":
                # The recorder sees the tracker's pixels (forward TIMR runs only: the
                # recording's layout and its lazy rebuild read frames forward).
                tapped, tap = FrameTap.wrap(sequence)
                recording = self.recordings.start_live(run, header, sequence, earlier)
                traces = _traces(stepper, tapped, box, todo)
            else:
                tap = None
                traces = _traces(stepper, sequence, box, todo)
            try:
                completed = self._loop(run, job, traces, todo, writer, boxes, recording, tap)
            finally:
                if recording is not None:
                    recording.finish()  # after the trace is closed: fresh for it
        finally:
            close = getattr(sequence.source, "close", None)
            if close is not None:
                close()
        if job.reason == "deleted" and job.stop.is_set():
            return "cancelled", None
        write_otb_boxes(self._data.boxes_path(run.id), np.array(boxes, dtype=np.float64))
        if completed:
            return "done", None
        return ("cancelled" if job.reason == "cancel" else "interrupted"), None

    def _loop(
        self,
        run: RunRecord,
        job: _Job,
        traces: Iterator[FrameTrace],
        todo: list[int],
        writer: TraceWriter,
        boxes: list[tuple[float, float, float, float]],
        recording: LiveRecording | None = None,
        tap: FrameTap | None = None,
    ) -> bool:
        """The per-frame loop; True when every frame in ``todo`` was tracked."""
        t_tracking: float | None = None
        tracked = 0
        last = todo[-1] if todo else None
        with writer:
            try:
                for ft in traces:
                    writer.write(ft)  # the trace first: it is the source of truth
                    if recording is not None:
                        recording.log(ft, None if tap is None else tap.image(ft.index))
                    boxes.append(ft.box_xywh())
                    now = time.perf_counter()
                    if t_tracking is None:
                        t_tracking = now  # the initialisation frame is training, not tracking
                    else:
                        tracked += 1
                    fps = tracked / (now - t_tracking) if tracked and now > t_tracking else None
                    self._store.update_run(
                        run.id,
                        frames_done=abs(ft.index - run.start_frame) + 1,
                        last_frame=ft.index,
                        fps=fps,
                    )
                    self._hub.publish(run.id, frame_events(ft, run))
                    if job.stop.is_set():
                        return ft.index == last
            finally:
                close = getattr(traces, "close", None)
                if close is not None:
                    close()
        return True


def run_frames(run: RunRecord, direction: Direction, n_frames: int) -> list[int]:
    """The frame indices a run covers, in tracking order (cut to the video)."""
    if direction == "forward":
        return list(range(run.start_frame, min(n_frames, run.start_frame + run.frames_total)))
    return list(range(run.start_frame, max(-1, run.start_frame - run.frames_total), -1))


#: Frames a backward pass decodes at a time (forward, then hands out reversed): at
#: 640x480 that is ~55 MB of RGB, and a video is decoded once instead of seeking per frame.
REVERSE_CHUNK = 60


def ordered_frames(sequence: Sequence, indices: list[int]) -> Iterator[tuple[int, np.ndarray]]:
    """``(index, frame)`` for consecutive ``indices`` (ascending or descending by one).

    Ascending decodes straight through; descending decodes ``REVERSE_CHUNK`` frames at a
    time forward and yields them last first, so the tracker sees the video reversed while
    every frame keeps its own index."""
    if not indices:
        return
    if len(indices) == 1 or indices[1] > indices[0]:
        frames = sequence.iter_frames(indices[0])
        try:
            for want, (index, frame) in zip(indices, frames, strict=False):
                if index != want:
                    raise RuntimeError(f"decoder gave frame {index} for {want}")
                yield index, frame
        finally:
            frames.close()
        return
    hi = indices[0]
    lo_all = indices[-1]
    while hi >= lo_all:
        lo = max(lo_all, hi - REVERSE_CHUNK + 1)
        chunk: list[tuple[int, np.ndarray]] = []
        frames = sequence.iter_frames(lo)
        try:
            for index, frame in frames:
                if index > hi:
                    break
                chunk.append((index, frame))
        finally:
            frames.close()
        if [i for i, _ in chunk] != list(range(lo, hi + 1)):
            raise RuntimeError(f"could not decode frames {lo}..{hi}")
        yield from reversed(chunk)
        hi = lo - 1


class _TimrStepper:
    """TIMR: initialised on the start frame, then (``keyframes``: the run's options) learning
    from the user's other keyframes; that learning's time counts in the first frame's. The
    boxes ``rejected`` on those frames (and on the start frame, where a run starts there,
    not where a resume does) are learnt as negatives of their frames."""

    def __init__(
        self,
        tracker: TIMRTracker,
        sequence: Sequence,
        keyframes: tuple[tuple[int, XYWH], ...],
        rejected: tuple[tuple[int, XYWH], ...] = (),
    ) -> None:
        self.tracker = tracker
        self._sequence = sequence
        self._keyframes = [(f, Box.from_xywh(*b)) for f, b in keyframes]
        self._rejected: dict[int, list[Box]] = {}
        for f, b in rejected:
            self._rejected.setdefault(f, []).append(Box.from_xywh(*b))

    def init(self, frame: np.ndarray, box: Box, index: int) -> FrameTrace:
        first = self.tracker.initialize(frame, box, index, self._rejected.get(index, ()))
        if not self._keyframes:
            return first
        t0 = time.perf_counter()
        learnt = self.tracker.learn_keyframes(
            [(self._sequence.frame(f), b, self._rejected.get(f, ())) for f, b in self._keyframes]
        )
        seconds = time.perf_counter() - t0
        assert learnt is not None
        timings = dataclasses.replace(
            first.timings,
            update=first.timings.update + learnt.seconds,
            total=first.timings.total + seconds,
        )
        return dataclasses.replace(first, timings=timings)

    def step(self, frame: np.ndarray, index: int) -> FrameTrace:
        return self.tracker.track(frame, index)


class _PeerStepper:
    """A :mod:`tracker_core.peers` tracker (OpenCV's CSRT) writing the same trace records
    as TIMR: no iterations, the peer's own score as confidence (NaN without one), never
    ``failed`` (a lost OpenCV tracker keeps its last box)."""

    def __init__(self, peer: SingleObjectTracker) -> None:
        self.peer = peer
        self._box = np.zeros(4)

    def init(self, frame: np.ndarray, box: Box, index: int) -> FrameTrace:
        t0 = time.perf_counter()
        self.peer.initialize(frame, np.asarray(box.to_xywh(), dtype=np.float64))
        self._box = box.to_array()
        return self._trace(index, self._box, self._box, 1.0, time.perf_counter() - t0)

    def step(self, frame: np.ndarray, index: int) -> FrameTrace:
        result = self.peer.track(frame)
        x, y, w, h = (float(v) for v in result.box_xywh)
        box = np.array([x + w / 2, y + h / 2, w, h], dtype=np.float64)
        conf = float("nan") if result.confidence is None else float(result.confidence)
        start, self._box = self._box, box
        return self._trace(index, start, box, conf, result.seconds)

    @staticmethod
    def _trace(
        index: int, start: np.ndarray, box: np.ndarray, conf: float, seconds: float
    ) -> FrameTrace:
        return FrameTrace(
            index=index,
            start_box=start.copy(),
            iterations=(),
            box=box.copy(),
            confidence=conf,
            failed=False,
            timings=Timings(total=seconds),
        )


def _make_stepper(
    options: RunOptions,
    run: RunRecord,
    weights: Path | str | None,
    settings: Settings,
    video: VideoRecord,
    sequence: Sequence,
) -> tuple[_TimrStepper | _PeerStepper, TraceHeader]:
    source = f"video:{video.id}"
    if options.direction == "backward":
        source += " (backward)"
    if options.tracker in ("timr-mt", "timr-st"):
        mode: Mode = "mt" if options.tracker == "timr-mt" else "st"
        params = settings.tracker_params or TrackerParams()
        if options.params:  # checked when queued (app.runs_service.check_params)
            params = with_changes(params, dict(options.params), FIXED_FIELDS)
        setup = create_tracker(mode, weights, run.seed, params)
        header = trace_header(setup, source, run.start_frame)
        if options.keyframes:  # what it learns from besides its start, nearest first
            keys = [{"frame": f, "box": list(b)} for f, b in options.keyframes]
            header = dataclasses.replace(header, model={**header.model, "keyframes": keys})
        if options.params:  # the run's own overrides (the header's params: all of them)
            header = dataclasses.replace(
                header, model={**header.model, "overrides": dict(options.params)}
            )
        if options.rejected:  # the wrong boxes it learns as negatives
            rejected = [{"frame": f, "box": list(b)} for f, b in options.rejected]
            header = dataclasses.replace(header, model={**header.model, "rejected": rejected})
        stepper = _TimrStepper(setup.tracker, sequence, options.keyframes, options.rejected)
        return stepper, header
    peer = make_peer(options.tracker, seed=run.seed)
    header = TraceHeader(
        mode=options.tracker,
        action_names=(),
        group_names=(),
        params={},
        model={"tracker": options.tracker, "opencv": cv2.__version__},
        seed=run.seed,
        source=source,
        start_frame=run.start_frame,
    )
    return _PeerStepper(peer), header


def _traces(
    stepper: _TimrStepper | _PeerStepper, sequence: Sequence, box: Box, indices: list[int]
) -> Iterator[FrameTrace]:
    """Initialise on ``indices[0]`` with ``box``, then one trace per frame in order."""
    frames = ordered_frames(sequence, indices)
    try:
        for n, (index, frame) in enumerate(frames):
            yield stepper.init(frame, box, index) if n == 0 else stepper.step(frame, index)
    finally:
        frames.close()


def _rewrite(path: Path, header: TraceHeader, frames: list[FrameTrace]) -> TraceWriter:
    """A writer on a fresh copy of ``path`` holding ``frames``, swapped in atomically; it
    goes on appending to ``path`` (same open file, now under the final name)."""
    tmp = path.with_suffix(".resume.tmp")
    writer = TraceWriter(tmp, header)
    for f in frames:
        writer.write(f)
    os.replace(tmp, path)
    return writer
