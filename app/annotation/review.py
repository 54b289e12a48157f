"""Where the annotator should look: frames of the merged track ranked by how likely they
are wrong. Pure: it reads the merged track and the passes behind it.

Each frame that is not a keyframe gets a score in [0, 1] from four signals (the largest
counts; all that fire are listed as ``reasons``):

- ``low_confidence``: the confidence of the pass(es) behind the box is below the
  tracker's threshold: ``0.5 + 0.5 * (threshold - c) / threshold``;
- ``redetection``: the pass failed (1.0) or re-detected (0.8) on this frame;
- ``disagreement``: both passes reached the frame and their boxes overlap little:
  ``1 - IoU`` when IoU < 0.7;
- ``jump``: the merged box moved more than half its size (centre shift > 0.5 sqrt(w h))
  or changed area by more than 1.5x from the frame before: 0.6.

Flagged frames next to each other are one problem: the list has one item per stretch of
consecutive flagged frames (its highest-scoring frame; the first one on a tie), with the
stretch's range, so an annotator inspects a frame per problem rather than every frame of
it. Items are sorted by score, highest first.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

from app.annotation.merge import AGREE_IOU, XYWH, MergedBox, PassBox, iou

JUMP_SHIFT = 0.5
JUMP_AREA = 1.5


@dataclass(frozen=True, slots=True)
class ReviewItem:
    frame: int
    score: float
    reasons: tuple[str, ...]
    first: int  # the stretch of flagged frames this item stands for
    last: int
    box: XYWH
    source: str


@dataclass(slots=True)
class _Flag:
    score: float = 0.0
    reasons: list[str] = field(default_factory=list)

    def add(self, reason: str, score: float) -> None:
        self.reasons.append(reason)
        self.score = max(self.score, min(1.0, score))


def _jumped(prev: XYWH, box: XYWH) -> bool:
    scale = math.sqrt(max(prev[2] * prev[3], 1e-9))
    dx = (box[0] + box[2] / 2) - (prev[0] + prev[2] / 2)
    dy = (box[1] + box[3] / 2) - (prev[1] + prev[3] / 2)
    ratio = (box[2] * box[3]) / max(prev[2] * prev[3], 1e-9)
    return math.hypot(dx, dy) > JUMP_SHIFT * scale or not 1 / JUMP_AREA <= ratio <= JUMP_AREA


def review_list(
    track: Mapping[int, MergedBox],
    forward: Mapping[int, PassBox],
    backward: Mapping[int, PassBox],
    keyframes: set[int],
    threshold: float = 0.5,
) -> list[ReviewItem]:
    """The ranked list (see the module doc). ``forward``/``backward``: every pass box by
    frame (one entry per frame: a frame lies in one segment)."""
    flags: dict[int, _Flag] = {}
    prev: XYWH | None = None
    for f in sorted(track):
        entry = track[f]
        if f in keyframes or entry.source == "user":
            prev = entry.box
            continue
        flag = _Flag()
        used = [p for p in (forward.get(f), backward.get(f)) if p is not None]
        if entry.source == "forward":
            used = [p for p in [forward.get(f)] if p is not None]
        elif entry.source == "backward":
            used = [p for p in [backward.get(f)] if p is not None]
        confs = [p.confidence for p in used if math.isfinite(p.confidence)]
        if confs and min(confs) < threshold:
            flag.add("low_confidence", 0.5 + 0.5 * (threshold - min(confs)) / threshold)
        if any(p.failed for p in used):
            flag.add("redetection", 1.0)
        elif any(p.redetected for p in used):
            flag.add("redetection", 0.8)
        fw, bw = forward.get(f), backward.get(f)
        if fw is not None and bw is not None:
            overlap = iou(fw.box, bw.box)
            if overlap < AGREE_IOU:  # the passes do not agree: the merge took one of them
                flag.add("disagreement", 1.0 - overlap)
        if prev is not None and f - 1 in track and _jumped(prev, entry.box):
            flag.add("jump", 0.6)
        if flag.reasons:
            flags[f] = flag
        prev = entry.box
    items: list[ReviewItem] = []
    run: list[int] = []
    for f in sorted(flags):
        if run and f != run[-1] + 1:
            items.append(_item(run, flags, track))
            run = []
        run.append(f)
    if run:
        items.append(_item(run, flags, track))
    items.sort(key=lambda it: (-it.score, it.frame))
    return items


def _item(run: list[int], flags: Mapping[int, _Flag], track: Mapping[int, MergedBox]) -> ReviewItem:
    best = max(run, key=lambda f: (flags[f].score, -f))
    reasons = tuple(dict.fromkeys(r for f in run for r in flags[f].reasons))
    return ReviewItem(
        frame=best,
        score=round(flags[best].score, 6),
        reasons=reasons,
        first=run[0],
        last=run[-1],
        box=track[best].box,
        source=track[best].source,
    )
