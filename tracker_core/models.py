"""Where networks come from: a checkpoint file, the shipped model, or a random backbone.

* The shipped model, ``tracker_core/weights/timr_default.pt`` (fp16, ~9 MB, its model card
  beside it), is the default whenever it exists: conv4-fc5 offline-trained by
  ``timr train`` (tracker_core.training) on ``data/train`` only, over the random frozen
  conv1-conv3 below.
* ``"random"``: the *random frozen backbone*, seeded Kaiming weights with each conv
  rescaled to unit-variance output on crops of synthetic frames. NOTES-cpu measured that
  this, with online adaptation, is a strong baseline on this CPU; it is fully
  reproducible from the seed alone, and it is the "no offline training" row of every
  results table.
* Any other value is a checkpoint path (``tracker_core.network.save_checkpoint``).
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import torch

from tracker_core.actions import Mode
from tracker_core.network import (
    Checkpoint,
    ModelConfig,
    TIMRNet,
    build_network,
    calibrate_backbone,
    load_checkpoint,
    random_backbone_init,
    to_input,
)
from tracker_core.patches import crop_patches
from tracker_core.synthetic import SyntheticConfig, make_sequence

SHIPPED_WEIGHTS = Path(__file__).parent / "weights" / "timr_default.pt"
RANDOM_BACKBONE_SEED = 0
_CALIBRATION_CROPS = 96


def calibration_crops(seed: int = 0, n: int = _CALIBRATION_CROPS) -> np.ndarray:
    """(n, 107, 107, 3) crops of random boxes on a few synthetic frames (deterministic)."""
    seq = make_sequence(SyntheticConfig(n_frames=8, seed=seed, blur=False))
    rng = np.random.default_rng(seed)
    h, w = seq.frames.shape[1:3]
    crops = []
    for i in range(n):
        size = rng.uniform(30, 160, size=2)
        box = np.array([rng.uniform(0, w), rng.uniform(0, h), *size])
        crops.append(crop_patches(seq.frames[i % len(seq)], box)[0])
    return np.stack(crops)


@functools.lru_cache(maxsize=4)
def _random_state(seed: int, backbone: str) -> dict[str, torch.Tensor]:
    net = TIMRNet(ModelConfig(backbone=backbone))
    random_backbone_init(net, seed)
    if backbone == "vggm":
        calibrate_backbone(net.vgg_backbone, to_input(calibration_crops(seed)))
    return {k: v.clone() for k, v in net.state_dict().items()}


def random_checkpoint(seed: int = RANDOM_BACKBONE_SEED, backbone: str = "vggm") -> Checkpoint:
    """No offline training: seeded random conv4-fc5 over ``backbone``.

    For VGG-M the conv1-conv3 weights are random too (calibrated, see above); the ImageNet
    trunks (``lite0``...) keep their ImageNet weights.
    """
    return Checkpoint(
        config=ModelConfig(backbone=backbone),
        state_dict=dict(_random_state(seed, backbone)),
        meta={"kind": "random-backbone" if backbone == "vggm" else "random-head", "seed": seed},
    )


def default_checkpoint() -> Checkpoint:
    """The shipped model if there is one, else the seeded random backbone."""
    if SHIPPED_WEIGHTS.exists():
        return load_checkpoint(SHIPPED_WEIGHTS)
    return random_checkpoint()


RANDOM = "random"  # a `weights` name: the seeded random backbone even when a model ships


def load_network(
    weights: Path | str | None, mode: Mode, backbone: str | None = None
) -> tuple[TIMRNet, Checkpoint]:
    """A network ready for online tracking in ``mode``.

    ``weights``: None (the shipped model, else the random backbone), ``"random"`` (no
    offline training: the baseline rows of docs/results.md), or a checkpoint path.
    ``backbone`` picks the trunk of ``"random"`` (default VGG-M); a checkpoint names its own,
    and asking for another one is an error.
    """
    if weights is not None and str(weights) == RANDOM:
        ckpt = random_checkpoint(backbone=backbone or "vggm")
    else:
        ckpt = default_checkpoint() if weights is None else load_checkpoint(weights)
        if backbone is not None and backbone != ckpt.config.backbone:
            raise ValueError(
                f"the model {weights or 'default'} uses backbone {ckpt.config.backbone!r}, "
                f"not {backbone!r} (--backbone applies to --weights random)"
            )
    net = build_network(ckpt, mode)
    return net, ckpt
