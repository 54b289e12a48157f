"""Request and response bodies (pydantic), kept apart from the core's dataclasses and the
database records; the ``from_record`` helpers are the only bridge."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictBool, StrictFloat, StrictInt, StrictStr

from app.db import (
    FALLBACK,
    LEARN_KEYFRAMES,
    MAX_LEARN_KEYFRAMES,
    MAX_PARAMS,
    AnnotationRecord,
    BoxSize,
    RunOptions,
    RunRecord,
    RunStatus,
    VideoRecord,
)
from app.storage import ID_PATTERN
from tracker_core.params import ParamValue

Id = Annotated[str, Field(pattern=ID_PATTERN, description="a server-made id")]
Coordinate = Annotated[float, Field(allow_inf_nan=False, ge=-1e7, le=1e7)]
BoxXYWH = Annotated[
    list[Coordinate],
    Field(
        min_length=4,
        max_length=4,
        description="[x, y, w, h]: top-left corner and size in 0-based pixels",
        examples=[[100.0, 80.0, 60.0, 90.0]],
    ),
]
FrameIndex = Annotated[int, Field(ge=0, le=10_000_000)]
Seed = Annotated[int, Field(ge=0, le=2**32 - 1)]
LearnKeyframes = Annotated[int, Field(ge=0, le=MAX_LEARN_KEYFRAMES)] | None
TrackerName = Literal["timr-mt", "timr-st", "csrt"]
ParamScalar = StrictBool | StrictInt | StrictFloat | Annotated[StrictStr, Field(max_length=32)]
ParamsIn = Annotated[
    dict[Annotated[str, Field(max_length=64)], ParamScalar],
    Field(
        max_length=MAX_PARAMS,
        description="TrackerParams overrides for this run, on the server's defaults "
        '(tracker_core/params.py), e.g. {"lost_follow": 0.3, "proposals": 32}; corrections '
        "of the run inherit them; unknown names, wrong types and out-of-range values: 422",
        examples=[{"lost_follow": 0.3}],
    ),
]
MergeName = Literal["crossfade", "switch", "nearest", "confidence", "forward"]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Health(BaseModel):
    status: Literal["ok"]
    version: str
    viser_url: str | None


class VideoOut(BaseModel):
    id: str
    name: str
    kind: Literal["video", "images"]
    frames: int
    fps: float | None
    width: int
    height: int
    rotation: int
    size_bytes: int
    init_box: list[float] | None = Field(description="a suggested first box (the demo's)")
    created_at: float
    state: Literal["processing", "ready", "failed"] = Field(
        description="processing: decoding in the background (frames, width, height are 0 "
        "until ready); failed: see error"
    )
    error: str | None = None
    progress: float | None = Field(
        default=None, description="while processing: 0..1 (null when unknown)"
    )
    has_groundtruth: bool = False

    model_config = ConfigDict(from_attributes=True)  # read straight off a VideoRecord

    @classmethod
    def from_record(cls, v: VideoRecord) -> VideoOut:
        return cls.model_validate(v)


class RunCreate(_Strict):
    video_id: Id
    start_frame: FrameIndex = 0
    box: BoxXYWH
    mode: Literal["mt", "st"] = "mt"
    seed: Seed = 0
    weights: Annotated[str, Field(max_length=64)] | None = Field(
        None,
        description='"default" (or null: the shipped model), "random" (no offline training '
        'on the shipped trunk), "random-vggm" / "random-lite0" / "random-lite0-s3" / '
        '"random-lite1" / "random-lite2" (no offline training on that backbone), or the file '
        "name of a checkpoint in DATA/weights",
    )
    max_frames: Annotated[int, Field(ge=1, le=10_000_000)] | None = Field(
        None, description="track at most this many frames (the start frame included)"
    )
    tracker: TrackerName | None = Field(
        None,
        description='"timr-mt", "timr-st" (TIMR in that mode: overrides mode) or "csrt" '
        "(OpenCV's CSRT through tracker_core.peers); null: TIMR in ``mode``",
    )
    direction: Literal["forward", "backward"] = Field(
        "forward",
        description="backward: track from start_frame down to frame 0 (the frames fed to "
        "the tracker in reverse; boxes keep their frame indices)",
    )
    learn_keyframes: LearnKeyframes = Field(
        None,
        description="TIMR learns from this many of the video's other user keyframes (the "
        f"nearest to start_frame) besides its start; 0: off; null: {LEARN_KEYFRAMES}. "
        "Corrections of the run inherit it; CSRT ignores it",
    )
    params: ParamsIn | None = None


class RerunIn(_Strict):
    params: ParamsIn | None = Field(
        None, description="replace the run's overrides (null: keep them; {}: none)"
    )


class TrackerParamOut(BaseModel):
    name: str
    type: Literal["boolean", "integer", "number", "string"]
    value: ParamValue = Field(description="this server's (timr serve --set)")
    default: ParamValue = Field(description="tracker_core's default")


class GroundTruthScores(BaseModel):
    """The run against the video's ground truth (``tracker_core.metrics.score_sequence``:
    OTB/got10k one-pass) on the frames both have."""

    auc: float = Field(description="area under the success curve (IoU thresholds 0..1)")
    prec20: float = Field(description="precision at a 20 px centre error")
    norm_prec20: float = Field(description="normalised precision at 0.2")
    frames_scored: int


class RunOut(BaseModel):
    id: str
    tracker: TrackerName = "timr-mt"
    direction: Literal["forward", "backward"] = "forward"
    video_id: str
    status: RunStatus
    mode: Literal["mt", "st"]
    seed: int
    weights: str
    start_frame: int
    end_frame: int = Field(
        description="one past the last frame the run covers when complete (backward runs: "
        "one before it)"
    )
    box: list[float]
    frames_total: int
    frames_done: int
    progress: float
    last_frame: int | None
    fps: float | None
    error: str | None
    parent_id: str | None
    resumed_at: list[int]
    learn_keyframes: int = Field(0, description="the cap it was queued with")
    learnt_keyframes: list[int] = Field(
        default_factory=list,
        description="the user keyframes (frames) it learns from when it starts, nearest first",
    )
    params: dict[str, ParamValue] = Field(
        default_factory=dict,
        description="its TrackerParams overrides (empty: the server's defaults)",
    )
    created_at: float
    started_at: float | None
    finished_at: float | None
    scores: GroundTruthScores | None = Field(
        default=None,
        description="GET /api/runs/{id} only: against the video's ground truth (null: none)",
    )

    model_config = ConfigDict(from_attributes=True)  # RunRecord, incl. its properties

    @classmethod
    def from_record(cls, r: RunRecord, options: RunOptions | None = None) -> RunOut:
        out = cls.model_validate(r)
        out.tracker = options.tracker if options else ("timr-st" if r.mode == "st" else "timr-mt")
        if options is not None:
            out.learn_keyframes = options.learn_keyframes
            out.learnt_keyframes = [f for f, _ in options.keyframes]
            out.params = dict(options.params)
        if options is not None and options.direction == "backward":
            out.direction = "backward"
            out.end_frame = r.start_frame - r.frames_total  # one before the last frame
        return out

    @property
    def final_frame(self) -> int:
        """The last frame the run covers when complete (below ``start_frame`` backward)."""
        return self.end_frame + 1 if self.direction == "backward" else self.end_frame - 1


class BoxesOut(BaseModel):
    run_id: str
    start_frame: int
    boxes: list[list[float]] = Field(
        description="[x, y, w, h] per traced frame from start_frame on, 0-based pixels"
    )


class AnnotationIn(_Strict):
    frame: FrameIndex
    box: BoxXYWH


class AnnotationOut(BaseModel):
    video_id: str
    frame: int
    box: list[float]
    created_at: float
    rejected: list[float] | None = Field(
        None,
        description="the box the track showed on this frame before this keyframe replaced "
        "it, where the two overlap by IoU <= 0.3: TIMR runs learn it as a negative",
    )

    @classmethod
    def from_record(cls, a: AnnotationRecord) -> AnnotationOut:
        return cls(
            video_id=a.video_id,
            frame=a.frame,
            box=list(a.box),
            created_at=a.created_at,
            rejected=None if a.rejected is None else list(a.rejected),
        )


class TrackEntryOut(BaseModel):
    frame: int
    box: list[float]
    source: Literal["user", "forward", "backward", "merged", "interpolated"]
    run: str | None = None


class TrackOut(BaseModel):
    video_id: str
    frames: int
    width: int
    height: int
    box_format: str
    track: list[TrackEntryOut]


# --------------------------------------------------------------------------- annotation
# The segment workflow (app.annotation, app.routers.annotation).

Revision = Annotated[
    int | None,
    Field(
        ge=0,
        description="the workflow revision this edit was made against: 409 if the video's "
        "keyframes changed since (null: no check)",
    ),
]


class KeyframeIn(_Strict):
    frame: FrameIndex
    box: BoxXYWH
    expected_revision: Revision = None


class KeyframeMove(_Strict):
    frame: FrameIndex | None = Field(None, description="move the keyframe to this frame")
    box: BoxXYWH | None = Field(None, description="and/or give it this box")
    expected_revision: Revision = None


class WorkflowIn(_Strict):
    tracker: TrackerName | None = None
    seed: Seed | None = None
    weights: Annotated[str, Field(max_length=64)] | None = None
    method: Literal["track", "interpolate"] | None = Field(
        None,
        description="for segments no earlier segment covered (a split segment keeps the "
        "method of the one it came from)",
    )
    merge: MergeName | None = Field(
        None,
        description="how a segment's forward and backward passes combine: crossfade "
        "(default; see app.annotation.merge), switch, nearest, confidence, forward",
    )
    learn_keyframes: LearnKeyframes = Field(
        None,
        description="each TIMR pass learns from this many of the other keyframes (the "
        f"nearest to where it starts) besides its own; 0: off (new workflows: {LEARN_KEYFRAMES})",
    )
    fallback: bool | None = Field(
        None,
        description="interpolate a segment's frames where no pass is to be trusted (every "
        "pass failed, re-detected or below the confidence threshold) between the trusted "
        f"boxes around them; new workflows: {str(FALLBACK).lower()}",
    )
    params: ParamsIn | None = Field(
        None,
        description="TrackerParams overrides for the TIMR passes queued from now on (as a "
        "run's params; null: keep them; {}: none, the server's)",
    )
    size: BoxSize | None = Field(
        None,
        description="tracked segments' box sizes: 'track' (the passes', the default) or "
        "'keyframes' (each box keeps its centre and takes the keyframes' width and height, "
        "linear between a segment's two: a fixed-size annotation convention)",
    )


class WorkflowOut(BaseModel):
    video_id: str
    tracker: TrackerName
    seed: int
    weights: str
    method: Literal["track", "interpolate"]
    merge: MergeName
    learn_keyframes: int
    fallback: bool
    params: dict[str, ParamValue] = Field(default_factory=dict)
    size: BoxSize = "track"
    revision: int


class SegmentOut(BaseModel):
    id: str
    start_frame: int = Field(description="its first keyframe (-1: none, the video's head)")
    end_frame: int = Field(description="its last keyframe (the frame count: the tail)")
    start_box: list[float] | None
    end_box: list[float] | None
    method: Literal["track", "interpolate"]
    tracker: TrackerName
    state: Literal[
        "queued", "running", "done", "failed", "cancelled", "interrupted", "interpolated"
    ]
    forward_run: str | None
    backward_run: str | None
    frames_done: int
    frames_total: int
    progress: float


class SegmentsOut(BaseModel):
    video_id: str
    workflow: bool = Field(description="the video is in the workflow (GET .../workflow answers)")
    revision: int
    busy: bool = Field(description="some segment is queued or running")
    segments: list[SegmentOut]


class SegmentPatch(_Strict):
    method: Literal["track", "interpolate"] | None = None
    tracker: TrackerName | None = None


class EditOut(BaseModel):
    video_id: str
    revision: int
    keyframes: list[AnnotationOut]
    retracked: list[SegmentOut] = Field(description="the segments this edit made afresh")


class ReviewItemOut(BaseModel):
    frame: int
    score: float
    reasons: list[str]
    first: int = Field(description="the stretch of flagged frames this item stands for")
    last: int
    box: list[float]
    source: str


class ReviewOut(BaseModel):
    video_id: str
    revision: int
    busy: bool = Field(description="some segment is still being tracked: the list will change")
    items: list[ReviewItemOut]
