"""Per-frame boxes of one segment: the forward and backward passes merged, or keyframes
interpolated. Pure functions over plain data (tested on crafted traces).

A segment is the frames strictly between keyframes ``a`` and ``b``. The forward pass starts
on ``a``'s box, the backward pass on ``b``'s; each drifts the further it gets from its own
keyframe, and a tracker that lost the target usually stays lost.

**The merge rule**, per frame ``f`` with ``t = (f - a) / (b - a)``:

- only one pass reached ``f``: that pass (``forward`` / ``backward``);
- the passes agree (IoU >= :data:`AGREE_IOU`): a cross-fade, ``(1 - t) * forward + t *
  backward`` (``merged``): each pass weighs most near its own keyframe, and the track is
  continuous at both keyframes;
- they disagree: on each maximal stretch of disagreeing frames the track follows the
  forward pass up to one switch frame and the backward pass after it (never a flip-flop),
  with the switch placed where the passes' summed scores are highest. A pass's score on a
  frame is its confidence when both passes have one (TIMR's Confidence-Net), else the
  distance prior (``1 - t`` forward, ``t`` backward), which puts the switch in the middle
  of the stretch: the nearer keyframe's pass wins.

Other rules, for comparison (``PUT /api/videos/{id}/workflow {"merge": ...}``; the
benchmark's ``--merge``): ``nearest`` (each frame takes the pass of the nearer keyframe,
no blending), ``confidence`` (each frame takes the more confident pass; the nearer one
without confidences) and ``forward`` (the forward pass wherever it exists: what tracking
only forward from each keyframe would give).

Interpolation (CVAT's): x, y, w, h linear between the two keyframes; after the last
keyframe the box stays (there is nothing to interpolate towards); before the first one
there is no box.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

import numpy as np

from app.db import MergeRule

XYWH = tuple[float, float, float, float]
Source = Literal["user", "forward", "backward", "merged", "interpolated"]

#: Passes whose boxes overlap at least this much are taken to follow the same target.
AGREE_IOU = 0.5


@dataclass(frozen=True, slots=True)
class PassBox:
    """One tracker pass on one frame."""

    box: XYWH
    confidence: float  # NaN when the tracker has no score (CSRT)
    failed: bool = False
    redetected: bool = False


@dataclass(frozen=True, slots=True)
class MergedBox:
    box: XYWH
    source: Source


def iou(a: XYWH, b: XYWH) -> float:
    ax2, ay2, bx2, by2 = a[0] + a[2], a[1] + a[3], b[0] + b[2], b[1] + b[3]
    iw = min(ax2, bx2) - max(a[0], b[0])
    ih = min(ay2, by2) - max(a[1], b[1])
    if iw <= 0 or ih <= 0:
        return 0.0
    inter = iw * ih
    union = a[2] * a[3] + b[2] * b[3] - inter
    return inter / union if union > 0 else 0.0


def _blend(a: XYWH, b: XYWH, t: float) -> XYWH:
    return tuple(float((1.0 - t) * u + t * v) for u, v in zip(a, b, strict=True))  # type: ignore[return-value]


def interpolate(a: int, box_a: XYWH, b: int, box_b: XYWH) -> dict[int, MergedBox]:
    """Frames strictly between keyframes ``a`` < ``b``: x, y, w, h linear in the frame."""
    return {
        f: MergedBox(_blend(box_a, box_b, (f - a) / (b - a)), "interpolated")
        for f in range(a + 1, b)
    }


def hold(a: int, box: XYWH, end: int) -> dict[int, MergedBox]:
    """Frames after the last keyframe ``a`` up to ``end`` (exclusive): its box."""
    return {f: MergedBox(tuple(float(v) for v in box), "interpolated") for f in range(a + 1, end)}  # type: ignore[misc]


def _score(p: PassBox, q: PassBox, prior: float) -> float:
    if math.isfinite(p.confidence) and math.isfinite(q.confidence):
        return p.confidence
    return prior


def merge_passes(
    a: int,
    b: int,
    forward: Mapping[int, PassBox],
    backward: Mapping[int, PassBox],
    rule: MergeRule = "crossfade",
) -> dict[int, MergedBox]:
    """The segment's frames strictly between ``a`` and ``b`` (see the module doc). ``a``
    may be -1 (no keyframe before: backward only) and ``b`` the frame count (forward only)."""
    if rule != "crossfade":
        return _pick(a, b, forward, backward, rule)
    out: dict[int, MergedBox] = {}
    stretch: list[int] = []  # consecutive disagreeing frames, pending a switch point
    span = max(1, b - a)

    def settle() -> None:
        if not stretch:
            return
        # gain[k]: summed scores if the switch is before stretch[k] (forward on [0, k)).
        fs = np.array([_score(forward[f], backward[f], 1.0 - (f - a) / span) for f in stretch])
        bs = np.array([_score(backward[f], forward[f], (f - a) / span) for f in stretch])
        gain = np.concatenate([[0.0], np.cumsum(fs)]) + np.concatenate(
            [np.cumsum(bs[::-1])[::-1], [0.0]]
        )
        k = len(gain) - 1 - int(np.argmax(gain[::-1]))  # ties keep the forward pass longer
        for i, f in enumerate(stretch):
            out[f] = (
                MergedBox(forward[f].box, "forward")
                if i < k
                else MergedBox(backward[f].box, "backward")
            )
        stretch.clear()

    for f in range(a + 1, b):
        fw, bw = forward.get(f), backward.get(f)
        if fw is None or bw is None:
            settle()
            if fw is not None:
                out[f] = MergedBox(fw.box, "forward")
            elif bw is not None:
                out[f] = MergedBox(bw.box, "backward")
            continue
        if iou(fw.box, bw.box) >= AGREE_IOU:
            settle()
            out[f] = MergedBox(_blend(fw.box, bw.box, (f - a) / span), "merged")
        else:
            stretch.append(f)
    settle()
    return out


def _pick(
    a: int,
    b: int,
    forward: Mapping[int, PassBox],
    backward: Mapping[int, PassBox],
    rule: MergeRule,
) -> dict[int, MergedBox]:
    """The per-frame choosing rules (no blending)."""
    out: dict[int, MergedBox] = {}
    span = max(1, b - a)
    for f in range(a + 1, b):
        fw, bw = forward.get(f), backward.get(f)
        if fw is None or bw is None:
            if fw is not None:
                out[f] = MergedBox(fw.box, "forward")
            elif bw is not None:
                out[f] = MergedBox(bw.box, "backward")
            continue
        take_forward = (f - a) / span <= 0.5
        if rule == "forward":
            take_forward = True
        elif (
            rule == "confidence"
            and math.isfinite(fw.confidence)
            and math.isfinite(bw.confidence)
            and fw.confidence != bw.confidence
        ):
            take_forward = fw.confidence > bw.confidence
        out[f] = MergedBox(fw.box, "forward") if take_forward else MergedBox(bw.box, "backward")
    return out
