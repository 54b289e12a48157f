"""The per-frame trace: everything the tracker did, as plain data (SPEC section 1).

A run is a :class:`TraceHeader` (mode, action names, params, model, seed) followed by one
:class:`FrameTrace` per frame. Records hold small numpy arrays (a few hundred bytes per
frame, ~8 KB on a re-detection frame), so building them costs next to nothing; nothing is
formatted until somebody serialises. JSON lines are lossless: boxes are float64 and
probabilities float32, and both survive ``repr`` -> ``float`` -> cast exactly.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Literal

import numpy as np

TRACE_FORMAT = "timr-trace"
TRACE_VERSION = 1

UpdateReason = Literal["first_frame", "failure", "periodic"]


def _f64(values: Any) -> np.ndarray:
    return np.asarray(values, dtype=np.float64)


def _f32(values: Any) -> np.ndarray:
    return np.asarray(values, dtype=np.float32)


@dataclass(frozen=True, slots=True)
class IterationTrace:
    """One refinement iteration: what the network saw and what it chose."""

    box_in: np.ndarray  # (4,) cxcywh
    probabilities: np.ndarray  # (groups, actions) float32; rows sum to 1
    actions: tuple[int, ...]  # chosen action per group (MT: 3, ST: 1)
    box_out: np.ndarray  # (4,) cxcywh
    confidence: float  # Confidence-Net score of box_in (free: same forward pass)

    def to_json(self) -> dict[str, Any]:
        return {
            "box_in": self.box_in.tolist(),
            "probabilities": self.probabilities.tolist(),
            "actions": list(self.actions),
            "box_out": self.box_out.tolist(),
            "confidence": self.confidence,
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> IterationTrace:
        return cls(
            box_in=_f64(d["box_in"]),
            probabilities=_f32(d["probabilities"]),
            actions=tuple(int(a) for a in d["actions"]),
            box_out=_f64(d["box_out"]),
            confidence=float(d["confidence"]),
        )


@dataclass(frozen=True, slots=True)
class RedetectionTrace:
    """Particle re-detection after a failure (thesis 3.5.5)."""

    candidates: np.ndarray  # (K, 4) cxcywh
    scores: np.ndarray  # (K,) float32 confidence of each candidate
    chosen: int  # index of the best candidate
    search_scale: float  # translation spread used (grows while failing)

    def to_json(self) -> dict[str, Any]:
        return {
            "candidates": self.candidates.tolist(),
            "scores": self.scores.tolist(),
            "chosen": self.chosen,
            "search_scale": self.search_scale,
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> RedetectionTrace:
        return cls(
            candidates=_f64(d["candidates"]).reshape(-1, 4),
            scores=_f32(d["scores"]),
            chosen=int(d["chosen"]),
            search_scale=float(d["search_scale"]),
        )


@dataclass(frozen=True, slots=True)
class RecheckTrace:
    """A wide search scored by the online model and by the reference model (the one the
    given boxes left; TrackerParams.recheck_interval), run because the reference doubted
    the refined box; or (``search_scale`` inf, TrackerParams.wide_redetect_every) the
    frame-wide search of a failed frame whose re-detection failed too."""

    candidates: np.ndarray  # (K, 4) cxcywh, at the target's typical size
    # (K,) float32 online Confidence-Net score; NaN where the reference scored the
    # candidate below TrackerParams.recheck_accept (it cannot be chosen: not scored)
    scores: np.ndarray
    reference_scores: np.ndarray  # (K,) float32 the reference model's score
    chosen: int  # the candidate the box moved to; -1: the box stayed
    search_scale: float  # half-width of the search, in mean sides of the typical size (inf: frame)
    # the reference's best candidate overlaps the box (TrackerParams.recheck_overlap): the
    # target is where the box is, and the doubt starts over
    confirmed: bool = False
    # how many rechecks in a row (this one included) found the target at this place
    # elsewhere; the box moves at TrackerParams.recheck_sightings (0: none found elsewhere)
    sightings: int = 0

    @property
    def frame_wide(self) -> bool:
        """The frame-wide search of a failed frame (``search_scale`` inf), not a recheck."""
        return math.isinf(self.search_scale)

    def to_json(self) -> dict[str, Any]:
        return {
            "candidates": self.candidates.tolist(),
            "scores": self.scores.tolist(),
            "reference_scores": self.reference_scores.tolist(),
            "chosen": self.chosen,
            "search_scale": self.search_scale,
            "confirmed": self.confirmed,
            "sightings": self.sightings,
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> RecheckTrace:
        return cls(
            candidates=_f64(d["candidates"]).reshape(-1, 4),
            scores=_f32(d["scores"]),
            reference_scores=_f32(d["reference_scores"]),
            chosen=int(d["chosen"]),
            search_scale=float(d["search_scale"]),
            confirmed=bool(d.get("confirmed", False)),
            sightings=int(d.get("sightings", 0)),
        )


@dataclass(frozen=True, slots=True)
class UpdateTrace:
    """An online update of conv4-fc9 (Algorithm 1 lines 3, 20, 21)."""

    reason: UpdateReason
    memory: Literal["initial", "short", "long"]
    memory_frames: int  # frames held by the memory used
    transform_samples: int  # samples available to the Transformation-Net
    positives: int
    negatives: int
    transform_losses: tuple[float, ...]  # one per iteration
    confidence_losses: tuple[float, ...]
    seconds: float  # training time (on the update thread when lag_frames > 0)
    # frames from the one whose memory it trained on to the one this trace is on, where its
    # weights took over (at the frame's start; at its end when another update was due);
    # 0: trained on this frame, as in Algorithm 1 (TrackerParams.update_lag)
    lag_frames: int = 0

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["transform_losses"] = list(self.transform_losses)
        d["confidence_losses"] = list(self.confidence_losses)
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> UpdateTrace:
        kw = dict(d)
        kw["transform_losses"] = tuple(float(x) for x in d["transform_losses"])
        kw["confidence_losses"] = tuple(float(x) for x in d["confidence_losses"])
        return cls(**kw)


@dataclass(frozen=True, slots=True)
class Timings:
    """Seconds spent per stage of one frame."""

    features: float = 0.0  # backbone passes over search regions
    propose: float = 0.0  # scoring the candidate proposals (not their features)
    refine: float = 0.0  # head passes of the refinement loop
    redetect: float = 0.0
    recheck: float = 0.0  # the reference model's score and its wide searches (recheck_interval)
    memory: float = 0.0  # drawing and storing samples
    regress: float = 0.0  # box regression: fitting it (first frame), applying it (later)
    update: float = 0.0  # the frame's own wait for an update (training on this thread, or a join)
    total: float = 0.0


@dataclass(frozen=True, slots=True)
class FrameTrace:
    """Everything the tracker did on one frame."""

    index: int  # frame index in the source
    start_box: np.ndarray  # (4,) cxcywh, the previous frame's result (its tracked_box if any)
    iterations: tuple[IterationTrace, ...]
    box: np.ndarray  # (4,) cxcywh final estimate
    confidence: float  # final Confidence-Net score
    failed: bool  # still below threshold after re-detection
    redetection: RedetectionTrace | None = None
    update: UpdateTrace | None = None
    timings: Timings = field(default_factory=Timings)
    # candidates scored before refining (TrackerParams.proposals; None when off): the
    # refinement started from candidates[chosen], the mean of the best-scoring ones
    proposals: RedetectionTrace | None = None
    # the loop ran max_iter steps without a stop and the frame kept the box it started
    # from (TrackerParams.unconverged_fallback)
    unconverged: bool = False
    # where the next frame's search starts, when that is not ``box``: the refined box, of
    # which ``box`` is the regression (TrackerParams.bbox_regression_samples, without
    # feedback); None: the next frame starts from ``box``
    tracked_box: np.ndarray | None = None
    # where the search started instead of ``start_box``: the last box moved by the
    # target's velocity (TrackerParams.motion_prior); None: it started at ``start_box``
    predicted_box: np.ndarray | None = None
    # the reference model's score of the refined box (TrackerParams.recheck_interval; None
    # when off, or on a frame whose refinement failed)
    reference_confidence: float | None = None
    # the wide search that doubt started, and where it moved the box (None: none ran)
    recheck: RecheckTrace | None = None

    @property
    def n_iterations(self) -> int:
        return len(self.iterations)

    @property
    def next_start(self) -> np.ndarray:
        """Where the next frame's search starts: ``tracked_box`` if any, else ``box``."""
        return self.box if self.tracked_box is None else self.tracked_box

    def box_xywh(self) -> tuple[float, float, float, float]:
        cx, cy, w, h = (float(v) for v in self.box)
        return (cx - w / 2, cy - h / 2, w, h)

    def to_json(self) -> dict[str, Any]:
        return {
            "index": self.index,
            "start_box": self.start_box.tolist(),
            "iterations": [it.to_json() for it in self.iterations],
            "box": self.box.tolist(),
            "confidence": self.confidence,
            "failed": self.failed,
            "redetection": None if self.redetection is None else self.redetection.to_json(),
            "update": None if self.update is None else self.update.to_json(),
            "timings": dataclasses.asdict(self.timings),
            "proposals": None if self.proposals is None else self.proposals.to_json(),
            "unconverged": self.unconverged,
            "tracked_box": None if self.tracked_box is None else self.tracked_box.tolist(),
            "predicted_box": None if self.predicted_box is None else self.predicted_box.tolist(),
            "reference_confidence": self.reference_confidence,
            "recheck": None if self.recheck is None else self.recheck.to_json(),
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> FrameTrace:
        return cls(
            index=int(d["index"]),
            start_box=_f64(d["start_box"]),
            iterations=tuple(IterationTrace.from_json(it) for it in d["iterations"]),
            box=_f64(d["box"]),
            confidence=float(d["confidence"]),
            failed=bool(d["failed"]),
            redetection=None
            if d["redetection"] is None
            else RedetectionTrace.from_json(d["redetection"]),
            update=None if d["update"] is None else UpdateTrace.from_json(d["update"]),
            timings=Timings(**d["timings"]),
            proposals=None
            if d.get("proposals") is None
            else RedetectionTrace.from_json(d["proposals"]),
            unconverged=bool(d.get("unconverged", False)),
            tracked_box=None if d.get("tracked_box") is None else _f64(d["tracked_box"]),
            predicted_box=None if d.get("predicted_box") is None else _f64(d["predicted_box"]),
            reference_confidence=None
            if d.get("reference_confidence") is None
            else float(d["reference_confidence"]),
            recheck=None if d.get("recheck") is None else RecheckTrace.from_json(d["recheck"]),
        )


@dataclass(frozen=True, slots=True)
class TraceHeader:
    """What a run was: enough to interpret (and reproduce) the frames that follow."""

    mode: str
    action_names: tuple[tuple[str, ...], ...]  # per group
    group_names: tuple[str, ...]
    params: dict[str, Any]
    model: dict[str, Any]  # model config + checkpoint metadata
    seed: int
    source: str = ""
    start_frame: int = 0
    # torch threads the run used (0: not recorded, older traces): the same seed gives other
    # boxes on another thread count, so reproducing a run needs both.
    threads: int = 0
    format: str = TRACE_FORMAT
    version: int = TRACE_VERSION

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["action_names"] = [list(a) for a in self.action_names]
        d["group_names"] = list(self.group_names)
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> TraceHeader:
        if d.get("format") != TRACE_FORMAT:
            raise ValueError("not a TIMR trace header")
        kw = dict(d)
        kw["action_names"] = tuple(tuple(a) for a in d["action_names"])
        kw["group_names"] = tuple(d["group_names"])
        return cls(**kw)


def _dumps(obj: dict[str, Any]) -> str:
    # allow_nan keeps NaN/inf representable; separators keep lines compact.
    return json.dumps(obj, separators=(",", ":"), allow_nan=True)


class TraceWriter:
    """Appends a header and frames to a JSON-lines file, flushing each frame."""

    def __init__(self, path: Path | str, header: TraceHeader) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh: IO[str] = self.path.open("w", encoding="utf-8")
        self._fh.write(_dumps({"header": header.to_json()}) + "\n")
        self._fh.flush()  # readers of a live run need the header before the first frame

    def write(self, frame: FrameTrace) -> None:
        self._fh.write(_dumps(frame.to_json()) + "\n")
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()

    def __enter__(self) -> TraceWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def write_trace(path: Path | str, header: TraceHeader, frames: Iterable[FrameTrace]) -> Path:
    with TraceWriter(path, header) as w:
        for f in frames:
            w.write(f)
    return Path(path)


def iter_trace(path: Path | str) -> Iterator[TraceHeader | FrameTrace]:
    """Header first, then frames; a truncated last line (interrupted run) is skipped."""
    with Path(path).open(encoding="utf-8") as fh:
        for lineno, line in enumerate(fh, 1):
            if not line.strip():
                continue
            try:
                d = json.loads(line)
            except json.JSONDecodeError:
                if fh.read(1) == "":  # only the very last line may be cut short
                    return
                raise ValueError(f"{path}:{lineno}: corrupt trace line") from None
            yield TraceHeader.from_json(d["header"]) if "header" in d else FrameTrace.from_json(d)


def read_trace(path: Path | str) -> tuple[TraceHeader, list[FrameTrace]]:
    items = list(iter_trace(path))
    if not items or not isinstance(items[0], TraceHeader):
        raise ValueError(f"{path}: trace has no header")
    frames = [f for f in items[1:] if isinstance(f, FrameTrace)]
    return items[0], frames
