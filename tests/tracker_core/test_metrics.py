"""Metrics: hand-computed cases, and cross-checks against got10k 0.1.3 and vot-toolkit."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tracker_core.metrics import (
    NORM_PRECISION_THRESHOLDS,
    PRECISION_THRESHOLDS,
    SUCCESS_THRESHOLDS,
    EAOFragment,
    SequenceScores,
    SupervisedRun,
    accuracy,
    center_error_xywh,
    eao,
    eao_curve,
    eao_fragments,
    eao_score,
    failure_rate,
    iou_xywh,
    next_init,
    normalized_center_error_xywh,
    precision_curve,
    reliability,
    robustness,
    score_sequence,
    score_set,
    success_curve,
    supervised_overlaps,
)

NAN = math.nan
GT10 = (0.0, 0.0, 10.0, 10.0)

# 4 frames, ground truth 10 x 10 at the origin; IoU 1, 1/3, 1/2, 0; centre errors
# 0, 5, 2.5, sqrt(800) px; normalised 0, 0.5, 0.25, 2.83.
FOUR_PRED = np.array([[0, 0, 10, 10], [5, 0, 10, 10], [0, 0, 5, 10], [20, 20, 10, 10]], float)
FOUR_GT = np.array([GT10] * 4)
FOUR_SUCCESS = np.array([0.75] * 7 + [0.5] * 3 + [0.25] * 10 + [0.0])
FOUR_PRECISION = np.array([0.25] * 3 + [0.5] * 2 + [0.75] * 24 + [1.0] * 22)
FOUR_NORM_PRECISION = np.array([0.25] * 25 + [0.5] * 25 + [0.75])


# --------------------------------------------------------------------------- hand-computed


def test_perfect_tracker_auc_is_20_of_21_because_the_last_threshold_is_strict() -> None:
    rng = np.random.default_rng(1)
    gt = np.concatenate([rng.uniform(0, 200, (30, 2)), rng.uniform(1, 80, (30, 2))], axis=1)
    s = score_sequence(gt.copy(), gt)
    # IoU > 1.0 never holds (got10k compares with a strict >), so success[20] is 0.
    np.testing.assert_array_equal(s.success, [1.0] * 20 + [0.0])
    assert s.auc == pytest.approx(20 / 21, abs=1e-12)
    np.testing.assert_array_equal(s.precision, np.ones(51))
    np.testing.assert_array_equal(s.norm_precision, np.ones(51))
    assert (s.prec20, s.norm_prec20, s.n_frames, s.n_valid) == (1.0, 1.0, 30, 30)


def test_always_wrong_tracker_scores_zero() -> None:
    gt = np.array([GT10] * 5)
    pred = np.array([[500.0, 500.0, 10.0, 10.0]] * 5)
    s = score_sequence(pred, gt)
    assert s.auc == 0.0 and s.prec20 == 0.0 and s.norm_prec20 == 0.0
    assert not s.success.any() and not s.precision.any() and not s.norm_precision.any()


def test_four_frame_example() -> None:
    np.testing.assert_allclose(iou_xywh(FOUR_PRED, FOUR_GT), [1, 1 / 3, 0.5, 0], atol=1e-12)
    np.testing.assert_allclose(center_error_xywh(FOUR_PRED, FOUR_GT), [0, 5, 2.5, 800**0.5])
    np.testing.assert_allclose(
        normalized_center_error_xywh(FOUR_PRED, FOUR_GT), [0, 0.5, 0.25, 8**0.5]
    )
    s = score_sequence(FOUR_PRED, FOUR_GT)
    np.testing.assert_array_equal(s.success, FOUR_SUCCESS)
    np.testing.assert_array_equal(s.precision, FOUR_PRECISION)
    np.testing.assert_array_equal(s.norm_precision, FOUR_NORM_PRECISION)
    assert s.auc == pytest.approx(9.25 / 21, abs=1e-12)
    assert (s.prec20, s.norm_prec20) == (0.75, 0.25)


def test_default_thresholds() -> None:
    np.testing.assert_array_equal(SUCCESS_THRESHOLDS, np.linspace(0, 1, 21))
    np.testing.assert_array_equal(PRECISION_THRESHOLDS, np.arange(51))
    np.testing.assert_array_equal(NORM_PRECISION_THRESHOLDS, np.linspace(0, 0.5, 51))
    assert NORM_PRECISION_THRESHOLDS[20] == 0.2


def test_normalised_error_clamps_tiny_ground_truth_to_one_pixel() -> None:
    pred, gt = np.array([[1.0, 0.0, 0.5, 0.5]]), np.array([[0.0, 0.0, 0.5, 0.5]])
    assert normalized_center_error_xywh(pred, gt)[0] == pytest.approx(1.0)


def test_frames_without_ground_truth_are_masked() -> None:
    pred = np.concatenate([FOUR_PRED, [[0, 0, 1, 1], [NAN, NAN, NAN, NAN]]])
    gt = np.concatenate([FOUR_GT, np.full((2, 4), NAN)])
    s = score_sequence(pred[[4, 0, 1, 5, 2, 3]], gt[[4, 0, 1, 5, 2, 3]])
    np.testing.assert_array_equal(s.success, FOUR_SUCCESS)
    np.testing.assert_array_equal(s.precision, FOUR_PRECISION)
    np.testing.assert_array_equal(s.norm_precision, FOUR_NORM_PRECISION)
    assert (s.n_frames, s.n_valid) == (6, 4)


def test_missing_prediction_is_a_miss() -> None:
    pred = FOUR_PRED.copy()
    pred[3] = NAN  # was IoU 0 and 28 px off: now a miss at every threshold
    s = score_sequence(pred, FOUR_GT)
    np.testing.assert_array_equal(s.success, FOUR_SUCCESS)
    np.testing.assert_array_equal(s.precision, np.minimum(FOUR_PRECISION, 0.75))
    assert (iou_xywh(pred, FOUR_GT)[3], center_error_xywh(pred, FOUR_GT)[3]) == (0.0, math.inf)


@pytest.mark.parametrize(
    "pred, gt, match",
    [
        (np.zeros((0, 4)), np.zeros((0, 4)), "at least one frame"),
        (np.zeros((3, 4)), np.full((3, 4), NAN), "ground truth"),
        (np.zeros((3, 4)), np.zeros((2, 4)), "differ"),
        (np.zeros((3, 2)), np.zeros((3, 2)), r"\(N, 4\)"),
    ],
    ids=["empty", "all-nan", "length-mismatch", "bad-shape"],
)
def test_bad_input_raises(pred: np.ndarray, gt: np.ndarray, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        score_sequence(pred, gt)


def test_curves_need_frames_and_thresholds_need_the_read_points() -> None:
    with pytest.raises(ValueError):
        success_curve(np.zeros(0))
    with pytest.raises(ValueError):
        precision_curve(np.zeros(0))
    with pytest.raises(ValueError, match="20"):
        score_sequence(FOUR_PRED, FOUR_GT, error_thresholds=np.arange(10.0))
    with pytest.raises(ValueError):
        score_set([])


def test_score_set_averages_curves_and_auc_of_mean_is_mean_of_aucs() -> None:
    perfect = score_sequence(FOUR_GT, FOUR_GT)
    four = score_sequence(FOUR_PRED, FOUR_GT)
    long_wrong = score_sequence(np.full((40, 4), 300.0), np.array([GT10] * 40))
    s = score_set([perfect, four, long_wrong])
    np.testing.assert_allclose(s.success, (perfect.success + four.success) / 3)
    np.testing.assert_allclose(s.precision, (perfect.precision + four.precision) / 3)
    np.testing.assert_allclose(s.norm_precision, (1 + FOUR_NORM_PRECISION) / 3)
    assert s.auc == pytest.approx((perfect.auc + four.auc + long_wrong.auc) / 3, abs=1e-12)
    assert s.prec20 == pytest.approx((1 + 0.75 + 0) / 3)
    assert s.norm_prec20 == pytest.approx((1 + 0.25 + 0) / 3)
    assert s.n_sequences == 3


# --------------------------------------------------------------------------- got10k 0.1.3


def _random_pair(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Ground truth of random sizes and predictions from near-perfect to unrelated."""
    gt = np.concatenate([rng.uniform(0, 400, (n, 2)), rng.uniform(0.5, 120, (n, 2))], axis=1)
    noise = rng.choice([0.02, 0.2, 1.0, 5.0], size=(n, 1))
    pred = gt + rng.normal(0, 1, (n, 4)) * noise * np.concatenate([gt[:, 2:]] * 2, axis=1)
    pred[:, 2:] = np.abs(pred[:, 2:]) + 0.1
    jumps = rng.random(n) < 0.15
    pred[jumps] = np.concatenate(
        [rng.uniform(0, 600, (jumps.sum(), 2)), rng.uniform(1, 60, (jumps.sum(), 2))], axis=1
    )
    return pred, gt


def _got10k_curves(pred: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    metrics = pytest.importorskip("got10k.utils.metrics")
    otb = pytest.importorskip("got10k.experiments.otb")
    # An instance without __init__ (which would download OTB): only the curve maths.
    exp = object.__new__(otb.ExperimentOTB)
    exp.nbins_iou, exp.nbins_ce = 21, 51
    ious = metrics.rect_iou(pred.copy(), gt.copy())
    errors = metrics.center_error(pred.copy(), gt.copy())
    return exp._calc_curves(ious, errors)


@pytest.mark.parametrize("seed", range(5))
def test_matches_got10k_per_frame_and_curves(seed: int) -> None:
    metrics = pytest.importorskip("got10k.utils.metrics")
    pred, gt = _random_pair(np.random.default_rng(seed), 300)
    ious = iou_xywh(pred, gt)
    assert (ious == 0).sum() > 10 and (ious > 0.5).sum() > 10  # both kinds present
    np.testing.assert_allclose(ious, metrics.rect_iou(pred.copy(), gt.copy()), atol=1e-6)
    np.testing.assert_allclose(
        center_error_xywh(pred, gt), metrics.center_error(pred.copy(), gt.copy()), atol=1e-6
    )
    succ, prec = _got10k_curves(pred, gt)
    s = score_sequence(pred, gt)
    np.testing.assert_allclose(s.success, succ, atol=1e-6)
    np.testing.assert_allclose(s.precision, prec, atol=1e-6)
    assert s.auc == pytest.approx(np.mean(succ), abs=1e-6)  # got10k's success_score
    assert s.prec20 == pytest.approx(prec[20], abs=1e-6)  # got10k's precision_score


@pytest.mark.parametrize("seed", range(3))
def test_matches_got10k_report_average_and_lasot_style_masking(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    ours, succ_curves, prec_curves = [], [], []
    for _ in range(4):
        pred, gt = _random_pair(rng, int(rng.integers(20, 200)))
        gt[rng.random(len(gt)) < 0.1] = NAN
        valid = ~np.isnan(gt).any(axis=1)  # got10k's LaSOT / GOT-10k mask
        succ, prec = _got10k_curves(pred[valid], gt[valid])
        succ_curves.append(succ)
        prec_curves.append(prec)
        ours.append(score_sequence(pred, gt))
    s = score_set(ours)
    succ_mean, prec_mean = np.mean(succ_curves, axis=0), np.mean(prec_curves, axis=0)
    np.testing.assert_allclose(s.success, succ_mean, atol=1e-6)
    np.testing.assert_allclose(s.precision, prec_mean, atol=1e-6)
    assert s.auc == pytest.approx(np.mean(succ_mean), abs=1e-6)
    assert s.prec20 == pytest.approx(prec_mean[20], abs=1e-6)


@pytest.mark.parametrize("seed", range(3))
def test_normalised_precision_matches_got10k_lasot_definition(seed: int) -> None:
    # got10k 0.1.3 (PyPI) has no normalized_center_error; this is the definition of its
    # later ExperimentLaSOT written out: centres at x + (w - 1) / 2, offset divided by
    # max(1, gt size) per axis, `<=` against linspace(0, 0.5, 51).
    pred, gt = _random_pair(np.random.default_rng(200 + seed), 300)
    offset = (pred[:, :2] + (pred[:, 2:] - 1) / 2) - (gt[:, :2] + (gt[:, 2:] - 1) / 2)
    expected = np.sqrt(np.sum((offset / np.maximum(1.0, gt[:, 2:])) ** 2, axis=1))
    np.testing.assert_allclose(normalized_center_error_xywh(pred, gt), expected, atol=1e-6)
    curve = np.mean(expected[:, None] <= np.linspace(0, 0.5, 51)[None, :], axis=0)
    s = score_sequence(pred, gt)
    np.testing.assert_allclose(s.norm_precision, curve, atol=1e-6)
    assert s.norm_prec20 == pytest.approx(curve[20], abs=1e-6)


# --------------------------------------------------------------------------- supervised runs


def _run(n: int, boxes: dict[int, tuple[float, ...]], inits: list[int], fails: list[int]):
    b = np.full((n, 4), NAN)
    for frame, box in boxes.items():
        b[frame] = box
    return SupervisedRun(boxes=b, failures=np.array(fails, int), inits=np.array(inits, int))


def test_next_init() -> None:
    assert next_init(10, 100) == 15
    assert next_init(94, 100) == 99
    assert next_init(95, 100) is None
    assert next_init(3, 100, skip=1) == 4
    with pytest.raises(ValueError):
        next_init(3, 100, skip=0)


@pytest.mark.parametrize(
    "inits, fails, match",
    [
        ([], [], "at least one initialisation"),
        ([0], [0], "alternate"),
        ([0, 5], [6], "alternate"),
        ([0], [3, 6], "cannot go with"),
        ([0, 12], [3], "outside"),
    ],
)
def test_supervised_run_validation(inits: list[int], fails: list[int], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        SupervisedRun(np.zeros((10, 4)), np.array(fails, int), np.array(inits, int))


def test_supervised_run_needs_boxes_on_tracked_frames() -> None:
    boxes = np.zeros((10, 4))
    boxes[4] = NAN
    with pytest.raises(ValueError, match="finite box"):
        SupervisedRun(boxes, np.zeros(0, int), np.array([0]))
    with pytest.raises(ValueError, match="integer"):
        SupervisedRun(np.zeros((10, 4)), np.zeros(0, int), np.array([0.0]))


def _hand_run() -> SupervisedRun:
    # 20 frames; init 0, failure at 6, re-init at 11 (= next_init(6, 20)); frames 3-5 at
    # IoU 0.5, the others perfect; the failure frame's box is off the target.
    boxes = {f: GT10 for f in [*range(1, 6), *range(12, 20)]}
    boxes.update({f: (0.0, 0.0, 5.0, 10.0) for f in (3, 4, 5)})
    boxes[6] = (50.0, 50.0, 10.0, 10.0)
    return _run(20, boxes, inits=[0, 11], fails=[6])


def test_supervised_overlaps_accuracy_and_robustness_by_hand() -> None:
    run, gt = _hand_run(), np.array([GT10] * 20)
    overlaps = supervised_overlaps(run, gt)
    expected = [0, 1, 1, 0.5, 0.5, 0.5, 0, 0, 0, 0, 0, 0] + [1] * 8
    np.testing.assert_allclose(overlaps, expected, atol=1e-12)
    # burn-in 3 leaves out frames 0-2 and 11-13: 3-5 (0.5) and 14-19 (1)
    assert accuracy(run, gt, burnin=3) == pytest.approx((3 * 0.5 + 6) / 9)
    # burn-in 0: the init frames are still left out (vot would count them as 0)
    assert accuracy(run, gt, burnin=0) == pytest.approx((2 + 1.5 + 8) / 13)
    assert accuracy(run, gt, burnin=30) == 0.0  # nothing left: 0.0, as vot
    assert robustness(run) == 1
    assert failure_rate(run) == pytest.approx(5.0)
    assert reliability(run) == pytest.approx(math.exp(-30 / 20))
    gt_missing = gt.copy()
    gt_missing[[3, 15]] = NAN
    assert accuracy(run, gt_missing, burnin=3) == pytest.approx((2 * 0.5 + 5) / 7)
    gt_missing[11] = NAN
    with pytest.raises(ValueError, match="initialisation"):
        accuracy(run, gt_missing)


def test_eao_by_hand() -> None:
    # fragment 1: init 0, failure 3 -> [0, a, b], failed; fragment 2: init 4 to the end
    # -> [0, c, d, e]. curve[L] = mean over fragments of the mean of their frames 1..L,
    # the failed one padded with 0.
    a, b, c, d, e = 0.9, 0.6, 1.0, 0.8, 0.3
    w = {1: (0, 0, 9, 10), 2: (0, 0, 6, 10), 5: (0, 0, 10, 10), 6: (0, 0, 8, 10)}
    run = _run(8, {**w, 3: (90, 90, 5, 5), 7: (0, 0, 3, 10)}, inits=[0, 4], fails=[3])
    gt = np.array([GT10] * 8)
    fragments = eao_fragments(run, gt)
    assert [f.failed for f in fragments] == [True, False]
    np.testing.assert_allclose(fragments[0].overlaps, [0, a, b], atol=1e-12)
    np.testing.assert_allclose(fragments[1].overlaps, [0, c, d, e], atol=1e-12)
    curve = eao_curve(fragments)
    expected = [
        0,
        (a + c) / 2,
        ((a + b) / 2 + (c + d) / 2) / 2,
        ((a + b) / 3 + (c + d + e) / 3) / 2,
    ]
    np.testing.assert_allclose(curve, expected, atol=1e-12)
    # a fragment that reached the end stops counting after its length
    longer = eao_curve([*fragments, EAOFragment(np.array([0, 1, 1, 1, 1, 1.0]), failed=False)])
    assert longer[5] == pytest.approx(((a + b) / 5 + 1) / 2)
    assert eao_score(curve, 1, 2) == pytest.approx((expected[1] + expected[2]) / 2)
    assert eao_score(curve, 2, 100) == pytest.approx((expected[2] + expected[3]) / 2)
    assert eao([run, run], [gt, gt], 1, 3) == pytest.approx(np.mean(expected[1:]))
    with pytest.raises(ValueError):
        eao_score(curve, 4, 10)
    with pytest.raises(ValueError):
        eao_score(curve, 3, 2)
    with pytest.raises(ValueError):
        eao_curve([])


def test_eao_drops_frames_without_ground_truth() -> None:
    run = _run(6, {f: GT10 for f in range(1, 6)}, inits=[0], fails=[])
    gt = np.array([GT10] * 6)
    gt[2] = NAN
    (fragment,) = eao_fragments(run, gt)
    np.testing.assert_allclose(fragment.overlaps, [0, 1, 1, 1, 1], atol=1e-12)
    assert not fragment.failed


# --------------------------------------------------------------------------- vot-toolkit


def _random_gt(rng: np.random.Generator, n: int) -> np.ndarray:
    """Integer boxes (vot rasterises regions to pixels) on a random walk."""
    xy = np.cumsum(rng.integers(-3, 4, (n, 2)), axis=0) + 200
    return np.concatenate([xy, rng.integers(8, 60, (n, 2))], axis=1).astype(float)


def _simulate(rng: np.random.Generator, gt: np.ndarray, skip: int = 5) -> SupervisedRun:
    """A random tracker that sometimes jumps off the target (IoU 0: a failure),
    re-initialised with :func:`next_init`."""
    n = len(gt)
    boxes, inits, fails = np.full((n, 4), NAN), [0], []
    frame = 1
    while frame < n:
        if rng.random() < 0.04:  # off the target, far away: IoU 0
            boxes[frame] = gt[frame] + [500, 500, 0, 0]
            fails.append(frame)
            nxt = next_init(frame, n, skip)
            if nxt is None:
                break
            inits.append(nxt)
            frame = nxt + 1
            continue
        boxes[frame] = gt[frame] + rng.integers(-6, 7, 4)
        boxes[frame, 2:] = np.maximum(boxes[frame, 2:], 2)
        frame += 1
    return SupervisedRun(boxes, np.array(fails, int), np.array(inits, int))


class _VotSeq:
    """What vot's analyses read of a sequence."""

    def __init__(self, gt: list) -> None:
        self._gt, self.size = gt, (2000, 2000)

    def groundtruth(self) -> list:
        return self._gt

    def __len__(self) -> int:
        return len(self._gt)


class _VotTrajectory:
    def __init__(self, regions: list) -> None:
        self._regions = regions

    def regions(self) -> list:
        return self._regions


class _VotExperiment:
    def __init__(self) -> None:
        self.runs: dict[int, list] = {}

    def gather(self, tracker: object, sequence: object) -> list:
        return self.runs[id(sequence)]


def _to_vot(run: SupervisedRun, gt: np.ndarray) -> tuple[_VotSeq, _VotTrajectory]:
    from vot.region import Special
    from vot.region.shapes import Rectangle
    from vot.tracker import Trajectory

    regions = [
        Rectangle(*b) if np.all(np.isfinite(b)) else Special(Trajectory.UNKNOWN) for b in run.boxes
    ]
    for f in run.inits:
        regions[f] = Special(Trajectory.INITIALIZATION)
    for f in run.failures:
        regions[f] = Special(Trajectory.FAILURE)
    return _VotSeq([Rectangle(*g) for g in gt]), _VotTrajectory(regions)


@pytest.fixture(scope="module")
def vot_supervised():
    return pytest.importorskip(
        "vot.analysis.supervised",
        reason="vot-toolkit 0.9.0 not installed; it goes in with `pip install --no-deps "
        "vot-toolkit==0.9.0` (its deps are in the dev extra; opencv-python is not)",
    )


@pytest.mark.parametrize("seed", range(4))
def test_matches_vot_overlaps_accuracy_robustness(vot_supervised, seed: int) -> None:
    from vot.region.raster import calculate_overlaps

    rng = np.random.default_rng(300 + seed)
    gt = _random_gt(rng, 250)
    run = _simulate(rng, gt)
    assert run.failures.size >= 2
    seq, traj = _to_vot(run, gt)
    vot_overlaps = calculate_overlaps(traj.regions(), seq.groundtruth(), None)
    np.testing.assert_allclose(supervised_overlaps(run, gt), vot_overlaps, atol=1e-6)
    experiment = _VotExperiment()
    experiment.runs[id(seq)] = [traj]
    for burnin in (1, 3, 10):
        analysis = vot_supervised.AccuracyRobustness(burnin=burnin, bounded=False)
        acc, fails, ar, _ = analysis.subcompute(experiment, None, seq, [])
        assert accuracy(run, gt, burnin=burnin) == pytest.approx(acc, abs=1e-6)
        assert robustness(run) == fails
        assert reliability(run) == pytest.approx(ar[0], abs=1e-6)


def test_matches_vot_eao(vot_supervised) -> None:
    from vot.utilities.data import Grid

    rng = np.random.default_rng(400)
    experiment, sequences, runs, gts = _VotExperiment(), [], [], []
    for _ in range(5):
        gt = _random_gt(rng, int(rng.integers(80, 300)))
        seq_runs = [_simulate(rng, gt) for _ in range(2)]  # 2 repetitions
        seq = _to_vot(seq_runs[0], gt)[0]
        experiment.runs[id(seq)] = [_to_vot(run, gt)[1] for run in seq_runs]
        sequences.append(seq)
        runs += seq_runs
        gts += [gt, gt]
    assert sum(r.failures.size for r in runs) >= 5
    (vot_curve,) = vot_supervised.EAOCurve(burnin=10, bounded=False).subcompute(
        experiment, None, sequences, []
    )
    fragments = [f for run, gt in zip(runs, gts, strict=True) for f in eao_fragments(run, gt)]
    curve = eao_curve(fragments)
    np.testing.assert_allclose(curve, vot_curve, atol=1e-6)  # vot works in float32
    for low, high in [(10, 60), (100, 356), (1, len(curve) - 1)]:
        score = vot_supervised.EAOScore(low=low, high=high)
        (expected,) = score.compute(None, [None], sequences, [Grid.scalar((vot_curve,))])[0, 0]
        assert eao_score(curve, low, high) == pytest.approx(expected, abs=1e-6)
        assert eao(runs, gts, low, high) == pytest.approx(expected, abs=1e-6)


def test_sequence_scores_is_frozen() -> None:
    s = score_sequence(FOUR_PRED, FOUR_GT)
    assert isinstance(s, SequenceScores)
    with pytest.raises(AttributeError):
        s.auc = 1.0  # type: ignore[misc]
