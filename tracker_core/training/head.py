"""``fit_head(checkpoint, roots, out)``: a generic transform head for a trained checkpoint.

Online tracking starts every sequence with fresh fc6-fc9 (Algorithm 1) and learns the
Transformation-Net from one frame's samples. Which way a box must move to cover its target
is not specific to one target, and ADNet keeps its offline action layers. This fits one
transform head (fc6-fc8, a linear layer on fc5) on the balanced transformation samples of
every training domain of the checkpoint's own training run, over its frozen conv4-fc5 and
trunk (as the checkpoint exported them, rescaled), and stores it as the checkpoint's
domain-0 head with ``ModelConfig.transform_head``: a tracker with
``TrackerParams.init_transform_head`` starts its first frame from it.

The domains are the training run's (``prepare`` with its recorded config: the same split,
so a fold's held-out sequences stay out, and the caches ``timr train`` left beside the
checkpoint). Deterministic for a seed; minutes on one core.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from tracker_core import __version__
from tracker_core.network import build_network, load_checkpoint, save_checkpoint
from tracker_core.training.config import TrainConfig
from tracker_core.training.domains import draw_samples
from tracker_core.training.loop import maps_of, prepare

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class HeadFit:
    """How a head was fitted, and how well it fits the last visits' samples."""

    visits: int
    lr: float
    seed: int
    accuracy: float  # per-group action accuracy over the last 10 % of the visits
    seconds: float


def _train_config(meta: dict) -> TrainConfig:
    if meta.get("kind") != "offline-trained" or "train_config" not in meta:
        raise ValueError("not a checkpoint of `timr train` or `timr soup` (no training config)")
    recorded = meta["train_config"]
    return TrainConfig(**{**recorded, "validation": tuple(recorded["validation"])})


def fit_head(
    checkpoint: Path,
    roots: list[Path],
    out: Path,
    *,
    visits: int = 1500,
    lr: float = 0.01,
    seed: int = 0,
    command: str = "",
) -> HeadFit:
    """Fit the transform head of ``checkpoint`` (see the module doc); -> ``out``."""
    t0 = time.perf_counter()
    if visits < 1 or lr <= 0:
        raise ValueError("visits must be >= 1 and lr > 0")
    checkpoint = Path(checkpoint)
    ckpt = load_checkpoint(checkpoint)
    config = _train_config(ckpt.meta)
    basis = prepare(config, roots, checkpoint.parent / ".timr-cache")
    net = build_network(ckpt, config.mode)
    net.eval()
    read = maps_of(net)
    head = net.transform_heads[0]
    net.reset_heads(torch.Generator().manual_seed(seed))  # MDNet's N(0, 0.01) start
    groups, actions = net.config.head_shape
    opt = torch.optim.SGD(
        head.parameters(), lr=lr, momentum=config.momentum, weight_decay=config.weight_decay
    )
    rng = np.random.default_rng(seed)
    tail = max(1, visits // 10)
    hits, seen = 0, 0
    for visit in range(visits):
        domain = basis.domains[int(rng.integers(len(basis.domains)))]
        draw = draw_samples(domain, rng, config.mode, config.frames_per_visit, 0, 0)
        with torch.no_grad():
            batch = draw.read(read)
            features = net.embed(batch.transform_features)
        logits = head(features).view(-1, groups, actions)
        labels = batch.transform_labels.view(-1, groups)
        loss = F.cross_entropy(logits.reshape(-1, actions), labels.reshape(-1))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if visit >= visits - tail:
            hits += int((logits.argmax(-1) == labels).sum())
            seen += labels.numel()
        if (visit + 1) % 250 == 0:
            log.info("visit %d: transformation loss %.3f", visit + 1, float(loss))
    fit = HeadFit(visits, lr, seed, hits / max(seen, 1), round(time.perf_counter() - t0, 1))
    fitted = dataclasses.replace(net.config, transform_head=True)
    state = {
        **ckpt.state_dict,
        **{f"transform_heads.0.{k}": v.detach().clone() for k, v in head.state_dict().items()},
    }
    network = type(net)(fitted)
    network.load_state_dict(state)
    meta = {
        **ckpt.meta,
        "transform_head": {**dataclasses.asdict(fit), "from": str(checkpoint)},
        "head_command": command,
        "code_version": __version__,
    }
    save_checkpoint(out, network, meta, half=True)
    log.info("fitted a transform head (accuracy %.3f) into %s", fit.accuracy, out)
    return fit
