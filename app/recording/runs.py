"""Each run's recording on disk: written live by the worker, rebuilt from the trace when
it is missing or stale, removed with the run.

**The trace is the source of truth; the recording is derived from it** (and from the
video's frames), so it can always be made again. Files, in the run's folder:

    recording.partial.rrd  written while the run progresses (no footer yet)
    recording.rrd          the finished recording
    recording.json         {"version", "trace_bytes", "frames"}: what it was made from

- **Live.** The worker opens a :class:`LiveRecording` when tracking starts, logs every
  frame as it is traced and, when the loop ends for any reason (done, cancelled,
  interrupted by a shutdown, failed), finishes the file, renames it to ``recording.rrd`` and
  writes ``recording.json``. A download during the run gets the partial file up to its last
  flush (at most :attr:`RecordingOptions.flush_seconds` behind): a valid recording of the
  frames so far.
- **Stale or missing** (a server crash mid-run leaves a torn partial file and no
  ``recording.json``; a recorder error; a layout change, :data:`RECORDING_VERSION`): the
  download rebuilds ``recording.rrd`` from the trace first (lazily, under a per-run lock;
  decoding and JPEG-encoding every frame again, ~5 ms a frame at 640x480). Fresh means:
  ``recording.json`` names the current version and the trace's current size (the trace only
  ever grows, except on resume, which starts a new recording anyway).
- **Resume** rewrites the trace without its last frame ``k``: the recorder starts over,
  logs the kept frames from the trace (with their images) and goes on live from ``k``.
- **Deletion** of a run removes its folder, recordings included (:mod:`app.storage`).
- A recorder error never fails a run: it is logged, the live recording is dropped, and the
  next download rebuilds from the trace.
"""

from __future__ import annotations

import json
import logging
import os
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import IO

import numpy as np

from app.db import ACTIVE, RunRecord, Store
from app.media import open_sequence
from app.recording.recorder import (
    RECORDING_VERSION,
    RecordingOptions,
    RunContext,
    TraceRecorder,
    matching_images,
    write_recording,
)
from app.recording.viewer import RERUN_VERSION, ViewerAssets
from app.storage import DataDir
from app.tracks import read_run_trace
from tracker_core.datasets import Sequence
from tracker_core.trace import FrameTrace, TraceHeader

log = logging.getLogger(__name__)


class RecordingUnavailable(Exception):
    """No recording can be served now; ``status`` and ``detail`` say why."""

    def __init__(self, status: int, detail: str) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail


@dataclass(frozen=True, slots=True)
class Download:
    """What to send: a finished file (``fh is None``), or the first ``size`` bytes of a live
    one through ``fh`` (already open, so a rename under it changes nothing)."""

    path: Path
    size: int
    fh: IO[bytes] | None = None


def run_context(store: Store, run: RunRecord, name: str | None = None) -> RunContext:
    """Keyframes in the run's range, and notes for a correction and for each resume."""
    video = store.get_video(run.video_id)
    title = name or f"{video.name if video else run.video_id} / run {run.id} ({run.mode})"
    keyframes = {
        a.frame: a.box
        for a in store.list_annotations(run.video_id)
        if run.start_frame <= a.frame < run.end_frame
    }
    notes: dict[int, list[str]] = {}
    start = keyframes.get(run.start_frame)
    if run.parent_id is not None and start is not None and _same_box(start, run.box):
        box = ", ".join(f"{v:.1f}" for v in run.box)
        notes.setdefault(run.start_frame, []).append(
            f"user correction on frame {run.start_frame}: box [{box}] (x, y, w, h); "
            f"tracking restarts from it (corrected run {run.parent_id})"
        )
    elif run.parent_id is not None:
        notes.setdefault(run.start_frame, []).append(f"re-run of run {run.parent_id}")
    for k in run.resumed_at:
        notes.setdefault(k, []).append(
            f"resumed on frame {k}: the tracker was re-initialised there on the box it had "
            "(the earlier attempt's memories and adapted weights are gone)"
        )
    return RunContext(
        run_id=run.id,
        name=title,
        keyframes=keyframes,
        notes={k: tuple(v) for k, v in notes.items()},
    )


def _same_box(a: tuple[float, ...], b: tuple[float, ...]) -> bool:
    return bool(np.allclose(a, b, rtol=0.0, atol=1e-6))


class LiveRecording:
    """The worker's handle on one run's recording while it is tracked."""

    def __init__(self, owner: Recordings, run_id: str, recorder: TraceRecorder) -> None:
        self._owner = owner
        self.run_id = run_id
        self.recorder: TraceRecorder | None = recorder

    @property
    def frames(self) -> int:
        return self.recorder.frames if self.recorder is not None else 0

    def log(self, ft: FrameTrace, image: np.ndarray | None) -> None:
        if self.recorder is None:
            return
        try:
            self.recorder.log_frame(ft, image)
        except Exception:
            log.exception("run %s: recording failed (rebuilt from the trace later)", self.run_id)
            self._owner._drop(self)

    def finish(self) -> None:
        """Finish the file and mark it fresh for the trace as it now stands."""
        self._owner._finish(self)


class Recordings:
    """The recordings of one app's runs (one instance per :class:`app.jobs.RunManager`)."""

    def __init__(self, data: DataDir, store: Store, options: RecordingOptions | None = None):
        self._data = data
        self._store = store
        self.options = options or RecordingOptions()
        self.viewer = ViewerAssets(data.root / "cache" / f"rerun-web-{RERUN_VERSION}")
        self._lock = threading.Lock()
        self._run_locks: dict[str, threading.RLock] = {}
        self._live: dict[str, LiveRecording] = {}

    # ------------------------------------------------------------------ paths
    def path(self, run_id: str) -> Path:
        return self._data.recording_path(run_id)

    def _partial(self, run_id: str) -> Path:
        return self.path(run_id).with_name("recording.partial.rrd")

    def _meta(self, run_id: str) -> Path:
        return self.path(run_id).with_name("recording.json")

    def _run_lock(self, run_id: str) -> threading.RLock:
        with self._lock:
            return self._run_locks.setdefault(run_id, threading.RLock())

    def is_live(self, run_id: str) -> bool:
        with self._lock:
            return run_id in self._live

    # ------------------------------------------------------------------ live (worker)
    def start_live(
        self,
        run: RunRecord,
        header: TraceHeader,
        sequence: Sequence,
        earlier: list[FrameTrace] | None = None,
    ) -> LiveRecording | None:
        """A new recording of ``run`` (``earlier``: the frames a resume keeps, logged first
        from the trace). None if it cannot be opened (the run goes on; see the module doc)."""
        with self._run_lock(run.id):
            self._invalidate(run.id)
            try:
                recorder = TraceRecorder(
                    self._partial(run.id), header, run_context(self._store, run), self.options
                )
                if earlier:
                    images = sequence.iter_frames(earlier[0].index)
                    try:
                        for ft, image in matching_images(earlier, images):
                            recorder.log_frame(ft, image)
                    finally:
                        _close(images)
                    recorder.flush()
            except Exception:
                log.exception("run %s: cannot start its recording", run.id)
                return None
            live = LiveRecording(self, run.id, recorder)
            with self._lock:
                self._live[run.id] = live
            return live

    def _drop(self, live: LiveRecording) -> None:
        with self._lock:
            self._live.pop(live.run_id, None)
        recorder, live.recorder = live.recorder, None
        if recorder is not None:
            try:
                recorder.close()
            except Exception:
                log.exception("run %s: closing a failed recording", live.run_id)

    def _finish(self, live: LiveRecording) -> None:
        recorder = live.recorder
        if recorder is None:
            return
        run_id = live.run_id
        try:
            recorder.close()
            if not self._data.run_dir(run_id).is_dir():
                return  # the run was deleted while it ran
            with self._lock:  # no download opens the partial file during the rename
                self._live.pop(run_id, None)
                os.replace(self._partial(run_id), self.path(run_id))
            self._write_meta(run_id, recorder.frames, self._trace_bytes(run_id))
        except Exception:
            log.warning("run %s: recording not finished (rebuilt on demand)", run_id, exc_info=True)
        finally:
            live.recorder = None
            with self._lock:
                self._live.pop(run_id, None)

    # ------------------------------------------------------------------ freshness
    def _invalidate(self, run_id: str) -> None:
        for path in (self._meta(run_id), self.path(run_id), self._partial(run_id)):
            path.unlink(missing_ok=True)

    def _trace_bytes(self, run_id: str) -> int:
        return self._data.trace_path(run_id).stat().st_size

    def _write_meta(self, run_id: str, frames: int, trace_bytes: int) -> None:
        meta = {
            "version": RECORDING_VERSION,
            "rerun": RERUN_VERSION,
            "trace_bytes": trace_bytes,
            "frames": frames,
        }
        tmp = self._meta(run_id).with_suffix(".json.tmp")
        tmp.write_text(json.dumps(meta) + "\n")
        os.replace(tmp, self._meta(run_id))

    def is_fresh(self, run_id: str) -> bool:
        """``recording.rrd`` was made from the trace as it stands now, by this layout."""
        try:
            meta = json.loads(self._meta(run_id).read_text())
            trace_bytes = self._data.trace_path(run_id).stat().st_size
        except (OSError, ValueError):
            return False
        return (
            isinstance(meta, dict)
            and meta.get("version") == RECORDING_VERSION
            and meta.get("rerun") == RERUN_VERSION
            and meta.get("trace_bytes") == trace_bytes
            and self.path(run_id).is_file()
        )

    def rebuild(self, run: RunRecord) -> Path:
        """``recording.rrd`` from the trace (and the video's frames), replacing any other.
        Marked fresh only when the run is not active (an active trace may still grow)."""
        settled = run.status not in ACTIVE and not self.is_live(run.id)
        trace_bytes = self._trace_bytes(run.id) if self._data.trace_path(run.id).exists() else 0
        header, frames = read_run_trace(self._data.trace_path(run.id))
        if header is None or not frames:
            raise RecordingUnavailable(409, _no_frames(run))
        video = self._store.get_video(run.video_id)
        if video is None:
            raise RecordingUnavailable(404, f"run {run.id}: its video is gone")
        final = self.path(run.id)
        tmp = final.with_name("recording.rebuild.rrd")
        sequence = open_sequence(self._data, video)
        try:
            images = sequence.iter_frames(frames[0].index)
            try:
                context = run_context(self._store, run)
                write_recording(tmp, header, frames, images, context, self.options)
            finally:
                _close(images)
        finally:
            close = getattr(sequence.source, "close", None)
            if close is not None:
                close()
        os.replace(tmp, final)
        if settled:
            self._partial(run.id).unlink(missing_ok=True)
            self._write_meta(run.id, len(frames), trace_bytes)
        log.info("run %s: recording rebuilt from its trace (%d frames)", run.id, len(frames))
        return final

    # ------------------------------------------------------------------ downloads
    def download(self, run: RunRecord) -> Download:
        """The recording to send for ``run`` now (blocking: it may rebuild; call it in a
        worker thread). :class:`RecordingUnavailable` when there is nothing to send."""
        with self._lock:
            live = self._live.get(run.id)
            recorder = None if live is None else live.recorder
            if recorder is not None:
                if recorder.complete_frames == 0:
                    raise RecordingUnavailable(409, _no_frames(run))
                path = self._partial(run.id)
                return Download(path, recorder.complete_bytes, path.open("rb"))
        with self._run_lock(run.id):
            if self.is_live(run.id):  # it went live while we waited: serve that
                return self.download(run)
            path = self.path(run.id) if self.is_fresh(run.id) else self.rebuild(run)
            return Download(path, path.stat().st_size)


def _no_frames(run: RunRecord) -> str:
    return (
        f"run {run.id} has no frames recorded yet ({run.status}); its recording exists once "
        "its first frame is tracked"
    )


def _close(frames: object) -> None:
    """Release a frame generator's decoder now (a sequence's ``iter_frames`` has close)."""
    close = getattr(frames, "close", None)
    if close is not None:
        close()
