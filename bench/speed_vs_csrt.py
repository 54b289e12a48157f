"""TIMR-MT speed against OpenCV CSRT on the same frames, and where TIMR's frame time goes.

    python bench/speed_vs_csrt.py [--root ../shared/data/train] [--sequences A,B]
                                  [--max-frames 80] [--repeats 3] [--mode mt] [--seed 0]
                                  [--threads N] [--weights FILE|random] [--backbone NAME]
                                  [--set KEY=VALUE ...] [--json OUT]

Every sequence's frames are decoded once, before any timing, then TIMR (online updates on;
the shipped model and default TrackerParams unless told) and CSRT track exactly those
frames, one after the other, in every repetition (the order alternates between
repetitions). With ``update_lag > 0`` (the default) TIMR's online updates train on a second
thread: the stage times are the tracking thread's, and the update thread's training time
per frame is printed beside them. fps counts ``track`` calls only (initialisation
excluded), timed the same way for both (wall clock around the call). The machine may be
shared: absolute fps moves with the load, so each repetition prints the load average
beside its numbers and the summary gives the median of the paired ratios.

Without ``--root`` on disk (default ``../shared/data/train``, the tuning sequences) it says
so and measures the synthetic demo alone.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from app.cli import demo_sequence
from tracker_core.boxes import Box
from tracker_core.datasets import Sequence, find_sequences
from tracker_core.params import TrackerParams, with_overrides
from tracker_core.peers import make_peer
from tracker_core.runner import create_tracker
from tracker_core.trace import FrameTrace

STAGES = (
    "features",
    "propose",
    "refine",
    "redetect",
    "recheck",
    "memory",
    "regress",
    "update",
    "total",
)
TUNING = ("Dog1", "Toy", "person11", "Bird2", "Surfer", "boat1")


@dataclass
class Clip:
    name: str
    frames: list[np.ndarray]
    box_xywh: np.ndarray


def load_clip(seq: Sequence, max_frames: int) -> Clip:
    """The first ``max_frames`` frames from the first annotated one, decoded."""
    start = int(np.flatnonzero(np.isfinite(seq.groundtruth).all(axis=1))[0])
    frames = []
    for index, frame in seq.iter_frames(start):
        if index >= start + max_frames:
            break
        frames.append(np.ascontiguousarray(frame))
    return Clip(seq.name, frames, seq.groundtruth[start].astype(np.float64))


def run_timr(clip: Clip, args: argparse.Namespace) -> tuple[float, list[FrameTrace]]:
    """(seconds in track calls, traces of the tracked frames)."""
    params = with_overrides(TrackerParams(mode=args.mode), args.set)
    tracker = create_tracker(args.mode, args.weights, args.seed, params, args.backbone).tracker
    tracker.initialize(clip.frames[0], Box.from_xywh(*clip.box_xywh))
    traces, seconds = [], 0.0
    for frame in clip.frames[1:]:
        t0 = time.perf_counter()
        traces.append(tracker.track(frame))
        seconds += time.perf_counter() - t0
    return seconds, traces


def run_csrt(clip: Clip) -> float:
    """Seconds in CSRT's track calls (tracker_core.peers: BGR conversion included)."""
    peer = make_peer("csrt")
    peer.initialize(clip.frames[0], clip.box_xywh)
    return sum(peer.track(frame).seconds for frame in clip.frames[1:])


def load() -> str:
    return "/".join(f"{v:.1f}" for v in os.getloadavg())


def main() -> int:
    here = Path(__file__).resolve().parent
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=here.parent.parent / "shared/data/train")
    parser.add_argument("--sequences", default=",".join(TUNING), help="comma-separated names")
    parser.add_argument("--max-frames", type=int, default=80)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--mode", choices=("mt", "st"), default="mt")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    parser.add_argument("--weights", default=None, help="checkpoint or 'random' (default: shipped)")
    parser.add_argument("--backbone", default=None, help="trunk of --weights random")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    if args.root.is_dir():
        wanted = [s for s in args.sequences.split(",") if s]
        found = {s.name: s for s in find_sequences(args.root) if s.name in wanted}
        missing = [name for name in wanted if name not in found]
        if missing:
            print(f"not under {args.root}: {', '.join(missing)}", file=sys.stderr)
        sequences = [found[name] for name in wanted if name in found]
    else:
        print(f"{args.root} not found: measuring the synthetic demo only", file=sys.stderr)
        sequences = [demo_sequence()]
    if not sequences:
        print("no sequences to measure", file=sys.stderr)
        return 1
    clips = [load_clip(s, args.max_frames + 1) for s in sequences]
    n_frames = sum(len(c.frames) - 1 for c in clips)
    timr = f"timr-{args.mode}"
    print(
        f"{len(clips)} sequences ({', '.join(c.name for c in clips)}), {n_frames} tracked "
        f"frames per repetition, torch threads {torch.get_num_threads()}"
    )
    print(f"{'rep':<5}{'load 1/5/15 min':<17}{timr + ' fps':>12}{'csrt fps':>10}{'ratio':>8}")
    reps: list[dict[str, object]] = []
    for rep in range(args.repeats):
        load_before = load()
        timr_s, csrt_s, traces = 0.0, 0.0, []
        for clip in clips:
            if rep % 2 == 0:
                seconds, tr = run_timr(clip, args)
                csrt_s += run_csrt(clip)
            else:
                csrt_s += run_csrt(clip)
                seconds, tr = run_timr(clip, args)
            timr_s += seconds
            traces += tr
        split = {s: float(np.mean([getattr(f.timings, s) for f in traces]) * 1000) for s in STAGES}
        r = {
            "load_before": load_before,
            "load_after": load(),
            "timr_fps": n_frames / timr_s,
            "csrt_fps": n_frames / csrt_s,
            "ms_per_frame": split,
            "iterations": float(np.mean([f.n_iterations for f in traces])),
            "updates": int(sum(f.update is not None for f in traces)),
            # training done on the update thread (update_lag > 0), beside the frame times
            "update_thread_ms": float(
                sum(f.update.seconds for f in traces if f.update and f.update.lag_frames)
                / len(traces)
                * 1000
            ),
        }
        r["ratio"] = float(r["timr_fps"]) / float(r["csrt_fps"])  # type: ignore[arg-type]
        reps.append(r)
        print(
            f"{rep:<5}{r['load_after']:<17}{r['timr_fps']:>12.2f}{r['csrt_fps']:>10.1f}"
            f"{r['ratio']:>8.3f}",
            flush=True,
        )

    def med(key: str) -> float:
        return float(np.median([float(r[key]) for r in reps]))  # type: ignore[arg-type]

    print(
        f"median of {len(reps)}: {timr} {med('timr_fps'):.2f} fps, CSRT {med('csrt_fps'):.1f} fps,"
        f" ratio {med('ratio'):.3f} (load after the last repetition {reps[-1]['load_after']})"
    )
    ms = {s: float(np.median([r["ms_per_frame"][s] for r in reps])) for s in STAGES}  # type: ignore[index]
    total = ms["total"]
    rest = total - sum(ms[s] for s in STAGES[:-1])
    parts = [f"{s} {ms[s]:.1f} ({100 * ms[s] / total:.0f} %)" for s in STAGES[:-1]]
    print(f"{timr} ms/frame (median over repetitions): " + ", ".join(parts))
    print(f"  other (frame checks, trace) {rest:.1f}; total {total:.1f} ms")
    if med("update_thread_ms"):
        print(
            f"  plus {med('update_thread_ms'):.1f} ms/frame of update training on its own thread"
            " (update_lag; 'update' above is the tracking thread's wait for it)"
        )
    if args.json:
        payload = {
            "mode": args.mode,
            "seed": args.seed,
            "weights": args.weights,
            "backbone": args.backbone,
            "params": args.set,
            "max_frames": args.max_frames,
            "sequences": [c.name for c in clips],
            "threads": torch.get_num_threads(),
            "repetitions": reps,
        }
        args.json.write_text(json.dumps(payload, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
