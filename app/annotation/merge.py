"""Per-frame boxes of one segment: the forward and backward passes merged, or keyframes
interpolated. Pure functions over plain data (tested on crafted traces).

A segment is the frames strictly between keyframes ``a`` and ``b``. The forward pass starts
on ``a``'s box, the backward pass on ``b``'s; each drifts the further it gets from its own
keyframe, and a tracker that lost the target usually stays lost.

**The merge rule** (``crossfade``, the default), per frame ``f`` with ``t = (f - a) / (b -
a)``:

- only one pass reached ``f``: that pass (``forward`` / ``backward``);
- the passes agree (IoU >= :data:`AGREE_IOU`): a cross-fade, ``(1 - t) * forward + t *
  backward`` (``merged``): each pass weighs most near its own keyframe, and the track
  arrives continuously at both keyframes;
- they disagree: the forward pass (the review list flags the frame: ``disagreement``).

Why the forward pass keeps every frame where the passes disagree (measured with
``bench/annotation_effort.py``, see docs/results.md): an annotator who plays the video and
corrects the first wrong frame ``f`` has just seen the forward pass over ``a .. f-1`` and
found it right, and the new segment ``a .. f`` re-runs that same (deterministic) forward
pass; every frame the backward pass takes over there is a frame that was right and may now
be wrong. Nothing the tracker reports tells which pass is right where they disagree:

- TIMR's confidences sit at ~1.0 on both passes, so the earlier rule (``switch``, below)
  placed its switch on sub-percent differences, often at the start of the segment
  (Freeman1: 14 corrections against forward's 6);
- a failure the forward pass reports is no better: on Bolt2 (segment 23-70) the forward
  pass failed on frame 26 (confidence 0.03) with its box still right (IoU 0.60), while the
  backward pass had lost the runner for the whole segment (IoU 0 on every frame) at
  confidence ~1.0; taking the backward box on the forward pass's failures broke frame 26,
  then 29, ... (33 corrections by frame 157 against forward's 19 for the whole sequence).

Passes that agree only loosely are not blended: at IoU 0.50 (Freeman1, frame 100: 0.60 and
0.42 with the ground truth) the blend was wrong (0.48).

Other rules, for comparison (``PUT /api/videos/{id}/workflow {"merge": ...}``; the
benchmark's ``--merge``): ``switch`` (the earlier default, as it was: passes agree at IoU
>= 0.5; one switch per disagreeing stretch, where the summed scores are highest, a pass's
score its confidence when both have one, else the distance prior ``1 - t`` / ``t``),
``nearest`` (each frame takes the pass of the nearer keyframe, no blending),
``confidence`` (each frame takes the more confident pass; the nearer one without
confidences) and ``forward`` (the forward pass wherever it exists: what tracking only
forward from each keyframe would give).

Interpolation (CVAT's): x, y, w, h linear between the two keyframes; after the last
keyframe the box stays (there is nothing to interpolate towards); before the first one
there is no box.

**The fallback** (:func:`bridge_untrusted`, off by default: ``PUT .../workflow
{"fallback": true}`` switches it on): inside a segment with a keyframe at both ends, a
stretch of frames where no pass is to be trusted is interpolated instead (``interpolated``),
between the boxes that bound it: the last trusted frame before the stretch (or keyframe
``a``) and the first after it (or keyframe ``b``). A pass box is *doubtful* when the
tracker reports it failed or re-detected there, or its confidence is below the threshold;
a frame is untrusted when every pass that reached it is doubtful (one doubtful pass with
the other confident is not enough: a TIMR pass often fails with its box still right, see
Bolt2 above). Where the target is hidden (an occlusion), both trackers lose it and report
so, and the straight line between the views before and after is the better guess. The
head (before the first keyframe) and the tail (after the last) have nothing to interpolate
towards and are left as they are.

**Sizes from the keyframes** (:func:`keyframe_sizes`, off by default: ``PUT
.../workflow {"size": "keyframes"}``): a tracked segment's boxes keep the centres the
merge gave them and take their width and height from the keyframes instead, linear
between the segment's two (as interpolation would), the one keyframe's in the head and
the tail. For annotations whose convention is a fixed box size (OTB's Bird1 and Bolt2
are 31x37 and 34x64 on every frame), where a tracker that follows the target's outline
(a bird folding its wings, a runner's stride) drifts out of IoU 0.5 on size alone. The
sources stay the passes' (the position is theirs).

Why the fallback is off by default (``bench/annotation_effort.py --dump/--replay``,
docs/results.md): the benchmark's annotator corrects the first wrong frame, so the
segments it leaves behind hold frames it has seen right, and a fallback there can only
keep them or break them. On data/train it changed no correction; on data/eval it broke
single frames that both passes had re-detected with a confident, right box (DragonBaby,
Couple, Bird1). It is for the annotator who puts keyframes on both sides of an occlusion.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from app.db import MergeRule

XYWH = tuple[float, float, float, float]
Source = Literal["user", "forward", "backward", "merged", "interpolated"]

#: Passes whose boxes overlap at least this much are taken to follow the same target (and
#: blended); below it the review list flags a disagreement.
AGREE_IOU = 0.7
#: The same for the ``switch`` rule (the earlier default).
SWITCH_AGREE_IOU = 0.5


@dataclass(frozen=True, slots=True)
class PassBox:
    """One tracker pass on one frame."""

    box: XYWH
    confidence: float  # NaN when the tracker has no score (CSRT)
    failed: bool = False
    redetected: bool = False
    # the refined box the regression started from (FrameTrace.tracked_box; None: no
    # regression, the box is the refined one), for the review list
    tracked_box: XYWH | None = None


@dataclass(frozen=True, slots=True)
class MergedBox:
    box: XYWH
    source: Source


def iou(a: Sequence[float], b: Sequence[float]) -> float:
    """IoU of two x, y, w, h boxes (any numbers: a Python float back)."""
    ax, ay, aw, ah = (float(v) for v in a)
    bx, by, bw, bh = (float(v) for v in b)
    iw = min(ax + aw, bx + bw) - max(ax, bx)
    ih = min(ay + ah, by + bh) - max(ay, by)
    if iw <= 0 or ih <= 0:
        return 0.0
    inter = iw * ih
    union = aw * ah + bw * bh - inter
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


def keyframe_sizes(
    a: int,
    box_a: XYWH | None,
    b: int,
    box_b: XYWH | None,
    boxes: Mapping[int, MergedBox],
) -> dict[int, MergedBox]:
    """``boxes`` of the segment between keyframes ``a`` and ``b`` (``None``: no keyframe
    there, the head or the tail) with the keyframes' width and height, linear in the frame
    between two, each box keeping its centre and its source."""
    if box_a is None and box_b is None:
        return dict(boxes)
    out = {}
    for f, m in boxes.items():
        if box_a is not None and box_b is not None:
            t = (f - a) / (b - a)
            w, h = _blend(box_a, box_b, t)[2:]
        else:
            w, h = (box_a or box_b)[2:]  # type: ignore[index]
        x, y, bw, bh = m.box
        cx, cy = x + bw / 2.0, y + bh / 2.0
        out[f] = MergedBox((cx - w / 2.0, cy - h / 2.0, float(w), float(h)), m.source)
    return out


def doubtful(p: PassBox, threshold: float) -> bool:
    """The tracker itself says the box may be wrong: failed, re-detected, or a confidence
    below ``threshold`` (no confidence, as CSRT's, is no doubt)."""
    return p.failed or p.redetected or (math.isfinite(p.confidence) and p.confidence < threshold)


def bridge_untrusted(
    a: int,
    box_a: XYWH,
    b: int,
    box_b: XYWH,
    track: Mapping[int, MergedBox],
    forward: Mapping[int, PassBox],
    backward: Mapping[int, PassBox],
    threshold: float = 0.5,
) -> dict[int, MergedBox]:
    """The fallback (see the module doc): ``track`` (the segment's merged frames strictly
    between keyframes ``a`` and ``b``) with every stretch of untrusted frames interpolated
    between the trusted boxes that bound it. Frames no pass reached yet are left out (a
    live segment) and bound no stretch."""
    out = dict(track)

    def untrusted(f: int) -> bool:
        passes = [p for p in (forward.get(f), backward.get(f)) if p is not None]
        return bool(passes) and all(doubtful(p, threshold) for p in passes)

    anchor_f, anchor_box = a, box_a  # the last trusted box so far
    stretch: list[int] = []
    for f in range(a + 1, b + 1):
        if f < b and f not in track:  # not reached yet: nothing to bridge across
            stretch = []
            anchor_f = -1
            continue
        if f < b and untrusted(f):
            stretch.append(f)
            continue
        end_box = box_b if f == b else track[f].box
        if stretch and anchor_f >= 0:
            out.update(interpolate(anchor_f, anchor_box, f, end_box))  # = the stretch
        stretch = []
        anchor_f, anchor_box = f, end_box
    return out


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
    if rule not in ("crossfade", "switch"):
        return _pick(a, b, forward, backward, rule)
    agree = AGREE_IOU if rule == "crossfade" else SWITCH_AGREE_IOU
    out: dict[int, MergedBox] = {}
    stretch: list[int] = []  # switch: consecutive disagreeing frames, pending a switch point
    span = max(1, b - a)

    def settle() -> None:
        if not stretch:
            return
        k = _best_switch(a, span, stretch, forward, backward)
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
        if iou(fw.box, bw.box) >= agree:
            settle()
            out[f] = MergedBox(_blend(fw.box, bw.box, (f - a) / span), "merged")
        elif rule == "switch":
            stretch.append(f)
        else:
            out[f] = MergedBox(fw.box, "forward")
    settle()
    return out


def _best_switch(
    a: int,
    span: int,
    stretch: list[int],
    forward: Mapping[int, PassBox],
    backward: Mapping[int, PassBox],
) -> int:
    """``switch``'s switch: where the summed scores are highest (forward on ``[0, k)``);
    ties keep the forward pass longer."""
    fs = np.array([_score(forward[f], backward[f], 1.0 - (f - a) / span) for f in stretch])
    bs = np.array([_score(backward[f], forward[f], (f - a) / span) for f in stretch])
    gain = np.concatenate([[0.0], np.cumsum(fs)]) + np.concatenate(
        [np.cumsum(bs[::-1])[::-1], [0.0]]
    )
    return len(gain) - 1 - int(np.argmax(gain[::-1]))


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
