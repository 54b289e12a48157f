"""Paired comparison of two evaluations (``timr compare``): is B ahead of A, or is it noise?

Two ``timr eval`` summaries of the same sequences and seeds pair up unit by unit (one
sequence, one seed). A single tracking run swings by up to 0.3 AUC on one sequence between
seeds (a target held or lost), so a mean difference of 0.01 over 18 sequences can be one
such flip. The comparison reports, beside the means:

- the difference per seed, and on how many seeds B is ahead;
- a 95 % bootstrap interval of the mean difference, resampling sequences and, within
  each, seeds (both are draws: other sequences and other seeds would give other numbers);
- the *flips*: units where B is ahead or behind by at least ``flip`` AUC, which is where
  a small mean difference usually comes from.

A side with one run per sequence (a deterministic tracker: CSRT, KCF) pairs that run with
every seed of the other side.

Pure functions over the summaries' dicts; the CLI reads the files.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

#: AUC change of one unit that counts as a flip (a target held on one side, lost on the other)
FLIP_AUC = 0.2


class CompareError(ValueError):
    """The two summaries cannot be paired."""


@dataclass(frozen=True, slots=True)
class PairedMean:
    """A's and B's mean AUC over the paired runs of one sequence (``key`` its name: the mean
    over its seeds) or of one seed (``key`` the seed: the mean over the sequences)."""

    key: str | int
    a: float
    b: float

    @property
    def diff(self) -> float:
        return self.b - self.a


@dataclass(frozen=True, slots=True)
class Comparison:
    tracker_a: str
    tracker_b: str
    sequences: tuple[PairedMean, ...]
    seeds: tuple[PairedMean, ...]
    ci: tuple[float, float]  # 95 % bootstrap interval of the mean difference (B - A)
    gains: int  # units where B is ahead by >= flip
    losses: int  # units where B is behind by >= flip
    flip: float
    unpaired: int  # units in only one of the two summaries (left out)
    repeated: str | None = None  # "A" or "B": the side whose single runs pair with every seed

    @property
    def mean_a(self) -> float:
        return float(np.mean([s.a for s in self.seeds]))

    @property
    def mean_b(self) -> float:
        return float(np.mean([s.b for s in self.seeds]))

    @property
    def diff(self) -> float:
        return self.mean_b - self.mean_a

    @property
    def seeds_ahead(self) -> int:
        return sum(s.diff > 0 for s in self.seeds)

    @property
    def verdict(self) -> str:
        lo, hi = self.ci
        if lo > 0:
            return "B ahead (the interval excludes 0)"
        if hi < 0:
            return "B behind (the interval excludes 0)"
        return "no difference shown (the interval includes 0)"


def _units(
    summary: dict[str, Any], tracker: str | None, label: str
) -> tuple[str, dict[tuple[str, int], float]]:
    """The tracker's name and its AUC per (sequence, seed)."""
    trackers = summary.get("trackers") if isinstance(summary, dict) else None
    if not isinstance(trackers, dict) or not trackers:
        raise CompareError(f"{label}: not a `timr eval` summary (no trackers)")
    if tracker is None:
        if len(trackers) != 1:
            raise CompareError(
                f"{label} holds {len(trackers)} trackers ({', '.join(sorted(trackers))}): "
                "name one with --tracker"
            )
        tracker = next(iter(trackers))
    if tracker not in trackers:
        raise CompareError(f"{label} has no tracker {tracker!r} ({', '.join(sorted(trackers))})")
    try:
        units = {
            (name, int(run["seed"])): float(run["auc"])
            for name, seq in trackers[tracker]["sequences"].items()
            for run in seq["seeds"]
        }
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise CompareError(f"{label}: {tracker}'s results are malformed ({exc!r})") from None
    return tracker, units


def compare(
    a: dict[str, Any],
    b: dict[str, Any],
    tracker_a: str | None = None,
    tracker_b: str | None = None,
    seeds: tuple[int, ...] | None = None,
    flip: float = FLIP_AUC,
    resamples: int = 4000,
    rng_seed: int = 0,
) -> Comparison:
    """Pair ``a`` and ``b`` (summary.json dicts) on the units both hold (optionally only
    ``seeds``); every sequence must have the same seeds in both, or it is an error."""
    name_a, units_a = _units(a, tracker_a, "A")
    name_b, units_b = _units(b, tracker_b, "B")
    repeated = None
    if _single(units_a) and not _single(units_b):
        units_a, repeated = _repeat(units_a, units_b), "A"
    elif _single(units_b) and not _single(units_a):
        units_b, repeated = _repeat(units_b, units_a), "B"
    if seeds is not None:
        units_a = {k: v for k, v in units_a.items() if k[1] in seeds}
        units_b = {k: v for k, v in units_b.items() if k[1] in seeds}
    keys = units_a.keys() & units_b.keys()
    if not keys:
        raise CompareError("A and B share no (sequence, seed) run")
    names = sorted({k[0] for k in keys})
    used = sorted({k[1] for k in keys})
    missing = [(n, s) for n in names for s in used if (n, s) not in keys]
    if missing:
        n, s = missing[0]
        raise CompareError(
            f"{len(missing)} paired runs missing, e.g. {n} seed {s}: give --seeds "
            "the seeds both summaries ran on every sequence"
        )
    grid_a = np.array([[units_a[(n, s)] for s in used] for n in names])  # (sequences, seeds)
    grid_b = np.array([[units_b[(n, s)] for s in used] for n in names])
    d = grid_b - grid_a
    rng = np.random.default_rng(rng_seed)
    rows = rng.integers(0, len(names), (resamples, len(names)))
    cols = rng.integers(0, len(used), (resamples, len(names), len(used)))
    draws = d[rows[:, :, None], cols].mean(axis=(1, 2))
    lo, hi = np.percentile(draws, [2.5, 97.5])
    return Comparison(
        tracker_a=name_a,
        tracker_b=name_b,
        sequences=tuple(
            PairedMean(n, float(grid_a[i].mean()), float(grid_b[i].mean()))
            for i, n in enumerate(names)
        ),
        seeds=tuple(
            PairedMean(s, float(grid_a[:, j].mean()), float(grid_b[:, j].mean()))
            for j, s in enumerate(used)
        ),
        ci=(float(lo), float(hi)),
        gains=int((d >= flip).sum()),
        losses=int((d <= -flip).sum()),
        flip=flip,
        unpaired=len(units_a.keys() ^ units_b.keys()),
        repeated=repeated,
    )


def _single(units: dict[tuple[str, int], float]) -> bool:
    """One run per sequence."""
    names = [n for n, _ in units]
    return len(names) == len(set(names))


def _repeat(
    single: dict[tuple[str, int], float], other: dict[tuple[str, int], float]
) -> dict[tuple[str, int], float]:
    """``single``'s run of each sequence under every seed ``other`` ran it with."""
    by_name = {n: v for (n, _), v in single.items()}
    return {(n, s): by_name[n] for n, s in other if n in by_name}


def load_summary(path: Path) -> dict[str, Any]:
    """A summary.json, or the ``timr eval --out`` folder holding one."""
    file = path / "summary.json" if path.is_dir() else path
    try:
        return json.loads(file.read_text())
    except FileNotFoundError:
        raise CompareError(f"{file}: no such file (a `timr eval --out` folder?)") from None
    except json.JSONDecodeError as exc:
        raise CompareError(f"{file}: not JSON ({exc})") from None


def format_comparison(c: Comparison, label_a: str = "A", label_b: str = "B") -> str:
    """The per-sequence and per-seed tables and the verdict, as text."""
    lines = [f"A = {label_a} ({c.tracker_a}), B = {label_b} ({c.tracker_b})", ""]
    width = max(8, *(len(str(q.key)) for q in c.sequences))
    lines.append(f"{'sequence':<{width}}      A      B    B-A")
    for q in c.sequences:
        lines.append(f"{q.key:<{width}}  {q.a:.3f}  {q.b:.3f}  {q.diff:+.3f}")
    lines.append("")
    lines.append(f"{'seed':<{width}}      A      B    B-A")
    for s in c.seeds:
        lines.append(f"{s.key:<{width}}  {s.a:.3f}  {s.b:.3f}  {s.diff:+.3f}")
    std_a = np.std([s.a for s in c.seeds])
    std_b = np.std([s.b for s in c.seeds])
    lines += [
        "",
        f"mean over seeds: A {c.mean_a:.3f} ± {std_a:.3f}, B {c.mean_b:.3f} ± {std_b:.3f}",
        f"B - A = {c.diff:+.3f}, 95 % interval [{c.ci[0]:+.3f}, {c.ci[1]:+.3f}] "
        f"(bootstrap over sequences and seeds); B ahead on {c.seeds_ahead} of {len(c.seeds)} seeds",
        f"flips (|B - A| >= {c.flip:.2f} on one sequence and seed): {c.gains} gained, "
        f"{c.losses} lost, of {len(c.sequences) * len(c.seeds)} runs",
        f"verdict: {c.verdict}",
    ]
    if c.repeated:
        lines.append(f"({c.repeated} has one run per sequence: it pairs with every seed)")
    if c.unpaired:
        lines.append(f"({c.unpaired} runs in only one of the two were left out)")
    return "\n".join(lines)
