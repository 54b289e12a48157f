"""``timr``: the command line.

    timr track SOURCE [--box x,y,w,h] [--start-frame N] [--mode mt|st] [--weights FILE]
               [--seed S] [--max-frames N] --out DIR [--rrd FILE]
    timr eval --root DIR [--root DIR ...] [--trackers timr-mt,timr-st,csrt,kcf] [--seeds N]
              [--jobs N] [--ray ADDRESS|auto] [--max-frames N] [--weights FILE]
              [--folds K] [--nano-dir DIR] [--protocol otb|vot|both] --out DIR
    timr compare A B [--tracker NAME] [--tracker-b NAME] [--seeds 0,1,2] [--flip AUC]
                     [--workflow NAME] [--workflow-b NAME]

SOURCE is a sequence folder (OTB, UAV123, TC-128, VOT layouts), a video file, or ``demo``
(the built-in synthetic sequence). ``--box`` is in 0-based pixels (top-left x, y and size,
as drawn on the image); without it the source's ground truth on the start frame is used.
Writes ``boxes.txt`` (OTB text format: 1-based x,y,w,h, one line per frame from the start
frame), ``trace.jsonl`` (tracker_core.trace) and ``summary.json``; with ``--rrd FILE`` also
a Rerun recording of the run (the app's adapter, app.recording, imported only then).

``eval`` benchmarks trackers (tracker_core.peers: timr-mt, timr-st, csrt, kcf, mil, nano)
on every sequence under the roots (tracker_core.evaluation): per-run results in
``DIR/results/``, ``DIR/summary.json``, ``DIR/success.png``, ``DIR/precision.png``.
Reruns skip the runs already done. ``--folds K`` cross-validates (tracker_core.folds):
``--weights`` names each fold's checkpoint with ``{fold}``.

``compare`` pairs two ``eval`` results (their ``--out`` folders or summary.json files) run
by run (tracker_core.compare): per-sequence and per-seed differences, a bootstrap interval
of the mean difference, and the runs that flipped. Given two annotation-effort JSONs
(bench/annotation_effort.py) it compares corrections per 100 frames of one ``--workflow``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import sys
import time
from collections.abc import Sequence as Seq
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from tracker_core.boxes import Box, iou_cxcywh, xywh_to_cxcywh
from tracker_core.compare import (
    FLIP_AUC,
    FLIP_CORRECTIONS,
    CompareError,
    compare,
    compare_effort,
    format_comparison,
    format_effort_comparison,
    load_summary,
    summary_kind,
)
from tracker_core.datasets import Sequence, SequenceError, load_sequences, write_otb_boxes
from tracker_core.evaluation import PROTOCOLS, EvalConfig, format_table, run_evaluation
from tracker_core.params import TrackerParams, add_variant_arguments, with_overrides
from tracker_core.peers import PEERS
from tracker_core.runner import boxes_xywh, create_tracker, trace_header, track_sequence
from tracker_core.synthetic import SyntheticConfig, make_sequence
from tracker_core.trace import FrameTrace, TraceHeader, TraceWriter
from tracker_core.training.cli import add_parser as add_train_parser
from tracker_core.training.cli import add_soup_parser

log = logging.getLogger("timr")


def parse_box(text: str) -> Box:
    try:
        x, y, w, h = (float(v) for v in text.replace(" ", "").split(","))
        return Box.from_xywh(x, y, w, h)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"--box wants x,y,w,h with w, h > 0: {exc}") from None


def demo_sequence(seed: int = 0) -> Sequence:
    """The synthetic demo: 640x480, 150 frames, all perturbations on."""
    return make_sequence(SyntheticConfig(seed=seed)).to_sequence("demo")


def open_source(source: str) -> Sequence:
    if source == "demo":
        return demo_sequence()
    sequences = load_sequences(source)
    if len(sequences) > 1:
        names = ", ".join(s.name for s in sequences)
        log.info("%s holds %d targets (%s): tracking the first", source, len(sequences), names)
    return sequences[0]


def _initial_box(seq: Sequence, box: Box | None, start: int) -> Box:
    if box is not None:
        return box
    gt = seq.groundtruth[start]
    if not np.isfinite(gt).all():
        raise SystemExit(f"{seq.name}: no ground truth on frame {start}; pass --box x,y,w,h")
    return Box.from_xywh(*gt)


def _check_box_in_frame(box: Box, seq: Sequence) -> None:
    x1, y1, x2, y2 = box.to_xyxy()
    if x2 <= 0 or y2 <= 0 or x1 >= seq.width or y1 >= seq.height:
        raise SystemExit(f"--box {box.to_xywh()} lies outside the {seq.width}x{seq.height} frame")


def summarise(
    seq: Sequence, frames: list[FrameTrace], start: int, seconds: float
) -> dict[str, object]:
    tracked = frames[1:]  # the first frame is initialisation, not tracking
    summary: dict[str, object] = {
        "sequence": seq.name,
        "frames": len(frames),
        "start_frame": start,
        "fps": len(tracked) / seconds if seconds > 0 and tracked else 0.0,
        "init_seconds": frames[0].timings.total if frames else 0.0,
        "mean_iterations": float(np.mean([f.n_iterations for f in tracked])) if tracked else 0.0,
        "failures": int(sum(f.failed for f in tracked)),
        "redetections": int(sum(f.redetection is not None for f in tracked)),
    }
    gt = seq.groundtruth[start : start + len(frames)]
    valid = np.isfinite(gt).all(axis=1)
    if valid[1:].any():
        iou = iou_cxcywh(np.array([f.box for f in frames]), xywh_to_cxcywh(np.nan_to_num(gt)))
        iou = iou[1:][valid[1:]]
        thresholds = np.linspace(0, 1, 21)
        summary["mean_iou"] = float(iou.mean())
        summary["auc"] = float(np.mean([(iou > t).mean() for t in thresholds]))
    return summary


def cmd_track(args: argparse.Namespace) -> int:
    try:
        seq = open_source(args.source)
    except SequenceError as exc:
        raise SystemExit(str(exc)) from None
    box = _initial_box(seq, args.box, args.start_frame)
    _check_box_in_frame(box, seq)
    try:
        params = with_overrides(TrackerParams(mode=args.mode), args.set)
        setup = create_tracker(args.mode, args.weights, args.seed, params, args.backbone)
    except ValueError as exc:
        raise SystemExit(f"timr track: {exc}") from None
    threads = args.threads or torch.get_num_threads()
    torch.set_num_threads(threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    header = trace_header(
        setup, source=str(args.source), start_frame=args.start_frame, threads=threads
    )
    frames: list[FrameTrace] = []
    n = len(seq) - args.start_frame
    if args.max_frames is not None:
        n = min(n, args.max_frames)
    recording = _open_recording(args.rrd, header, seq) if args.rrd is not None else None
    if recording is not None:
        seq = recording.sequence  # the same frames, shown to the recorder as they are read
    bar = tqdm(total=n, unit="frame", desc=f"{seq.name} [{args.mode}]", disable=args.quiet)
    t_track = 0.0
    with TraceWriter(out / "trace.jsonl", header) as writer, recording or contextlib.nullcontext():
        for ft in track_sequence(setup.tracker, seq, box, args.start_frame, args.max_frames):
            frames.append(ft)
            writer.write(ft)
            if recording is not None:
                recording.log(ft)
            if len(frames) > 1:
                t_track += ft.timings.total
            bar.update(1)
            bar.set_postfix(conf=f"{ft.confidence:.2f}", it=ft.n_iterations)
    bar.close()
    write_otb_boxes(out / "boxes.txt", boxes_xywh(frames))
    summary = summarise(seq, frames, args.start_frame, t_track)
    summary.update(
        {"mode": args.mode, "seed": args.seed, "weights": setup.weights, "threads": threads}
    )
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    line = (
        f"{seq.name}: {summary['frames']} frames, {summary['fps']:.1f} fps, "
        f"{summary['mean_iterations']:.2f} iterations/frame, "
        f"{summary['failures']} failures"
    )
    if "auc" in summary:
        line += f", AUC {summary['auc']:.3f}, mean IoU {summary['mean_iou']:.3f}"
    print(line)
    print(f"wrote {out / 'boxes.txt'}, {out / 'trace.jsonl'}, {out / 'summary.json'}")
    if args.rrd is not None:
        print(f"wrote {args.rrd} (Rerun recording)")
    return 0


def _open_recording(path: Path, header: TraceHeader, seq: Sequence) -> Any:
    """`--rrd FILE`: Rerun lives in the app layer, imported only here (as `serve` is)."""
    from app.recording.recorder import SequenceRecording

    return SequenceRecording(path, header, seq)


def parse_trackers(text: str) -> tuple[str, ...]:
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    unknown = [n for n in names if n not in PEERS]
    if unknown or not names:
        raise argparse.ArgumentTypeError(
            f"unknown tracker(s) {', '.join(unknown) or '(none given)'}; "
            f"known trackers: {', '.join(PEERS)}"
        )
    return names


def cmd_eval(args: argparse.Namespace) -> int:
    try:
        # only a --set makes a variant: without one the run keeps EvalConfig's default
        variant: dict[str, Any] = (
            {"timr_params": with_overrides(TrackerParams(), args.set)} if args.set else {}
        )
        config = EvalConfig(
            roots=tuple(args.root),
            trackers=args.trackers,
            out=args.out,
            seeds=args.seeds,
            protocol=args.protocol,
            max_frames=args.max_frames,
            weights=args.weights,
            folds=args.folds,
            nano_dir=args.nano_dir,
            jobs=args.jobs,
            ray_address=args.ray,
            backbone=args.backbone,
            threads=args.threads,
            progress=not args.quiet,
            **variant,
        )
        result = run_evaluation(config)
    except (SequenceError, ValueError, RuntimeError) as exc:
        raise SystemExit(f"timr eval: {exc}") from None
    print(format_table(result.summary))
    print(
        f"{result.computed} runs done now, {result.skipped} already done; "
        f"wrote {args.out / 'summary.json'}"
    )
    if result.errors:
        for key, error in sorted(result.errors.items()):
            print(f"failed: {key}: {error}", file=sys.stderr)
        return 1
    return 0


def _add_eval(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    ev = sub.add_parser("eval", help="benchmark trackers on dataset roots (OTB / VOT protocols)")
    ev.add_argument(
        "--root",
        type=Path,
        action="append",
        required=True,
        help="dataset root (OTB, UAV123, TC-128, VOT, GOT-10k, LaSOT layouts); repeatable",
    )
    ev.add_argument(
        "--trackers",
        type=parse_trackers,
        default=("timr-mt", "timr-st", "csrt", "kcf"),
        help=f"comma-separated, from: {', '.join(PEERS)} (default: timr-mt,timr-st,csrt,kcf)",
    )
    ev.add_argument("--seeds", type=int, default=1, help="seeds per stochastic tracker (TIMR, MIL)")
    ev.add_argument("--jobs", type=int, default=1, help="local worker processes")
    ev.add_argument(
        "--ray",
        default=None,
        metavar="ADDRESS",
        help="run on a Ray cluster: its address, 'auto' (running cluster) or 'local'",
    )
    ev.add_argument(
        "--max-frames", type=int, default=None, help="frames per sequence from the start"
    )
    ev.add_argument(
        "--weights",
        type=Path,
        default=None,
        help="TIMR checkpoint (.pt), or 'random' (no offline training); default: shipped model",
    )
    ev.add_argument(
        "--folds",
        type=int,
        default=None,
        metavar="K",
        help="cross-validate: --weights names each fold's checkpoint with {fold} "
        "(e.g. 'cv/mt_f{fold}.pt', from `timr train --fold I/K`), and each sequence is "
        "tracked with the weights of the fold that held it out",
    )
    ev.add_argument("--nano-dir", type=Path, default=None, help="NanoTrack ONNX files")
    ev.add_argument("--protocol", choices=tuple(PROTOCOLS), default="otb")
    ev.add_argument("--out", type=Path, required=True)
    ev.add_argument("--quiet", action="store_true", help="no progress bar")
    add_variant_arguments(
        ev, "torch threads per run (recorded with the results; default: cores / jobs)"
    )
    ev.set_defaults(func=cmd_eval)


def parse_seeds(text: str) -> tuple[int, ...]:
    try:
        seeds = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"--seeds wants integers like 0,1,2: {text!r}") from None
    if not seeds:
        raise argparse.ArgumentTypeError("--seeds names no seed")
    return seeds


def cmd_compare(args: argparse.Namespace) -> int:
    try:
        a, b = load_summary(args.a), load_summary(args.b)
        if summary_kind(a, b) == "effort":
            text = _compare_effort(a, b, args)
        else:
            text = _compare_eval(a, b, args)
    except CompareError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(text)
    return 0


def _compare_eval(a: dict[str, Any], b: dict[str, Any], args: argparse.Namespace) -> str:
    if args.workflow or args.workflow_b:
        raise CompareError(
            "--workflow is for annotation-effort JSONs: these are `timr eval` results"
        )
    flip = FLIP_AUC if args.flip is None else args.flip
    result = compare(a, b, args.tracker, args.tracker_b or args.tracker, args.seeds, flip)
    return format_comparison(result, str(args.a), str(args.b))


def _compare_effort(a: dict[str, Any], b: dict[str, Any], args: argparse.Namespace) -> str:
    if args.tracker or args.tracker_b:
        raise CompareError(
            "--tracker is for `timr eval` results: these are annotation-effort JSONs"
        )
    flip = FLIP_CORRECTIONS if args.flip is None else args.flip
    result = compare_effort(a, b, args.workflow, args.workflow_b or args.workflow, args.seeds, flip)
    return format_effort_comparison(result, str(args.a), str(args.b))


def _add_compare(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    cp = sub.add_parser(
        "compare", help="pair two `timr eval` results (or effort JSONs) run by run: is B ahead?"
    )
    cp.add_argument(
        "a", type=Path, help="`timr eval --out` folder (or its summary.json), or an effort JSON"
    )
    cp.add_argument("b", type=Path, help="the other one")
    cp.add_argument(
        "--tracker", default=None, help="tracker to compare (needed if A holds several)"
    )
    cp.add_argument("--tracker-b", default=None, help="B's tracker, if not the same as A's")
    cp.add_argument("--seeds", type=parse_seeds, default=None, help="only these seeds (e.g. 3,4,5)")
    cp.add_argument(
        "--workflow", default=None, help="effort JSONs: workflow to compare (if A holds several)"
    )
    cp.add_argument("--workflow-b", default=None, help="B's workflow, if not the same as A's")
    cp.add_argument(
        "--flip",
        type=float,
        default=None,
        help=f"change of one run counted as a flip: AUC ({FLIP_AUC}), or for effort JSONs "
        f"corrections ({FLIP_CORRECTIONS:g})",
    )
    cp.set_defaults(func=cmd_compare)


def serve(argv: Seq[str]) -> int:
    """`timr serve ...`: the web layer lives in `app`, imported only here."""
    from app.server import main as serve_main

    return serve_main(argv)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="timr", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="command", required=True)
    # Listed for --help only: main() hands `serve` and its arguments to the app.
    sub.add_parser("serve", help="the web app (see `timr serve --help`)", add_help=False)
    track = sub.add_parser("track", help="track one target through a video or sequence")
    track.add_argument("source", help="sequence folder, video file, or 'demo'")
    track.add_argument(
        "--box",
        type=parse_box,
        default=None,
        help="initial box x,y,w,h (0-based pixels); default: ground truth",
    )
    track.add_argument("--start-frame", type=int, default=0)
    track.add_argument("--mode", choices=("mt", "st"), default="mt")
    track.add_argument(
        "--weights",
        type=Path,
        default=None,
        help="checkpoint (.pt), or 'random'; default: the shipped model",
    )
    track.add_argument("--seed", type=int, default=0)
    track.add_argument("--max-frames", type=int, default=None)
    track.add_argument("--out", type=Path, required=True)
    track.add_argument(
        "--rrd", type=Path, default=None, help="also write a Rerun recording (.rrd) to FILE"
    )
    track.add_argument("--quiet", action="store_true", help="no progress bar")
    add_variant_arguments(track, "torch threads (recorded in the trace; default: torch's)")
    track.set_defaults(func=cmd_track)
    _add_eval(sub)
    _add_compare(sub)
    add_train_parser(sub)
    add_soup_parser(sub)
    from tracker_core.layerdrop.cli import add_parser as add_fasttrain

    add_fasttrain(sub)
    return parser


def main(argv: Seq[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["serve"]:
        return serve(argv[1:])
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    args = build_parser().parse_args(argv)
    start = time.perf_counter()
    try:
        code = int(args.func(args))
    except KeyboardInterrupt:
        print(
            "interrupted: the trace written so far is complete up to the last frame",
            file=sys.stderr,
        )
        return 130
    log.debug("done in %.1fs", time.perf_counter() - start)
    return code


if __name__ == "__main__":
    sys.exit(main())
