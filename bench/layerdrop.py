"""Layer dropping against SGD and freezing, thesis Tables 6.7-6.9 style.

    python bench/layerdrop.py [--configs vgg11:mnist,resnet18:mnist,vgg11:animal,...]
                              [--epochs E] [--warmup W] [--max-train N] [--max-test N]
                              [--threads 1] [--seed S] [--freeze-rule] [--ablate-median]
                              [--out out/layerdrop] [--from-json out/layerdrop/bench.json]

For every model:data configuration the strategies run back to back in this process, from
the same initial weights (seed), on the same data, epochs and shuffles, with the same
torch thread count, in the order sgd, drop, freeze: ``freeze`` replays drop's
``dropped_at`` (the same layers frozen at the same epochs) unless ``--freeze-rule`` asks
it to decide by itself with the same rule; either way it gathers the same per-layer
gradient statistics as ``drop``, so both pay for them. ``--ablate-median`` adds a fourth
run, dropping without the median rule (eq. 5.4 alone), and a second table.

Prints one row per configuration: time T (s) and test accuracy A (%) per strategy,
dT = (T_SGD - T) / T_SGD (thesis eq. 6.2) of freezing and dropping against SGD and of
dropping against freezing, and the mean forward MMACs per sample over the epochs (Table
6.9). dT* corrects each run's time for the machine's speed drift between runs, measured
on the warm-up epochs (identical work in all strategies); dT cpu uses process CPU time
instead of wall time (runs that recorded it). Writes ``OUT/bench.json`` and, per
configuration, ``OUT/<model>_<data>.png``: forward MACs, parameters and seconds per epoch.
The load average of the machine is printed with every configuration: on a shared CPU,
compare ratios within a row, not absolute times across rows.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Any

import torch

from tracker_core.layerdrop.cli import DEFAULT_DATA_ROOT, DEFAULT_LR, make_model, prepare
from tracker_core.layerdrop.data import DataUnavailable
from tracker_core.layerdrop.train import TrainConfig, TrainResult, train

DEFAULT_CONFIGS = "vgg11:mnist,resnet18:mnist,vgg11:animal,resnet18:animal"


def run_config(model: str, data: str, args: argparse.Namespace) -> dict[str, Any]:
    split = prepare(model, data, args.data_root, args.max_train, args.max_test)
    base = dict(
        epochs=args.epochs,
        warmup=args.warmup,
        lr=DEFAULT_LR[model],
        batch_size=args.batch_size,
        seed=args.seed,
    )
    load_before = os.getloadavg()
    results: dict[str, TrainResult] = {}
    runs = ["sgd", "drop", "freeze"] + (["drop_nomedian"] if args.ablate_median else [])
    for run in runs:
        strategy = "drop" if run == "drop_nomedian" else run
        schedule = None
        if strategy == "freeze" and not args.freeze_rule:
            schedule = results["drop"].dropped_at
        net = make_model(model, split, None, args.seed)
        config = TrainConfig(
            strategy=strategy,  # type: ignore[arg-type]
            schedule=schedule,
            median_rule=run != "drop_nomedian",
            **base,  # type: ignore[arg-type]
        )
        results[run] = train(net, split, config)
        r = results[run]
        print(
            f"  {model} {data} {strategy}: {r.time_s:.1f}s acc {r.accuracy:.2f}% "
            f"dropped_at {r.dropped_at}",
            flush=True,
        )
    return {
        "model": model,
        "data": data,
        "train_samples": len(split.train),
        "test_samples": len(split.test),
        "load_before": load_before,
        "load_after": os.getloadavg(),
        "results": {k: v.to_json() for k, v in results.items()},
    }


def delta_t(t_ref: float, t: float) -> float:
    """Thesis eq. 6.2: percentage of ``t_ref`` saved."""
    return 100.0 * (t_ref - t) / t_ref if t_ref > 0 else 0.0


def mean_macs(result: dict[str, Any]) -> float:
    log = result["log"]
    return sum(e["forward_macs"] for e in log) / max(len(log), 1) / 1e6


def warmup_factor(ref: dict[str, Any], run: dict[str, Any]) -> float:
    """Machine-speed drift between two runs, from their identical warm-up epochs.

    Epochs ``1..e1`` do exactly the same work in every strategy (same weights, batches and
    updates; no statistics yet), so the ratio of their durations is how much faster or
    slower the shared machine ran ``run`` than ``ref``. Multiplying ``run``'s time by it
    removes that first-order drift (reported beside the raw numbers, never instead).
    """
    w = ref["warmup"]
    t_ref = sum(e["seconds"] for e in ref["log"][:w])
    t_run = sum(e["seconds"] for e in run["log"][:w])
    return t_ref / t_run if t_run > 0 else 1.0


def normalised_time(ref: dict[str, Any], run: dict[str, Any]) -> float:
    return float(run["time_s"]) * warmup_factor(ref, run)


def table(rows: list[dict[str, Any]]) -> str:
    """Thesis Tables 6.7/6.8 (+ 6.9's MACs). dT: eq. 6.2; dT*: warm-up-normalised."""
    cols = [
        "network", "data", "SGD T (s)", "SGD A (%)", "Freeze T", "Freeze A", "Freeze dT (%)",
        "Freeze dT* (%)", "Drop T", "Drop A", "Drop dT (%)", "Drop dT* (%)",
        "Drop vs Freeze dT* (%)", "MMAC SGD", "MMAC Drop", "dMAC (%)", "load avg",
    ]  # fmt: skip
    has_cpu = all("cpu_s" in r for row in rows for r in row["results"].values())
    if has_cpu:
        cols += ["Freeze dT cpu (%)", "Drop dT cpu (%)"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for row in rows:
        r = row["results"]
        s, f, d = r["sgd"], r["freeze"], r["drop"]
        t_s, t_f, t_d = s["time_s"], f["time_s"], d["time_s"]
        n_f, n_d = normalised_time(s, f), normalised_time(s, d)
        m_s, m_d = mean_macs(s), mean_macs(d)
        cells = [
            row["model"], row["data"], f"{t_s:.1f}", f"{s['accuracy']:.2f}", f"{t_f:.1f}",
            f"{f['accuracy']:.2f}", f"{delta_t(t_s, t_f):.1f}", f"{delta_t(t_s, n_f):.1f}",
            f"{t_d:.1f}", f"{d['accuracy']:.2f}", f"{delta_t(t_s, t_d):.1f}",
            f"{delta_t(t_s, n_d):.1f}", f"{delta_t(n_f, n_d):.1f}", f"{m_s:.2f}", f"{m_d:.2f}",
            f"{delta_t(m_s, m_d):.1f}",
            f"{row['load_before'][0]:.1f}-{row['load_after'][0]:.1f}",
        ]  # fmt: skip
        if has_cpu:
            cells += [
                f"{delta_t(s['cpu_s'], f['cpu_s']):.1f}",
                f"{delta_t(s['cpu_s'], d['cpu_s']):.1f}",
            ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def schedules(rows: list[dict[str, Any]]) -> str:
    """When each unit was dropped, per configuration and drop run."""
    out = []
    for row in rows:
        for run in ("drop", "drop_nomedian"):
            if run in row["results"]:
                at = row["results"][run]["dropped_at"]
                text = ", ".join(f"{k}@{v}" for k, v in at.items()) or "nothing dropped"
                out.append(f"- {row['model']} {row['data']} {run}: {text}")
    return "\n".join(out)


def ablation_table(rows: list[dict[str, Any]]) -> str:
    """Dropping without the median rule (eq. 5.4 alone) against the same SGD run."""
    lines = [
        "| network | data | SGD T (s) | SGD A (%) | Drop T | Drop A | Drop dT* (%) "
        "| no-median T | no-median A | no-median dT (%) | no-median dT* (%) |",
        "|" + "---|" * 11,
    ]
    for row in rows:
        r = row["results"]
        if "drop_nomedian" not in r:
            continue
        s, d, n = r["sgd"], r["drop"], r["drop_nomedian"]
        lines.append(
            f"| {row['model']} | {row['data']} | {s['time_s']:.1f} | {s['accuracy']:.2f} "
            f"| {d['time_s']:.1f} | {d['accuracy']:.2f} "
            f"| {delta_t(s['time_s'], normalised_time(s, d)):.1f} "
            f"| {n['time_s']:.1f} | {n['accuracy']:.2f} | {delta_t(s['time_s'], n['time_s']):.1f} "
            f"| {delta_t(s['time_s'], normalised_time(s, n)):.1f} |"
        )
    return "\n".join(lines)


def plot(row: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    colors = {"sgd": "tab:red", "freeze": "tab:blue", "drop": "tab:green", "drop_nomedian": "k"}
    for strategy, res in row["results"].items():
        epochs = [e["epoch"] for e in res["log"]]
        axes[0].plot(
            epochs,
            [e["forward_macs"] / 1e6 for e in res["log"]],
            "o-",
            color=colors[strategy],
            label=strategy,
        )
        axes[1].plot(
            epochs,
            [e["forward_params"] / 1e3 for e in res["log"]],
            "o-",
            color=colors[strategy],
            label=strategy,
        )
        axes[2].plot(
            epochs, [e["seconds"] for e in res["log"]], "o-", color=colors[strategy], label=strategy
        )
        if strategy.startswith("drop"):
            axes[2].plot(
                epochs,
                [e["cache_seconds"] for e in res["log"]],
                "*--",
                color=colors[strategy],
                label=f"{strategy}: caching",
            )
    titles = ("forward MMAC / sample", "parameters in the forward pass (k)", "seconds / epoch")
    for ax, title in zip(axes, titles, strict=True):
        ax.set_title(title)
        ax.set_xlabel("epoch")
        ax.grid(alpha=0.3)
    axes[0].legend()
    axes[2].legend()
    fig.suptitle(f"{row['model']} on {row['data']}")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def print_tables(rows: list[dict[str, Any]]) -> None:
    print(table(rows))
    print()
    print(schedules(rows))
    if any("drop_nomedian" in row["results"] for row in rows):
        print()
        print(ablation_table(rows))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--configs", default=DEFAULT_CONFIGS, help="model:data,model:data,...")
    p.add_argument("--epochs", type=int, default=12)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--batch-size", type=int, default=128)
    p.add_argument("--max-train", type=int, default=1500)
    p.add_argument("--max-test", type=int, default=1000)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--freeze-rule", action="store_true", help="freeze decides by itself")
    p.add_argument("--ablate-median", action="store_true", help="also drop without the median rule")
    p.add_argument("--data-root", type=Path, default=DEFAULT_DATA_ROOT)
    p.add_argument("--out", type=Path, default=Path("out/layerdrop"))
    p.add_argument("--from-json", type=Path, default=None, help="only re-print a saved run")
    args = p.parse_args()
    if args.from_json is not None:
        saved = json.loads(args.from_json.read_text())
        print_tables(saved["rows"])
        return 0
    torch.set_num_threads(args.threads)
    print(
        f"threads {args.threads}, seed {args.seed}, epochs {args.epochs} "
        f"(warm-up {args.warmup}), load average {os.getloadavg()}",
        flush=True,
    )
    start = time.perf_counter()
    rows = []
    for item in args.configs.split(","):
        model, data = item.split(":")
        try:
            rows.append(run_config(model, data, args))
        except DataUnavailable as exc:
            print(f"skipped {item}: {exc}")
            continue
        plot(rows[-1], args.out / f"{model}_{data}.png")
    args.out.mkdir(parents=True, exist_ok=True)
    meta = {
        "args": {k: str(v) for k, v in vars(args).items()},
        "wall_s": time.perf_counter() - start,
    }
    (args.out / "bench.json").write_text(json.dumps({**meta, "rows": rows}, indent=1))
    print_tables(rows)
    print(f"wall {meta['wall_s']:.0f}s; load average now {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
