"""`timr eval` end to end on a tiny synthetic dataset on disk, and the runners underneath."""

from __future__ import annotations

import dataclasses
import functools
import importlib.util
import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from app import cli
from app.cli import main
from tests.clips import easy_clip
from tracker_core import evaluation
from tracker_core.datasets import Sequence, read_otb_boxes, write_otb_boxes
from tracker_core.evaluation import EvalConfig, run_evaluation, run_tracker
from tracker_core.params import TrackerParams
from tracker_core.peers import TrackResult

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
N_FRAMES = 8
# A cheaper first frame than the thesis defaults: these tests are about the evaluation.
FAST = TrackerParams(
    init_positives=100, init_negatives=300, init_transform_pool=243, init_iterations=15
)
OTB_KEYS = {"auc", "auc_std", "prec20", "norm_prec20", "fps", "sequences"}
SEQ_KEYS = {"auc", "auc_std", "prec20", "norm_prec20", "fps", "seeds"}


def _clip(seed: int) -> Any:
    return easy_clip(N_FRAMES, seed)


def _write_frames(folder: Path, frames: np.ndarray) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for i, frame in enumerate(frames):
        cv2.imwrite(str(folder / f"{i + 1:04d}.jpg"), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))


def _otb(root: Path, name: str, seed: int) -> None:
    clip = _clip(seed)
    _write_frames(root / name / "img", clip.frames)
    write_otb_boxes(root / name / "groundtruth_rect.txt", clip.groundtruth)


def _vot_polygons(root: Path, name: str, seed: int, nan_rows: tuple[int, ...]) -> None:
    """VOT layout: color/ frames, 0-based 8-value polygons, ``nan`` rows (target absent)."""
    clip = _clip(seed)
    _write_frames(root / name / "color", clip.frames)
    lines = []
    for i, (x, y, w, h) in enumerate(clip.groundtruth):
        if i in nan_rows:
            lines.append("nan,nan,nan,nan")
        else:
            lines.append(",".join(repr(float(v)) for v in (x, y, x + w, y, x + w, y + h, x, y + h)))
    (root / name / "groundtruth.txt").write_text("\n".join(lines) + "\n")


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two OTB sequences and a VOT one that starts absent (tracking starts on frame 2)."""
    root = tmp_path_factory.mktemp("dataset")
    _otb(root, "SynA", 0)
    _otb(root, "SynB", 1)
    _vot_polygons(root, "VotC", 2, nan_rows=(0, 1, 5))
    return root


def _eval(root: Path, out: Path, *args: str) -> int:
    return main(["eval", "--root", str(root), "--out", str(out), "--quiet", *args])


def _summary(out: Path) -> dict[str, Any]:
    return json.loads((out / "summary.json").read_text())


def _is_png(path: Path) -> bool:
    image = cv2.imread(str(path))
    return path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and image is not None


def _in_unit(value: float) -> bool:
    return 0.0 <= value <= 1.0


# --------------------------------------------------------------------------- timr eval


def test_eval_opencv_peers_summary_files_plots_and_resume(
    root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "eval"
    assert _eval(root, out, "--trackers", "csrt,kcf") == 0
    printed = capsys.readouterr().out
    assert "csrt" in printed and "AUC" in printed and "6 runs done now" in printed

    summary = _summary(out)
    assert set(summary) == {"trackers", "config"}
    assert list(summary["trackers"]) == ["csrt", "kcf"]
    for tracker in summary["trackers"].values():
        assert set(tracker) == OTB_KEYS  # no mean_iterations: not iterative
        assert all(_in_unit(tracker[k]) for k in ("auc", "prec20", "norm_prec20"))
        assert tracker["fps"] > 0 and tracker["auc_std"] == 0.0
        assert set(tracker["sequences"]) == {"SynA", "SynB", "VotC"}
        for seq in tracker["sequences"].values():
            assert set(seq) == SEQ_KEYS and _in_unit(seq["auc"])
            assert [s["seed"] for s in seq["seeds"]] == [0]
    assert summary["trackers"]["csrt"]["auc"] > 0.5  # an easy clip
    votc = summary["trackers"]["kcf"]["sequences"]["VotC"]["seeds"][0]
    assert votc["n_frames"] == N_FRAMES - 2 and votc["n_valid"] == N_FRAMES - 3
    assert summary["config"]["seeds_per_tracker"] == {"csrt": [0], "kcf": [0]}

    # Per-run files: OTB text, one row per frame from frame 0, the start frame's box given.
    boxes = read_otb_boxes(out / "results" / "kcf" / "VotC_s0.txt")
    assert boxes.shape == (N_FRAMES, 4)
    assert np.isnan(boxes[:2]).all() and np.isfinite(boxes[2:]).all()
    np.testing.assert_allclose(boxes[2], _clip(2).groundtruth[2])
    meta = json.loads((out / "results" / "kcf" / "VotC_s0.json").read_text())
    assert meta["start_frame"] == 2 and meta["n_frames"] == N_FRAMES - 2
    assert meta["tracked_frames"] == N_FRAMES - 3 and meta["mean_iterations"] is None
    assert meta["config"]["tracker"] == "kcf" and meta["fps"] > 0
    assert _is_png(out / "success.png") and _is_png(out / "precision.png")

    # A second run recomputes nothing: result files keep their mtimes.
    results = sorted((out / "results").rglob("*_s*.*"))
    assert len(results) == 12
    mtimes = [p.stat().st_mtime_ns for p in results]
    assert _eval(root, out, "--trackers", "csrt,kcf") == 0
    assert "0 runs done now, 6 already done" in capsys.readouterr().out
    assert [p.stat().st_mtime_ns for p in results] == mtimes
    assert _summary(out)["trackers"] == summary["trackers"]

    # A changed setting reruns what it affects; adding a tracker runs only its units.
    assert _eval(root, out, "--trackers", "kcf", "--max-frames", "4") == 0
    assert "3 runs done now, 0 already done" in capsys.readouterr().out
    assert read_otb_boxes(out / "results" / "kcf" / "SynA_s0.txt").shape == (4, 4)


def test_eval_timr_few_frames_reports_iterations(
    root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(cli, "EvalConfig", functools.partial(EvalConfig, timr_params=FAST))
    one = tmp_path / "one"
    _otb(one, "SynA", 0)
    out = tmp_path / "eval"
    assert _eval(one, out, "--trackers", "timr-mt", "--max-frames", "5") == 0
    timr = _summary(out)["trackers"]["timr-mt"]
    assert set(timr) == OTB_KEYS | {"mean_iterations"}
    assert timr["mean_iterations"] >= 1.0 and _in_unit(timr["auc"])
    seq = timr["sequences"]["SynA"]
    assert set(seq) == SEQ_KEYS | {"mean_iterations"}
    assert seq["seeds"][0]["n_frames"] == 5
    meta = json.loads((out / "results" / "timr-mt" / "SynA_s0.json").read_text())
    assert meta["config"]["timr_params"]["init_iterations"] == 15
    assert meta["iterations"] >= 4 and meta["tracked_frames"] == 4


def test_seeds_multiply_stochastic_trackers_only(root: Path, tmp_path: Path) -> None:
    out = tmp_path / "eval"
    assert _eval(root, out, "--trackers", "mil,kcf", "--seeds", "2") == 0
    summary = _summary(out)
    mil, kcf = summary["trackers"]["mil"], summary["trackers"]["kcf"]
    assert [s["seed"] for s in mil["sequences"]["SynA"]["seeds"]] == [0, 1]
    assert [s["seed"] for s in kcf["sequences"]["SynA"]["seeds"]] == [0]
    assert mil["auc_std"] >= 0.0 and _in_unit(mil["auc"])
    aucs = [s["auc"] for s in mil["sequences"]["SynA"]["seeds"]]
    assert mil["sequences"]["SynA"]["auc"] == pytest.approx(np.mean(aucs))
    assert mil["sequences"]["SynA"]["auc_std"] == pytest.approx(np.std(aucs))
    assert sorted(p.name for p in (out / "results" / "mil").glob("SynA_*.txt")) == [
        "SynA_s0.txt",
        "SynA_s1.txt",
    ]


def test_vot_protocol_accuracy_robustness_eao(root: Path, tmp_path: Path) -> None:
    out = tmp_path / "eval"
    assert _eval(root, out, "--trackers", "csrt,kcf", "--protocol", "both") == 0
    summary = _summary(out)
    assert set(summary) == {"trackers", "vot", "config"}
    for vot in summary["vot"].values():
        assert {"accuracy", "robustness", "eao"} <= set(vot)
        assert _in_unit(vot["accuracy"]) and _in_unit(vot["eao"]) and vot["robustness"] >= 0
    # 8-frame sequences: the EAO interval shrinks to what they can hold, for every tracker.
    assert summary["config"]["vot"]["eao_interval"] == [1, N_FRAMES - 1]
    meta = json.loads((out / "results_vot" / "csrt" / "VotC_s0.json").read_text())
    assert meta["inits"][0] == 2 and meta["config"]["vot_skip"] == 5


def test_unknown_tracker_is_a_clear_error(root: Path, tmp_path: Path) -> None:
    with pytest.raises(SystemExit) as exc:
        _eval(root, tmp_path / "x", "--trackers", "csrt,siamfc")
    assert exc.value.code == 2  # argparse's usage error


def test_unknown_tracker_message_names_the_known_ones(
    root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit):
        _eval(root, tmp_path / "x", "--trackers", "siamfc")
    err = capsys.readouterr().err
    assert "siamfc" in err and "timr-mt" in err and "csrt" in err and "nano" in err


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--trackers", "nano"], "--nano-dir"),
        (["--seeds", "0"], "at least 1"),
    ],
)
def test_bad_settings_are_clear_errors(
    root: Path, tmp_path: Path, args: list[str], message: str
) -> None:
    with pytest.raises(SystemExit, match=message):
        _eval(root, tmp_path / "x", *args)


def test_ray_without_ray_installed_is_a_clear_error(
    root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *args: None)
    with pytest.raises(SystemExit, match=r"timr-studio\[ray\]"):
        _eval(root, tmp_path / "x", "--trackers", "kcf", "--ray", "auto")


def test_empty_root_is_a_clear_error(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit, match="no sequences"):
        _eval(tmp_path / "empty", tmp_path / "x", "--trackers", "kcf")


def test_sequences_without_groundtruth_after_the_start_are_tracked_not_scored(
    tmp_path: Path,
) -> None:
    data = tmp_path / "data"
    _otb(data, "SynA", 0)
    clip = _clip(1)
    _write_frames(data / "FirstOnly" / "img", clip.frames)
    gt = np.full_like(clip.groundtruth, np.nan)
    gt[0] = clip.groundtruth[0]
    write_otb_boxes(data / "FirstOnly" / "groundtruth_rect.txt", gt)
    _write_frames(data / "NoBoxes" / "img", clip.frames)
    write_otb_boxes(data / "NoBoxes" / "groundtruth_rect.txt", np.full_like(gt, np.nan))
    out = tmp_path / "eval"
    assert _eval(data, out, "--trackers", "kcf") == 0
    summary = _summary(out)
    assert set(summary["trackers"]["kcf"]["sequences"]) == {"SynA"}
    assert summary["config"]["unscored_sequences"] == ["FirstOnly"]
    assert summary["config"]["skipped_sequences"] == ["NoBoxes"]
    assert (out / "results" / "kcf" / "FirstOnly_s0.txt").is_file()


def test_local_process_pool_gives_the_same_results(root: Path, tmp_path: Path) -> None:
    here, pool = tmp_path / "here", tmp_path / "pool"
    assert _eval(root, here, "--trackers", "kcf") == 0
    assert _eval(root, pool, "--trackers", "kcf", "--jobs", "2") == 0
    for name in ("SynA", "SynB", "VotC"):
        np.testing.assert_array_equal(
            read_otb_boxes(here / "results" / "kcf" / f"{name}_s0.txt"),
            read_otb_boxes(pool / "results" / "kcf" / f"{name}_s0.txt"),
        )
    assert _summary(pool)["config"]["jobs"] == 2


def test_format_table_lists_trackers_best_first(root: Path, tmp_path: Path) -> None:
    config = EvalConfig(
        roots=(root,), trackers=("kcf", "csrt"), out=tmp_path / "eval", progress=False
    )
    result = run_evaluation(config)
    assert result.computed == 6 and result.skipped == 0 and not result.errors
    table = evaluation.format_table(result.summary)
    overall, per_sequence = table.split("\n\n")[:2]
    order = [r.split()[0] for r in overall.splitlines()[1:]]
    aucs = {n: t["auc"] for n, t in result.summary["trackers"].items()}
    assert order == sorted(aucs, key=lambda n: -aucs[n])
    header, *rows = per_sequence.splitlines()
    assert header.split()[1:] == order  # the per-sequence table: same order, one row each
    assert len(rows) == len(result.summary["trackers"][order[0]]["sequences"])
    assert all("±" in r for r in rows)


# --------------------------------------------------------------------------- the runners


class _ScriptedPeer:
    """Follows the ground truth except on the frames it is told to lose the target on."""

    name = "scripted"
    iterative = True
    stochastic = False

    def __init__(self, gt: np.ndarray, lose_on: set[int]) -> None:
        self.gt, self.lose_on = gt, lose_on
        self.frame = -1
        self.inits: list[int] = []

    def initialize(self, frame: np.ndarray, box_xywh: np.ndarray) -> None:
        self.frame = int(frame[0, 0, 0])
        self.inits.append(self.frame)

    def track(self, frame: np.ndarray) -> TrackResult:
        self.frame = int(frame[0, 0, 0])
        box = self.gt[self.frame].copy()
        if self.frame in self.lose_on or not np.isfinite(box).all():
            box = np.array([500.0, 500.0, 10.0, 10.0])
        return TrackResult(box, 2, None, 0.01)


def _numbered(gt: np.ndarray) -> Sequence:
    """A sequence whose frame ``i`` holds the value ``i`` (so a peer knows where it is)."""
    frames = np.zeros((len(gt), 16, 16, 3), np.uint8)
    frames[:, 0, 0, 0] = np.arange(len(gt))
    return Sequence.from_frames("numbered", frames, gt)


def test_supervised_run_reinitialises_five_frames_after_a_failure() -> None:
    gt = np.tile([[10.0, 10.0, 20.0, 20.0]], (30, 1))
    gt[8] = np.nan  # the re-init due on frame 8 waits for ground truth (frame 9)
    peer = _ScriptedPeer(gt, lose_on={3, 20})
    record = run_tracker(peer, _numbered(gt), 0, 30, reinit_after=5)
    assert record.inits == (0, 9, 25) and record.failures == (3, 20)
    assert peer.inits == [0, 9, 25]
    assert np.isnan(record.boxes[4:9]).all() and np.isfinite(record.boxes[9:21]).all()
    assert record.tracked_frames == 3 + 11 + 4 and record.iterations == 2 * 18


def test_supervised_run_stops_when_the_reinit_falls_past_the_end() -> None:
    gt = np.tile([[10.0, 10.0, 20.0, 20.0]], (10, 1))
    record = run_tracker(_ScriptedPeer(gt, {7}), _numbered(gt), 0, 10, reinit_after=5)
    assert record.inits == (0,) and record.failures == (7,)
    assert np.isnan(record.boxes[8:]).all()


def test_one_pass_run_never_reinitialises_and_tracks_absent_frames() -> None:
    gt = np.tile([[10.0, 10.0, 20.0, 20.0]], (12, 1))
    gt[[0, 1, 6]] = np.nan
    peer = _ScriptedPeer(gt, lose_on={4})
    record = run_tracker(peer, _numbered(gt), 2, 10)
    assert record.inits == (2,) and record.failures == () and peer.inits == [2]
    assert record.boxes.shape == (10, 4) and np.isnan(record.boxes[:2]).all()
    assert np.isfinite(record.boxes[2:]).all() and record.tracked_frames == 7


# --------------------------------------------------------------------------- Ray, real data


@pytest.mark.slow
def test_ray_pool_runs_the_same_units(root: Path, tmp_path: Path) -> None:
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False)
    try:
        config = EvalConfig(
            roots=(root,),
            trackers=("kcf",),
            out=tmp_path / "ray",
            ray_address="auto",
            jobs=2,
            progress=False,
        )
        result = run_evaluation(config)
    finally:
        ray.shutdown()
    assert result.computed == 3 and not result.errors
    here = run_evaluation(
        EvalConfig(roots=(root,), trackers=("kcf",), out=tmp_path / "here", progress=False)
    )
    assert result.summary["trackers"]["kcf"]["auc"] == here.summary["trackers"]["kcf"]["auc"]
    for name in ("SynA", "SynB", "VotC"):
        np.testing.assert_array_equal(
            read_otb_boxes(tmp_path / "ray" / "results" / "kcf" / f"{name}_s0.txt"),
            read_otb_boxes(tmp_path / "here" / "results" / "kcf" / f"{name}_s0.txt"),
        )


@pytest.mark.data
@pytest.mark.skipif(not DATA.is_dir(), reason=f"real sequences not found at {DATA}")
def test_real_sequences_csrt_kcf(tmp_path: Path) -> None:
    out = tmp_path / "eval"
    code = main(
        [
            "eval",
            "--root",
            str(DATA / "eval"),
            "--trackers",
            "kcf,csrt",
            "--max-frames",
            "20",
            "--out",
            str(out),
            "--quiet",
        ]
    )
    assert code == 0
    summary = _summary(out)
    for tracker in summary["trackers"].values():
        assert len(tracker["sequences"]) == 11
        assert 0.3 < tracker["auc"] <= 1.0 and tracker["fps"] > 0
    assert _is_png(out / "success.png")


@pytest.mark.parametrize("native", [True, False])
def test_a_unit_s_settings_record_what_bfloat16_auto_runs_on_this_cpu(monkeypatch, native):
    """A result made with native bfloat16 is not one made without: resuming on the other
    kind of CPU reruns it."""
    import tracker_core.params as params_module
    from tracker_core.evaluation import WorkUnit

    monkeypatch.setattr(params_module, "bf16_native", lambda: native)
    unit = WorkUnit("timr-mt", "/data", "Dog1", 0, "otb", None, None, None, 0)
    assert unit.settings()["timr_params"]["bfloat16"] == ("training" if native else "off")
    off = dataclasses.replace(unit, timr_params=TrackerParams(bfloat16="off"))
    assert off.settings()["timr_params"]["bfloat16"] == "off"
