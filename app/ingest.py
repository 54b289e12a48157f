"""Uploads processed in the background: ``POST /api/videos`` answers as soon as the bytes
are on disk and the cheap checks passed (:func:`app.media.precheck_upload`), with the video
``processing``; one worker thread then decodes and indexes it
(:func:`app.media.process_pending`) and marks it ``ready`` (frames, size, fps filled in)
or ``failed`` with the reason (its media files removed; the record stays so the user sees
why, until deleted).

- **Progress** (``GET /api/videos`` while processing): zips by images done, videos by how
  far the decoder has read into the file (:func:`app.media.read_fraction`); None when
  unknown.
- **Restarts.** Nothing is written to the database until a job ends, and the uploaded file
  stays in the video's folder until then, so a video left ``processing`` by a stopped or
  crashed server is simply processed again at the next start (:meth:`Ingest.resume`). Its
  source gone (removed by hand): ``failed``.
- **Order.** One job at a time, first in first out: decoding is CPU heavy and shares the
  machine with the tracker.
- A video deleted while processing: the job's result is dropped.
"""

from __future__ import annotations

import logging
import queue
import shutil
import threading
from dataclasses import dataclass, field
from pathlib import Path

from app import groundtruth
from app.db import Store, VideoRecord
from app.errors import ApiError
from app.media import ZIP_NAME, FrameServer, Pending, process_pending, read_fraction
from app.settings import Settings
from app.storage import DataDir

log = logging.getLogger(__name__)


@dataclass
class _Job:
    video_id: str
    pending: Pending
    done: threading.Event = field(default_factory=threading.Event)
    progress: float | None = 0.0
    error: ApiError | None = None


class Ingest:
    def __init__(self, store: Store, data: DataDir, frames: FrameServer, settings: Settings):
        self._store = store
        self._data = data
        self._frames = frames
        self._settings = settings
        self._queue: queue.Queue[_Job | None] = queue.Queue()
        self._jobs: dict[str, _Job] = {}
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        if self._thread is None or not self._thread.is_alive():
            # A daemon: a shutdown does not wait for a long decode; the next start redoes it.
            self._thread = threading.Thread(target=self._work, name="timr-ingest", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        self._queue.put(None)

    def submit(self, video_id: str, pending: Pending) -> _Job:
        job = _Job(video_id, pending)
        with self._lock:
            self._jobs[video_id] = job
        self._queue.put(job)
        return job

    def progress(self, video_id: str) -> float | None:
        with self._lock:
            job = self._jobs.get(video_id)
        if job is None:
            return None
        if job.pending.kind == "video" and not job.done.is_set():
            fraction = read_fraction(job.pending.source)
            if fraction is not None:
                job.progress = max(job.progress or 0.0, fraction)
        return job.progress

    def wait(self, video_id: str, timeout: float | None = None) -> ApiError | None:
        """Block until the video's job ends; its error (None when ready)."""
        with self._lock:
            job = self._jobs.get(video_id)
        if job is None:
            return None
        job.done.wait(timeout)
        return job.error

    def resume(self) -> list[str]:
        """Start-up: queue again every video a stopped server left ``processing``."""
        resumed = []
        for video in self._store.videos_in_state("processing"):
            pending = self._pending_of(video)
            if pending is None:
                self._fail(video.id, ApiError(422, "the upload was lost before processing"))
                continue
            self.submit(video.id, pending)
            resumed.append(video.id)
        if resumed:
            log.warning("%d upload(s) cut off by a server stop: processing again", len(resumed))
        return resumed

    def _pending_of(self, video: VideoRecord) -> Pending | None:
        folder = self._data.video_dir(video.id)
        if video.kind == "images":
            source, filename = folder / ZIP_NAME, video.filename
        else:
            source = folder / video.filename
            filename = video.filename
        if not source.is_file():
            return None
        return Pending(video.kind, source, filename, source.stat().st_size)

    # ------------------------------------------------------------------ worker
    def _work(self) -> None:
        while (job := self._queue.get()) is not None:
            try:
                self._run(job)
            except ApiError as exc:
                job.error = exc
                self._fail(job.video_id, exc)
            except Exception:  # never kill the worker
                log.exception("processing video %s failed", job.video_id)
                job.error = job.error or ApiError(500, "internal error while processing")
                self._fail(job.video_id, job.error)
            finally:
                job.done.set()
                with self._lock:
                    if self._jobs.get(job.video_id) is job:
                        del self._jobs[job.video_id]

    def _run(self, job: _Job) -> None:
        folder = self._data.video_dir(job.video_id)

        def progress(fraction: float) -> None:
            job.progress = fraction

        try:
            media = process_pending(job.pending, folder, self._settings, progress)
        except ApiError as exc:
            job.error = exc
            self._fail(job.video_id, exc)
            return
        except Exception as exc:  # a decoder crash, a deleted folder
            if self._store.get_video(job.video_id) is None:
                return  # deleted while processing
            raise ApiError(422, f"processing failed: {type(exc).__name__}") from exc
        seq = media.sequence
        groundtruth.apply_pending(folder, len(seq))  # sent with the upload: 422 if it misfits
        updated = self._store.update_video(
            job.video_id,
            kind=media.kind,
            filename=media.filename,
            frames=len(seq),
            fps=media.fps,
            width=seq.width,
            height=seq.height,
            rotation=media.rotation,
            size_bytes=media.size_bytes,
            state="ready",
            error=None,
        )
        job.progress = 1.0
        if updated is None:  # deleted while processing
            shutil.rmtree(folder, ignore_errors=True)
            return
        self._frames.adopt(job.video_id, seq)
        log.info("video %s ready: %d frames %dx%d", job.video_id, len(seq), seq.width, seq.height)

    def _fail(self, video_id: str, error: ApiError) -> None:
        """Mark failed with the reason and drop its media files (the record stays)."""
        folder: Path = self._data.video_dir(video_id)
        shutil.rmtree(folder, ignore_errors=True)
        self._store.update_video(video_id, state="failed", error=str(error.detail))
        log.info("video %s failed: %s", video_id, error.detail)
