"""The segment workflow's API (``/api/videos/{id}/...``): keyframes that re-track only
their neighbouring segments, per-segment method and tracker, re-track jobs, and the review
list. See :mod:`app.annotation.manager`; the merged track is ``GET /api/videos/{id}/track``.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, Path, Query

from app.annotation import manager as m
from app.db import RESUMABLE, SegmentRecord, VideoRecord, WorkflowRecord
from app.deps import Services, ServicesDep
from app.errors import ApiError
from app.routers.runs import resume_run
from app.runs_service import check_params
from app.schemas import (
    AnnotationOut,
    EditOut,
    KeyframeIn,
    KeyframeMove,
    ReviewItemOut,
    ReviewOut,
    SegmentOut,
    SegmentPatch,
    SegmentsOut,
    WorkflowIn,
    WorkflowOut,
)
from app.storage import ID_PATTERN
from app.validation import check_box, check_frame, require_video

router = APIRouter(prefix="/api/videos", tags=["annotation"])

VideoId = Annotated[str, Path(pattern=ID_PATTERN, description="a video id")]
SegmentId = Annotated[str, Path(pattern=ID_PATTERN, description="a segment id")]
Frame = Annotated[int, Path(ge=0, le=10_000_000)]
_ERRORS: dict[int | str, dict[str, Any]] = {
    404: {"description": "no such video, keyframe or segment"},
    409: {"description": "stale expected_revision, or not possible in the current state"},
    422: {"description": "invalid input"},
}


def _workflow_out(wf: WorkflowRecord) -> WorkflowOut:
    return WorkflowOut(
        video_id=wf.video_id,
        tracker=wf.tracker,
        seed=wf.seed,
        weights=wf.weights,
        method=wf.method,
        merge=wf.merge,
        learn_keyframes=wf.learn_keyframes,
        fallback=wf.fallback,
        params=dict(wf.params),
        size=wf.size,
        revision=wf.revision,
    )


def _segment_out(st: m.SegmentState) -> SegmentOut:
    s = st.segment
    return SegmentOut(
        id=s.id,
        start_frame=s.start_frame,
        end_frame=s.end_frame,
        start_box=None if s.start_box is None else list(s.start_box),
        end_box=None if s.end_box is None else list(s.end_box),
        method=s.method,
        tracker=s.tracker,
        state=st.state,  # type: ignore[arg-type]
        forward_run=s.forward_run,
        backward_run=s.backward_run,
        frames_done=st.frames_done,
        frames_total=st.frames_total,
        progress=st.frames_done / st.frames_total if st.frames_total else 1.0,
    )


def _states(
    services: Services, video: VideoRecord, only: list[SegmentRecord] | None = None
) -> list[m.SegmentState]:
    states = m.segment_states(services, video)
    if only is not None:
        ids = {s.id for s in only}
        states = [s for s in states if s.segment.id in ids]
    return states


def _one_out(services: Services, video: VideoRecord, seg: SegmentRecord) -> SegmentOut:
    return _segment_out(_states(services, video, [seg])[0])


def _edit_out(
    services: Services, video: VideoRecord, wf: WorkflowRecord, new: list[SegmentRecord]
) -> EditOut:
    return EditOut(
        video_id=video.id,
        revision=wf.revision,
        keyframes=[AnnotationOut.from_record(a) for a in services.store.list_annotations(video.id)],
        retracked=[_segment_out(s) for s in _states(services, video, new)],
    )


def _require_workflow(services: Services, video: VideoRecord) -> WorkflowRecord:
    wf = m.get_workflow(services, video)
    if wf is None:
        raise ApiError(404, f"video {video.id} is not in the segment workflow yet")
    return wf


def _require_segment(
    services: Services, video_id: str, segment_id: str
) -> tuple[VideoRecord, SegmentRecord]:
    video = require_video(services, video_id)
    return video, m.require_segment(services, video, segment_id)


def _busy(states: list[m.SegmentState]) -> bool:
    return any(s.state in ("queued", "running") for s in states)


# --------------------------------------------------------------------------- workflow


@router.get("/{video_id}/workflow", response_model=WorkflowOut, responses=_ERRORS)
def get_workflow(video_id: VideoId, services: ServicesDep) -> WorkflowOut:
    """The video's workflow settings and revision (404 until it has one)."""
    return _workflow_out(_require_workflow(services, require_video(services, video_id)))


@router.put("/{video_id}/workflow", response_model=WorkflowOut, responses=_ERRORS)
async def put_workflow(video_id: VideoId, body: WorkflowIn, services: ServicesDep) -> WorkflowOut:
    """Put the video in the segment workflow, or change the tracker, seed, weights and
    tracker parameters that new segments use (existing segments keep theirs: ``PATCH
    .../segments/{id}``)."""
    video = require_video(services, video_id)
    params = None if body.params is None else check_params(services, body.params, None)
    with services.annotation.editing(video.id):
        wf = m.ensure_workflow(
            services,
            video,
            body.tracker,
            body.seed,
            body.weights,
            body.method,
            body.merge,
            body.learn_keyframes,
            body.fallback,
            params,
            body.size,
        )
        m.sync(services, video, wf)  # keyframes stored before the workflow existed
    return _workflow_out(wf)


# --------------------------------------------------------------------------- keyframes


@router.get("/{video_id}/keyframes", response_model=list[AnnotationOut], responses=_ERRORS)
def list_keyframes(video_id: VideoId, services: ServicesDep) -> list[AnnotationOut]:
    require_video(services, video_id)
    return [AnnotationOut.from_record(a) for a in services.store.list_annotations(video_id)]


@router.post("/{video_id}/keyframes", status_code=201, response_model=EditOut, responses=_ERRORS)
async def put_keyframe(video_id: VideoId, body: KeyframeIn, services: ServicesDep) -> EditOut:
    """Add a keyframe (or replace the one on that frame; a correction is just that): the
    segments on both sides of it are re-tracked, nothing else changes."""
    video = require_video(services, video_id)
    check_frame(body.frame, video)
    box = check_box(body.box, video)
    wf, new = m.put_keyframe(services, video, body.frame, box, body.expected_revision)
    return _edit_out(services, video, wf, new)


@router.patch("/{video_id}/keyframes/{frame}", response_model=EditOut, responses=_ERRORS)
async def move_keyframe(
    video_id: VideoId, frame: Frame, body: KeyframeMove, services: ServicesDep
) -> EditOut:
    """Move a keyframe to another frame and/or change its box; its segments re-track."""
    video = require_video(services, video_id)
    if body.frame is not None:
        check_frame(body.frame, video)
    box = None if body.box is None else check_box(body.box, video)
    if body.frame is None and box is None:
        raise ApiError(422, "give a new frame, a new box, or both")
    wf, new = m.move_keyframe(services, video, frame, body.frame, box, body.expected_revision)
    return _edit_out(services, video, wf, new)


@router.delete("/{video_id}/keyframes/{frame}", response_model=EditOut, responses=_ERRORS)
async def delete_keyframe(
    video_id: VideoId,
    frame: Frame,
    services: ServicesDep,
    expected_revision: Annotated[int | None, Query(ge=0)] = None,
) -> EditOut:
    """Delete a keyframe: its two segments become one, re-tracked."""
    video = require_video(services, video_id)
    wf, new = m.delete_keyframe(services, video, frame, expected_revision)
    return _edit_out(services, video, wf, new)


# --------------------------------------------------------------------------- segments


@router.get("/{video_id}/segments", response_model=SegmentsOut, responses=_ERRORS)
def list_segments(video_id: VideoId, services: ServicesDep) -> SegmentsOut:
    """The segments (frames between keyframes), their method, tracker, runs and state."""
    video = require_video(services, video_id)
    wf = m.get_workflow(services, video)
    states = _states(services, video)
    return SegmentsOut(
        video_id=video.id,
        workflow=wf is not None,
        revision=0 if wf is None else wf.revision,
        busy=_busy(states),
        segments=[_segment_out(s) for s in states],
    )


@router.patch("/{video_id}/segments/{segment_id}", response_model=SegmentOut, responses=_ERRORS)
async def patch_segment(
    video_id: VideoId, segment_id: SegmentId, body: SegmentPatch, services: ServicesDep
) -> SegmentOut:
    """Set a segment's method (``track`` | ``interpolate``) or tracker: it is made afresh
    (a new id, new runs)."""
    video = require_video(services, video_id)
    with services.annotation.editing(video.id):
        wf = _require_workflow(services, video)
        fresh = m.set_segment(services, video, wf, segment_id, body.method, body.tracker)
    return _one_out(services, video, fresh)


@router.post("/{video_id}/segments/resume", response_model=SegmentsOut, responses=_ERRORS)
async def resume_segments(video_id: VideoId, services: ServicesDep) -> SegmentsOut:
    """Resume every pass of the video's segments that a restart interrupted or a cancel
    stopped (each from its last traced frame, see :mod:`app.jobs`)."""
    video = require_video(services, video_id)
    await _resume(services, m.segment_states(services, video))
    return list_segments(video_id, services)


@router.post(
    "/{video_id}/segments/{segment_id}/{action}", response_model=SegmentOut, responses=_ERRORS
)
async def segment_action(
    video_id: VideoId,
    segment_id: SegmentId,
    action: Annotated[Literal["cancel", "resume"], Path()],
    services: ServicesDep,
) -> SegmentOut:
    """``cancel``: stop the segment's queued or running passes; ``resume``: continue the
    ones a cancel stopped or a restart interrupted (each from its last traced frame)."""
    video, seg = _require_segment(services, video_id, segment_id)
    if action == "cancel":
        for run_id in (seg.forward_run, seg.backward_run):
            if run_id is not None:
                services.runs.request_stop(run_id, "cancel")
    else:
        await _resume(services, _states(services, video, [seg]))
    return _one_out(services, video, seg)


async def _resume(services: Services, states: list[m.SegmentState]) -> None:
    for st in states:
        for run in st.runs:
            if m.pass_done(st.segment, run):
                continue  # it traced the segment's frames (a run taken over from a longer one)
            if run.status in RESUMABLE and not services.runs.active(run.id):
                await resume_run(run.id, services)


# --------------------------------------------------------------------------- review


@router.get("/{video_id}/review", response_model=ReviewOut, responses=_ERRORS)
def get_review(
    video_id: VideoId,
    services: ServicesDep,
    limit: Annotated[int, Query(ge=1, le=10_000)] = 100,
) -> ReviewOut:
    """Frames to check, most suspicious first: low confidence, re-detection,
    forward/backward disagreement, box jumps (one item per stretch of flagged frames; see
    :mod:`app.annotation.review`)."""
    video = require_video(services, video_id)
    wf = _require_workflow(services, video)
    items = m.review(services, video)[:limit]
    return ReviewOut(
        video_id=video.id,
        revision=wf.revision,
        busy=_busy(m.segment_states(services, video)),
        items=[
            ReviewItemOut(
                frame=i.frame,
                score=i.score,
                reasons=list(i.reasons),
                first=i.first,
                last=i.last,
                box=list(i.box),
                source=i.source,
            )
            for i in items
        ],
    )


@router.post(
    "/{video_id}/review/{frame}/accept", status_code=201, response_model=EditOut, responses=_ERRORS
)
async def accept_frame(
    video_id: VideoId,
    frame: Frame,
    services: ServicesDep,
    expected_revision: Annotated[int | None, Query(ge=0)] = None,
) -> EditOut:
    """The frame's current box is right: it becomes a keyframe (its segments re-track from
    it, so the tracker is anchored there too)."""
    video = require_video(services, video_id)
    check_frame(frame, video)
    _require_workflow(services, video)
    entry = m.merged(services, video).boxes.get(frame)
    if entry is None:
        raise ApiError(409, f"frame {frame} has no box yet to accept")
    wf, new = m.put_keyframe(services, video, frame, entry.box, expected_revision)
    return _edit_out(services, video, wf, new)
