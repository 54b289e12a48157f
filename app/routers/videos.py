"""``/api/videos``: the library (upload, list, get, delete), frames, keyframes, tracks."""

from __future__ import annotations

import shutil
import time
from pathlib import Path as FsPath
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, File, Path, Query, Request, Response, UploadFile
from fastapi.concurrency import run_in_threadpool

from app import groundtruth
from app.annotation.manager import video_track
from app.db import AnnotationRecord, VideoRecord
from app.deps import ServicesDep
from app.errors import ApiError, not_found
from app.media import (
    GT_BYTES,
    Pending,
    Upload,
    display_name,
    precheck_upload,
    receive_upload,
    zip_groundtruth,
)
from app.runs_service import rejected_box
from app.schemas import AnnotationIn, AnnotationOut, TrackOut, VideoOut
from app.settings import SettingsDep
from app.storage import ID_PATTERN, new_id
from app.tracks import MEDIA_TYPES, SUFFIXES, TrackFormat, export
from app.validation import check_box, check_frame, require_video

router = APIRouter(prefix="/api/videos", tags=["videos"])

VideoId = Annotated[str, Path(pattern=ID_PATTERN, description="a video id")]
_UPLOAD_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["file"],
                    "properties": {
                        "file": {
                            "type": "string",
                            "format": "binary",
                            "description": "a video (any format PyAV decodes) or a zip of "
                            "images (frames in natural name order)",
                        },
                        "name": {"type": "string", "maxLength": 120},
                        "groundtruth": {
                            "type": "string",
                            "format": "binary",
                            "description": "optional annotations: groundtruth_rect.txt (OTB), "
                            "groundtruth.txt (GOT-10k/VOT), or our .csv/.json export",
                        },
                    },
                }
            }
        },
    }
}
_ERRORS: dict[int | str, dict[str, Any]] = {
    404: {"description": "no such video"},
    422: {"description": "invalid input"},
}


@router.post(
    "",
    status_code=201,
    response_model=VideoOut,
    openapi_extra=_UPLOAD_BODY,
    responses={
        409: {"description": "the library is full"},
        413: {"description": "over the size, count or pixel limits"},
        415: {"description": "not multipart/form-data"},
        422: {"description": "not a decodable video or a valid zip of images"},
        429: {"description": "too many uploads at once"},
    },
)
async def upload_video(
    services: ServicesDep,
    request: Request,
    settings: SettingsDep,
    wait: Annotated[
        bool,
        Query(description="answer only once the video is ready (or with the error)"),
    ] = False,
) -> VideoOut:
    """Upload a video file or a zip of images: streamed to disk, checked cheaply (headers,
    zip listing), and answered at once with the video ``processing``; decoding and
    indexing run in the background (``state`` becomes ``ready`` or ``failed`` with
    ``error``; ``progress`` 0..1 meanwhile). ``?wait=true`` answers when it is done, with
    the error status (and nothing kept) when it failed."""
    if services.store.count_videos() >= settings.max_videos:
        raise ApiError(409, f"the library is full ({settings.max_videos} videos): delete some")
    services.begin_upload()
    try:
        video_id = new_id()
        dest = services.data.upload_path(video_id)
        upload = await receive_upload(request, dest, settings.max_upload_bytes)
        folder = services.data.video_dir(video_id)
        pending = await run_in_threadpool(precheck_upload, upload, folder, settings)
        try:
            await run_in_threadpool(_pending_groundtruth, upload, pending, folder)
        except BaseException:
            shutil.rmtree(folder, ignore_errors=True)
            raise
    finally:
        services.end_upload()
    record = VideoRecord(
        id=video_id,
        name=display_name(upload.name or upload.filename, video_id),
        kind=pending.kind,
        filename=pending.filename,
        frames=0,
        fps=None,
        width=0,
        height=0,
        rotation=0,
        size_bytes=pending.size_bytes,
        init_box=None,
        created_at=time.time(),
        state="processing",
    )
    services.store.add_video(record)
    services.ingest.submit(video_id, pending)
    if wait:
        error = await run_in_threadpool(services.ingest.wait, video_id)
        if error is not None:  # as before background processing: an error, nothing kept
            services.store.delete_video(video_id)
            raise error
    return _out(services, require_video(services, video_id, ready=False))


def _pending_groundtruth(upload: Upload, pending: Pending, folder: FsPath) -> None:
    """Ground truth sent with the upload (field ``groundtruth``, or inside an image zip):
    every check but the frame count now (422 at once), kept until the video is decoded."""
    gt = upload.groundtruth
    if gt is None and pending.kind == "images":
        gt = zip_groundtruth(pending.source)
    if gt is None:
        return
    fmt = groundtruth.resolve_format(gt[0], None)
    groundtruth.parse(gt[1], fmt, None)
    groundtruth.keep_pending(folder, gt[1], fmt)


def _out(services: Any, video: VideoRecord) -> VideoOut:
    out = VideoOut.from_record(video)
    if video.state == "processing":
        out.progress = services.ingest.progress(video.id)
    out.has_groundtruth = video.state == "ready" and groundtruth.has(
        services.data.video_dir(video.id)
    )
    return out


@router.get("", response_model=list[VideoOut])
def list_videos(services: ServicesDep) -> list[VideoOut]:
    return [_out(services, v) for v in services.store.list_videos()]


@router.get("/{video_id}", response_model=VideoOut, responses=_ERRORS)
def get_video(video_id: VideoId, services: ServicesDep) -> VideoOut:
    """The video, whatever its state (``processing`` with ``progress``, ``ready``,
    ``failed`` with ``error``)."""
    return _out(services, require_video(services, video_id, ready=False))


@router.delete("/{video_id}", status_code=204, responses=_ERRORS)
def delete_video(video_id: VideoId, services: ServicesDep) -> Response:
    """Delete a video, its files, its annotations and its runs (running ones are stopped);
    any state (a processing one's job drops its result)."""
    require_video(services, video_id, ready=False)
    runs = services.store.list_runs(video_id=video_id, limit=1_000_000)
    for run in runs:
        services.runs.request_stop(run.id, "deleted")
        services.hub.retire(run.id)
    services.store.delete_video(video_id)
    services.frames.forget(video_id)
    services.data.remove_video(video_id)
    for run in runs:
        services.data.remove_run(run.id)
    return Response(status_code=204)


@router.get(
    "/{video_id}/frames/{index}.jpg",
    response_class=Response,
    responses={200: {"content": {"image/jpeg": {}}}, **_ERRORS},
)
def get_frame(
    services: ServicesDep,
    video_id: VideoId,
    index: Annotated[int, Path(description="0-based frame index")],
) -> Response:
    """One frame as JPEG (decoded once, then served from an in-memory LRU)."""
    video = require_video(services, video_id)
    if not 0 <= index < video.frames:
        raise not_found("frame", f"{index} of video {video_id} (0..{video.frames - 1})")
    data = services.frames.jpeg(video, index)
    # Ids are never reused and frames never change: let the browser keep them.
    cache = {"Cache-Control": "private, max-age=86400"}
    return Response(data, media_type="image/jpeg", headers=cache)


# --------------------------------------------------------------------------- annotations


@router.post(
    "/{video_id}/annotations", status_code=201, response_model=AnnotationOut, responses=_ERRORS
)
def put_annotation(video_id: VideoId, body: AnnotationIn, services: ServicesDep) -> AnnotationOut:
    """Store a user keyframe (replaces an earlier one on the same frame)."""
    video = require_video(services, video_id)
    check_frame(body.frame, video)
    box = check_box(body.box, video)
    previous = services.store.get_annotation(video_id, body.frame)
    rejected = rejected_box(None, box, previous)  # keeps what a replaced keyframe rejected
    record = AnnotationRecord(video_id, body.frame, box, time.time(), rejected)
    services.store.put_annotation(record)
    return AnnotationOut.from_record(record)


@router.get("/{video_id}/annotations", response_model=list[AnnotationOut], responses=_ERRORS)
def list_annotations(video_id: VideoId, services: ServicesDep) -> list[AnnotationOut]:
    require_video(services, video_id)
    return [AnnotationOut.from_record(a) for a in services.store.list_annotations(video_id)]


@router.delete("/{video_id}/annotations/{frame}", status_code=204, responses=_ERRORS)
def delete_annotation(
    services: ServicesDep,
    video_id: VideoId,
    frame: Annotated[int, Path(ge=0, le=10_000_000)],
) -> Response:
    require_video(services, video_id)
    if not services.store.delete_annotation(video_id, frame):
        raise not_found("annotation on frame", frame)
    return Response(status_code=204)


# --------------------------------------------------------------------------- tracks


@router.get(
    "/{video_id}/track",
    response_model=TrackOut,
    responses={
        200: {"content": {"text/plain": {}, "text/csv": {}}},
        **_ERRORS,
    },
)
def get_track(
    services: ServicesDep,
    video_id: VideoId,
    format: Annotated[TrackFormat, Query(description="otb | got10k | csv | json")] = "json",
) -> Response:
    """The video's annotation track, as a downloadable file: user keyframes win over
    tracked boxes; in the segment workflow each segment's passes are merged (or
    interpolated), otherwise the most recently created run that traced a frame wins. Each
    frame's ``source`` (csv, json) says which. See :mod:`app.tracks` for the formats."""
    video = require_video(services, video_id)
    track = video_track(services, video)  # the segment workflow's, or the older rule
    body = export(track, video, format, services.data.tmp)
    filename = f"{video_id}_track.{SUFFIXES[format]}"
    return Response(
        body,
        media_type=MEDIA_TYPES[format],
        headers={"Content-Disposition": f'attachment; filename="{filename}"'},
    )


# --------------------------------------------------------------------------- ground truth


@router.put("/{video_id}/groundtruth", responses={**_ERRORS, 409: {"description": "not ready"}})
async def put_groundtruth(
    video_id: VideoId,
    services: ServicesDep,
    file: Annotated[UploadFile, File(description="the annotation file")],
    format: Annotated[
        groundtruth.GtFormat | None,
        Query(description="otb | got10k | csv | json (default: from the file name)"),
    ] = None,
) -> dict[str, Any]:
    """Attach (or replace) the video's ground truth: the debugger draws it with the IoU,
    lists IoU failures, and ``GET /api/runs/{id}`` scores runs against it. A bad file
    (row count, garbage, non-positive sizes) is a 422 and changes nothing."""
    video = require_video(services, video_id)
    data = await file.read(GT_BYTES + 1)
    if len(data) > GT_BYTES:
        raise ApiError(413, f"the ground truth file is over {GT_BYTES} bytes")
    fmt = groundtruth.resolve_format(file.filename or "", format)
    boxes = groundtruth.parse(data, fmt, video.frames)
    groundtruth.store(services.data.video_dir(video_id), boxes)
    return _gt_body(video, boxes, fmt)


@router.get("/{video_id}/groundtruth", responses=_ERRORS)
def get_groundtruth(video_id: VideoId, services: ServicesDep) -> dict[str, Any]:
    """The ground truth: one ``[x, y, w, h]`` (0-based) or null per frame."""
    video = require_video(services, video_id)
    boxes = groundtruth.load(services.data.video_dir(video_id), video.frames)
    if boxes is None:
        raise not_found("ground truth of video", video_id)
    return _gt_body(video, boxes, None)


@router.delete("/{video_id}/groundtruth", status_code=204, responses=_ERRORS)
def delete_groundtruth(video_id: VideoId, services: ServicesDep) -> Response:
    require_video(services, video_id)
    path = services.data.video_dir(video_id) / "groundtruth.txt"
    if not path.is_file():
        raise not_found("ground truth of video", video_id)
    path.unlink()
    return Response(status_code=204)


def _gt_body(video: VideoRecord, boxes: np.ndarray, fmt: str | None) -> dict[str, Any]:
    finite = np.isfinite(boxes).all(axis=1)
    body: dict[str, Any] = {
        "video_id": video.id,
        "frames": video.frames,
        "frames_with_box": int(finite.sum()),
        "boxes": [
            [float(v) for v in row] if ok else None for row, ok in zip(boxes, finite, strict=True)
        ],
    }
    if fmt is not None:
        body["format"] = fmt
    return body
