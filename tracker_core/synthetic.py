"""Seeded synthetic tracking sequences whose ground truth is exact by construction.

Real annotations are off by a pixel or two and never cover every case, so tests and
training warm-ups use rendered sequences: a textured target moving over a textured, slowly
panning background, with smooth scale change, an occluder passing over it, a global
illumination ramp and motion blur on some frames. The target is a texture warped with
``cv2.warpAffine`` onto a sub-pixel rectangle; that rectangle is the ground truth (``xywh``
in the core's continuous pixels, see :mod:`tracker_core.boxes`), so box edges are where the
rendered edges are (the 50 % coverage level of the anti-aliased edge), not rounded.

Every random aspect draws from its own generator spawned from ``seed``, so switching one
effect off (say, blur) leaves the trajectory, textures and the other effects unchanged.
"""

from __future__ import annotations

import itertools
import logging
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np

from tracker_core.boxes import cxcywh_to_xywh
from tracker_core.datasets import Sequence

logger = logging.getLogger(__name__)

# The generator streams spawned from the seed, one per random aspect.
_STREAMS = ("background", "target", "motion", "occluder", "illumination", "blur", "camera")
# FFmpeg's FF_QP2LAMBDA: global_quality is a quantiser in lambda units.
_QP2LAMBDA = 118


@dataclass(frozen=True)
class SyntheticConfig:
    """What to render. Sizes are pixels, speeds pixels per frame.

    ``target_size`` is the range of the target's longer side at scale 1 and
    ``target_aspect`` the range of its width/height ratio; ``scale_amplitude`` is the
    relative amplitude of the sinusoidal scale change. ``textures`` are RGB uint8 images
    that, when given, replace the procedural target, background and occluder textures with
    random crops of them (variety for training); ``target_texture`` and
    ``background_texture`` pin those two exactly (tests, demos). Arrays do not take part in
    equality or hashing.
    """

    width: int = 640
    height: int = 480
    n_frames: int = 150
    seed: int = 0
    target_size: tuple[float, float] = (40.0, 120.0)
    target_aspect: tuple[float, float] = (0.5, 2.0)
    speed: float = 3.0
    scale_amplitude: float = 0.3
    camera_pan: float = 12.0
    occlusion: bool = True
    illumination: bool = True
    blur: bool = True
    textures: tuple[np.ndarray, ...] = field(default=(), compare=False, repr=False)
    target_texture: np.ndarray | None = field(default=None, compare=False, repr=False)
    background_texture: np.ndarray | None = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        if self.width < 16 or self.height < 16 or self.n_frames < 1:
            raise ValueError(f"need a frame of at least 16x16 and one frame: {self}")
        lo, hi = self.target_size
        if not 4 <= lo <= hi:
            raise ValueError(f"target_size must be 4 <= lo <= hi, got {self.target_size}")
        if hi * (1 + self.scale_amplitude) > 0.8 * min(self.width, self.height):
            raise ValueError(f"target up to {hi} px (x{1 + self.scale_amplitude}) won't fit")
        if not 0 < self.target_aspect[0] <= self.target_aspect[1]:
            raise ValueError(f"bad target_aspect {self.target_aspect}")
        if not 0 <= self.scale_amplitude < 0.9 or self.speed < 0 or self.camera_pan < 0:
            raise ValueError("scale_amplitude must be in [0, 0.9), speed and camera_pan >= 0")
        named = (self.target_texture, self.background_texture)
        for image in (*self.textures, *(t for t in named if t is not None)):
            _check_texture(image)


@dataclass(frozen=True, eq=False)
class SyntheticSequence:
    """Rendered frames with exact per-frame ground truth.

    ``frames`` ``(N, H, W, 3)`` uint8 RGB; ``groundtruth`` ``(N, 4)`` float64 ``xywh`` of the
    target; ``occlusion`` ``(N,)`` the fraction of the target rectangle under the occluder;
    ``occluder`` ``(N, 4)`` xywh of the occluder (NaN rows when there is none).
    """

    frames: np.ndarray
    groundtruth: np.ndarray
    occlusion: np.ndarray
    occluder: np.ndarray
    config: SyntheticConfig

    def __len__(self) -> int:
        return int(self.frames.shape[0])

    def to_sequence(self, name: str = "synthetic") -> Sequence:
        """The frames as a :class:`~tracker_core.datasets.Sequence` (in memory, no copy)."""
        return Sequence.from_frames(name, self.frames, self.groundtruth)


# --------------------------------------------------------------------------- textures


def _check_texture(image: np.ndarray) -> None:
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"textures must be HxWx3 uint8 RGB, got {image.shape} {image.dtype}")
    if min(image.shape[:2]) < 8:
        raise ValueError(f"texture too small: {image.shape}")


def _smooth_noise(rng: np.random.Generator, h: int, w: int, cells: int, octaves: int) -> np.ndarray:
    """Multi-octave value noise in ``[0, 1]``, ``(h, w, 3)`` float32: random grids upsampled
    with bicubic interpolation, each octave twice as fine and a bit weaker."""
    acc = np.zeros((h, w, 3), np.float32)
    amplitude = 1.0
    for octave in range(octaves):
        gx = max(2, cells * 2**octave)
        gy = max(2, round(gx * h / w))
        grid = rng.random((gy, gx, 3), dtype=np.float32)
        acc += amplitude * cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)
        amplitude *= 0.55
    lo, hi = acc.min(axis=(0, 1)), acc.max(axis=(0, 1))
    return (acc - lo) / np.maximum(hi - lo, 1e-6)


def _hsv_to_rgb(hue: np.ndarray, sat: np.ndarray, val: np.ndarray) -> np.ndarray:
    """Float HSV (hue in degrees, sat/val in ``[0, 1]``) to float32 RGB in ``[0, 255]``."""
    hsv = np.stack(np.broadcast_arrays(hue % 360.0, sat, val), axis=-1).astype(np.float32)
    # cvtColor wants an image: any shape goes through as one column of pixels.
    rgb = cv2.cvtColor(hsv.reshape(-1, 1, 3), cv2.COLOR_HSV2RGB).reshape(hsv.shape)
    return rgb * 255.0


def _background(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Colourful smooth noise plus structure (shapes, lines, a grating): uint8 RGB."""
    noise = _smooth_noise(rng, h, w, cells=3, octaves=5)
    hue0 = rng.uniform(0, 360)
    rgb = _hsv_to_rgb(
        hue0 + 200 * noise[..., 0], 0.3 + 0.6 * noise[..., 1], 0.2 + 0.75 * noise[..., 2]
    )
    canvas = np.clip(rgb, 0, 255).astype(np.uint8)
    overlay = canvas.copy()
    scale = max(h, w)
    for _ in range(int(rng.integers(10, 25))):
        colour = tuple(int(c) for c in rng.integers(0, 256, 3))
        kind = rng.integers(3)
        cx, cy = int(rng.integers(0, w)), int(rng.integers(0, h))
        size = int(rng.uniform(0.02, 0.12) * scale)
        if kind == 0:
            cv2.rectangle(overlay, (cx - size, cy - size // 2), (cx + size, cy + size), colour, -1)
        elif kind == 1:
            cv2.circle(overlay, (cx, cy), size, colour, -1, lineType=cv2.LINE_AA)
        else:
            end = (int(rng.integers(0, w)), int(rng.integers(0, h)))
            cv2.line(overlay, (cx, cy), end, colour, int(rng.integers(2, 8)), cv2.LINE_AA)
    canvas = cv2.addWeighted(canvas, 0.45, overlay, 0.55, 0.0)
    # A band of sinusoidal grating: periodic structure, the hard case for correlation.
    top = int(rng.integers(0, h // 2))
    band = slice(top, h)
    yy, xx = np.mgrid[top:h, 0:w].astype(np.float32)
    angle = rng.uniform(0, np.pi)
    period = rng.uniform(8, 30)
    wave = 0.5 + 0.5 * np.sin(2 * np.pi * (xx * np.cos(angle) + yy * np.sin(angle)) / period)
    rows = canvas[band].astype(np.float32)
    mix = float(rng.uniform(0.15, 0.35))
    canvas[band] = np.clip(rows * (1 - mix + mix * 2 * wave[..., None]), 0, 255).astype(np.uint8)
    return canvas


def _pattern(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A distinctly textured patch (checker, stripes or rings in saturated colours, with
    fine noise and a dark border): float32 RGB in ``[0, 255]``."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    kind = rng.integers(3)
    if kind == 0:
        cell = rng.uniform(5, 14)
        mask = ((np.floor(xx / cell) + np.floor(yy / cell)) % 2).astype(np.float32)
    elif kind == 1:
        angle, period = rng.uniform(0, np.pi), rng.uniform(6, 18)
        mask = (np.sin(2 * np.pi * (xx * np.cos(angle) + yy * np.sin(angle)) / period) > 0).astype(
            np.float32
        )
    else:
        radius = np.hypot(xx - rng.uniform(0, w), yy - rng.uniform(0, h))
        mask = 0.5 + 0.5 * np.sin(2 * np.pi * radius / rng.uniform(6, 16))
    hues = rng.uniform(0, 360, 2)
    colours = _hsv_to_rgb(hues, rng.uniform(0.7, 1.0, 2), rng.uniform(0.6, 1.0, 2))
    patch = colours[0] * (1 - mask[..., None]) + colours[1] * mask[..., None]
    noise = _smooth_noise(rng, h, w, cells=max(2, w // 8), octaves=2)
    patch = patch * (0.75 + 0.5 * noise)
    border = max(1, round(min(h, w) * 0.04))
    patch[:border], patch[-border:], patch[:, :border], patch[:, -border:] = 20, 20, 20, 20
    return np.clip(patch, 0, 255)


def _crop(rng: np.random.Generator, image: np.ndarray, h: int, w: int) -> np.ndarray:
    """A random crop of ``image`` with the aspect of ``h x w``, resized to it; float32."""
    ih, iw = image.shape[:2]
    scale = min(ih / h, iw / w) * rng.uniform(0.5, 1.0)
    ch, cw = max(2, min(ih, round(h * scale))), max(2, min(iw, round(w * scale)))
    y0, x0 = int(rng.integers(0, ih - ch + 1)), int(rng.integers(0, iw - cw + 1))
    return cv2.resize(image[y0 : y0 + ch, x0 : x0 + cw], (w, h), interpolation=cv2.INTER_AREA)


def _with_alpha(rgb: np.ndarray) -> np.ndarray:
    """Append an opaque alpha channel: warped with a zero border this becomes premultiplied
    RGBA whose alpha is the anti-aliased coverage of the rectangle."""
    rgb = rgb.astype(np.float32)
    return np.concatenate([rgb, np.ones(rgb.shape[:2] + (1,), np.float32)], axis=2)


# --------------------------------------------------------------------------- motion


def _trajectory(
    config: SyntheticConfig, rng: np.random.Generator
) -> tuple[np.ndarray, tuple[float, float]]:
    """Target boxes ``(N, 4)`` cxcywh and the size at scale 1: heading random walk with
    angular momentum, speed changing smoothly, sinusoidal scale, bouncing off the borders."""
    n, width, height = config.n_frames, config.width, config.height
    side = rng.uniform(*config.target_size)
    aspect = math.exp(
        rng.uniform(math.log(config.target_aspect[0]), math.log(config.target_aspect[1]))
    )
    w0, h0 = (side, side / aspect) if aspect >= 1 else (side * aspect, side)
    t = np.arange(n, dtype=np.float64)
    period, phase = rng.uniform(60, 180), rng.uniform(0, 2 * np.pi)
    scale = 1 + config.scale_amplitude * np.sin(2 * np.pi * t / period + phase)
    speed = config.speed * (
        1 + 0.5 * np.sin(2 * np.pi * t / rng.uniform(40, 120) + rng.uniform(0, 6.3))
    )
    boxes = np.empty((n, 4))
    boxes[:, 2], boxes[:, 3] = w0 * scale, h0 * scale
    cx, cy = rng.uniform(0.35, 0.65) * width, rng.uniform(0.35, 0.65) * height
    heading, turn = rng.uniform(0, 2 * np.pi), 0.0
    for i in range(n):
        # Up to 20 % of the target may leave the frame before it bounces back.
        mx, my = 0.3 * boxes[i, 2], 0.3 * boxes[i, 3]
        cx, heading = _bounce(cx, heading, mx, width - mx, vertical=False)
        cy, heading = _bounce(cy, heading, my, height - my, vertical=True)
        boxes[i, 0], boxes[i, 1] = cx, cy
        turn = 0.85 * turn + rng.normal(0.0, 0.04)
        heading += turn
        cx += speed[i] * math.cos(heading)
        cy += speed[i] * math.sin(heading)
    return boxes, (w0, h0)


def _bounce(
    pos: float, heading: float, lo: float, hi: float, *, vertical: bool
) -> tuple[float, float]:
    """Reflect a coordinate into ``[lo, hi]``, mirroring the heading when it reflects."""
    if hi <= lo:
        return (lo + hi) / 2, heading
    if lo <= pos <= hi:
        return pos, heading
    pos = 2 * lo - pos if pos < lo else 2 * hi - pos
    heading = -heading if vertical else math.pi - heading
    return min(max(pos, lo), hi), heading


def _occluder_path(
    config: SyntheticConfig, target: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """Occluder boxes ``(N, 4)`` cxcywh: a rectangle on a straight line that crosses the
    target's position at a random middle frame, fast enough to cover it for ~10-30 frames."""
    n = config.n_frames
    mid = int(rng.integers(int(0.3 * n), max(int(0.3 * n) + 1, int(0.7 * n))))
    cx, cy, w, h = target[mid]
    ow, oh = w * rng.uniform(0.5, 1.2), h * rng.uniform(0.5, 1.2)
    duration = rng.uniform(10, 30)
    angle = rng.uniform(0, 2 * np.pi)
    direction = np.array([math.cos(angle), math.sin(angle)])
    extent = abs(direction[0]) * (w + ow) + abs(direction[1]) * (h + oh)
    velocity = direction * extent / duration
    normal = np.array([-direction[1], direction[0]])
    offset = normal * rng.uniform(-0.25, 0.25) * min(w, h)
    t = np.arange(n, dtype=np.float64)[:, None] - mid
    centres = np.array([cx, cy]) + offset + t * velocity
    sizes = np.broadcast_to([ow, oh], (n, 2))
    return np.concatenate([centres, sizes], axis=1)


def _overlap_fraction(target_xywh: np.ndarray, other_xywh: np.ndarray) -> np.ndarray:
    """Area of ``target ∩ other`` over the area of ``target``, row by row (exact)."""
    lt = np.maximum(target_xywh[:, :2], other_xywh[:, :2])
    rb = np.minimum(target_xywh[:, :2] + target_xywh[:, 2:], other_xywh[:, :2] + other_xywh[:, 2:])
    inter = np.prod(np.clip(rb - lt, 0, None), axis=1)
    return inter / np.prod(target_xywh[:, 2:], axis=1)


def _smooth_curve(
    rng: np.random.Generator, n: int, lo: float, hi: float, step: int, first: float
) -> np.ndarray:
    """Values in ``[lo, hi]`` at random keypoints every ``step`` frames, cosine-interpolated,
    starting from ``first`` (so frame 0, where trackers start, is the unaltered one)."""
    knots = max(2, n // step + 2)
    values = rng.uniform(lo, hi, knots)
    values[0] = first
    pos = np.arange(n) / step
    i = np.minimum(pos.astype(int), knots - 2)
    frac = (1 - np.cos(np.pi * (pos - i))) / 2
    return values[i] * (1 - frac) + values[i + 1] * frac


def _blur_frames(rng: np.random.Generator, n: int) -> np.ndarray:
    """Which frames get motion blur: a few short random stretches."""
    on = np.zeros(n, dtype=bool)
    for _ in range(max(1, round(n / 50))):
        length = int(rng.integers(4, 13))
        start = int(rng.integers(0, max(1, n - length)))
        on[start : start + length] = True
    return on


def _line_kernel(velocity: np.ndarray, exposure: float = 2.0) -> np.ndarray | None:
    """A normalised anti-aliased line along the motion: the blur of an object moving
    ``velocity`` px/frame during ``exposure`` frames (None when too short to matter)."""
    length = float(np.hypot(*velocity)) * exposure
    if length < 2.0:
        return None
    length = min(length, 31.0)
    size = int(math.ceil(length)) | 1
    half = (size - 1) / 2
    dx, dy = velocity / np.hypot(*velocity) * (length - 1) / 2
    kernel = np.zeros((size, size), np.float32)
    shift = 4  # sub-pixel end points for cv2.line
    p0 = (round((half - dx) * 2**shift), round((half - dy) * 2**shift))
    p1 = (round((half + dx) * 2**shift), round((half + dy) * 2**shift))
    cv2.line(kernel, p0, p1, 1.0, 1, cv2.LINE_AA, shift)
    total = float(kernel.sum())
    return kernel / total if total > 0 else None


# --------------------------------------------------------------------------- rendering


def _composite(
    frame: np.ndarray,
    texture: np.ndarray,
    xywh: np.ndarray,
    kernel: np.ndarray | None = None,
) -> None:
    """Draw an RGBA ``texture`` stretched onto the sub-pixel rectangle ``xywh``, in place.

    Only the rectangle's neighbourhood is warped. With pixel ``j`` centred at ``j + 0.5``
    (core convention) and OpenCV sampling at integer centres, texture coordinate ``u``
    lands at ``x + s * u``, hence the ``0.5 * s - 0.5`` terms in the affine matrix.
    """
    height, width = frame.shape[:2]
    th, tw = texture.shape[:2]
    x, y, w, h = (float(v) for v in xywh)
    pad = 2 + (kernel.shape[0] // 2 if kernel is not None else 0)
    x0, y0 = max(0, math.floor(x) - pad), max(0, math.floor(y) - pad)
    x1, y1 = min(width, math.ceil(x + w) + pad), min(height, math.ceil(y + h) + pad)
    if x0 >= x1 or y0 >= y1:
        return
    sx, sy = w / tw, h / th
    matrix = np.array(
        [[sx, 0.0, x + 0.5 * sx - 0.5 - x0], [0.0, sy, y + 0.5 * sy - 0.5 - y0]], np.float64
    )
    patch = cv2.warpAffine(
        texture,
        matrix,
        (x1 - x0, y1 - y0),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=(0.0, 0.0, 0.0, 0.0),
    )
    if kernel is not None:
        patch = cv2.filter2D(patch, -1, kernel, borderType=cv2.BORDER_CONSTANT)
    roi = frame[y0:y1, x0:x1]
    out = patch[..., :3] + roi.astype(np.float32) * (1.0 - patch[..., 3:])
    np.clip(out + 0.5, 0, 255, out=out)
    roi[...] = out.astype(np.uint8)


def make_sequence(config: SyntheticConfig | None = None) -> SyntheticSequence:
    """Render a sequence; the same config (seed included) gives identical frames."""
    config = config or SyntheticConfig()
    seeds = np.random.SeedSequence(config.seed).spawn(len(_STREAMS))
    rngs = {name: np.random.default_rng(s) for name, s in zip(_STREAMS, seeds, strict=True)}
    n, width, height = config.n_frames, config.width, config.height

    margin = math.ceil(config.camera_pan) + 1
    canvas_h, canvas_w = height + 2 * margin, width + 2 * margin
    if config.background_texture is not None:
        background = cv2.resize(
            config.background_texture, (canvas_w, canvas_h), interpolation=cv2.INTER_AREA
        )
    elif config.textures:
        image = config.textures[int(rngs["background"].integers(len(config.textures)))]
        background = _crop(rngs["background"], image, canvas_h, canvas_w)
    else:
        background = _background(rngs["background"], canvas_h, canvas_w)
    background = np.ascontiguousarray(background, dtype=np.uint8)

    target_cxcywh, base_size = _trajectory(config, rngs["motion"])
    groundtruth = cxcywh_to_xywh(target_cxcywh)
    # Texture at the scale-1 size: warps then stretch it by at most 1 +- scale_amplitude.
    tex_w, tex_h = (max(4, math.ceil(v)) for v in base_size)
    target_texture = _with_alpha(
        _texture_for(config, rngs["target"], tex_h, tex_w, config.target_texture)
    )

    if config.occlusion:
        occluder_xywh = cxcywh_to_xywh(_occluder_path(config, target_cxcywh, rngs["occluder"]))
        ow, oh = (max(4, math.ceil(v)) for v in occluder_xywh[0, 2:])
        occluder_texture = _with_alpha(_texture_for(config, rngs["occluder"], oh, ow, None))
        occlusion = _overlap_fraction(groundtruth, occluder_xywh)
    else:
        occluder_xywh = np.full((n, 4), np.nan)
        occlusion = np.zeros(n)

    gains = (
        _smooth_curve(rngs["illumination"], n, 0.6, 1.3, step=40, first=1.0)
        if config.illumination
        else None
    )
    blurred = _blur_frames(rngs["blur"], n) if config.blur else np.zeros(n, dtype=bool)
    drift = [_smooth_curve(rngs["camera"], n, -1.0, 1.0, step=60, first=0.0) for _ in range(2)]
    pan = np.stack(drift, axis=1) * config.camera_pan  # within +-camera_pan of the start
    velocity = np.gradient(target_cxcywh[:, :2], axis=0) if n > 1 else np.zeros((1, 2))

    frames = np.empty((n, height, width, 3), dtype=np.uint8)
    for i in range(n):
        shift = np.array([[1.0, 0.0, -(margin + pan[i, 0])], [0.0, 1.0, -(margin + pan[i, 1])]])
        cv2.warpAffine(
            background,
            shift,
            (width, height),
            dst=frames[i],
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,  # never reached: the canvas has a margin
        )
        kernel = _line_kernel(velocity[i]) if blurred[i] else None
        _composite(frames[i], target_texture, groundtruth[i], kernel)
        if config.occlusion:
            _composite(frames[i], occluder_texture, occluder_xywh[i])
        if gains is not None:
            cv2.convertScaleAbs(frames[i], dst=frames[i], alpha=float(gains[i]))
    logger.debug("rendered %d synthetic frames (seed %d)", n, config.seed)
    return SyntheticSequence(frames, groundtruth, occlusion, occluder_xywh, config)


def _texture_for(
    config: SyntheticConfig,
    rng: np.random.Generator,
    h: int,
    w: int,
    pinned: np.ndarray | None,
) -> np.ndarray:
    if pinned is not None:
        return cv2.resize(pinned, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32)
    if config.textures:
        image = config.textures[int(rng.integers(len(config.textures)))]
        return _crop(rng, image, h, w).astype(np.float32)
    return _pattern(rng, h, w)


# --------------------------------------------------------------------------- video output


def _encoder_available(name: str) -> bool:
    try:
        av.codec.Codec(name, "w")
    except (ValueError, av.FFmpegError):
        return False
    return True


def write_video(
    frames: Iterable[np.ndarray],
    path: Path | str,
    fps: float = 30.0,
    *,
    codec: str | None = None,
    crf: int = 15,
    keyframe_interval: int = 30,
    pix_fmt: str | None = None,
) -> str:
    """Encode RGB uint8 frames to a video file; returns the codec used.

    H.264 (libx264, quality ``crf``) by default, MPEG-4 Part 2 at a fixed fine quantiser
    when libx264 is missing. ``pix_fmt`` defaults to ``yuv420p``, what every player
    (browsers included) decodes; its half-resolution chroma, not the codec, is most of the
    round-trip error on colourful detail, so pass ``"yuv444p"`` (libx264) for fidelity. Odd
    sizes, which 4:2:0 H.264 cannot hold, get ``yuv444p``. A keyframe every
    ``keyframe_interval`` frames keeps random access (seeking) cheap.
    """
    frames = iter(frames)
    first = next(frames, None)
    if first is None:
        raise ValueError("no frames to write")
    _check_frame(first, first.shape, 0)
    codec = codec or ("libx264" if _encoder_available("libx264") else "mpeg4")
    rate = Fraction(fps).limit_denominator(1001)
    count = 0
    with av.open(str(path), mode="w") as container:
        stream = container.add_stream(codec, rate=rate)
        if not isinstance(stream, av.VideoStream):
            raise ValueError(f"{codec} is not a video codec")
        _configure(stream, codec, first.shape[1], first.shape[0], crf, keyframe_interval)
        if pix_fmt is not None:
            stream.pix_fmt = pix_fmt
        for frame in itertools.chain([first], frames):
            _check_frame(frame, first.shape, count)
            video_frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
            video_frame.pts = count
            video_frame.time_base = 1 / rate
            container.mux(stream.encode(video_frame))
            count += 1
        container.mux(stream.encode(None))
    logger.debug("wrote %d frames to %s with %s", count, path, codec)
    return codec


def _check_frame(frame: np.ndarray, shape: tuple[int, ...], index: int) -> None:
    if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
        raise ValueError(f"frame {index}: expected HxWx3 uint8, got {frame.shape} {frame.dtype}")
    if frame.shape != shape:
        raise ValueError(f"frame {index} is {frame.shape}, the first was {shape}")


def _configure(
    stream: av.VideoStream, codec: str, width: int, height: int, crf: int, keyframe_interval: int
) -> None:
    stream.width, stream.height = width, height
    even = width % 2 == 0 and height % 2 == 0
    stream.pix_fmt = "yuv420p" if even or codec != "libx264" else "yuv444p"
    stream.codec_context.gop_size = keyframe_interval
    if codec == "libx264":
        stream.options = {"crf": str(crf), "preset": "veryfast"}
    else:
        stream.codec_context.qscale = True
        stream.codec_context.global_quality = 2 * _QP2LAMBDA
