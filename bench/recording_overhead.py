"""What recording a run in Rerun costs: tracking fps with and without the recorder, and
bytes per frame.

Paired and interleaved, so that load from other processes hits both sides alike: two
trackers with the same seed step through the same in-memory frames, alternating frame by
frame (and which of the two goes first); one of them also hands every frame to a
:class:`app.recording.recorder.TraceRecorder`, exactly as the app's worker does (JPEG, boxes,
probabilities, events, flushes). Reported: the ratio of total seconds (recording / plain)
over the tracked frames (the initialisation frame is training and left out), per repetition
and its median, the recorder's own time per frame, and the file's bytes per frame.

    .venv/bin/python bench/recording_overhead.py [--frames 30] [--reps 3] [--size 640x480]
        [--jpeg-quality 80] [--threads 1] [--out out/bench/recording.rrd]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

from app.recording.recorder import RecordingOptions, RunContext, TraceRecorder, encode_jpeg
from tracker_core.boxes import Box
from tracker_core.runner import create_tracker, trace_header
from tracker_core.synthetic import SyntheticConfig, make_sequence


def one_repetition(
    frames: np.ndarray, box: Box, seed: int, options: RecordingOptions, out: Path, flip: bool
) -> dict[str, float]:
    plain = create_tracker("mt", None, seed).tracker
    setup = create_tracker("mt", None, seed)
    recorded = setup.tracker
    recorder = TraceRecorder(
        out, trace_header(setup, "bench"), RunContext("benchbenchbench"), options
    )
    t_plain = t_rec = t_log = 0.0
    try:
        for i, frame in enumerate(frames):
            order = (0, 1) if (i % 2 == 0) != flip else (1, 0)
            for side in order:
                t0 = time.perf_counter()
                if side == 0:
                    _ = plain.initialize(frame, box, i) if i == 0 else plain.track(frame, i)
                    dt = time.perf_counter() - t0
                    if i:
                        t_plain += dt
                else:
                    ft = recorded.initialize(frame, box, i) if i == 0 else recorded.track(frame, i)
                    t1 = time.perf_counter()
                    recorder.log_frame(ft, frame)
                    t2 = time.perf_counter()
                    if i:
                        t_rec += t2 - t0
                        t_log += t2 - t1
    finally:
        recorder.close()
    n = len(frames) - 1
    return {
        "ratio": t_rec / t_plain,
        "plain_fps": n / t_plain,
        "recorded_fps": n / t_rec,
        "recorder_ms_per_frame": 1e3 * t_log / n,
        "bytes_per_frame": out.stat().st_size / len(frames),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--jpeg-quality", type=int, default=RecordingOptions().jpeg_quality)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (the app's default)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("out/bench/recording.rrd"))
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    width, height = (int(v) for v in args.size.lower().split("x"))
    side = min(width, height)
    synthetic = make_sequence(
        SyntheticConfig(
            width=width,
            height=height,
            n_frames=args.frames,
            target_size=(0.1 * side, 0.25 * side),
        )
    )
    frames = synthetic.frames
    box = Box.from_xywh(*synthetic.groundtruth[0])
    options = RecordingOptions(jpeg_quality=args.jpeg_quality)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    jpeg_bytes = statistics.mean(len(encode_jpeg(f, args.jpeg_quality)) for f in frames)
    reps = []
    for r in range(args.reps):
        result = one_repetition(frames, box, args.seed, options, args.out, flip=bool(r % 2))
        reps.append(result)
        print(
            f"rep {r + 1}: recording/plain time ratio {result['ratio']:.3f} "
            f"(plain {result['plain_fps']:.2f} fps, recorded {result['recorded_fps']:.2f} fps), "
            f"recorder {result['recorder_ms_per_frame']:.1f} ms/frame, "
            f"{result['bytes_per_frame'] / 1024:.1f} KiB/frame",
            flush=True,
        )
    ratio = statistics.median(r["ratio"] for r in reps)
    summary = {
        "frames": args.frames,
        "size": f"{width}x{height}",
        "reps": args.reps,
        "torch_threads": args.threads,
        "jpeg_quality": args.jpeg_quality,
        "median_time_ratio": ratio,
        "fps_overhead_percent": 100.0 * (1.0 - 1.0 / ratio),
        "recorder_ms_per_frame": statistics.median(r["recorder_ms_per_frame"] for r in reps),
        "bytes_per_frame": reps[-1]["bytes_per_frame"],
        "jpeg_bytes_per_frame": jpeg_bytes,
        "reps_detail": reps,
    }
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
