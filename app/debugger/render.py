"""What a tab shows for its current (video, frame, iteration, runs): the frame, the box
overlays, the frame's text, the probability table and the confidence curve.

Colours on the frame: cyan the run's final box, orange the selected iteration's input box
and magenta its output box (thin grey: every step of the frame), green ground truth,
yellow the compared run, white the box you dragged (the one a run or correction uses), red
the box a keyframe on this frame rejected (``AnnotationRecord.rejected``), re-detection
candidates blue (low score) to red (high) with the chosen one in white; a recheck's
candidates (``recheck_interval``) the same way by the reference model's score.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import numpy as np

from app.debugger.geometry import (
    XYWH,
    cxcywh_to_xywh,
    cxcywh_to_xywh_array,
    iou_xywh,
    score_colors,
)
from app.debugger.model import iteration_view, probability_html

if TYPE_CHECKING:
    from app.debugger.session import Session

SCORE_BINS = 5  # colour classes of re-detection candidates
# a frame-wide search scores over a thousand boxes on a 640x480 frame: drawn all, their grid
# hides the image; the highest-scored this many (and the chosen one) are drawn
MAX_CANDIDATES_DRAWN = 200
CYAN = (0, 200, 255)
ORANGE = (255, 150, 0)
MAGENTA = (255, 0, 255)
GREY = (170, 170, 170)
GREEN = (40, 220, 60)
YELLOW = (255, 230, 0)
WHITE = (255, 255, 255)
PINK = (255, 120, 190)
RED = (255, 40, 40)


def render(s: Session) -> None:
    """Bring the tab's view up to date (call under ``s.lock``)."""
    if s.video is None or not s.scene.ready:
        return
    t0 = time.perf_counter()
    panel, draw = s.panel, s.scene.draw
    with s.lock, s.client.atomic():
        video, i = s.video, s.frame
        key = (video.id, i)
        if s.scene.shown != key:  # iteration steps keep the frame
            s.scene.show_jpeg(key, s.services.frames.jpeg(video, i))
        ft = None if s.trace is None else s.trace.frames.get(i)
        _draw_run(s, ft)
        gt = s.gt_box(i)
        draw("groundtruth", [] if gt is None else [gt], GREEN, 1.5)
        cmp_ft = None if s.compare_trace is None else s.compare_trace.frames.get(i)
        cmp_box = None if cmp_ft is None else cxcywh_to_xywh(cmp_ft.box)
        draw("compare", [] if cmp_box is None else [cmp_box], YELLOW, 2.0)
        draw("selection", [] if s.selection is None else [s.selection], WHITE, 1.0)
        keyframe = s.services.store.get_annotation(video.id, i)
        rejected = None if keyframe is None else keyframe.rejected
        draw("rejected", [] if rejected is None else [rejected], RED, 1.5)
        panel.frame_info.content = frame_text(s, ft, gt, cmp_ft, cmp_box, rejected)
        move_curve_marker(s)
        # Written last: the page shows "frame N" once the whole update has arrived.
        shown = s.iteration_shown if ft is not None else None
        step = "" if shown is None else f" · iteration {shown.index + 1} / {shown.count}"
        panel.status.content = f"frame {i} / {video.frames - 1}{step}"
    s.render_seconds.append(time.perf_counter() - t0)
    del s.render_seconds[:-1000]


def _draw_run(s: Session, ft: Any) -> None:
    draw, panel = s.scene.draw, s.panel
    if ft is None:
        for layer in ("final", "refined", "predicted", "steps", "iter_in", "iter_out"):
            draw(layer, [], WHITE, 1.0)
        _draw_candidates(s, None, None, -1)
        with s.quiet():
            panel.iter_slider.disabled = True
        panel.probabilities.content = probability_html(None)
        return
    draw("final", [cxcywh_to_xywh(ft.box)], CYAN, 2.0)
    # the refinement's own result, where box regression moved the final box off it
    refined = ft.tracked_box
    draw("refined", [] if refined is None else [cxcywh_to_xywh(refined)], WHITE, 1.0)
    # where the motion prior started the search (the last box moved by the velocity)
    predicted = ft.predicted_box
    draw("predicted", [] if predicted is None else [cxcywh_to_xywh(predicted)], PINK, 1.0)
    header = None if s.trace is None else s.trace.header
    n = len(ft.iterations)
    k = n - 1 if s.iteration < 0 or s.iteration >= n else s.iteration
    view = iteration_view(header, ft, k)
    with s.quiet():
        panel.iter_slider.max = max(1, n - 1)
        panel.iter_slider.value = max(0, k)
        panel.iter_slider.disabled = n <= 1
    if view is None:
        draw("steps", [], GREY, 1.0)
        draw("iter_in", [], ORANGE, 1.5)
        draw("iter_out", [], MAGENTA, 2.5)
    else:
        steps = [cxcywh_to_xywh(it.box_out) for it in ft.iterations]
        draw("steps", steps, GREY, 1.0)
        draw("iter_in", [view.box_in], ORANGE, 1.5)
        draw("iter_out", [view.box_out], MAGENTA, 2.5)
    panel.probabilities.content = probability_html(view)
    # both only where a frame-wide search followed a failed re-detection: the later one
    red, rc = ft.redetection, ft.recheck
    if rc is not None:
        _draw_candidates(s, rc.candidates, rc.reference_scores, rc.chosen)
    elif red is not None:
        _draw_candidates(s, red.candidates, red.scores, max(red.chosen, 0))
    else:
        _draw_candidates(s, None, None, -1)
    s.iteration_shown = view


def _draw_candidates(s: Session, candidates: Any, scores: Any, chosen: int) -> None:
    """Candidates in :data:`SCORE_BINS` layers, one colour each (blue: low score, red:
    high; per-vertex colours came out washed-out), the chosen one (if >= 0) white; of more
    than :data:`MAX_CANDIDATES_DRAWN`, the highest-scored that many."""
    draw = s.scene.draw
    if candidates is None or len(scores) == 0:
        for b in range(SCORE_BINS):
            draw(f"candidates{b}", [], WHITE, 1.5)
        draw("chosen", [], WHITE, 3.0)
        return
    scores = np.nan_to_num(np.asarray(scores, dtype=np.float64), nan=0.0)
    if len(scores) > MAX_CANDIDATES_DRAWN:
        keep = np.argsort(-scores, kind="stable")[:MAX_CANDIDATES_DRAWN]
        if chosen >= 0 and chosen not in keep:
            keep = np.append(keep, chosen)
        chosen = int(np.flatnonzero(keep == chosen)[0]) if chosen >= 0 else -1
        candidates, scores = np.asarray(candidates)[keep], scores[keep]
    boxes = cxcywh_to_xywh_array(candidates)
    bins = np.clip((scores * SCORE_BINS).astype(int), 0, SCORE_BINS - 1)
    colours = score_colors((np.arange(SCORE_BINS) + 0.5) / SCORE_BINS)
    for b in range(SCORE_BINS):
        members = [tuple(float(v) for v in box) for box in boxes[bins == b]]
        colour = tuple(int(c) for c in colours[b])
        draw(f"candidates{b}", members, colour, 1.5)  # type: ignore[arg-type]
    picked = [] if chosen < 0 else [tuple(float(v) for v in boxes[min(chosen, len(boxes) - 1)])]
    draw("chosen", picked, WHITE, 3.0)  # type: ignore[arg-type]


def frame_text(
    s: Session,
    ft: Any,
    gt: XYWH | None,
    cmp_ft: Any,
    cmp_box: XYWH | None,
    rejected: XYWH | None = None,
) -> str:
    lines: list[str] = []
    if ft is None:
        lines.append("not traced by the selected run" if s.trace is not None else "")
    else:
        box = cxcywh_to_xywh(ft.box)
        view = s.iteration_shown
        lines.append(
            f"q={ft.confidence:.3f} · {len(ft.iterations)} iteration(s)"
            + (" · **FAILED**" if ft.failed else "")
            + (" · re-detection" if ft.redetection is not None else "")
        )
        lines.append("box " + ", ".join(f"{v:.1f}" for v in box))
        refined = ft.tracked_box
        if refined is not None:
            xywh = cxcywh_to_xywh(refined)
            lines.append("regressed from refined box " + ", ".join(f"{v:.1f}" for v in xywh))
        if ft.predicted_box is not None:
            dx, dy = ft.predicted_box[:2] - ft.start_box[:2]
            lines.append(f"search started {dx:+.1f}, {dy:+.1f} px from the last box (motion)")
        lost_dx, lost_dy = ft.box[:2] - ft.start_box[:2]
        if ft.failed and (lost_dx or lost_dy):  # lost_follow: not held
            lines.append(f"lost: the box moved {lost_dx:+.1f}, {lost_dy:+.1f} px from the last one")
        if view is not None:
            pairs = zip(view.groups, view.chosen_names, strict=True)
            chosen = ", ".join(f"{g}={a}" for g, a in pairs)
            lines.append(
                f"iteration {view.index + 1}/{view.count}: {chosen} (q_in={view.confidence:.2f})"
            )
        if ft.redetection is not None and len(ft.redetection.scores):
            red = ft.redetection
            best = min(max(red.chosen, 0), len(red.scores) - 1)
            lines.append(
                f"re-detection: {len(red.scores)} candidates, chosen #{best} "
                f"score {float(red.scores[best]):.2f}, search x{red.search_scale:.2f}"
            )
        lines.extend(_recheck_text(ft))
        if ft.update is not None:
            u = ft.update
            lines.append(
                f"update: {u.reason} from {u.memory} memory ({u.memory_frames} frames, "
                f"{u.positives}+/{u.negatives}-)"
                + (f", collected on frame {ft.index - u.lag_frames}" if u.lag_frames else "")
            )
        if gt is not None:
            lines.append(f"IoU with ground truth {iou_xywh(box, gt):.2f}")
        if cmp_ft is not None and cmp_box is not None:
            lines.append(
                f"compared run: q={cmp_ft.confidence:.3f}, IoU between runs "
                f"{iou_xywh(box, cmp_box):.2f}"
            )
    if rejected is not None:
        lines.append(
            "rejected box (red) "
            + ", ".join(f"{v:.1f}" for v in rejected)
            + ": a keyframe replaced it here, and TIMR runs learn it as a negative"
        )
    return "  \n".join(x for x in lines if x)


def _recheck_text(ft: Any) -> list[str]:
    """What the reference model said of the box, and what its recheck (or, on a failed
    frame, its frame-wide search) did."""
    lines = []
    if ft.reference_confidence is not None:
        lines.append(f"reference model: {ft.reference_confidence:.2f}")
    rc = ft.recheck
    if rc is None or not len(rc.scores):
        return lines
    best = int(np.argmax(rc.reference_scores))
    frame_wide = rc.frame_wide
    if frame_wide:
        head = f"frame-wide search over {len(rc.scores)} candidates: "
    else:
        head = f"recheck over {len(rc.scores)} candidates (±{rc.search_scale:g} sides): "
    if rc.chosen >= 0:
        k = rc.chosen
        tail = (
            f"{'**found the target** at' if frame_wide else '**moved** to'} #{k}, "
            f"q={float(rc.scores[k]):.2f}, reference {float(rc.reference_scores[k]):.2f}"
        )
    elif rc.confirmed:
        tail = f"the reference finds the target at the box ({float(rc.reference_scores[best]):.2f})"
    elif rc.sightings:
        tail = (
            f"the reference sees the target elsewhere ({float(rc.reference_scores[best]):.2f}; "
            f"{rc.sightings} recheck(s) in a row)"
        )
    else:
        tail = f"nothing both accept (best reference {float(rc.reference_scores[best]):.2f})"
    return [*lines, head + tail]


def update_curve(s: Session) -> None:
    """The confidence (and compared run, IoU with ground truth) curve of the whole run."""
    if s.video is None:
        return
    n = max(2, s.video.frames)
    x = np.arange(n, dtype=np.float64)
    conf = np.full(n, np.nan)
    if s.trace is not None:
        for i, ft in s.trace.frames.items():
            if 0 <= i < n:
                conf[i] = ft.confidence
    other = np.full(n, np.nan)
    if s.compare_trace is not None:
        for i, ft in s.compare_trace.frames.items():
            if 0 <= i < n:
                other[i] = ft.confidence
    iou = np.full(n, np.nan)
    gt = s.groundtruth
    if s.trace is not None and gt is not None:
        for i, ft in s.trace.frames.items():
            if 0 <= i < min(n, len(gt)) and np.isfinite(gt[i]).all():
                iou[i] = iou_xywh(cxcywh_to_xywh(ft.box), gt[i])
    s.curve_data = (x, conf, other, iou)
    move_curve_marker(s)


def move_curve_marker(s: Session) -> None:
    if s.curve_data is None:
        update_curve(s)
        return
    x, conf, other, iou = s.curve_data
    marker = np.full(len(x), np.nan)
    if 0 <= s.frame < len(x):
        marker[s.frame] = conf[s.frame] if np.isfinite(conf[s.frame]) else 0.0
    s.panel.curve.data = (x, conf, other, iou, marker)
