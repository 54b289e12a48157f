"""Bounding boxes: one scalar type and batched helpers named after their formats.

Coordinates are continuous pixels: pixel ``(i, j)`` of an image array covers
``[i, i + 1) x [j, j + 1)``, so a box ``x, y, w, h`` (top-left corner and size) of
``0, 0, W, H`` covers the whole ``W x H`` image. There is no ``-1``/1-based convention
anywhere in the core: readers of 1-based formats (OTB) convert on the way in and out.

Batched arrays are ``(N, 4)`` float64; their format is in the function name:
``cxcywh`` (centre and size, what the tracker works in), ``xywh`` (top-left and size,
what files and the API use) and ``xyxy`` (corners).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Smallest width/height a box may shrink to when clipped or refined (pixels).
MIN_SIZE = 4.0


@dataclass(frozen=True, slots=True)
class Box:
    """An axis-aligned box in continuous pixel coordinates, stored as centre and size."""

    cx: float
    cy: float
    w: float
    h: float

    def __post_init__(self) -> None:
        values = (self.cx, self.cy, self.w, self.h)
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"box has a non-finite value: {values}")
        if self.w <= 0 or self.h <= 0:
            raise ValueError(f"box needs a positive size, got w={self.w}, h={self.h}")

    @classmethod
    def from_xywh(cls, x: float, y: float, w: float, h: float) -> Box:
        return cls(float(x) + float(w) / 2, float(y) + float(h) / 2, float(w), float(h))

    @classmethod
    def from_xyxy(cls, x1: float, y1: float, x2: float, y2: float) -> Box:
        return cls.from_xywh(x1, y1, float(x2) - float(x1), float(y2) - float(y1))

    @classmethod
    def from_array(cls, cxcywh: np.ndarray) -> Box:
        cx, cy, w, h = (float(v) for v in np.asarray(cxcywh, dtype=np.float64).reshape(4))
        return cls(cx, cy, w, h)

    def to_xywh(self) -> tuple[float, float, float, float]:
        return (self.cx - self.w / 2, self.cy - self.h / 2, self.w, self.h)

    def to_xyxy(self) -> tuple[float, float, float, float]:
        return (
            self.cx - self.w / 2,
            self.cy - self.h / 2,
            self.cx + self.w / 2,
            self.cy + self.h / 2,
        )

    def to_array(self) -> np.ndarray:
        """``(4,)`` float64 ``cxcywh``."""
        return np.array([self.cx, self.cy, self.w, self.h], dtype=np.float64)

    @property
    def area(self) -> float:
        return self.w * self.h


def _as_batch(boxes: np.ndarray) -> np.ndarray:
    arr = np.asarray(boxes, dtype=np.float64)
    if arr.ndim == 1:
        arr = arr.reshape(1, 4)
    if arr.ndim != 2 or arr.shape[1] != 4:
        raise ValueError(f"expected (N, 4) boxes, got shape {arr.shape}")
    return arr


def xywh_to_cxcywh(boxes: np.ndarray) -> np.ndarray:
    b = _as_batch(boxes).copy()
    b[:, :2] += b[:, 2:] / 2
    return b


def cxcywh_to_xywh(boxes: np.ndarray) -> np.ndarray:
    b = _as_batch(boxes).copy()
    b[:, :2] -= b[:, 2:] / 2
    return b


def cxcywh_to_xyxy(boxes: np.ndarray) -> np.ndarray:
    b = _as_batch(boxes)
    half = b[:, 2:] / 2
    return np.concatenate([b[:, :2] - half, b[:, :2] + half], axis=1)


def xyxy_to_cxcywh(boxes: np.ndarray) -> np.ndarray:
    b = _as_batch(boxes)
    return np.concatenate([(b[:, :2] + b[:, 2:]) / 2, b[:, 2:] - b[:, :2]], axis=1)


def iou_cxcywh(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of ``a`` (N, 4) against ``b`` (N, 4) or (1, 4) (broadcast); ``(N,)``.

    Boxes with zero or negative area (NaN rows included) give IoU 0.
    """
    # np.maximum(x, 0) rather than np.clip: the same values, without clip's Python layers
    # (this runs for every batch of samples drawn)
    xa, xb = cxcywh_to_xyxy(a), cxcywh_to_xyxy(b)
    overlap = np.maximum(np.minimum(xa[:, 2:], xb[:, 2:]) - np.maximum(xa[:, :2], xb[:, :2]), 0)
    inter = overlap[:, 0] * overlap[:, 1]
    side_a = np.maximum(xa[:, 2:] - xa[:, :2], 0)
    side_b = np.maximum(xb[:, 2:] - xb[:, :2], 0)
    area_a = side_a[:, 0] * side_a[:, 1]
    area_b = side_b[:, 0] * side_b[:, 1]
    union = area_a + area_b - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)
    return np.nan_to_num(iou, nan=0.0)


def clip_cxcywh(
    boxes: np.ndarray, width: int, height: int, min_size: float = MIN_SIZE
) -> np.ndarray:
    """Keep boxes usable on a ``width x height`` frame.

    Sizes are clamped to ``[min_size, frame size]`` and centres to the frame, so a box may
    still stick out of the image (targets at the border do) but never leaves it entirely.
    """
    b = _as_batch(boxes).copy()
    b[:, 2] = np.clip(b[:, 2], min_size, max(float(width), min_size))
    b[:, 3] = np.clip(b[:, 3], min_size, max(float(height), min_size))
    b[:, 0] = np.clip(b[:, 0], 0.0, float(width))
    b[:, 1] = np.clip(b[:, 1], 0.0, float(height))
    return b


def clip_box(box: Box, width: int, height: int, min_size: float = MIN_SIZE) -> Box:
    return Box.from_array(clip_cxcywh(box.to_array(), width, height, min_size)[0])
