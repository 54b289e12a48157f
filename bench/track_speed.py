"""Tracking speed and where the frame time goes, MT vs ST in the same run.

    python bench/track_speed.py [--root ../shared/data/eval] [--sequences A,B] [--max-frames N]
                                [--seed S] [--json OUT]

Runs TIMR-MT and TIMR-ST (same weights, seed, frames) on the synthetic demo and on the
sequences of ``--root`` (skipped with a message when it is absent), and prints per run:
fps, mean iterations per frame, failures, AUC, and the mean per-frame time split from the
trace's timings (backbone features / refinement heads / re-detection / memory / updates).
Ratios are MT against ST measured in the same process, which is what to compare: absolute
times on these machines are noisy.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from app.cli import demo_sequence, summarise
from tracker_core.boxes import Box
from tracker_core.datasets import Sequence, find_sequences
from tracker_core.runner import create_tracker, track_sequence

STAGES = ("features", "refine", "redetect", "memory", "update", "total")


def run(seq: Sequence, mode: str, seed: int, max_frames: int | None) -> dict[str, object]:
    setup = create_tracker(mode, None, seed)  # type: ignore[arg-type]
    start = int(np.flatnonzero(np.isfinite(seq.groundtruth).all(axis=1))[0])
    box = Box.from_xywh(*seq.groundtruth[start])
    t0 = time.perf_counter()
    frames = list(track_sequence(setup.tracker, seq, box, start, max_frames))
    wall = time.perf_counter() - t0
    tracked = frames[1:]
    summary = summarise(seq, frames, start, sum(f.timings.total for f in tracked))
    split = {s: float(np.mean([getattr(f.timings, s) for f in tracked]) * 1000) for s in STAGES}
    summary.update({"mode": mode, "wall_s": wall, "ms_per_frame": split})
    return summary


def main() -> int:
    here = Path(__file__).resolve().parent
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=here.parent.parent / "shared/data/eval")
    parser.add_argument("--sequences", default="", help="comma-separated names (default all)")
    parser.add_argument("--max-frames", type=int, default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()

    sequences = [demo_sequence()]
    if args.root.is_dir():
        wanted = {s for s in args.sequences.split(",") if s}
        sequences += [s for s in find_sequences(args.root) if not wanted or s.name in wanted]
    else:
        print(f"{args.root} not found: only the synthetic demo is measured", file=sys.stderr)
    results = []
    head = f"{'sequence':<12}{'mode':<5}{'fps':>6}{'iter':>7}{'fail':>6}{'AUC':>7}   ms/frame: "
    print(head + "  ".join(f"{s[:6]:>6}" for s in STAGES))
    for seq in sequences:
        for mode in ("mt", "st"):
            r = run(seq, mode, args.seed, args.max_frames)
            results.append(r)
            ms = r["ms_per_frame"]
            assert isinstance(ms, dict)
            print(
                f"{seq.name:<12}{mode:<5}{r['fps']:>6.1f}{r['mean_iterations']:>7.2f}"
                f"{r['failures']:>6}{r.get('auc', float('nan')):>7.3f}   ms/frame: "
                + "  ".join(f"{ms[s]:>6.1f}" for s in STAGES),
                flush=True,
            )
    for mode in ("mt", "st"):
        rs = [r for r in results if r["mode"] == mode]
        print(
            f"mean {mode}: fps {np.mean([r['fps'] for r in rs]):.2f}, iterations "
            f"{np.mean([r['mean_iterations'] for r in rs]):.2f}, AUC "
            f"{np.mean([r.get('auc', np.nan) for r in rs]):.3f}"
        )

    def mean(mode: str, key: str) -> float:
        return float(np.mean([r[key] for r in results if r["mode"] == mode]))

    print(
        f"MT/ST ratios: fps {mean('mt', 'fps') / mean('st', 'fps'):.2f}, iterations "
        f"{mean('mt', 'mean_iterations') / max(mean('st', 'mean_iterations'), 1e-9):.2f}"
    )
    if args.json:
        args.json.write_text(
            json.dumps(
                {"seed": args.seed, "max_frames": args.max_frames, "results": results}, indent=2
            )
            + "\n"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
