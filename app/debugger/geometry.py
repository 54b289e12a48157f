"""Pure geometry of the debugger's 2-D view: image pixels <-> the scene, box outlines, the
camera that fits a frame, colours for scores. No viser here (unit-tested without a browser).

The frame is a viser image node at the origin, ``width x height`` scene units (one unit per
pixel), in the node's own OpenCV-like frame (x right, y down). Pixel ``(u, v)`` (continuous,
0-based, the top-left corner of the frame is ``(0, 0)``) sits at ``(u - W/2, v - H/2, 0)``.
The camera looks along +z from ``(0, 0, -d)`` with up ``-y``, so the view is not mirrored.
Overlays lie a little in front of the image (towards the camera, negative z).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from app.annotation.merge import iou

XYWH = tuple[float, float, float, float]

#: Overlays float this far (scene units = pixels) in front of the image.
OVERLAY_Z = -0.5
MIN_BOX_PX = 2.0  # a drag smaller than this is a click, not a box
#: The near clipping plane sits at this fraction of the fitted camera distance (so the
#: closest zoom shows 1/50 of the fitted view: min orbit distance twice the near plane).
NEAR_FRACTION = 0.01
FAR_FACTOR = 20.0  # the far plane, as a multiple of the camera's distance


@dataclass(frozen=True, slots=True)
class FrameGeometry:
    width: int
    height: int

    def to_scene(self, u: float, v: float) -> tuple[float, float]:
        return u - self.width / 2, v - self.height / 2

    def to_pixel(self, x: float, y: float) -> tuple[float, float]:
        return x + self.width / 2, y + self.height / 2

    def clamp(self, u: float, v: float) -> tuple[float, float]:
        return min(max(u, 0.0), float(self.width)), min(max(v, 0.0), float(self.height))

    def box_from_drag(
        self, start: tuple[float, float, float], end: tuple[float, float, float]
    ) -> XYWH | None:
        """The ``x, y, w, h`` box spanned by a drag between two scene points (either corner
        first), clipped to the frame; None when it is thinner than :data:`MIN_BOX_PX`."""
        u0, v0 = self.clamp(*self.to_pixel(start[0], start[1]))
        u1, v1 = self.clamp(*self.to_pixel(end[0], end[1]))
        x, y = min(u0, u1), min(v0, v1)
        w, h = abs(u1 - u0), abs(v1 - v0)
        if w < MIN_BOX_PX or h < MIN_BOX_PX:
            return None
        return x, y, w, h

    def outline(self, boxes_xywh: np.ndarray, z: float = OVERLAY_Z) -> np.ndarray:
        """(N, 4) xywh boxes -> (4N, 2, 3) line segments (each box's four edges)."""
        b = np.asarray(boxes_xywh, dtype=np.float64).reshape(-1, 4)
        x0 = b[:, 0] - self.width / 2
        y0 = b[:, 1] - self.height / 2
        x1, y1 = x0 + b[:, 2], y0 + b[:, 3]
        corners = np.stack(
            [
                np.stack([x0, y0], 1),
                np.stack([x1, y0], 1),
                np.stack([x1, y1], 1),
                np.stack([x0, y1], 1),
            ],
            axis=1,
        )  # (N, 4, 2) clockwise from the top-left
        starts = corners
        ends = np.roll(corners, -1, axis=1)
        seg = np.stack([starts, ends], axis=2).reshape(-1, 2, 2)  # (4N, 2, 2)
        zs = np.full((seg.shape[0], 2, 1), z)
        return np.concatenate([seg, zs], axis=2)

    def camera_distance(self, aspect: float, fov: float, margin: float = 1.04) -> float:
        """How far the camera sits so the whole frame fits a canvas of ``aspect`` (w / h)
        with vertical field of view ``fov`` (radians)."""
        half = math.tan(fov / 2)
        fit_h = (self.height / 2) / half
        fit_w = (self.width / 2) / (half * max(aspect, 1e-3))
        return max(fit_h, fit_w) * margin


def clip_planes(fit_distance: float, distance: float = 0.0) -> tuple[float, float]:
    """``(near, far)`` clipping planes for a camera fitted at ``fit_distance`` from the frame
    and now at ``distance`` (zoomed out further: the far plane follows).

    viser's defaults (0.01, 1000) clip every frame taller than ~340 px: with the 20 degree
    field of view a 480-px-high frame is fitted ~1.4k units away. The near plane scales
    with the distance too, which keeps the depth buffer fine enough (about
    ``d / (NEAR_FRACTION * 2**24)`` units at distance ``d``: 0.04 px for a 2160-px-high
    frame in a landscape canvas, 0.13 px in a narrow one) for the overlays half a pixel in
    front of the image."""
    near = fit_distance * NEAR_FRACTION
    far = max(fit_distance, distance) * FAR_FACTOR
    return near, far


def cxcywh_to_xywh(box: np.ndarray) -> XYWH:
    cx, cy, w, h = (float(v) for v in box)
    return cx - w / 2, cy - h / 2, w, h


def cxcywh_to_xywh_array(boxes: np.ndarray) -> np.ndarray:
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    return np.concatenate([b[:, :2] - b[:, 2:] / 2, b[:, 2:]], axis=1)


def iou_xywh(a: XYWH | np.ndarray, b: XYWH | np.ndarray) -> float:
    """Intersection over union of two ``x, y, w, h`` boxes (0 when either is empty/NaN):
    :func:`app.annotation.merge.iou` with a guard for the NaN boxes a trace may hold."""
    if not all(math.isfinite(float(v)) for v in (*a, *b)):
        return 0.0
    return iou(a, b)


def score_colors(scores: np.ndarray) -> np.ndarray:
    """(K,) scores in [0, 1] -> (K, 3) uint8, blue (low) through yellow to red (high)."""
    s = np.clip(np.nan_to_num(np.asarray(scores, dtype=np.float64), nan=0.0), 0.0, 1.0)
    low = np.array([40.0, 80.0, 255.0])
    mid = np.array([255.0, 230.0, 40.0])
    high = np.array([255.0, 40.0, 30.0])
    t = s[:, None]
    first = low + (mid - low) * np.clip(t * 2, 0, 1)
    second = mid + (high - mid) * np.clip(t * 2 - 1, 0, 1)
    return np.where(t < 0.5, first, second).astype(np.uint8)


def segment_colors(colors: np.ndarray, edges_per_box: int = 4) -> np.ndarray:
    """(K, 3) per-box colours -> (4K, 2, 3) per-segment-endpoint colours for :meth:`outline`."""
    c = np.repeat(np.asarray(colors, dtype=np.uint8), edges_per_box, axis=0)
    return np.repeat(c[:, None, :], 2, axis=1)
