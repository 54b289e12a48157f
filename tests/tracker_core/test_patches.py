"""Patch geometry: MDNet crops pixel for pixel, and the shared search region that replaces them."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from tracker_core import network
from tracker_core.backbones import sample_cells
from tracker_core.network import ModelConfig, TIMRNet, to_input
from tracker_core.patches import (
    DENSE_STRIDE,
    FILL_VALUE,
    PADDING,
    PATCH_SIZE,
    SearchRegion,
    as_rgb,
    crop_patches,
    padded_size,
    region_around,
)

H, W = 200, 240
#: Width/height of a box whose padded crop window is exactly PATCH_SIZE frame pixels.
UNIT = PATCH_SIZE / (1.0 + 2.0 * PADDING / PATCH_SIZE)
HALF = PATCH_SIZE / 2  # 53.5


def _frame(seed: int = 0, h: int = H, w: int = W) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _aligned_box(x0: float, y0: float, scale: float = 1.0) -> np.ndarray:
    """cxcywh box whose crop window is [x0, x0 + 107*scale) x [y0, y0 + 107*scale)."""
    return np.array([x0 + HALF * scale, y0 + HALF * scale, UNIT * scale, UNIT * scale])


def _expected_crop(frame: np.ndarray, x0: int, y0: int) -> np.ndarray:
    """The 107x107 window at (x0, y0), grey where it leaves the frame."""
    out = np.full((PATCH_SIZE, PATCH_SIZE, 3), int(FILL_VALUE), np.uint8)
    h, w = frame.shape[:2]
    fx0, fy0 = max(x0, 0), max(y0, 0)
    fx1, fy1 = min(x0 + PATCH_SIZE, w), min(y0 + PATCH_SIZE, h)
    if fx1 > fx0 and fy1 > fy0:
        out[fy0 - y0 : fy1 - y0, fx0 - x0 : fx1 - x0] = frame[fy0:fy1, fx0:fx1]
    return out


def test_unit_box_window_is_107_pixels() -> None:
    np.testing.assert_allclose(padded_size(_aligned_box(0, 0)), [[107.0, 107.0]], rtol=1e-12)
    np.testing.assert_allclose(
        padded_size(np.array([[0, 0, 107.0, 53.5]])), [[139.0, 69.5]], rtol=1e-12
    )


# --------------------------------------------------------------------------- as_rgb


@pytest.mark.parametrize(
    "shape",
    [(5, 7), (5, 7, 1), (5, 7, 3), (5, 7, 4)],
    ids=["gray-2d", "gray-1ch", "rgb", "rgba"],
)
def test_as_rgb_shapes(shape: tuple[int, ...]) -> None:
    img = np.random.default_rng(0).integers(0, 256, shape, dtype=np.uint8)
    out = as_rgb(img)
    assert out.shape == (5, 7, 3) and out.dtype == np.uint8 and out.flags.c_contiguous
    if len(shape) == 2 or shape[2] == 1:
        for c in range(3):
            np.testing.assert_array_equal(out[..., c], img.reshape(5, 7))
    else:
        np.testing.assert_array_equal(out, img[..., :3])


@pytest.mark.parametrize(
    "shape", [(5,), (5, 7, 2), (5, 7, 5), (2, 5, 7, 3)], ids=["1d", "2ch", "5ch", "4d"]
)
def test_as_rgb_rejects_bad_shapes(shape: tuple[int, ...]) -> None:
    with pytest.raises(ValueError):
        as_rgb(np.zeros(shape, np.uint8))


def test_as_rgb_clips_other_dtypes() -> None:
    img = np.array([[-5.0, 0.0, 12.7, 255.0, 300.0]])
    np.testing.assert_array_equal(as_rgb(img)[0, :, 0], [0, 0, 12, 255, 255])
    assert as_rgb(np.array([[1000]], np.int32))[0, 0, 0] == 255


# --------------------------------------------------------------------------- crops


@pytest.mark.parametrize("colour", [(0, 0, 0), (255, 255, 255), (10, 200, 77)], ids=str)
def test_crop_of_uniform_frame_is_that_colour(colour: tuple[int, int, int]) -> None:
    frame = np.broadcast_to(np.array(colour, np.uint8), (H, W, 3)).copy()
    boxes = np.array([[120.0, 100.0, 50.0, 30.0], [120.3, 99.7, 13.1, 77.7], [60, 60, 80, 80]])
    crops = crop_patches(frame, boxes)
    assert crops.shape == (3, 107, 107, 3) and crops.dtype == np.uint8
    np.testing.assert_array_equal(crops, np.broadcast_to(np.array(colour, np.uint8), crops.shape))


@pytest.mark.parametrize(
    "x0, y0",
    [
        (66, 46),  # centred in the frame
        (0, 0),  # top-left corner, inside
        (W - 107, H - 107),  # bottom-right corner, inside
        (13, 71),
    ],
    ids=["centred", "top-left", "bottom-right", "arbitrary"],
)
def test_pixel_aligned_crop_is_the_frame_area(x0: int, y0: int) -> None:
    frame = _frame()
    crop = crop_patches(frame, _aligned_box(x0, y0))[0]
    np.testing.assert_array_equal(crop, frame[y0 : y0 + 107, x0 : x0 + 107])


@pytest.mark.parametrize(
    "x0, y0",
    [
        (-53, 46),  # half outside on the left
        (W - 54, 46),  # half outside on the right
        (66, -60),  # above
        (66, H - 30),  # below
        (-20, -30),  # top-left corner
        (W - 10, H - 10),  # bottom-right corner
        (-107, 46),  # just outside on the left (touching)
        (W + 50, H + 50),  # far outside
        (-500, -500),
    ],
    ids=["left", "right", "top", "bottom", "corner-tl", "corner-br", "touching", "far", "far-neg"],
)
def test_crop_at_borders_is_grey_outside(x0: int, y0: int) -> None:
    frame = _frame(1)
    crop = crop_patches(frame, _aligned_box(x0, y0))[0]
    np.testing.assert_array_equal(crop, _expected_crop(frame, x0, y0))


def test_crop_half_outside_hand_check() -> None:
    frame = _frame(2)
    crop = crop_patches(frame, _aligned_box(-53, 46))[0]
    assert (crop[:, :53] == 128).all()
    np.testing.assert_array_equal(crop[:, 53:], frame[46:153, 0:54])


def test_crop_downsamples_by_averaging() -> None:
    """A window of 214 frame pixels: each crop pixel is the mean of a 2x2 block."""
    frame = _frame(3)
    crop = crop_patches(frame, _aligned_box(10, -10, scale=2.0))[0].astype(int)
    area = np.full((214, 214, 3), 128.0)
    area[10:210, :] = frame[0:200, 10:224]  # frame rows 0..199; grey above and below
    expected = area.reshape(107, 2, 107, 2, 3).mean(axis=(1, 3))
    assert np.abs(crop - expected).max() <= 1  # cv2's fixed-point bilinear rounding


def test_crop_half_pixel_shift_averages_neighbours() -> None:
    frame = _frame(4).astype(int)
    crop = crop_patches(frame.astype(np.uint8), _aligned_box(50.5, 40))[0].astype(int)
    expected = (frame[40:147, 50:157] + frame[40:147, 51:158]) / 2
    assert np.abs(crop - expected).max() <= 1


def test_crop_custom_size_and_padding() -> None:
    frame = _frame(5)
    box = np.array([[20.0 + 16, 30.0 + 16, 32.0, 32.0]])
    crop = crop_patches(frame, box, size=32, padding=0)
    assert crop.shape == (1, 32, 32, 3)
    np.testing.assert_array_equal(crop[0], frame[30:62, 20:52])


@pytest.mark.parametrize(
    "make",
    [
        lambda f: f[..., 0],
        lambda f: f[..., :1],
    ],
    ids=["HxW", "HxWx1"],
)
def test_crop_grayscale(make) -> None:
    frame = _frame(6)
    gray = make(frame)
    boxes = np.array([_aligned_box(-20, 30), [100.3, 80.2, 40.0, 30.5]])
    rgb = np.repeat(frame[..., :1], 3, axis=2)
    crops = crop_patches(gray, boxes)
    np.testing.assert_array_equal(crops, crop_patches(rgb, boxes))
    np.testing.assert_array_equal(crops[0], _expected_crop(rgb, -20, 30))


def test_crop_rgba_ignores_alpha() -> None:
    frame = _frame(7)
    alpha = np.random.default_rng(8).integers(0, 256, (H, W, 1), dtype=np.uint8)
    rgba = np.concatenate([frame, alpha], axis=2)
    boxes = np.array([_aligned_box(13, 71), [100.3, 80.2, 40.0, 30.5]])
    crops = crop_patches(rgba, boxes)
    assert crops.shape == (2, 107, 107, 3)
    np.testing.assert_array_equal(crops, crop_patches(frame, boxes))
    np.testing.assert_array_equal(crops[0], frame[71:178, 13:120])


def test_crop_many_boxes_equals_one_by_one() -> None:
    frame = _frame(9)
    rng = np.random.default_rng(10)
    boxes = np.column_stack([rng.uniform(-50, 300, (12, 2)), rng.uniform(5, 150, (12, 2))])
    crops = crop_patches(frame, boxes)
    assert crops.shape == (12, 107, 107, 3)
    for i, b in enumerate(boxes):
        np.testing.assert_array_equal(crops[i], crop_patches(frame, b)[0])
    assert crop_patches(frame, np.empty((0, 4))).shape == (0, 107, 107, 3)


def test_crop_channels_are_not_swapped() -> None:
    frame = np.zeros((H, W, 3), np.uint8)
    frame[..., 0], frame[..., 1], frame[..., 2] = 10, 100, 200
    crop = crop_patches(frame, _aligned_box(66, 46))[0]
    np.testing.assert_array_equal(crop[50, 50], [10, 100, 200])


# --------------------------------------------------------------------------- search region

REF = np.array([160.0, 120.0, 40.0, 30.0])


@pytest.mark.parametrize(
    "margin, max_px, expected_px",
    [(0, 427, 107), (1, 427, 123), (2, 427, 139), (6, 427, 203), (100, 427, 427), (3, 100, 107)],
    ids=["m0", "m1", "m2", "m6", "capped", "cap-below-patch"],
)
def test_region_size_and_cells(margin: int, max_px: int, expected_px: int) -> None:
    region = region_around(REF, margin_cells=margin, max_px=max_px)
    assert (region.width, region.height) == (expected_px, expected_px)
    cells = (expected_px - 107) // 8 + 5
    assert region.cells == (cells, cells)
    assert region.frame_per_px_x == pytest.approx(padded_size(REF)[0, 0] / 107)
    assert region.frame_per_px_y == pytest.approx(padded_size(REF)[0, 1] / 107)
    # Centred on the reference.
    assert region.origin_x + region.width * region.frame_per_px_x / 2 == pytest.approx(REF[0])
    assert region.origin_y + region.height * region.frame_per_px_y / 2 == pytest.approx(REF[1])


@pytest.mark.parametrize(
    "width, height, cells",
    [(107, 107, (5, 5)), (115, 107, (6, 5)), (107, 427, (5, 45)), (139, 203, (9, 17))],
)
def test_region_cells_formula(width: int, height: int, cells: tuple[int, int]) -> None:
    assert SearchRegion(0.0, 0.0, 1.0, 1.0, width, height).cells == cells


def test_region_around_boxes_spans_them() -> None:
    fpp = padded_size(REF)[0] / 107
    right = REF + [3 * DENSE_STRIDE * fpp[0], 0, 0, 0]  # 3 cells to the right
    region = region_around(REF, right[None])
    assert (region.width, region.height) == (107 + 24, 107)
    assert region.cells == (8, 5)
    # Both boxes sit exactly on the map's edges (see test_region_around_covers_its_boxes).
    assert region.covers(np.stack([REF, right]), tolerance=1e-9).all()
    g = region.cell_grid(np.stack([REF, right]))
    np.testing.assert_allclose(g[0, 0, :, 0], [0, 2, 4], atol=1e-9)
    np.testing.assert_allclose(g[1, 0, :, 0], [3, 5, 7], atol=1e-9)
    np.testing.assert_allclose(g[:, :, 0, 1], [[0, 2, 4], [0, 2, 4]], atol=1e-9)


def test_cell_grid_hand_values() -> None:
    region = region_around(REF, margin_cells=2)
    grid = region.cell_grid(np.stack([REF, REF * [1, 1, 2, 2]]))
    assert grid.shape == (2, 3, 3, 2)
    # Reference box: its conv3 cells are dense cells 0, 2, 4 offset by the 2-cell margin.
    np.testing.assert_allclose(grid[0, 0, :, 0], [2, 4, 6], atol=1e-9)  # columns
    np.testing.assert_allclose(grid[0, :, 0, 1], [2, 4, 6], atol=1e-9)  # rows
    # grid[..., 0] varies along the last axis only, grid[..., 1] along the middle one.
    np.testing.assert_allclose(grid[0, :, :, 0], np.tile([2, 4, 6], (3, 1)), atol=1e-9)
    # A box twice as large around the same centre: same centre cell, twice the spacing.
    np.testing.assert_allclose(grid[1, 0, :, 0], [0, 4, 8], atol=1e-9)
    np.testing.assert_allclose(grid[1, :, 0, 1], [0, 4, 8], atol=1e-9)


def test_covers() -> None:
    region = region_around(REF, margin_cells=2)
    fpp = np.array([region.frame_per_px_x, region.frame_per_px_y])
    step = DENSE_STRIDE * fpp

    def shifted(kx: float, ky: float, scale: float = 1.0) -> np.ndarray:
        return np.array(
            [REF[0] + kx * step[0], REF[1] + ky * step[1], REF[2] * scale, REF[3] * scale]
        )

    inside = np.stack([shifted(0, 0), shifted(1.5, -0.5), shifted(-1.9, 1.9)])
    assert region.covers(inside).all()
    # On the map's edge cells: covered up to rounding.
    edge = np.stack([shifted(2, 2), shifted(-2, -2), shifted(2, -2), shifted(-2, 0)])
    assert region.covers(edge, tolerance=1e-9).all()
    outside = np.stack([shifted(3, 0), shifted(0, -3), shifted(50, 50), shifted(0, 0, 2.5)])
    np.testing.assert_array_equal(region.covers(outside), [False, False, False, False])
    # Tolerance in cells.
    assert region.covers(shifted(3, 0)[None], tolerance=1.0)[0]
    assert not region.covers(shifted(3.5, 0)[None], tolerance=1.0)[0]


@pytest.mark.parametrize("ref", [REF, np.array([100.0, 50.0, 200.0, 100.0])], ids=["small", "wide"])
def test_region_around_covers_its_boxes(ref: np.ndarray) -> None:
    fpp = padded_size(ref)[0] / 107
    right = ref + [3 * DENSE_STRIDE * fpp[0], 0, 0, 0]
    assert region_around(ref).covers(ref)[0]
    assert region_around(ref, right[None]).covers(np.stack([ref, right])).all()


def test_region_render_matches_crop() -> None:
    frame = _frame(11)
    region = region_around(REF)  # margin 0: the region is the reference crop
    img = region.render(frame)
    assert img.shape == (107, 107, 3) and img.dtype == np.uint8
    np.testing.assert_array_equal(img, crop_patches(frame, REF)[0])
    wide = region_around(REF, margin_cells=2, max_px=427)
    assert wide.render(frame).shape == (wide.height, wide.width, 3)


def test_region_render_is_grey_outside_the_frame() -> None:
    frame = _frame(12)
    region = SearchRegion(-50.0, -20.0, 1.0, 1.0, 123, 107)
    img = region.render(frame)
    assert img.shape == (107, 123, 3)
    assert (img[:20] == 128).all() and (img[:, :50] == 128).all()
    np.testing.assert_array_equal(img[20:, 50:], frame[0:87, 0:73])


# --------------------------------------------------------------------------- shared features


@pytest.fixture(scope="module")
def net() -> TIMRNet:
    torch.manual_seed(0)
    model = TIMRNet(ModelConfig())
    network.random_backbone_init(model, 0)
    return model.eval()


def _features(net: TIMRNet, frame: np.ndarray, region: SearchRegion, boxes: np.ndarray):
    with torch.no_grad():
        dense = net.backbone.dense(to_input(region.render(frame)))
        sampled = sample_cells(dense, region.cell_grid(boxes))
        cropped = net.backbone(to_input(crop_patches(frame, boxes)))
    return dense, sampled, cropped


def _offset_boxes(region: SearchRegion, offsets: list[tuple[float, float]]) -> np.ndarray:
    """Reference-sized boxes moved by ``offsets`` input pixels of ``region``."""
    return np.array(
        [
            [
                REF[0] + ox * region.frame_per_px_x,
                REF[1] + oy * region.frame_per_px_y,
                REF[2],
                REF[3],
            ]
            for ox, oy in offsets
        ]
    )


def test_dense_features_equal_crop_features_on_the_grid(net: TIMRNet) -> None:
    frame = _frame(13, 240, 320)
    region = region_around(REF, margin_cells=2)
    assert region.cells == (9, 9)
    ks = [(-2, -2), (0, 0), (1, -1), (2, 2), (-1, 2), (2, -2), (0, 1)]
    boxes = _offset_boxes(region, [(8 * kx, 8 * ky) for kx, ky in ks])
    assert region.covers(boxes, tolerance=1e-9).all()
    dense, sampled, cropped = _features(net, frame, region, boxes)
    assert dense.shape == (1, 512, 9, 9)
    assert sampled.shape == cropped.shape == (len(ks), 512, 3, 3)
    scale = float(cropped.abs().max())
    assert scale > 0
    assert float((sampled - cropped).abs().max()) <= 1e-4 * scale
    # The sampled cells are the dense cells themselves (no interpolation on the grid).
    for i, (kx, ky) in enumerate(ks):
        rows = [2 + ky + 2 * r for r in range(3)]
        cols = [2 + kx + 2 * c for c in range(3)]
        cells = dense[0][:, rows][:, :, cols]
        assert float((sampled[i] - cells).abs().max()) <= 1e-5 * scale


def test_dense_features_interpolate_off_the_grid(net: TIMRNet) -> None:
    rng = np.random.default_rng(14)
    noise = rng.standard_normal((240, 320, 3)).astype(np.float32)
    smooth = cv2.GaussianBlur(noise, (0, 0), 4)
    frame = np.clip(128 + smooth / smooth.std() * 50, 0, 255).astype(np.uint8)
    region = region_around(REF, margin_cells=2)
    offsets = [(4, 0), (0, 4), (4, 4), (3, -5), (-7, 1), (12, 4), (-12, -12), (13, -11)]
    boxes = _offset_boxes(region, offsets)
    assert region.covers(boxes).all()
    _, sampled, cropped = _features(net, frame, region, boxes)
    s = sampled.flatten(1).numpy().astype(np.float64)
    c = cropped.flatten(1).numpy().astype(np.float64)
    for i in range(len(offsets)):
        assert np.corrcoef(s[i], c[i])[0, 1] > 0.9, offsets[i]
    # Stricter than the raw correlation (ReLU maps of any two crops correlate): with the
    # mean crop removed, each sampled feature matches its own crop best.
    mean = c.mean(axis=0)
    cc = np.corrcoef(s - mean, c - mean)[: len(offsets), len(offsets) :]
    np.testing.assert_array_equal(cc.argmax(axis=1), np.arange(len(offsets)))
