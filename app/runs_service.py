"""Queueing tracking runs: the service the runs router, the segment workflow
(:mod:`app.annotation.manager`) and the viser debugger share. Call on the event loop;
bad input raises :class:`~app.errors.ApiError`."""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from typing import Literal

from app.annotation.merge import iou
from app.db import (
    LEARN_KEYFRAMES,
    MAX_PARAM_MAGNITUDE,
    MAX_PARAMS,
    XYWH,
    AnnotationRecord,
    Direction,
    RunOptions,
    RunRecord,
    Tracker,
    VideoRecord,
)
from app.deps import Services
from app.errors import ApiError
from app.storage import new_id
from app.tracks import traced_boxes
from app.validation import check_box, check_frame, require_run, require_video
from tracker_core.models import RANDOM_WEIGHTS
from tracker_core.params import FIXED_FIELDS, ParamValue, TrackerParams, with_changes

#: Runs that may wait in the queue at once (more: 429).
MAX_QUEUED = 100
#: A keyframe rejects the box the track showed on its frame when the two overlap by at most
#: this (the tracker's own negatives' IoU, ``TrackerParams.negative_iou``): a box that
#: overlaps more was near the target, not on something else.
REJECT_IOU = 0.3
Params = tuple[tuple[str, ParamValue], ...]


def check_weights(services: Services, name: str | None) -> str:
    if name is None or name == "default":
        return "default"
    if name in RANDOM_WEIGHTS:  # no offline training ("random-vggm": on another trunk)
        return name
    if services.data.weights_path(name) is None:
        raise ApiError(422, f"unknown weights {name!r}: put checkpoints in DATA/weights")
    return name


def check_params(
    services: Services, params: Mapping[str, object] | None, tracker: Tracker | None
) -> Params:
    """A run's ``TrackerParams`` overrides, checked against the server's defaults
    (``Settings.tracker_params``), sorted by name; 422 naming the field otherwise. The
    mode comes from the run, and CSRT takes none."""
    if not params:
        return ()
    if tracker == "csrt":
        raise ApiError(422, "params: CSRT takes no TIMR parameters")
    if len(params) > MAX_PARAMS:
        raise ApiError(422, f"params: at most {MAX_PARAMS} overrides")
    for key, value in params.items():
        number = isinstance(value, int | float) and not isinstance(value, bool)
        if number and abs(value) > MAX_PARAM_MAGNITUDE:  # type: ignore[arg-type]
            raise ApiError(422, f"params: {key}={value} is beyond +-{MAX_PARAM_MAGNITUDE}")
    base = services.settings.tracker_params or TrackerParams()
    try:
        checked = with_changes(base, params, FIXED_FIELDS)
    except ValueError as e:
        raise ApiError(422, f"params: {e}") from None
    return tuple(sorted((k, getattr(checked, k)) for k in params))


def queue_run(
    services: Services,
    video: VideoRecord,
    start_frame: int,
    box: tuple[float, float, float, float],
    mode: Literal["mt", "st"],
    seed: int,
    weights: str,
    frames_total: int,
    parent_id: str | None = None,
    tracker: Tracker | None = None,
    direction: Direction = "forward",
    learn_keyframes: int = LEARN_KEYFRAMES,
    keyframes: tuple[tuple[int, XYWH], ...] | None = None,
    rejected: tuple[tuple[int, XYWH], ...] | None = None,
    params: Params = (),
) -> RunRecord:
    """Insert a queued run and hand it to the workers (on the event loop). ``tracker``
    (None: TIMR in ``mode``), ``direction``, the keyframes a TIMR run learns from
    (``keyframes``, or :func:`nearest_keyframes` up to ``learn_keyframes``), the boxes
    the keyframes on those frames and its start frame rejected (``rejected``, or those
    stored with the annotations now) and its parameter overrides (``params``, checked by
    :func:`check_params`) go to the run's options row."""
    if services.store.count_runs("queued") >= MAX_QUEUED:
        raise ApiError(429, f"{MAX_QUEUED} runs are already queued; wait or cancel some")
    run = RunRecord(
        id=new_id(),
        video_id=video.id,
        status="queued",
        mode=mode,
        seed=seed,
        weights=weights,
        start_frame=start_frame,
        box=box,
        frames_total=frames_total,
        frames_done=0,
        last_frame=None,
        fps=None,
        error=None,
        parent_id=parent_id,
        resumed_at=(),
        created_at=time.time(),
        started_at=None,
        finished_at=None,
    )
    services.store.add_run(run)
    default: Tracker = "timr-st" if mode == "st" else "timr-mt"
    tracker = tracker or default
    keys: tuple[tuple[int, XYWH], ...] = ()
    negatives: tuple[tuple[int, XYWH], ...] = ()
    if tracker != "csrt":  # the peers ignore both
        annotations = services.store.list_annotations(video.id)
        keys = (
            keyframes
            if keyframes is not None
            else nearest_keyframes(annotations, start_frame, learn_keyframes)
        )
        frames = {start_frame, *(f for f, _ in keys)}
        negatives = (
            rejected
            if rejected is not None
            else tuple(
                (a.frame, a.rejected)
                for a in annotations
                if a.rejected is not None and a.frame in frames
            )
        )
    services.store.put_run_options(
        RunOptions(run.id, tracker, direction, learn_keyframes, keys, negatives, params)
    )
    services.hub.open(run.id)
    services.runs.submit(run.id)
    return run


def rejected_box(shown: XYWH | None, box: XYWH, previous: AnnotationRecord | None) -> XYWH | None:
    """What a keyframe ``box`` rejects on its frame: the box the track ``shown`` there when
    the two overlap by at most :data:`REJECT_IOU`, else what the keyframe it replaces
    (``previous``) rejected, if that is still apart from ``box``; else None."""
    for candidate in (shown, None if previous is None else previous.rejected):
        if candidate is not None and iou(candidate, box) <= REJECT_IOU:
            return candidate
    return None


def nearest_keyframes(
    annotations: Sequence[AnnotationRecord], start_frame: int, limit: int
) -> tuple[tuple[int, XYWH], ...]:
    """The ``limit`` user keyframes nearest to ``start_frame`` (not on it: the run starts
    there), nearest first, the earlier one first at equal distance: what a TIMR run learns
    from besides its start (``TIMRTracker.learn_keyframes``)."""
    others = sorted(
        (a for a in annotations if a.frame != start_frame),
        key=lambda a: (abs(a.frame - start_frame), a.frame),
    )
    return tuple((a.frame, a.box) for a in others[: max(0, limit)])


def start_run(
    services: Services,
    video_id: str,
    box: Sequence[float],
    start_frame: int = 0,
    mode: Literal["mt", "st"] = "mt",
    seed: int = 0,
    weights: str | None = None,
    max_frames: int | None = None,
    tracker: Tracker | None = None,
    direction: Direction = "forward",
    learn_keyframes: int = LEARN_KEYFRAMES,
    params: Mapping[str, object] | None = None,
) -> RunRecord:
    """Validate and queue a run (``POST /api/runs``; the viser debugger calls it too).
    Call on the event loop; raises :class:`ApiError` for bad input. A ``timr-*`` tracker
    sets the mode; a backward run tracks from ``start_frame`` down to frame 0; ``params``
    overrides the server's tracker parameters for this run (and its corrections)."""
    video = require_video(services, video_id)
    check_frame(start_frame, video, "start_frame")
    checked = check_box(box, video)
    overrides = check_params(services, params, tracker)
    if tracker in ("timr-mt", "timr-st"):
        mode = "mt" if tracker == "timr-mt" else "st"
    total = video.frames - start_frame if direction == "forward" else start_frame + 1
    if max_frames is not None:
        total = min(total, max_frames)
    weights = check_weights(services, weights)
    return queue_run(
        services,
        video,
        start_frame,
        checked,
        mode,
        seed,
        weights,
        total,
        None,
        tracker,
        direction,
        learn_keyframes,
        params=overrides,
    )


def correct(services: Services, run_id: str, frame: int, box: Sequence[float]) -> RunRecord:
    """The correction workflow (``POST /api/runs/{id}/correct``; the viser debugger calls it
    too): keyframe ``box`` on ``frame``, then a new run from there. On the event loop."""
    run = require_run(services, run_id)
    video = require_video(services, run.video_id)
    check_frame(frame, video)
    checked = check_box(box, video)
    weights = check_weights(services, run.weights)
    previous = services.store.get_annotation(video.id, frame)
    shown = traced_boxes(services.data.trace_path(run.id)).get(frame)
    rejected = rejected_box(shown, checked, previous)
    keyframe = AnnotationRecord(video.id, frame, checked, time.time(), rejected)
    services.store.put_annotation(keyframe)
    options = services.store.get_run_options(run.id)
    tracker = None if options is None else options.tracker
    learn = LEARN_KEYFRAMES if options is None else options.learn_keyframes
    params = () if options is None else options.params
    direction: Direction
    if options is not None and options.direction == "backward":
        direction = "backward"
        end = run.start_frame - run.frames_total  # one before its last frame
        total = frame - end if frame > end else frame + 1
    else:
        direction = "forward"
        total = (run.end_frame if frame < run.end_frame else video.frames) - frame
    return queue_run(
        services,
        video,
        frame,
        checked,
        run.mode,
        run.seed,
        weights,
        total,
        run.id,
        tracker,
        direction,
        learn,
        params=params,
    )
