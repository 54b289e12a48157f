"""bench/annotation_effort.py end to end: its simulated annotator drives a real server (a
subprocess it starts) over the REST API on a synthetic OTB-layout sequence."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.clips import easy_clip

ROOT = Path(__file__).resolve().parents[2]


def _bench():
    spec = importlib.util.spec_from_file_location(
        "annotation_effort", ROOT / "bench" / "annotation_effort.py"
    )
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _otb_folder(root: Path, name: str, n: int, seed: int) -> np.ndarray:
    clip = easy_clip(n, seed)
    img = root / name / "img"
    img.mkdir(parents=True)
    for i, frame in enumerate(clip.frames):
        ok = cv2.imwrite(str(img / f"{i + 1:04d}.jpg"), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        assert ok
    gt = np.asarray(clip.groundtruth, dtype=np.float64)
    lines = [",".join(f"{v + (1 if k < 2 else 0):.3f}" for k, v in enumerate(row)) for row in gt]
    (root / name / "groundtruth_rect.txt").write_text("\n".join(lines) + "\n")  # 1-based
    return gt


def test_annotator_end_to_end_against_a_real_server(tmp_path):
    bench = _bench()
    root = tmp_path / "seqs"
    gt = _otb_folder(root, "Synth", 16, seed=5)
    out = tmp_path / "effort.json"
    rc = bench.main(
        [
            "--root", str(root),
            "--workflows", "forward,segments,interpolate,csrt,review",
            "--fast-tracker",
            "--json", str(out),
            "--server-log", str(tmp_path / "server.log"),
        ]
    )  # fmt: skip
    assert rc == 0
    body = json.loads(out.read_text())
    wfs = body["workflows"]
    assert set(wfs) == {"forward", "segments", "interpolate", "csrt", "review"}
    for name, wf in wfs.items():
        seq = wf["sequences"]["Synth"]
        assert seq["frames"] == len(gt) == wf["frames"]
        run = seq["runs"][0]
        assert run["seed"] == 0 and run["corrections"] >= 1
        assert wf["corrections_per_100"] == round(100 * wf["corrections"] / wf["frames"], 3)
        if name != "review":
            assert run["complete"], (name, run)  # the loop ends only when every frame is right
            assert 1 <= run["corrections"] <= len(gt)
        else:
            assert run["inspected"] >= 0 and run["missed_frames"] >= 0
            assert run["complete"] == (run["missed_frames"] == 0)
    assert wfs["interpolate"]["frames_tracked"] == 0
    assert wfs["csrt"]["frames_tracked"] >= len(gt) - 1
    assert wfs["forward"]["frames_tracked"] >= len(gt)
    # the server cleaned up after each sequence: nothing is left behind to interfere
    assert body["commit"] is None or len(body["commit"]) == 40


def test_set_overrides_are_typed_checked_and_name_the_tracker_workflows(tmp_path):
    bench = _bench()
    assert bench.tracker_overrides(["anchor-share=0.25", "proposals=32"]) == {
        "anchor_share": 0.25,
        "proposals": 32,
    }
    with pytest.raises(ValueError, match="unknown tracker parameter 'nope'"):
        bench.tracker_overrides(["nope=1"])
    with pytest.raises(ValueError, match="expected KEY=VALUE"):
        bench.tracker_overrides(["proposals"])
    with pytest.raises(ValueError, match="confidence_threshold must be in"):
        bench.tracker_overrides(["confidence_threshold=2"])
    with pytest.raises(ValueError, match="takes an integer"):
        bench.tracker_overrides(["proposals=many"])
    root = tmp_path / "seqs"
    _otb_folder(root, "Synth", 12, seed=6)
    out = tmp_path / "effort.json"
    args = ["--root", str(root), "--fast-tracker", "--json", str(out)]
    rc = bench.main([*args, "--workflows", "segments,interpolate", "--set", "anchor_share=0.25"])
    assert rc == 0
    body = json.loads(out.read_text())
    assert set(body["workflows"]) == {"segments+anchor_share=0.25", "interpolate"}
    assert body["tracker_overrides"] == {"anchor_share": 0.25}
    with pytest.raises(SystemExit):  # a running server's settings are not this script's
        bench.main([*args, "--url", "http://127.0.0.1:9", "--set", "anchor_share=0.25"])


def test_dump_and_replay_reproduce_every_state(tmp_path):
    # --dump records what the annotator saw; --replay recomputes each state's track with
    # the server's merge functions and must find the same first wrong frame in each.
    bench = _bench()
    root = tmp_path / "seqs"
    gt = _otb_folder(root, "Synth", 16, seed=7)
    # from frame 8 on the "ground truth" is somewhere else (a box width to the side, inside
    # the 160 px picture): the tracker follows the target, so frame 8 needs a correction
    gt[8:, 0] += np.where(gt[8:, 0] + gt[8:, 2] / 2 > 80, -1, 1) * gt[8:, 2]
    assert (gt[:, 0] >= 0).all() and (gt[:, 0] + gt[:, 2] <= 160).all()
    lines = [",".join(f"{v + (1 if k < 2 else 0):.3f}" for k, v in enumerate(row)) for row in gt]
    (root / "Synth" / "groundtruth_rect.txt").write_text("\n".join(lines) + "\n")
    dump = tmp_path / "dump"
    rc = bench.main(
        [
            "--root", str(root),
            "--workflows", "segments",
            "--fast-tracker",
            "--json", str(tmp_path / "effort.json"),
            "--dump", str(dump),
            "--dump-lookahead", "3",
            "--fallback", "off",
        ]
    )  # fmt: skip
    assert rc == 0
    run = json.loads((tmp_path / "effort.json").read_text())["workflows"]["segments+fb0"]
    corrections = run["sequences"]["Synth"]["runs"][0]["corrections"]
    saved = json.loads((dump / "Synth_segments_s0.json").read_text())
    assert saved["workflow"]["fallback"] is False
    # one state per correction after the first box, and the last one all right
    assert corrections >= 2 and len(saved["states"]) == corrections
    assert saved["states"][-1]["first_wrong"] is None
    assert all(0 <= s["first_wrong"] < len(gt) for s in saved["states"][:-1])
    rc = bench.main(
        ["--root", str(root), "--replay", str(dump), "--json", str(tmp_path / "replay.json")]
    )
    assert rc == 0
    row = json.loads((tmp_path / "replay.json").read_text())["Synth_segments_s0"]
    assert row["states"] == row["reproduced"] == corrections


def test_explain_classifies_each_correction_of_a_crafted_dump(tmp_path):
    # --explain on a dump written by hand (no server): keyframe 0, the tail's forward
    # pass right on frames 1-2, then wrong on frame 3 with confidence 0.9 (confidently
    # wrong, off by position); after the correction at 3, a pass that fails on frame 5
    # with its box the right size, centred right but twice as large (wrong by size).
    bench = _bench()
    root = tmp_path / "seqs"
    gt = _otb_folder(root, "Synth", 8, seed=3)

    def box(f, dx=0.0, scale=1.0):
        x, y, w, h = (float(v) for v in gt[f])
        cx, cy = x + w / 2 + dx * w, y + h / 2
        return [cx - scale * w / 2, cy - scale * h / 2, scale * w, scale * h]

    first = {str(f): [box(f), 0.95, False, False] for f in (1, 2)}
    first["3"] = [box(3, dx=0.45), 0.9, False, False]
    second = {"4": [box(4), 0.3, False, True], "5": [box(5, scale=1.6), 0.1, True, True]}
    states = [
        {
            "first_wrong": 3,
            "keyframes": {"0": box(0)},
            "segments": [
                {"start_frame": 0, "end_frame": 8, "forward_run": "r1", "backward_run": None}
            ],
        },
        {
            "first_wrong": 5,
            "keyframes": {"0": box(0), "3": box(3)},
            "segments": [
                {"start_frame": 0, "end_frame": 3, "forward_run": "r1", "backward_run": None},
                {"start_frame": 3, "end_frame": 8, "forward_run": "r2", "backward_run": None},
            ],
        },
        {"first_wrong": None, "keyframes": {}, "segments": []},
    ]
    dump = tmp_path / "dump"
    dump.mkdir()
    (dump / "Synth_segments_s0.json").write_text(
        json.dumps(
            {
                "workflow": {"merge": "crossfade"},
                "states": states,
                "traces": {"r1": first, "r2": second},
            }
        )
    )
    out = tmp_path / "explain.json"
    assert bench.main(["--root", str(root), "--explain", str(dump), "--json", str(out)]) == 0
    body = json.loads(out.read_text())["Synth_segments_s0"]
    one, two = body["rows"]
    assert (one["frame"], one["gap"], one["said"], one["kind"]) == (3, 3, "sure", "position")
    assert one["tail"] and one["source"] == "forward" and one["doubt_onset_gap"] is None
    assert (two["frame"], two["gap"], two["said"], two["kind"]) == (5, 2, "failed", "size")
    assert not one["held"] and not two["held"]
    assert two["doubt_onset_gap"] == 1  # frame 4: re-detected at confidence 0.3
    assert two["area_ratio"] == round(1.6**2, 3)
    s = body["summary"]
    assert s["corrections"] == 3 and s["in_tail"] == 2
    assert (s["sure"], s["failed"], s["warned_earlier"]) == (1, 1, 1)
    assert (s["position"], s["size"], s["gap_2_5"]) == (1, 1, 2)
