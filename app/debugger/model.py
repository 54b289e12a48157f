"""What the debugger shows, as plain data: a run's trace read as it grows, the failure list,
the per-iteration view, ground truth. No viser here (unit-tested without a browser).

**Live following** reads the run's trace file (JSON lines, flushed by the worker after every
frame) from where the last read stopped: complete lines only, so a half-written line is
read on the next poll. A resume rewrites the file (``os.replace``): a new inode or a file
shorter than what was read makes the reader start over. Polling the file (rather than
subscribing to :class:`app.events.EventHub`, which lives on the backend's event loop) is
the simplest robust choice: the trace is the source of truth, a poll costs one ``stat``, and
a debugger opened on a finished run reads the very same file.
"""

from __future__ import annotations

import json
import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.debugger.geometry import XYWH, cxcywh_to_xywh, iou_xywh
from app.groundtruth import (  # noqa: F401  (the ground truth file: owned by app.groundtruth)
    GROUNDTRUTH_FILE,
    load_groundtruth,
    save_groundtruth,
)
from tracker_core.trace import FrameTrace, TraceHeader

log = logging.getLogger(__name__)


class LiveTrace:
    """A run's trace, re-read incrementally by :meth:`refresh` while the run writes it."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.header: TraceHeader | None = None
        self.frames: dict[int, FrameTrace] = {}
        self._offset = 0
        self._inode: int | None = None

    def refresh(self) -> bool:
        """Read what was appended since the last call; True when something changed."""
        try:
            st = os.stat(self.path)
        except FileNotFoundError:
            changed = bool(self.frames) or self.header is not None
            self._reset(None)
            return changed
        changed = False
        if st.st_ino != self._inode or st.st_size < self._offset:
            self._reset(st.st_ino)
            changed = True
        if st.st_size == self._offset:
            return changed
        with open(self.path, "rb") as fh:
            fh.seek(self._offset)
            chunk = fh.read(st.st_size - self._offset)
        cut = chunk.rfind(b"\n") + 1
        if cut == 0:
            return changed
        self._offset += cut
        for line in chunk[:cut].splitlines():
            if line.strip():
                changed |= self._parse(line)
        return changed

    def _reset(self, inode: int | None) -> None:
        self.header = None
        self.frames = {}
        self._offset = 0
        self._inode = inode

    def _parse(self, line: bytes) -> bool:
        try:
            d = json.loads(line)
            if "header" in d:
                self.header = TraceHeader.from_json(d["header"])
            else:
                ft = FrameTrace.from_json(d)
                self.frames[ft.index] = ft
            return True
        except (ValueError, KeyError, TypeError) as exc:
            log.warning("%s: skipping an unreadable trace line (%s)", self.path, exc)
            return False

    @property
    def indices(self) -> list[int]:
        return sorted(self.frames)

    @property
    def threshold(self) -> float:
        if self.header is not None:
            value = self.header.params.get("confidence_threshold")
            if isinstance(value, int | float):
                return float(value)
        return 0.5


# --------------------------------------------------------------------------- failures


@dataclass(frozen=True, slots=True)
class FailureCriteria:
    """When a frame counts as a failure (any one suffices). ``threshold`` None: the run's
    own confidence threshold (``TrackerParams.confidence_threshold``, 0.5)."""

    threshold: float | None = None
    jump: float = 0.5  # centre moved more than this x sqrt(w h) of the previous box ...
    scale_jump: float = 1.5  # ... or its area changed by more than this factor
    iou_floor: float = 0.3  # with ground truth: IoU fell below this from at least it


@dataclass(frozen=True, slots=True)
class Failure:
    frame: int
    reasons: tuple[str, ...]  # "low confidence", "re-detection", "box jump", "IoU collapse"
    confidence: float
    iou: float | None = None

    @property
    def label(self) -> str:
        conf = f"q={self.confidence:.2f}" if math.isfinite(self.confidence) else "q=nan"
        iou = "" if self.iou is None else f" IoU={self.iou:.2f}"
        return f"frame {self.frame}: {', '.join(self.reasons)} ({conf}{iou})"


def _jumped(prev: XYWH, cur: XYWH, c: FailureCriteria) -> bool:
    px, py, pw, ph = prev
    x, y, w, h = cur
    scale = math.sqrt(max(pw * ph, 1e-9))
    dist = math.hypot((x + w / 2) - (px + pw / 2), (y + h / 2) - (py + ph / 2))
    ratio = (w * h) / max(pw * ph, 1e-9)
    return dist > c.jump * scale or ratio > c.scale_jump or ratio < 1 / c.scale_jump


def find_failures(
    frames: dict[int, FrameTrace],
    threshold: float,
    groundtruth: np.ndarray | None = None,
    criteria: FailureCriteria = FailureCriteria(),
    start_frame: int | None = None,
) -> list[Failure]:
    """The frames worth a look, in frame order: final confidence below the threshold,
    re-detection ran, the box jumped from the previous traced frame, or (with ground truth)
    IoU fell below ``iou_floor`` where the previous frame was at or above it. A trace
    whose tracked frames (all but ``start_frame``, the given box, where a peer's trace says
    1.0; a backward pass starts on its last frame) have no finite confidence is a tracker
    that has none (CSRT and the other peers): confidence is no reason there, or every frame
    would be listed."""
    thr = criteria.threshold if criteria.threshold is not None else threshold
    scored = any(math.isfinite(ft.confidence) for i, ft in frames.items() if i != start_frame)
    out: list[Failure] = []
    prev_box: XYWH | None = None
    prev_iou: float | None = None
    prev_index: int | None = None
    for index in sorted(frames):
        ft = frames[index]
        box = cxcywh_to_xywh(ft.box)
        reasons: list[str] = []
        if scored and not ft.confidence >= thr:  # NaN counts as low
            reasons.append("low confidence")
        if ft.redetection is not None:
            reasons.append("re-detection")
        if ft.recheck is not None and ft.recheck.chosen >= 0:
            reasons.append("frame-wide find" if ft.recheck.frame_wide else "recheck move")
        contiguous = prev_index is not None and index == prev_index + 1
        if contiguous and prev_box is not None and _jumped(prev_box, box, criteria):
            reasons.append("box jump")
        iou = None
        if groundtruth is not None and 0 <= index < len(groundtruth):
            gt = groundtruth[index]
            if np.isfinite(gt).all():
                iou = iou_xywh(box, gt)
                was_fine = prev_iou is None or prev_iou >= criteria.iou_floor
                if iou < criteria.iou_floor and was_fine and contiguous:
                    reasons.append("IoU collapse")
        if reasons:
            out.append(Failure(index, tuple(reasons), float(ft.confidence), iou))
        prev_box, prev_iou, prev_index = box, iou, index
    return out


# --------------------------------------------------------------------------- iterations


@dataclass(frozen=True, slots=True)
class IterationView:
    """One refinement step as the debugger draws it."""

    index: int  # 0-based iteration
    count: int  # iterations on this frame
    box_in: XYWH
    box_out: XYWH
    groups: tuple[str, ...]
    actions: tuple[tuple[str, ...], ...]  # per group, the action names
    probabilities: np.ndarray  # (groups, actions)
    chosen: tuple[int, ...]  # per group
    confidence: float  # Confidence-Net score of box_in

    @property
    def chosen_names(self) -> tuple[str, ...]:
        return tuple(self.actions[g][a] for g, a in enumerate(self.chosen))


def iteration_view(header: TraceHeader | None, ft: FrameTrace, k: int) -> IterationView | None:
    """Iteration ``k`` of a traced frame (clamped), or None when the frame has none (the
    initialisation frame)."""
    if not ft.iterations:
        return None
    k = min(max(k, 0), len(ft.iterations) - 1)
    it = ft.iterations[k]
    probs = np.asarray(it.probabilities, dtype=np.float64)
    n_groups, n_actions = probs.shape
    if header is not None and len(header.action_names) == n_groups:
        actions = tuple(tuple(a) for a in header.action_names)
        groups = tuple(header.group_names) if len(header.group_names) == n_groups else ()
    else:
        actions = tuple(tuple(f"a{j}" for j in range(n_actions)) for _ in range(n_groups))
        groups = ()
    if not groups:
        groups = tuple(f"group {g}" for g in range(n_groups))
    return IterationView(
        index=k,
        count=len(ft.iterations),
        box_in=cxcywh_to_xywh(it.box_in),
        box_out=cxcywh_to_xywh(it.box_out),
        groups=groups,
        actions=actions,
        probabilities=probs,
        chosen=tuple(int(a) for a in it.actions),
        confidence=float(it.confidence),
    )


def probability_html(view: IterationView | None) -> str:
    """The iteration's probability table as horizontal bar charts, one per group, the
    chosen action highlighted (plain HTML: no chart library, fast to update)."""
    if view is None:
        return (
            "<div style='font-size:0.8em;opacity:0.7;padding:0 0.75em' data-testid="
            "'probabilities' data-iteration='none'>no refinement on this frame</div>"
        )
    rows = [
        "<div style='font-size:0.78em;line-height:1.35;padding:0 0.75em' "
        "data-testid='probabilities' "
        f"data-iteration='{view.index}'>"
    ]
    for g, group in enumerate(view.groups):
        rows.append(f"<div style='margin-top:4px;font-weight:600'>{_esc(group)}</div>")
        for a, name in enumerate(view.actions[g]):
            p = float(view.probabilities[g, a]) if a < view.probabilities.shape[1] else 0.0
            chosen = a == view.chosen[g]
            colour = "#e8590c" if chosen else "#74c0fc"
            weight = "700" if chosen else "400"
            width = max(0.0, min(100.0, p * 100))
            rows.append(
                "<div style='display:flex;align-items:center;gap:4px'>"
                f"<span style='width:70px;font-weight:{weight}'>{_esc(name)}</span>"
                "<span style='flex:1;background:#eee;height:10px;position:relative'>"
                f"<span style='position:absolute;left:0;top:0;bottom:0;width:{width:.1f}%;"
                f"background:{colour}'></span></span>"
                f"<span style='width:38px;text-align:right;font-weight:{weight}'>{p:.2f}</span>"
                "</div>"
            )
    rows.append("</div>")
    return "".join(rows)


def _esc(text: str) -> str:
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


# --------------------------------------------------------------------------- ground truth
