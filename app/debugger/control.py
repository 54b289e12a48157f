"""Run control and exports from a tab: start a run, correct one, cancel, download the
track and the trace. The actions the API also offers call the routers' own functions on
the backend's event loop (:meth:`app.debugger.host.Host.call`), not HTTP."""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING

from app.annotation.manager import video_track
from app.debugger.geometry import XYWH
from app.errors import ApiError
from app.tracks import TrackFormat, export
from tracker_core.params import ParamValue, parse_overrides

if TYPE_CHECKING:
    from app.debugger.session import Session

SUFFIX = {"otb": "otb.txt", "got10k": "got10k.txt", "csv": "csv", "json": "json"}


def require_selection(s: Session) -> XYWH:
    if s.selection is None:
        raise ApiError(422, "drag a box on the frame first (or type x, y, w, h)")
    return s.selection


def rejection_note(s: Session, frame: int) -> str:
    """What the notice after a keyframe edit adds when the keyframe rejected the box the
    track showed there (``AnnotationRecord.rejected``); else ''."""
    if s.video is None:
        return ""
    keyframe = s.services.store.get_annotation(s.video.id, frame)
    if keyframe is None or keyframe.rejected is None:
        return ""
    return "; the box shown there before is rejected: the new passes learn it as a negative"


def run_params(text: str) -> dict[str, ParamValue]:
    """The panel's 'Parameters' field (``KEY=VALUE``, comma-separated, ``--set``'s syntax)
    -> the run's overrides; 422 naming the bad item."""
    items = [item.strip() for item in text.split(",") if item.strip()]
    try:
        return parse_overrides(items)
    except ValueError as e:
        raise ApiError(422, f"Parameters: {e}") from None


def start_run(s: Session) -> None:
    """'Start run from this frame' with the selected box and the panel's options."""
    if s.video is None:
        raise ApiError(422, "no video selected")
    from app.runs_service import start_run as api_start_run

    box = require_selection(s)
    panel = s.panel
    params = run_params(str(panel.params.value))
    max_frames = int(panel.max_frames.value) or None
    weights = None if panel.weights.value == "default" else str(panel.weights.value)
    run = s.host.call(
        functools.partial(api_start_run, params=params),
        s.services,
        s.video.id,
        box,
        s.frame,
        panel.mode.value,
        int(panel.seed.value),
        weights,
        max_frames,
    )
    s.notify(f"run {run.id} queued from frame {s.frame}")
    s.refresh_runs(select=run.id)


def correct(s: Session) -> None:
    """'Correct run here': a keyframe, then a new run from it, which the tab follows."""
    if s.run is None:
        raise ApiError(422, "select the run to correct first")
    from app.runs_service import correct as api_correct

    box = require_selection(s)
    run = s.host.call(api_correct, s.services, s.run.id, s.frame, box)
    s.notify(
        f"keyframe stored on frame {s.frame}; run {run.id} continues from it"
        + rejection_note(s, s.frame)
    )
    s.refresh_runs(select=run.id)


def cancel(s: Session) -> None:
    if s.run is None:
        raise ApiError(422, "no run selected")
    s.services.runs.request_stop(s.run.id, "cancel")
    s.notify(f"run {s.run.id}: stop requested")


def track_bytes(s: Session, fmt: TrackFormat) -> bytes:
    """The video's merged annotation track, as ``GET /api/videos/{id}/track`` makes it."""
    assert s.video is not None
    video, services = s.video, s.services
    track = video_track(services, video)  # the segment workflow's, or the older rule
    return export(track, video, fmt, services.data.tmp)


def download_track(s: Session) -> None:
    if s.video is None:
        raise ApiError(422, "no video selected")
    fmt: TrackFormat = s.panel.track_format.value  # type: ignore[assignment]
    body = track_bytes(s, fmt)
    s.client.send_file_download(f"{s.video.id}_track.{SUFFIX[fmt]}", body, save_immediately=True)


def download_trace(s: Session) -> None:
    if s.run is None:
        raise ApiError(422, "no run selected")
    path = s.services.data.trace_path(s.run.id)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ApiError(404, f"run {s.run.id} has no trace yet") from None
    data = data[: data.rfind(b"\n") + 1]  # a live trace: complete lines only
    s.client.send_file_download(f"{s.run.id}_trace.jsonl", data, save_immediately=True)
