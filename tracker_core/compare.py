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

Two annotation-effort JSONs (``bench/annotation_effort.py``) pair the same way
(:func:`compare_effort`), on one workflow of each: the unit is one run's correction count,
the figure is corrections per 100 frames over all paired sequences, frame-weighted as the
bench defines it (100 * sum of corrections / sum of frames), and lower is better. Its
bootstrap resamples sequences, then seeds, as above, and takes that ratio of each draw. A
flip there is a run whose correction count differs by at least ``flip`` *corrections*
(:data:`FLIP_CORRECTIONS`): a count, not a rate, because one lost target costs a few
re-drawn boxes whatever the video's length. Single runs are not repeated over seeds there:
every effort run is a TIMR run, which a seed changes. A sequence whose frame count differs
between A and B is an error (the two did not annotate the same video).

Pure functions over the summaries' dicts; the CLI reads the files.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

#: AUC change of one unit that counts as a flip (a target held on one side, lost on the other)
FLIP_AUC = 0.2
#: change in one run's correction count that counts as a flip (a target lost: boxes re-drawn)
FLIP_CORRECTIONS = 3.0

#: a metric's value per (sequence, seed) run
Units = dict[tuple[str, int], float]
#: what a summary holds: `timr eval` results or annotation-effort results
Kind = Literal["eval", "effort"]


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


class _SeedMeans:
    """The means over seeds of a comparison's per-seed figures (``seeds``)."""

    __slots__ = ()
    seeds: tuple[PairedMean, ...]

    @property
    def mean_a(self) -> float:
        return float(np.mean([s.a for s in self.seeds]))

    @property
    def mean_b(self) -> float:
        return float(np.mean([s.b for s in self.seeds]))

    @property
    def diff(self) -> float:
        return self.mean_b - self.mean_a


@dataclass(frozen=True, slots=True)
class Comparison(_SeedMeans):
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


def _pick(named: dict[str, Any], name: str | None, label: str, what: str, option: str) -> str:
    """``name``, or the only key of ``named`` where it is None; an error listing them else."""
    listed = ", ".join(sorted(named))
    if name is None:
        if len(named) != 1:
            raise CompareError(
                f"{label} holds {len(named)} {what}s ({listed}): name one with {option}"
            )
        name = next(iter(named))
    if name not in named:
        raise CompareError(f"{label} has no {what} {name!r} ({listed})")
    return name


def _units(summary: dict[str, Any], tracker: str | None, label: str) -> tuple[str, Units]:
    """The tracker's name and its AUC per (sequence, seed)."""
    trackers = summary.get("trackers") if isinstance(summary, dict) else None
    if not isinstance(trackers, dict) or not trackers:
        raise CompareError(f"{label}: not a `timr eval` summary (no trackers)")
    tracker = _pick(trackers, tracker, label, "tracker", "--tracker")
    try:
        units = {
            (name, int(run["seed"])): float(run["auc"])
            for name, seq in trackers[tracker]["sequences"].items()
            for run in seq["seeds"]
        }
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise CompareError(f"{label}: {tracker}'s results are malformed ({exc!r})") from None
    return tracker, units


@dataclass(frozen=True, slots=True)
class _Paired:
    """The runs both sides hold, as (sequences, seeds) grids of their values."""

    names: tuple[str, ...]
    seeds: tuple[int, ...]
    a: np.ndarray  # (sequences, seeds)
    b: np.ndarray  # (sequences, seeds)
    unpaired: int  # units in only one of the two (left out)


def _pair(units_a: Units, units_b: Units, seeds: tuple[int, ...] | None) -> _Paired:
    """Pair the units both hold (optionally only ``seeds``); every paired sequence must have
    the same seeds on both sides, or it is an error."""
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
    return _Paired(
        names=tuple(names),
        seeds=tuple(used),
        a=np.array([[units_a[(n, s)] for s in used] for n in names]),
        b=np.array([[units_b[(n, s)] for s in used] for n in names]),
        unpaired=len(units_a.keys() ^ units_b.keys()),
    )


def _interval(
    d: np.ndarray, weights: np.ndarray, resamples: int, rng_seed: int
) -> tuple[float, float]:
    """95 % bootstrap interval of ``mean(d) / mean(weights)``: ``d`` (sequences, seeds) the
    paired differences, ``weights`` (sequences,) what each sequence's runs are divided by
    (ones for a plain mean; frames for a rate). Each draw resamples the sequences, then the
    seeds within each resampled sequence."""
    n, m = d.shape
    rng = np.random.default_rng(rng_seed)
    rows = rng.integers(0, n, (resamples, n))
    cols = rng.integers(0, m, (resamples, n, m))
    draws = d[rows[:, :, None], cols].mean(axis=(1, 2)) / weights[rows].mean(axis=1)
    lo, hi = np.percentile(draws, [2.5, 97.5])
    return float(lo), float(hi)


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
    p = _pair(units_a, units_b, seeds)
    d = p.b - p.a
    # a plain mean: dividing by ones leaves every draw as it is
    ci = _interval(d, np.ones(len(p.names)), resamples, rng_seed)
    return Comparison(
        tracker_a=name_a,
        tracker_b=name_b,
        sequences=tuple(
            PairedMean(n, float(p.a[i].mean()), float(p.b[i].mean())) for i, n in enumerate(p.names)
        ),
        seeds=tuple(
            PairedMean(s, float(p.a[:, j].mean()), float(p.b[:, j].mean()))
            for j, s in enumerate(p.seeds)
        ),
        ci=ci,
        gains=int((d >= flip).sum()),
        losses=int((d <= -flip).sum()),
        flip=flip,
        unpaired=p.unpaired,
        repeated=repeated,
    )


def _single(units: Units) -> bool:
    """One run per sequence."""
    names = [n for n, _ in units]
    return len(names) == len(set(names))


def _repeat(single: Units, other: Units) -> Units:
    """``single``'s run of each sequence under every seed ``other`` ran it with."""
    by_name = {n: v for (n, _), v in single.items()}
    return {(n, s): by_name[n] for n, s in other if n in by_name}


# --------------------------------------------------------------------------- annotation effort


@dataclass(frozen=True, slots=True)
class EffortComparison(_SeedMeans):
    """Two annotation-effort results paired run by run. ``sequences`` hold each sequence's
    corrections per 100 frames (mean over its seeds), ``seeds`` each seed's over all paired
    sequences (frame-weighted), ``frames`` each paired sequence's length (as ``sequences``)."""

    workflow_a: str
    workflow_b: str
    sequences: tuple[PairedMean, ...]
    seeds: tuple[PairedMean, ...]
    frames: tuple[int, ...]
    ci: tuple[float, float]  # 95 % bootstrap interval of the difference per 100 frames (B - A)
    fewer: int  # runs where B needs >= flip corrections fewer
    more: int  # runs where B needs >= flip corrections more
    flip: float  # corrections
    unpaired: int  # runs in only one of the two (left out)

    @property
    def seeds_fewer(self) -> int:
        """Seeds on which B needs fewer corrections."""
        return sum(s.diff < 0 for s in self.seeds)

    @property
    def verdict(self) -> str:
        lo, hi = self.ci
        if hi < 0:
            return "B needs fewer corrections (the interval excludes 0)"
        if lo > 0:
            return "B needs more corrections (the interval excludes 0)"
        return "no difference shown (the interval includes 0)"


def _effort_units(
    summary: dict[str, Any], workflow: str | None, label: str
) -> tuple[str, Units, dict[str, int]]:
    """The workflow's name, its correction count per (sequence, seed) and each sequence's
    frame count."""
    workflows = summary.get("workflows") if isinstance(summary, dict) else None
    if not isinstance(workflows, dict) or not workflows:
        raise CompareError(f"{label}: not an annotation-effort JSON (no workflows)")
    workflow = _pick(workflows, workflow, label, "workflow", "--workflow")
    try:
        sequences = workflows[workflow]["sequences"]
        units = {
            (name, int(run["seed"])): float(run["corrections"])
            for name, seq in sequences.items()
            for run in seq["runs"]
        }
        frames = {name: int(seq["frames"]) for name, seq in sequences.items()}
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise CompareError(f"{label}: {workflow}'s results are malformed ({exc!r})") from None
    return workflow, units, frames


def _same_frames(
    names: tuple[str, ...], frames_a: dict[str, int], frames_b: dict[str, int]
) -> None:
    for n in names:
        if frames_a[n] != frames_b[n]:
            raise CompareError(
                f"{n}: A annotated {frames_a[n]} frames, B {frames_b[n]}: not the same video"
            )


def compare_effort(
    a: dict[str, Any],
    b: dict[str, Any],
    workflow_a: str | None = None,
    workflow_b: str | None = None,
    seeds: tuple[int, ...] | None = None,
    flip: float = FLIP_CORRECTIONS,
    resamples: int = 4000,
    rng_seed: int = 0,
) -> EffortComparison:
    """Pair ``a`` and ``b`` (annotation-effort JSON dicts) on the runs both hold (optionally
    only ``seeds``), as :func:`compare` does; their paired sequences must have the same
    frame counts."""
    name_a, units_a, frames_a = _effort_units(a, workflow_a, "A")
    name_b, units_b, frames_b = _effort_units(b, workflow_b, "B")
    p = _pair(units_a, units_b, seeds)
    _same_frames(p.names, frames_a, frames_b)
    frames = np.array([frames_a[n] for n in p.names], dtype=float)  # (sequences,)
    total = frames.sum()
    d = p.b - p.a  # corrections, (sequences, seeds)
    return EffortComparison(
        workflow_a=name_a,
        workflow_b=name_b,
        sequences=tuple(
            PairedMean(n, _per_100(p.a[i].mean(), frames[i]), _per_100(p.b[i].mean(), frames[i]))
            for i, n in enumerate(p.names)
        ),
        seeds=tuple(
            PairedMean(s, _per_100(p.a[:, j].sum(), total), _per_100(p.b[:, j].sum(), total))
            for j, s in enumerate(p.seeds)
        ),
        frames=tuple(int(f) for f in frames),
        ci=_interval(100 * d, frames, resamples, rng_seed),
        fewer=int((d <= -flip).sum()),
        more=int((d >= flip).sum()),
        flip=flip,
        unpaired=p.unpaired,
    )


def _per_100(corrections: float, frames: float) -> float:
    return float(100 * corrections / frames)


def summary_kind(a: dict[str, Any], b: dict[str, Any]) -> Kind:
    """Whether ``a`` and ``b`` are both `timr eval` summaries or both annotation-effort
    JSONs; an error where either is neither, or they are not of one kind."""
    kind_a, kind_b = _kind(a, "A"), _kind(b, "B")
    if kind_a != kind_b:
        raise CompareError(f"A is {_KINDS[kind_a]}, B {_KINDS[kind_b]}: compare like with like")
    return kind_a


_KINDS: dict[Kind, str] = {
    "eval": "a `timr eval` summary",
    "effort": "an annotation-effort JSON (bench/annotation_effort.py)",
}


def _kind(summary: dict[str, Any], label: str) -> Kind:
    if isinstance(summary, dict) and "trackers" in summary:
        return "eval"
    if isinstance(summary, dict) and "workflows" in summary:
        return "effort"
    raise CompareError(
        f"{label}: neither a `timr eval` summary (no trackers) "
        "nor an annotation-effort JSON (no workflows)"
    )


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


def format_effort_comparison(c: EffortComparison, label_a: str = "A", label_b: str = "B") -> str:
    """The per-sequence and per-seed tables of corrections per 100 frames and the verdict."""
    lines = [
        f"A = {label_a} ({c.workflow_a}), B = {label_b} ({c.workflow_b})",
        "corrections per 100 frames: lower is better",
        "",
    ]
    width = max(8, *(len(str(q.key)) for q in c.sequences))
    lines.append(f"{'sequence':<{width}}  frames       A       B     B-A")
    for q, frames in zip(c.sequences, c.frames, strict=True):
        lines.append(f"{q.key:<{width}}  {frames:>6}  {q.a:6.3f}  {q.b:6.3f}  {q.diff:+6.3f}")
    lines.append("")
    lines.append(f"{'seed':<{width}}  {'':>6}       A       B     B-A")
    for s in c.seeds:
        lines.append(f"{s.key:<{width}}  {'':>6}  {s.a:6.3f}  {s.b:6.3f}  {s.diff:+6.3f}")
    total = sum(c.frames)
    std_a = np.std([s.a for s in c.seeds])
    std_b = np.std([s.b for s in c.seeds])
    lines += [
        "",
        f"all {len(c.sequences)} sequences ({total} frames), mean over seeds: "
        f"A {c.mean_a:.3f} ± {std_a:.3f} ({c.mean_a * total / 100:.1f} corrections), "
        f"B {c.mean_b:.3f} ± {std_b:.3f} ({c.mean_b * total / 100:.1f})",
        f"B - A = {c.diff:+.3f} per 100 frames, 95 % interval [{c.ci[0]:+.3f}, {c.ci[1]:+.3f}] "
        f"(bootstrap over sequences and seeds); B needs fewer on {c.seeds_fewer} of "
        f"{len(c.seeds)} seeds",
        f"flips (|B - A| >= {c.flip:g} corrections on one sequence and seed): {c.fewer} fewer, "
        f"{c.more} more, of {len(c.sequences) * len(c.seeds)} runs",
        f"verdict: {c.verdict}",
    ]
    if c.unpaired:
        lines.append(f"({c.unpaired} runs in only one of the two were left out)")
    return "\n".join(lines)
