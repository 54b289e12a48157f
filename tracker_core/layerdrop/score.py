"""Layer importance and the drop decision (thesis 5.3.1-5.3.2, eqs. 5.2-5.4).

Pure functions over score vectors plus one accumulator of per-weight gradient sums.
Where the thesis is vague we chose:

- ``P_l`` of a layer whose gradients are all zero (denominator 0) is 1: it is not learning.
- Eq. 5.3 standardises with the population standard deviation (ddof 0) over the conv
  units still in the head; when that deviation is 0 (or only one unit is left) every
  standardised score is 0, so eq. 5.4 finds no candidate and nothing is dropped.
- Eq. 5.4 is applied literally: the candidates are ``l_z..l_t`` for the first ``t`` whose
  score is positive and whose successor's is negative, even when some leading candidates
  are negative. Algorithm 2 line 30 reads ``n* > 1`` while the text says the found
  sub-sequence "includes at least one layer": we drop from one layer up.
- The median rule (``M_c >= M_d``) passes trivially before the first drop (no ``M_d``).

The median rule comes in variants (``rule``, :data:`RULES`):

- ``thesis``: literal. ``M_d`` is the median of the standardised scores the dropped layers
  had when they were dropped. Each epoch standardises over a different, smaller set of
  layers, so a first drop with a high ``P'`` (VGG's conv1: +2.3) becomes a bar that no
  later candidate set reaches, and nothing else is ever dropped.
- ``raw``: the same test on the raw scores ``P_l`` (eq. 5.2), which the thesis calls
  "comparable across the layers" and which mean the same from one epoch to the next. It is
  exactly the literal test with the dropped layers' stored scores re-standardised each
  epoch with the *current* head's mean and deviation (eq. 5.3 is affine, and the median
  commutes with it), i.e. ``M_c`` and ``M_d`` measured in the same units.
- ``lead``: ``raw``, and the candidates are only the head's leading run of *positive*
  standardised scores (stopping before the last conv unit): eq. 5.4's text says a negative
  score means "the layer is still learning", yet the literal ``n*`` drops a leading
  negative layer whenever a positive one follows (ResNet's stem at P' = -1.8).
- ``positive``: ``lead``'s candidates without any median test.
- ``settled``: ``positive``, deciding only once the learning rate has reached its final
  value (after the last ``lr_steps`` epoch; with a fixed lr it *is* ``positive``). The
  thesis measures ``P_l`` under SGD "in order to maintain a fixed learning rate" (5.4):
  eq. 5.2 calls a layer "not learning" when its gradients cancel across the epoch, which
  at a large step also happens to a layer oscillating across a valley that a smaller
  step would still descend. (The gate lives in :mod:`.train`, which knows the epoch;
  :func:`decide` treats ``settled`` as ``positive``.)
- ``steady``: between ``positive`` and ``settled``. Before the last lr step a unit is
  dropped only once it has led the positive run (eq. 5.4's "not learning" side) at the end
  of :data:`CONFIRM_EPOCHS` consecutive scored epochs at the same learning rate and with the
  same head; after the last step (and so always, at a fixed lr) it decides as ``positive``.
  ``settled`` waits for the step on every unit, ``positive`` on none; ``steady`` waits only
  for the units whose cancellation test does not hold twice in a row. The reasons: the
  median test exists "to avoid dropping them too early" (5.3.2) and we have no median
  test; eq. 5.2 over one epoch is a statistic of M = 8 iterations in the benchmark, and
  the measured ``P'`` of one unit with the same head changes sign from one epoch to
  the next (VGG-16 conv1 on Animal-MNIST, seed 0: -0.4 at epoch 11, +2.5 at 12); and
  before the last step a cancelling gradient can be an oscillation at the large step
  rather than a layer that has stopped learning (5.4's "fixed learning rate").
- ``confirmed``: ``steady``'s confirmation at every epoch, the lr fixed or not (ablation:
  does the wait help because of the lr step, or because one epoch's score is noisy?).
- ``none``: ablation, eq. 5.4 alone (drop whenever it finds candidates).

That is two choices crossed: the candidates (eq. 5.4 literal: ``thesis``, ``raw``,
``none``; the positive leading run: ``lead``, ``positive``, ``settled``, ``steady``,
``confirmed``) and the median test (on ``P'``: ``thesis``; on ``P``: ``raw``, ``lead``;
none: the others), plus how long a unit's candidacy must hold before it is dropped
(:func:`confirmations`): one epoch (``positive``), until the last lr step (``settled``),
or :data:`CONFIRM_EPOCHS` epochs before it (``steady``) or always (``confirmed``).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

Rule = Literal["thesis", "raw", "lead", "positive", "settled", "steady", "confirmed", "none"]
RULES: tuple[Rule, ...] = (
    "thesis", "raw", "lead", "positive", "settled", "steady", "confirmed", "none"
)  # fmt: skip
#: Rules whose candidates are the leading run of positive ``P'`` (:func:`n_positive_lead`).
LEADING_RUN: frozenset[Rule] = frozenset({"lead", "positive", "settled", "steady", "confirmed"})
#: Rules without a median test.
NO_MEDIAN_TEST: frozenset[Rule] = frozenset({"positive", "settled", "steady", "confirmed", "none"})
#: ``steady`` / ``confirmed``: the consecutive scored epochs a unit must lead the positive run.
CONFIRM_EPOCHS = 2
#: The rule ``timr fasttrain`` and the benchmark use unless told otherwise: picked by the
#: 3-seed benchmark (docs/results.md, "Fast training by layer dropping": the one rule with
#: a mean ΔT >= 60 % at a mean accuracy loss within 1.5 points over the 8 VGG/ResNet
#: configurations; ``positive`` until the fourth benchmark session of issue 15).
DEFAULT_RULE: Rule = "steady"


def layer_score(sum_grad: Iterable[torch.Tensor], sum_abs_grad: Iterable[torch.Tensor]) -> float:
    """Eq. 5.2: ``1 - sum_i |sum_j g_ij| / sum_i sum_j |g_ij|`` over a layer's weights.

    ``sum_grad`` / ``sum_abs_grad`` hold, per weight tensor of the layer, the sums over the
    epoch's iterations of the gradient and of its absolute value. 0 when every weight's
    gradients agree in sign across the epoch, 1 when they cancel.
    """
    num = sum(float(s.abs().sum()) for s in sum_grad)
    den = sum(float(a.sum()) for a in sum_abs_grad)
    if den <= 0.0:
        return 1.0
    return min(max(1.0 - num / den, 0.0), 1.0)


def standardise(scores: Sequence[float]) -> np.ndarray:
    """Eq. 5.3: ``(P_l - mean) / std`` over the given layers (zeros when std is 0)."""
    p = np.asarray(scores, dtype=np.float64)
    if p.size == 0:
        return p
    sigma = float(p.std())
    if sigma <= 1e-12:
        return np.zeros_like(p)
    return (p - p.mean()) / sigma


def n_candidates(std_scores: Sequence[float] | np.ndarray) -> int:
    """Eq. 5.4 as a count: ``t + 1`` for the first ``t`` with ``P'_t > 0 > P'_{t+1}``, else 0.

    Indices are relative to the head's first conv unit ``l_z``; the head's last conv unit
    can never be a candidate (it has no successor), which keeps at least one conv unit.
    """
    s = list(std_scores)
    for t in range(len(s) - 1):
        if s[t] > 0.0 and s[t + 1] < 0.0:
            return t + 1
    return 0


def n_positive_lead(std_scores: Sequence[float] | np.ndarray) -> int:
    """``lead`` candidates: the leading run of positive scores, never the last conv unit."""
    s = list(std_scores)
    n = 0
    while n < len(s) - 1 and s[n] > 0.0:
        n += 1
    return n


def confirmations(rule: Rule, lr_settled: bool) -> int:
    """How many consecutive scored epochs (same lr, same head) a unit must be a candidate
    before ``rule`` drops it, in an epoch at the final learning rate or not (``settled``'s
    wait for the final lr is not a count: :meth:`.train.TrainConfig.decides`)."""
    if rule == "confirmed" or (rule == "steady" and not lr_settled):
        return CONFIRM_EPOCHS
    return 1


def n_confirmed(n_now: int, earlier: Sequence[int], need: int) -> int:
    """The leading units that were candidates in this epoch and the ``need - 1`` before it.

    ``earlier``: the candidate counts (:attr:`DropDecision.n_candidates`) of the earlier
    consecutive scored epochs with the same head and learning rate, oldest first. The
    candidates are a prefix of the head, so a unit has held for ``need`` epochs exactly
    when it is within the smallest of the last ``need`` counts; fewer epochs than ``need``
    scored: 0.
    """
    if need <= 1:
        return n_now
    if len(earlier) < need - 1:
        return 0
    return min(n_now, *earlier[len(earlier) - (need - 1) :])


def median_rule(candidate_scores: Sequence[float], dropped_scores: Sequence[float]) -> bool:
    """``M_c >= M_d``: candidates' median against the already dropped layers' median.

    ``dropped_scores`` are the scores (standardised or raw, by rule) each dropped layer had
    when it was dropped. No candidates: False. Nothing dropped yet: True.
    """
    if len(candidate_scores) == 0:
        return False
    if len(dropped_scores) == 0:
        return True
    return float(np.median(candidate_scores)) >= float(np.median(dropped_scores))


@dataclass(frozen=True, slots=True)
class DropDecision:
    """What eq. 5.4 and the median rule said at the end of one epoch."""

    scores: tuple[float, ...]  # P_l of the head's conv units, in order
    standardised: tuple[float, ...]  # P'_l (eq. 5.3)
    n_drop: int  # how many leading head conv units to drop (0: none)
    median_candidates: float | None  # M_c, in the rule's units (P' or raw P)
    median_dropped: float | None  # M_d, likewise
    rule: Rule = "thesis"
    n_candidates: int = 0  # before the median test

    @property
    def dropped_scores(self) -> tuple[float, ...]:
        """What the rule keeps of the units this decision drops (its later M_d input)."""
        values = self.standardised if self.rule == "thesis" else self.scores
        return values[: self.n_drop]


def decide(
    scores: Sequence[float],
    dropped_scores: Sequence[float],
    rule: Rule = "thesis",
    earlier: Sequence[int] = (),
    need: int = 1,
) -> DropDecision:
    """Algorithm 2 lines 25-30 for one epoch: standardise, find ``n*``, apply the median rule.

    ``dropped_scores``: the concatenated :attr:`DropDecision.dropped_scores` of the earlier
    decisions taken with the same ``rule``. ``earlier`` and ``need``: drop only the
    candidates that held for ``need`` consecutive scored epochs (:func:`n_confirmed`;
    ``need`` from :func:`confirmations`).
    """
    if rule not in RULES:
        raise ValueError(f"rule must be one of {RULES}, got {rule!r}")
    std = standardise(scores)
    n = n_positive_lead(std) if rule in LEADING_RUN else n_candidates(std)
    values = std if rule in ("thesis", "none") else np.asarray(scores, dtype=np.float64)
    cand = [float(v) for v in values[:n]]
    against = [] if rule in NO_MEDIAN_TEST else list(dropped_scores)
    m_c = float(np.median(cand)) if cand else None
    m_d = float(np.median(against)) if against else None
    n_drop = n_confirmed(n, earlier, need) if median_rule(cand, against) else 0
    return DropDecision(
        scores=tuple(float(v) for v in scores),
        standardised=tuple(float(v) for v in std),
        n_drop=n_drop,
        median_candidates=m_c,
        median_dropped=m_d,
        rule=rule,
        n_candidates=n,
    )


class GradientStats:
    """Per-weight sums of ``g`` and ``|g|`` over the iterations of one epoch, per layer.

    ``layers`` maps a layer name to its weight tensors (the parameters whose ``.grad`` is
    read after each backward pass). Sums live in buffers the size and dtype
    of the weights: one extra pass over the weights per iteration.
    """

    def __init__(self, layers: dict[str, list[torch.Tensor]]) -> None:
        self.layers = layers
        self._sum = {n: [torch.zeros_like(p) for p in ps] for n, ps in layers.items()}
        self._abs = {n: [torch.zeros_like(p) for p in ps] for n, ps in layers.items()}
        self.iterations = 0

    @torch.no_grad()
    def update(self) -> None:
        """Add the current ``.grad`` of every tracked weight (call after ``backward``)."""
        for name, params in self.layers.items():
            for p, s, a in zip(params, self._sum[name], self._abs[name], strict=True):
                if p.grad is not None:
                    s.add_(p.grad)
                    a.add_(p.grad.abs())
        self.iterations += 1

    def score(self, name: str) -> float:
        return layer_score(self._sum[name], self._abs[name])

    def scores(self) -> dict[str, float]:
        return {name: self.score(name) for name in self.layers}
