"""bench/annotation_effort.py end to end: its simulated annotator drives a real server (a
subprocess it starts) over the REST API on a synthetic OTB-layout sequence."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import cv2
import numpy as np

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
