"""TIMR in the GOT-10k toolkit: its experiments run unchanged and agree with `timr eval`.

The sequences are synthetic (exact ground truth), written in the layouts the toolkit reads:
OTB (1-based ``groundtruth_rect.txt``, ``img/0001.jpg``), a 640x480 one and a portrait
480x640 one, and GOT-10k's val split (0-based, ``list.txt``, label files).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

got10k = pytest.importorskip("got10k", reason="the GOT-10k toolkit (dev extra) is not installed")

from got10k.datasets import OTB  # noqa: E402
from got10k.experiments import ExperimentGOT10k, ExperimentOTB  # noqa: E402
from PIL import Image  # noqa: E402

from tests.clips import FAST  # noqa: E402
from tracker_core.datasets import write_otb_boxes  # noqa: E402
from tracker_core.evaluation import EvalConfig, run_evaluation  # noqa: E402
from tracker_core.integrations.got10k import TIMR  # noqa: E402
from tracker_core.synthetic import SyntheticConfig, SyntheticSequence, make_sequence  # noqa: E402

N_FRAMES = 8
#: (OTB2015 name the toolkit knows, width, height, seed)
OTB_SEQUENCES = (("Basketball", 640, 480, 1), ("Car4", 480, 640, 2))


def _clip(width: int, height: int, seed: int) -> SyntheticSequence:
    return make_sequence(
        SyntheticConfig(
            n_frames=N_FRAMES,
            seed=seed,
            width=width,
            height=height,
            target_size=(70.0, 90.0),
            speed=3.0,
            camera_pan=0.0,
            occlusion=False,
            blur=False,
            illumination=False,
        )
    )


def _write_jpegs(folder: Path, frames: np.ndarray, pattern: str) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for i, frame in enumerate(frames):
        cv2.imwrite(str(folder / (pattern % (i + 1))), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))


@pytest.fixture(scope="module")
def otb_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("otb")
    for name, width, height, seed in OTB_SEQUENCES:
        clip = _clip(width, height, seed)
        _write_jpegs(root / name / "img", clip.frames, "%04d.jpg")
        write_otb_boxes(root / name / "groundtruth_rect.txt", clip.groundtruth)  # 1-based
    return root


@pytest.fixture
def offline_otb(monkeypatch: pytest.MonkeyPatch) -> None:
    """ExperimentOTB builds ``OTB(root, version, download=True)``, which fetches the 100
    sequences it does not find: the one change here is to read only what is on disk."""
    import got10k.experiments.otb as otb_module

    monkeypatch.setattr(
        otb_module, "OTB", lambda root, version, download: OTB(root, version, download=False)
    )


def _timr_eval(root: Path, out: Path) -> dict:
    run_evaluation(
        EvalConfig(
            roots=(root,),
            trackers=("timr-mt",),
            out=out,
            timr_params=FAST,
            threads=1,  # the toolkit's run beside it has one torch thread (one_torch_thread)
            progress=False,
        )
    )
    return json.loads((out / "summary.json").read_text())


def _eval_boxes(out: Path, name: str) -> np.ndarray:
    """timr eval's result file: OTB text, 1-based x,y,w,h, one row per frame."""
    return np.loadtxt(out / "results" / "timr-mt" / f"{name}_s0.txt", delimiter=",")


@pytest.mark.usefixtures("one_torch_thread", "offline_otb")
def test_experiment_otb_matches_timr_eval(otb_root: Path, tmp_path: Path) -> None:
    experiment = ExperimentOTB(
        str(otb_root),
        version=2015,
        result_dir=str(tmp_path / "results"),
        report_dir=str(tmp_path / "reports"),
    )
    assert experiment.dataset.seq_names == sorted(n for n, *_ in OTB_SEQUENCES)
    tracker = TIMR(mode="mt", seed=0, params=FAST)
    experiment.run(tracker)
    report = experiment.report([tracker.name])["timr-mt"]
    assert tracker.weights_used == "default"  # the shipped model, as timr eval's default

    summary = _timr_eval(otb_root, tmp_path / "eval")
    ours = summary["trackers"]["timr-mt"]
    for name, width, height, _ in OTB_SEQUENCES:
        toolkit = np.loadtxt(
            tmp_path / "results" / "OTB2015" / "timr-mt" / f"{name}.txt", delimiter=","
        )
        assert toolkit.shape == (N_FRAMES, 4)
        # the toolkit writes 3 decimals; the boxes move, so this is not the first box again
        np.testing.assert_allclose(toolkit, _eval_boxes(tmp_path / "eval", name), atol=6e-4)
        assert np.ptp(toolkit[:, 0]) > 3.0 and toolkit[:, 2:].min() > 10
        assert (toolkit[:, 0] + toolkit[:, 2]).max() <= width + 1
        assert (toolkit[:, 1] + toolkit[:, 3]).max() <= height + 1
        seq = ours["sequences"][name]
        assert report["seq_wise"][name]["success_score"] == pytest.approx(seq["auc"], abs=1e-6)
        assert report["seq_wise"][name]["precision_score"] == pytest.approx(seq["prec20"])
    assert report["overall"]["success_score"] == pytest.approx(ours["auc"], abs=1e-6)
    assert report["overall"]["success_score"] > 0.5  # it tracked: a real run, not a stub
    assert (tmp_path / "reports" / "OTB2015" / "timr-mt" / "success_plots.png").is_file()


def _got10k_val(root: Path) -> list[str]:
    names = ["GOT-10k_Val_000001", "GOT-10k_Val_000002"]
    for i, name in enumerate(names):
        clip = _clip(640, 480, 10 + i)
        folder = root / "val" / name
        _write_jpegs(folder, clip.frames, "%08d.jpg")
        np.savetxt(folder / "groundtruth.txt", clip.groundtruth, fmt="%.4f", delimiter=",")
        n = len(clip.frames)
        np.savetxt(folder / "absence.label", np.zeros(n), fmt="%d")
        np.savetxt(folder / "cover.label", np.full(n, 8), fmt="%d")
        np.savetxt(folder / "cut_by_image.label", np.zeros(n), fmt="%d")
        (folder / "meta_info.ini").write_text(
            "[METAINFO]\nobject_class: square\nmotion_class: translation\n"
            f"resolution: (640, 480)\nanno_fps: 10Hz\nvideo_frames: {n}\n"
        )
    (root / "val" / "list.txt").write_text("\n".join(names) + "\n")
    return names


@pytest.mark.usefixtures("one_torch_thread")
def test_experiment_got10k_with_zero_based_boxes_matches_timr_eval(tmp_path: Path) -> None:
    root = tmp_path / "GOT-10k"
    names = _got10k_val(root)
    experiment = ExperimentGOT10k(
        str(root),
        subset="val",
        result_dir=str(tmp_path / "results"),
        report_dir=str(tmp_path / "reports"),
    )
    tracker = TIMR(mode="mt", seed=0, params=FAST, one_based=False)
    experiment.run(tracker)
    report = experiment.report([tracker.name])["timr-mt"]["overall"]
    _timr_eval(root, tmp_path / "eval")
    ious = []
    for name in names:
        record_dir = tmp_path / "results" / "GOT-10k" / "timr-mt" / name
        runs = sorted(record_dir.glob(f"{name}_[0-9]*.txt"))
        assert len(runs) == 1  # deterministic (fixed seed): one repetition, not three
        toolkit = np.loadtxt(runs[0], delimiter=",")
        ours = _eval_boxes(tmp_path / "eval", name) - [1, 1, 0, 0]  # OTB text is 1-based
        np.testing.assert_allclose(toolkit, ours, atol=6e-4)
        gt = np.loadtxt(root / "val" / name / "groundtruth.txt", delimiter=",")
        ious.append(_iou(toolkit[1:], gt[1:]))
    assert report["ao"] == pytest.approx(float(np.mean(np.concatenate(ious))), abs=1e-3)
    assert report["ao"] > 0.4  # it tracked


def _iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    x1 = np.maximum(a[:, 0], b[:, 0])
    y1 = np.maximum(a[:, 1], b[:, 1])
    x2 = np.minimum(a[:, 0] + a[:, 2], b[:, 0] + b[:, 2])
    y2 = np.minimum(a[:, 1] + a[:, 3], b[:, 1] + b[:, 3])
    inter = np.clip(x2 - x1, 0, None) * np.clip(y2 - y1, 0, None)
    return inter / (a[:, 2] * a[:, 3] + b[:, 2] * b[:, 3] - inter)


def test_pil_input_any_mode_and_the_contract(tmp_path: Path) -> None:
    clip = _clip(640, 480, 3)
    tracker = TIMR(mode="st", seed=4, params=FAST, one_based=False)
    with pytest.raises(RuntimeError, match="init"):
        tracker.update(Image.fromarray(clip.frames[0]))
    with pytest.raises(ValueError, match="positive size"):
        tracker.init(Image.fromarray(clip.frames[0]), [10, 10, 0, 20])
    with pytest.raises(ValueError, match="mode"):
        TIMR(mode="xx")  # type: ignore[arg-type]
    tracker.init(Image.fromarray(clip.frames[0]).convert("RGBA"), clip.groundtruth[0])
    box = tracker.update(Image.fromarray(clip.frames[1]).convert("L"))
    assert box.shape == (4,) and np.isfinite(box).all()
    assert _iou(box[None], clip.groundtruth[1][None])[0] > 0.3
    assert tracker.name == "timr-st" and tracker.is_deterministic
