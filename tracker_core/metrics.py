"""Tracking metrics: OTB one-pass evaluation and VOT supervised (re-initialising) maths.

Pure functions on ``(N, 4)`` float64 ``xywh`` arrays (top-left corner and size, continuous
pixels, see :mod:`tracker_core.boxes`). A NaN row in the ground truth means "no ground truth
on that frame". Thresholds are parameters (defaults: the published protocols); nothing here
knows a dataset's name.

One-pass evaluation (OTB, and the success / precision / normalised precision that LaSOT
and GOT-10k report) follows the got10k toolkit, version 0.1.3 on PyPI:

* IoU per frame: ``got10k.utils.metrics.rect_iou`` (unbounded):
  ``inter / (union + eps)`` clipped to ``[0, 1]``, ``eps = np.finfo(float).eps``.
* Centre error: ``got10k.utils.metrics.center_error``. got10k places the centre at
  ``x + (w - 1) / 2`` (a 1-based pixel-index habit); we use the continuous centre
  ``x + w / 2``. The ``-1/2`` shifts both centres by the same amount, so the *error* (a
  difference of centres) is the same number either way; the cross-check tests pin it.
* Success curve: ``ExperimentOTB._calc_curves`` -- fraction of frames with
  ``IoU > t`` (strict) for ``t`` in ``np.linspace(0, 1, 21)``. Because IoU never exceeds 1,
  the last point is always 0, so a perfect tracker scores ``AUC = 20 / 21``, not 1.
  AUC ("success score") is the plain mean of the 21 points.
* Precision curve: fraction of frames with ``centre error <= t`` (non-strict) for ``t`` in
  ``0, 1, ..., 50`` pixels; "precision score" is the value at 20 px (index 20).
* Normalised precision: as got10k's ``ExperimentLaSOT`` (got10k on GitHub after 0.1.3; the
  PyPI release has no such function): the centre offset is divided, per axis, by the
  ground-truth width / height (each clamped to at least 1 px), its Euclidean norm is
  compared with ``<=`` to ``np.linspace(0, 0.5, 51)``; the score is the value at 0.2
  (index 20). This is LaSOT's definition (pytracking computes the same for boxes of 1 px
  or more); it makes the score independent of the target's scale.
* Frames without ground truth are **masked**: left out of numerator and denominator. This
  is what got10k's LaSOT and GOT-10k experiments do (``valid = ~isnan(anno).any(1)``);
  got10k's OTB experiment has no such mask (its NaN IoUs fail every threshold and count as
  misses), but OTB's own annotations have a box on every frame, so masking changes nothing
  there. A predicted NaN row (the tracker gave nothing) on a frame *with* ground truth is a
  miss at every threshold, as in got10k.
* got10k's report overwrites the prediction of frame 0 with the ground truth; here frame 0
  is scored as given (a runner reports its initial box there).
* A set of sequences scores the mean of the per-sequence curves, each sequence weighing
  the same whatever its length (``ExperimentOTB.report``); the set's AUC is the mean of
  the mean curve, which equals the mean of the per-sequence AUCs.

Supervised protocol (VOT2013-VOT2019 "baseline" experiment) follows vot-toolkit 0.9.0
(``vot/analysis/supervised.py``, the same maths as 0.7.4; ``vot/experiment/multirun.py``):

* A run is a :class:`SupervisedRun`: boxes plus the frames of (re)initialisations and of
  failures. A failure is a frame where the tracker's IoU is 0 (vot's
  ``failure_overlap = 0``, ``overlap <= 0``); the tracker is re-initialised
  ``skip_after_failure`` frames later (vot's ``skip_initialize``, 5 in VOT stacks), see
  :func:`next_init`.
* Per-frame overlap (:func:`supervised_overlaps`): IoU on frames the tracker reported; 0 on
  frames vot records as special regions (the (re)initialisation frame, the failure frame,
  frames while the tracker is stopped). vot rasterises regions to pixels (and clips them to
  the image when ``bounded``); boxes-only here, we use the continuous IoU above, which is
  the same number for integer boxes inside the image. Clip boxes to the frame beforehand
  to get vot's ``bounded`` behaviour.
* Accuracy (:func:`accuracy`): vot's ``compute_accuracy`` -- mean overlap over the frames
  the tracker reported, leaving out failure frames and the ``burnin`` frames starting at
  each (re)initialisation (the init frame itself is the first of them); 0.0 when no frame
  is left, as vot. One difference: the init frame is always left out, also for
  ``burnin=0`` (vot would count it with overlap 0).
* Robustness (:func:`robustness`): the number of failures (vot's ``count_failures``);
  :func:`failure_rate` per 100 frames and :func:`reliability` (vot's AR-plot
  ``exp(-sensitivity * failures / frames)``, sensitivity 30) are derived from it.
* EAO (:func:`eao_fragments`, :func:`eao_curve`, :func:`eao_score`): vot's ``EAOCurve`` and
  ``compute_eao_curve``. A run is cut at its failures into fragments ``[init_i, fail_i)``;
  the part after the last (re)initialisation, if it did not fail, is a fragment running to
  the end of the sequence. Fragments that end in a failure are padded with zeros to the
  longest fragment and count at every length; fragments that reached the end count only up
  to their own length. Every fragment weighs 1. ``curve[L]`` (``L >= 1``) is the mean over
  counted fragments of their average overlap on frames ``1..L`` after the init frame
  (``curve[0]`` is the init frame's overlap, 0). The EAO score is
  ``mean(curve[low : high + 1])`` (interval inclusive; like numpy slicing, the part past
  the curve's end is simply absent).
* Frames without ground truth: left out of accuracy, and dropped from EAO fragments (the
  fragment is the run of overlaps on the frames that have ground truth). vot's VOT
  sequences have ground truth on every frame, so this changes nothing there. A
  (re)initialisation needs ground truth on its frame.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

#: IoU thresholds of the success curve (got10k ``ExperimentOTB``: ``nbins_iou = 21``).
SUCCESS_THRESHOLDS = np.linspace(0.0, 1.0, 21)
#: Centre-error thresholds of the precision curve, pixels (got10k: ``nbins_ce = 51``).
PRECISION_THRESHOLDS = np.arange(0, 51, dtype=np.float64)
#: Normalised centre-error thresholds (got10k ``ExperimentLaSOT``: ``nbins_nce = 51``).
NORM_PRECISION_THRESHOLDS = np.linspace(0.0, 0.5, 51)
#: Threshold that precision@20 reads (pixels).
PRECISION_AT = 20.0
#: Threshold that normalised precision@0.2 reads.
NORM_PRECISION_AT = 0.2

_EPS = float(np.finfo(float).eps)


# --------------------------------------------------------------------------- per-frame errors


def _as_xywh(boxes: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(boxes, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 4:
        raise ValueError(f"{name} must be (N, 4) xywh boxes, got shape {arr.shape}")
    return arr


def _pair(pred_xywh: np.ndarray, gt_xywh: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pred = _as_xywh(pred_xywh, "pred_xywh")
    gt = _as_xywh(gt_xywh, "gt_xywh")
    if pred.shape != gt.shape:
        raise ValueError(f"pred_xywh {pred.shape} and gt_xywh {gt.shape} differ in length")
    return pred, gt


def iou_xywh(pred_xywh: np.ndarray, gt_xywh: np.ndarray) -> np.ndarray:
    """IoU per frame, ``(N,)``, got10k ``rect_iou`` convention (unbounded).

    ``inter / (union + eps)`` clipped to ``[0, 1]``; rows with a NaN give 0 (got10k gives
    NaN, which fails every success threshold just as 0 does).
    """
    a, b = _pair(pred_xywh, gt_xywh)
    iw = np.maximum(
        np.minimum(a[:, 0] + a[:, 2], b[:, 0] + b[:, 2]) - np.maximum(a[:, 0], b[:, 0]), 0
    )
    ih = np.maximum(
        np.minimum(a[:, 1] + a[:, 3], b[:, 1] + b[:, 3]) - np.maximum(a[:, 1], b[:, 1]), 0
    )
    inter = iw * ih
    union = a[:, 2] * a[:, 3] + b[:, 2] * b[:, 3] - inter
    with np.errstate(invalid="ignore"):
        iou = np.clip(inter / (union + _EPS), 0.0, 1.0)
    return np.nan_to_num(iou, nan=0.0)


def _centre_offset(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    # Continuous centres x + w / 2; got10k's x + (w - 1) / 2 gives the same difference.
    return (pred[:, :2] + pred[:, 2:] / 2) - (gt[:, :2] + gt[:, 2:] / 2)


def center_error_xywh(pred_xywh: np.ndarray, gt_xywh: np.ndarray) -> np.ndarray:
    """Distance between box centres per frame, pixels, ``(N,)`` (got10k ``center_error``).

    Rows with a NaN give ``inf`` (a miss at every precision threshold).
    """
    pred, gt = _pair(pred_xywh, gt_xywh)
    err = np.sqrt(np.sum(_centre_offset(pred, gt) ** 2, axis=1))
    return np.where(np.isnan(err), np.inf, err)


def normalized_center_error_xywh(pred_xywh: np.ndarray, gt_xywh: np.ndarray) -> np.ndarray:
    """Centre offset divided per axis by the ground truth's size, then its norm, ``(N,)``.

    got10k's (post-0.1.3) ``normalized_center_error`` used by its LaSOT experiment: the
    ground-truth width and height are clamped to at least 1 px. NaN rows give ``inf``.
    """
    pred, gt = _pair(pred_xywh, gt_xywh)
    with np.errstate(invalid="ignore"):
        scaled = _centre_offset(pred, gt) / np.maximum(gt[:, 2:], 1.0)
    err = np.sqrt(np.sum(scaled**2, axis=1))
    return np.where(np.isnan(err), np.inf, err)


# --------------------------------------------------------------------------- curves


def success_curve(ious: np.ndarray, thresholds: np.ndarray = SUCCESS_THRESHOLDS) -> np.ndarray:
    """Fraction of frames with ``IoU > t`` (strict, as got10k) for each threshold ``t``."""
    values = np.asarray(ious, dtype=np.float64).reshape(-1, 1)
    if values.size == 0:
        raise ValueError("success_curve needs at least one frame")
    return np.mean(values > np.asarray(thresholds, dtype=np.float64).reshape(1, -1), axis=0)


def precision_curve(
    errors: np.ndarray, thresholds: np.ndarray = PRECISION_THRESHOLDS
) -> np.ndarray:
    """Fraction of frames with ``error <= t`` (non-strict, as got10k) for each ``t``.

    Used for the pixel precision curve and, with normalised errors and
    :data:`NORM_PRECISION_THRESHOLDS`, the normalised precision curve.
    """
    values = np.asarray(errors, dtype=np.float64).reshape(-1, 1)
    if values.size == 0:
        raise ValueError("precision_curve needs at least one frame")
    return np.mean(values <= np.asarray(thresholds, dtype=np.float64).reshape(1, -1), axis=0)


def _value_at(curve: np.ndarray, thresholds: np.ndarray, at: float, name: str) -> float:
    hits = np.flatnonzero(np.isclose(np.asarray(thresholds, dtype=np.float64), at))
    if hits.size == 0:
        raise ValueError(f"{name} thresholds do not contain {at}")
    return float(curve[hits[0]])


# --------------------------------------------------------------------------- one-pass scores


@dataclass(frozen=True)
class SequenceScores:
    """One-pass scores of one sequence (got10k ``ExperimentOTB`` conventions).

    ``success`` (21,), ``precision`` (51,), ``norm_precision`` (51,) with the default
    thresholds; ``auc`` = mean of ``success``; ``prec20`` = precision at 20 px;
    ``norm_prec20`` = normalised precision at 0.2. ``n_frames`` frames in the sequence,
    ``n_valid`` of them with ground truth (the only ones scored).
    """

    success: np.ndarray
    precision: np.ndarray
    norm_precision: np.ndarray
    auc: float
    prec20: float
    norm_prec20: float
    n_frames: int
    n_valid: int


@dataclass(frozen=True)
class SetScores:
    """Scores of a set of sequences: means of the per-sequence curves (each sequence
    weighs the same), and the AUC / precision@20 / normalised precision@0.2 read off them.
    """

    auc: float
    prec20: float
    norm_prec20: float
    success: np.ndarray
    precision: np.ndarray
    norm_precision: np.ndarray
    n_sequences: int


def score_sequence(
    pred_xywh: np.ndarray,
    gt_xywh: np.ndarray,
    *,
    iou_thresholds: np.ndarray = SUCCESS_THRESHOLDS,
    error_thresholds: np.ndarray = PRECISION_THRESHOLDS,
    norm_error_thresholds: np.ndarray = NORM_PRECISION_THRESHOLDS,
) -> SequenceScores:
    """Success, precision and normalised precision of one tracked sequence.

    Frames whose ground-truth row has a NaN (or inf) are masked out. Raises ``ValueError``
    for mismatched or empty arrays and when no frame has ground truth. The thresholds must
    contain 20 px and 0.2 (the points that ``prec20`` / ``norm_prec20`` read).
    """
    pred, gt = _pair(pred_xywh, gt_xywh)
    n_frames = int(gt.shape[0])
    if n_frames == 0:
        raise ValueError("score_sequence needs at least one frame")
    valid = np.all(np.isfinite(gt), axis=1)
    n_valid = int(np.count_nonzero(valid))
    if n_valid == 0:
        raise ValueError(f"none of the {n_frames} frames has ground truth (all rows NaN)")
    pred, gt = pred[valid], gt[valid]

    success = success_curve(iou_xywh(pred, gt), iou_thresholds)
    precision = precision_curve(center_error_xywh(pred, gt), error_thresholds)
    norm_precision = precision_curve(normalized_center_error_xywh(pred, gt), norm_error_thresholds)
    return SequenceScores(
        success=success,
        precision=precision,
        norm_precision=norm_precision,
        auc=float(np.mean(success)),
        prec20=_value_at(precision, error_thresholds, PRECISION_AT, "precision"),
        norm_prec20=_value_at(
            norm_precision, norm_error_thresholds, NORM_PRECISION_AT, "normalised precision"
        ),
        n_frames=n_frames,
        n_valid=n_valid,
    )


def score_set(scores: Sequence[SequenceScores]) -> SetScores:
    """Average of per-sequence curves, as got10k ``ExperimentOTB.report``.

    ``auc`` is the mean of the mean success curve (equal to the mean of the sequences'
    AUCs); ``prec20`` / ``norm_prec20`` are the means of the sequences' values (equal to
    the mean curves read at the same threshold).
    """
    if len(scores) == 0:
        raise ValueError("score_set needs at least one sequence")
    for name in ("success", "precision", "norm_precision"):
        shapes = {getattr(s, name).shape for s in scores}
        if len(shapes) != 1:
            raise ValueError(f"sequences have {name} curves of different lengths: {shapes}")
    success = np.mean([s.success for s in scores], axis=0)
    precision = np.mean([s.precision for s in scores], axis=0)
    norm_precision = np.mean([s.norm_precision for s in scores], axis=0)
    return SetScores(
        auc=float(np.mean(success)),
        prec20=float(np.mean([s.prec20 for s in scores])),
        norm_prec20=float(np.mean([s.norm_prec20 for s in scores])),
        success=success,
        precision=precision,
        norm_precision=norm_precision,
        n_sequences=len(scores),
    )


# --------------------------------------------------------------------------- supervised runs

_NOT_RUNNING, _INIT, _TRACKED, _FAILURE = 0, 1, 2, 3


@dataclass(frozen=True)
class SupervisedRun:
    """Per-frame record of one supervised (re-initialising) run of a tracker.

    ``boxes`` (N, 4) xywh: the tracker's output; NaN where the tracker was not running (the
    frames after a failure before the re-initialisation, and after a last failure). The box
    on an init frame is ignored. ``failures``: frame indices where the tracker failed (IoU
    0), increasing. ``inits``: frame indices where it was (re)initialised, increasing,
    starting with the first frame tracked (0 in VOT). They alternate:
    ``inits[0] < failures[0] < inits[1] < failures[1] < ...``, and either every init but
    the last one has a failure after it or all of them have. Frames strictly between an
    init and its failure (or the sequence end) must hold finite boxes.
    """

    boxes: np.ndarray
    failures: np.ndarray
    inits: np.ndarray

    def __post_init__(self) -> None:
        boxes = _as_xywh(self.boxes, "boxes")
        n = boxes.shape[0]
        if n == 0:
            raise ValueError("a supervised run needs at least one frame")
        failures = _as_frames(self.failures, "failures", n)
        inits = _as_frames(self.inits, "inits", n)
        if inits.size == 0:
            raise ValueError("a supervised run needs at least one initialisation")
        if failures.size not in (inits.size - 1, inits.size):
            raise ValueError(f"{inits.size} inits cannot go with {failures.size} failures")
        events = np.empty(inits.size + failures.size, dtype=np.int64)
        events[0::2], events[1::2] = inits, failures
        if np.any(np.diff(events) <= 0):
            raise ValueError(
                f"inits {inits.tolist()} and failures {failures.tolist()} must alternate "
                "init < failure < init < ..."
            )
        object.__setattr__(self, "boxes", boxes)
        object.__setattr__(self, "failures", failures)
        object.__setattr__(self, "inits", inits)
        bad = (_frame_states(self) == _TRACKED) & ~np.all(np.isfinite(boxes), axis=1)
        if np.any(bad):
            raise ValueError(f"tracked frames without a finite box: {np.flatnonzero(bad)[:10]}")

    @property
    def n_frames(self) -> int:
        return int(self.boxes.shape[0])


def _frame_states(run: SupervisedRun) -> np.ndarray:
    """Per-frame state of a run, ``(N,)`` of the module's private ``_NOT_RUNNING`` ... codes."""
    state = np.full(run.n_frames, _NOT_RUNNING, dtype=np.int8)
    for i, start in enumerate(run.inits):
        end = int(run.failures[i]) if i < run.failures.size else run.n_frames
        state[start] = _INIT
        state[start + 1 : end] = _TRACKED
        if i < run.failures.size:
            state[end] = _FAILURE
    return state


def _as_frames(frames: np.ndarray, name: str, n: int) -> np.ndarray:
    arr = np.asarray(frames)
    if arr.size == 0:
        return np.zeros(0, dtype=np.int64)
    if arr.ndim != 1 or not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"{name} must be a 1-D integer array, got {arr.dtype} {arr.shape}")
    arr = arr.astype(np.int64)
    if arr.min() < 0 or arr.max() >= n:
        raise ValueError(f"{name} {arr.tolist()} fall outside the {n} frames")
    return arr


def next_init(failure_frame: int, n_frames: int, skip: int = 5) -> int | None:
    """Frame of the re-initialisation after a failure, or ``None`` past the sequence end.

    vot ``SupervisedExperiment``: the tracker is re-initialised ``skip`` frames after the
    failure frame (``skip_initialize``, 5 in the VOT2013-2019 stacks).
    """
    if skip < 1:
        raise ValueError(f"skip must be at least 1, got {skip}")
    frame = int(failure_frame) + int(skip)
    return frame if frame < n_frames else None


def _run_and_gt(run: SupervisedRun, gt_xywh: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    gt = _as_xywh(gt_xywh, "gt_xywh")
    if gt.shape[0] != run.n_frames:
        raise ValueError(f"run has {run.n_frames} frames, ground truth {gt.shape[0]}")
    has_gt = np.all(np.isfinite(gt), axis=1)
    if not np.all(has_gt[run.inits]):
        raise ValueError(f"initialisation on a frame without ground truth: {run.inits.tolist()}")
    return gt, has_gt


def supervised_overlaps(run: SupervisedRun, gt_xywh: np.ndarray) -> np.ndarray:
    """Per-frame overlap of a supervised run, ``(N,)``.

    IoU (got10k ``rect_iou`` convention) on frames the tracker reported; 0 on init,
    failure and not-running frames (vot's special regions overlap 0); NaN where there is
    no ground truth.
    """
    gt, has_gt = _run_and_gt(run, gt_xywh)
    tracked = _frame_states(run) == _TRACKED
    overlaps = np.zeros(run.n_frames, dtype=np.float64)
    overlaps[tracked] = iou_xywh(
        run.boxes[tracked], np.where(has_gt[tracked, None], gt[tracked], 0)
    )
    overlaps[~has_gt] = np.nan
    return overlaps


def accuracy(run: SupervisedRun, gt_xywh: np.ndarray, burnin: int = 10) -> float:
    """VOT accuracy of one run: mean IoU over tracked frames outside the burn-in.

    vot ``compute_accuracy``: left out are frames the tracker did not report (not running,
    failure frames) and the ``burnin`` frames starting at each (re)initialisation; frames
    without ground truth are left out too. 0.0 when no frame is left (as vot). Average
    several repetitions' accuracies yourself (vot averages them per sequence).
    """
    if burnin < 0:
        raise ValueError(f"burnin must be >= 0, got {burnin}")
    overlaps = supervised_overlaps(run, gt_xywh)
    keep = _frame_states(run) == _TRACKED
    for start in run.inits:
        keep[start : start + burnin] = False
    keep &= ~np.isnan(overlaps)
    return float(np.mean(overlaps[keep])) if np.any(keep) else 0.0


def robustness(run: SupervisedRun) -> int:
    """VOT robustness of one run: its number of failures (vot ``count_failures``)."""
    return int(run.failures.size)


def failure_rate(run: SupervisedRun, per_frames: float = 100.0) -> float:
    """Failures per ``per_frames`` frames of the sequence (default: per 100 frames)."""
    return float(run.failures.size) * per_frames / run.n_frames


def reliability(run: SupervisedRun, sensitivity: float = 30.0) -> float:
    """vot's AR-plot robustness ``exp(-sensitivity * failures / frames)`` (sensitivity 30)."""
    return math.exp(-sensitivity * run.failures.size / run.n_frames)


@dataclass(frozen=True)
class EAOFragment:
    """One stretch of a supervised run for EAO: ``overlaps[0]`` is its (re)init frame
    (overlap 0), ``failed`` says whether it ended in a failure (else at the sequence end).
    """

    overlaps: np.ndarray
    failed: bool


def eao_fragments(run: SupervisedRun, gt_xywh: np.ndarray) -> list[EAOFragment]:
    """Cut a run into EAO fragments as vot ``EAOCurve``.

    ``[init_i, failure_i)`` for each failure (failed), and ``[last init, end)`` when the
    last (re)initialisation did not fail. Frames without ground truth are dropped from
    the fragments.
    """
    overlaps = supervised_overlaps(run, gt_xywh)
    fragments = []
    for i, start in enumerate(run.inits):
        failed = i < run.failures.size
        end = int(run.failures[i]) if failed else run.n_frames
        part = overlaps[start:end]
        fragments.append(EAOFragment(overlaps=part[~np.isnan(part)], failed=failed))
    return fragments


def eao_curve(fragments: Sequence[EAOFragment]) -> np.ndarray:
    """Expected average overlap per sequence length, vot ``compute_eao_curve``.

    Pool the fragments of every run of every sequence (weight 1 each). Failed fragments
    are zero-padded to the longest fragment and count at every length; the others count
    up to their own length. ``curve[L]``, ``L >= 1``: mean over counted fragments of the
    average overlap of frames ``1..L`` after the init frame; ``curve[0]``: mean overlap of
    the init frames (0). Length: the longest fragment.
    """
    if len(fragments) == 0:
        raise ValueError("eao_curve needs at least one fragment")
    length = max(f.overlaps.size for f in fragments)
    if length == 0:
        raise ValueError("eao_curve needs a non-empty fragment")
    padded = np.zeros((len(fragments), length), dtype=np.float64)
    counted = np.zeros((len(fragments), length), dtype=bool)
    for i, fragment in enumerate(fragments):
        padded[i, : fragment.overlaps.size] = fragment.overlaps
        counted[i, :] = fragment.failed
        counted[i, : fragment.overlaps.size] = True
    averages = padded.copy()
    averages[:, 1:] = np.cumsum(padded[:, 1:], axis=1) / np.arange(1, length)
    return np.sum(averages * counted, axis=0) / np.sum(counted, axis=0)


def eao_score(curve: np.ndarray, low: int, high: int) -> float:
    """EAO over the sequence-length interval ``[low, high]`` (inclusive), vot ``EAOScore``:
    ``mean(curve[low : high + 1])``; lengths past the curve's end are absent, as in vot.

    The vot-toolkit stacks use ``[108, 371]`` (VOT2015/2016), ``[100, 356]`` (VOT2017/2018)
    and ``[46, 291]`` (VOT2019 short-term).
    """
    if low < 0 or high < low:
        raise ValueError(f"need 0 <= low <= high, got low={low}, high={high}")
    values = np.asarray(curve, dtype=np.float64)[low : high + 1]
    if values.size == 0:
        raise ValueError(f"the EAO curve has {len(curve)} points, none in [{low}, {high}]")
    return float(np.mean(values))


def eao(runs: Sequence[SupervisedRun], gts: Sequence[np.ndarray], low: int, high: int) -> float:
    """EAO score of a set of runs (``runs[i]`` on ground truth ``gts[i]``; repetitions are
    just more runs), pooling all their fragments into one :func:`eao_curve`.
    """
    if len(runs) != len(gts):
        raise ValueError(f"{len(runs)} runs but {len(gts)} ground truths")
    fragments = [f for run, gt in zip(runs, gts, strict=True) for f in eao_fragments(run, gt)]
    return eao_score(eao_curve(fragments), low, high)
