"""`timr track` end to end: files written, formats readable, bad input rejected clearly."""

from __future__ import annotations

import json

import numpy as np
import pytest

from app.cli import main
from tracker_core.datasets import load_sequences, read_otb_boxes
from tracker_core.synthetic import SyntheticConfig, make_sequence, write_video
from tracker_core.trace import read_trace


def test_track_demo_writes_boxes_trace_and_summary(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["track", "demo", "--max-frames", "4", "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "fps" in printed and "iterations/frame" in printed
    header, frames = read_trace(out / "trace.jsonl")
    assert header.mode == "mt" and header.seed == 0 and len(frames) == 4
    boxes = read_otb_boxes(out / "boxes.txt")  # 1-based on disk, 0-based once read
    np.testing.assert_allclose(boxes, [f.box_xywh() for f in frames])
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 4 and "auc" in summary and summary["mode"] == "mt"


def test_track_video_with_explicit_box_and_start_frame(tmp_path):
    seq = make_sequence(
        SyntheticConfig(n_frames=6, seed=1, width=320, height=240, target_size=(40.0, 60.0))
    )
    video = tmp_path / "clip.mp4"
    write_video(seq.frames, video)
    x, y, w, h = seq.groundtruth[2]
    out = tmp_path / "run"
    code = main(
        [
            "track",
            str(video),
            "--box",
            f"{x},{y},{w},{h}",
            "--start-frame",
            "2",
            "--mode",
            "st",
            "--seed",
            "3",
            "--out",
            str(out),
            "--quiet",
        ]
    )
    assert code == 0
    header, frames = read_trace(out / "trace.jsonl")
    assert header.mode == "st" and header.start_frame == 2
    assert [f.index for f in frames] == [2, 3, 4, 5]
    assert len(load_sequences(video)[0]) == 6


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["track", "demo", "--box", "1,2,0,5"], "w, h > 0"),
        (["track", "demo", "--box", "5000,5000,10,10"], "outside"),
        (["track", "/no/such/path"], "no such file"),
    ],
)
def test_bad_input_is_a_clear_error(tmp_path, capsys, args, message):
    with pytest.raises(SystemExit) as exc:
        main([*args, "--out", str(tmp_path / "x"), "--quiet"])
    assert message in str(exc.value) + capsys.readouterr().err


def test_video_without_box_or_groundtruth_asks_for_a_box(tmp_path):
    video = tmp_path / "clip.mp4"
    write_video(
        make_sequence(
            SyntheticConfig(n_frames=3, width=160, height=120, target_size=(20.0, 30.0))
        ).frames,
        video,
    )
    with pytest.raises(SystemExit, match="--box"):
        main(["track", str(video), "--out", str(tmp_path / "x"), "--quiet"])
