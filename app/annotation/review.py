"""Where the annotator should look: frames of the merged track ranked by how likely they
are wrong. Pure: it reads the merged track and the passes behind it.

**Per pass** (a forward pass belongs to the keyframe before its frames, a backward one to
the keyframe after them), :func:`pass_signals` computes per frame what the tracker's trace
says, counted from the pass's keyframe: its doubt (``1 - confidence``, 1 on a failure),
failure and re-detection, how recently it last doubted (``since_doubt``, decaying over
about 10 frames), the box's size against the keyframe's, the regression's offset from the
refined box, the confidence's drop below its running level, jumps, and more.

**The score** of a pass's box is the larger of

- a logistic model of "IoU < 0.5 with the truth" over the pass signals (:data:`WEIGHTS`,
  :data:`BIAS`), fitted on data/train (``bench/review_signals.py``): the doubt, its
  recency and the size against the keyframe. All signals together rank single frames a
  little better held out, mostly through ones that grow along a pass (doubtful frames so
  far), which put a wrong stretch's later frames before its start; and
- the tracker's own word (:func:`_tracker_says`, the list's rule before the model): a
  failure 1.0, a re-detection 0.8, a confidence ``c`` below the threshold ``0.5 + 0.5
  (threshold - c) / threshold``, a jump (the centre moved more than half the box's size
  or its area changed more than 1.5x from the frame before) 0.6. It keeps the frame where
  the tracker first failed on top: on data/train that brings the list nearer to where
  the box first went wrong than the model alone (``bench/review_signals.py``'s walk).

A frame's score is that of the pass whose box the track shows. Where both passes reached
it and agree (``merged``) both would have to be wrong: the lower score. Where they
disagree (IoU < :data:`app.annotation.merge.AGREE_IOU`) at least one of them is wrong,
the shown one as likely as ``p / (1 - (1 - p) (1 - q))`` (``p`` its score, ``q`` the
other's: an even chance when both look as sure), blended in by how little they overlap;
``reasons`` then hold ``disagreement``.

Frames scoring at least :data:`FLAG` (more likely wrong than right) are listed. Flagged
frames next to each other are one problem: the list has one item per stretch of
consecutive flagged frames (its highest-scoring frame; the first one on a tie), with the
stretch's range, so an annotator inspects a frame per problem rather than every frame of
it. Items are sorted by score, highest first; ``reasons`` name the signals behind the
stretch's frames (:data:`REASON_NAMES`).
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Mapping
from dataclasses import dataclass

from app.annotation.merge import AGREE_IOU, XYWH, MergedBox, PassBox, iou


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
    score: float
    reasons: list[str]


# --------------------------------------------------------------------------- pass signals

#: frames on each side a doubt reaches (``window_doubt``)
WINDOW = 5
#: previous frames whose median confidence is a pass's running level (``confidence_drop``)
LEVEL_FRAMES = 10


def _doubt(p: PassBox, threshold: float) -> float:
    """How much the tracker itself doubts one box: 1 on a failure, else ``1 - confidence``
    (0 without a confidence)."""
    if p.failed:
        return 1.0
    return 1.0 - p.confidence if math.isfinite(p.confidence) else 0.0


def _log_ratio(a: float, b: float) -> float:
    return abs(math.log(max(a, 1e-9) / max(b, 1e-9)))


def pass_signals(
    boxes: Mapping[int, PassBox],
    start: int,
    key_box: XYWH | None,
    step: int = 1,
    threshold: float = 0.5,
) -> dict[int, dict[str, float]]:
    """Per frame of one pass (started on keyframe ``start`` with ``key_box``, going
    ``step`` = +1 forward or -1 backward), the signals that may say its box is wrong, each
    >= 0, larger meaning more suspicious (see the module doc for which ones rank)."""
    order = sorted(boxes, reverse=step < 0)
    out: dict[int, dict[str, float]] = {}
    confs: list[float] = []
    doubts = [_doubt(boxes[f], threshold) for f in order]
    prev: XYWH | None = key_box
    prev_v: tuple[float, float] | None = None
    n_doubtful = 0
    last_doubtful: int | None = None
    for i, f in enumerate(order):
        p = boxes[f]
        box = p.box
        c = p.confidence if math.isfinite(p.confidence) else float("nan")
        s: dict[str, float] = {}
        s["doubt"] = doubts[i]
        s["failed"] = float(p.failed)
        s["redetected"] = float(p.redetected and not p.failed)
        s["regression_offset"] = 0.0 if p.tracked_box is None else 1.0 - iou(p.tracked_box, box)
        finite = [v for v in confs[-LEVEL_FRAMES:] if math.isfinite(v)]
        level = sorted(finite)[len(finite) // 2] if finite else float("nan")
        s["confidence_drop"] = max(0.0, level - c) if math.isfinite(level + c) else 0.0
        s["gap"] = math.log1p(abs(f - start))
        if prev is not None:
            scale = math.sqrt(max(prev[2] * prev[3], 1e-9))
            v = (
                (box[0] + box[2] / 2 - prev[0] - prev[2] / 2) / scale,
                (box[1] + box[3] / 2 - prev[1] - prev[3] / 2) / scale,
            )
            s["jump"] = math.hypot(*v)
            s["acceleration"] = (
                0.0 if prev_v is None else math.hypot(v[0] - prev_v[0], v[1] - prev_v[1])
            )
            s["size_step"] = _log_ratio(box[2] * box[3], prev[2] * prev[3])
            s["held"] = float(box == prev)
            prev_v = v
        else:
            s["jump"] = s["acceleration"] = s["size_step"] = s["held"] = 0.0
        if key_box is not None:
            s["size_key"] = _log_ratio(box[2] * box[3], key_box[2] * key_box[3])
            s["aspect_key"] = _log_ratio(
                box[2] / max(box[3], 1e-9), key_box[2] / max(key_box[3], 1e-9)
            )
        else:
            s["size_key"] = s["aspect_key"] = 0.0
        doubtful_here = p.failed or p.redetected or (math.isfinite(c) and c < threshold)
        if doubtful_here:
            n_doubtful += 1
            last_doubtful = i
        s["doubts_before"] = math.log1p(n_doubtful)
        s["since_doubt"] = 0.0 if last_doubtful is None else math.exp(-(i - last_doubtful) / 10)
        s["window_doubt"] = max(doubts[max(0, i - WINDOW) : i + WINDOW + 1])
        out[f] = s
        confs.append(c)
        prev = box
    return out


#: the ranking: a logistic model of "this pass's box has IoU < 0.5 with the truth" over
#: :func:`pass_signals`, fitted on data/train (``bench/review_signals.py``); signal ->
#: weight, and the bias
WEIGHTS: dict[str, float] = {"doubt": 1.86, "since_doubt": 2.89, "size_key": 0.66}
BIAS = -2.81
#: frames whose score reaches this are flagged (listed)
FLAG = 0.5
#: a signal whose term adds at least this much to the log-odds is named in ``reasons``
REASON_LOGIT = 1.0
REASONS = {
    "doubt": "low_confidence",
    "failed": "redetection",
    "redetected": "redetection",
    "size_key": "size_change",
    "aspect_key": "size_change",
    "size_step": "jump",
    "jump": "jump",
    "acceleration": "jump",
    "held": "held",
    "gap": "far_from_keyframe",
    "doubts_before": "doubt_earlier",
    "since_doubt": "doubt_earlier",
    "window_doubt": "doubt_earlier",
    "confidence_drop": "confidence_drop",
    "regression_offset": "regression_offset",
}


#: every name ``reasons`` may hold
REASON_NAMES = frozenset(REASONS.values()) | {"low_confidence", "disagreement"}


def signal_score(s: Mapping[str, float]) -> float:
    """The probability the ranking gives a pass's box of being wrong."""
    z = BIAS + sum(w * s.get(n, 0.0) for n, w in WEIGHTS.items())
    return 1.0 / (1.0 + math.exp(-max(-50.0, min(50.0, z))))


def _tracker_says(s: Mapping[str, float], threshold: float) -> tuple[float, list[str]]:
    """The tracker's own word on one box (the list's rule before the model): a failure
    1.0, a re-detection 0.8, a confidence c below the threshold ``0.5 + 0.5 (threshold -
    c) / threshold``, a jump (the centre moved more than half the box's size, or its area
    changed by more than 1.5x) 0.6."""
    score, why = 0.0, []
    if s["failed"]:
        score, why = 1.0, ["redetection"]
    elif s["redetected"]:
        score, why = 0.8, ["redetection"]
    c = 1.0 - s["doubt"]
    if not s["failed"] and c < threshold:
        score = max(score, 0.5 + 0.5 * (threshold - c) / threshold)
        why.append("low_confidence")
    if s["jump"] > 0.5 or s["size_step"] > math.log(1.5):
        score = max(score, 0.6)
        why.append("jump")
    return score, why


def _reasons(s: Mapping[str, float], at_least_one: bool) -> list[str]:
    """The model's signals that add at least :data:`REASON_LOGIT` (``at_least_one``: else
    its largest term)."""
    terms = sorted(((w * s.get(n, 0.0), n) for n, w in WEIGHTS.items()), reverse=True)
    named = [n for t, n in terms if t >= REASON_LOGIT]
    if not named and at_least_one:
        named = [terms[0][1]]
    return list(dict.fromkeys(REASONS.get(n, n) for n in named))


def _pass_scores(
    boxes: Mapping[int, PassBox],
    keys: list[int],
    key_boxes: Mapping[int, XYWH],
    step: int,
    threshold: float,
) -> dict[int, tuple[float, list[str]]]:
    """Per frame of all passes of one direction (one pass per segment): its score and the
    signals behind it; a forward box belongs to the pass of the keyframe before it, a
    backward one to the pass of the keyframe after it."""
    by_start: dict[int, dict[int, PassBox]] = {}
    key_set = set(keys)
    for f, p in boxes.items():
        if f in key_set:
            continue
        i = bisect.bisect_left(keys, f)
        start = (
            (keys[i - 1] if i > 0 else None) if step > 0 else (keys[i] if i < len(keys) else None)
        )
        if start is None:
            continue
        by_start.setdefault(start, {})[f] = p
    out: dict[int, tuple[float, list[str]]] = {}
    for start, passes in by_start.items():
        for f, sig in pass_signals(passes, start, key_boxes.get(start), step, threshold).items():
            score = signal_score(sig)
            said, why = _tracker_says(sig, threshold)
            if said > score:
                score, reasons = said, why + [r for r in _reasons(sig, False) if r not in why]
            else:
                reasons = _reasons(sig, True)
            out[f] = (score, reasons)
    return out


def frame_scores(
    track: Mapping[int, MergedBox],
    forward: Mapping[int, PassBox],
    backward: Mapping[int, PassBox],
    keyframes: set[int],
    threshold: float = 0.5,
) -> dict[int, tuple[float, list[str]]]:
    """Every tracked frame's score (the probability its box is wrong, see the module doc)
    and the reasons behind it; keyframes and frames no pass reached are left out."""
    keys = sorted(keyframes)
    key_boxes = {k: track[k].box for k in keys if k in track}
    fs = _pass_scores(forward, keys, key_boxes, 1, threshold)
    bs = _pass_scores(backward, keys, key_boxes, -1, threshold)
    out: dict[int, tuple[float, list[str]]] = {}
    for f in sorted(track):
        entry = track[f]
        if f in keyframes or entry.source == "user":
            continue
        fw, bw = fs.get(f), bs.get(f)
        shown, other = (bw, fw) if entry.source == "backward" else (fw, bw)
        if shown is None:
            continue
        score, reasons = shown[0], list(shown[1])
        if other is not None:
            if entry.source == "merged":  # the passes agree: both would have to be wrong
                score = min(score, other[0])
            overlap = iou(forward[f].box, backward[f].box)
            if overlap < AGREE_IOU:
                # at least one of them is wrong: the shown one, as likely as its own score
                # says against the other's (an even chance when both look as sure)
                d = 1.0 - overlap / AGREE_IOU
                either = 1.0 - (1.0 - shown[0]) * (1.0 - other[0])
                score = (1 - d) * score + d * shown[0] / max(either, 1e-12)
                reasons.append("disagreement")
        out[f] = (score, reasons)
    return out


def review_list(
    track: Mapping[int, MergedBox],
    forward: Mapping[int, PassBox],
    backward: Mapping[int, PassBox],
    keyframes: set[int],
    threshold: float = 0.5,
) -> list[ReviewItem]:
    """The ranked list (see the module doc). ``forward``/``backward``: every pass box by
    frame (one entry per frame: a frame lies in one segment)."""
    flags = {
        f: _Flag(score, reasons)
        for f, (score, reasons) in frame_scores(
            track, forward, backward, keyframes, threshold
        ).items()
        if score >= FLAG
    }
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
    top = flags[best].score
    reasons = tuple(dict.fromkeys(r for f in run for r in flags[f].reasons))
    return ReviewItem(
        frame=best,
        score=round(top, 6),
        reasons=reasons,
        first=run[0],
        last=run[-1],
        box=track[best].box,
        source=track[best].source,
    )
