"""Boxes: validation, format round trips, IoU and clipping against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tracker_core.boxes import (
    MIN_SIZE,
    Box,
    clip_box,
    clip_cxcywh,
    cxcywh_to_xywh,
    cxcywh_to_xyxy,
    iou_cxcywh,
    xywh_to_cxcywh,
    xyxy_to_cxcywh,
)

NAN, INF = math.nan, math.inf


# --------------------------------------------------------------------------- Box validation


@pytest.mark.parametrize(
    "cx, cy, w, h",
    [
        (10.0, 10.0, 0.0, 5.0),
        (10.0, 10.0, 5.0, 0.0),
        (10.0, 10.0, 0.0, 0.0),
        (10.0, 10.0, -1.0, 5.0),
        (10.0, 10.0, 5.0, -0.5),
        (10.0, 10.0, -3.0, -3.0),
        (NAN, 10.0, 5.0, 5.0),
        (10.0, NAN, 5.0, 5.0),
        (10.0, 10.0, NAN, 5.0),
        (10.0, 10.0, 5.0, NAN),
        (INF, 10.0, 5.0, 5.0),
        (10.0, -INF, 5.0, 5.0),
        (10.0, 10.0, INF, 5.0),
        (10.0, 10.0, 5.0, INF),
    ],
    ids=[
        "zero-w",
        "zero-h",
        "zero-both",
        "negative-w",
        "negative-h",
        "negative-both",
        "nan-cx",
        "nan-cy",
        "nan-w",
        "nan-h",
        "inf-cx",
        "-inf-cy",
        "inf-w",
        "inf-h",
    ],
)
def test_box_rejects_invalid_values(cx: float, cy: float, w: float, h: float) -> None:
    with pytest.raises(ValueError):
        Box(cx, cy, w, h)


@pytest.mark.parametrize(
    "xywh",
    [(0.0, 0.0, 1.0, 1.0), (-5.0, 3.0, 0.5, 100.0), (1e-3, 1e-3, 1e-6, 1e-6)],
    ids=["unit", "negative-origin-half-pixel", "tiny"],
)
def test_box_accepts_valid_values(xywh: tuple[float, float, float, float]) -> None:
    box = Box.from_xywh(*xywh)
    assert box.to_xywh() == pytest.approx(xywh)


@pytest.mark.parametrize(
    "factory, args",
    [
        (Box.from_xywh, (10.0, 10.0, 0.0, 5.0)),
        (Box.from_xywh, (NAN, 0.0, 1.0, 1.0)),
        (Box.from_xyxy, (10.0, 10.0, 10.0, 20.0)),  # x2 == x1: zero width
        (Box.from_xyxy, (10.0, 10.0, 5.0, 20.0)),  # x2 < x1: negative width
        (Box.from_array, (np.array([0.0, 0.0, 1.0, INF]),)),
    ],
    ids=["xywh-zero-w", "xywh-nan", "xyxy-zero-w", "xyxy-flipped", "array-inf"],
)
def test_box_constructors_validate(factory, args: tuple) -> None:
    with pytest.raises(ValueError):
        factory(*args)


def test_box_is_frozen() -> None:
    box = Box(1.0, 2.0, 3.0, 4.0)
    with pytest.raises(AttributeError):
        box.cx = 5.0  # type: ignore[misc]


# --------------------------------------------------------------------------- scalar conversions


@pytest.mark.parametrize(
    "xywh, cxcywh, xyxy",
    [
        ((0.0, 0.0, 10.0, 20.0), (5.0, 10.0, 10.0, 20.0), (0.0, 0.0, 10.0, 20.0)),
        ((0.5, 0.5, 1.0, 1.0), (1.0, 1.0, 1.0, 1.0), (0.5, 0.5, 1.5, 1.5)),
        ((10.25, 3.5, 0.5, 7.0), (10.5, 7.0, 0.5, 7.0), (10.25, 3.5, 10.75, 10.5)),
        ((-4.0, -2.0, 8.0, 4.0), (0.0, 0.0, 8.0, 4.0), (-4.0, -2.0, 4.0, 2.0)),
        ((99.75, 0.25, 0.5, 0.5), (100.0, 0.5, 0.5, 0.5), (99.75, 0.25, 100.25, 0.75)),
    ],
    ids=["origin", "half-pixel", "quarter-pixel", "negative-origin", "tiny-half"],
)
def test_box_conversions(
    xywh: tuple[float, ...], cxcywh: tuple[float, ...], xyxy: tuple[float, ...]
) -> None:
    box = Box.from_xywh(*xywh)
    # All these values are exact binary fractions: the conversions are exact too.
    assert (box.cx, box.cy, box.w, box.h) == cxcywh
    assert box.to_xywh() == xywh
    assert box.to_xyxy() == xyxy
    assert Box.from_xyxy(*xyxy) == box
    np.testing.assert_array_equal(box.to_array(), np.array(cxcywh))
    assert box.to_array().dtype == np.float64
    assert Box.from_array(box.to_array()) == box
    assert box.area == cxcywh[2] * cxcywh[3]


def test_box_from_array_accepts_any_shape_of_four() -> None:
    assert Box.from_array(np.array([[1, 2, 3, 4]], dtype=np.int32)) == Box(1.0, 2.0, 3.0, 4.0)
    with pytest.raises(ValueError):
        Box.from_array(np.arange(5.0))


# --------------------------------------------------------------------------- batched conversions

XYWH = np.array(
    [
        [0.0, 0.0, 10.0, 20.0],
        [0.5, 0.5, 1.0, 1.0],
        [10.25, 3.5, 0.5, 7.0],
        [-4.0, -2.0, 8.0, 4.0],
    ]
)
CXCYWH = np.array(
    [
        [5.0, 10.0, 10.0, 20.0],
        [1.0, 1.0, 1.0, 1.0],
        [10.5, 7.0, 0.5, 7.0],
        [0.0, 0.0, 8.0, 4.0],
    ]
)
XYXY = np.array(
    [
        [0.0, 0.0, 10.0, 20.0],
        [0.5, 0.5, 1.5, 1.5],
        [10.25, 3.5, 10.75, 10.5],
        [-4.0, -2.0, 4.0, 2.0],
    ]
)


@pytest.mark.parametrize(
    "fn, src, expected",
    [
        (xywh_to_cxcywh, XYWH, CXCYWH),
        (cxcywh_to_xywh, CXCYWH, XYWH),
        (cxcywh_to_xyxy, CXCYWH, XYXY),
        (xyxy_to_cxcywh, XYXY, CXCYWH),
    ],
    ids=["xywh->cxcywh", "cxcywh->xywh", "cxcywh->xyxy", "xyxy->cxcywh"],
)
def test_batched_conversions(fn, src: np.ndarray, expected: np.ndarray) -> None:
    before = src.copy()
    out = fn(src)
    np.testing.assert_array_equal(out, expected)
    assert out.dtype == np.float64 and out.shape == (4, 4)
    np.testing.assert_array_equal(src, before)  # input untouched


def test_batched_matches_scalar() -> None:
    for row in XYWH:
        box = Box.from_xywh(*row)
        np.testing.assert_array_equal(xywh_to_cxcywh(row)[0], box.to_array())
        np.testing.assert_array_equal(cxcywh_to_xyxy(box.to_array())[0], box.to_xyxy())


def test_batched_round_trips_on_random_boxes() -> None:
    rng = np.random.default_rng(0)
    boxes = np.column_stack([rng.uniform(-500, 500, (100, 2)), rng.uniform(0.5, 300, (100, 2))])
    np.testing.assert_allclose(cxcywh_to_xywh(xywh_to_cxcywh(boxes)), boxes, rtol=0, atol=1e-12)
    np.testing.assert_allclose(xyxy_to_cxcywh(cxcywh_to_xyxy(boxes)), boxes, rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    "fn", [xywh_to_cxcywh, cxcywh_to_xywh, cxcywh_to_xyxy, xyxy_to_cxcywh], ids=lambda f: f.__name__
)
def test_batched_accepts_single_row_and_ints(fn) -> None:
    out = fn([1, 2, 3, 4])
    assert out.shape == (1, 4) and out.dtype == np.float64


@pytest.mark.parametrize(
    "shape", [(3,), (2, 3), (2, 5), (2, 2, 4), (0,)], ids=["3", "2x3", "2x5", "2x2x4", "empty-1d"]
)
def test_batched_rejects_bad_shapes(shape: tuple[int, ...]) -> None:
    with pytest.raises(ValueError):
        cxcywh_to_xyxy(np.zeros(shape))


def test_batched_empty() -> None:
    assert cxcywh_to_xyxy(np.zeros((0, 4))).shape == (0, 4)
    assert iou_cxcywh(np.zeros((0, 4)), np.array([[1.0, 1.0, 1.0, 1.0]])).shape == (0,)


# --------------------------------------------------------------------------- IoU

REF = [50.0, 50.0, 20.0, 20.0]  # xyxy 40..60 both ways, area 400


@pytest.mark.parametrize(
    "a, b, expected",
    [
        (REF, REF, 1.0),
        (REF, [100.0, 100.0, 20.0, 20.0], 0.0),  # disjoint
        (REF, [70.0, 50.0, 20.0, 20.0], 0.0),  # touching edge: zero intersection
        (REF, [60.0, 50.0, 20.0, 20.0], 1.0 / 3.0),  # half overlap: 200 / 600
        (REF, [50.0, 60.0, 20.0, 20.0], 1.0 / 3.0),  # half overlap vertically
        (REF, [60.0, 60.0, 20.0, 20.0], 100.0 / 700.0),  # quarter overlap
        (REF, [50.0, 50.0, 10.0, 10.0], 0.25),  # contained: 100 / 400
        ([50.0, 50.0, 10.0, 10.0], REF, 0.25),  # container (symmetric)
        (REF, [45.0, 45.0, 10.0, 10.0], 0.25),  # contained, touching the corner
        (REF, [50.0, 50.0, 40.0, 10.0], 200.0 / 600.0),  # cross: 20x10 / (400+400-200)
        ([0.5, 0.5, 1.0, 1.0], [1.0, 0.5, 1.0, 1.0], 0.5 / 1.5),  # half-pixel shift
        (REF, [50.0, 50.0, 0.0, 20.0], 0.0),  # zero width
        (REF, [50.0, 50.0, 20.0, 0.0], 0.0),  # zero height
        ([50.0, 50.0, 0.0, 0.0], [50.0, 50.0, 0.0, 0.0], 0.0),  # both zero area: no 0/0
        (REF, [50.0, 50.0, -20.0, 20.0], 0.0),  # negative width
        (REF, [50.0, 50.0, -20.0, -20.0], 0.0),  # negative both (positive product)
        (REF, [NAN, 50.0, 20.0, 20.0], 0.0),
        (REF, [50.0, 50.0, NAN, NAN], 0.0),
        ([NAN] * 4, [NAN] * 4, 0.0),
        (REF, [50.0, 50.0, INF, 20.0], 0.0),  # infinite area: inter/union = inf/inf
    ],
    ids=[
        "identical",
        "disjoint",
        "touching",
        "half-x",
        "half-y",
        "quarter",
        "contained",
        "container",
        "contained-corner",
        "cross",
        "half-pixel",
        "zero-w",
        "zero-h",
        "both-zero",
        "negative-w",
        "negative-wh",
        "nan-cx",
        "nan-size",
        "nan-both",
        "inf-w",
    ],
)
def test_iou_cases(a: list[float], b: list[float], expected: float) -> None:
    with np.errstate(all="ignore"):
        out = iou_cxcywh(np.array([a]), np.array([b]))
    assert out.shape == (1,)
    assert out[0] == pytest.approx(expected, abs=1e-12)


def test_iou_broadcasts_n_against_one() -> None:
    a = np.array(
        [
            REF,
            [60.0, 50.0, 20.0, 20.0],
            [100.0, 100.0, 20.0, 20.0],
            [50.0, 50.0, 10.0, 10.0],
            [NAN, 50.0, 20.0, 20.0],
            [50.0, 50.0, 0.0, 20.0],
        ]
    )
    expected = [1.0, 1.0 / 3.0, 0.0, 0.25, 0.0, 0.0]
    np.testing.assert_allclose(iou_cxcywh(a, np.array([REF])), expected, atol=1e-12)
    # A bare (4,) reference is a batch of one and broadcasts the same way.
    np.testing.assert_allclose(iou_cxcywh(a, np.array(REF)), expected, atol=1e-12)
    # And the other way round.
    np.testing.assert_allclose(iou_cxcywh(np.array([REF]), a), expected, atol=1e-12)


def test_iou_pairwise_n_against_n() -> None:
    a = np.array([REF, REF, [0.5, 0.5, 1.0, 1.0]])
    b = np.array([REF, [60.0, 50.0, 20.0, 20.0], [0.5, 0.5, 1.0, 1.0]])
    np.testing.assert_allclose(iou_cxcywh(a, b), [1.0, 1.0 / 3.0, 1.0], atol=1e-12)


def test_iou_is_symmetric_and_bounded_on_random_boxes() -> None:
    rng = np.random.default_rng(1)
    a = np.column_stack([rng.uniform(0, 100, (200, 2)), rng.uniform(1, 50, (200, 2))])
    b = np.column_stack([rng.uniform(0, 100, (200, 2)), rng.uniform(1, 50, (200, 2))])
    ab, ba = iou_cxcywh(a, b), iou_cxcywh(b, a)
    np.testing.assert_allclose(ab, ba, atol=1e-15)
    assert ((ab >= 0) & (ab <= 1)).all()
    np.testing.assert_allclose(iou_cxcywh(a, a), 1.0, atol=1e-12)


def test_iou_is_translation_and_scale_invariant() -> None:
    a = np.array([[60.0, 50.0, 20.0, 20.0]])
    b = np.array([REF])
    moved = np.array([[1000.25, -3.5, 0.0, 0.0]])
    scaled_a, scaled_b = a * [3.0, 3.0, 3.0, 3.0], b * [3.0, 3.0, 3.0, 3.0]
    base = iou_cxcywh(a, b)[0]
    assert iou_cxcywh(a + moved, b + moved)[0] == pytest.approx(base)
    assert iou_cxcywh(scaled_a, scaled_b)[0] == pytest.approx(base)


# --------------------------------------------------------------------------- clipping


@pytest.mark.parametrize(
    "box, expected",
    [
        ([50.0, 40.0, 20.0, 10.0], [50.0, 40.0, 20.0, 10.0]),  # inside: unchanged
        ([95.0, 40.0, 20.0, 10.0], [95.0, 40.0, 20.0, 10.0]),  # sticks out: kept
        ([150.0, 40.0, 20.0, 10.0], [100.0, 40.0, 20.0, 10.0]),  # right of the frame
        ([-30.0, 40.0, 20.0, 10.0], [0.0, 40.0, 20.0, 10.0]),  # left of the frame
        ([50.0, -1.0, 20.0, 10.0], [50.0, 0.0, 20.0, 10.0]),  # above
        ([50.0, 500.0, 20.0, 10.0], [50.0, 80.0, 20.0, 10.0]),  # below
        ([-5.0, 999.0, 20.0, 10.0], [0.0, 80.0, 20.0, 10.0]),  # corner
        ([50.0, 40.0, 1.0, 0.5], [50.0, 40.0, MIN_SIZE, MIN_SIZE]),  # too small
        ([50.0, 40.0, 300.0, 200.0], [50.0, 40.0, 100.0, 80.0]),  # larger than the frame
        ([50.0, 40.0, -10.0, 0.0], [50.0, 40.0, MIN_SIZE, MIN_SIZE]),  # degenerate sizes
        ([0.0, 80.0, 4.0, 80.0], [0.0, 80.0, 4.0, 80.0]),  # on the limits: unchanged
        ([250.5, -7.25, 0.25, 1000.0], [100.0, 0.0, MIN_SIZE, 80.0]),  # everything at once
    ],
    ids=[
        "inside",
        "sticks-out",
        "right",
        "left",
        "above",
        "below",
        "corner",
        "too-small",
        "too-large",
        "degenerate",
        "limits",
        "all",
    ],
)
def test_clip_cxcywh(box: list[float], expected: list[float]) -> None:
    src = np.array([box])
    out = clip_cxcywh(src, width=100, height=80)
    np.testing.assert_array_equal(out, np.array([expected]))
    np.testing.assert_array_equal(src, np.array([box]))  # input untouched


def test_clip_batched_and_box() -> None:
    boxes = np.array([[150.0, 40.0, 20.0, 10.0], [50.0, 40.0, 1.0, 0.5]])
    out = clip_cxcywh(boxes, 100, 80)
    np.testing.assert_array_equal(out, [[100.0, 40.0, 20.0, 10.0], [50.0, 40.0, 4.0, 4.0]])
    assert clip_box(Box(-30.0, 500.0, 300.0, 2.0), 100, 80) == Box(0.0, 80.0, 100.0, MIN_SIZE)


def test_clip_custom_min_size_and_tiny_frame() -> None:
    out = clip_cxcywh(np.array([[5.0, 5.0, 1.0, 50.0]]), 100, 80, min_size=10.0)
    np.testing.assert_array_equal(out, [[5.0, 5.0, 10.0, 50.0]])
    # A frame smaller than min_size: the size floor wins (max(frame, min_size)).
    out = clip_cxcywh(np.array([[1.0, 1.0, 1.0, 50.0]]), 2, 3)
    np.testing.assert_array_equal(out, [[1.0, 1.0, MIN_SIZE, MIN_SIZE]])


def test_clipped_box_always_overlaps_the_frame() -> None:
    """Centre in the frame and positive size: a clipped box never leaves the image."""
    rng = np.random.default_rng(2)
    boxes = np.column_stack([rng.uniform(-500, 600, (300, 2)), rng.uniform(-10, 400, (300, 2))])
    out = clip_cxcywh(boxes, 100, 80)
    frame = np.array([[50.0, 40.0, 100.0, 80.0]])
    assert (iou_cxcywh(out, frame) > 0).all()
    assert ((out[:, 2] >= MIN_SIZE) & (out[:, 2] <= 100)).all()
    assert ((out[:, 3] >= MIN_SIZE) & (out[:, 3] <= 80)).all()
