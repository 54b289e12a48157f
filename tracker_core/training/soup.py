"""``soup(runs, roots, out)``: one model from several training runs, by averaging weights.

The training seed moves a model's validation AUC by up to 0.06, more than any training
setting we tried (docs/results.md, issue 12 rounds 12-13), and the in-training validation
is too weak to tell a good draw from a bad one. Every run of one config starts from the
same conv4-fc5 (``models.RANDOM_BACKBONE_SEED``) and the same trunk, and trains briefly at a
low rate, so the runs' shared weights (conv4, fc5, fine-tuned trunk blocks) can be averaged
into one network, a "model soup" (Wortsman et al., 2022); the per-domain heads are
dropped anyway. Each run gives the weights its checkpoint kept, read from its training
state before export's rescaling; the soup is rescaled as every export is
(:func:`tracker_core.training.loop.export_network`).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from tracker_core import __version__
from tracker_core.network import load_checkpoint, save_checkpoint
from tracker_core.training.config import TrainConfig
from tracker_core.training.loop import (
    STATE_FORMAT,
    export_network,
    prepare,
    shared_state_of,
    state_path,
)

log = logging.getLogger(__name__)

# What must agree for weights to be averaged: the same layers from the same start.
SAME = ("mode", "domains", "backbone", "region_scale", "tune_blocks")


@dataclass(frozen=True)
class Ingredient:
    """One run's kept shared weights and where they came from."""

    path: Path
    config: TrainConfig
    state: dict[str, torch.Tensor]
    meta: dict[str, Any]


def read_run(path: Path) -> Ingredient:
    """The shared weights that ``path`` (a ``timr train`` checkpoint) kept, from its state."""
    path = Path(path)
    meta = load_checkpoint(path).meta
    sp = state_path(path)
    if meta.get("kind") != "offline-trained" or "train_config" not in meta:
        raise ValueError(f"{path} is not a checkpoint of `timr train`")
    if not sp.exists():
        raise FileNotFoundError(f"{sp}: the training state of {path} (written by timr train)")
    saved = torch.load(sp, map_location="cpu", weights_only=False)
    if saved.get("format") != STATE_FORMAT:
        raise ValueError(f"{sp} is not a training state")
    recorded = meta["train_config"]
    config = TrainConfig(**{**recorded, "validation": tuple(recorded["validation"])})
    if str(meta.get("kept", "")).startswith("last"):
        state = shared_state_of(saved, config)
    else:
        state = saved["best"]["state"]
    return Ingredient(path, config, state, meta)


def soup(runs: list[Path], roots: list[Path], out: Path, *, command: str = "") -> Path:
    """Average the kept shared weights of ``runs`` (one config, any seeds); -> ``out``."""
    t_start = time.perf_counter()
    if not runs:
        raise ValueError("a soup needs at least one run")
    ingredients = [read_run(p) for p in runs]
    first = ingredients[0]
    for other in ingredients[1:]:
        for field in SAME:
            a, b = getattr(first.config, field), getattr(other.config, field)
            if a != b:
                raise ValueError(
                    f"{other.path} has {field}={b!r}, {first.path} {a!r}: not one soup"
                )
        if other.state.keys() != first.state.keys():
            raise ValueError(f"{other.path} and {first.path} hold different layers")
    averaged = {
        key: torch.stack([i.state[key].float() for i in ingredients]).mean(0) for key in first.state
    }
    # the first run's caches, where `timr train` left them (not rebuilt beside ``out``)
    basis = prepare(first.config, roots, first.path.parent / ".timr-cache")
    network = export_network(first.config, averaged, basis.probe, basis.ref)
    meta = {
        "kind": "offline-trained",
        "kept": f"soup of {len(ingredients)} runs",
        "train_config": first.meta["train_config"],
        "command": command,
        "code_version": __version__,
        "data": first.meta.get("data", []),
        "validation_sequences": first.meta.get("validation_sequences", []),
        "soup": [
            {
                "path": str(i.path),
                "seed": i.config.seed,
                "kept": i.meta.get("kept"),
                "best_visit": i.meta.get("best_visit"),
                "command": i.meta.get("command", ""),
                "train_seconds": i.meta.get("train_seconds"),
            }
            for i in ingredients
        ],
        "train_seconds": round(
            sum(float(i.meta.get("train_seconds") or 0.0) for i in ingredients)
            + time.perf_counter()
            - t_start,
            1,
        ),
    }
    save_checkpoint(out, network, meta, half=True)
    log.info("averaged %d runs into %s", len(ingredients), out)
    return Path(out)
