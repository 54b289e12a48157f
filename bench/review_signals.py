"""What in a TIMR pass's trace predicts a wrong box: the data behind the review list's
ranking (``app/annotation/review.py``), collected offline, without the server.

    collect: .venv/bin/python bench/review_signals.py collect --root DIR --out FILE.jsonl
             [--sequences A,B] [--lookahead 30] [--seed 0]
    analyse: .venv/bin/python bench/review_signals.py analyse FILE.jsonl [--json OUT]

``collect`` runs the sequential annotator of ``bench/annotation_effort.py``'s ``segments``
workflow in its simplest form, on the tracker directly: a forward TIMR pass from the first
ground-truth box; at the first frame whose box has IoU < 0.5 with the ground truth the pass
goes on ``--lookahead`` more frames (so the wrong stretch after it is in the data too; the
first pass goes on to the end: what the ``review`` annotator sees first) and a new pass
starts there from the ground-truth box, learning from the nearest earlier
corrections (as the app's passes do: ``TrackerParams`` defaults, ``LEARN_KEYFRAMES``
keyframes). Each pass frame is one JSON line: the pass's start, the frame, its box and
refined box (xywh), confidence, failed, re-detected, iterations, unconverged, the first
iteration's confidence, and its IoU with the ground truth. ``--resume`` skips the
sequences already in the file.

``analyse`` computes every per-frame signal of :func:`app.annotation.review.pass_signals`
(the same code the app ranks with) on those passes, and for each the average precision for
"IoU < 0.5" over all frames, per sequence and pooled, and of the review list's score.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.annotation.merge import PassBox, iou  # noqa: E402
from tracker_core.datasets import find_sequences  # noqa: E402

IOU_OK = 0.5


def _pass_boxes(rows: list[dict[str, Any]]) -> dict[int, PassBox]:
    """A pass's dumped rows -> its boxes by frame, as the review list reads them."""
    return {
        r["frame"]: PassBox(
            tuple(r["box"]),
            float(r["confidence"]),
            bool(r["failed"]),
            bool(r["redetected"]),
            None if r["tracked_box"] is None else tuple(r["tracked_box"]),
        )
        for r in rows
    }


def _xywh(cxcywh: Any) -> list[float]:
    cx, cy, w, h = (float(v) for v in cxcywh)
    return [cx - w / 2, cy - h / 2, w, h]


def collect(args: argparse.Namespace) -> int:
    import torch

    from app.db import LEARN_KEYFRAMES
    from tracker_core.boxes import Box
    from tracker_core.runner import create_tracker

    torch.set_num_threads(1)
    done: set[str] = set()
    if args.resume and args.out.is_file():
        done = {json.loads(line)["seq"] for line in args.out.read_text().splitlines() if line}
    wanted = set(args.sequences.split(",")) if args.sequences else None
    with args.out.open("a") as out:
        for root in args.root:
            for seq in find_sequences(root):
                if seq.name in done or (wanted is not None and seq.name not in wanted):
                    continue
                gt = np.asarray(seq.groundtruth, dtype=np.float64)
                ok = np.isfinite(gt).all(axis=1) & (np.nan_to_num(gt[:, 2:]) > 0).all(axis=1)
                frames = [int(i) for i in np.flatnonzero(ok)]
                if not frames:
                    continue
                start = frames[0]
                keys: list[int] = []
                rows: list[dict[str, Any]] = []
                while start is not None:
                    setup = create_tracker("mt", None, args.seed)
                    tracker = setup.tracker
                    first_wrong: int | None = None
                    nxt: int | None = None
                    for index, frame in seq.iter_frames(start):
                        if index == start:
                            tracker.initialize(frame, Box.from_xywh(*gt[start]), index)
                            near = sorted(keys, key=lambda k: (abs(k - start), k))
                            near = near[:LEARN_KEYFRAMES]
                            if near:
                                tracker.learn_keyframes(
                                    [(seq.frame(k), Box.from_xywh(*gt[k])) for k in near]
                                )
                            continue
                        ft = tracker.track(frame, index)
                        box = _xywh(ft.box)
                        overlap = iou(box, gt[index]) if ok[index] else None
                        rows.append(
                            {
                                "seq": seq.name,
                                "start": start,
                                "first_pass": not keys,
                                "start_box": [float(v) for v in gt[start]],
                                "frame": index,
                                "box": box,
                                "tracked_box": None
                                if ft.tracked_box is None
                                else _xywh(ft.tracked_box),
                                "confidence": ft.confidence,
                                "failed": ft.failed,
                                "redetected": ft.redetection is not None,
                                "iterations": ft.n_iterations,
                                "unconverged": ft.unconverged,
                                "first_confidence": ft.iterations[0].confidence
                                if ft.iterations
                                else None,
                                "iou": overlap,
                            }
                        )
                        if first_wrong is None and overlap is not None and overlap < IOU_OK:
                            first_wrong = index
                        if (
                            keys  # the first pass runs to the end: the review list's first state
                            and first_wrong is not None
                            and index >= first_wrong + args.lookahead
                        ):
                            break
                    if first_wrong is not None:
                        keys.append(start)
                        nxt = first_wrong
                    start = nxt
                for r in rows:
                    out.write(json.dumps(r) + "\n")
                out.flush()
                n_pass = len({r["start"] for r in rows})
                print(f"{seq.name}: {n_pass} passes, {len(rows)} frames", flush=True)
    return 0


def average_precision(scores: list[float], labels: list[bool]) -> float:
    """AP of ranking by score (highest first) for the positive labels; ties broken
    pessimistically (negatives first), so a constant signal scores the base rate."""
    order = sorted(range(len(scores)), key=lambda i: (-scores[i], labels[i]))
    hits, total = 0, sum(labels)
    if total == 0:
        return float("nan")
    ap = 0.0
    for k, i in enumerate(order, 1):
        if labels[i]:
            hits += 1
            ap += hits / k
    return ap / total


def old_score(s: dict[str, float], threshold: float = 0.5) -> float:
    """The review list's score before this session, on one pass's frame (no
    disagreement: one pass): low confidence, re-detection, a jump."""
    c = 1.0 - s["doubt"] if not s["failed"] else 0.0
    score = 0.0
    if s["failed"]:
        score = 1.0
    elif s["redetected"]:
        score = 0.8
    if c < threshold:
        score = max(score, min(1.0, 0.5 + 0.5 * (threshold - c) / threshold))
    if s["jump"] > 0.5 or s["size_step"] > math.log(1.5):
        score = max(score, 0.6)
    return score


def fit_logistic(x: np.ndarray, y: np.ndarray, l2: float = 1.0, steps: int = 50) -> np.ndarray:
    """Weights (bias last) of an L2-regularised logistic regression (Newton's method)."""
    xb = np.hstack([x, np.ones((len(x), 1))])
    w = np.zeros(xb.shape[1])
    reg = l2 * np.eye(xb.shape[1])
    reg[-1, -1] = 0.0
    for _ in range(steps):
        p = 1 / (1 + np.exp(-(xb @ w)))
        grad = xb.T @ (p - y) + reg @ w
        hess = (xb * (p * (1 - p))[:, None]).T @ xb + reg + 1e-9 * np.eye(len(w))
        delta = np.linalg.solve(hess, grad)
        w -= delta
        if np.abs(delta).max() < 1e-8:
            break
    return w


def loso_ap(feats: dict[str, np.ndarray], names: list[str], y: np.ndarray, seqs: np.ndarray):
    """Leave-one-sequence-out: fit on the others, score the held-out one; pooled AP of the
    held-out scores, and the mean per-sequence AP."""
    x = np.stack([feats[n] for n in names], axis=1)
    scores = np.zeros(len(y))
    per = []
    for sq in np.unique(seqs):
        test = seqs == sq
        w = fit_logistic(x[~test], y[~test])
        scores[test] = x[test] @ w[:-1] + w[-1]
        if y[test].any():
            per.append(average_precision(list(scores[test]), list(y[test].astype(bool))))
    return average_precision(list(scores), list(y.astype(bool))), float(np.mean(per))


def list_level(
    passes: dict[tuple[str, int], list[dict[str, Any]]], review_list: Any, budget: float = 10.0
) -> dict[str, Any]:
    """The review list on each sequence's first pass (the ``review`` annotator's first
    state: one forward pass from the first box over the whole video): its top ``budget``
    items per 100 frames; how many of their frames are wrong (IoU < 0.5), and how many of
    the pass's wrong stretches (maximal runs of wrong frames) and wrong frames lie in a
    stretch one of them points into."""
    from app.annotation.merge import MergedBox

    out: dict[str, Any] = {}
    for (seq, start), rows in sorted(passes.items()):
        if rows[0].get("first_pass") is False or any(s == seq for s in out):
            continue
        rows = sorted(rows, key=lambda r: r["frame"])
        fwd = _pass_boxes(rows)
        track = {f: MergedBox(p.box, "forward") for f, p in fwd.items()}
        track[start] = MergedBox(tuple(rows[0]["start_box"]), "user")
        items = review_list(track, fwd, {}, {start})
        k = max(1, math.ceil(budget * (len(rows) + 1) / 100))
        top = items[:k]
        ious = {r["frame"]: r["iou"] for r in rows}
        wrong = {f for f, v in ious.items() if v is not None and v < IOU_OK}
        stretches: list[list[int]] = []
        for f in sorted(wrong):
            if stretches and stretches[-1][-1] == f - 1:
                stretches[-1].append(f)
            else:
                stretches.append([f])
        hit = [st for st in stretches if any(it.frame in st for it in top)]
        out[seq] = {
            "frames": len(rows),
            "wrong": len(wrong),
            "wrong_stretches": len(stretches),
            "items": len(items),
            "top": len(top),
            "top_wrong": sum(it.frame in wrong for it in top),
            "stretches_found": len(hit),
            "wrong_frames_found": sum(len(st) for st in hit),
            "first_wrong_found": bool(stretches) and stretches[0] in hit,
        }
    total = {
        key: sum(v[key] for v in out.values())
        for key in ("frames", "wrong", "wrong_stretches", "items", "top", "top_wrong")
        + ("stretches_found", "wrong_frames_found", "first_wrong_found")
    }
    return {"total": total, "sequences": out}


def walk(
    passes: dict[tuple[str, int], list[dict[str, Any]]], review_list: Any, cap: int = 30
) -> dict[str, Any]:
    """The ``review`` annotator on each recorded pass, as far as it can be replayed
    without the tracker: it takes the list's top item; a right frame is accepted (a
    keyframe with the pass's own box: the app reuses the pass, so its boxes stay; only the
    signals now count from the accepted frame), until the top item is a wrong frame (there
    it would correct, and the pass would change: the walk ends), the list is empty, or
    ``cap`` accepts. Per pass with a wrong frame: whether it got to one (``hit``), the
    accepts it spent, how many frames after the pass's first wrong frame the hit lies
    (``delay``: the wrong frames it did not point to first). Per pass without: the accepts
    spent on it (false alarms)."""
    from app.annotation.merge import MergedBox

    rows_out = []
    for (seq, start), rows in sorted(passes.items()):
        rows = sorted(rows, key=lambda r: r["frame"])
        fwd = _pass_boxes(rows)
        wrong = [r["frame"] for r in rows if r["iou"] is not None and r["iou"] < IOU_OK]
        keys = {start: tuple(rows[0]["start_box"])}
        accepts, hit = 0, None
        while accepts <= cap:
            track = {f: MergedBox(p.box, "forward") for f, p in fwd.items() if f not in keys}
            track.update({k: MergedBox(b, "user") for k, b in keys.items()})
            items = review_list(
                track, {f: p for f, p in fwd.items() if f not in keys}, {}, set(keys)
            )
            if not items:
                break
            f = items[0].frame
            if f in wrong:
                hit = f
                break
            keys[f] = fwd[f].box
            accepts += 1
        rows_out.append(
            {
                "seq": seq,
                "start": start,
                "frames": len(rows),
                "wrong": len(wrong),
                "hit": hit,
                "accepts": accepts,
                "delay": None if hit is None or not wrong else hit - wrong[0],
            }
        )
    bad = [r for r in rows_out if r["wrong"]]
    good = [r for r in rows_out if not r["wrong"]]
    delays = sorted(r["delay"] for r in bad if r["delay"] is not None)
    return {
        "passes_with_wrong": len(bad),
        "hit": sum(r["hit"] is not None for r in bad),
        "accepts_on_wrong_passes": sum(r["accepts"] for r in bad),
        "delay_median": delays[len(delays) // 2] if delays else None,
        "delay_le_5": sum(d <= 5 for d in delays),
        "passes_without": len(good),
        "accepts_on_right_passes": sum(r["accepts"] for r in good),
        "rows": rows_out,
    }


def load_passes(path: Path) -> dict[tuple[str, int], list[dict[str, Any]]]:
    passes: dict[tuple[str, int], list[dict[str, Any]]] = defaultdict(list)
    for line in path.read_text().splitlines():
        if line.strip():
            r = json.loads(line)
            passes[(r["seq"], r["start"])].append(r)
    return passes


def analyse(args: argparse.Namespace) -> int:
    from app.annotation.review import _tracker_says as tracker_says
    from app.annotation.review import pass_signals, signal_score

    passes = load_passes(args.file)
    per_signal: dict[str, list[float]] = defaultdict(list)
    labels: list[bool] = []
    seqs: list[str] = []
    for (seq, start), rows in sorted(passes.items()):
        rows.sort(key=lambda r: r["frame"])
        key_box = tuple(rows[0]["start_box"])
        boxes = _pass_boxes(rows)
        sig = pass_signals(boxes, start, key_box)
        for r in rows:
            if r["iou"] is None:
                continue
            s = dict(sig[r["frame"]])
            s["iterations"] = float(r["iterations"])  # in the trace, not in PassBox
            s["unconverged"] = float(r["unconverged"])
            fc = r["first_confidence"]
            s["refine_drop"] = 0.0 if fc is None else max(0.0, fc - r["confidence"])
            for name, v in s.items():
                per_signal[name].append(float(v))
            per_signal["model"].append(signal_score(s))
            per_signal["score"].append(max(signal_score(s), tracker_says(s, 0.5)[0]))
            per_signal["old_score"].append(old_score(s))
            labels.append(r["iou"] < IOU_OK)
            seqs.append(seq)
    result: dict[str, Any] = {
        "frames": len(labels),
        "wrong": int(sum(labels)),
        "base_rate": sum(labels) / max(1, len(labels)),
        "passes": len(passes),
        "ap": {},
        "ap_per_sequence": {},
    }
    for name, vals in per_signal.items():
        result["ap"][name] = round(average_precision(vals, labels), 4)
    for seq in sorted(set(seqs)):
        idx = [i for i, s in enumerate(seqs) if s == seq]
        lab = [labels[i] for i in idx]
        if not any(lab):
            continue
        result["ap_per_sequence"][seq] = {
            "frames": len(idx),
            "wrong": sum(lab),
            **{
                name: round(average_precision([vals[i] for i in idx], lab), 3)
                for name, vals in per_signal.items()
            },
        }
    y = np.array(labels, dtype=float)
    sq = np.array(seqs)
    feats = {
        n: np.array(v) for n, v in per_signal.items() if n not in ("score", "old_score", "model")
    }
    # standardise (the fit's L2 then treats them alike)
    for n, v in feats.items():
        sd = v.std()
        feats[n] = (v - v.mean()) / (sd if sd > 0 else 1.0)
    chosen: list[str] = []
    greedy = []
    best_prev = 0.0
    if args.features:
        chosen = args.features.split(",")
        pooled, mean_seq = loso_ap(feats, chosen, y, sq)
        greedy.append(
            {"fixed": chosen, "loso_ap": round(pooled, 4), "loso_ap_mean_seq": round(mean_seq, 4)}
        )
        print(f"  {chosen}: LOSO AP {pooled:.3f} (mean per sequence {mean_seq:.3f})")
    while not args.features and len(chosen) < 8:
        trials = {n: loso_ap(feats, chosen + [n], y, sq) for n in feats if n not in chosen}
        # the pooled AP weighs the sequences with long wrong stretches most; the mean over
        # sequences weighs each alike: the criterion is their mean
        n, (pooled, mean_seq) = max(trials.items(), key=lambda kv: kv[1][0] + kv[1][1])
        if pooled + mean_seq < best_prev + 0.004:
            break
        chosen.append(n)
        best_prev = pooled + mean_seq
        greedy.append(
            {"add": n, "loso_ap": round(pooled, 4), "loso_ap_mean_seq": round(mean_seq, 4)}
        )
        print(
            f"  greedy + {n}: LOSO AP {pooled:.3f} (mean per sequence {mean_seq:.3f})", flush=True
        )
    result["greedy"] = greedy
    everything = sorted(feats)
    result["loso_all"] = [round(v, 4) for v in loso_ap(feats, everything, y, sq)]
    x = np.stack([feats[n] for n in chosen], axis=1)
    w = fit_logistic(x, y)
    raw = {n: np.array(per_signal[n]) for n in chosen}
    # the same model on the raw (unstandardised) signals
    result["fit_raw"] = {
        n: float(w[i] / (raw[n].std() if raw[n].std() > 0 else 1.0)) for i, n in enumerate(chosen)
    }
    result["fit_raw"]["bias"] = float(
        w[-1] - sum(w[i] * raw[n].mean() / (raw[n].std() or 1.0) for i, n in enumerate(chosen))
    )
    import importlib.util

    import app.annotation.review as review
    from app.annotation.review import review_list

    if args.use_fit:
        review.WEIGHTS = {n: w for n, w in result["fit_raw"].items() if n != "bias"}
        review.BIAS = result["fit_raw"]["bias"]
    result["list_new"] = list_level(passes, review_list)
    print("  list, new:", result["list_new"]["total"])
    result["walk_new"] = walk(passes, review_list)
    print("  walk, new:", {k: v for k, v in result["walk_new"].items() if k != "rows"})
    if args.old_review is not None:
        spec = importlib.util.spec_from_file_location("old_review", args.old_review)
        assert spec is not None and spec.loader is not None
        old = importlib.util.module_from_spec(spec)
        sys.modules["old_review"] = old  # dataclasses look their module up there
        spec.loader.exec_module(old)
        result["list_old"] = list_level(passes, old.review_list)
        print("  list, old:", result["list_old"]["total"])
        result["walk_old"] = walk(passes, old.review_list)
        print("  walk, old:", {k: v for k, v in result["walk_old"].items() if k != "rows"})
    print(
        f"{result['frames']} frames, {result['wrong']} wrong "
        f"(base rate {result['base_rate']:.3f}), {result['passes']} passes"
    )
    for name, ap in sorted(result["ap"].items(), key=lambda kv: -kv[1]):
        print(f"  {name:<22} AP {ap:.3f}")
    print("  LOSO, all signals:", result["loso_all"])
    print("  fit on the raw signals:", result["fit_raw"])
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("collect")
    c.add_argument("--root", action="append", required=True, type=Path)
    c.add_argument("--out", required=True, type=Path)
    c.add_argument("--sequences", default=None)
    c.add_argument("--lookahead", type=int, default=30)
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--resume", action="store_true")
    a = sub.add_parser("analyse")
    a.add_argument("file", type=Path)
    a.add_argument("--json", type=Path, default=None)
    a.add_argument("--features", default=None, help="fit these (comma-separated), no greedy")
    a.add_argument("--use-fit", action="store_true", help="rank the list with this fit")
    a.add_argument("--old-review", type=Path, default=None, help="an older review.py to compare")
    args = p.parse_args(argv)
    return collect(args) if args.cmd == "collect" else analyse(args)


if __name__ == "__main__":
    raise SystemExit(main())
