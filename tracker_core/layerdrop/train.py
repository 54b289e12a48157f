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
  not update the scores); rule ``settled`` also skips the epochs before the last lr step
  (:meth:`TrainConfig.lr_settled`). Rules ``steady`` / ``confirmed`` drop a unit once it
  was a candidate at the end of consecutive scored epochs with the same cut and lr
  (:func:`.score.confirmations`; a drop or an lr step starts the count again).
  ``dropped_at[unit] = k`` means: decided at the end of epoch ``k`` (1-based), absent
  from training from epoch ``k + 1``.
- Scores are computed from the raw mini-batch gradients (before momentum / weight decay)
  of the head's conv units over the whole epoch.
- The tail runs in eval mode (batch norm on running statistics) both when caching and when
  freezing; the full model validated at the end is the tail+head in eval mode, which is
  exactly what the cache fed the head (tested).
- ``time_s`` is the wall time of all training epochs, caching included, validation
  excluded; ``cpu_s`` the same in process CPU time, which on a shared machine depends far
  less on the other jobs (with one torch thread it is the time the run was on a core).
- ``EpochLog.tail_seconds`` is what the tail costs in an epoch: for ``drop`` the time of
  reading the head's inputs from the cache, for ``freeze`` the time of the no-grad forward
  through the frozen units that the cache replaces (both include fetching the batch).
- ``lr_steps``: the learning rate is multiplied by ``lr_gamma`` after each listed epoch
  (the thesis's CIFAR-10 schedule: x0.1 after epoch 20; empty: fixed, as on MNIST).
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
    evaluating,
    forward_macs,
    set_tail_trainable,
)
from tracker_core.layerdrop.cache import BatchSource, FeatureCache, ImageSource, build_cache
from tracker_core.layerdrop.data import DataSplit, ImageData
from tracker_core.layerdrop.score import (
    DEFAULT_RULE,
    DropDecision,
    GradientStats,
    Rule,
    confirmations,
    decide,
)

Strategy = Literal["sgd", "freeze", "drop"]
STRATEGIES: tuple[Strategy, ...] = ("sgd", "freeze", "drop")


@dataclass(frozen=True, slots=True)
class TrainConfig:
    strategy: Strategy = "drop"
    epochs: int = 12  # e1 + the epochs of Algorithm 2's loop (thesis: 60 on MNIST)
    warmup: int = 2  # e1 (thesis: 5 on MNIST, 10 on CIFAR-10)
    lr: float = 0.05  # fixed unless lr_steps, as on the thesis's MNIST runs
    momentum: float = 0.9
    weight_decay: float = 5e-4
    batch_size: int = 128  # thesis: 256
    seed: int = 0
    dense_floor: int | None = None  # L0; None: the model's dense units + 1
    schedule: Mapping[str, int] | None = None  # freeze/drop: replay {unit: epoch}, no rule
    cache_dir: Path | None = None
    cache_memory_limit: int = 0  # bytes; a smaller cache stays in RAM (0: always on disk)
    eval_every: int = 0  # also validate every n epochs (not timed); 0: at the end only
    rule: Rule = DEFAULT_RULE  # the median rule's variant (score.RULES; "none": ablation)
    lr_steps: tuple[int, ...] = ()  # multiply lr by lr_gamma after these epochs
    lr_gamma: float = 0.1

    def __post_init__(self) -> None:
        if self.strategy not in STRATEGIES:
            raise ValueError(f"strategy must be one of {STRATEGIES}, got {self.strategy!r}")
        if not 0 < self.warmup < self.epochs:
            raise ValueError(f"need 0 < warmup ({self.warmup}) < epochs ({self.epochs})")
        if self.schedule is not None and self.strategy == "sgd":
            raise ValueError("sgd takes no drop/freeze schedule")

    def lr_at(self, epoch: int) -> float:
        """The learning rate of (1-based) ``epoch``."""
        return self.lr * self.lr_gamma ** sum(1 for s in self.lr_steps if epoch > s)

    def lr_settled(self, epoch: int) -> bool:
        """Whether (1-based) ``epoch`` trains at the final learning rate (after every step)."""
        return epoch > max(self.lr_steps, default=0)

    def decides(self, epoch: int) -> bool:
        """Whether the end of ``epoch`` may take a rule's decision (so its gradient
        statistics are needed): not for sgd, in the warm-up, or for ``settled`` before the
        last lr step. (A replayed schedule collects them too, as ``drop`` would.)"""
        if self.strategy == "sgd" or epoch <= self.warmup:
            return False
        return self.rule != "settled" or self.lr_settled(epoch)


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
    tail_seconds: float = 0.0  # drop: reading the cache; freeze: the frozen units' forward
    cache_bytes: int = 0  # the feature cache this epoch read (drop), on disk or in RAM
    lr: float = 0.0


@dataclass(frozen=True, slots=True)
class TrainResult:
    strategy: Strategy
    time_s: float  # wall clock, all training epochs (caching included, validation not)
    accuracy: float  # % on the test split, full model, after the last epoch
    epochs: int
    warmup: int
    seed: int
    dropped_at: dict[str, int]
    log: list[EpochLog] = field(default_factory=list)
    rule: Rule | None = None  # None: sgd, or a replayed schedule

    @property
    def cpu_s(self) -> float:
        return sum(e.cpu_seconds for e in self.log)

    @property
    def best_accuracy(self) -> float:
        """The best accuracy over the validated epochs (the last one included)."""
        return max([self.accuracy, *(e.accuracy for e in self.log if e.accuracy is not None)])

    def to_json(self) -> dict[str, Any]:
        return {
            **dataclasses.asdict(self),
            "cpu_s": self.cpu_s,
            "best_accuracy": self.best_accuracy,
        }


def evaluate(model: BlockModel, data: ImageData, batch_size: int = 256) -> float:
    """Top-1 accuracy (%) of the full model in eval mode."""
    correct = 0
    with evaluating(model):
        for start in range(0, len(data), batch_size):
            idx = torch.arange(start, min(start + batch_size, len(data)))
            correct += int((model(data.batch(idx)).argmax(1) == data.labels[idx]).sum())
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
            with evaluating(self.model):
                carry = self.model.run((self.sample,), 0, start)
            self._macs[start] = forward_macs(self.model, carry, start)
        return self._macs[start]


@dataclass(frozen=True, slots=True)
class _Timing:
    """One epoch's wall and CPU seconds (caching included) and its caching seconds."""

    seconds: float
    cpu_seconds: float
    cache_seconds: float


@dataclass(frozen=True, slots=True)
class _EpochCost:
    """What :func:`_train_epoch` measured besides the loss."""

    loss: float
    tail_seconds: float


def train(model: BlockModel, data: DataSplit, config: TrainConfig) -> TrainResult:
    """Train ``model`` in place with ``config.strategy``; returns timings and accuracy."""
    run = _Run(model, data, config)
    try:
        for epoch in range(1, config.epochs + 1):
            run.epoch(epoch)
    finally:
        run.close()
    return TrainResult(
        strategy=config.strategy,
        time_s=sum(e.seconds for e in run.log),
        accuracy=evaluate(model, data.test),
        epochs=config.epochs,
        warmup=config.warmup,
        seed=config.seed,
        dropped_at=run.dropped_at,
        log=run.log,
        rule=config.rule if config.strategy != "sgd" and config.schedule is None else None,
    )


class _Run:
    """The state of one training run between epochs: the cut, the source, the decisions."""

    def __init__(self, model: BlockModel, data: DataSplit, config: TrainConfig) -> None:
        torch.manual_seed(config.seed)  # dropout masks (TIMR's fc5 / head)
        self.model, self.data, self.config = model, data, config
        self.shuffle = torch.Generator().manual_seed(config.seed)
        self.optimiser = torch.optim.SGD(
            model.parameters(),
            lr=config.lr,
            momentum=config.momentum,
            weight_decay=config.weight_decay,
        )
        self.floor = config.dense_floor if config.dense_floor is not None else model.dense_floor
        self.costs = _Costs(model, data.train.batch(torch.arange(1)))
        self.source: BatchSource = ImageSource(data.train)
        self.source_cut = 0  # the cut ``source`` feeds (0: images)
        self.cut = 0
        self.dropped_at: dict[str, int] = {}
        self.dropped_scores: list[float] = []
        # candidate counts of the consecutive scored epochs with this (cut, lr), for the
        # rules that confirm a candidacy over epochs (score.confirmations)
        self.streak: list[int] = []
        self.streak_key: tuple[int, float] | None = None
        self.log: list[EpochLog] = []
        self.n_all = count_parameters(model.units)

    def epoch(self, epoch: int) -> None:
        """Train one epoch (caching first if a drop is pending), then decide and log."""
        start, cpu_start = time.perf_counter(), time.process_time()
        lr = self._set_lr(epoch)
        cache_s = self._update_cache()
        split = Split(self.model, self.cut)
        cost, stats = self._train(split, epoch)
        timing = _Timing(time.perf_counter() - start, time.process_time() - cpu_start, cache_s)
        decision = self._end_of_epoch(epoch, stats, built_cache=cache_s > 0.0)
        self.log.append(self._entry(epoch, split, lr, cost, timing, decision))

    def _set_lr(self, epoch: int) -> float:
        lr = self.config.lr_at(epoch)
        for group in self.optimiser.param_groups:
            group["lr"] = lr
        return lr

    def _train(self, split: Split, epoch: int) -> tuple[_EpochCost, GradientStats | None]:
        """The epoch's steps on the head; the gradient statistics too after the warm-up."""
        config = self.config
        self.model.train()
        set_tail_trainable(split)
        stats = GradientStats(scored_layers(split)) if config.decides(epoch) else None
        cost = _train_epoch(
            self.model,
            split,
            self.source,
            self.source_cut,
            self.data.train,
            self.optimiser,
            stats,
            self.shuffle,
            config.batch_size,
        )
        return cost, stats

    def _end_of_epoch(
        self, epoch: int, stats: GradientStats | None, built_cache: bool
    ) -> DropDecision | None:
        """Replay the given schedule, or let the rule decide (not after sgd's, a warm-up
        epoch, ``settled``'s epochs before the last lr step, or one that built a cache:
        lines 11-16 do not update the scores)."""
        if self.config.schedule is not None:
            self._replay(epoch)
            return None
        if stats is None or built_cache:
            return None
        return self._decide(epoch, stats)

    def _entry(
        self,
        epoch: int,
        split: Split,
        lr: float,
        cost: _EpochCost,
        timing: _Timing,
        decision: DropDecision | None,
    ) -> EpochLog:
        """The epoch's log line (validating first when ``eval_every`` says so, untimed)."""
        config = self.config
        runs_from = split.cut if config.strategy == "drop" else 0
        acc = None
        if config.eval_every and epoch % config.eval_every == 0:
            acc = evaluate(self.model, self.data.test)
        return EpochLog(
            epoch=epoch,
            seconds=timing.seconds,
            cpu_seconds=timing.cpu_seconds,
            cache_seconds=timing.cache_seconds,
            loss=cost.loss,
            cut=split.cut,
            forward_macs=self.costs.macs(runs_from),
            forward_params=count_parameters(self.model.units[runs_from:]),
            trainable_params=self.n_all - count_parameters(self.model.units[: split.cut]),
            accuracy=acc,
            decision=decision,
            tail_seconds=cost.tail_seconds,
            cache_bytes=self.source.nbytes if isinstance(self.source, FeatureCache) else 0,
            lr=lr,
        )

    def _update_cache(self) -> float:
        """``drop`` with a pending drop: extend the cache to the new cut; its seconds (or 0)."""
        if self.config.strategy != "drop" or self.cut <= self.source_cut:
            return 0.0
        t0 = time.perf_counter()
        new = _extend_cache(self.model, self.source, self.source_cut, self.cut, self.config)
        if isinstance(self.source, FeatureCache):
            self.source.close()
        self.source, self.source_cut = new, self.cut
        return max(time.perf_counter() - t0, 1e-9)

    def _decide(self, epoch: int, stats: GradientStats) -> DropDecision | None:
        """Lines 24-35 of Algorithm 2 at the end of ``epoch`` (not the last, above ``L0``)."""
        if epoch >= self.config.epochs or len(self.model) - self.cut <= self.floor:
            return None
        config = self.config
        key = (self.cut, config.lr_at(epoch))
        if key != self.streak_key:
            self.streak, self.streak_key = [], key
        decision = decide(
            list(stats.scores().values()),
            self.dropped_scores,
            config.rule,
            self.streak,
            confirmations(config.rule, config.lr_settled(epoch)),
        )
        self.streak.append(decision.n_candidates)
        for name in self.model.names[self.cut : self.cut + decision.n_drop]:
            self.dropped_at[name] = epoch
        self.dropped_scores.extend(decision.dropped_scores)
        self.cut += decision.n_drop
        return decision

    def _replay(self, epoch: int) -> None:
        assert self.config.schedule is not None
        new_cut = replayed_cut(self.model, self.config.schedule, epoch)
        for name in self.model.names[self.cut : new_cut]:
            self.dropped_at[name] = epoch
        self.cut = max(self.cut, new_cut)

    def close(self) -> None:
        if isinstance(self.source, FeatureCache):
            self.source.close()
        for p in self.model.parameters():
            p.requires_grad_(True)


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
) -> _EpochCost:
    """One pass over ``source`` in a seeded order; the mean loss and the tail's seconds."""
    order = torch.randperm(len(source), generator=shuffle)
    total, batches, tail_s = 0.0, 0, 0.0
    timed_tail = split.cut > 0
    for start in range(0, len(order), batch_size):
        idx = order[start : start + batch_size]
        t0 = time.perf_counter()
        carry = source.get(idx)
        if split.cut > source_cut:  # freeze: frozen units still run, without autograd
            with torch.no_grad():
                carry = model.run(carry, source_cut, split.cut)
        if timed_tail:
            tail_s += time.perf_counter() - t0
        logits = model.run(carry, split.cut)[0]
        loss = F.cross_entropy(logits, data.labels[idx])
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        if stats is not None:
            stats.update()
        optimiser.step()
        total += loss.item()
        batches += 1
    return _EpochCost(total / max(batches, 1), tail_s)
