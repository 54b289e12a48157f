"""Patch geometry: MDNet-style crops and the shared search region that replaces them.

``f_b(b, F)`` of the thesis is py-MDNet's crop: the box widened by ``padding / size`` of its
size on each side (16/107), resampled to ``size x size`` (107), pixels outside the frame
filled with mid-grey (128, i.e. 0 after mean subtraction). :func:`crop_patches` does exactly
that, for many boxes at once.

Running conv1-conv3 once per crop is what makes MDNet-style trackers slow on a CPU, so the
tracker instead resamples one *search region* around the target at the scale that maps
a reference box onto a 107-pixel crop, runs the backbone densely over it (stride 8, see
:mod:`tracker_core.network`) and bilinearly samples the 3x3 conv3 cells of every box from
that map. :class:`SearchRegion` holds the mapping; for a box of the reference size whose
crop is offset from the region origin by a multiple of 8 input pixels the sampled features
equal the per-crop features exactly (tested), and in between they interpolate. The tracker
samples the cells on the box's edges rather than at the crop's own cell positions, which is
what makes a 3 % scale change visible (see BOX_CELL_STRIDE).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

PATCH_SIZE = 107
PADDING = 16
FILL_VALUE = 128.0
#: Stride of the dense conv3 map and the pixel offset of its first cell's centre, and the
#: spacing of the 3x3 conv3 cells inside a 107-pixel crop (see network.Backbone).
DENSE_STRIDE = 8
CELL_OFFSET = 37
CROP_CELL_STRIDE = 16
CROP_CELLS = 3
#: Cell spacing that puts the outer cells on the box edges: (107 - 2 * 16) / 2 crop pixels.
#: With the crop's own spacing (16) a 3 % scale change moves the outer cells by 0.6 % of the
#: box and the scale head stayed at chance (33 %) on training sequences; on the edges it
#: reached 60-80 % (measured, first frame of 4 data/train sequences).
BOX_CELL_STRIDE = (PATCH_SIZE - 2 * PADDING) / 2
DENSE_CELLS_PER_CROP = 5  # a 107-px crop spans 5 dense cells; its 3 conv3 cells are 0, 2, 4


@dataclass(frozen=True, slots=True)
class MapGeometry:
    """Where a backbone's dense map puts its cells, and how search regions are sized for it.

    Cell ``c`` of the finest map is centred on input pixel index ``stride * c + cell_offset``;
    a region side of ``base_px + step_px * k`` input pixels gives ``base_cells +
    k * step_px / stride`` cells; a cell needs ``context_px`` input pixels of the region on
    each side of its centre (VGG-M's valid convolutions: 37, its receptive-field half-width).
    """

    stride: int
    cell_offset: float
    base_px: int
    base_cells: int
    step_px: int
    context_px: float

    def cells(self, input_px: int) -> int:
        return (input_px - self.base_px) // self.stride + self.base_cells

    def snap(self, input_px: float, max_px: int) -> int:
        """Round up to ``base_px + k * step_px``, capped at the largest such size <= max_px."""
        k = max(0, math.ceil((input_px - self.base_px) / self.step_px - 1e-9))
        k_max = max(0, (max_px - self.base_px) // self.step_px)
        return self.base_px + self.step_px * min(k, k_max)


#: VGG-M conv3 with pool2's stride removed and conv3 dilated (network.Backbone.dense).
VGG_M_GEOMETRY = MapGeometry(
    stride=DENSE_STRIDE,
    cell_offset=CELL_OFFSET,
    base_px=PATCH_SIZE,
    base_cells=DENSE_CELLS_PER_CROP,
    step_px=DENSE_STRIDE,
    context_px=CELL_OFFSET,
)


def as_rgb(frame: np.ndarray) -> np.ndarray:
    """HxW, HxWx1, HxWx3 or HxWx4 uint8 -> HxWx3 uint8."""
    f = np.asarray(frame)
    if f.ndim == 2:
        f = f[:, :, None]
    if f.ndim != 3 or f.shape[2] not in (1, 3, 4):
        raise ValueError(f"expected an HxW or HxWxC image, got shape {f.shape}")
    if f.shape[2] == 1:
        f = np.repeat(f, 3, axis=2)
    elif f.shape[2] == 4:
        f = f[:, :, :3]
    if f.dtype != np.uint8:
        f = np.clip(f, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(f)


def padded_size(boxes: np.ndarray, size: int = PATCH_SIZE, padding: int = PADDING) -> np.ndarray:
    """(N, 2) width and height of the crop window of each cxcywh box, in frame pixels."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    return b[:, 2:] * (1.0 + 2.0 * padding / size)


def _warp(
    frame: np.ndarray,
    scale: tuple[float, float],
    origin: tuple[float, float],
    out_size: tuple[int, int],
) -> np.ndarray:
    """Resample ``frame`` so output pixel p covers frame [origin + p*scale, +scale).

    ``scale`` is frame pixels per output pixel; ``origin`` the frame position of the output's
    top-left corner (continuous coordinates). cv2 indexes pixel centres, hence the 0.5s.
    """
    sx, sy = scale
    ox, oy = origin
    m = np.array([[sx, 0.0, ox + 0.5 * sx - 0.5], [0.0, sy, oy + 0.5 * sy - 0.5]])
    return cv2.warpAffine(
        frame,
        m,
        out_size,
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=(FILL_VALUE, FILL_VALUE, FILL_VALUE),
    )


def crop_patches(
    frame: np.ndarray, boxes: np.ndarray, size: int = PATCH_SIZE, padding: int = PADDING
) -> np.ndarray:
    """(N, size, size, 3) uint8 MDNet crops of cxcywh ``boxes``; borders are grey."""
    img = as_rgb(frame)
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    pad = padded_size(b, size, padding)
    out = np.empty((len(b), size, size, 3), dtype=np.uint8)
    for i in range(len(b)):
        scale = (pad[i, 0] / size, pad[i, 1] / size)
        origin = (b[i, 0] - pad[i, 0] / 2, b[i, 1] - pad[i, 1] / 2)
        out[i] = _warp(img, scale, origin, (size, size))
    return out


@dataclass(frozen=True, slots=True)
class SearchRegion:
    """A resampled window of the frame: frame = origin + input_pixel * frame_per_px.

    ``frame_per_px`` is set by the reference box so that its crop window spans exactly
    ``PATCH_SIZE`` input pixels; ``width``/``height`` are in input pixels, sized by the
    backbone's ``geometry`` (VGG-M: ``PATCH_SIZE + DENSE_STRIDE * k``, ``k + 5`` cells per axis).
    """

    origin_x: float
    origin_y: float
    frame_per_px_x: float
    frame_per_px_y: float
    width: int
    height: int
    geometry: MapGeometry = VGG_M_GEOMETRY

    @property
    def cells(self) -> tuple[int, int]:
        """(columns, rows) of the finest dense map."""
        return (self.geometry.cells(self.width), self.geometry.cells(self.height))

    def render(self, frame: np.ndarray) -> np.ndarray:
        """HxWx3 uint8 image of the region (grey outside the frame)."""
        return _warp(
            as_rgb(frame),
            (self.frame_per_px_x, self.frame_per_px_y),
            (self.origin_x, self.origin_y),
            (self.width, self.height),
        )

    def cell_grid(self, boxes: np.ndarray, cell_stride: float = CROP_CELL_STRIDE) -> np.ndarray:
        """(N, 3, 3, 2) dense-map coordinates (col, row) of each box's 3x3 conv3 cells.

        ``cell_stride`` is the cells' spacing in crop pixels: 16 reproduces the crop
        network's own cells (at +-0.19 w around the centre); the tracker samples them at
        the box's corners, edge midpoints and centre instead (BOX_CELL_STRIDE).
        """
        b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
        pad = padded_size(b)
        # Crop-pixel positions of the cells, centred on the crop (53.5 +- stride).
        offsets = PATCH_SIZE / 2 + cell_stride * (np.arange(CROP_CELLS) - 1)
        # Frame position of each crop cell centre, then input pixel index, then cell index.
        fx = (b[:, 0:1] - pad[:, 0:1] / 2) + offsets[None, :] * pad[:, 0:1] / PATCH_SIZE
        fy = (b[:, 1:2] - pad[:, 1:2] / 2) + offsets[None, :] * pad[:, 1:2] / PATCH_SIZE
        g = self.geometry
        col = ((fx - self.origin_x) / self.frame_per_px_x - 0.5 - g.cell_offset) / g.stride
        row = ((fy - self.origin_y) / self.frame_per_px_y - 0.5 - g.cell_offset) / g.stride
        grid = np.empty((len(b), CROP_CELLS, CROP_CELLS, 2))
        grid[..., 0] = col[:, None, :]
        grid[..., 1] = row[:, :, None]
        return grid

    def covers(
        self, boxes: np.ndarray, tolerance: float = 1e-6, cell_stride: float = CROP_CELL_STRIDE
    ) -> np.ndarray:
        """(N,) True where all 3x3 cells of a box lie inside the dense map."""
        return self.inside(self.cell_grid(boxes, cell_stride), tolerance)

    def inside(self, grid: np.ndarray, tolerance: float = 1e-6) -> np.ndarray:
        """(N,) True where all cells of a ``cell_grid`` lie inside the dense map."""
        cols, rows = self.cells
        x, y = grid[..., 0], grid[..., 1]
        inside_x = (x >= -tolerance) & (x <= cols - 1 + tolerance)
        inside_y = (y >= -tolerance) & (y <= rows - 1 + tolerance)
        return np.all(inside_x & inside_y, axis=(1, 2))


def region_around(
    reference: np.ndarray,
    boxes: np.ndarray | None = None,
    margin_cells: int = 0,
    max_px: int = 427,
    cell_stride: float = CROP_CELL_STRIDE,
    geometry: MapGeometry = VGG_M_GEOMETRY,
    scale: float = 1.0,
) -> SearchRegion:
    """The smallest region at the reference box's scale whose map covers ``boxes``.

    ``margin_cells`` dense cells are added on every side (room for the box to move); the
    region is centred on the covered span, and capped at ``max_px`` input pixels per axis
    (boxes beyond the cap sample the map's border). At ``scale`` 1 the reference box's crop
    window spans ``PATCH_SIZE`` input pixels; ``scale`` 2 resamples the frame twice as finely.
    """
    ref = np.asarray(reference, dtype=np.float64).reshape(4)
    pad = padded_size(ref)[0]
    fpp = pad / (PATCH_SIZE * scale)  # frame pixels per input pixel, (x, y)
    pts = ref.reshape(1, 4) if boxes is None else np.vstack([ref, np.asarray(boxes).reshape(-1, 4)])
    pp = padded_size(pts)
    lo = (pts[:, :2] - pp / 2).min(axis=0)
    hi = (pts[:, :2] + pp / 2).max(axis=0)
    # Cells further out than the crop's own need context beyond the crop window: a cell's
    # centre must sit context_px pixels inside the region.
    g = geometry
    edge = max(0.0, g.context_px + 0.5 - scale * (PATCH_SIZE / 2 - cell_stride))
    span = (hi - lo) / fpp + 2 * (margin_cells * g.stride + edge)  # input pixels
    width = g.snap(span[0], max_px)
    height = g.snap(span[1], max_px)
    centre = (lo + hi) / 2
    return SearchRegion(
        origin_x=float(centre[0] - width * fpp[0] / 2),
        origin_y=float(centre[1] - height * fpp[1] / 2),
        frame_per_px_x=float(fpp[0]),
        frame_per_px_y=float(fpp[1]),
        width=width,
        height=height,
        geometry=g,
    )
