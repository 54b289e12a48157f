"""Training domains: per-frame conv3 maps of a frozen backbone, cached once.

conv1-conv3 do not train here (see :mod:`tracker_core.training.loop`), so each annotated
training frame is reduced once to the dense conv3 map of a search region around its
ground-truth box (the tracker's own feature path, ``Backbone.dense``), kept in fp16. Every
training sample of a visit is then a bilinear read of that map (``sample_cells``): fresh
random boxes every visit at the cost of a few milliseconds, no crops.

With fine-tuned trunk blocks (``TrainConfig.tune_blocks``) a frame keeps the maps before
them and their input instead (``FrameMap.tail_input``); a visit's sample boxes are drawn
once (``Draw``) and read through the blocks' current weights before each step
(``maps_through``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from tracker_core import sampling
from tracker_core.actions import Mode
from tracker_core.backbones import DenseBackbone, FeatureMaps, LiteBackbone
from tracker_core.boxes import MIN_SIZE, clip_cxcywh, xywh_to_cxcywh
from tracker_core.datasets import Sequence
from tracker_core.patches import BOX_CELL_STRIDE, SearchRegion, as_rgb, region_around
from tracker_core.synthetic import SyntheticConfig, make_sequence

MAX_REGION_PX = 427  # as TrackerParams.max_region_px


@dataclass(frozen=True, slots=True)
class FrameMap:
    index: int
    box: np.ndarray  # (4,) cxcywh ground truth
    region: SearchRegion
    fmaps: FeatureMaps  # fp16; with a fine-tuned tail only the maps before it
    tail_input: torch.Tensor | None = None  # fp16 (1, C, rows, cols): the tail's input

    @property
    def nbytes(self) -> int:
        tail = 0 if self.tail_input is None else self.tail_input.numel() * 2
        return self.fmaps.nbytes + tail


@dataclass(frozen=True, slots=True)
class Domain:
    name: str
    frames: tuple[FrameMap, ...]

    @property
    def nbytes(self) -> int:
        return sum(f.nbytes for f in self.frames)


#: A frame's full feature maps, from its cache entry (with a fine-tuned tail: through it).
MapsOf = Callable[[FrameMap], FeatureMaps]


def cached_maps(fm: FrameMap) -> FeatureMaps:
    """The cached maps as they are (a frozen trunk)."""
    return fm.fmaps.float()


def maps_through(backbone: LiteBackbone) -> MapsOf:
    """The maps of a frame cached for ``backbone``'s fine-tuned tail, through its current
    weights (autograd follows them when they are parameters)."""

    def maps(fm: FrameMap) -> FeatureMaps:
        if fm.tail_input is None:
            raise ValueError("this cache holds no tail inputs (built without --tune-blocks)")
        return backbone.run_tail(fm.fmaps.float(), fm.tail_input.float())

    return maps


@dataclass(frozen=True, slots=True)
class Batch:
    """Features of one visit: a balanced Transformation-Net batch and a confidence batch."""

    transform_features: torch.Tensor  # (N, 512, 3, 3)
    transform_labels: torch.Tensor  # (N, groups) int64
    confidence_features: torch.Tensor  # (P + Q, 512, 3, 3)
    confidence_labels: torch.Tensor  # (P + Q,) 1 = target


@dataclass(frozen=True, slots=True)
class Draw:
    """The sample boxes of one visit, per frame; ``read`` turns them into a Batch (once for
    a frozen trunk; before each step for a fine-tuned tail, whose weights the first step
    changes)."""

    frames: tuple[FrameMap, ...]
    transform_boxes: tuple[np.ndarray, ...]
    transform_labels: torch.Tensor
    positive_boxes: tuple[np.ndarray, ...]
    negative_boxes: tuple[np.ndarray, ...]
    cell_stride: float

    def read(self, maps_of: MapsOf = cached_maps) -> Batch:
        t_feats, pos, neg = [], [], []
        for fm, t, p, q in zip(
            self.frames,
            self.transform_boxes,
            self.positive_boxes,
            self.negative_boxes,
            strict=True,
        ):
            grid = fm.region.cell_grid(np.vstack([t, p, q]), self.cell_stride)
            feats = maps_of(fm).sample(grid)
            t_feats.append(feats[: len(t)])
            pos.append(feats[len(t) : len(t) + len(p)])
            neg.append(feats[len(t) + len(p) :])
        positives, negatives = torch.cat(pos), torch.cat(neg)
        return Batch(
            transform_features=torch.cat(t_feats),
            transform_labels=self.transform_labels,
            confidence_features=torch.cat([positives, negatives]),
            confidence_labels=torch.cat(
                [
                    torch.ones(len(positives), dtype=torch.int64),
                    torch.zeros(len(negatives), dtype=torch.int64),
                ]
            ),
        )


def usable_frames(seq: Sequence) -> np.ndarray:
    """Indices of frames whose ground truth is present and at least MIN_SIZE wide/high."""
    gt = seq.groundtruth
    ok = np.all(np.isfinite(gt), axis=1)
    ok[ok] &= np.all(gt[ok, 2:] >= MIN_SIZE, axis=1)
    return np.flatnonzero(ok)


def pick_frames(seq: Sequence, n: int) -> np.ndarray:
    """Up to ``n`` usable frames spread evenly over the sequence (deterministic)."""
    idx = usable_frames(seq)
    if len(idx) <= n:
        return idx
    return idx[np.linspace(0, len(idx) - 1, n).round().astype(int)]


@torch.no_grad()
def build_domain(
    seq: Sequence,
    backbone: DenseBackbone,
    n_frames: int,
    margin_cells: int,
    cell_stride: float = BOX_CELL_STRIDE,
    region_scale: float = 1.0,
) -> Domain:
    """``backbone`` with fine-tuned blocks (LiteBackbone.tuned_blocks): the maps before
    them and their input are cached instead of the full maps."""
    frames = []
    w, h = seq.width, seq.height
    tuned = backbone if isinstance(backbone, LiteBackbone) and backbone.tuned_blocks else None
    for i in pick_frames(seq, n_frames):
        box = clip_cxcywh(xywh_to_cxcywh(seq.groundtruth[i][None]), w, h)[0]
        region = region_around(
            box, None, margin_cells, MAX_REGION_PX, cell_stride, backbone.geometry, region_scale
        )
        image = region.render(as_rgb(seq.frame(int(i))))
        if tuned is not None:
            first, tail_input = tuned.tail_inputs(image)
            frames.append(FrameMap(int(i), box, region, first.half(), tail_input.half()))
        else:
            frames.append(FrameMap(int(i), box, region, backbone.dense_maps(image).half()))
    if not frames:
        raise ValueError(f"{seq.name}: no frame with a usable ground-truth box")
    return Domain(seq.name, tuple(frames))


def texture_crops(
    sequences: list[Sequence], n: int, rng: np.random.Generator, size: int = 160
) -> tuple[np.ndarray, ...]:
    """``n`` random ``size``-px crops of training frames: textures for synthetic domains."""
    crops = []
    for k in range(n):
        seq = sequences[k % len(sequences)]
        frame = as_rgb(seq.frame(int(rng.integers(len(seq)))))
        fh, fw = frame.shape[:2]
        s = min(size, fh, fw)
        y, x = int(rng.integers(fh - s + 1)), int(rng.integers(fw - s + 1))
        crops.append(np.ascontiguousarray(frame[y : y + s, x : x + s]))
    return tuple(crops)


def synthetic_sequences(
    count: int, n_frames: int, textures: tuple[np.ndarray, ...], seed: int
) -> list[Sequence]:
    """Moving-target sequences with exact ground truth, textured with real image crops."""
    out = []
    for k in range(count):
        config = SyntheticConfig(
            width=480, height=360, n_frames=n_frames, seed=seed * 1000 + k, textures=textures
        )
        out.append(make_sequence(config).to_sequence(f"synthetic-{k}"))
    return out


def _covered(fm: FrameMap, boxes: np.ndarray, cell_stride: float) -> np.ndarray:
    return fm.region.covers(boxes, tolerance=0.5, cell_stride=cell_stride)


def draw_samples(
    domain: Domain,
    rng: np.random.Generator,
    mode: Mode,
    n_frames: int,
    n_pos: int,
    n_neg: int,
    cell_stride: float = BOX_CELL_STRIDE,
) -> Draw:
    """One visit's sample boxes from ``n_frames`` random cached frames of ``domain``.

    Each frame gives one balanced set of 27 composite transformations (MT; 27 samples
    spread over the 11 actions in ST) and its share of MDNet positives (IoU >= 0.7) and
    negatives (IoU <= 0.3); samples whose cells leave the cached map are dropped.
    """
    picks = rng.choice(len(domain.frames), n_frames, replace=len(domain.frames) < n_frames)
    frames, t_boxes, t_labels, pos, neg = [], [], [], [], []
    for k, j in enumerate(picks):
        fm = domain.frames[int(j)]
        samples, labels = sampling.transform_batch(rng, fm.box, 27, mode)
        keep = _covered(fm, samples, cell_stride)
        want_p = n_pos // n_frames + (k < n_pos % n_frames)
        want_n = n_neg // n_frames + (k < n_neg % n_frames)
        p = sampling.positive_samples(rng, fm.box, want_p)
        q = sampling.negative_samples(rng, fm.box, 3 * want_n, 0.3)
        frames.append(fm)
        t_boxes.append(samples[keep])
        t_labels.append(torch.from_numpy(labels[keep]))
        pos.append(p)
        neg.append(q[_covered(fm, q, cell_stride)][:want_n])
    return Draw(
        tuple(frames),
        tuple(t_boxes),
        torch.cat(t_labels).long(),
        tuple(pos),
        tuple(neg),
        cell_stride,
    )
