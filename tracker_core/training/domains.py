"""Training domains: per-frame conv3 maps of a frozen backbone, cached once.

conv1-conv3 do not train here (see :mod:`tracker_core.training.loop`), so each annotated
training frame is reduced once to the dense conv3 map of a search region around its
ground-truth box (the tracker's own feature path, ``Backbone.dense``), kept in fp16. Every
training sample of a visit is then a bilinear read of that map (``sample_cells``): fresh
random boxes every visit at the cost of a few milliseconds, no crops.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from tracker_core import sampling
from tracker_core.actions import Mode
from tracker_core.backbones import DenseBackbone, FeatureMaps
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
    fmaps: FeatureMaps  # fp16


@dataclass(frozen=True, slots=True)
class Domain:
    name: str
    frames: tuple[FrameMap, ...]

    @property
    def nbytes(self) -> int:
        return sum(f.fmaps.nbytes for f in self.frames)


@dataclass(frozen=True, slots=True)
class Batch:
    """Features of one visit: a balanced Transformation-Net batch and a confidence batch."""

    transform_features: torch.Tensor  # (N, 512, 3, 3)
    transform_labels: torch.Tensor  # (N, groups) int64
    confidence_features: torch.Tensor  # (P + Q, 512, 3, 3)
    confidence_labels: torch.Tensor  # (P + Q,) 1 = target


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
    frames = []
    w, h = seq.width, seq.height
    for i in pick_frames(seq, n_frames):
        box = clip_cxcywh(xywh_to_cxcywh(seq.groundtruth[i][None]), w, h)[0]
        region = region_around(
            box, None, margin_cells, MAX_REGION_PX, cell_stride, backbone.geometry, region_scale
        )
        fmaps = backbone.dense_maps(region.render(as_rgb(seq.frame(int(i)))))
        frames.append(FrameMap(int(i), box, region, fmaps.half()))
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


def _read(fm: FrameMap, boxes: np.ndarray, cell_stride: float) -> torch.Tensor:
    return fm.fmaps.float().sample(fm.region.cell_grid(boxes, cell_stride))


def draw_batch(
    domain: Domain,
    rng: np.random.Generator,
    mode: Mode,
    n_frames: int,
    n_pos: int,
    n_neg: int,
    cell_stride: float = BOX_CELL_STRIDE,
) -> Batch:
    """One visit's samples from ``n_frames`` random cached frames of ``domain``.

    Each frame gives one balanced set of 27 composite transformations (MT; 27 samples
    spread over the 11 actions in ST) and its share of MDNet positives (IoU >= 0.7) and
    negatives (IoU <= 0.3); samples whose cells leave the cached map are dropped.
    """
    picks = rng.choice(len(domain.frames), n_frames, replace=len(domain.frames) < n_frames)
    t_feats, t_labels, pos, neg = [], [], [], []
    for k, j in enumerate(picks):
        fm = domain.frames[int(j)]
        samples, labels = sampling.transform_batch(rng, fm.box, 27, mode)
        keep = _covered(fm, samples, cell_stride)
        want_p = n_pos // n_frames + (k < n_pos % n_frames)
        want_n = n_neg // n_frames + (k < n_neg % n_frames)
        p = sampling.positive_samples(rng, fm.box, want_p)
        q = sampling.negative_samples(rng, fm.box, 3 * want_n, 0.3)
        q = q[_covered(fm, q, cell_stride)][:want_n]
        feats = _read(fm, np.vstack([samples[keep], p, q]), cell_stride)
        n_t, n_p = int(keep.sum()), len(p)
        t_feats.append(feats[:n_t])
        t_labels.append(torch.from_numpy(labels[keep]))
        pos.append(feats[n_t : n_t + n_p])
        neg.append(feats[n_t + n_p :])
    positives, negatives = torch.cat(pos), torch.cat(neg)
    return Batch(
        transform_features=torch.cat(t_feats),
        transform_labels=torch.cat(t_labels).long(),
        confidence_features=torch.cat([positives, negatives]),
        confidence_labels=torch.cat(
            [
                torch.ones(len(positives), dtype=torch.int64),
                torch.zeros(len(negatives), dtype=torch.int64),
            ]
        ),
    )
