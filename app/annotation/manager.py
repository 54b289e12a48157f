"""Keyframes, segments and their re-track jobs, kept in step (the state lives in SQLite:
:class:`app.db.SegmentRecord`, :class:`app.db.WorkflowRecord`; keyframes are the
``annotations`` table).

A video enters the workflow with its first keyframe through ``/api/videos/{id}/keyframes``
(or ``PUT .../workflow``). After every keyframe edit :func:`sync` derives the segments the
keyframes imply (the head before the first keyframe, one between each pair, the tail after
the last) and compares them with the stored ones: a stored segment whose two bounding
keyframes (frame and box) are unchanged stays as it is, with its runs and boxes; every
other one is replaced by a new segment whose runs are queued (forward from its first
keyframe over its frames, backward from its last one), and the runs of the replaced one are
stopped and deleted. So an edit re-tracks only the segments next to it and no frame
elsewhere changes. A new segment inherits the method and tracker of the replaced segment
that covered its middle (a segment set to ``interpolate`` stays interpolated when split).

A pass is not run twice: when a replaced segment's forward pass went through the new
segment's first keyframe with exactly its box (it started there, or it tracked that box
there: the annotator accepted it) with the same tracker, seed, weights and parameter
overrides, and has already traced every frame of the new segment, the new segment takes
that run over instead of queueing another (likewise a backward pass through its last
keyframe). A keyframe that splits a segment so queues one pass per side, not two
(accepting a pass's own box: one in all), and the boxes the annotator already saw come
from the same run. A taken-over run that is still going past the segment is stopped
(``cancelled``, its frames kept); a pass counts as done once it has traced the segment's
frames, whatever its status.

Passes are ordinary runs (``app.jobs``: cancellable, resumable, SSE), with a
:class:`app.db.RunOptions` row naming the tracker and the direction.

Edits of one video are serialised by a per-video lock (and happen on the event loop), and
each bumps the workflow's ``revision``; a client that sends ``expected_revision`` gets 409
when somebody else edited in between, instead of silently overwriting.
"""

from __future__ import annotations

import time
from collections.abc import Collection
from dataclasses import dataclass, replace
from typing import Literal

from app.annotation.merge import (
    XYWH,
    MergedBox,
    PassBox,
    bridge_untrusted,
    hold,
    interpolate,
    keyframe_sizes,
    merge_passes,
)
from app.annotation.review import ReviewItem, review_list
from app.annotation.state import AnnotationManager  # noqa: F401  (re-exported)
from app.db import (
    AnnotationRecord,
    BoxSize,
    MergeRule,
    RunRecord,
    SegmentRecord,
    Tracker,
    VideoRecord,
    WorkflowRecord,
)
from app.deps import Services
from app.errors import ApiError
from app.runs_service import Params, check_weights, queue_run, rejected_box
from app.storage import new_id
from app.tracks import TrackEntry, merge_track
from tracker_core.params import TrackerParams

Method = Literal["track", "interpolate"]


@dataclass(frozen=True, slots=True)
class SegmentState:
    segment: SegmentRecord
    state: str  # queued | running | done | failed | cancelled | interrupted | interpolated
    frames_done: int
    frames_total: int
    runs: tuple[RunRecord, ...]


# --------------------------------------------------------------------------- workflow


def get_workflow(services: Services, video: VideoRecord) -> WorkflowRecord | None:
    return services.store.get_workflow(video.id)


def ensure_workflow(
    services: Services,
    video: VideoRecord,
    tracker: Tracker | None = None,
    seed: int | None = None,
    weights: str | None = None,
    method: Method | None = None,
    merge: MergeRule | None = None,
    learn_keyframes: int | None = None,
    fallback: bool | None = None,
    params: Params | None = None,
    size: BoxSize | None = None,
) -> WorkflowRecord:
    """The video's workflow row, created (TIMR MT, seed 0, default weights, ``track``) or
    updated; ``params``: already checked (``app.runs_service.check_params``)."""
    wf = services.store.get_workflow(video.id)
    if wf is None:
        wf = WorkflowRecord(video.id, "timr-mt", 0, "default", 0, time.time())
    changed = replace(
        wf,
        tracker=tracker or wf.tracker,
        seed=wf.seed if seed is None else seed,
        weights=wf.weights if weights is None else check_weights(services, weights),
        method=method or wf.method,
        merge=merge or wf.merge,
        learn_keyframes=wf.learn_keyframes if learn_keyframes is None else learn_keyframes,
        fallback=wf.fallback if fallback is None else fallback,
        params=wf.params if params is None else params,
        size=size or wf.size,
    )
    if changed != wf or services.store.get_workflow(video.id) is None:
        services.store.put_workflow(changed)
    return changed


def _bump(services: Services, wf: WorkflowRecord) -> WorkflowRecord:
    new = replace(wf, revision=wf.revision + 1)
    services.store.put_workflow(new)
    return new


def check_revision(wf: WorkflowRecord, expected: int | None) -> None:
    if expected is not None and expected != wf.revision:
        raise ApiError(
            409,
            f"the video's keyframes changed (revision {wf.revision}, you expected {expected}): "
            "reload and try again",
        )


# --------------------------------------------------------------------------- segments


def wanted_segments(
    keyframes: list[AnnotationRecord], n_frames: int
) -> list[tuple[int, int, XYWH | None, XYWH | None]]:
    """(start, end, start_box, end_box) of the segments the keyframes imply; segments with
    no frame between their bounds are left out."""
    keys = sorted((k for k in keyframes if 0 <= k.frame < n_frames), key=lambda k: k.frame)
    if not keys:
        return []
    bounds: list[tuple[int, XYWH | None]] = [(-1, None)]
    bounds += [(k.frame, k.box) for k in keys]
    bounds.append((n_frames, None))
    out = []
    for (a, box_a), (b, box_b) in zip(bounds, bounds[1:], strict=False):
        if b - a > 1:
            out.append((a, b, box_a, box_b))
    return out


def sync(services: Services, video: VideoRecord, wf: WorkflowRecord) -> list[SegmentRecord]:
    """Bring the stored segments in line with the keyframes (see the module doc); returns
    the new segments (their runs queued or taken over). Call on the event loop, inside
    ``editing``."""
    stored = services.store.list_segments(video.id)
    keyframes = services.store.list_annotations(video.id)
    wanted = wanted_segments(keyframes, video.frames)
    index = {(s.start_frame, s.end_frame, s.start_box, s.end_box): s for s in stored}
    keep = {k: index[k] for k in wanted if k in index}
    kept_ids = {s.id for s in keep.values()}
    gone = [s for s in stored if s.id not in kept_ids]
    taken: set[str] = set()  # runs of replaced segments that new ones take over
    new: list[SegmentRecord] = []
    for a, b, box_a, box_b in wanted:
        if (a, b, box_a, box_b) in keep:
            continue
        mid = (a + b) / 2
        parent = next((s for s in gone if s.start_frame < mid < s.end_frame), None)
        method: Method = parent.method if parent is not None else wf.method
        tracker: Tracker = parent.tracker if parent is not None else wf.tracker
        seg = SegmentRecord(
            new_id(), video.id, a, b, box_a, box_b, method, tracker, None, None, time.time()
        )
        reuse = _reusable(services, wf, seg, gone)
        taken |= {r for r in reuse if r is not None}
        new.append(_queue_passes(services, video, wf, seg, reuse))
    services.store.replace_segments(video.id, [s.id for s in gone], new)
    now = new + list(keep.values())
    in_use = _runs_of(now)
    for run_id in taken:  # stop a taken-over run once no segment needs its next frames
        run = services.store.get_run(run_id)
        if run is None or not services.runs.active(run_id):
            continue
        users = [s for s in now if run_id in (s.forward_run, s.backward_run)]
        if all(pass_done(s, run) for s in users):
            services.runs.request_stop(run_id, "cancel")
    for s in gone:
        _drop_runs(services, s, keep=in_use)
    return new


def pass_frames(seg: SegmentRecord, run: RunRecord) -> tuple[int, int]:
    """(done, needed) of one pass of ``seg``: the forward pass traces ``a .. b-1``, the
    backward one ``b .. a+1`` (``b - a`` frames); a run taken over from a longer segment
    may have started before them (its earlier frames do not count)."""
    need = seg.end_frame - seg.start_frame
    if run.id == seg.forward_run:
        before = seg.start_frame - run.start_frame
    else:
        before = run.start_frame - seg.end_frame
    return min(need, max(0, run.frames_done - before)), need


def pass_done(seg: SegmentRecord, run: RunRecord) -> bool:
    done, need = pass_frames(seg, run)
    return done >= need


def _reusable(
    services: Services, wf: WorkflowRecord, seg: SegmentRecord, gone: list[SegmentRecord]
) -> tuple[str | None, str | None]:
    """Runs of the replaced segments ``gone`` that can be ``seg``'s passes (see the module
    doc): (forward, backward), None where there is none."""
    if seg.method != "track":
        return None, None
    weights = check_weights(services, wf.weights)

    def covering(run_id: str | None, direction: str, at: int, box: XYWH) -> str | None:
        """``run_id`` if it went through frame ``at`` with ``box`` and traced seg's frames
        (or is still going and will)."""
        run = None if run_id is None else services.store.get_run(run_id)
        if run is None or run.seed != wf.seed or run.weights != weights:
            return None
        options = services.store.get_run_options(run.id)
        if options is None or options.tracker != seg.tracker or options.direction != direction:
            return None
        if options.params != _pass_params(wf, seg):
            return None
        if run.start_frame != at or run.box != box:
            there = services.annotation.passes(services.data, run.id).get(at)
            if there is None or there.box != box:
                return None
        as_pass = replace(
            seg,
            forward_run=run.id if direction == "forward" else None,
            backward_run=run.id if direction == "backward" else None,
        )
        if pass_done(as_pass, run):
            return run.id
        # still going: only if it ends where seg does (else it would track on past seg)
        if direction == "forward":
            ends = run.start_frame + run.frames_total == seg.end_frame
        else:
            ends = run.start_frame - run.frames_total == seg.start_frame
        return run.id if ends and services.runs.active(run.id) else None

    a, b = seg.start_frame, seg.end_frame
    fwd = bwd = None
    for old in gone:
        if old.method != "track" or old.tracker != seg.tracker:
            continue
        if fwd is None and seg.start_box is not None and old.start_frame <= a < old.end_frame:
            fwd = covering(old.forward_run, "forward", a, seg.start_box)
        if bwd is None and seg.end_box is not None and old.start_frame < b <= old.end_frame:
            bwd = covering(old.backward_run, "backward", b, seg.end_box)
    return fwd, bwd


def _queue_passes(
    services: Services,
    video: VideoRecord,
    wf: WorkflowRecord,
    seg: SegmentRecord,
    reuse: tuple[str | None, str | None] = (None, None),
) -> SegmentRecord:
    """The segment with its forward and backward runs queued (none when interpolated);
    ``reuse``: (forward, backward) runs to take over instead of queueing new ones."""
    if seg.method != "track":
        return replace(seg, forward_run=None, backward_run=None)
    a, b = seg.start_frame, seg.end_frame
    mode: Literal["mt", "st"] = "st" if seg.tracker == "timr-st" else "mt"
    params = _pass_params(wf, seg)
    weights = check_weights(services, wf.weights)
    fwd, bwd = reuse
    if seg.start_box is not None and fwd is None:  # forward over a .. b-1 (a: the init)
        fwd = queue_run(
            services,
            video,
            a,
            seg.start_box,
            mode,
            wf.seed,
            weights,
            b - a,
            None,
            seg.tracker,
            "forward",
            wf.learn_keyframes,
            params=params,
        ).id
    if seg.end_box is not None and bwd is None:  # backward over b .. a+1
        bwd = queue_run(
            services,
            video,
            b,
            seg.end_box,
            mode,
            wf.seed,
            weights,
            b - a,
            None,
            seg.tracker,
            "backward",
            wf.learn_keyframes,
            params=params,
        ).id
    return replace(seg, forward_run=fwd, backward_run=bwd)


def _pass_params(wf: WorkflowRecord, seg: SegmentRecord) -> Params:
    """The parameter overrides of the segment's passes: the workflow's, for TIMR."""
    return () if seg.tracker == "csrt" else wf.params


def _runs_of(segments: list[SegmentRecord]) -> set[str]:
    """The ids of the segments' passes."""
    return {r for s in segments for r in (s.forward_run, s.backward_run) if r is not None}


def _drop_runs(services: Services, seg: SegmentRecord, keep: Collection[str] = ()) -> None:
    for run_id in (seg.forward_run, seg.backward_run):
        if run_id is None or run_id in keep:
            continue
        services.runs.request_stop(run_id, "deleted")
        services.hub.retire(run_id)
        services.store.delete_run(run_id)
        services.data.remove_run(run_id)
        services.annotation.forget(run_id)


def set_segment(
    services: Services,
    video: VideoRecord,
    wf: WorkflowRecord,
    segment_id: str,
    method: Method | None,
    tracker: Tracker | None,
) -> SegmentRecord:
    """Change a segment's method or tracker: it is re-tracked (or interpolated) afresh."""
    seg = require_segment(services, video, segment_id)
    changed = replace(seg, method=method or seg.method, tracker=tracker or seg.tracker)
    fresh = _queue_passes(
        services, video, wf, replace(changed, id=new_id(), created_at=time.time())
    )
    services.store.replace_segments(video.id, [seg.id], [fresh])
    others = services.store.list_segments(video.id)  # a run may be shared with a neighbour
    _drop_runs(services, seg, keep=_runs_of(others))
    return fresh


def require_segment(services: Services, video: VideoRecord, segment_id: str) -> SegmentRecord:
    for s in services.store.list_segments(video.id):
        if s.id == segment_id:
            return s
    raise ApiError(404, f"no segment {segment_id} in video {video.id}")


def segment_states(services: Services, video: VideoRecord) -> list[SegmentState]:
    out = []
    for seg in services.store.list_segments(video.id):
        runs = tuple(
            r
            for r in (
                services.store.get_run(rid)
                for rid in (seg.forward_run, seg.backward_run)
                if rid is not None
            )
            if r is not None
        )
        # A pass needs the segment's frames (a run taken over from a longer segment has
        # more); one that traced them is done, whatever its status.
        counts = [pass_frames(seg, r) for r in runs]
        done = sum(d for d, _ in counts)
        total = sum(n for _, n in counts)
        if seg.method == "interpolate":
            state = "interpolated"
        else:
            statuses = {"done" if pass_done(seg, r) else r.status for r in runs}
            state = next(
                (
                    s
                    for s in ("running", "queued", "failed", "interrupted", "cancelled")
                    if s in statuses
                ),
                "done",
            )
        out.append(SegmentState(seg, state, done, total, runs))
    return out


# --------------------------------------------------------------------------- keyframe edits


def put_keyframe(
    services: Services, video: VideoRecord, frame: int, box: XYWH, expected: int | None
) -> tuple[WorkflowRecord, list[SegmentRecord]]:
    with services.annotation.editing(video.id):
        wf = ensure_workflow(services, video)
        check_revision(wf, expected)
        previous = services.store.get_annotation(video.id, frame)
        shown = merged(services, video).boxes.get(frame)
        rejected = rejected_box(None if shown is None else shown.box, box, previous)
        services.store.put_annotation(AnnotationRecord(video.id, frame, box, time.time(), rejected))
        wf = _bump(services, wf)
        return wf, sync(services, video, wf)


def move_keyframe(
    services: Services,
    video: VideoRecord,
    frame: int,
    to: int | None,
    box: XYWH | None,
    expected: int | None,
) -> tuple[WorkflowRecord, list[SegmentRecord]]:
    with services.annotation.editing(video.id):
        wf = ensure_workflow(services, video)
        check_revision(wf, expected)
        keys = {k.frame: k for k in services.store.list_annotations(video.id)}
        if frame not in keys:
            raise ApiError(404, f"no keyframe on frame {frame}")
        target = frame if to is None else to
        if target != frame and target in keys:
            raise ApiError(409, f"frame {target} already has a keyframe: delete it first")
        new_box = keys[frame].box if box is None else box
        if target != frame:
            services.store.delete_annotation(video.id, frame)
            rejected = None  # what it rejected was on the frame it leaves
        else:
            rejected = rejected_box(None, new_box, keys[frame])
        services.store.put_annotation(
            AnnotationRecord(video.id, target, new_box, time.time(), rejected)
        )
        wf = _bump(services, wf)
        return wf, sync(services, video, wf)


def delete_keyframe(
    services: Services, video: VideoRecord, frame: int, expected: int | None
) -> tuple[WorkflowRecord, list[SegmentRecord]]:
    with services.annotation.editing(video.id):
        wf = ensure_workflow(services, video)
        check_revision(wf, expected)
        if not services.store.delete_annotation(video.id, frame):
            raise ApiError(404, f"no keyframe on frame {frame}")
        wf = _bump(services, wf)
        return wf, sync(services, video, wf)


# --------------------------------------------------------------------------- the track


@dataclass(frozen=True, slots=True)
class MergedTrack:
    boxes: dict[int, MergedBox]
    runs: dict[int, str]  # frame -> the run a forward/backward box came from
    forward: dict[int, PassBox]
    backward: dict[int, PassBox]
    keyframes: set[int]


def merged(services: Services, video: VideoRecord) -> MergedTrack:
    """The workflow's merged track: keyframes, then each segment's merge or interpolation
    (and, with the workflow's ``fallback``, its untrusted stretches interpolated; with its
    ``size`` "keyframes", the keyframes' box sizes)."""
    keys = {k.frame: k for k in services.store.list_annotations(video.id)}
    wf = services.store.get_workflow(video.id)
    rule: MergeRule = "crossfade" if wf is None else wf.merge
    fallback = wf is not None and wf.fallback
    keyframe_size = wf is not None and wf.size == "keyframes"
    threshold = _threshold(services)
    boxes: dict[int, MergedBox] = {}
    runs: dict[int, str] = {}
    fwd_all: dict[int, PassBox] = {}
    bwd_all: dict[int, PassBox] = {}
    for seg in services.store.list_segments(video.id):
        a, b = seg.start_frame, seg.end_frame
        if seg.method == "interpolate":
            if seg.start_box is not None and seg.end_box is not None:
                boxes.update(interpolate(a, seg.start_box, b, seg.end_box))
            elif seg.start_box is not None:
                boxes.update(hold(a, seg.start_box, b))
            continue
        inside = range(a + 1, b)
        fwd = {
            f: p
            for f, p in services.annotation.passes(services.data, seg.forward_run).items()
            if f in inside
        }
        bwd = {
            f: p
            for f, p in services.annotation.passes(services.data, seg.backward_run).items()
            if f in inside
        }
        fwd_all.update(fwd)
        bwd_all.update(bwd)
        seg_boxes = merge_passes(a, b, fwd, bwd, rule)
        if fallback and seg.start_box is not None and seg.end_box is not None:
            seg_boxes = bridge_untrusted(
                a, seg.start_box, b, seg.end_box, seg_boxes, fwd, bwd, threshold
            )
        if keyframe_size:
            seg_boxes = keyframe_sizes(a, seg.start_box, b, seg.end_box, seg_boxes)
        for f, m in seg_boxes.items():
            boxes[f] = m
            if m.source == "forward" and seg.forward_run:
                runs[f] = seg.forward_run
            elif m.source == "backward" and seg.backward_run:
                runs[f] = seg.backward_run
    for f, k in keys.items():
        if 0 <= f < video.frames:
            boxes[f] = MergedBox(k.box, "user")
            runs.pop(f, None)
    return MergedTrack(boxes, runs, fwd_all, bwd_all, set(keys))


def video_track(services: Services, video: VideoRecord) -> list[TrackEntry]:
    """What ``GET /api/videos/{id}/track`` exports: the workflow's merged track for a video
    in the workflow, else the older rule (:func:`app.tracks.merge_track`)."""
    if services.store.get_workflow(video.id) is None:
        runs = services.store.list_runs(video_id=video.id, limit=1_000_000)
        directions = {}
        for r in runs:
            options = services.store.get_run_options(r.id)
            if options is not None:
                directions[r.id] = options.direction
        return merge_track(
            video, services.store.list_annotations(video.id), runs, services.data, directions
        )
    m = merged(services, video)
    return [
        TrackEntry(f, m.boxes[f].box, m.boxes[f].source, m.runs.get(f)) for f in sorted(m.boxes)
    ]


def _threshold(services: Services) -> float:
    """The tracker's failure threshold: below it a pass box is doubtful."""
    return (services.settings.tracker_params or TrackerParams()).confidence_threshold


def review(services: Services, video: VideoRecord) -> list[ReviewItem]:
    m = merged(services, video)
    return review_list(m.boxes, m.forward, m.backward, m.keyframes, _threshold(services))
