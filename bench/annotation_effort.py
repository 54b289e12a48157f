"""Annotation effort: how many corrections a simulated annotator needs for a full, correct
track, driving a real TIMR Studio server over its REST API only.

    .venv/bin/python bench/annotation_effort.py --root DIR [--root DIR ...]
        [--workflows forward,segments,interpolate,csrt,review] [--seeds N] [--first-seed K]
        [--sequences A,B] [--url URL] [--fast-tracker] [--set KEY=VALUE] [--json OUT]

Sequences with ground truth are found under each ``--root`` (any layout
:func:`tracker_core.datasets.find_sequences` reads: OTB, GOT-10k, ...). Each is uploaded as
a zip of its frames (the files as they are, stored). Unless ``--url`` is given the script
starts its own server (``bench/_server.py``: a subprocess on a free loopback port, one
torch thread, one worker, its own temporary data dir) and stops it at the end.

The annotator, per sequence: it starts from the first frame's ground-truth box (counted as
one correction, as in the calibration the issue quotes); then, repeatedly, it reads the
merged track (``GET /api/videos/{id}/track``), finds the first frame with ground truth
whose box has IoU < 0.5 with it (a frame with no box counts as wrong), and corrects that
frame with the ground-truth box (one correction), until every frame with ground truth has
IoU >= 0.5. It watches the live track, as a person would: it corrects as soon as that
first wrong frame is *final* (every segment before it done, and the only pass still
running, the forward pass towards the end, already past it: later frames cannot change
it), so the count is the same as if it waited for every run to end, but the tracker does
not run to the end of the video after each correction. Workflows:

- ``forward``: today's behaviour: ``POST /api/runs`` from the first box, then
  ``POST /api/runs/{id}/correct`` (a new run forward from the corrected frame);
- ``segments``: the keyframe workflow (``POST /api/videos/{id}/keyframes``, TIMR MT):
  each keyframe re-tracks its neighbouring segments forward and backward, merged;
- ``interpolate``: the same keyframes, every segment linearly interpolated (no tracker);
- ``csrt``: the ``segments`` loop with OpenCV's CSRT as the tracker;
- ``review``: the ``segments`` workflow, but the annotator only looks at the review list
  (``GET /api/videos/{id}/review``): it inspects the top item, corrects it if its IoU is
  < 0.5 and accepts it otherwise (``.../review/{frame}/accept``: a keyframe), until the
  list is empty or it has inspected ``--review-budget`` frames per 100; reported: the
  frames inspected, the corrections, and the frames still wrong (IoU < 0.5) at the end,
  i.e. missed.

``--learn-keyframes N`` sets how many other keyframes each TIMR run learns from (0: off;
results named ``WORKFLOW+kfN``; without it the server's default); ``--fallback on|off``
the interpolation of a segment's untrusted stretches (``app.annotation.merge``; results
named ``WORKFLOW+fb1`` / ``+fb0``; without it the server's default); ``--size keyframes``
the segment workflows' box sizes from the keyframes (``app.annotation.merge.keyframe_sizes``;
results named ``WORKFLOW+size=keyframes``); ``--set KEY=VALUE``
(repeatable) a TrackerParams field for the TIMR runs of the server it starts (results
named ``WORKFLOW+KEY=VALUE``).

``interpolate`` and ``csrt`` are deterministic and run once (seed 0); the TIMR workflows
run once per seed. Results are written to ``--json`` after every sequence (a partial run
keeps what it finished; ``--resume`` skips what the file already holds)::

    {"workflows": {NAME: {"corrections_per_100": x, "corrections": n, "frames": n,
     "seconds": s, "frames_tracked": n, "sequences": {SEQ: {...}}}}, ...}

``corrections`` per workflow is the sum over sequences of the mean over seeds;
``frames`` the frames with ground truth; ``frames_tracked`` the frames the tracker
processed (each pass counts its frames; interpolation tracks none).
"""

from __future__ import annotations

import argparse
import io
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
import zipfile
from collections.abc import Iterator, Mapping
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any, get_args

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.annotation.merge import iou  # noqa: E402
from app.db import BoxSize  # noqa: E402
from bench._server import Server  # noqa: E402
from tests.clips import FAST_PARAMS  # noqa: E402
from tracker_core.datasets import ImageFolderFrames, Sequence, find_sequences  # noqa: E402
from tracker_core.params import TrackerParams, parse_overrides, with_changes  # noqa: E402

WORKFLOWS = ("forward", "segments", "interpolate", "csrt", "review")
DETERMINISTIC = ("interpolate", "csrt")
IOU_OK = 0.5
POLL = 0.5  # seconds between polls of a live track (each one costs the server a little)

# --------------------------------------------------------------------------- server


@contextmanager
def own_server(
    fast: bool, log_path: Path | None = None, overrides: Mapping[str, Any] | None = None
) -> Iterator[str]:
    """A fresh server in a subprocess (its own data dir, one worker); yields its base URL.
    ``overrides``: TrackerParams fields its TIMR runs change (on top of ``fast``'s)."""
    extra: dict[str, Any] = {}
    if overrides:
        extra["tracker_params"] = {**(FAST_PARAMS if fast else {}), **overrides}
    with (
        tempfile.TemporaryDirectory(prefix="timr-effort-") as tmp,
        open(log_path or os.devnull, "w") as log,
        Server(
            Path(tmp),
            fast,
            log=log,
            concurrency=1,
            viser_port=0,
            max_upload_bytes=2000 * 1024 * 1024,
            **extra,
        ) as server,
    ):
        yield server.base


# --------------------------------------------------------------------------- helpers


def tracker_overrides(items: list[str]) -> dict[str, Any]:
    """``--set KEY=VALUE`` items -> the TrackerParams fields they change, typed and checked
    (``tracker_core.params.parse_overrides``, ranges too), in the order given."""
    changes = parse_overrides(items)
    with_changes(TrackerParams(), changes)
    return changes


def valid_gt(gt: np.ndarray) -> list[int]:
    """Frames whose ground truth is a real box (finite, positive size)."""
    ok = np.isfinite(gt).all(axis=1) & (np.nan_to_num(gt[:, 2]) > 0) & (np.nan_to_num(gt[:, 3]) > 0)
    return [int(i) for i in np.flatnonzero(ok)]


def sequence_zip(seq: Sequence) -> bytes:
    """The sequence's frames as a zip (image files stored as they are; in-memory frames
    as PNG)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as zf:
        if isinstance(seq.source, ImageFolderFrames):
            for i, path in enumerate(seq.source.paths[: len(seq)]):
                zf.write(path, f"{i:06d}{path.suffix.lower()}")
        else:
            import cv2

            for i in range(len(seq)):
                ok, png = cv2.imencode(".png", cv2.cvtColor(seq.frame(i), cv2.COLOR_RGB2BGR))
                assert ok
                zf.writestr(f"{i:06d}.png", png.tobytes())
    return buf.getvalue()


class ApiError(RuntimeError):
    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status


class Api:
    def __init__(self, url: str, token: str | None = None) -> None:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        # No keep-alive: a server paused (SIGSTOP, a busy machine) closes an idle kept-alive
        # connection when it resumes, racing the next request ("connection reset by peer").
        self.c = httpx.Client(
            base_url=url,
            timeout=600,
            headers=headers,
            limits=httpx.Limits(max_keepalive_connections=0),
        )

    def call(self, method: str, path: str, **kw: Any) -> Any:
        r = self.c.request(method, path, **kw)
        if r.status_code >= 400:
            raise ApiError(r.status_code, f"{method} {path}: {r.status_code} {r.text[:300]}")
        return r.json() if r.content and "json" in r.headers.get("content-type", "") else None

    def track(self, video_id: str) -> dict[int, list[float]]:
        body = self.call("GET", f"/api/videos/{video_id}/track", params={"format": "json"})
        return {e["frame"]: e["box"] for e in body["track"]}

    def wait_run(self, run_id: str) -> dict[str, Any]:
        while True:
            run = self.call("GET", f"/api/runs/{run_id}")
            if run["status"] not in ("queued", "running"):
                if run["status"] != "done":
                    raise RuntimeError(f"run {run_id} ended {run['status']}: {run['error']}")
                return run
            time.sleep(POLL)

    def wait_stopped(self, run_id: str) -> int:
        """Wait until a cancelled run has stopped; its frames_done."""
        while True:
            run = self.call("GET", f"/api/runs/{run_id}")
            if run["status"] not in ("queued", "running"):
                return int(run["frames_done"])
            time.sleep(0.05)

    def wait_segments(self, video_id: str) -> dict[str, Any]:
        while True:
            body = self.call("GET", f"/api/videos/{video_id}/segments")
            if not body["busy"]:
                bad = [s for s in body["segments"] if s["state"] not in ("done", "interpolated")]
                if bad:
                    raise RuntimeError(f"segments ended {[s['state'] for s in bad]}")
                return body
            time.sleep(POLL)


def first_wrong(track: Mapping[int, Any], gt: np.ndarray, frames: list[int]) -> int | None:
    for f in frames:
        box = track.get(f)
        if box is None or iou(box, gt[f]) < IOU_OK:
            return f
    return None


def watch_forward(
    api: Api, vid: str, run_id: str, gt: np.ndarray, frames: list[int]
) -> tuple[int | None, dict[str, Any]]:
    """Watch the newest run like an annotator watching the live track: as soon as the first
    wrong frame is one the run has already traced (or lies before it), it is final, since
    later frames cannot change it; -> (that frame or None when all is right, the run)."""
    while True:
        run = api.call("GET", f"/api/runs/{run_id}")
        finished = run["status"] not in ("queued", "running")
        if finished and run["status"] != "done":
            raise RuntimeError(f"run {run_id} ended {run['status']}: {run['error']}")
        f = first_wrong(api.track(vid), gt, frames)
        if finished:
            return f, run
        last = run["last_frame"]
        if f is not None and (f < run["start_frame"] or (last is not None and f <= last)):
            return f, run
        time.sleep(POLL)


def watch_segments(
    api: Api, vid: str, gt: np.ndarray, frames: list[int], lookahead: int = 0
) -> tuple[int | None, int]:
    """The same for the segment workflow: once every segment but the tail (forward only)
    is done, a wrong frame before the tail's traced end is final. -> (the first wrong frame
    or None, the tail frames that will not be tracked because of the correction).
    ``lookahead``: wait until the tail has traced that many frames past the wrong frame
    (or ended) before answering (``--dump``: the traces then show what follows it; the
    count is the same)."""
    while True:
        body = api.call("GET", f"/api/videos/{vid}/segments")
        segs = body["segments"]
        bad = [s for s in segs if s["state"] in ("failed", "cancelled", "interrupted")]
        if bad:
            raise RuntimeError(f"segments ended {[s['state'] for s in bad]}")
        if not body["busy"]:
            return first_wrong(api.track(vid), gt, frames), 0
        busy = [s for s in segs if s["state"] in ("queued", "running")]
        tail = busy[0] if len(busy) == 1 and busy[0]["backward_run"] is None else None
        if tail is not None:
            run = api.call("GET", f"/api/runs/{tail['forward_run']}")
            last = run["last_frame"]
            f = first_wrong(api.track(vid), gt, frames)
            if f is not None and (
                f <= tail["start_frame"] or (last is not None and f + lookahead <= last)
            ):
                # the correction replaces the tail: its frames beyond f will not be tracked
                # (the worker stops it at its next frame)
                return f, max(0, tail["frames_total"] - run["frames_done"] - 1)
        time.sleep(POLL)


class Dump:
    """``--dump``: the states the annotator saw (keyframes, segments, the first wrong
    frame), the workflow's settings and the traces of every pass, to replay the merge
    offline (``--replay``, :func:`replay`)."""

    def __init__(self, api: Api, vid: str) -> None:
        self.api, self.vid = api, vid
        self.traces: dict[str, dict[int, list[Any]]] = {}
        self.final: set[str] = set()
        self.states: list[dict[str, Any]] = []
        self.workflow = api.call("GET", f"/api/videos/{vid}/workflow")

    def _trace(self, run_id: str) -> None:
        if run_id in self.final:
            return
        run = self.api.call("GET", f"/api/runs/{run_id}")
        r = self.api.c.get(f"/api/runs/{run_id}/trace")
        if r.status_code != 200:
            return
        boxes: dict[int, list[Any]] = {}
        for line in r.text.splitlines():
            if not line.strip():
                continue
            d = json.loads(line)
            if "header" in d:
                continue
            cx, cy, w, h = (float(v) for v in d["box"])
            boxes[int(d["index"])] = [
                [cx - w / 2, cy - h / 2, w, h],
                float(d["confidence"]),
                bool(d["failed"]),
                d.get("redetection") is not None,
            ]
        self.traces[run_id] = boxes
        if run["status"] not in ("queued", "running"):
            self.final.add(run_id)

    def state(self, first_wrong: int | None) -> None:
        body = self.api.call("GET", f"/api/videos/{self.vid}/segments")
        keys = self.api.call("GET", f"/api/videos/{self.vid}/keyframes")
        segs = []
        for s in body["segments"]:
            for run_id in (s["forward_run"], s["backward_run"]):
                if run_id is not None:
                    self._trace(run_id)
            segs.append(
                {
                    k: s[k]
                    for k in ("start_frame", "end_frame", "forward_run", "backward_run", "method")
                }
            )
        self.states.append(
            {
                "first_wrong": first_wrong,
                "keyframes": {str(k["frame"]): k["box"] for k in keys},
                "segments": segs,
            }
        )

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(
            json.dumps({"workflow": self.workflow, "states": self.states, "traces": self.traces})
        )


def _replayed_track(
    state: dict[str, Any], traces: dict[str, Any], merge: str, fallback: bool, threshold: float
) -> dict[int, tuple[float, float, float, float]]:
    """The merged track of a dumped state, as the server computes it
    (``app.annotation.manager.merged``, the same functions)."""
    from app.annotation.merge import PassBox, bridge_untrusted, merge_passes

    keys: dict[int, Any] = {
        int(f): tuple(float(v) for v in b) for f, b in state["keyframes"].items()
    }
    boxes: dict[int, Any] = {}
    for seg in state["segments"]:
        a, b = seg["start_frame"], seg["end_frame"]
        inside = range(a + 1, b)
        fwd, bwd = (
            {
                int(f): PassBox(tuple(v[0]), v[1], v[2], v[3])
                for f, v in traces.get(run or "", {}).items()
                if int(f) in inside
            }
            for run in (seg["forward_run"], seg["backward_run"])
        )
        merged = merge_passes(a, b, fwd, bwd, merge)  # type: ignore[arg-type]
        if fallback and a in keys and b in keys:
            merged = bridge_untrusted(a, keys[a], b, keys[b], merged, fwd, bwd, threshold)
        boxes.update({f: m.box for f, m in merged.items()})
    boxes.update(keys)
    return boxes


def _dump_files(dump: Path, roots: list[Path]) -> Iterator[tuple[Path, np.ndarray, dict[str, Any]]]:
    """Each ``--dump`` file (sorted): its path, its sequence's ground truth, its content."""
    gts = {
        s.name: np.asarray(s.groundtruth, dtype=np.float64)
        for root in roots
        for s in find_sequences(root)
    }
    for path in sorted(dump.glob("*.json")):
        yield path, gts[path.stem.rsplit("_", 2)[0]], json.loads(path.read_text())


def replay(dump: Path, roots: list[Path], threshold: float = 0.5) -> dict[str, Any]:
    """Replay every dumped state with the fallback off and on: the merge is a pure function
    of the passes and keyframes, so where both give the same first wrong frame in every
    state the annotator makes the same corrections, the passes are the same, and a run
    with the other setting would count exactly the same corrections. Per dump: the states,
    those whose first wrong frame differs (the first one: where the runs would part; with
    the fallback on it is earlier: the fallback broke a frame the annotator must correct,
    or later: it fixed one), and the frames with ground truth the fallback changes, breaks
    (IoU >= 0.5 -> < 0.5) and fixes."""
    out: dict[str, Any] = {}
    for path, gt, d in _dump_files(dump, roots):
        frames = valid_gt(gt)
        merge = d.get("workflow", {}).get("merge", "crossfade")
        used = bool(d.get("workflow", {}).get("fallback", False))
        row: dict[str, Any] = {"states": 0, "reproduced": 0, "differ": 0, "first_differ": None}
        row |= {"on_earlier": 0, "on_later": 0}
        row |= {"changed": 0, "broken": 0, "fixed": 0}
        for i, st in enumerate(d["states"]):
            tracks = {
                fb: _replayed_track(st, d["traces"], merge, fb, threshold) for fb in (False, True)
            }
            wrong = {fb: first_wrong(t, gt, frames) for fb, t in tracks.items()}
            row["states"] += 1
            row["reproduced"] += wrong[used] == st["first_wrong"]
            if wrong[False] != wrong[True]:
                row["differ"] += 1
                at = {fb: len(gt) if w is None else w for fb, w in wrong.items()}  # None: none
                row["on_earlier" if at[True] < at[False] else "on_later"] += 1
                if row["first_differ"] is None:
                    row["first_differ"] = i
            for f in frames:
                off, on = tracks[False].get(f), tracks[True].get(f)
                if off is None or on is None or off == on:
                    continue
                row["changed"] += 1
                ok_off, ok_on = iou(off, gt[f]) >= IOU_OK, iou(on, gt[f]) >= IOU_OK
                row["broken"] += ok_off and not ok_on
                row["fixed"] += ok_on and not ok_off
        out[path.stem] = row
        print(path.stem, row, flush=True)
    return out


def _pass_box(v: list[Any]) -> Any:
    from app.annotation.merge import PassBox

    return PassBox(tuple(v[0]), float(v[1]), bool(v[2]), bool(v[3]))


def _error_kind(box: Any, gt: Any) -> str:
    """Why a box with IoU < 0.5 is wrong: ``lost`` (IoU < 0.1: on something else), else
    ``size`` (its centre is right: the ground truth's size there would pass), ``position``
    (its size is right: at the ground truth's centre it would pass) or ``both``."""
    if iou(box, gt) < 0.1:
        return "lost"
    cx, cy = box[0] + box[2] / 2, box[1] + box[3] / 2
    gx, gy = gt[0] + gt[2] / 2, gt[1] + gt[3] / 2
    if iou((cx - gt[2] / 2, cy - gt[3] / 2, gt[2], gt[3]), gt) >= IOU_OK:
        return "size"
    if iou((gx - box[2] / 2, gy - box[3] / 2, box[2], box[3]), gt) >= IOU_OK:
        return "position"
    return "both"


def explain(dump: Path, roots: list[Path], threshold: float = 0.5) -> dict[str, Any]:
    """Where the corrections of a ``--dump`` come from (``--explain``). For every state
    whose first wrong frame ``f`` the annotator corrected: the segment it lies in (``tail``:
    after the last keyframe) and the pass the merged box there came from; that pass's
    distance from its keyframe (``gap``; a forward pass: ``f - start``); what the tracker
    said at ``f``: ``failed`` (confidence <= ``threshold`` even after re-detection: the box
    is held from the frame before), ``low`` (confidence <= ``threshold``, not failed),
    ``redetected`` (the refinement's confidence fell to the threshold and a re-detection
    found a box above it) or ``sure`` (none of these: *confidently wrong*); the first frame
    of the pass with any of these (``doubt_onset_gap``); the IoU of the pass's box with
    the ground truth at ``f`` and :func:`_error_kind`; its area against the ground truth's;
    and the IoU the keyframe's own box, held, would have had there. Per dump: the rows and
    the counts per class. ``held``: the pass's box at ``f`` is its box of the frame before
    (a failed TIMR pass keeps its last estimate)."""
    from app.annotation.merge import merge_passes

    out: dict[str, Any] = {}
    for path, gt, d in _dump_files(dump, roots):
        merge = d.get("workflow", {}).get("merge", "crossfade")
        rows: list[dict[str, Any]] = []
        for st in d["states"]:
            f = st["first_wrong"]
            if f is None:
                continue
            keys = {int(k): v for k, v in st["keyframes"].items()}
            seg = next((s for s in st["segments"] if s["start_frame"] < f < s["end_frame"]), None)
            row: dict[str, Any] = {"frame": f, "segment": None, "source": None}
            rows.append(row)
            if seg is None:  # before the first keyframe: no pass there
                continue
            a, b = seg["start_frame"], seg["end_frame"]
            runs = (("forward", seg["forward_run"]), ("backward", seg["backward_run"]))
            passes = {
                name: {
                    int(g): _pass_box(v)
                    for g, v in d["traces"].get(run or "", {}).items()
                    if a < int(g) < b
                }
                for name, run in runs
            }
            m = merge_passes(a, b, passes["forward"], passes["backward"], merge).get(f)
            row |= {"segment": [a, b], "tail": b not in keys, "source": m and m.source}
            name = "backward" if row["source"] == "backward" else "forward"
            p = passes[name].get(f)
            if p is None:
                continue
            start = a if name == "forward" else b
            step = 1 if name == "forward" else -1

            def said(q: Any) -> str:
                if q.failed:
                    return "failed"
                if q.confidence <= threshold:
                    return "low"
                return "redetected" if q.redetected else "sure"

            onset = next(
                (
                    g
                    for g in range(start + step, f + step, step)
                    if (q := passes[name].get(g)) is not None and said(q) != "sure"
                ),
                None,
            )
            before = passes[name].get(f - step)
            row |= {
                "pass": name,
                "gap": abs(f - start),
                "held": before is not None and before.box == p.box,
                "confidence": round(p.confidence, 3),
                "said": said(p),
                "doubt_onset_gap": None if onset is None else abs(onset - start),
                "iou": round(iou(p.box, gt[f]), 3),
                "kind": _error_kind(p.box, gt[f]),
                "area_ratio": round(p.box[2] * p.box[3] / float(gt[f][2] * gt[f][3]), 3),
                "held_keyframe_iou": round(iou(keys[start], gt[f]), 3) if start in keys else None,
            }
        tracked = [r for r in rows if "gap" in r]
        summary: dict[str, Any] = {
            "corrections": len(rows) + 1,  # the first box counts as one
            "in_tail": sum(bool(r.get("tail")) for r in rows),
        }
        for said_as in ("failed", "low", "redetected", "sure"):
            summary[said_as] = sum(r["said"] == said_as for r in tracked)
        summary["held"] = sum(r["held"] for r in tracked)
        summary["warned_earlier"] = sum(
            r["doubt_onset_gap"] is not None and r["doubt_onset_gap"] < r["gap"] for r in tracked
        )
        for kind in ("lost", "size", "position", "both"):
            summary[kind] = sum(r["kind"] == kind for r in tracked)
        for label, lo, hi in (("gap_1", 1, 1), ("gap_2_5", 2, 5), ("gap_6_20", 6, 20)):
            summary[label] = sum(lo <= r["gap"] <= hi for r in tracked)
        summary["gap_over_20"] = sum(r["gap"] > 20 for r in tracked)
        summary["held_keyframe_right"] = sum(
            (r["held_keyframe_iou"] or 0) >= IOU_OK for r in tracked
        )
        out[path.stem] = {"summary": summary, "rows": rows}
        print(path.stem, summary, flush=True)
    return out


def wrong_frames(track: dict[int, list[float]], gt: np.ndarray, frames: list[int]) -> list[int]:
    return [f for f in frames if (b := track.get(f)) is None or iou(b, gt[f]) < IOU_OK]


# --------------------------------------------------------------------------- the annotator


def annotate(
    api: Api,
    seq: Sequence,
    workflow: str,
    seed: int,
    review_budget: float,
    merge: str = "crossfade",
    learn_keyframes: int | None = None,
    dump: Path | None = None,
    lookahead: int = 0,
    fallback: bool | None = None,
    size: str | None = None,
) -> dict:
    """One simulated annotation of ``seq``; the numbers of it. ``learn_keyframes``: how many
    other keyframes a TIMR run learns from (None: the server's default); ``fallback``: the
    workflow's interpolation of untrusted stretches on or off (None: the server's default);
    ``size``: the workflow's box sizes, "track" or "keyframes" (None: the default);
    ``dump``: write the states and traces there (the ``segments`` and ``csrt`` loops; see
    :class:`Dump`)."""
    learn = {} if learn_keyframes is None else {"learn_keyframes": learn_keyframes}
    gt = np.asarray(seq.groundtruth, dtype=np.float64)
    frames = valid_gt(gt)
    t0 = time.perf_counter()
    video = api.call(
        "POST",
        "/api/videos",
        params={"wait": "true"},  # answered once the server has decoded it
        files={"file": (f"{seq.name}.zip", sequence_zip(seq))},
        data={"name": f"{seq.name} ({workflow}, seed {seed})"},
    )
    vid = video["id"]
    t_upload = time.perf_counter() - t0
    first = frames[0]
    corrections, tracked, inspected = 1, 0, 0
    dumper: Dump | None = None
    box0 = [float(v) for v in gt[first]]
    try:
        if workflow == "forward":
            run = api.call(
                "POST",
                "/api/runs",
                json={"video_id": vid, "box": box0, "start_frame": first, "seed": seed, **learn},
            )
            while True:
                f, run_now = watch_forward(api, vid, run["id"], gt, frames)
                tracked += run_now["frames_done"]
                if f is None:
                    break
                if run_now["status"] in ("queued", "running"):
                    try:
                        api.call("POST", f"/api/runs/{run['id']}/cancel")
                    except ApiError as e:
                        if e.status != 409:  # 409: it finished in between
                            raise
                    tracked += api.wait_stopped(run["id"]) - run_now["frames_done"]
                run = api.call(
                    "POST",
                    f"/api/runs/{run['id']}/correct",
                    json={"frame": f, "box": [float(v) for v in gt[f]]},
                )
                corrections += 1
        else:
            tracker = "csrt" if workflow == "csrt" else "timr-mt"
            method = "interpolate" if workflow == "interpolate" else "track"
            api.call(
                "PUT",
                f"/api/videos/{vid}/workflow",
                json={
                    "tracker": tracker,
                    "seed": seed,
                    "method": method,
                    "merge": merge,
                    **learn,
                    **({} if fallback is None else {"fallback": fallback}),
                    **({} if size is None else {"size": size}),
                },
            )

            queued: set[str] = set()

            def count(edit: dict[str, Any]) -> None:
                """Frames the edit's new passes track (a pass a new segment took over from
                the one it replaced is not tracked again)."""
                nonlocal tracked
                for s in edit["retracked"]:
                    for run_id in (s["forward_run"], s["backward_run"]):
                        if run_id is not None and run_id not in queued:
                            queued.add(run_id)
                            tracked += s["end_frame"] - s["start_frame"]

            def keyframe(f: int, box: list[float], wait: bool = True) -> None:
                count(
                    api.call("POST", f"/api/videos/{vid}/keyframes", json={"frame": f, "box": box})
                )
                if wait:
                    api.wait_segments(vid)

            keyframe(first, box0, wait=workflow == "review")
            if workflow == "review":
                budget = max(1, math.ceil(review_budget * len(frames) / 100))
                while inspected < budget:
                    items = api.call("GET", f"/api/videos/{vid}/review", params={"limit": 1})[
                        "items"
                    ]
                    if not items:
                        break
                    item = items[0]
                    f = item["frame"]
                    inspected += 1
                    if f in frames and iou(item["box"], gt[f]) < IOU_OK:
                        keyframe(f, [float(v) for v in gt[f]])
                        corrections += 1
                    else:
                        count(api.call("POST", f"/api/videos/{vid}/review/{f}/accept"))
                        api.wait_segments(vid)
            else:
                dumper = Dump(api, vid) if dump is not None else None
                dump_path = None if dump is None else dump / f"{seq.name}_{workflow}_s{seed}.json"
                while True:
                    f, unfinished = watch_segments(api, vid, gt, frames, lookahead)
                    tracked -= unfinished  # passes cut short by the correction
                    if dumper is not None and dump_path is not None:
                        dumper.state(f)
                        dumper.save(dump_path)  # after every state: a stopped run keeps them
                    if f is None:
                        break
                    keyframe(f, [float(v) for v in gt[f]], wait=False)
                    corrections += 1
        track = api.track(vid)
        wrong = wrong_frames(track, gt, frames)
    finally:
        with suppress(RuntimeError):
            api.call("DELETE", f"/api/videos/{vid}")
    seconds = time.perf_counter() - t0
    out: dict[str, Any] = {
        "seed": seed,
        "corrections": corrections,
        "corrections_per_100": round(100.0 * corrections / len(frames), 3),
        "frames": len(frames),
        "frames_tracked": tracked,
        "seconds": round(seconds, 2),
        "upload_seconds": round(t_upload, 2),
        "complete": not wrong,
    }
    if workflow == "review":
        out["inspected"] = inspected
        out["missed_frames"] = len(wrong)
        out["first_missed"] = wrong[0] if wrong else None
    return out


# --------------------------------------------------------------------------- the report


def summarise(results: dict[str, dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for wf, seqs in results.items():
        total_c = total_f = tracked = 0.0
        seconds = 0.0
        for entry in seqs.values():
            runs = entry["runs"]
            entry["corrections_mean"] = statistics.mean(r["corrections"] for r in runs)
            entry["corrections_per_100"] = round(
                100 * entry["corrections_mean"] / entry["frames"], 3
            )
            if len(runs) > 1:
                entry["corrections_stdev"] = round(
                    statistics.stdev(r["corrections"] for r in runs), 3
                )
            if wf.startswith("review"):
                entry["inspected_mean"] = statistics.mean(r["inspected"] for r in runs)
                entry["missed_frames_mean"] = statistics.mean(r["missed_frames"] for r in runs)
            total_c += entry["corrections_mean"]
            total_f += entry["frames"]
            tracked += statistics.mean(r["frames_tracked"] for r in runs)
            seconds += sum(r["seconds"] for r in runs)
        out[wf] = {
            "corrections_per_100": round(100 * total_c / total_f, 3) if total_f else None,
            "corrections": round(total_c, 3),
            "frames": int(total_f),
            "seconds": round(seconds, 1),
            "frames_tracked": int(tracked),
            "sequences": seqs,
        }
        if wf.startswith("review"):
            out[wf]["inspected"] = sum(e["inspected_mean"] for e in seqs.values())
            out[wf]["missed_frames"] = sum(e["missed_frames_mean"] for e in seqs.values())
    return out


def _git_commit() -> str | None:
    try:
        return subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def print_table(summary: dict[str, Any]) -> None:
    names = sorted({s for wf in summary.values() for s in wf["sequences"]})
    wfs = list(summary)
    print(f"{'sequence':<14}{'frames':>7}" + "".join(f"{w:>13}" for w in wfs))
    for name in names:
        frames = next(
            wf["sequences"][name]["frames"] for wf in summary.values() if name in wf["sequences"]
        )
        cells = []
        for w in wfs:
            e = summary[w]["sequences"].get(name)
            cells.append(f"{e['corrections_per_100']:>13.2f}" if e else f"{'-':>13}")
        print(f"{name:<14}{frames:>7}" + "".join(cells))
    print(
        f"{'all (per 100)':<14}{'':>7}"
        + "".join(f"{summary[w]['corrections_per_100']:>13.2f}" for w in wfs)
    )
    for w in wfs:
        s = summary[w]
        extra = ""
        if w.startswith("review"):
            extra = f", inspected {s['inspected']:.1f}, missed frames {s['missed_frames']:.1f}"
        print(
            f"  {w}: {s['corrections']:.1f} corrections / {s['frames']} frames, "
            f"{s['frames_tracked']} frames tracked, {s['seconds']:.0f} s{extra}"
        )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--root", action="append", required=True, type=Path)
    p.add_argument("--workflows", default=",".join(WORKFLOWS))
    p.add_argument("--seeds", type=int, default=1, help="seeds 0..N-1 for the TIMR workflows")
    p.add_argument(
        "--first-seed",
        type=int,
        default=0,
        help="start the seeds here (K..K+N-1), e.g. to add seeds",
    )
    p.add_argument("--sequences", default=None, help="only these (comma-separated names)")
    p.add_argument("--url", default=None, help="a running server (default: start one)")
    p.add_argument("--token", default=None)
    p.add_argument("--fast-tracker", action="store_true", help="the tests' fast TIMR settings")
    p.add_argument("--review-budget", type=float, default=10.0, help="inspections per 100 frames")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--resume", action="store_true", help="skip what --json already holds")
    p.add_argument("--server-log", type=Path, default=None)
    p.add_argument(
        "--merge",
        default="crossfade",
        choices=("crossfade", "switch", "nearest", "confidence", "forward"),
        help="the segment workflows' merge rule (results named WORKFLOW@RULE unless crossfade)",
    )
    p.add_argument(
        "--learn-keyframes",
        type=int,
        default=None,
        help="TIMR runs learn from this many other keyframes (0: off; default: the server's); "
        "the TIMR workflows' results are then named WORKFLOW+kfN",
    )
    p.add_argument(
        "--fallback",
        choices=("on", "off"),
        default=None,
        help="the segment workflows' interpolation of untrusted stretches (default: the "
        "server's); the results are then named WORKFLOW+fb1 / +fb0",
    )
    p.add_argument(
        "--size",
        choices=get_args(BoxSize),
        default=None,
        help="the segment workflows' box sizes: the passes' (default) or the keyframes' "
        "(app.annotation.merge.keyframe_sizes); the results are then named WORKFLOW+size=S",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a TIMR tracker parameter (tracker_core.params.TrackerParams) for the server "
        "this script starts; repeatable; the TIMR workflows' results are then named "
        "WORKFLOW+KEY=VALUE",
    )
    p.add_argument(
        "--dump",
        type=Path,
        default=None,
        help="write the states and pass traces of the segments/csrt loops to this folder",
    )
    p.add_argument(
        "--dump-lookahead",
        type=int,
        default=40,
        help="with --dump: let the tail trace this many frames past each wrong frame",
    )
    p.add_argument(
        "--replay",
        type=Path,
        default=None,
        help="replay a --dump folder with the fallback off and on (no server, no tracker; "
        "--root: where its sequences' ground truth is) and write that to --json",
    )
    p.add_argument(
        "--explain",
        type=Path,
        default=None,
        help="where a --dump folder's corrections come from (no server, no tracker; --root: "
        "where its sequences' ground truth is): per correction the pass, its distance from "
        "its keyframe, whether the tracker said it was doubtful; written to --json",
    )
    args = p.parse_args(argv)
    if args.explain is not None:
        result = explain(args.explain, args.root)
        if args.json:
            args.json.write_text(json.dumps(result, indent=1))
        return 0
    if args.replay is not None:
        result = replay(args.replay, args.root)
        if args.json:
            args.json.write_text(json.dumps(result, indent=1))
        return 0
    try:
        overrides = tracker_overrides(args.set)
    except ValueError as e:
        p.error(str(e))
    if overrides and args.url:
        p.error("--set configures the server this script starts: not with --url")
    workflows = [w.strip() for w in args.workflows.split(",") if w.strip()]
    unknown = sorted(set(workflows) - set(WORKFLOWS))
    if unknown:
        p.error(f"unknown workflows {unknown}; known: {', '.join(WORKFLOWS)}")
    seqs: list[Sequence] = []
    for root in args.root:
        seqs += [s for s in find_sequences(root) if valid_gt(np.asarray(s.groundtruth))]
    if args.sequences:
        wanted = set(args.sequences.split(","))
        seqs = [s for s in seqs if s.name in wanted]
    if not seqs:
        p.error("no sequences with ground truth under the roots")
    results: dict[str, dict[str, Any]] = {}
    if args.resume and args.json and args.json.is_file():
        old = json.loads(args.json.read_text())
        for wf, body in old.get("workflows", {}).items():
            results[wf] = body["sequences"]
    meta = {
        "commit": _git_commit(),
        "tracker": "fast (tests/clips.py FAST)" if args.fast_tracker else "TrackerParams()",
        "tracker_overrides": overrides,
        "iou_threshold": IOU_OK,
        "review_budget_per_100": args.review_budget,
        "first_box_counts": True,
        "learn_keyframes": args.learn_keyframes,
        "not_run": [],
    }

    def save() -> None:
        summary = summarise(results)
        if args.json:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps({"workflows": summary, **meta}, indent=1))

    @contextmanager
    def server() -> Iterator[str]:
        if args.url:
            yield args.url
        else:
            with own_server(args.fast_tracker, args.server_log, overrides) as url:
                yield url

    with server() as url:
        api = Api(url, args.token)
        for seq in seqs:
            for wf in workflows:
                first = args.first_seed
                seeds = [0] if wf in DETERMINISTIC else list(range(first, first + args.seeds))
                key = (
                    wf
                    if args.merge == "crossfade" or wf in ("forward", "interpolate")
                    else f"{wf}@{args.merge}"
                )
                if args.learn_keyframes is not None and wf in ("forward", "segments", "review"):
                    key += f"+kf{args.learn_keyframes}"
                if args.fallback is not None and wf in ("segments", "csrt", "review"):
                    key += "+fb1" if args.fallback == "on" else "+fb0"
                if args.size is not None and wf in ("segments", "csrt", "review"):
                    key += f"+size={args.size}"
                if wf in ("forward", "segments", "review"):
                    key += "".join(f"+{k}={v}" for k, v in overrides.items())
                entry = results.setdefault(key, {}).setdefault(
                    seq.name, {"frames": len(valid_gt(np.asarray(seq.groundtruth))), "runs": []}
                )
                for seed in seeds:
                    if any(r["seed"] == seed for r in entry["runs"]):
                        continue
                    r = annotate(
                        api,
                        seq,
                        wf,
                        seed,
                        args.review_budget,
                        args.merge,
                        args.learn_keyframes,
                        args.dump,
                        args.dump_lookahead if args.dump else 0,
                        None if args.fallback is None else args.fallback == "on",
                        args.size,
                    )
                    entry["runs"].append(r)
                    print(
                        f"{seq.name} {key} seed {seed}: {r['corrections']} corrections "
                        f"({r['corrections_per_100']:.2f}/100), {r['frames_tracked']} frames "
                        f"tracked, {r['seconds']:.0f} s"
                        + (
                            f", inspected {r['inspected']}, missed {r['missed_frames']}"
                            if wf == "review"
                            else ""
                        ),
                        flush=True,
                    )
                    save()
    summary = summarise(results)
    save()
    print_table(summary)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
