"""Cross-validation folds: the split, `timr train --fold`, `timr eval --folds`."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from app.cli import main
from tests.tracker_core.test_training import _write_root
from tracker_core.folds import assign_folds, fold_weights, held_out, parse_fold, video_of
from tracker_core.models import SHIPPED_WEIGHTS

OTB_TRAIN = [
    "Biker", "Bird2", "Diving", "Dog1", "Football1", "Human3", "Jogging.1", "Jogging.2",
    "Logo_ce", "Skiing", "Surfer", "Toy", "boat1", "building4", "person11", "wakeboard10",
    "wakeboard7", "yamaha",
]  # fmt: skip


def test_video_of_strips_only_a_target_number():
    assert video_of("Jogging.2") == "Jogging"
    assert video_of("Skating2.1") == "Skating2"
    assert video_of("Bird2") == "Bird2"
    assert video_of("GOT-10k_Val_000001") == "GOT-10k_Val_000001"
    assert video_of("v1.5a") == "v1.5a"


def test_parse_fold_and_its_errors():
    assert parse_fold("0/4") == (0, 4)
    assert parse_fold("3/4") == (3, 4)
    for bad in ("4/4", "-1/4", "0/1", "a/4", "1", "1/2/3"):
        with pytest.raises(ValueError, match="fold"):
            parse_fold(bad)


def test_the_data_train_split_round_robin_by_video():
    """Pinned: the folds docs/results.md's cross-validation used."""
    fold = assign_folds(OTB_TRAIN, 4)
    groups = [[n for n in OTB_TRAIN if fold[n] == f] for f in range(4)]
    assert groups == [
        ["Biker", "Diving", "Jogging.1", "Jogging.2", "Surfer", "yamaha"],
        ["Bird2", "Dog1", "Logo_ce", "Toy"],
        ["Football1", "boat1", "person11", "wakeboard10"],
        ["Human3", "Skiing", "building4", "wakeboard7"],
    ]


def test_every_sequence_is_held_out_exactly_once_targets_of_a_video_together():
    for k in (2, 3, 5, 17):
        parts = [held_out(OTB_TRAIN, i, k) for i in range(k)]
        flat = [n for p in parts for n in p]
        assert sorted(flat) == sorted(OTB_TRAIN) and all(parts)
        together = [p for p in parts if "Jogging.1" in p]
        assert len(together) == 1 and "Jogging.2" in together[0]


def test_the_split_does_not_depend_on_order_and_needs_enough_videos():
    assert assign_folds(reversed(OTB_TRAIN), 4) == assign_folds(OTB_TRAIN, 4)
    with pytest.raises(ValueError, match="18 folds need at least 18 videos"):
        assign_folds(OTB_TRAIN, 18)  # 17 videos: the Jogging targets count once
    with pytest.raises(ValueError, match="at least 2"):
        assign_folds(OTB_TRAIN, 1)


def test_fold_weights_fills_the_template():
    assert fold_weights("cv/mt_f{fold}.pt", 3) == "cv/mt_f3.pt"
    with pytest.raises(ValueError, match=r"\{fold\}"):
        fold_weights("cv/mt.pt", 0)


# --------------------------------------------------------------------------- commands


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _write_root(tmp_path_factory.mktemp("data") / "train", ["A", "b", "C"], n_frames=6)


def test_train_fold_holds_out_that_fold(
    root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    seen = []

    def fake_train(
        config, roots, out, **kw
    ):  # the loop itself: tests/tracker_core/test_training.py
        seen.append(config.validation)
        return out

    monkeypatch.setattr("tracker_core.training.loop.train", fake_train)
    base = ["train", "--data", str(root), "--out", str(tmp_path / "f.pt")]
    for fold, held in (("0/3", ("A",)), ("1/3", ("b",)), ("2/3", ("C",))):  # case-folded order
        assert main([*base, "--fold", fold]) == 0
        assert seen.pop() == held
    assert main([*base, "--fold", "0/2"]) == 0
    assert seen.pop() == ("A", "C")


def test_train_fold_errors(root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    base = ["train", "--data", str(root), "--out", str(tmp_path / "x.pt")]
    assert main([*base, "--fold", "3/3"]) == 2
    assert "0 <= I < K" in capsys.readouterr().err
    assert main([*base, "--fold", "0/4"]) == 2
    assert "4 folds need at least 4 videos" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([*base, "--fold", "0/3", "--validation", "A"])
    assert "not allowed with argument" in capsys.readouterr().err


def test_eval_folds_tracks_each_sequence_with_its_fold_s_weights(
    root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    for f in range(3):
        shutil.copy(SHIPPED_WEIGHTS["mt"], tmp_path / f"m_f{f}.pt")
    out = tmp_path / "ev"
    args = ["eval", "--root", str(root), "--out", str(out), "--quiet", "--trackers", "timr-mt"]
    args += ["--max-frames", "3", "--threads", "1", "--set", "init_iterations=3"]
    assert main([*args, "--folds", "3", "--weights", str(tmp_path / "m_f{fold}.pt")]) == 0
    for name, f in (("A", 0), ("b", 1), ("C", 2)):
        sidecar = json.loads((out / "results" / "timr-mt" / f"{name}_s0.json").read_text())
        assert sidecar["config"]["weights"] == str(tmp_path / f"m_f{f}.pt")
    config = json.loads((out / "summary.json").read_text())["config"]
    assert config["folds"] == 3 and config["fold_of"] == {"A": 0, "C": 2, "b": 1}

    (tmp_path / "m_f2.pt").unlink()
    with pytest.raises(SystemExit, match="fold checkpoints not found: .*m_f2.pt"):
        main([*args, "--folds", "3", "--weights", str(tmp_path / "m_f{fold}.pt")])
    with pytest.raises(SystemExit, match=r"must contain \{fold\}"):
        main([*args, "--folds", "3", "--weights", str(tmp_path / "m_f0.pt")])
