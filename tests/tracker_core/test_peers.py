"""Peers behind one interface: TIMR and OpenCV trackers on a tiny synthetic sequence."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.clips import easy_clip
from tracker_core.boxes import iou_cxcywh, xywh_to_cxcywh
from tracker_core.params import TrackerParams
from tracker_core.peers import (
    PEERS,
    OpenCVPeer,
    SingleObjectTracker,
    TrackResult,
    make_peer,
    peer_spec,
    to_cv_rect,
)
from tracker_core.synthetic import SyntheticSequence

NANO_DIR = Path(__file__).resolve().parents[2].parent / "shared" / "peers" / "nanotrack_v2"
# A cheaper first frame than the thesis defaults: this tests the wrapper, not TIMR.
FAST = TrackerParams(
    init_positives=100, init_negatives=300, init_transform_pool=243, init_iterations=15
)


@pytest.fixture(scope="module")
def clip() -> SyntheticSequence:
    """An easy clip (no occlusion, blur or lighting changes): every peer should follow it."""
    return easy_clip(6, seed=3)


def _run(peer: SingleObjectTracker, clip: SyntheticSequence, n: int) -> list[TrackResult]:
    peer.initialize(clip.frames[0], clip.groundtruth[0])
    return [peer.track(clip.frames[i]) for i in range(1, n)]


def _mean_iou(results: list[TrackResult], clip: SyntheticSequence) -> float:
    pred = np.array([r.box_xywh for r in results])
    gt = clip.groundtruth[1 : 1 + len(results)]
    return float(iou_cxcywh(xywh_to_cxcywh(pred), xywh_to_cxcywh(gt)).mean())


# MIL is not deterministic (peers.py): its bound is looser so the test does not flake.
@pytest.mark.parametrize(("name", "min_iou"), [("csrt", 0.5), ("kcf", 0.5), ("mil", 0.3)])
def test_opencv_peers_track(name: str, min_iou: float, clip: SyntheticSequence) -> None:
    peer = make_peer(name, seed=0)
    assert peer.name == name and not peer.iterative
    assert peer.stochastic is peer_spec(name).stochastic
    results = _run(peer, clip, 6)
    assert all(r.box_xywh.shape == (4,) and r.box_xywh.dtype == np.float64 for r in results)
    assert all(r.iterations is None and r.seconds >= 0 for r in results)
    assert _mean_iou(results, clip) > min_iou


@pytest.mark.parametrize("name", ["csrt", "kcf"])
def test_deterministic_peers_repeat_exactly(name: str, clip: SyntheticSequence) -> None:
    assert not peer_spec(name).stochastic
    first, again = (_run(make_peer(name, seed=0), clip, 6) for _ in range(2))
    np.testing.assert_array_equal([r.box_xywh for r in first], [r.box_xywh for r in again])


def test_timr_peer_reports_iterations_and_reinitialises(clip: SyntheticSequence) -> None:
    peer = make_peer("timr-mt", seed=1, timr_params=FAST)
    assert peer.name == "timr-mt" and peer.iterative and peer.stochastic
    results = _run(peer, clip, 3)
    for r in results:
        assert r.iterations is not None and r.iterations >= 1
        assert r.confidence is not None and 0.0 <= r.confidence <= 1.0
        assert np.isfinite(r.box_xywh).all()
    assert _mean_iou(results, clip) > 0.3
    # Re-initialising on a later frame starts afresh from the given box.
    peer.initialize(clip.frames[3], clip.groundtruth[3])
    assert np.isfinite(peer.track(clip.frames[4]).box_xywh).all()


class _LosingTracker:
    """Stands in for a cv2.Tracker: finds the target once, then loses it."""

    def __init__(self) -> None:
        self.calls = 0

    def init(self, image: np.ndarray, rect: tuple[int, int, int, int]) -> None:
        assert image.dtype == np.uint8 and all(isinstance(v, int) for v in rect)

    def update(self, image: np.ndarray) -> tuple[bool, tuple[int, int, int, int]]:
        self.calls += 1
        return (self.calls == 1, (7, 8, 9, 10) if self.calls == 1 else (0, 0, 0, 0))


def test_lost_target_keeps_the_last_box(clip: SyntheticSequence) -> None:
    peer = OpenCVPeer("fake", _LosingTracker)
    peer.initialize(clip.frames[0], np.array([1.2, 2.6, 20.0, 30.0]))
    boxes = [peer.track(clip.frames[i]).box_xywh.tolist() for i in (1, 2, 3)]
    assert boxes == [[7, 8, 9, 10]] * 3


@pytest.mark.parametrize(
    ("box", "rect"),
    [
        ((1.2, 2.6, 20.0, 30.0), (1, 3, 20, 30)),  # corners rounded
        ((0.4, 0.4, 0.2, 0.2), (0, 0, 1, 1)),  # at least one pixel
        ((-10.0, -5.0, 30.0, 20.0), (0, 0, 20, 15)),  # cut to the frame
        ((150.0, 110.0, 40.0, 40.0), (150, 110, 10, 10)),
        ((500.0, 500.0, 10.0, 10.0), (159, 119, 1, 1)),  # outside: a pixel at the corner
    ],
)
def test_to_cv_rect(box: tuple[float, ...], rect: tuple[int, ...]) -> None:
    assert to_cv_rect(np.array(box), 160, 120) == rect


def test_registry_names_and_unknown_name() -> None:
    assert set(PEERS) == {"timr-mt", "timr-st", "csrt", "kcf", "mil", "nano"}
    assert peer_spec("timr-st").stochastic and not peer_spec("kcf").stochastic
    with pytest.raises(ValueError, match=r"unknown tracker 'siamfc'.*timr-mt.*csrt"):
        make_peer("siamfc", seed=0)


def test_nano_needs_its_files(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="nanotrack_backbone_sim.onnx"):
        make_peer("nano", seed=0)
    with pytest.raises(FileNotFoundError, match="nanotrack_head_sim.onnx"):
        make_peer("nano", seed=0, nano_dir=tmp_path)


def test_track_before_initialize_is_an_error(clip: SyntheticSequence) -> None:
    for name in ("kcf", "timr-st"):
        with pytest.raises(RuntimeError, match="initialize"):
            make_peer(name, seed=0).track(clip.frames[0])


def test_bad_initial_box_is_an_error(clip: SyntheticSequence) -> None:
    with pytest.raises(ValueError, match="positive size"):
        make_peer("kcf", seed=0).initialize(clip.frames[0], np.array([1.0, 2.0, 0.0, 5.0]))


@pytest.mark.skipif(not NANO_DIR.is_dir(), reason=f"NanoTrack files not found at {NANO_DIR}")
def test_nano_tracks_with_a_score_and_repeats_exactly(clip: SyntheticSequence) -> None:
    peer: Any = make_peer("nano", seed=0, nano_dir=NANO_DIR)
    assert not peer.stochastic
    results = _run(peer, clip, 6)
    assert all(r.confidence is not None and 0.0 <= r.confidence <= 1.0 for r in results)
    assert _mean_iou(results, clip) > 0.5
    again = _run(make_peer("nano", seed=0, nano_dir=NANO_DIR), clip, 6)
    np.testing.assert_array_equal([r.box_xywh for r in results], [r.box_xywh for r in again])
