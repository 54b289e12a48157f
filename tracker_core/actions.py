"""Box refinements as data (thesis 3.5.1, SPEC section 1).

MT mode: three non-conflicting groups, each with a null action; one action per group is
applied at every iteration. ST mode: ADNet's 11 single actions, one per iteration.
The step is ``sigma`` times the size of the box the action is applied to (the box of the
previous iteration), 0.03 in the thesis.

Labels for training come from the same definitions: for a sample box and a reference box,
the label of a group is the action of that group whose result overlaps the reference most;
ties go to the null action so a perfect box is labelled "stay". The thesis says "highest
IoU" without saying what the other groups do meanwhile. With the plain 2-D IoU (other
groups null) a diagonally displaced box of the right size is labelled "enlarge" (growing
covers more of the target), so the scale head learns to grow whenever the shift heads are
unsure and the box runs away; we measured exactly that. We therefore score each group on
its own dimensions, which is what makes the groups non-conflicting: horizontal actions by
the IoU of the x-intervals, vertical by the y-intervals, scale by the IoU of the boxes
centred on each other (size only). For a box displaced along one axis this is the same as
the 2-D IoU; ST labels (one action for everything) use the plain 2-D IoU, as ADNet does.
"""

from __future__ import annotations

from enum import IntEnum
from typing import Literal

import numpy as np

from tracker_core.boxes import MIN_SIZE, iou_cxcywh

SIGMA = 0.03
Mode = Literal["mt", "st"]


class HShift(IntEnum):
    LEFT = 0
    RIGHT = 1
    NONE = 2


class VShift(IntEnum):
    UP = 0
    DOWN = 1
    NONE = 2


class Scale(IntEnum):
    ENLARGE = 0
    REDUCE = 1
    NONE = 2


#: The MT groups in the order of the network's heads (fc6, fc7, fc8).
GROUPS: tuple[type[IntEnum], ...] = (HShift, VShift, Scale)
GROUP_NAMES = ("horizontal", "vertical", "scale")
NULL_ACTION = 2  # index of NONE in every group
N_COMPOSITE = 3 ** len(GROUPS)  # 27 composite transformations


class STAction(IntEnum):
    """ADNet's single actions (our order; ADNet interleaves the double shifts)."""

    LEFT = 0
    RIGHT = 1
    UP = 2
    DOWN = 3
    LEFT2 = 4
    RIGHT2 = 5
    UP2 = 6
    DOWN2 = 7
    ENLARGE = 8
    REDUCE = 9
    STOP = 10


# Per-action multipliers of sigma: (dx in units of w, dy in units of h, log-free scale sign).
_MT_DELTA = {
    0: np.array([[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]),  # HShift -> dx
    1: np.array([[0.0, -1.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.0]]),  # VShift -> dy
    2: np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [0.0, 0.0, 0.0]]),  # Scale -> ds
}
_ST_DELTA = np.array(
    [
        [-1.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [0.0, -1.0, 0.0],
        [0.0, 1.0, 0.0],
        [-2.0, 0.0, 0.0],
        [2.0, 0.0, 0.0],
        [0.0, -2.0, 0.0],
        [0.0, 2.0, 0.0],
        [0.0, 0.0, 1.0],
        [0.0, 0.0, -1.0],
        [0.0, 0.0, 0.0],
    ]
)


def _apply_delta(boxes: np.ndarray, delta: np.ndarray, sigma: float) -> np.ndarray:
    """``delta`` (N, 3): steps in x (units of w), y (units of h), size (units of w/h)."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    out = b.copy()
    out[:, 0] += delta[:, 0] * sigma * b[:, 2]
    out[:, 1] += delta[:, 1] * sigma * b[:, 3]
    factor = 1.0 + delta[:, 2] * sigma
    out[:, 2] = np.maximum(b[:, 2] * factor, MIN_SIZE)
    out[:, 3] = np.maximum(b[:, 3] * factor, MIN_SIZE)
    return out


def apply_mt(boxes: np.ndarray, actions: np.ndarray, sigma: float = SIGMA) -> np.ndarray:
    """Apply one action per group. ``boxes`` (N, 4) cxcywh, ``actions`` (N, 3) ints."""
    acts = np.asarray(actions, dtype=np.int64).reshape(-1, len(GROUPS))
    delta = sum(_MT_DELTA[g][acts[:, g]] for g in range(len(GROUPS)))
    return _apply_delta(boxes, np.asarray(delta), sigma)


def apply_st(boxes: np.ndarray, actions: np.ndarray, sigma: float = SIGMA) -> np.ndarray:
    """Apply one ADNet action per box. ``actions`` (N,) ints; STOP leaves the box."""
    acts = np.asarray(actions, dtype=np.int64).reshape(-1)
    return _apply_delta(boxes, _ST_DELTA[acts], sigma)


def is_stop(mode: Mode, actions: np.ndarray) -> bool:
    """True when the chosen actions end the refinement loop for this frame."""
    acts = np.asarray(actions).reshape(-1)
    if mode == "mt":
        return bool(np.all(acts == NULL_ACTION))
    return bool(acts[0] == STAction.STOP)


def apply(mode: Mode, boxes: np.ndarray, actions: np.ndarray, sigma: float = SIGMA) -> np.ndarray:
    return apply_mt(boxes, actions, sigma) if mode == "mt" else apply_st(boxes, actions, sigma)


def action_names(mode: Mode) -> tuple[tuple[str, ...], ...]:
    """Names of the actions of each head, for traces and UIs."""
    if mode == "mt":
        return tuple(tuple(a.name.lower() for a in g) for g in GROUPS)
    return (tuple(a.name.lower() for a in STAction),)


def _best_with_null_ties(ious: np.ndarray, null: int) -> np.ndarray:
    """argmax over the last axis, preferring ``null`` unless another action is strictly better."""
    best = np.argmax(ious, axis=-1)
    null_iou = ious[..., null]
    best_iou = np.take_along_axis(ious, best[..., None], axis=-1)[..., 0]
    return np.where(best_iou > null_iou + 1e-12, best, null)


def _interval_iou(c: np.ndarray, size: np.ndarray, ref_c: float, ref_size: float) -> np.ndarray:
    inter = np.clip(
        np.minimum(c + size / 2, ref_c + ref_size / 2)
        - np.maximum(c - size / 2, ref_c - ref_size / 2),
        0,
        None,
    )
    return inter / (size + ref_size - inter)


def group_iou(group: int, boxes: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """(N,) overlap of ``boxes`` with ``reference`` on the dimensions ``group`` acts on."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    r = np.asarray(reference, dtype=np.float64).reshape(4)
    if group == 0:
        return _interval_iou(b[:, 0], b[:, 2], r[0], r[2])
    if group == 1:
        return _interval_iou(b[:, 1], b[:, 3], r[1], r[3])
    centred = b.copy()
    centred[:, :2] = r[:2]
    return iou_cxcywh(centred, r.reshape(1, 4))


def mt_labels(samples: np.ndarray, reference: np.ndarray, sigma: float = SIGMA) -> np.ndarray:
    """Multiple 1-hot labels: (N, 3) action index per group for each sample box."""
    s = np.asarray(samples, dtype=np.float64).reshape(-1, 4)
    n, k = len(s), len(GROUPS)
    # every (group, action) pair applied to every sample in one batch: row (g * 3 + a) * n + i
    acts = np.full((k, 3, n, k), NULL_ACTION)
    for g in range(k):
        acts[g, :, :, g] = np.arange(3)[:, None]
    moved = apply_mt(np.tile(s, (3 * k, 1)), acts.reshape(-1, k), sigma).reshape(k, 3 * n, 4)
    labels = np.empty((n, k), dtype=np.int64)
    for g in range(k):
        ious = group_iou(g, moved[g], reference).reshape(3, n).T
        labels[:, g] = _best_with_null_ties(ious, NULL_ACTION)
    return labels


def st_labels(samples: np.ndarray, reference: np.ndarray, sigma: float = SIGMA) -> np.ndarray:
    """ADNet-style labels: (N,) the single action whose result overlaps the reference most."""
    s = np.asarray(samples, dtype=np.float64).reshape(-1, 4)
    ref = np.asarray(reference, dtype=np.float64).reshape(1, 4)
    ious = np.stack(
        [iou_cxcywh(apply_st(s, np.full(len(s), a), sigma), ref) for a in STAction], axis=1
    )
    return _best_with_null_ties(ious, int(STAction.STOP))


def composite_index(actions: np.ndarray) -> np.ndarray:
    """(N, 3) per-group actions -> (N,) composite label in [0, 27)."""
    a = np.asarray(actions, dtype=np.int64).reshape(-1, len(GROUPS))
    return a[:, 0] * 9 + a[:, 1] * 3 + a[:, 2]


def composite_actions(index: np.ndarray) -> np.ndarray:
    """(N,) composite labels -> (N, 3) per-group actions."""
    i = np.asarray(index, dtype=np.int64).reshape(-1)
    return np.stack([i // 9, (i // 3) % 3, i % 3], axis=1)
