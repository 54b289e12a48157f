"""``train(config, roots, out)``: multi- or single-domain offline training of conv4-fc5.

What trains. conv1-conv3 stay frozen at their initialisation (the calibrated random
backbone, a TIMR checkpoint's, or VGG-M's): NOTES-cpu measured that training them from
scratch on 17 short domains over-fits and hurt tracking, and freezing them lets every
frame be cached once as a conv3 map (tracker_core.training.domains), which makes a
training visit a few milliseconds instead of ~1 s of crops. conv4, fc5 and the heads
(fc6-fc9: one set per domain in MD, one shared set in SD) train, as the thesis'
Algorithm: each visit runs one Transformation-Net step and then one Confidence-Net step
on one domain, each loss touching only its own head (the other is untouched: SGD skips
parameters without gradient). ``tune_blocks`` makes the ImageNet trunk's last blocks train
too, from its weights, at ``trunk_lr_multiplier`` x the lr: the cache then keeps their
input, and each step runs them (``maps_of``).

Validation measures what matters: the tracker (its online adaptation included) runs on
held-out *training* sequences and the mean AUC of their first frames is the score. The
untrained network is validated first, so "best" can be "no offline training"; the best
checkpoint is kept, and training stops after ``patience`` validations without a gain.
With ``weight_average``, validation and the checkpoint see an exponential moving average
of the shared weights instead of the last ones (it never feeds back into the steps).

Feature scale. Online learning rates were tuned for the random conv4-fc5; a trained fc5
whose activations grow many-fold would make them diverge (NOTES-cpu). Every exported
network therefore has conv4 and fc5 rescaled (weights and biases, which ReLU commutes
with) so their RMS activation on a fixed probe set equals the untrained network's.

Resuming. The full state (weights, optimiser, both generators, history, best so far) is
written atomically next to ``out`` after every validation; a second run with the same
config continues from it (domain caches are rebuilt deterministically from the seed).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F

from tracker_core import __version__
from tracker_core.backbones import BACKBONES, LiteBackbone
from tracker_core.boxes import Box
from tracker_core.datasets import Sequence, find_sequences
from tracker_core.metrics import score_sequence
from tracker_core.models import random_checkpoint
from tracker_core.network import (
    Checkpoint,
    ModelConfig,
    TIMRNet,
    build_network,
    calibrate_backbone,
    load_checkpoint,
    save_checkpoint,
    to_input,
)
from tracker_core.params import TrackerParams
from tracker_core.runner import boxes_xywh, track_sequence
from tracker_core.tracker import TIMRTracker
from tracker_core.training.config import TrainConfig
from tracker_core.training.domains import (
    Batch,
    Domain,
    Draw,
    MapsOf,
    build_domain,
    cached_maps,
    draw_samples,
    maps_through,
    synthetic_sequences,
    texture_crops,
)

log = logging.getLogger(__name__)

STATE_FORMAT = "timr-train-state"
_HEAD_PREFIXES = ("transform_heads.", "confidence_heads.")


def state_path(out: Path) -> Path:
    return out.with_name(out.name + ".state")


@dataclass
class Split:
    train: list[Sequence]
    validation: list[Sequence]


def split_sequences(roots: list[Path], validation: tuple[str, ...]) -> Split:
    """Training and held-out validation sequences of the data roots, by name."""
    seqs: list[Sequence] = []
    for root in roots:
        root = Path(root)
        if root.resolve().name == "eval":
            raise ValueError(f"{root}: refusing to train on an evaluation set")
        found = find_sequences(root)
        if not found:
            raise ValueError(f"{root}: no sequences found")
        seqs.extend(found)
    names = {s.name for s in seqs}
    missing = [v for v in validation if v not in names]
    if missing:
        raise ValueError(f"validation sequences not in the data: {', '.join(missing)}")
    val = [s for s in seqs if s.name in validation]
    train = [s for s in seqs if s.name not in validation]
    if not train:
        raise ValueError("no training sequences left after holding out the validation ones")
    return Split(train, val)


# --------------------------------------------------------------------------- domains


def _cache_key(config: TrainConfig, split: Split, roots: list[Path]) -> str:
    """What the cached conv3 maps depend on (not the mode, heads or optimiser)."""
    key = {
        "code": __version__,
        "backbone": config.backbone,
        "roots": sorted(str(Path(r).resolve()) for r in roots),
        "train": sorted(s.name for s in split.train),
        "frames": config.frames_per_domain,
        "margin": config.margin_cells,
        "region_scale": config.region_scale,
        "synthetic": (config.synthetic_domains, config.synthetic_frames, config.seed),
    }
    if config.tune_blocks:  # the tail's input is cached instead of its output
        key["tune_blocks"] = config.tune_blocks
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]


def cached_domains(
    config: TrainConfig, split: Split, net: TIMRNet, roots: list[Path], cache_dir: Path
) -> list[Domain]:
    """The training domains, from ``cache_dir`` when an identical run already built them.

    Building them is most of a short run's time (one backbone pass per cached frame), and
    MD/SD/ST runs over the same data share them.
    """
    path = cache_dir / f"domains-{_cache_key(config, split, roots)}.pt"
    if path.exists():
        try:
            domains = torch.load(path, map_location="cpu", weights_only=False)
            log.info("loaded the cached conv3 maps from %s", path)
            return list(domains)
        except Exception as exc:  # a cut write: rebuild it
            log.warning("ignoring an unreadable cache %s (%s)", path, exc)
    sequences = list(split.train)
    if config.synthetic_domains:
        textures = texture_crops(split.train, 24, np.random.default_rng(config.seed + 1))
        sequences += synthetic_sequences(
            config.synthetic_domains, config.synthetic_frames, textures, config.seed
        )
    domains = []
    for k, seq in enumerate(sequences):
        domains.append(
            build_domain(
                seq,
                net.backbone,
                config.frames_per_domain,
                config.margin_cells,
                region_scale=config.region_scale,
            )
        )
        log.info("cached %s (%d/%d)", seq.name, k + 1, len(sequences))
    cache_dir.mkdir(parents=True, exist_ok=True)
    # a name of this process's own: two trainings sharing the cache (MT and ST side by side)
    # each write the same maps, and the second rename must not find its file taken
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    torch.save(domains, tmp)
    tmp.replace(path)
    return domains


# --------------------------------------------------------------------------- networks


def initial_shared_state(config: TrainConfig) -> dict[str, torch.Tensor]:
    """conv1-fc5 from the configured backbone source (read, and for VGG-M calibrated, once)."""
    source = config.backbone
    if source == "random":
        ckpt = random_checkpoint()
    elif source in BACKBONES:
        ckpt = random_checkpoint(backbone=source)
    elif source.endswith(".mat"):
        from tracker_core.models import calibration_crops
        from tracker_core.training.matconvnet import load_vgg_m

        ckpt = random_checkpoint()  # conv4-fc5 stay the seeded random ones
        net = build_network(ckpt, config.mode)
        load_vgg_m(net.vgg_backbone, source)
        # Unit-variance conv outputs, as the random backbone: online lrs then transfer.
        calibrate_backbone(net.vgg_backbone, to_input(calibration_crops()))
        ckpt = Checkpoint(net.config, net.state_dict(), {"kind": "vgg-m", "path": source})
    else:
        ckpt = load_checkpoint(source)
    return {k: v for k, v in ckpt.state_dict.items() if not k.startswith(_HEAD_PREFIXES)}


def backbone_name(config: TrainConfig) -> str:
    """The trunk the trained network runs on (what its checkpoint's ModelConfig names)."""
    source = config.backbone
    if source in BACKBONES:
        return source
    if source == "random" or source.endswith(".mat"):
        return "vggm"
    return load_checkpoint(source).config.backbone


def _model_config(config: TrainConfig, n_heads: int = 1) -> ModelConfig:
    return ModelConfig(
        mode=config.mode,
        n_domains=n_heads,
        backbone=backbone_name(config),
        tuned_blocks=config.tune_blocks,
    )


def initial_network(config: TrainConfig, n_heads: int, shared: dict[str, torch.Tensor]) -> TIMRNet:
    """``shared`` conv1-fc5, fresh heads for ``n_heads`` domains, conv1-3 frozen (but the
    trunk's last ``tune_blocks`` blocks, which train)."""
    net = TIMRNet(_model_config(config, n_heads))
    _, unexpected = net.load_state_dict(shared, strict=False)
    if unexpected:
        raise ValueError(
            f"the backbone checkpoint has fine-tuned trunk blocks ({unexpected[0]} ...) that "
            f"--tune-blocks {config.tune_blocks} would drop: pass at least as many"
        )
    net.reset_heads(torch.Generator().manual_seed(config.seed))
    for p in net.backbone.parameters():
        p.requires_grad_(False)
    if config.tune_blocks:
        assert isinstance(net.backbone, LiteBackbone)  # ModelConfig checked the backbone
        net.backbone.make_tail_trainable()
    return net


def maps_of(net: TIMRNet) -> MapsOf:
    """How ``net`` reads a cached frame: the cached maps, or through its fine-tuned tail."""
    if net.config.tuned_blocks:
        assert isinstance(net.backbone, LiteBackbone)
        return maps_through(net.backbone)
    return cached_maps


def shared_state(net: TIMRNet) -> dict[str, torch.Tensor]:
    return {
        k: v.detach().clone()
        for k, v in net.state_dict().items()
        if not k.startswith(_HEAD_PREFIXES)
    }


def shared_state_of(saved: dict[str, Any], config: TrainConfig) -> dict[str, torch.Tensor]:
    """The last shared weights in a saved training state (``config``'s moving average when
    it keeps one): what ``keep="last"`` exported."""
    if config.weight_average:
        return saved["average"]
    return {k: v for k, v in saved["net"].items() if not k.startswith(_HEAD_PREFIXES)}


def fold_average(average: dict[str, torch.Tensor], net: TIMRNet, decay: float, visit: int) -> None:
    """One step of the shared weights' moving average, in place: ``decay`` per visit,
    warmed up as TensorFlow's ExponentialMovingAverage (min(decay, (1 + t) / (10 + t))), so
    the first visits do not pin it to the initial weights."""
    d = min(decay, (1 + visit) / (10 + visit))
    with torch.no_grad():
        for key, value in net.state_dict().items():
            if key in average and value.is_floating_point():
                average[key].lerp_(value, 1.0 - d)


def activation_rms(net: TIMRNet, probe: list[Draw]) -> tuple[float, float]:
    """RMS of conv4 and fc5 activations (eval mode) on the ``probe`` samples' features (as
    ``net`` reads them: through its own tail when it has one)."""
    with torch.no_grad():
        features = torch.cat([d.read(maps_of(net)).confidence_features for d in probe])
        x4 = F.relu(net.conv4(features.flatten(1)))
        x5 = F.relu(net.fc5(x4))
    return float(x4.pow(2).mean().sqrt()), float(x5.pow(2).mean().sqrt())


def export_network(
    config: TrainConfig,
    state: dict[str, torch.Tensor],
    probe: list[Draw],
    ref: tuple[float, float],
) -> TIMRNet:
    """A one-domain tracking network from ``state``, conv4/fc5 rescaled to ``ref`` RMS."""
    net = TIMRNet(_model_config(config))
    net.load_state_dict(state, strict=False)
    net.eval()
    with torch.no_grad():
        for layer, target, which in ((net.conv4, ref[0], 0), (net.fc5, ref[1], 1)):
            rms = activation_rms(net, probe)[which]
            if rms > 1e-8:
                layer.weight.mul_(target / rms)
                layer.bias.mul_(target / rms)
    return net


# --------------------------------------------------------------------------- validation


def validate(
    net: TIMRNet,
    sequences: list[Sequence],
    config: TrainConfig,
    params: TrackerParams | None = None,
) -> dict[str, float]:
    """Tracking AUC of each validation sequence's first ``validation_frames`` frames, with
    the online tracker at ``params`` (default: the tracker's defaults)."""
    scores = {}
    state = net.state_dict()
    for seq in sequences:
        tracker_net = build_network(Checkpoint(net.config, state), config.mode)
        run_params = dataclasses.replace(params or TrackerParams(), mode=config.mode)
        tracker = TIMRTracker(tracker_net, run_params, config.seed)
        box = Box.from_xywh(*seq.groundtruth[0])
        frames = list(track_sequence(tracker, seq, box, 0, config.validation_frames))
        gt = seq.groundtruth[: len(frames)]
        scores[seq.name] = score_sequence(boxes_xywh(frames), gt).auc
    return scores


# --------------------------------------------------------------------------- training


def _optimiser(net: TIMRNet, config: TrainConfig) -> torch.optim.Optimizer:
    heads = [p for h in [*net.transform_heads, *net.confidence_heads] for p in h.parameters()]
    body = [*net.conv4.parameters(), *net.fc5.parameters()]
    groups = [
        {"params": body, "lr": config.lr},
        {"params": heads, "lr": config.lr * config.head_lr_multiplier},
    ]
    tail = [p for p in net.backbone.parameters() if p.requires_grad]
    if tail:  # the fine-tuned trunk blocks (MDNet fine-tunes its conv layers at lr / 10)
        groups.append({"params": tail, "lr": config.lr * config.trunk_lr_multiplier})
    if config.optimiser == "adam":
        return torch.optim.Adam(groups, lr=config.lr, weight_decay=config.weight_decay)
    return torch.optim.SGD(
        groups, lr=config.lr, momentum=config.momentum, weight_decay=config.weight_decay
    )


def _step(
    net: TIMRNet,
    opt: torch.optim.Optimizer,
    logits: torch.Tensor,
    target: torch.Tensor,
    clip: float,
) -> tuple[float, float]:
    """One optimiser step on a cross-entropy loss; -> (loss, accuracy)."""
    loss = F.cross_entropy(logits, target)
    opt.zero_grad(set_to_none=True)  # the untouched head keeps grad None: SGD skips it
    loss.backward()
    params = [p for g in opt.param_groups for p in g["params"] if p.grad is not None]
    torch.nn.utils.clip_grad_norm_(params, clip)
    opt.step()
    return float(loss.detach()), float((logits.argmax(-1) == target).float().mean())


def train_visit(
    net: TIMRNet,
    opt: torch.optim.Optimizer,
    batch: Batch | Callable[[], Batch],
    head: int,
    clip: float,
) -> tuple[float, float, float, float]:
    """A Transformation-Net step, then a Confidence-Net step, on one domain's head.

    ``batch``: the visit's features, or how to read them before each step (a fine-tuned
    tail: the first step changes its weights). -> (transformation loss, accuracy,
    confidence loss, accuracy)."""
    net.train()
    first = batch() if callable(batch) else batch
    trans, _ = net(first.transform_features, head)
    t_loss, t_acc = _step(
        net, opt, trans.reshape(-1, trans.shape[-1]), first.transform_labels.reshape(-1), clip
    )
    second = batch() if callable(batch) else batch
    _, conf = net(second.confidence_features, head)
    c_loss, c_acc = _step(net, opt, conf, second.confidence_labels, clip)
    return t_loss, t_acc, c_loss, c_acc


def _probe(domains: list[Domain], config: TrainConfig) -> list[Draw]:
    """Fixed samples (one frame's positives and negatives per domain) for activation_rms."""
    rng = np.random.default_rng(config.seed + 17)
    return [draw_samples(d, rng, config.mode, 1, 8, 24) for d in domains]


def _config_dict(config: TrainConfig) -> dict[str, Any]:
    return dataclasses.asdict(config)


@dataclass(frozen=True)
class Basis:
    """What a config's training and its exports share: the split, the initial shared
    weights, the cached domains, and the probe whose activation scale (``ref``, the
    untrained network's) every exported network is rescaled to."""

    split: Split
    shared: dict[str, torch.Tensor]
    domains: list[Domain]
    probe: list[Draw]
    ref: tuple[float, float]


def prepare(config: TrainConfig, roots: list[Path], cache_dir: Path) -> Basis:
    """Split ``roots``, read the initial weights, build (or load) the domain caches."""
    split = split_sequences([Path(r) for r in roots], config.validation)
    shared = initial_shared_state(config)
    untrained = initial_network(config, 1, shared)
    log.info(
        "caching conv3 maps: %d training sequences, %d synthetic; validation: %s",
        len(split.train),
        config.synthetic_domains,
        ", ".join(s.name for s in split.validation) or "none",
    )
    domains = cached_domains(config, split, untrained, roots, cache_dir)
    log.info(
        "cached %d domains, %d frames, %.0f MB",
        len(domains),
        sum(len(d.frames) for d in domains),
        sum(d.nbytes for d in domains) / 1e6,
    )
    probe = _probe(domains, config)
    return Basis(split, shared, domains, probe, activation_rms(untrained, probe))


# How long to train and how often to validate may change between a run and its resumption
# (e.g. a longer budget); everything else must match the saved state.
SCHEDULE_FIELDS = ("visits", "validate_every", "patience")


def _same_run(saved: dict[str, Any], config: TrainConfig) -> bool:
    now = _config_dict(config)
    saved = {**_config_dict(TrainConfig()), **saved}  # a field added later: its default ran
    return {k: v for k, v in saved.items() if k not in SCHEDULE_FIELDS} == {
        k: v for k, v in now.items() if k not in SCHEDULE_FIELDS
    }


def train(
    config: TrainConfig,
    roots: list[Path],
    out: Path,
    *,
    restart: bool = False,
    command: str = "",
    tracker_params: TrackerParams | None = None,
    keep: Literal["best", "last"] = "best",
) -> Path:
    """Train, validate, keep the best; -> ``out``, the best checkpoint (fp16 weights).

    ``tracker_params``: the online tracker that validation runs (default: the defaults,
    which is what the checkpoint will be used with). ``keep="last"`` writes the last
    weights instead of the best (equal-budget comparisons); the state keeps both."""
    t_start = time.perf_counter()
    out = Path(out)
    basis = prepare(config, roots, out.parent / ".timr-cache")
    split, domains, probe, ref = basis.split, basis.domains, basis.probe, basis.ref
    rng = np.random.default_rng(config.seed)
    n_heads = len(domains) if config.domains == "md" else 1
    net = initial_network(config, n_heads, basis.shared)
    opt = _optimiser(net, config)
    read = maps_of(net)
    torch_rng = torch.Generator().manual_seed(config.seed)
    net.dropout_generator = torch_rng

    history: list[dict[str, Any]] = []
    best: dict[str, Any] = {"auc": -1.0, "visit": -1, "state": shared_state(net)}
    average = shared_state(net) if config.weight_average else None
    visit, bad = 0, 0
    order: list[int] = []  # domains left in this cycle (popped from the end)
    elapsed_before = 0.0
    sp = state_path(out)
    if sp.exists() and not restart:
        saved = torch.load(sp, map_location="cpu", weights_only=False)
        if saved.get("format") != STATE_FORMAT or not _same_run(saved.get("config", {}), config):
            raise ValueError(f"{sp} holds a run with another config; pass --restart to start over")
        net.load_state_dict(saved["net"])
        opt.load_state_dict(saved["optimiser"])
        rng.bit_generator.state = saved["rng"]
        torch_rng.set_state(saved["torch_rng"])
        history, best, visit, bad = saved["history"], saved["best"], saved["visit"], saved["bad"]
        order[:] = saved["order"]
        if average is not None:
            average = saved["average"]
        elapsed_before = saved["elapsed"]
        log.info("resumed from %s at visit %d (best AUC %.3f)", sp, visit, best["auc"])

    def save_state() -> None:
        payload = {
            "format": STATE_FORMAT,
            "config": _config_dict(config),
            "net": net.state_dict(),
            "optimiser": opt.state_dict(),
            "rng": rng.bit_generator.state,
            "torch_rng": torch_rng.get_state(),
            "history": history,
            "best": best,
            "visit": visit,
            "bad": bad,
            "order": list(order),
            "average": average,
            "elapsed": elapsed_before + time.perf_counter() - t_start,
        }
        sp.parent.mkdir(parents=True, exist_ok=True)
        tmp = sp.with_name(sp.name + ".tmp")
        torch.save(payload, tmp)
        tmp.replace(sp)

    def current() -> dict[str, torch.Tensor]:
        """The shared weights that validation sees and the checkpoint would keep."""
        if average is None:
            return shared_state(net)
        return {k: v.clone() for k, v in average.items()}

    def write_best(last: bool = False) -> None:
        state = current() if last else best["state"]
        final = export_network(config, state, probe, ref)
        meta = {
            "kind": "offline-trained",
            "kept": f"last (visit {visit})" if last else "best by validation",
            "train_config": _config_dict(config),
            "command": command,
            "code_version": __version__,
            "data": sorted(d.name for d in domains),
            "validation_sequences": [s.name for s in split.validation],
            "validation_tracker_params": dataclasses.asdict(tracker_params or TrackerParams()),
            "best_visit": best["visit"],
            "best_validation_auc": best["auc"],
            "history": history,
            "train_seconds": round(elapsed_before + time.perf_counter() - t_start, 1),
        }
        save_checkpoint(out, final, meta, half=True)

    def run_validation() -> bool:
        """Validate at ``visit``; True when training should stop."""
        nonlocal bad
        state = current()
        scores = validate(
            export_network(config, state, probe, ref), split.validation, config, tracker_params
        )
        auc = float(np.mean(list(scores.values()))) if scores else 0.0
        history.append({"visit": visit, "auc": auc, "per_sequence": scores, **running()})
        improved = auc > best["auc"]
        if improved:
            best.update(auc=auc, visit=visit, state=state)
            bad = 0
        else:
            bad += 1
        log.info(
            "visit %d: validation AUC %.3f (%s)%s",
            visit,
            auc,
            ", ".join(f"{k} {v:.3f}" for k, v in scores.items()),
            " best" if improved else f", no gain x{bad}",
        )
        write_best()
        save_state()
        return bad >= config.patience

    window: dict[str, list[float]] = {"t_loss": [], "t_acc": [], "c_loss": [], "c_acc": []}

    def running() -> dict[str, float]:
        return {k: float(np.mean(v)) for k, v in window.items() if v}

    if visit == 0 and not history and split.validation and run_validation():
        visit = config.visits
    while visit < config.visits:
        if not order:
            order = [int(i) for i in rng.permutation(len(domains))]
        d = int(order.pop())
        head = d if config.domains == "md" else 0
        draw = draw_samples(
            domains[d],
            rng,
            config.mode,
            config.frames_per_visit,
            config.positives,
            config.negatives,
        )
        batch = functools.partial(draw.read, read) if config.tune_blocks else draw.read()
        losses = train_visit(net, opt, batch, head, config.grad_clip)
        if average is not None:
            fold_average(average, net, config.weight_average, visit)
        for key, value in zip(window, losses, strict=True):
            window[key].append(value)
        visit += 1
        if visit % 100 == 0:
            log.info(
                "visit %d: transformation loss %.3f acc %.3f, confidence loss %.3f acc %.3f",
                visit,
                *(running()[k] for k in ("t_loss", "t_acc", "c_loss", "c_acc")),
            )
        if visit % config.validate_every == 0 or visit == config.visits:
            stop = run_validation() if split.validation else False
            for v in window.values():
                v.clear()
            if stop:
                log.info("no gain for %d validations: stopping", config.patience)
                break
    if not split.validation:
        best.update(state=current(), visit=visit)
    if keep == "best" and best["visit"] == 0 and visit > 0:
        log.warning(
            "no validation beat the untrained network (AUC %.3f): the checkpoint is untrained. "
            "The short validation is noisy (docs/results.md, issue 12 rounds 12-13): consider "
            "--keep last with a fixed --visits, or another --seed",
            best["auc"],
        )
    write_best(last=keep == "last")
    save_state()
    return out
