"""The global factors of a Lite backbone's taps (``tracker_core.backbones.LiteSpec.scales``).

    python bench/tap_scales.py --backbone lite1 [--root ../shared/data/train] [--per-sequence 20]

Renders, for ``--per-sequence`` frames spread over each sequence of ``--root``, the search
region around the ground-truth box (the tracker's: ``search_margin_cells`` of room, at
``region_scale``), runs the ImageNet trunk unscaled, and prints each tap's std over all
cells of all regions: a tap's factor is 1 / std, so that every map has unit std on real
frames, as VGG-M's calibrated conv3 has (online learning rates then transfer). For lite0
it measures 7.82 / 6.65, where the shipped factors came from an earlier protocol (7.18 / 5.99).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from tracker_core.backbones import BACKBONES, LITE_GEOMETRY, LiteBackbone, LiteSpec
from tracker_core.boxes import xywh_to_cxcywh
from tracker_core.datasets import find_sequences
from tracker_core.params import TrackerParams
from tracker_core.patches import region_around

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--backbone", default="lite0", help="a Lite backbone of BACKBONES")
    ap.add_argument("--root", type=Path, default=ROOT.parent / "shared" / "data" / "train")
    ap.add_argument("--per-sequence", type=int, default=20)
    ap.add_argument("--region-scale", type=float, default=TrackerParams().region_scale)
    args = ap.parse_args(argv)
    spec = BACKBONES.get(args.backbone)
    if spec is None:
        print(f"error: {args.backbone!r} is not a Lite backbone", file=sys.stderr)
        return 2
    if not args.root.is_dir():
        print(f"skipped: {args.root} is absent (a folder of sequences with ground truth)")
        return 0
    torch.set_num_threads(1)
    trunk = LiteBackbone(LiteSpec(spec.variant, spec.taps, tuple(1.0 for _ in spec.taps)))
    p = TrackerParams()
    sums = np.zeros(len(spec.taps))
    squares = np.zeros(len(spec.taps))
    counts = np.zeros(len(spec.taps))
    widths: list[int] = []
    for seq in find_sequences(args.root):
        valid = np.flatnonzero(np.isfinite(seq.groundtruth).all(axis=1))
        for i in valid[np.linspace(0, len(valid) - 1, args.per_sequence).astype(int)]:
            box = xywh_to_cxcywh(seq.groundtruth[i])
            region = region_around(
                box,
                margin_cells=p.search_margin_cells,
                max_px=p.max_region_px,
                geometry=LITE_GEOMETRY,
                scale=args.region_scale,
            )
            widths.append(region.width)
            maps = trunk.dense_maps(region.render(seq.source.read(int(i)))).maps
            for t, m in enumerate(maps):
                x = m.double().numpy()
                sums[t] += x.sum()
                squares[t] += (x**2).sum()
                counts[t] += x.size
    mean = sums / counts
    std = np.sqrt(squares / counts - mean**2)
    print(f"{args.backbone}: {len(widths)} regions (median width {int(np.median(widths))} px)")
    for tap, s in zip(spec.taps, std, strict=True):
        print(f"  block {tap}: std {s:.2f} (factor 1 / {s:.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
