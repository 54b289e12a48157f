"""Every offline-training setting in one frozen dataclass (recorded in checkpoints)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from tracker_core.actions import Mode

Domains = Literal["md", "sd"]
Optimiser = Literal["sgd", "adam"]


@dataclass(frozen=True, slots=True)
class TrainConfig:
    mode: Mode = "mt"
    # md: one fc6-fc9 head set per training sequence (thesis 3.5.3); sd: one shared set.
    domains: Domains = "md"
    seed: int = 0
    # --- the backbone: "random" (the calibrated random conv1-3 of tracker_core.models), a
    # TIMR checkpoint (.pt, conv1-fc5 taken from it), MatConvNet imagenet-vgg-m.mat, or an
    # ImageNet trunk by name ("lite0", "lite0-s3", "lite1", "lite2": tracker_core.backbones;
    # conv4-fc5 random).
    backbone: str = "random"
    region_scale: float = 1.0  # as TrackerParams.region_scale: the cached maps' scale
    # the trunk's last blocks that train too (lite0: 0..6, the blocks after the stride-8
    # tap, 3 = stage 5; lite1, lite2: 0..8, 4 = stage 5), at lr x trunk_lr_multiplier; their
    # weights go in the checkpoint
    tune_blocks: int = 0
    trunk_lr_multiplier: float = 0.1
    # --- data (sequences come from the data roots; validation ones are held out)
    frames_per_domain: int = 60  # evenly spaced annotated frames cached per sequence
    # synthetic sequences with textures cut from training frames; on the Lite1 fold models
    # 0 and 12 cross-validated behind 6 (0.558 and 0.564 against 0.584, round 20)
    synthetic_domains: int = 6
    synthetic_frames: int = 60
    validation: tuple[str, ...] = ("Bird2", "Surfer", "person11", "Toy")
    validation_frames: int = 60  # frames tracked per validation sequence
    margin_cells: int = 8  # search-region margin of the cached conv3 maps (x8 input px)
    # --- steps: one "visit" = a Transformation-Net step then a Confidence-Net step on one
    # domain (the other head untouched), as the thesis alternates them.
    visits: int = 6000
    frames_per_visit: int = 3  # each gives 27 balanced transformation samples (81 in all)
    positives: int = 32  # MDNet offline batches: 32 positives, 96 negatives
    negatives: int = 96
    optimiser: Optimiser = "sgd"
    lr: float = 0.001  # thesis 3.5.5: SGD 0.001, momentum 0.9, weight decay 0.0005
    head_lr_multiplier: float = 10.0
    momentum: float = 0.9
    weight_decay: float = 0.0005
    grad_clip: float = 10.0
    # the shared weights (conv4-fc5, tuned trunk blocks) that validation and the checkpoint
    # use: an exponential moving average with this decay per visit; 0 = the last weights
    weight_average: float = 0.0
    # --- validation by tracking AUC, early stopping
    validate_every: int = 500  # visits
    patience: int = 4  # validations without improvement before stopping

    def __post_init__(self) -> None:
        if self.mode not in ("mt", "st"):
            raise ValueError(f"mode must be 'mt' or 'st', got {self.mode!r}")
        if self.domains not in ("md", "sd"):
            raise ValueError(f"domains must be 'md' or 'sd', got {self.domains!r}")
        if self.optimiser not in ("sgd", "adam"):
            raise ValueError(f"optimiser must be 'sgd' or 'adam', got {self.optimiser!r}")
        if self.tune_blocks < 0 or self.trunk_lr_multiplier < 0:
            raise ValueError("tune_blocks and trunk_lr_multiplier must be >= 0")
        if not 0.0 <= self.weight_average < 1.0:
            raise ValueError(f"weight_average must be in [0, 1), got {self.weight_average}")
        if min(self.visits, self.validate_every, self.frames_per_domain, self.frames_per_visit) < 1:
            raise ValueError("visits, validate_every, frames_per_domain, frames_per_visit: >= 1")
