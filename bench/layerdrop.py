"""Layer dropping against SGD and freezing at the thesis's schedules, resumable (issue 15).

    python bench/layerdrop.py [--out out/layerdrop] [--seeds 0,1,2] [--only vgg11:mnist,...]
                              [--tiers main,r50,full,timr] [--runs sgd,drop-positive,...]
                              [--tables-only] [--max-hours H]

The protocol (thesis 6.4.2, sized down for one CPU core; :data:`PROTOCOL`): every
configuration is a model, a data set, a width, a training subset, a schedule (epochs /
warm-up / lr steps) and the list of *runs*: ``sgd``, ``drop-<rule>`` for each median-rule
variant benchmarked (:data:`tracker_core.layerdrop.score.RULES`) and ``freeze-<rule>``,
which replays that drop run's ``dropped_at`` (the same layers frozen at the same epochs).
All runs of one configuration and seed start from the same weights, see the same batches
and use one torch thread. Runs go seed by seed (seed 0 of every configuration, then seed 1,
...), and within a seed the strategies of one configuration back to back, so the load of a
shared machine hits them alike; process CPU time is recorded next to wall time and the
tables use CPU time (``T cpu``), which load changes far less.

Every finished run is one JSON file under ``OUT/runs/`` (written atomically): a killed
benchmark continues where it stopped when started again with the same arguments (a run
file whose recorded lr, lr steps, batch, epochs or seed differ from its configuration's,
or a freeze run whose drop run has another schedule, is rerun, not resumed), and
``--tables-only`` re-prints the tables and plots from whatever runs exist. The tables
(mean +- std over the seeds present) go to stdout and ``OUT/tables.md``; the per-epoch plots
(forward MACs, parameters in the forward pass, CPU seconds per epoch, starred where
the epoch built a cache, test accuracy) to ``OUT/<config>.png``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from collections.abc import Collection, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import torch

from tracker_core.layerdrop.cli import DEFAULT_DATA_ROOT, DEFAULT_LR, make_model, prepare
from tracker_core.layerdrop.data import DataSplit, DataUnavailable
from tracker_core.layerdrop.score import DEFAULT_RULE, RULES, Rule
from tracker_core.layerdrop.train import Strategy, TrainConfig, train

ABLATION = tuple(f"drop-{r}" for r in RULES)


@dataclass(frozen=True, slots=True)
class Config:
    """One benchmark configuration; ``runs`` in the order they execute per seed."""

    tier: str  # main | r50 | full | timr: what --tiers selects
    model: str
    data: str
    width: float | None  # None: the model's default (cli.default_width)
    max_train: int
    max_test: int
    epochs: int
    warmup: int
    lr_steps: tuple[int, ...] = ()
    batch_size: int = 256  # thesis 6.4.2
    runs: tuple[str, ...] = ()  # first pass
    extra_runs: tuple[str, ...] = ()  # second pass (after every configuration's first)
    seeds: tuple[int, ...] = (0, 1, 2)
    eval_every: int = 10
    lr: float | None = None  # None: the family's DEFAULT_LR (then not in the name)

    @property
    def learning_rate(self) -> float:
        return DEFAULT_LR[self.model] if self.lr is None else self.lr

    @property
    def all_runs(self) -> tuple[str, ...]:
        return self.runs + self.extra_runs

    @property
    def name(self) -> str:
        w = "default" if self.width is None else f"{self.width:g}"
        lr = "" if self.lr is None else f"_lr{self.lr:g}"
        return f"{self.model}_{self.data}_w{w}_n{self.max_train}_e{self.epochs}-{self.warmup}{lr}"


#: The rule of every configuration's core runs: the default of the first three sessions
#: (the full-width and TIMR tiers ran it alone; their runs keep their names).
BASE_RULE: Rule = "positive"
CORE_RUNS = ("sgd", f"drop-{BASE_RULE}", f"freeze-{BASE_RULE}")
#: The current default's freeze runs where it is not the base rule (they replay its drop
#: runs, so they go last).
DEFAULT_FREEZE = () if DEFAULT_RULE == BASE_RULE else (f"freeze-{DEFAULT_RULE}",)
#: The main configurations' first pass: the core runs, the literal rule and the ablation.
MAIN_RUNS = tuple(dict.fromkeys((*CORE_RUNS, "drop-thesis", "drop-none")))
#: Their second pass, after every configuration's first pass: the other rule variants.
EXTRA_RUNS = tuple(r for r in (*ABLATION, *DEFAULT_FREEZE) if r not in MAIN_RUNS)
#: ResNet-50's second pass: every rule variant but the core runs' (its first pass).
R50_EXTRA_RUNS = tuple(r for r in (*ABLATION, *DEFAULT_FREEZE) if r not in CORE_RUNS)
MNIST: dict[str, Any] = dict(epochs=60, warmup=5)  # thesis: 60 epochs, 5 warm-up, fixed lr
ANIMAL: dict[str, Any] = dict(
    epochs=60, warmup=10, lr_steps=(20,)
)  # the CIFAR-10 schedule: 60/10, x0.1 @20
#: What fits ~1.5 h of a shared CPU core (docs/results.md gives the per-epoch costs behind
#: it). Batches of 48/32/16/8, not the thesis's 256: eq. 5.2 is a statistic over an epoch's
#: M iterations, identically 0 at M = 1 (measured: ResNet-50, 256 images, batch 256) and
#: squeezed at M = 2-3; every configuration keeps M = 8 iterations per epoch, at about the
#: cost per epoch of batch 256.
PROTOCOL: tuple[Config, ...] = (
    *(
        Config(
            "main",
            m,
            d,
            None,
            384,
            1000,
            batch_size=48,
            runs=MAIN_RUNS,
            extra_runs=EXTRA_RUNS,
            **sched,
        )
        for m in ("vgg11", "vgg16", "resnet18")
        for d, sched in (("mnist", MNIST), ("animal", ANIMAL))
    ),
    *(
        Config(
            "r50",
            "resnet50",
            d,
            None,
            256,
            1000,
            batch_size=32,
            runs=CORE_RUNS,
            extra_runs=R50_EXTRA_RUNS,
            **sched,
        )
        for d, sched in (("mnist", MNIST), ("animal", ANIMAL))
    ),
    # Full width against the default 1/8 width on the same 64 images, batch and lr. lr 0.05
    # does not train VGG-11 at full width with batch 8 (loss stuck at 2.19, chance accuracy)
    # and 0.01 is erratic; 0.003 trains (SGD, 10 epochs: training loss 2.27 -> 0.004, 75 %
    # of the 500 test images).
    *(
        Config(
            "full", "vgg11", "mnist", w, 64, 500, batch_size=8, runs=CORE_RUNS, lr=0.003, **MNIST
        )
        for w in (1.0, None)
    ),
    Config(
        "timr",
        "timr",
        "patches",
        None,
        32,
        500,
        20,
        2,
        batch_size=4,
        runs=CORE_RUNS,
        eval_every=4,
    ),
)


# ------------------------------------------------------------------------------ running


def run_path(out: Path, config: Config, seed: int, run: str) -> Path:
    return out / "runs" / f"{config.name}_s{seed}_{run}.json"


def mismatch(result: dict[str, Any], config: Config, seed: int) -> str | None:
    """Why a stored run is not a run of ``config`` (the name does not hold every setting:
    a run file from before a change of lr / batch / lr steps must not be resumed); None:
    it is."""
    want = {
        "lr": config.learning_rate,
        "lr_steps": list(config.lr_steps),
        "batch_size": config.batch_size,
        "epochs": config.epochs,
        "warmup": config.warmup,
        "seed": seed,
    }
    for key, value in want.items():
        if result.get(key) != value:
            return f"{key} {result.get(key)!r} != {value!r}"
    return None


def stored(out: Path, config: Config, seed: int, run: str) -> dict[str, Any] | None:
    """The finished run's result if its file exists and matches ``config``."""
    path = run_path(out, config, seed, run)
    if not path.exists():
        return None
    result = cast(dict[str, Any], json.loads(path.read_text()))
    why = mismatch(result, config, seed)
    if why is None and run.startswith("freeze-"):
        drop = stored(out, config, seed, "drop-" + run.split("-", 1)[1])
        if drop is None or drop["dropped_at"] != result["dropped_at"]:
            why = "its drop run is missing or has another schedule"
    if why is not None:
        print(f"stale, ignored: {path.name} ({why})", flush=True)
        return None
    return result


def schedule_of(out: Path, config: Config, seed: int, run: str) -> dict[str, int]:
    """The ``dropped_at`` that ``freeze-<rule>`` replays (its drop run ran before it)."""
    drop = json.loads(run_path(out, config, seed, "drop-" + run.split("-", 1)[1]).read_text())
    return {str(k): int(v) for k, v in drop["dropped_at"].items()}


def train_config(config: Config, run: str, seed: int, out: Path) -> TrainConfig:
    strategy, _, rule = run.partition("-")
    return TrainConfig(
        strategy=cast(Strategy, strategy),
        epochs=config.epochs,
        warmup=config.warmup,
        lr=config.learning_rate,
        lr_steps=config.lr_steps,
        batch_size=config.batch_size,
        seed=seed,
        rule=cast(Rule, rule or DEFAULT_RULE),
        schedule=schedule_of(out, config, seed, run) if strategy == "freeze" else None,
        eval_every=config.eval_every,
        cache_dir=out / "cache",
    )


def execute(out: Path, config: Config, split: DataSplit, seed: int, run: str) -> dict[str, Any]:
    """One run; its JSON (with wall / CPU time including validation, and the load)."""
    tc = train_config(config, run, seed, out)
    net = make_model(config.model, split, config.width, seed)
    load, wall, cpu = os.getloadavg()[0], time.perf_counter(), time.process_time()
    result = train(net, split, tc)
    payload = {
        "config": config.name,
        "model": config.model,
        "data": config.data,
        "width": config.width,
        "run": run,
        "train_samples": len(split.train),
        "test_samples": len(split.test),
        "lr": tc.lr,
        "lr_steps": list(tc.lr_steps),
        "batch_size": tc.batch_size,
        "load_before": load,
        "load_after": os.getloadavg()[0],
        "total_wall_s": time.perf_counter() - wall,
        "total_cpu_s": time.process_time() - cpu,
        "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        **result.to_json(),
    }
    path = run_path(out, config, seed, run)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(payload))
    tmp.replace(path)  # atomic: a killed run leaves no half-written result
    return payload


def pending(
    out: Path,
    configs: Sequence[Config],
    seeds: Sequence[int],
    only_runs: Collection[str] | None = None,
) -> Iterator[tuple[Config, int, str]]:
    """The missing runs: first passes seed-major (every configuration's seed 0, then seed 1,
    ...; one configuration's runs back to back), then the second passes likewise.
    ``only_runs``: just these runs (e.g. the core ones first on a busy machine); a
    ``freeze-<rule>`` needs its ``drop-<rule>`` stored or selected too."""
    for first in (True, False):
        for seed in seeds:
            for config in configs:
                if seed not in config.seeds:
                    continue
                for run in config.runs if first else config.extra_runs:
                    if only_runs is not None and run not in only_runs:
                        continue
                    if stored(out, config, seed, run) is None:
                        yield config, seed, run


def run_protocol(
    out: Path, configs: Sequence[Config], seeds: Sequence[int], args: argparse.Namespace
) -> None:
    splits: dict[tuple[str, str, int, int], DataSplit] = {}
    deadline = time.time() + args.max_hours * 3600 if args.max_hours else None
    todo = list(pending(out, configs, seeds, getattr(args, "runs", None)))
    print(f"{len(todo)} runs to go", flush=True)
    for k, (config, seed, run) in enumerate(todo, start=1):
        if deadline is not None and time.time() > deadline:
            print("deadline reached; start again to continue", flush=True)
            return
        key = (config.model, config.data, config.max_train, config.max_test)
        if key not in splits:
            try:
                splits[key] = prepare(config.model, config.data, args.data_root, *key[2:])
            except DataUnavailable as exc:
                print(f"skipped {config.name}: {exc}", flush=True)
                continue
        r = execute(out, config, splits[key], seed, run)
        print(
            f"[{k}/{len(todo)} {r['finished']}] {config.name} s{seed} {run}: "
            f"cpu {r['cpu_s']:.1f}s wall {r['time_s']:.1f}s acc {r['accuracy']:.2f} "
            f"(best {r['best_accuracy']:.2f}) load {r['load_before']:.1f} "
            f"dropped {r['dropped_at']}",
            flush=True,
        )


# ------------------------------------------------------------------------------- tables


@dataclass
class Cell:
    values: list[float] = field(default_factory=list)

    def __str__(self) -> str:
        if not self.values:
            return "-"
        m = statistics.fmean(self.values)
        if len(self.values) == 1:
            return f"{m:.1f}"
        return f"{m:.1f} ± {statistics.stdev(self.values):.1f}"

    @property
    def std(self) -> float:
        return statistics.stdev(self.values) if len(self.values) > 1 else float("nan")

    @property
    def mean(self) -> float:
        return statistics.fmean(self.values) if self.values else float("nan")


def row(cells: Sequence[object]) -> str:
    return "| " + " | ".join(map(str, cells)) + " |"


def nanmean(values: Iterator[float]) -> float:
    kept = [v for v in values if v == v]
    return statistics.fmean(kept) if kept else float("nan")


def delta_t(t_ref: float, t: float) -> float:
    """Thesis eq. 6.2: percentage of ``t_ref`` saved."""
    return 100.0 * (t_ref - t) / t_ref if t_ref > 0 else 0.0


def mean_macs(result: dict[str, Any]) -> float:
    log = result["log"]
    return sum(e["forward_macs"] for e in log) / max(len(log), 1) / 1e6


def versus_sgd(sgd: dict[str, Any], run: dict[str, Any]) -> dict[str, float]:
    """A run's CPU time and accuracies, and what it saved / lost against the SGD run."""
    return {
        "T": run["cpu_s"],
        "A": run["accuracy"],
        "A best": run["best_accuracy"],
        "dT": delta_t(sgd["cpu_s"], run["cpu_s"]),
        "dT wall": delta_t(sgd["time_s"], run["time_s"]),
        "dA": run["accuracy"] - sgd["accuracy"],
        "dA_best": run["best_accuracy"] - sgd["best_accuracy"],
    }


def add(cells: dict[str, Cell], columns: dict[str, str], values: dict[str, float]) -> None:
    """Append ``values[key]`` to ``cells[column]`` for each ``column: key``."""
    for column, key in columns.items():
        cells[column].values.append(values[key])


#: The drop run's columns of the main table and of the ablation table: the key in
#: :func:`versus_sgd` each shows.
MAIN_DROP = {"Drop T cpu": "T", "Drop A": "A", "Drop A best": "A best", "Drop ΔT (%)": "dT",
             "Drop ΔT wall (%)": "dT wall", "Drop ΔA (pts)": "dA",
             "Drop ΔA best (pts)": "dA_best"}  # fmt: skip
ABLATION_RUN = {"T cpu (s)": "T", "ΔT (%)": "dT", "A (%)": "A", "A best": "A best",
                "ΔA (pts)": "dA", "ΔA best (pts)": "dA_best"}  # fmt: skip


def load_runs(out: Path, config: Config) -> dict[int, dict[str, dict[str, Any]]]:
    """``{seed: {run: result}}`` for the seeds where the run files exist."""
    found: dict[int, dict[str, dict[str, Any]]] = {}
    for seed in config.seeds:
        for run in config.all_runs:
            result = stored(out, config, seed, run)
            if result is not None:
                found.setdefault(seed, {})[run] = result
    return found


def label(config: Config) -> str:
    names = {"vgg11": "VGG-11", "vgg16": "VGG-16", "resnet18": "ResNet-18",
             "resnet50": "ResNet-50", "timr": "TIMR"}  # fmt: skip
    w = "" if config.width is None else f" (width {config.width:g})"
    return f"{names[config.model]}{w}"


def main_table(out: Path, configs: Sequence[Config], rule: str) -> tuple[str, list[dict[str, Any]]]:
    """Tables 6.7/6.8 style for ``drop-<rule>`` / ``freeze-<rule>``; per-config means too."""
    cols = [
        "network", "data", "N", "seeds", "SGD T cpu (s)", "SGD A (%)", "SGD A best",
        "Freeze T cpu", "Freeze A", "Freeze ΔT (%)", "Drop T cpu", "Drop A", "Drop A best",
        "Drop ΔT (%)", "Drop ΔT wall (%)", "Drop vs Freeze ΔT (%)", "Drop ΔA (pts)",
        "Drop ΔA best (pts)", "MMAC SGD", "MMAC Drop", "ΔMAC (%)",
    ]  # fmt: skip
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    summary = []
    for config in configs:
        d_run, f_run = f"drop-{rule}", f"freeze-{rule}"
        cells: dict[str, Cell] = {c: Cell() for c in cols[4:]}
        seeds = []
        by_seed: dict[int, dict[str, float]] = {}
        for seed, runs in sorted(load_runs(out, config).items()):
            if not {"sgd", d_run} <= runs.keys():
                continue
            seeds.append(seed)
            s, d = runs["sgd"], runs[d_run]
            cells["SGD T cpu (s)"].values.append(s["cpu_s"])
            cells["SGD A (%)"].values.append(s["accuracy"])
            cells["SGD A best"].values.append(s["best_accuracy"])
            v = versus_sgd(s, d)
            add(cells, MAIN_DROP, v)
            by_seed[seed] = {k: v[k] for k in ("dT", "dA", "dA_best")}
            if f_run in runs:
                by_seed[seed]["dF"] = delta_t(runs[f_run]["cpu_s"], d["cpu_s"])
            cells["MMAC SGD"].values.append(mean_macs(s))
            cells["MMAC Drop"].values.append(mean_macs(d))
            cells["ΔMAC (%)"].values.append(delta_t(mean_macs(s), mean_macs(d)))
            if f_run in runs:
                f = runs[f_run]
                cells["Freeze T cpu"].values.append(f["cpu_s"])
                cells["Freeze A"].values.append(f["accuracy"])
                cells["Freeze ΔT (%)"].values.append(delta_t(s["cpu_s"], f["cpu_s"]))
                cells["Drop vs Freeze ΔT (%)"].values.append(delta_t(f["cpu_s"], d["cpu_s"]))
        if not seeds:
            continue
        fmt = {c: (f"{v.mean:.2f}" if c.startswith("MMAC") else str(v)) for c, v in cells.items()}
        n = config.max_train
        lines.append(
            "| " + " | ".join([label(config), config.data, str(n), ",".join(map(str, seeds)),
                                *fmt.values()]) + " |"
        )  # fmt: skip
        summary.append(
            {
                "family": config.model,
                "tier": config.tier,
                "dT": cells["Drop ΔT (%)"].mean,
                "dA": cells["Drop ΔA (pts)"].mean,
                "dF": cells["Drop vs Freeze ΔT (%)"].mean,
                "by_seed": by_seed,
            }
        )
    return "\n".join(lines), summary


def ablation_table(out: Path, configs: Sequence[Config]) -> str:
    """Every median-rule variant against the same SGD runs."""
    rules = [r for r in ABLATION]
    cols = ["network", "data", "rule", "seeds", "T cpu (s)", "ΔT (%)", "A (%)", "A best",
            "ΔA (pts)", "ΔA best (pts)", "units dropped", "first drop (epoch)"]  # fmt: skip
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    summaries: dict[str, list[dict[str, Any]]] = {r: [] for r in rules}
    tiers: dict[str, list[str]] = {r: [] for r in rules}
    for config in configs:
        if not set(rules) & set(config.extra_runs):
            continue
        found = load_runs(out, config)
        for run in rules:
            c = {k: Cell() for k in cols[4:]}
            seeds = []
            by_seed: dict[int, dict[str, float]] = {}
            for seed, runs in sorted(found.items()):
                if not {"sgd", run} <= runs.keys():
                    continue
                seeds.append(seed)
                s, d = runs["sgd"], runs[run]
                v = versus_sgd(s, d)
                add(c, ABLATION_RUN, v)
                by_seed[seed] = {k: v[k] for k in ("dT", "dA", "dA_best")}
                c["units dropped"].values.append(len(d["dropped_at"]))
                if d["dropped_at"]:
                    c["first drop (epoch)"].values.append(min(d["dropped_at"].values()))
            if seeds:
                summaries[run].append({"by_seed": by_seed})
                tiers[run].append(config.tier)
                seed_list = ",".join(map(str, seeds))
                lines.append(row([label(config), config.data, run[5:], seed_list, *c.values()]))
    lines.append("")
    lines.append("Mean over the configurations above (of each one's seed mean):")
    for run, summary in summaries.items():
        if summary:
            lines.append("- " + headline(f"`{run[5:]}`", summary))
    if any(len(set(t)) > 1 for t in tiers.values()):
        lines.append("")
        lines.append("The `main` tier's configurations alone:")
        for run, summary in summaries.items():
            main = [s for s, t in zip(summary, tiers[run], strict=True) if t == "main"]
            if main:
                lines.append("- " + headline(f"`{run[5:]}`", main))
    return "\n".join(lines)


def cache_table(out: Path, configs: Sequence[Config], rule: str) -> str:
    """Cache footprint, build and read time per epoch, against the compute it replaces.

    Read: the drop run's ``tail_seconds`` (fetching the head's inputs from the cache) per
    epoch after its last cache was built; replaced: the freeze run's ``tail_seconds`` (the
    no-grad forward through the same frozen units) on the same epochs.
    """
    cols = ["network", "data", "seeds", "cache MB (max)", "builds", "build ms (total)",
            "read ms/epoch", "frozen forward ms/epoch (freeze)", "drop epoch ms (end)",
            "freeze epoch ms (end)", "SGD epoch ms"]  # fmt: skip
    lines = [row(cols), "|" + "---|" * len(cols)]
    for config in configs:
        c = {k: Cell() for k in cols[3:]}
        seeds = []
        for seed, runs in sorted(load_runs(out, config).items()):
            d, f, s = runs.get(f"drop-{rule}"), runs.get(f"freeze-{rule}"), runs.get("sgd")
            if d is None or f is None or s is None or not d["dropped_at"]:
                continue
            seeds.append(seed)
            log_d, log_f = d["log"], f["log"]
            last_build = max(e["epoch"] for e in log_d if e["cache_seconds"] > 0)
            after = [k for k, e in enumerate(log_d) if e["epoch"] > last_build]
            c["cache MB (max)"].values.append(max(e["cache_bytes"] for e in log_d) / 1e6)
            c["builds"].values.append(sum(1 for e in log_d if e["cache_seconds"] > 0))
            c["build ms (total)"].values.append(1e3 * sum(e["cache_seconds"] for e in log_d))
            if after:
                for col, log, key in (
                    ("read ms/epoch", log_d, "tail_seconds"),
                    ("frozen forward ms/epoch (freeze)", log_f, "tail_seconds"),
                    ("drop epoch ms (end)", log_d, "cpu_seconds"),
                    ("freeze epoch ms (end)", log_f, "cpu_seconds"),
                ):
                    c[col].values.append(1e3 * statistics.fmean(log[k][key] for k in after))
            c["SGD epoch ms"].values.append(
                1e3 * statistics.fmean(e["cpu_seconds"] for e in s["log"])
            )
        if seeds:
            lines.append(row([label(config), config.data, ",".join(map(str, seeds)), *c.values()]))
    return "\n".join(lines)


def schedules(out: Path, configs: Sequence[Config]) -> str:
    lines = []
    for config in configs:
        for seed, runs in sorted(load_runs(out, config).items()):
            for run, r in runs.items():
                if run.startswith("drop"):
                    at = r["dropped_at"]
                    by_epoch: dict[int, list[str]] = {}
                    for unit, epoch in at.items():
                        by_epoch.setdefault(int(epoch), []).append(unit)
                    text = "; ".join(
                        f"@{e}: {us[0]}" + (f"..{us[-1]} ({len(us)})" if len(us) > 1 else "")
                        for e, us in sorted(by_epoch.items())
                    )
                    lines.append(f"- {config.name} s{seed} {run}: {text or 'nothing dropped'}")
    return "\n".join(lines)


def plot(out: Path, config: Config, rule: str) -> Path | None:
    """Seed 0 (or the first seed present): MACs, parameters, seconds, accuracy per epoch."""
    found = load_runs(out, config)
    if not found:
        return None
    runs = found[min(found)]
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(17, 3.8))
    # one colour per rule; the main rule's freeze run blue, other freeze runs dashed
    colours = {"sgd": "tab:red", f"freeze-{rule}": "tab:blue", f"drop-{rule}": "tab:green",
               "drop-thesis": "tab:orange", "drop-raw": "tab:purple", "drop-none": "k",
               "drop-lead": "tab:olive", "drop-settled": "tab:cyan", "drop-positive": "tab:gray",
               "drop-steady": "tab:pink", "drop-confirmed": "tab:brown"}  # fmt: skip
    for run, res in runs.items():
        other_freeze = run.startswith("freeze-") and run not in colours
        colour = colours.get("drop-" + run[7:] if other_freeze else run, "tab:gray")
        style = "--" if other_freeze else "-"
        log = res["log"]
        ep = [e["epoch"] for e in log]
        axes[0].plot(ep, [e["forward_macs"] / 1e6 for e in log], style, color=colour, label=run)
        axes[1].plot(ep, [e["forward_params"] / 1e3 for e in log], style, color=colour, label=run)
        axes[2].plot(ep, [e["cpu_seconds"] for e in log], style, color=colour, label=run)
        if run.startswith("drop"):
            built = [(e["epoch"], e["cpu_seconds"]) for e in log if e["cache_seconds"] > 0]
            if built:
                axes[2].plot(*zip(*built, strict=True), "*", color=colour, ms=10)
        acc = [(e["epoch"], e["accuracy"]) for e in log if e["accuracy"] is not None]
        if acc:
            axes[3].plot(*zip(*acc, strict=True), "o-", color=colour, ms=3, label=run)
    titles = ("forward MMAC / sample", "parameters in the forward pass (k)",
              "CPU s / epoch (★ built a cache)", "test accuracy (%)")  # fmt: skip
    for ax, title in zip(axes, titles, strict=True):
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("epoch")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="upper right")
    seed = min(found)
    fig.suptitle(f"{label(config)} on {config.data}, {config.max_train} images, seed {seed}")
    fig.tight_layout()
    path = out / f"{config.name}.png"
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def headline(name: str, summary: Sequence[dict[str, Any]]) -> str:
    """The mean over configurations of each configuration's seed mean; then, over the seeds
    every configuration has, the spread of the per-seed means over configurations."""
    keys = (("dT", "Drop ΔT {} %"), ("dA", "ΔA last {} points"),
            ("dA_best", "ΔA best {} points"), ("dF", "Drop vs Freeze ΔT {} %"))  # fmt: skip
    common = set.intersection(*(set(s["by_seed"]) for s in summary))
    parts = []
    for key, text in keys:
        per_config = [
            statistics.fmean(v[key] for v in s["by_seed"].values() if key in v)
            for s in summary
            if any(key in v for v in s["by_seed"].values())
        ]
        if not per_config:
            continue
        value = f"{statistics.fmean(per_config):+.2f}" if "A" in key else ""
        value = value or f"{statistics.fmean(per_config):.1f}"
        per_seed = [
            statistics.fmean(s["by_seed"][seed][key] for s in summary)
            for seed in sorted(common)
            if all(key in s["by_seed"][seed] for s in summary)
        ]
        if len(per_seed) > 1:
            value += f" ± {statistics.stdev(per_seed):.{2 if 'A' in key else 1}f}"
        parts.append(text.format(value) + ("" if len(per_config) == len(summary) else
                                           f" ({len(per_config)} configurations)"))  # fmt: skip
    seeds = ",".join(map(str, sorted(common))) or "none"
    return (
        f"{name}, mean over {len(summary)} configurations: " + "; ".join(parts)
        + f" (± : std over seeds {seeds} of the mean over configurations)"
    )  # fmt: skip


def report(out: Path, configs: Sequence[Config], rule: str) -> str:
    """The main table for ``rule`` and, where it differs, for :data:`BASE_RULE` (the rule
    every tier ran); the ablation; the cache tables likewise; the schedules."""
    rules = tuple(dict.fromkeys((rule, BASE_RULE)))
    parts = []
    for r in rules:
        main, summary = main_table(out, configs, r)
        parts += [f"## Drop / freeze with rule `{r}` (T: process CPU s; A: last epoch)", main]
        sel = [s for s in summary if s["family"] != "timr" and s["tier"] != "full"]
        if sel:
            parts.append(headline("VGG + ResNet (sized-down widths)", sel))
    parts += ["## Median-rule ablation (same SGD runs)", ablation_table(out, configs)]
    for r in rules:
        parts += [f"## Feature cache (drop) vs the frozen forward it replaces (freeze), `{r}`",
                  cache_table(out, configs, r)]  # fmt: skip
    parts += ["## Schedules (unit dropped at the end of epoch)", schedules(out, configs)]
    return "\n\n".join(parts)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("out/layerdrop"))
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--tiers", default="main,r50,full,timr")
    p.add_argument("--only", default=None, help="model:data,... (default: all)")
    p.add_argument("--rule", default=DEFAULT_RULE, help="the rule of the main table")
    p.add_argument(
        "--runs", default=None, help="only these runs, e.g. sgd,drop-positive,freeze-positive"
    )
    p.add_argument("--data-root", type=Path, default=DEFAULT_DATA_ROOT)
    p.add_argument("--max-hours", type=float, default=None, help="stop starting runs after")
    p.add_argument("--tables-only", action="store_true", help="only tables + plots")
    args = p.parse_args()
    torch.set_num_threads(1)
    tiers = set(args.tiers.split(","))
    only = set(args.only.split(",")) if args.only else None
    configs = [
        c for c in PROTOCOL if c.tier in tiers and (only is None or f"{c.model}:{c.data}" in only)
    ]
    seeds = [int(s) for s in args.seeds.split(",")]
    known = {r for c in PROTOCOL for r in c.all_runs}
    args.runs = set(args.runs.split(",")) if args.runs else None
    if args.runs is not None and not args.runs <= known:
        p.error(f"unknown runs {sorted(args.runs - known)} (known: {sorted(known)})")
    if not args.tables_only:
        print(f"load average {os.getloadavg()}, threads {torch.get_num_threads()}", flush=True)
        run_protocol(args.out, configs, seeds, args)
    text = report(args.out, configs, args.rule)
    (args.out / "tables.md").parent.mkdir(parents=True, exist_ok=True)
    (args.out / "tables.md").write_text(text + "\n")
    for config in configs:
        plot(args.out, config, args.rule)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
