"""Checks that need the library (the request models check shapes and ranges)."""

from __future__ import annotations

from collections.abc import Sequence

from app.db import RunRecord, VideoRecord
from app.deps import Services
from app.errors import ApiError, not_found
from tracker_core.boxes import Box


def require_video(services: Services, video_id: str, ready: bool = True) -> VideoRecord:
    """The video; 404 when unknown, and 409 while it is still processing or when its
    processing failed (unless ``ready=False``: reading or deleting the record itself)."""
    video = services.store.get_video(video_id)
    if video is None:
        raise not_found("video", video_id)
    if ready and video.state != "ready":
        reason = "is still being processed" if video.state == "processing" else "failed"
        detail = f"video {video_id} {reason}"
        if video.error:
            detail += f": {video.error}"
        raise ApiError(409, detail)
    return video


def require_run(services: Services, run_id: str) -> RunRecord:
    run = services.store.get_run(run_id)
    if run is None:
        raise not_found("run", run_id)
    return run


def check_frame(frame: int, video: VideoRecord, what: str = "frame") -> int:
    if not 0 <= frame < video.frames:
        raise ApiError(422, f"{what} {frame} is outside the video (0..{video.frames - 1})")
    return frame


def check_box(box: Sequence[float], video: VideoRecord) -> tuple[float, float, float, float]:
    """A box with positive size that overlaps the frame (it may stick out of it), as the
    ``x, y, w, h`` given: stored as sent, not via the core's centre form (no rounding)."""
    x, y, w, h = (float(v) for v in box)
    if not (w > 0 and h > 0):
        raise ApiError(422, f"box [x, y, w, h] needs w > 0 and h > 0, got w={w}, h={h}")
    if x >= video.width or y >= video.height or x + w <= 0 or y + h <= 0:
        raise ApiError(
            422, f"box {list(box)} does not overlap the {video.width}x{video.height} frame"
        )
    Box.from_xywh(x, y, w, h)  # the core's own checks (finite, positive size)
    return x, y, w, h
