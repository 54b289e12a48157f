"""Synthetic sequences: determinism, exact ground truth, occlusion bookkeeping, video output."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from tracker_core.datasets import Sequence, load_sequences
from tracker_core.synthetic import SyntheticConfig, make_sequence, write_video

SMALL = SyntheticConfig(width=160, height=120, n_frames=40, target_size=(16.0, 40.0), speed=2.0)
FG = np.array([200, 40, 40], np.uint8)
BG = np.array([20, 120, 220], np.uint8)


def _flat(colour: np.ndarray) -> np.ndarray:
    return np.broadcast_to(colour, (8, 8, 3)).copy()


def _clean(config: SyntheticConfig, **changes: object) -> SyntheticConfig:
    """No effects: what is rendered is the target alone over the background."""
    return replace(config, occlusion=False, illumination=False, blur=False, **changes)


def test_default_shapes() -> None:
    # (no wall-clock bound: this machine's load decides it; rendering cost is not a contract)
    seq = make_sequence(SyntheticConfig())
    assert seq.frames.shape == (150, 480, 640, 3) and seq.frames.dtype == np.uint8
    assert seq.groundtruth.shape == (150, 4) and seq.groundtruth.dtype == np.float64
    assert seq.occlusion.shape == (150,) and seq.occluder.shape == (150, 4)
    assert np.isfinite(seq.groundtruth).all() and (seq.groundtruth[:, 2:] > 0).all()


def test_same_seed_same_frames_other_seed_different() -> None:
    a, b = make_sequence(SMALL), make_sequence(SMALL)
    np.testing.assert_array_equal(a.frames, b.frames)
    np.testing.assert_array_equal(a.groundtruth, b.groundtruth)
    np.testing.assert_array_equal(a.occlusion, b.occlusion)
    c = make_sequence(replace(SMALL, seed=1))
    assert not np.array_equal(a.groundtruth, c.groundtruth)
    assert np.abs(a.frames.astype(int) - c.frames).mean() > 10


def test_effects_do_not_change_the_trajectory() -> None:
    """Each effect draws from its own generator: switching one off keeps the rest."""
    full = make_sequence(SMALL)
    plain = make_sequence(_clean(SMALL))
    np.testing.assert_array_equal(full.groundtruth, plain.groundtruth)
    assert not np.array_equal(full.frames, plain.frames)


def test_motion_scale_and_frame_coverage() -> None:
    seq = make_sequence(SyntheticConfig(seed=3))
    centres = seq.groundtruth[:, :2] + seq.groundtruth[:, 2:] / 2
    steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
    assert 0.5 < steps.mean() < 10 and steps.max() < 15  # smooth, moving
    width = seq.groundtruth[:, 2]
    assert 1.2 < width.max() / width.min() < 1.9  # scale changes, within +-30 %
    ratio = seq.groundtruth[:, 2] / seq.groundtruth[:, 3]
    np.testing.assert_allclose(ratio, ratio[0])  # aspect kept
    # Mostly in frame: the centre never leaves the frame.
    assert (centres >= 0).all() and (centres[:, 0] <= 640).all() and (centres[:, 1] <= 480).all()


def _edges(profile: np.ndarray) -> tuple[float, float]:
    """The 50 % crossings of a coverage profile sampled at pixel centres ``j + 0.5``."""
    inside = np.flatnonzero(profile >= 0.5)
    first, last = int(inside[0]), int(inside[-1])
    a, b = profile[first - 1], profile[first]
    left = first - 0.5 + (0.5 - a) / (b - a)
    a, b = profile[last], profile[last + 1]
    right = last + 0.5 + (a - 0.5) / (a - b)
    return left, right


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_groundtruth_is_where_the_target_is_rendered(seed: int) -> None:
    config = _clean(
        SyntheticConfig(seed=seed, n_frames=60),
        target_texture=_flat(FG),
        background_texture=_flat(BG),
    )
    seq = make_sequence(config)
    coverage = (seq.frames[..., 0].astype(np.float64) - BG[0]) / (float(FG[0]) - BG[0])
    checked = 0
    for i in range(0, len(seq), 3):
        x, y, w, h = seq.groundtruth[i]
        if x < 2 or y < 2 or x + w > 638 or y + h > 478:
            continue  # an edge outside the frame cannot be measured
        row = coverage[i, int(y + h / 2)]
        column = coverage[i, :, int(x + w / 2)]
        left, right = _edges(row)
        top, bottom = _edges(column)
        # 0.3, not 0.5: a half-pixel convention slip must fail this.
        np.testing.assert_allclose([left, right, top, bottom], [x, x + w, y, y + h], atol=0.3)
        assert coverage[i].sum() == pytest.approx(w * h, rel=0.02)
        checked += 1
    assert checked >= 10


def test_occlusion_fraction_matches_pixels() -> None:
    config = replace(SyntheticConfig(seed=4), illumination=False, blur=False)
    occluded = make_sequence(config)
    clear = make_sequence(replace(config, occlusion=False))
    assert not clear.occlusion.any() and np.isnan(clear.occluder).all()
    assert ((occluded.occlusion >= 0) & (occluded.occlusion <= 1)).all()
    assert occluded.occlusion.max() > 0.3
    measured = []
    for i in np.flatnonzero(occluded.occlusion > 0.05):
        x, y, w, h = occluded.groundtruth[i]
        x0, y0, x1, y1 = int(np.ceil(x)), int(np.ceil(y)), int(x + w), int(y + h)
        if x0 < 0 or y0 < 0 or x1 > 640 or y1 > 480:
            continue
        diff = np.abs(occluded.frames[i, y0:y1, x0:x1].astype(int) - clear.frames[i, y0:y1, x0:x1])
        changed = diff.max(axis=2) > 8
        measured.append((changed.mean(), occluded.occlusion[i]))
    assert len(measured) >= 5
    got, want = np.array(measured).T
    np.testing.assert_allclose(got, want, atol=0.12)


@pytest.mark.parametrize("seed", range(6))
def test_every_sequence_has_an_occlusion(seed: int) -> None:
    seq = make_sequence(replace(SMALL, seed=seed))
    assert seq.occlusion.max() > 0


def test_illumination_and_blur_change_frames_not_groundtruth() -> None:
    base = _clean(SMALL)
    plain = make_sequence(base)
    lit = make_sequence(replace(base, illumination=True))
    np.testing.assert_array_equal(lit.frames[0], plain.frames[0])  # gain starts at 1
    ratio = lit.frames.reshape(len(lit), -1).mean(1) / plain.frames.reshape(len(lit), -1).mean(1)
    assert ratio.max() - ratio.min() > 0.1
    blurred = make_sequence(replace(base, blur=True))
    np.testing.assert_array_equal(blurred.groundtruth, plain.groundtruth)
    changed = [not np.array_equal(a, b) for a, b in zip(blurred.frames, plain.frames, strict=True)]
    assert 0 < sum(changed) < len(changed)  # some frames only


def test_user_textures_are_used() -> None:
    rng = np.random.default_rng(0)
    textures = tuple(rng.integers(0, 256, (64, 64, 3), dtype=np.uint8) for _ in range(3))
    seq = make_sequence(replace(SMALL, textures=textures))
    plain = make_sequence(SMALL)
    np.testing.assert_array_equal(seq.groundtruth, plain.groundtruth)
    assert not np.array_equal(seq.frames, plain.frames)
    assert replace(SMALL, textures=textures) == SMALL  # arrays are not compared


@pytest.mark.parametrize(
    "changes",
    [
        {"target_size": (300.0, 400.0)},
        {"n_frames": 0},
        {"textures": (np.zeros((4, 4), np.uint8),)},
        {"target_texture": np.zeros((8, 8, 3), np.float32)},
        {"scale_amplitude": 0.95},
    ],
)
def test_bad_configs_are_rejected(changes: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        replace(SMALL, **changes)


def test_to_sequence_is_a_dataset_sequence() -> None:
    synthetic = make_sequence(SMALL)
    seq = synthetic.to_sequence("syn")
    assert isinstance(seq, Sequence) and seq.name == "syn" and len(seq) == len(synthetic)
    np.testing.assert_array_equal(seq.groundtruth, synthetic.groundtruth)
    np.testing.assert_array_equal(seq.frame(7), synthetic.frames[7])
    assert (seq.width, seq.height) == (160, 120)
    assert sum(1 for _ in seq.iter_frames()) == len(synthetic)


def test_odd_sizes_render_and_encode(tmp_path: Path) -> None:
    synthetic = make_sequence(replace(SMALL, width=161, height=121, n_frames=8))
    assert synthetic.frames.shape == (8, 121, 161, 3)
    write_video(synthetic.frames, tmp_path / "odd.mp4")
    seq = load_sequences(tmp_path / "odd.mp4")[0]
    assert len(seq) == 8 and (seq.width, seq.height) == (161, 121)


def test_write_video_reads_back_with_same_count(tmp_path: Path) -> None:
    synthetic = make_sequence(SMALL)
    path = tmp_path / "syn.mp4"
    assert write_video(synthetic.frames, path, fps=30) in ("libx264", "mpeg4")
    seq = load_sequences(path)[0]
    assert len(seq) == len(synthetic)
    decoded = np.stack([frame for _, frame in seq.iter_frames()])
    assert np.abs(decoded.astype(int) - synthetic.frames).mean() < 6.0


def test_write_video_rejects_bad_frames(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no frames"):
        write_video([], tmp_path / "a.mp4")
    with pytest.raises(ValueError, match="uint8"):
        write_video([np.zeros((8, 8, 3), np.float32)], tmp_path / "b.mp4")
    frames = [np.zeros((8, 8, 3), np.uint8), np.zeros((8, 10, 3), np.uint8)]
    with pytest.raises(ValueError, match="the first was"):
        write_video(frames, tmp_path / "c.mp4")
