"""`timr train`: the command line of :func:`tracker_core.training.train`."""

from __future__ import annotations

import argparse
import logging
import shlex
import sys
from pathlib import Path

from tracker_core.params import TrackerParams, with_overrides
from tracker_core.training.config import TrainConfig


def _names(text: str) -> tuple[str, ...]:
    return tuple(n.strip() for n in text.split(",") if n.strip())


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    d = TrainConfig()
    tr = sub.add_parser(
        "train",
        help="offline training of conv4-fc5 (multi-/single-domain), resumable",
        description="Train TIMR's conv4-fc5 offline on annotated sequences; validate by "
        "tracking held-out sequences; keep the best checkpoint. Re-running the same command "
        "resumes from OUT.state.",
    )
    tr.add_argument(
        "--data", type=Path, action="append", required=True, help="dataset root; repeatable"
    )
    tr.add_argument("--mode", choices=("mt", "st"), default=d.mode)
    tr.add_argument("--domains", choices=("md", "sd"), default=d.domains)
    tr.add_argument("--out", type=Path, required=True, help="best checkpoint (.pt, fp16)")
    tr.add_argument("--seed", type=int, default=d.seed)
    tr.add_argument(
        "--backbone",
        default=d.backbone,
        help="trunk source: 'random' (VGG-M), 'lite0' / 'lite0-s3' / 'lite1' / 'lite2' "
        "(ImageNet EfficientNet-Lite0 / -Lite1 / -Lite2), a TIMR checkpoint .pt, or "
        "imagenet-vgg-m.mat",
    )
    tr.add_argument("--region-scale", type=float, default=d.region_scale)
    tr.add_argument(
        "--tune-blocks",
        type=int,
        default=d.tune_blocks,
        help="fine-tune the trunk's last N blocks too (lite0: up to 6, the blocks after its "
        "stride-8 tap, 3 = stage 5; lite1, lite2: up to 8, 4 = stage 5); their weights go in the "
        "checkpoint",
    )
    tr.add_argument(
        "--trunk-lr-multiplier",
        type=float,
        default=d.trunk_lr_multiplier,
        help="the tuned blocks' learning rate, as a multiple of --lr",
    )
    tr.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a tracker parameter for validation tracking (TrackerParams); repeatable",
    )
    tr.add_argument("--visits", type=int, default=d.visits, help="domain visits (2 steps each)")
    tr.add_argument("--validate-every", type=int, default=d.validate_every)
    tr.add_argument("--patience", type=int, default=d.patience)
    held = tr.add_mutually_exclusive_group()
    held.add_argument(
        "--validation",
        type=_names,
        default=d.validation,
        help=f"held-out sequence names (default: {','.join(d.validation)}); '' for none",
    )
    held.add_argument(
        "--fold",
        default=None,
        metavar="I/K",
        help="cross-validation: hold out fold I of K of the data's videos (instead of "
        "--validation; see `timr eval --folds`)",
    )
    tr.add_argument("--validation-frames", type=int, default=d.validation_frames)
    tr.add_argument("--frames-per-domain", type=int, default=d.frames_per_domain)
    tr.add_argument("--synthetic", type=int, default=d.synthetic_domains, help="synthetic domains")
    tr.add_argument("--optimiser", choices=("sgd", "adam"), default=d.optimiser)
    tr.add_argument("--lr", type=float, default=d.lr)
    tr.add_argument(
        "--weight-average",
        type=float,
        default=d.weight_average,
        help="validate and keep an exponential moving average of the shared weights with "
        "this decay per visit (e.g. 0.998); 0 = the weights as trained",
    )
    tr.add_argument(
        "--keep",
        choices=("best", "last"),
        default="best",
        help="write the best weights by validation (default) or the last ones",
    )
    tr.add_argument("--restart", action="store_true", help="ignore OUT.state, start over")
    tr.set_defaults(func=cmd_train)


def add_soup_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    so = sub.add_parser(
        "soup",
        help="average the weights of several `timr train` runs of one config into one model",
        description="Average the shared weights (conv4-fc5, fine-tuned trunk blocks) that "
        "several training runs of one config (other seeds) kept, and export one checkpoint. "
        "Each RUN is a checkpoint written by `timr train`, with its RUN.state beside it.",
    )
    so.add_argument("runs", type=Path, nargs="+", metavar="RUN", help="a timr train checkpoint")
    so.add_argument(
        "--data",
        type=Path,
        action="append",
        required=True,
        help="the runs' dataset root (the export's activation probe); repeatable",
    )
    so.add_argument("--out", type=Path, required=True, help="the averaged checkpoint (.pt)")
    so.set_defaults(func=cmd_soup)


def _command() -> str:
    """The command line, for checkpoint metadata (empty when not run as `timr ...`)."""
    return "timr " + shlex.join(sys.argv[1:]) if sys.argv[1:2] in (["train"], ["soup"]) else ""


def cmd_soup(args: argparse.Namespace) -> int:
    from tracker_core.training.soup import soup

    try:
        out = soup(args.runs, args.data, args.out, command=_command())
    except (ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    logging.getLogger(__name__).info("wrote %s", out)
    return 0


def _fold_validation(roots: list[Path], fold: str) -> tuple[str, ...]:
    """The sequences ``--fold I/K`` holds out of the data roots."""
    from tracker_core.datasets import find_sequences
    from tracker_core.folds import held_out, parse_fold

    index, count = parse_fold(fold)
    names = [seq.name for root in roots for seq in find_sequences(root)]
    return held_out(names, index, count)


def cmd_train(args: argparse.Namespace) -> int:
    from tracker_core.training.loop import train

    try:
        validation = args.validation
        if args.fold is not None:
            validation = _fold_validation(args.data, args.fold)
        config = TrainConfig(
            mode=args.mode,
            domains=args.domains,
            seed=args.seed,
            backbone=str(args.backbone),
            visits=args.visits,
            validate_every=args.validate_every,
            patience=args.patience,
            validation=validation,
            validation_frames=args.validation_frames,
            frames_per_domain=args.frames_per_domain,
            synthetic_domains=args.synthetic,
            optimiser=args.optimiser,
            lr=args.lr,
            region_scale=args.region_scale,
            tune_blocks=args.tune_blocks,
            trunk_lr_multiplier=args.trunk_lr_multiplier,
            weight_average=args.weight_average,
        )
        tracker_params = with_overrides(
            TrackerParams(mode=args.mode, region_scale=args.region_scale), args.set
        )
        out = train(
            config,
            args.data,
            args.out,
            restart=args.restart,
            command=_command(),
            keep=args.keep,
            tracker_params=tracker_params,
        )
    except (ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    logging.getLogger(__name__).info("wrote %s", out)
    return 0
