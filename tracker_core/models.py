"""Where networks come from: a checkpoint file, the shipped model, or a random backbone.

* The shipped models, ``tracker_core/weights/timr_default.pt`` (MT) and
  ``timr_default_st.pt`` (ST; fp16, ~2 MB each, the model card beside them), are the
  default whenever they exist: conv4-fc5 offline-trained by ``timr train``
  (tracker_core.training) on ``data/train`` only, over the frozen ImageNet
  EfficientNet-Lite0 trunk (tracker_core.backbones). Each mode has its own, trained in
  that mode with the same budget, so MT and ST compare fairly.
* ``"random"``: no offline training: seeded random conv4-fc5 over the shipped models'
  trunk (``backbone`` picks another). For VGG-M the trunk itself is random too: seeded
  Kaiming weights with each conv rescaled to unit-variance output on crops of synthetic
  frames (NOTES-cpu measured that this, with online adaptation, is a strong baseline).
* Any other value is a checkpoint path (``tracker_core.network.save_checkpoint``).
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import torch

from tracker_core.actions import Mode
from tracker_core.backbones import BACKBONES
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

WEIGHTS_DIR = Path(__file__).parent / "weights"
SHIPPED_WEIGHTS: dict[Mode, Path] = {
    "mt": WEIGHTS_DIR / "timr_default.pt",
    "st": WEIGHTS_DIR / "timr_default_st.pt",
}
#: The trunk of the shipped models: what ``"random"`` uses unless told otherwise.
SHIPPED_BACKBONE = "lite1"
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


def default_checkpoint(mode: Mode = "mt") -> Checkpoint:
    """The shipped model of ``mode`` if there is one, else no offline training."""
    if SHIPPED_WEIGHTS[mode].exists():
        return load_checkpoint(SHIPPED_WEIGHTS[mode])
    return random_checkpoint(backbone=SHIPPED_BACKBONE)


RANDOM = "random"  # a `weights` name: no offline training, even when a model ships
#: ``"random"`` on the shipped trunk, or ``"random-<backbone>"`` on a named one (the web
#: app's run option takes these names; the CLI also has ``--backbone``).
RANDOM_WEIGHTS = (RANDOM, *(f"{RANDOM}-{name}" for name in BACKBONES))


def random_backbone(weights: Path | str | None) -> str | None:
    """The trunk a random-weights name asks for (None: not a random-weights name)."""
    name = None if weights is None else str(weights)
    if name == RANDOM:
        return SHIPPED_BACKBONE
    if name in RANDOM_WEIGHTS:
        return name.removeprefix(f"{RANDOM}-")
    return None


def load_network(
    weights: Path | str | None, mode: Mode, backbone: str | None = None
) -> tuple[TIMRNet, Checkpoint]:
    """A network ready for online tracking in ``mode``.

    ``weights``: None (the shipped model of ``mode``), ``"random"`` (no offline training:
    the baseline rows of docs/results.md), or a checkpoint path. ``backbone`` picks the
    trunk of ``"random"`` (default: the shipped models'); a checkpoint names its own, and
    asking for another one is an error.
    """
    named = random_backbone(weights)
    if named is not None:
        if backbone is not None and str(weights) != RANDOM and backbone != named:
            raise ValueError(f"--weights {weights} and --backbone {backbone} disagree")
        ckpt = random_checkpoint(backbone=backbone or named)
    else:
        ckpt = default_checkpoint(mode) if weights is None else load_checkpoint(weights)
        if backbone is not None and backbone != ckpt.config.backbone:
            raise ValueError(
                f"the model {weights or 'default'} uses backbone {ckpt.config.backbone!r}, "
                f"not {backbone!r} (--backbone applies to --weights random)"
            )
    net = build_network(ckpt, mode)
    return net, ckpt
