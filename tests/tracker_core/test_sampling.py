"""Training samples: balanced Transformation-Net batches and IoU-filtered MDNet samples."""

from __future__ import annotations

import time

import numpy as np
import pytest

from tracker_core.actions import (
    N_COMPOSITE,
    SIGMA,
    HShift,
    Scale,
    STAction,
    VShift,
    composite_index,
    mt_labels,
    st_labels,
)
from tracker_core.boxes import MIN_SIZE, iou_cxcywh
from tracker_core.sampling import (
    MAX_GRID_STEPS,
    first_of_each,
    gaussian_samples,
    grid_samples,
    iou_filtered,
    negative_samples,
    positive_samples,
    transform_batch,
    uniform_samples,
)

REFS = {
    "wide": np.array([100.0, 50.0, 200.0, 100.0]),
    "small": np.array([160.0, 120.0, 40.0, 30.0]),
    "tall": np.array([320.5, 240.25, 17.0, 61.0]),
}


def _rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)


def _quota(seed: int, n: int, n_classes: int) -> np.ndarray:
    """The per-class counts transform_batch promises: n // k, plus one for n % k classes.

    Which classes get the extra sample is the batch's first draw from the generator.
    """
    quota = np.full(n_classes, n // n_classes)
    quota[_rng(seed).permutation(n_classes)[: n % n_classes]] += 1
    return quota


# --------------------------------------------------------------------------- grid samples


@pytest.mark.parametrize(
    "actions, check",
    [
        ((HShift.RIGHT, VShift.NONE, Scale.NONE), "left"),
        ((HShift.LEFT, VShift.NONE, Scale.NONE), "right"),
        ((HShift.NONE, VShift.DOWN, Scale.NONE), "above"),
        ((HShift.NONE, VShift.UP, Scale.NONE), "below"),
        ((HShift.NONE, VShift.NONE, Scale.ENLARGE), "smaller"),
        ((HShift.NONE, VShift.NONE, Scale.REDUCE), "larger"),
        ((HShift.NONE, VShift.NONE, Scale.NONE), "same"),
    ],
    ids=["right", "left", "down", "up", "enlarge", "reduce", "none"],
)
def test_grid_samples_sit_where_their_label_repairs(
    actions: tuple[int, int, int], check: str
) -> None:
    ref = REFS["wide"]
    comp = np.full(200, composite_index(np.array(actions))[0])
    s = grid_samples(_rng(), ref, comp)
    assert s.shape == (200, 4)
    # Offsets are whole steps in [1, MAX_GRID_STEPS] with +-0.3 jitter.
    lo, hi = 0.7, MAX_GRID_STEPS + 0.3
    dx = (s[:, 0] - ref[0]) / (SIGMA * ref[2])
    dy = (s[:, 1] - ref[1]) / (SIGMA * ref[3])
    ds = np.log(s[:, 2] / ref[2]) / np.log(1 + SIGMA)
    np.testing.assert_allclose(s[:, 2] / s[:, 3], ref[2] / ref[3])  # aspect kept
    moved = {"left": -dx, "right": dx, "above": -dy, "below": dy, "smaller": -ds, "larger": ds}
    if check == "same":
        np.testing.assert_array_equal(s, np.tile(ref, (200, 1)))
        return
    value = moved[check]
    assert (value >= lo - 1e-9).all() and (value <= hi + 1e-9).all()
    # Every whole step count 1..6 occurs.
    assert set(np.round(value).astype(int)) == set(range(1, MAX_GRID_STEPS + 1))
    untouched = [v for k, v in moved.items() if k not in (check, _opposite(check))]
    for v in untouched:
        np.testing.assert_allclose(v, 0.0, atol=1e-9)


def _opposite(check: str) -> str:
    pairs = {"left": "right", "above": "below", "smaller": "larger"}
    pairs |= {v: k for k, v in pairs.items()}
    return pairs[check]


def test_grid_samples_respect_min_size() -> None:
    ref = np.array([10.0, 10.0, 5.0, 4.5])
    comp = np.full(50, composite_index(np.array([2, 2, Scale.ENLARGE]))[0])
    s = grid_samples(_rng(), ref, comp)
    assert (s[:, 2:] >= MIN_SIZE).all()
    assert (s[:, 3] == MIN_SIZE).any()


# --------------------------------------------------------------------------- transform batches


@pytest.mark.parametrize("seed", [0, 1, 7])
@pytest.mark.parametrize("ref_name", sorted(REFS))
def test_mt_batch_is_balanced_and_correctly_labelled(ref_name: str, seed: int) -> None:
    ref = REFS[ref_name]
    samples, labels = transform_batch(_rng(seed), ref, 81, "mt")
    assert samples.shape == (81, 4) and samples.dtype == np.float64
    assert labels.shape == (81, 3) and labels.dtype == np.int64
    counts = np.bincount(composite_index(labels), minlength=N_COMPOSITE)
    np.testing.assert_array_equal(counts, np.full(N_COMPOSITE, 3))
    np.testing.assert_array_equal(labels, mt_labels(samples, ref))
    # No duplicates other than the reference itself (the "stay" samples).
    moved = samples[~np.all(samples == ref, axis=1)]
    assert len(moved) == 78
    assert len(np.unique(moved, axis=0)) == 78


@pytest.mark.parametrize("n", [27, 30, 54, 100])
def test_mt_batch_other_sizes(n: int) -> None:
    ref = REFS["small"]
    samples, labels = transform_batch(_rng(3), ref, n, "mt")
    assert samples.shape == (n, 4) and labels.shape == (n, 3)
    counts = np.bincount(composite_index(labels), minlength=N_COMPOSITE)
    np.testing.assert_array_equal(counts, _quota(3, n, N_COMPOSITE))
    np.testing.assert_array_equal(labels, mt_labels(samples, ref))


@pytest.mark.parametrize("seed", [1, 2, 3])
@pytest.mark.parametrize("ref_name", sorted(REFS))
def test_st_batch_is_balanced_and_correctly_labelled(ref_name: str, seed: int) -> None:
    ref = REFS[ref_name]
    samples, labels = transform_batch(_rng(seed), ref, 81, "st")
    assert samples.shape == (81, 4) and labels.shape == (81, 1) and labels.dtype == np.int64
    counts = np.bincount(labels[:, 0], minlength=len(STAction))
    assert len(counts) == 11
    assert set(counts) <= {7, 8} and counts.sum() == 81
    assert (counts == 8).sum() == 81 - 77  # 81 = 11 * 7 + 4
    np.testing.assert_array_equal(counts, _quota(seed, 81, 11))
    np.testing.assert_array_equal(labels[:, 0], st_labels(samples, ref))


def test_st_batch_is_balanced_for_every_seed() -> None:
    ref = REFS["wide"]
    bad = []
    for seed in range(60):
        samples, labels = transform_batch(_rng(seed), ref, 81, "st")
        counts = np.bincount(labels[:, 0], minlength=11)
        if not np.array_equal(counts, _quota(seed, 81, 11)):
            bad.append((seed, counts.tolist()))
    assert bad == []


def test_first_of_each_takes_each_classes_first_draws_class_by_class() -> None:
    rng = _rng(5)
    for _ in range(200):
        classes = rng.integers(0, 27, size=rng.integers(0, 120))
        need = rng.integers(0, 4, size=27)
        expected = [i for c in range(27) for i in np.flatnonzero(classes == c)[: need[c]]]
        np.testing.assert_array_equal(first_of_each(classes, need), expected)
    hand = first_of_each(np.array([2, 0, 2, 2, 0]), np.array([1, 0, 2]))
    np.testing.assert_array_equal(hand, [1, 0, 2])  # class 0's first, then class 2's two


@pytest.mark.parametrize("mode", ["mt", "st"])
def test_transform_batch_is_deterministic(mode: str) -> None:
    ref = REFS["small"]
    s1, l1 = transform_batch(_rng(42), ref, 81, mode)  # type: ignore[arg-type]
    s2, l2 = transform_batch(_rng(42), ref, 81, mode)  # type: ignore[arg-type]
    np.testing.assert_array_equal(s1, s2)
    np.testing.assert_array_equal(l1, l2)
    s3, _ = transform_batch(_rng(43), ref, 81, mode)  # type: ignore[arg-type]
    assert not np.array_equal(s1, s3)


def test_transform_batch_does_not_touch_the_global_rng() -> None:
    """Everything draws from the Generator passed in; the legacy global RNG stays put."""
    before = np.random.get_state()[1].copy()  # noqa: NPY002
    transform_batch(_rng(0), REFS["small"], 81, "mt")
    transform_batch(_rng(0), REFS["small"], 81, "st")
    np.testing.assert_array_equal(np.random.get_state()[1], before)  # noqa: NPY002


# --------------------------------------------------------------------------- MDNet samplers

SAMPLERS = {"gaussian": gaussian_samples, "uniform": uniform_samples}


@pytest.mark.parametrize("kind", sorted(SAMPLERS))
@pytest.mark.parametrize(
    "box, trans, scale",
    [
        ([100.0, 50.0, 200.0, 100.0], 0.1, 1.3),
        ([160.0, 120.0, 40.0, 30.0], 1.0, 1.6),
        ([10.0, 10.0, 5.0, 5.0], 2.0, 3.0),  # sizes hit MIN_SIZE
    ],
    ids=["positives", "negatives", "tiny"],
)
def test_samplers_shapes_and_bounds(
    kind: str, box: list[float], trans: float, scale: float
) -> None:
    b = np.array(box)
    n = 500
    s = SAMPLERS[kind](_rng(1), b, n, trans, scale)
    assert s.shape == (n, 4) and s.dtype == np.float64
    assert np.isfinite(s).all()
    assert (s[:, 2:] >= MIN_SIZE).all()
    mean_size = b[2:].mean()
    assert (np.abs(s[:, :2] - b[:2]) <= trans * mean_size + 1e-9).all()
    factor = s[:, 2:] / b[2:]
    unclipped = (s[:, 2:] > MIN_SIZE).all(axis=1)
    assert (factor[unclipped] <= scale + 1e-9).all()
    assert (factor[unclipped] >= 1 / scale - 1e-9).all()
    # One factor for both sides: the aspect ratio is kept unless MIN_SIZE kicks in.
    np.testing.assert_allclose(factor[unclipped, 0], factor[unclipped, 1])
    # Not degenerate: positions do spread.
    assert s[:, 0].std() > 0.05 * trans * mean_size


@pytest.mark.parametrize("kind", sorted(SAMPLERS))
def test_samplers_deterministic_and_zero_n(kind: str) -> None:
    b = np.array([100.0, 50.0, 20.0, 10.0])
    sampler = SAMPLERS[kind]
    np.testing.assert_array_equal(
        sampler(_rng(9), b, 10, 1.0, 1.5), sampler(_rng(9), b, 10, 1.0, 1.5)
    )
    assert sampler(_rng(9), b, 0, 1.0, 1.5).shape == (0, 4)
    # trans 0 and scale 1: every sample is the box.
    np.testing.assert_array_equal(sampler(_rng(9), b, 5, 0.0, 1.0), np.tile(b, (5, 1)))


@pytest.mark.parametrize("iou_min", [0.7, 0.8, 0.6])
@pytest.mark.parametrize("box", [[100.0, 50.0, 200.0, 100.0], [160.0, 120.0, 40.0, 30.0]])
def test_positive_samples(box: list[float], iou_min: float) -> None:
    b = np.array(box)
    s = positive_samples(_rng(2), b, 200, iou_min=iou_min)
    assert s.shape == (200, 4)
    assert (iou_cxcywh(s, b[None]) >= iou_min).all()


@pytest.mark.parametrize("iou_max", [0.3, 0.5, 0.1])
@pytest.mark.parametrize("box", [[100.0, 50.0, 200.0, 100.0], [160.0, 120.0, 40.0, 30.0]])
def test_negative_samples(box: list[float], iou_max: float) -> None:
    b = np.array(box)
    s = negative_samples(_rng(3), b, 300, iou_max=iou_max)
    assert s.shape == (300, 4)
    assert (iou_cxcywh(s, b[None]) <= iou_max).all()


@pytest.mark.parametrize(
    "iou_min, iou_max, kind", [(0.4, 0.6, "gaussian"), (0.0, 0.2, "uniform"), (0.5, 0.7, "uniform")]
)
def test_iou_filtered_window(iou_min: float, iou_max: float, kind: str) -> None:
    b = np.array([160.0, 120.0, 40.0, 30.0])
    s = iou_filtered(_rng(4), b, 100, iou_min, iou_max, kind, 1.0, 1.5)
    assert len(s) == 100
    iou = iou_cxcywh(s, b[None])
    assert ((iou >= iou_min) & (iou <= iou_max)).all()


@pytest.mark.parametrize(
    "iou_min, iou_max, trans",
    [(0.999999, 1.0, 5.0), (0.95, 0.96, 50.0), (1.1, 2.0, 0.1)],
    ids=["near-one", "narrow-far", "impossible"],
)
def test_iou_filtered_gives_up_rather_than_looping(
    iou_min: float, iou_max: float, trans: float
) -> None:
    b = np.array([160.0, 120.0, 40.0, 30.0])
    started = time.perf_counter()
    s = iou_filtered(_rng(5), b, 500, iou_min, iou_max, "gaussian", trans, 1.3)
    assert time.perf_counter() - started < 1.0
    assert s.ndim == 2 and s.shape[1] == 4 and len(s) < 500
    iou = iou_cxcywh(s, b[None])
    assert ((iou >= iou_min) & (iou <= iou_max)).all()


def test_iou_filtered_max_rounds_bounds_the_draws() -> None:
    """Each round draws max(2n, 16) candidates: one round of an easy range suffices."""
    b = np.array([160.0, 120.0, 40.0, 30.0])
    rng = _rng(6)
    s = iou_filtered(rng, b, 10, 0.0, 1.0, "uniform", 1.0, 1.5, max_rounds=1)
    assert len(s) == 10
    expected = uniform_samples(_rng(6), b, 20, 1.0, 1.5)[:10]
    np.testing.assert_array_equal(s, expected)
    assert len(iou_filtered(_rng(6), b, 10, 1.1, 2.0, "uniform", 1.0, 1.5, max_rounds=0)) == 0
