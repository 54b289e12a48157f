"""Training strategies on one data set: ``sgd``, ``freeze`` and ``drop`` (Algorithm 2).

All three share one loop, one optimiser over all the model's parameters (SGD skips the
parameters that get no gradient, so momentum buffers of the head carry across a drop) and
one seeded shuffle, so that they differ only in what happens to the layers that stopped
learning:

- ``sgd``: nothing; every unit trains every epoch.
- ``freeze`` (AutoFreeze-style, thesis ref. [154]): the chosen leading units stop training
  (no gradients, batch norm on running statistics) but every batch still runs through them.
- ``drop``: the chosen units become the tail; it runs once over the training set into a
  feature cache (:mod:`.cache`) and from then on only the head runs, on the cache.

``freeze`` chooses its layers with the same rule as ``drop``, or replays a given schedule
(``TrainConfig.schedule``, also accepted by ``drop``): the benchmark replays the drop run's
``dropped_at``, so both stop the very same layers at the very same epochs and compute the
same function; only the cost differs.

Choices where Algorithm 2 is open:

- ``epochs`` counts the warm-up too (thesis 6.4.2: "the total number of epochs (including
  the model warm-up) is set to 60"). Decisions are taken at the end of every epoch after
  the warm-up except the last one and except an epoch that built a cache (lines 11-16 do
  not update the scores). ``dropped_at[unit] = k`` means: decided at the end of epoch
  ``k`` (1-based), absent from training from epoch ``k + 1``.
- Scores are computed from the raw mini-batch gradients (before momentum / weight decay)
  of the head's conv units over the whole epoch.
- The tail runs in eval mode (batch norm on running statistics) both when caching and when
  freezing; the full model validated at the end is the tail+head in eval mode, which is
  exactly what the cache fed the head (tested).
- ``time_s`` is the wall time of all training epochs, caching included, validation
  excluded; ``cpu_s`` the same in process CPU time, which on a shared machine depends far
  less on the other jobs (with one torch thread it is the time the run was on a core).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import torch
import torch.nn.functional as F

from tracker_core.layerdrop.blocks import (
    BlockModel,
    Split,
    count_parameters,
    forward_macs,
    set_tail_trainable,
)
from tracker_core.layerdrop.cache import BatchSource, FeatureCache, ImageSource, build_cache
from tracker_core.layerdrop.data import DataSplit, ImageData
from tracker_core.layerdrop.score import DropDecision, GradientStats, decide

Strategy = Literal["sgd", "freeze", "drop"]
STRATEGIES: tuple[Strategy, ...] = ("sgd", "freeze", "drop")


@dataclass(frozen=True, slots=True)
class TrainConfig:
    strategy: Strategy = "drop"
    epochs: int = 12  # e1 + the epochs of Algorithm 2's loop (thesis: 60 on MNIST)
    warmup: int = 2  # e1 (thesis: 5 on MNIST, 10 on CIFAR-10)
    lr: float = 0.05  # fixed, as on the thesis's MNIST runs
    momentum: float = 0.9
    weight_decay: float = 5e-4
    batch_size: int = 128  # thesis: 256 (a quarter of our 4k-8k training sets is too few steps)
    seed: int = 0
    dense_floor: int | None = None  # L0; None: the model's dense units + 1
    schedule: Mapping[str, int] | None = None  # freeze/drop: replay {unit: epoch}, no rule
    cache_dir: Path | None = None
    cache_memory_limit: int = 0  # bytes; a smaller cache stays in RAM (0: always on disk)
    eval_every: int = 0  # also validate every n epochs (not timed); 0: at the end only
    median_rule: bool = True  # False: ablation, drop whenever eq. 5.4 finds candidates

    def __post_init__(self) -> None:
        if self.strategy not in STRATEGIES:
            raise ValueError(f"strategy must be one of {STRATEGIES}, got {self.strategy!r}")
        if not 0 < self.warmup < self.epochs:
            raise ValueError(f"need 0 < warmup ({self.warmup}) < epochs ({self.epochs})")
        if self.schedule is not None and self.strategy == "sgd":
            raise ValueError("sgd takes no drop/freeze schedule")


@dataclass(frozen=True, slots=True)
class EpochLog:
    epoch: int  # 1-based
    seconds: float  # training time of the epoch, caching included (wall clock)
    cpu_seconds: float  # the same interval in this process's CPU time (less load-sensitive)
    cache_seconds: float  # of which building the feature cache
    loss: float  # mean training loss
    cut: int  # units in the tail (dropped or frozen) during this epoch
    forward_macs: int  # per sample, of the forward pass training runs through
    forward_params: int  # parameters of the modules that forward pass runs through
    trainable_params: int
    accuracy: float | None = None  # when validated (eval_every)
    decision: DropDecision | None = None  # taken at the end of this epoch


@dataclass(frozen=True, slots=True)
class TrainResult:
    strategy: Strategy
    time_s: float  # wall clock, all training epochs (caching included, validation not)
    accuracy: float  # % on the test split, full model
    epochs: int
    warmup: int
    seed: int
    dropped_at: dict[str, int]
    log: list[EpochLog] = field(default_factory=list)

    @property
    def cpu_s(self) -> float:
        return sum(e.cpu_seconds for e in self.log)

    def to_json(self) -> dict[str, Any]:
        return {**dataclasses.asdict(self), "cpu_s": self.cpu_s}


def evaluate(model: BlockModel, data: ImageData, batch_size: int = 256) -> float:
    """Top-1 accuracy (%) of the full model in eval mode."""
    modes = [(m, m.training) for m in model.modules()]
    model.eval()
    correct = 0
    with torch.no_grad():
        for start in range(0, len(data), batch_size):
            idx = torch.arange(start, min(start + batch_size, len(data)))
            correct += int((model(data.batch(idx)).argmax(1) == data.labels[idx]).sum())
    for m, mode in modes:
        m.training = mode
    return 100.0 * correct / max(len(data), 1)


def scored_layers(split: Split) -> dict[str, list[torch.Tensor]]:
    """The head's conv units and their scored weights, in order."""
    model = split.model
    return {
        model.names[i]: model.unit(i).scored_weights()
        for i in range(split.cut, len(model))
        if model.kinds[i] == "conv"
    }


def replayed_cut(model: BlockModel, schedule: Mapping[str, int], epoch: int) -> int:
    """Leading units that a ``{unit: epoch}`` schedule has taken out after ``epoch``."""
    cut = 0
    for name in model.names:
        if schedule.get(name, math.inf) <= epoch:
            cut += 1
        else:
            break
    return cut


class _Costs:
    """Forward MACs and parameter counts per cut, measured once each."""

    def __init__(self, model: BlockModel, sample: torch.Tensor) -> None:
        self.model, self.sample, self._macs = model, sample, dict[int, int]()

    def macs(self, start: int) -> int:
        if start not in self._macs:
            modes = [(m, m.training) for m in self.model.modules()]
            self.model.eval()
            with torch.no_grad():
                carry = self.model.run((self.sample,), 0, start)
            for m, mode in modes:
                m.training = mode
            self._macs[start] = forward_macs(self.model, carry, start)
        return self._macs[start]


def train(model: BlockModel, data: DataSplit, config: TrainConfig) -> TrainResult:
    """Train ``model`` in place with ``config.strategy``; returns timings and accuracy."""
    torch.manual_seed(config.seed)  # dropout masks (TIMR's fc5 / head)
    shuffle = torch.Generator().manual_seed(config.seed)
    optimiser = torch.optim.SGD(
        model.parameters(),
        lr=config.lr,
        momentum=config.momentum,
        weight_decay=config.weight_decay,
    )
    floor = config.dense_floor if config.dense_floor is not None else model.dense_floor
    costs = _Costs(model, data.train.batch(torch.arange(1)))
    images = ImageSource(data.train)
    source: BatchSource = images
    source_cut = 0  # the cut ``source`` feeds (0: images)
    cut = 0
    dropped_at: dict[str, int] = {}
    dropped_scores: list[float] = []
    log: list[EpochLog] = []
    cached_this_epoch = False
    n_all = count_parameters(model.units)
    try:
        for epoch in range(1, config.epochs + 1):
            start, cpu_start = time.perf_counter(), time.process_time()
            cache_s = 0.0
            cached_this_epoch = False
            if config.strategy == "drop" and cut > source_cut:
                t0 = time.perf_counter()
                new = _extend_cache(model, source, source_cut, cut, config)
                if isinstance(source, FeatureCache):
                    source.close()
                source, source_cut, cached_this_epoch = new, cut, True
                cache_s = time.perf_counter() - t0
            split = Split(model, cut)
            model.train()
            set_tail_trainable(split)
            deciding = config.strategy != "sgd" and epoch > config.warmup
            stats = GradientStats(scored_layers(split)) if deciding else None
            loss = _train_epoch(
                model,
                split,
                source,
                source_cut,
                data.train,
                optimiser,
                stats,
                shuffle,
                config.batch_size,
            )
            seconds = time.perf_counter() - start
            cpu_seconds = time.process_time() - cpu_start
            decision = None
            if (
                stats is not None
                and not cached_this_epoch
                and epoch < config.epochs
                and len(model) - cut > floor
                and config.schedule is None
            ):
                decision = decide(
                    list(stats.scores().values()),
                    dropped_scores if config.median_rule else [],
                )
                for name in model.names[cut : cut + decision.n_drop]:
                    dropped_at[name] = epoch
                dropped_scores.extend(decision.dropped_scores)
                cut += decision.n_drop
            if config.schedule is not None:
                new_cut = replayed_cut(model, config.schedule, epoch)
                for name in model.names[cut:new_cut]:
                    dropped_at[name] = epoch
                cut = max(cut, new_cut)
            runs_from = split.cut if config.strategy == "drop" else 0
            acc = None
            if config.eval_every and epoch % config.eval_every == 0:
                acc = evaluate(model, data.test)
            log.append(
                EpochLog(
                    epoch=epoch,
                    seconds=seconds,
                    cpu_seconds=cpu_seconds,
                    cache_seconds=cache_s,
                    loss=loss,
                    cut=split.cut,
                    forward_macs=costs.macs(runs_from),
                    forward_params=count_parameters(model.units[runs_from:]),
                    trainable_params=n_all - count_parameters(model.units[: split.cut]),
                    accuracy=acc,
                    decision=decision,
                )
            )
    finally:
        if isinstance(source, FeatureCache):
            source.close()
        for p in model.parameters():
            p.requires_grad_(True)
    return TrainResult(
        strategy=config.strategy,
        time_s=sum(e.seconds for e in log),
        accuracy=evaluate(model, data.test),
        epochs=config.epochs,
        warmup=config.warmup,
        seed=config.seed,
        dropped_at=dropped_at,
        log=log,
    )


def _extend_cache(
    model: BlockModel, source: BatchSource, source_cut: int, cut: int, config: TrainConfig
) -> FeatureCache:
    """The cache at ``cut``: units ``source_cut:cut`` (eval mode) over the current source."""
    for unit in model.units[:cut]:
        unit.eval()
    return build_cache(
        lambda carry: model.run(carry, source_cut, cut),
        source,
        chunk=max(config.batch_size, 256),
        directory=config.cache_dir,
        memory_limit=config.cache_memory_limit,
    )


def _train_epoch(
    model: BlockModel,
    split: Split,
    source: BatchSource,
    source_cut: int,
    data: ImageData,
    optimiser: torch.optim.Optimizer,
    stats: GradientStats | None,
    shuffle: torch.Generator,
    batch_size: int,
) -> float:
    """One pass over ``source`` in a seeded order; returns the mean loss."""
    order = torch.randperm(len(source), generator=shuffle)
    total, batches = 0.0, 0
    for start in range(0, len(order), batch_size):
        idx = order[start : start + batch_size]
        carry = source.get(idx)
        if split.cut > source_cut:  # freeze: frozen units still run, without autograd
            with torch.no_grad():
                carry = model.run(carry, source_cut, split.cut)
        logits = model.run(carry, split.cut)[0]
        loss = F.cross_entropy(logits, data.labels[idx])
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        if stats is not None:
            stats.update()
        optimiser.step()
        total += loss.item()
        batches += 1
    return total / max(batches, 1)
