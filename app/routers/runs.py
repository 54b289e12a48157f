"""``/api/runs``: start, watch (progress, SSE events), stop, resume, correct, download."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Header, Path, Query, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import StreamingResponse

from app import groundtruth
from app.db import LEARN_KEYFRAMES, RESUMABLE, RunRecord
from app.deps import Services, ServicesDep
from app.errors import ApiError
from app.events import EventLog, history, stream
from app.runs_service import check_params, check_weights, correct, queue_run, start_run
from app.schemas import (
    AnnotationIn,
    BoxesOut,
    GroundTruthScores,
    RerunIn,
    RunCreate,
    RunOut,
)
from app.storage import ID_PATTERN
from app.tracks import otb_text, read_run_trace, traced_boxes
from app.validation import require_run, require_video

router = APIRouter(prefix="/api/runs", tags=["runs"])

RunId = Annotated[str, Path(pattern=ID_PATTERN, description="a run id")]
_ERRORS: dict[int | str, dict[str, Any]] = {
    404: {"description": "no such run"},
    422: {"description": "invalid input"},
}
_CONFLICT: dict[int | str, dict[str, Any]] = {
    409: {"description": "not possible in the run's current state"}
}


@router.post("", status_code=201, response_model=RunOut, responses=_ERRORS)
async def create_run(body: RunCreate, services: ServicesDep) -> RunOut:
    """Queue a tracking run on a video, initialised with ``box`` on ``start_frame``."""
    run = start_run(
        services,
        body.video_id,
        body.box,
        body.start_frame,
        body.mode,
        body.seed,
        body.weights,
        body.max_frames,
        body.tracker,
        body.direction,
        LEARN_KEYFRAMES if body.learn_keyframes is None else body.learn_keyframes,
        body.params,
    )
    return _out(services, run)


def _out(services: Services, run: RunRecord) -> RunOut:
    return RunOut.from_record(run, services.store.get_run_options(run.id))


@router.get("", response_model=list[RunOut])
def list_runs(
    services: ServicesDep,
    video_id: Annotated[str | None, Query(pattern=ID_PATTERN)] = None,
    status: Annotated[
        Literal["queued", "running", "done", "failed", "cancelled", "interrupted"] | None,
        Query(),
    ] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 200,
) -> list[RunOut]:
    """Runs, newest first."""
    runs = services.store.list_runs(video_id=video_id, status=status, limit=limit)
    return [_out(services, r) for r in runs]


@router.get("/{run_id}", response_model=RunOut, responses=_ERRORS)
def get_run(run_id: RunId, services: ServicesDep) -> RunOut:
    """The run; with ``scores`` against the video's ground truth when it has one."""
    run = require_run(services, run_id)
    out = _out(services, run)
    out.scores = _scores(services, run)
    return out


def _scores(services: Services, run: RunRecord) -> GroundTruthScores | None:
    video = services.store.get_video(run.video_id)
    if video is None or video.state != "ready":
        return None
    gt = groundtruth.load(services.data.video_dir(video.id), video.frames)
    if gt is None:
        return None
    scores = groundtruth.run_scores(traced_boxes(services.data.trace_path(run.id)), gt)
    return None if scores is None else GroundTruthScores(**vars(scores))


@router.delete("/{run_id}", status_code=204, responses=_ERRORS)
def delete_run(run_id: RunId, services: ServicesDep) -> Response:
    """Delete a run and its files (a running one is stopped first)."""
    require_run(services, run_id)
    services.runs.request_stop(run_id, "deleted")
    services.hub.retire(run_id)
    services.store.delete_run(run_id)
    services.data.remove_run(run_id)
    return Response(status_code=204)


@router.post("/{run_id}/cancel", response_model=RunOut, responses={**_ERRORS, **_CONFLICT})
async def cancel_run(run_id: RunId, services: ServicesDep) -> RunOut:
    """Stop a queued run now, or a running one at its next frame boundary (poll for
    ``cancelled``). Cancelling a stopped run changes nothing."""
    run = require_run(services, run_id)
    if run.status in ("done", "failed"):
        raise ApiError(409, f"run {run_id} has already finished ({run.status})")
    stopped = services.runs.request_stop(run_id, "cancel")
    return _out(services, stopped or require_run(services, run_id))


@router.post("/{run_id}/resume", response_model=RunOut, responses={**_ERRORS, **_CONFLICT})
async def resume_run(run_id: RunId, services: ServicesDep) -> RunOut:
    """Continue an ``interrupted`` or ``cancelled`` run under the same id, from the last
    frame in its trace, with the tracker re-initialised there on the box it had (see
    :mod:`app.jobs`)."""
    run = require_run(services, run_id)
    if run.status not in RESUMABLE or services.runs.active(run_id):
        raise ApiError(409, f"only {' or '.join(RESUMABLE)} runs resume; this one is {run.status}")
    header, frames = await run_in_threadpool(read_run_trace, services.data.trace_path(run_id))
    resume_from = frames[-1].index if header is not None and frames else None
    before = frames[:-1] if resume_from is not None else []  # trace order: either direction
    resumed = services.store.update_run(
        run_id,
        status="queued",
        error=None,
        finished_at=None,
        frames_done=len(before),
        resumed_at=(*run.resumed_at, resume_from) if resume_from is not None else run.resumed_at,
    )
    assert resumed is not None
    services.hub.open(run_id, history(before, resumed))
    services.runs.submit(run_id, resume_from)
    return _out(services, resumed)


@router.post("/{run_id}/rerun", status_code=201, response_model=RunOut, responses=_ERRORS)
async def rerun(run_id: RunId, services: ServicesDep, body: RerunIn | None = None) -> RunOut:
    """A new run with the same video, start frame, box, mode, seed, weights, tracker,
    direction, learnt keyframes, rejected boxes and parameter overrides; a body's
    ``params`` replace the overrides (``{}``: the server's defaults)."""
    run = require_run(services, run_id)
    video = require_video(services, run.video_id)
    options = services.store.get_run_options(run.id)
    tracker = None if options is None else options.tracker
    if body is not None and body.params is not None:
        params = check_params(services, body.params, tracker)
    else:
        params = () if options is None else options.params
    new = queue_run(
        services,
        video,
        run.start_frame,
        run.box,
        run.mode,
        run.seed,
        check_weights(services, run.weights),
        run.frames_total,
        parent_id=run.id,
        tracker=tracker,
        direction="forward" if options is None else options.direction,
        learn_keyframes=0 if options is None else options.learn_keyframes,
        keyframes=() if options is None else options.keyframes,  # the same ones
        rejected=() if options is None else options.rejected,
        params=params,
    )
    return _out(services, new)


@router.post("/{run_id}/correct", status_code=201, response_model=RunOut, responses=_ERRORS)
async def correct_run(run_id: RunId, body: AnnotationIn, services: ServicesDep) -> RunOut:
    """Store ``box`` as a user keyframe on ``frame`` and start a new run there (same mode,
    seed, weights), re-initialised on that box. It tracks to the end of the corrected run's
    range, or to the end of the video when the frame lies past it."""
    return _out(services, correct(services, run_id, body.frame, body.box))


@router.get(
    "/{run_id}/boxes",
    response_model=BoxesOut,
    responses={200: {"content": {"text/plain": {}}}, **_ERRORS},
)
def get_boxes(
    services: ServicesDep,
    run_id: RunId,
    format: Annotated[Literal["json", "otb"], Query()] = "json",
) -> Response:
    """The boxes traced so far, from ``start_frame`` on: JSON (0-based ``[x, y, w, h]``) or
    OTB text (1-based ``x,y,w,h`` lines, a download)."""
    run = require_run(services, run_id)
    traced = traced_boxes(services.data.trace_path(run_id))
    boxes = [list(traced[i]) for i in sorted(traced)]
    if format == "otb":
        return Response(
            otb_text(boxes, services.data.tmp),
            media_type="text/plain; charset=utf-8",
            headers={"Content-Disposition": f'attachment; filename="{run_id}_boxes.txt"'},
        )
    body = BoxesOut(run_id=run_id, start_frame=run.start_frame, boxes=boxes)
    return Response(body.model_dump_json(), media_type="application/json")


def _complete_lines(path: str, size: int) -> Iterator[bytes]:
    """The file's first ``size`` bytes up to the last newline: a live trace grows while it
    is read, and a reader must never see half a line."""
    with open(path, "rb") as fh:
        left = size
        pending = b""
        while left > 0:
            chunk = fh.read(min(left, 1 << 16))
            if not chunk:
                break
            left -= len(chunk)
            pending += chunk
            cut = pending.rfind(b"\n") + 1
            if cut:
                yield pending[:cut]
                pending = pending[cut:]


@router.get(
    "/{run_id}/trace",
    response_class=StreamingResponse,
    responses={200: {"content": {"application/x-ndjson": {}}}, **_ERRORS},
)
def get_trace(run_id: RunId, services: ServicesDep) -> StreamingResponse:
    """The run's trace as JSON lines (a header line, then one line per frame; see
    ``tracker_core.trace``), as far as it has been written."""
    require_run(services, run_id)
    path = services.data.trace_path(run_id)
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise ApiError(404, f"run {run_id} has no trace yet") from None
    return StreamingResponse(
        _complete_lines(str(path), size),
        media_type="application/x-ndjson",
        headers={"Content-Disposition": f'attachment; filename="{run_id}_trace.jsonl"'},
    )


@router.get(
    "/{run_id}/events",
    response_class=StreamingResponse,
    responses={
        200: {"content": {"text/event-stream": {}}},
        204: {"description": "the run has ended and the client has every event"},
        **_ERRORS,
    },
)
async def run_events(
    services: ServicesDep,
    run_id: RunId,
    last_event_id: Annotated[
        int | None, Query(ge=0, description="resume after this id (or the Last-Event-ID header)")
    ] = None,
    last_event_header: Annotated[str | None, Header(alias="Last-Event-ID")] = None,
) -> Response:
    """Server-Sent Events: ``frame``, ``update``, ``failure``, then one of ``done``,
    ``error``, ``cancelled``, ``interrupted``. Every event has an ``id`` (its position in the
    run's history); the full history is replayed to late subscribers, and a reconnecting
    client resumes after ``Last-Event-ID``."""
    require_run(services, run_id)
    log: EventLog | None = services.hub.get(run_id)
    if log is None:
        # Not live: the run has ended (or was interrupted before this process started).
        _, frames = await run_in_threadpool(read_run_trace, services.data.trace_path(run_id))
        log = history(frames, require_run(services, run_id))
        services.hub.keep(run_id, log)
    after = last_event_id
    if after is None and last_event_header is not None:
        after = int(last_event_header) if last_event_header.strip().isdigit() else 0
    after = after or 0
    if log.closed and after >= len(log.events):
        return Response(status_code=204)  # tells EventSource to stop reconnecting
    return StreamingResponse(
        stream(log, after, services.settings.heartbeat_seconds, services.hub.stopping),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
    )
