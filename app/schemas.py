"""Request and response bodies (pydantic), kept apart from the core's dataclasses and the
database records; the ``from_record`` helpers are the only bridge."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

from app.db import AnnotationRecord, RunRecord, RunStatus, VideoRecord
from app.storage import ID_PATTERN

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
        description='"default" (or null: the shipped model), "random" (no offline training), '
        "or the file name of a checkpoint in DATA/weights",
    )
    max_frames: Annotated[int, Field(ge=1, le=10_000_000)] | None = Field(
        None, description="track at most this many frames (the start frame included)"
    )


class RunOut(BaseModel):
    id: str
    video_id: str
    status: RunStatus
    mode: Literal["mt", "st"]
    seed: int
    weights: str
    start_frame: int
    end_frame: int = Field(description="one past the last frame the run covers when complete")
    box: list[float]
    frames_total: int
    frames_done: int
    progress: float
    last_frame: int | None
    fps: float | None
    error: str | None
    parent_id: str | None
    resumed_at: list[int]
    created_at: float
    started_at: float | None
    finished_at: float | None

    model_config = ConfigDict(from_attributes=True)  # RunRecord, incl. its properties

    @classmethod
    def from_record(cls, r: RunRecord) -> RunOut:
        return cls.model_validate(r)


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

    @classmethod
    def from_record(cls, a: AnnotationRecord) -> AnnotationOut:
        return cls(video_id=a.video_id, frame=a.frame, box=list(a.box), created_at=a.created_at)


class TrackEntryOut(BaseModel):
    frame: int
    box: list[float]
    source: str


class TrackOut(BaseModel):
    video_id: str
    frames: int
    width: int
    height: int
    box_format: str
    track: list[TrackEntryOut]
