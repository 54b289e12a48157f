"""``timr fasttrain``: train one model with one strategy and write the result as JSON.

    timr fasttrain --model vgg11|vgg16|resnet18|resnet50|timr --data mnist|animal|patches
                   --strategy sgd|freeze|drop [--rule RULE]
                   [--epochs E --warmup W] [--lr LR] [--lr-steps E1,E2 --lr-gamma G]
                   [--batch-size B] [--seed S] [--threads N] [--width W] [--eval-every N]
                   [--max-train N] [--max-test N] [--data-root DIR] [--cache-dir DIR]
                   [--save FILE] --json OUT

OUT holds ``time_s`` / ``cpu_s``, ``accuracy`` (last epoch) and ``best_accuracy`` (best
validated epoch, ``--eval-every``), ``epochs``, ``dropped_at`` ({unit: epoch}) and the
per-epoch log (seconds, CPU seconds, caching and cache-read seconds, cache bytes, forward
MACs and parameters, scores, decisions). ``--rule``: the median rule's variant
(tracker_core.layerdrop.score; the default was picked by the 3-seed benchmark).
``--save`` writes the full model (tail + head weights) with the run's settings.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Any

import torch

from tracker_core.layerdrop.data import DATASETS, DataSplit, DataUnavailable, load_data, subsample
from tracker_core.layerdrop.models import MODELS, BlockModel, ModelSpec, build_model
from tracker_core.layerdrop.score import DEFAULT_RULE, RULES
from tracker_core.layerdrop.train import STRATEGIES, TrainConfig, TrainResult, train

DEFAULT_DATA_ROOT = Path("../shared/data/train")
#: Learning rates that trained each family stably here (fixed, no schedule). TIMR has no
#: batch norm and LRN on raw conv outputs: it needs a smaller step.
DEFAULT_LR = {"vgg11": 0.05, "vgg16": 0.05, "resnet18": 0.05, "resnet50": 0.05, "timr": 0.005}


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("fasttrain", help="train a CNN with layer dropping (thesis ch. 5)")
    p.add_argument("--model", choices=MODELS, required=True)
    p.add_argument("--data", choices=DATASETS, required=True)
    p.add_argument("--strategy", choices=STRATEGIES, default="drop")
    p.add_argument(
        "--rule",
        choices=RULES,
        default=DEFAULT_RULE,
        help=f"drop rule (median-rule variant; default {DEFAULT_RULE}: ΔT >= 60 %% at <= 1.5 "
        "points in the 3-seed benchmark, docs/results.md)",
    )
    p.add_argument("--epochs", type=int, default=12, help="total, warm-up included")
    p.add_argument("--warmup", type=int, default=2, help="e1: epochs before any drop")
    p.add_argument("--lr", type=float, default=None, help="default: per model")
    p.add_argument("--lr-steps", type=_epochs, default=(), help="e.g. 20: lr x gamma after")
    p.add_argument("--lr-gamma", type=float, default=0.1)
    p.add_argument("--eval-every", type=int, default=0, help="validate every N epochs")
    p.add_argument("--batch-size", type=int, default=128)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="torch threads (same for all runs)")
    p.add_argument("--width", type=float, default=None, help="channel multiplier (VGG/ResNet)")
    p.add_argument("--max-train", type=int, default=None, help="first N training samples")
    p.add_argument("--max-test", type=int, default=None, help="first N test samples")
    p.add_argument("--data-root", type=Path, default=DEFAULT_DATA_ROOT, help="for --data patches")
    p.add_argument("--cache-dir", type=Path, default=None, help="feature cache (default: tmp)")
    p.add_argument("--save", type=Path, default=None, help="write the trained full model here")
    p.add_argument("--json", type=Path, required=True, help="write the result here")
    p.set_defaults(func=cmd_fasttrain)


def _epochs(text: str) -> tuple[int, ...]:
    try:
        steps = tuple(int(t) for t in text.split(",") if t.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected epochs like 20,40, got {text!r}") from None
    if any(s < 1 for s in steps):
        raise argparse.ArgumentTypeError(f"epochs are 1-based, got {text!r}")
    return steps


def default_width(model: str) -> float:
    """Channel multipliers that keep one epoch in seconds on a shared 2-core CPU."""
    return 0.0625 if model.startswith("resnet") else 0.125


def prepare(
    model: str,
    data: str,
    data_root: Path,
    max_train: int | None,
    max_test: int | None,
) -> DataSplit:
    """The data set for ``model`` (107-pixel patches for TIMR), cut to size."""
    if model == "timr" and data != "patches":
        raise SystemExit("--model timr trains on 107x107 target/background patches: --data patches")
    split = load_data(data, data_root, patch_size=107 if model == "timr" else 32)
    return subsample(split, max_train, max_test)


def make_model(model: str, split: DataSplit, width: float | None, seed: int) -> BlockModel:
    c, h, _ = split.shape
    spec = ModelSpec(c, max(split.train.num_classes, 2), h, width or default_width(model))
    return build_model(model, spec, seed)


def result_json(result: TrainResult, extra: dict[str, Any]) -> dict[str, Any]:
    return {**extra, **result.to_json()}


def cmd_fasttrain(args: argparse.Namespace) -> int:
    torch.set_num_threads(args.threads)
    try:
        split = prepare(args.model, args.data, args.data_root, args.max_train, args.max_test)
    except DataUnavailable as exc:
        raise SystemExit(str(exc)) from None
    model = make_model(args.model, split, args.width, args.seed)
    config = TrainConfig(
        strategy=args.strategy,
        epochs=args.epochs,
        warmup=args.warmup,
        lr=args.lr if args.lr is not None else DEFAULT_LR[args.model],
        batch_size=args.batch_size,
        seed=args.seed,
        cache_dir=args.cache_dir,
        rule=args.rule,
        lr_steps=args.lr_steps,
        lr_gamma=args.lr_gamma,
        eval_every=args.eval_every,
    )
    result = train(model, split, config)
    extra = {
        "model": args.model,
        "data": args.data,
        "threads": args.threads,
        "train_samples": len(split.train),
        "test_samples": len(split.test),
        "config": {
            k: str(v) if isinstance(v, Path) else v for k, v in dataclasses.asdict(config).items()
        },
    }
    payload = result_json(result, extra)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(payload, indent=1))
    if args.save is not None:
        args.save.parent.mkdir(parents=True, exist_ok=True)
        torch.save(
            {"format": "timr-layerdrop", **extra, "state_dict": model.state_dict()}, args.save
        )
    print(
        f"{args.model} {args.data} {args.strategy}: {result.time_s:.1f}s, "
        f"cpu {result.cpu_s:.1f}s, accuracy {result.accuracy:.2f}% "
        f"(best {result.best_accuracy:.2f}%), dropped_at {result.dropped_at}"
    )
    return 0
