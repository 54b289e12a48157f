"""Actions: MT/ST refinements and their training labels, against hand-computed values."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from tracker_core.actions import (
    GROUP_NAMES,
    GROUPS,
    N_COMPOSITE,
    NULL_ACTION,
    SIGMA,
    HShift,
    Scale,
    STAction,
    VShift,
    action_names,
    apply,
    apply_mt,
    apply_st,
    composite_actions,
    composite_index,
    group_iou,
    is_stop,
    mt_labels,
    st_labels,
)
from tracker_core.boxes import MIN_SIZE, iou_cxcywh

# A box whose sigma-steps are round numbers: 0.03 * 200 = 6 px, 0.03 * 100 = 3 px.
BOX = np.array([100.0, 50.0, 200.0, 100.0])
L, R, U, D, E, S, N = (
    HShift.LEFT,
    HShift.RIGHT,
    VShift.UP,
    VShift.DOWN,
    Scale.ENLARGE,
    Scale.REDUCE,
    NULL_ACTION,
)


def test_constants() -> None:
    assert SIGMA == 0.03
    assert N_COMPOSITE == 27
    assert NULL_ACTION == HShift.NONE == VShift.NONE == Scale.NONE == 2
    assert (HShift, VShift, Scale) == GROUPS
    assert GROUP_NAMES == ("horizontal", "vertical", "scale")
    assert len(STAction) == 11 and STAction.STOP == 10


# --------------------------------------------------------------------------- applying actions


@pytest.mark.parametrize(
    "actions, expected",
    [
        ((N, N, N), [100.0, 50.0, 200.0, 100.0]),
        ((L, N, N), [94.0, 50.0, 200.0, 100.0]),
        ((R, N, N), [106.0, 50.0, 200.0, 100.0]),
        ((N, U, N), [100.0, 47.0, 200.0, 100.0]),
        ((N, D, N), [100.0, 53.0, 200.0, 100.0]),
        ((N, N, E), [100.0, 50.0, 206.0, 103.0]),
        ((N, N, S), [100.0, 50.0, 194.0, 97.0]),
        ((L, U, S), [94.0, 47.0, 194.0, 97.0]),  # shifts use the box before scaling
        ((R, D, E), [106.0, 53.0, 206.0, 103.0]),
        ((R, U, N), [106.0, 47.0, 200.0, 100.0]),
        ((L, N, E), [94.0, 50.0, 206.0, 103.0]),
    ],
    ids=[
        "none",
        "left",
        "right",
        "up",
        "down",
        "enlarge",
        "reduce",
        "left-up-reduce",
        "right-down-enlarge",
        "right-up",
        "left-enlarge",
    ],
)
def test_apply_mt(actions: tuple[int, int, int], expected: list[float]) -> None:
    out = apply_mt(BOX, np.array(actions))
    assert out.shape == (1, 4) and out.dtype == np.float64
    np.testing.assert_allclose(out[0], expected, rtol=0, atol=1e-9)
    np.testing.assert_allclose(apply("mt", BOX, np.array(actions))[0], expected, atol=1e-9)


@pytest.mark.parametrize(
    "action, expected",
    [
        (STAction.LEFT, [94.0, 50.0, 200.0, 100.0]),
        (STAction.RIGHT, [106.0, 50.0, 200.0, 100.0]),
        (STAction.UP, [100.0, 47.0, 200.0, 100.0]),
        (STAction.DOWN, [100.0, 53.0, 200.0, 100.0]),
        (STAction.LEFT2, [88.0, 50.0, 200.0, 100.0]),
        (STAction.RIGHT2, [112.0, 50.0, 200.0, 100.0]),
        (STAction.UP2, [100.0, 44.0, 200.0, 100.0]),
        (STAction.DOWN2, [100.0, 56.0, 200.0, 100.0]),
        (STAction.ENLARGE, [100.0, 50.0, 206.0, 103.0]),
        (STAction.REDUCE, [100.0, 50.0, 194.0, 97.0]),
        (STAction.STOP, [100.0, 50.0, 200.0, 100.0]),
    ],
    ids=lambda v: v.name.lower() if isinstance(v, STAction) else None,
)
def test_apply_st(action: STAction, expected: list[float]) -> None:
    out = apply_st(BOX, np.array([action]))
    assert out.shape == (1, 4)
    np.testing.assert_allclose(out[0], expected, rtol=0, atol=1e-9)
    np.testing.assert_allclose(apply("st", BOX, np.array([action]))[0], expected, atol=1e-9)


@pytest.mark.parametrize(
    "mode, actions, sigma, expected",
    [
        ("mt", (R, D, E), 0.1, [120.0, 60.0, 220.0, 110.0]),
        ("mt", (L, U, S), 0.5, [0.0, 0.0, 100.0, 50.0]),
        ("st", (STAction.LEFT2,), 0.1, [60.0, 50.0, 200.0, 100.0]),
        ("st", (STAction.UP2,), 0.25, [100.0, 0.0, 200.0, 100.0]),
        ("mt", (R, N, N), 0.0, [100.0, 50.0, 200.0, 100.0]),
    ],
    ids=["mt-0.1", "mt-0.5", "st-0.1", "st-0.25", "sigma-0"],
)
def test_apply_custom_sigma(
    mode: str, actions: tuple[int, ...], sigma: float, expected: list[float]
) -> None:
    out = apply(mode, BOX, np.array(actions), sigma=sigma)  # type: ignore[arg-type]
    np.testing.assert_allclose(out[0], expected, rtol=0, atol=1e-9)


@pytest.mark.parametrize(
    "mode, action",
    [("mt", (N, N, S)), ("st", (STAction.REDUCE,))],
    ids=["mt", "st"],
)
def test_reduce_stops_at_min_size(mode: str, action: tuple[int, ...]) -> None:
    tiny = np.array([10.0, 10.0, MIN_SIZE, 4.1])
    out = apply(mode, tiny, np.array(action))  # type: ignore[arg-type]
    np.testing.assert_allclose(out[0], [10.0, 10.0, MIN_SIZE, MIN_SIZE], atol=1e-12)


def test_apply_mt_batched_matches_single() -> None:
    all_actions = np.array(list(itertools.product(range(3), repeat=3)))  # (27, 3)
    rng = np.random.default_rng(0)
    boxes = np.column_stack([rng.uniform(0, 300, (27, 2)), rng.uniform(10, 200, (27, 2))])
    out = apply_mt(boxes, all_actions)
    assert out.shape == (27, 4)
    for i in range(27):
        np.testing.assert_array_equal(out[i], apply_mt(boxes[i], all_actions[i])[0])
    # Each row moved by exactly its own steps.
    sign = np.where(all_actions == 0, -1.0, np.where(all_actions == 1, 1.0, 0.0))
    np.testing.assert_allclose(out[:, 0], boxes[:, 0] + sign[:, 0] * SIGMA * boxes[:, 2])
    np.testing.assert_allclose(out[:, 1], boxes[:, 1] + sign[:, 1] * SIGMA * boxes[:, 3])
    np.testing.assert_allclose(out[:, 2], boxes[:, 2] * (1 - sign[:, 2] * SIGMA))
    np.testing.assert_allclose(out[:, 3], boxes[:, 3] * (1 - sign[:, 2] * SIGMA))


def test_apply_st_batched_matches_single() -> None:
    acts = np.arange(11)
    boxes = np.tile(BOX, (11, 1))
    out = apply_st(boxes, acts)
    for a in acts:
        np.testing.assert_array_equal(out[a], apply_st(BOX, np.array([a]))[0])
    np.testing.assert_array_equal(boxes, np.tile(BOX, (11, 1)))  # input untouched


@pytest.mark.parametrize(
    "mode, actions, expected",
    [
        ("mt", [2, 2, 2], True),
        ("mt", [[2, 2, 2]], True),
        ("mt", [2, 2, 0], False),
        ("mt", [0, 2, 2], False),
        ("mt", [2, 1, 2], False),
        ("mt", [0, 0, 0], False),
        ("st", [10], True),
        ("st", [STAction.STOP], True),
        ("st", [0], False),
        ("st", [9], False),
        ("st", [2], False),  # 2 is NULL_ACTION in MT but UP in ST
    ],
    ids=[
        "mt-all-none",
        "mt-all-none-2d",
        "mt-scale",
        "mt-left",
        "mt-down",
        "mt-all-first",
        "st-stop",
        "st-stop-enum",
        "st-left",
        "st-reduce",
        "st-up",
    ],
)
def test_is_stop(mode: str, actions: list[int], expected: bool) -> None:
    assert is_stop(mode, np.array(actions)) is expected  # type: ignore[arg-type]


# --------------------------------------------------------------------------- MT labels


def _shifted(dx_steps: float = 0.0, dy_steps: float = 0.0, scale_steps: float = 0.0):
    """BOX displaced by whole/partial refinement steps (scale: (1+sigma)^k)."""
    f = (1.0 + SIGMA) ** scale_steps
    return np.array(
        [
            BOX[0] + dx_steps * SIGMA * BOX[2],
            BOX[1] + dy_steps * SIGMA * BOX[3],
            BOX[2] * f,
            BOX[3] * f,
        ]
    )


@pytest.mark.parametrize(
    "sample, expected",
    [
        (_shifted(), (N, N, N)),
        (_shifted(dx_steps=-2), (R, N, N)),  # left of the target -> move right
        (_shifted(dx_steps=2), (L, N, N)),
        (_shifted(dx_steps=-1), (R, N, N)),
        (_shifted(dx_steps=-6), (R, N, N)),
        (_shifted(dx_steps=-0.6), (R, N, N)),  # a step brings it closer (0.4 off)
        (_shifted(dx_steps=-0.4), (N, N, N)),  # a step overshoots (0.6 off)
        (_shifted(dy_steps=-2), (N, D, N)),  # above the target -> move down
        (_shifted(dy_steps=3), (N, U, N)),
        (_shifted(scale_steps=-2), (N, N, E)),  # too small -> enlarge, no shift
        (_shifted(scale_steps=-1), (N, N, E)),
        (_shifted(scale_steps=2), (N, N, S)),  # too large -> reduce
        (_shifted(scale_steps=-0.4), (N, N, N)),  # a step overshoots
        (_shifted(dx_steps=-2, dy_steps=-2), (R, D, N)),  # diagonal, right size
        (_shifted(dx_steps=3, dy_steps=-1), (L, D, N)),
        (_shifted(dx_steps=2, dy_steps=2, scale_steps=2), (L, U, S)),
        (_shifted(dx_steps=-4, dy_steps=4, scale_steps=-3), (R, U, E)),
        (_shifted(dx_steps=-1000), (N, N, N)),  # no overlap: all ties -> null
    ],
    ids=[
        "perfect",
        "left-of-target",
        "right-of-target",
        "one-step-left",
        "six-steps-left",
        "0.6-steps-left",
        "0.4-steps-left",
        "above",
        "below",
        "too-small",
        "one-step-small",
        "too-large",
        "0.4-steps-small",
        "diagonal-up-left",
        "diagonal-right-up",
        "all-three",
        "all-three-other",
        "disjoint-x",
    ],
)
def test_mt_labels(sample: np.ndarray, expected: tuple[int, int, int]) -> None:
    labels = mt_labels(sample, BOX)
    assert labels.shape == (1, 3) and labels.dtype == np.int64
    assert tuple(labels[0]) == tuple(int(e) for e in expected)


def test_mt_labels_diagonal_is_not_the_plain_iou_argmax() -> None:
    """The per-dimension rule is what labels a diagonal box 'scale: none'.

    With the plain 2-D IoU (other groups null) enlarging would win for this sample; the
    module documents that it deliberately scores each group on its own dimensions.
    """
    sample = _shifted(dx_steps=-2, dy_steps=-2)
    grown = apply_mt(sample, np.array([N, N, E]))
    assert iou_cxcywh(grown, BOX[None])[0] > iou_cxcywh(sample[None], BOX[None])[0]
    assert mt_labels(sample, BOX)[0, 2] == Scale.NONE


def test_mt_labels_batched() -> None:
    samples = np.stack(
        [_shifted(), _shifted(dx_steps=-2), _shifted(dy_steps=-2), _shifted(scale_steps=-2)]
    )
    np.testing.assert_array_equal(
        mt_labels(samples, BOX), [[N, N, N], [R, N, N], [N, D, N], [N, N, E]]
    )


def test_mt_labels_of_a_batch_are_each_sample_s_own() -> None:
    """Labelling many samples at once (one batched pass over all group actions) gives each
    the label it gets alone, on random boxes of any size, ties included."""
    rng = np.random.default_rng(0)
    for _ in range(50):
        ref = np.array([*rng.uniform(0, 500, 2), *rng.uniform(2, 200, 2)])
        n = int(rng.integers(1, 40))
        samples = ref + rng.normal(0, 0.1, (n, 4)) * np.r_[ref[2:], ref[2:]]
        samples[:, 2:] = np.abs(samples[:, 2:]) + 0.5
        samples[: n // 3] = ref  # exact ties: "none" everywhere
        alone = np.concatenate([mt_labels(b, ref) for b in samples])
        np.testing.assert_array_equal(mt_labels(samples, ref), alone)


def test_mt_labels_custom_sigma() -> None:
    # 2 steps of 0.03 are 12 px: with sigma 0.1 (20 px steps) a step overshoots by 8 px,
    # still better than 12 px off.
    assert tuple(mt_labels(_shifted(dx_steps=-2), BOX, sigma=0.1)[0]) == (R, N, N)
    # 0.4 steps of 0.03 = 2.4 px: a 20 px step overshoots -> none.
    assert tuple(mt_labels(_shifted(dx_steps=-0.4), BOX, sigma=0.1)[0]) == (N, N, N)


@pytest.mark.parametrize(
    "group, sample, expected",
    [
        (0, _shifted(dx_steps=-2), 188.0 / 212.0),  # intervals [-12,188] vs [0,200]
        (1, _shifted(dx_steps=-2), 1.0),  # vertical untouched
        (2, _shifted(dx_steps=-2), 1.0),  # same size
        (1, _shifted(dy_steps=-2), 94.0 / 106.0),
        (2, _shifted(scale_steps=1), 1.0 / 1.03**2),
        (0, _shifted(scale_steps=1), 1.0 / 1.03),
    ],
    ids=["h-shift", "v-of-h-shift", "s-of-h-shift", "v-shift", "scale", "h-of-scale"],
)
def test_group_iou(group: int, sample: np.ndarray, expected: float) -> None:
    assert group_iou(group, sample, BOX)[0] == pytest.approx(expected, rel=1e-12)


# --------------------------------------------------------------------------- ST labels


@pytest.mark.parametrize(
    "sample, expected",
    [
        (_shifted(), STAction.STOP),
        (_shifted(dx_steps=-1), STAction.RIGHT),
        (_shifted(dx_steps=-2), STAction.RIGHT2),
        (_shifted(dx_steps=-5), STAction.RIGHT2),
        (_shifted(dx_steps=1), STAction.LEFT),
        (_shifted(dx_steps=2), STAction.LEFT2),
        (_shifted(dy_steps=-1), STAction.DOWN),
        (_shifted(dy_steps=-2), STAction.DOWN2),
        (_shifted(dy_steps=1), STAction.UP),
        (_shifted(dy_steps=2), STAction.UP2),
        (_shifted(scale_steps=-1), STAction.ENLARGE),
        (_shifted(scale_steps=1), STAction.REDUCE),
        (_shifted(dx_steps=-0.4), STAction.STOP),
        (_shifted(dx_steps=-1000), STAction.STOP),  # no overlap at all: ties -> stop
    ],
    ids=[
        "perfect",
        "1-step-left",
        "2-steps-left",
        "5-steps-left",
        "1-step-right",
        "2-steps-right",
        "1-step-above",
        "2-steps-above",
        "1-step-below",
        "2-steps-below",
        "too-small",
        "too-large",
        "0.4-steps-left",
        "disjoint",
    ],
)
def test_st_labels(sample: np.ndarray, expected: STAction) -> None:
    labels = st_labels(sample, BOX)
    assert labels.shape == (1,) and labels.dtype == np.int64
    assert STAction(int(labels[0])) is expected


def test_st_labels_batched() -> None:
    samples = np.stack([_shifted(), _shifted(dx_steps=-1), _shifted(dx_steps=-2)])
    np.testing.assert_array_equal(st_labels(samples, BOX), [10, 1, 5])


# --------------------------------------------------------------------------- composites


@pytest.mark.parametrize(
    "actions, index",
    [
        ((0, 0, 0), 0),
        ((0, 0, 1), 1),
        ((0, 1, 0), 3),
        ((1, 0, 0), 9),
        ((1, 0, 2), 11),
        ((2, 2, 1), 25),
        ((2, 2, 2), 26),
    ],
    ids=str,
)
def test_composite_index_values(actions: tuple[int, int, int], index: int) -> None:
    assert composite_index(np.array(actions))[0] == index
    np.testing.assert_array_equal(composite_actions(np.array([index]))[0], actions)


def test_composite_bijection() -> None:
    idx = np.arange(N_COMPOSITE)
    acts = composite_actions(idx)
    assert acts.shape == (27, 3)
    assert {tuple(a) for a in acts} == set(itertools.product(range(3), repeat=3))
    np.testing.assert_array_equal(composite_index(acts), idx)
    all_actions = np.array(list(itertools.product(range(3), repeat=3)))
    np.testing.assert_array_equal(composite_actions(composite_index(all_actions)), all_actions)
    assert composite_index(np.full(3, NULL_ACTION))[0] == 26


# --------------------------------------------------------------------------- names


def test_action_names() -> None:
    mt = action_names("mt")
    assert mt == (
        ("left", "right", "none"),
        ("up", "down", "none"),
        ("enlarge", "reduce", "none"),
    )
    st = action_names("st")
    assert len(st) == 1 and len(st[0]) == 11
    assert st[0][STAction.LEFT2] == "left2" and st[0][-1] == "stop"
    assert st[0] == (
        "left",
        "right",
        "up",
        "down",
        "left2",
        "right2",
        "up2",
        "down2",
        "enlarge",
        "reduce",
        "stop",
    )
