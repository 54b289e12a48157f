"""``TIMRTracker.learn_keyframes``: a tracker initialised on one frame also learns from boxes
given on other frames (an annotator's keyframes, issue 14)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from tracker_core.boxes import Box, xywh_to_cxcywh
from tracker_core.params import TrackerParams
from tracker_core.runner import create_tracker
from tracker_core.synthetic import SyntheticConfig, make_sequence
from tracker_core.tracker import TIMRTracker

# The target moves and grows: its box on frame 40 barely overlaps frame 0's.
MOVING = SyntheticConfig(
    n_frames=41,
    seed=5,
    width=320,
    height=240,
    speed=3.0,
    occlusion=False,
    blur=False,
    illumination=False,
    target_size=(50.0, 70.0),
    camera_pan=0.0,
)
PARAMS = TrackerParams(
    init_positives=100, init_negatives=300, init_transform_pool=243, init_iterations=10
)


@pytest.fixture(scope="module")
def seq():
    return make_sequence(MOVING)


def _box(seq, i: int) -> Box:
    return Box.from_xywh(*seq.groundtruth[i])


def _tracker(seq, params: TrackerParams = PARAMS, seed: int = 0) -> TIMRTracker:
    tracker = create_tracker("mt", None, seed, params).tracker
    tracker.initialize(seq.frames[0], _box(seq, 0))
    return tracker


def _online(tracker: TIMRTracker) -> list[torch.Tensor]:
    return [q.detach().clone() for q in tracker.net.online_parameters()]


def _target_scores(tracker: TIMRTracker, frame: np.ndarray, box: Box) -> tuple[float, float]:
    """P(target) of ``box`` on ``frame`` and the mean over boxes shifted a box-width away."""
    from tracker_core.patches import as_rgb
    from tracker_core.tracker import _FrameFeatures

    target = box.to_array()
    shifted = np.array([target + [dx * target[2], dy * target[3], 0, 0] for dx, dy in SHIFTS])
    ff = _FrameFeatures(as_rgb(frame), target, [])
    _, conf = tracker._score(tracker._features(ff, np.vstack([target[None], shifted])))
    return float(conf[0]), float(conf[1:].mean())


SHIFTS = [(1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0)]


def test_no_keyframes_change_nothing(seq):
    a, b = _tracker(seq), _tracker(seq)
    before = _online(a)
    assert a.learn_keyframes([]) is None
    for x, y in zip(before, _online(a), strict=True):
        assert torch.equal(x, y)
    for i in range(1, 6):  # the random stream is untouched too: the same boxes
        np.testing.assert_array_equal(a.track(seq.frames[i]).box, b.track(seq.frames[i]).box)


def test_keyframes_go_to_the_long_memory_at_first_frame_size(seq):
    tracker = _tracker(seq)
    p = tracker.params
    short_before = len(tracker._memories.short)
    update = tracker.learn_keyframes(
        [(seq.frames[20], _box(seq, 20)), (seq.frames[40], _box(seq, 40))]
    )
    assert update is not None
    assert update.reason == "first_frame" and update.memory == "long"
    assert update.memory_frames == 3  # the first frame and the two keyframes
    assert len(update.confidence_losses) == p.update_iterations
    assert update.seconds > 0
    assert len(tracker._memories.short) == short_before  # failure updates: recent frames only
    frames = tracker._memories.long.frames()
    assert [f.index for f in frames] == [0, 0, 0]  # stamped with the current frame
    for f in frames[1:]:
        assert len(f.positives) == p.init_memory_positives
        assert len(f.transform_features) == p.transform_batch
        assert 0.8 * p.init_memory_negatives <= len(f.negatives) <= p.init_memory_negatives
        assert f.positives.dtype == torch.float16


def test_learning_a_keyframe_raises_its_box_over_its_surroundings(seq):
    """The keyframe's own box on its frame scores higher against boxes a width away once
    learnt than with the first frame alone (the weights are trained, not just stored)."""
    plain, taught = _tracker(seq), _tracker(seq)
    before = _online(taught)
    taught.learn_keyframes([(seq.frames[40], _box(seq, 40))], iterations=20)
    assert any(not torch.equal(x, y) for x, y in zip(before, _online(taught), strict=True))
    target_p, around_p = _target_scores(plain, seq.frames[40], _box(seq, 40))
    target_t, around_t = _target_scores(taught, seq.frames[40], _box(seq, 40))
    assert target_t - around_t > target_p - around_p, (target_t, around_t, target_p, around_p)
    assert target_t > max(0.9, target_p), (target_t, target_p)


def test_keyframe_samples_stay_full_size_after_the_short_window(seq):
    """The first frame's samples are thinned once it leaves the short memory; a keyframe's
    are not (a given box, not an estimate), and tracking goes on normally after learning."""
    params = dataclasses.replace(PARAMS, short_memory_frames=3, update_lag=0)
    tracker = _tracker(seq, params)
    tracker.learn_keyframes([(seq.frames[30], _box(seq, 30))], iterations=2)
    gt = xywh_to_cxcywh(seq.groundtruth)
    for i in range(1, 6):
        ft = tracker.track(seq.frames[i])
        assert np.isfinite(ft.box).all()
        assert abs(ft.box[0] - gt[i][0]) < gt[i][2]
    frames = tracker._memories.long.frames()
    first, key = frames[0], frames[1]
    assert first.index == key.index == 0
    assert len(first.positives) < params.init_memory_positives  # thinned (long_memory_keep)
    assert len(key.positives) == params.init_memory_positives


def test_same_seed_same_learning(seq):
    keys = [(seq.frames[25], _box(seq, 25))]
    a, b = _tracker(seq), _tracker(seq)
    ua, ub = a.learn_keyframes(keys), b.learn_keyframes(keys)
    assert ua is not None and ub is not None
    assert ua.confidence_losses == ub.confidence_losses
    np.testing.assert_array_equal(a.track(seq.frames[1]).box, b.track(seq.frames[1]).box)


def test_rejects_misuse(seq):
    fresh = create_tracker("mt", None, 0, PARAMS).tracker
    with pytest.raises(RuntimeError, match="initialize"):
        fresh.learn_keyframes([(seq.frames[5], _box(seq, 5))])
    tracker = _tracker(seq)
    with pytest.raises(ValueError, match="keyframe size"):
        tracker.learn_keyframes([(seq.frames[5][:100], _box(seq, 5))])


# --------------------------------------------------------------------------- rejected boxes
# What an annotator's correction replaced (issue 14): a box on the given frame that is known
# not to be the target, learnt as negatives of that frame.


def _away(seq, i: int) -> Box:
    """A box the size of the target's, two widths to its side (inside the frame)."""
    b = _box(seq, i)
    dx = 2 * b.w if b.cx + 2.5 * b.w < seq.frames[i].shape[1] else -2 * b.w
    return Box(b.cx + dx, b.cy, b.w, b.h)


def _first_negatives(tracker: TIMRTracker) -> torch.Tensor:
    return tracker._memories.long.frames()[0].negatives


def test_a_rejected_box_leads_the_first_frames_negatives(seq):
    """The rejected box and boxes around it come first among the first frame's negatives,
    so the memories keep them; the first of them is the rejected box's own features."""
    p = PARAMS
    plain = create_tracker("mt", None, 0, p).tracker
    plain.initialize(seq.frames[0], _box(seq, 0))
    taught = create_tracker("mt", None, 0, p).tracker
    taught.initialize(seq.frames[0], _box(seq, 0), rejected=[_away(seq, 0)])
    neg = _first_negatives(taught)
    assert len(neg) == len(_first_negatives(plain)) == p.init_memory_negatives
    _assert_leads(neg, _features_of(taught, seq.frames[0], _away(seq, 0)))
    # the rejected box scores lower once learnt as a negative than without
    plain_score = _target_scores(plain, seq.frames[0], _away(seq, 0))[0]
    taught_score = _target_scores(taught, seq.frames[0], _away(seq, 0))[0]
    assert taught_score < plain_score, (taught_score, plain_score)


def _assert_leads(negatives: torch.Tensor, feats: torch.Tensor) -> None:
    """The rejected box and the boxes overlapping it lead the negatives: the first is the
    box itself (read from a region of its own, so its cells are resampled a little
    differently from the tracker's own read of that box), and the most similar of all to
    ``feats`` is one of the ``rejected_negatives`` that follow it, far more similar on
    average than the others (a neighbour may match the resampled read better than the box
    itself does: on the Lite1 trunk one does, 0.92 against 0.91)."""
    n = PARAMS.rejected_negatives
    cos = torch.nn.functional.cosine_similarity(
        negatives.float().flatten(1), feats.flatten()[None], dim=1
    )
    assert int(cos.argmax()) < n and float(cos[0]) > 0.8, cos[:5]
    assert float(cos[:n].mean()) > float(cos[n:].mean()) + 0.3, (cos[:n].mean(), cos[n:].mean())


def _features_of(tracker: TIMRTracker, frame: np.ndarray, box: Box) -> torch.Tensor:
    from tracker_core.patches import as_rgb
    from tracker_core.tracker import _FrameFeatures

    target = box.to_array()
    ff = _FrameFeatures(as_rgb(frame), target, [])
    return tracker._features(ff, target[None])[0]


@pytest.mark.parametrize("case", ["near", "off"])
def test_rejections_that_do_not_apply_change_nothing(seq, case):
    """A rejected box overlapping the target (IoU > negative_iou) is no negative, and with
    ``rejected_negatives`` 0 rejections are ignored: the tracker is bit for bit the one
    without (its random stream included)."""
    if case == "near":
        params, b = PARAMS, _box(seq, 0)
        rejected = Box(b.cx + 0.1 * b.w, b.cy, b.w, b.h)
    else:
        params, rejected = dataclasses.replace(PARAMS, rejected_negatives=0), _away(seq, 0)
    a = create_tracker("mt", None, 0, params).tracker
    a.initialize(seq.frames[0], _box(seq, 0))
    b = create_tracker("mt", None, 0, params).tracker
    b.initialize(seq.frames[0], _box(seq, 0), rejected=[rejected])
    for x, y in zip(_online(a), _online(b), strict=True):
        assert torch.equal(x, y)
    for i in range(1, 4):
        np.testing.assert_array_equal(a.track(seq.frames[i]).box, b.track(seq.frames[i]).box)


def test_keyframes_carry_their_rejected_boxes(seq):
    """A keyframe's third element: its frame's rejected boxes, first among its negatives."""
    tracker = _tracker(seq)
    tracker.learn_keyframes([(seq.frames[40], _box(seq, 40), [_away(seq, 40)])], iterations=2)
    key = tracker._memories.long.frames()[1]
    _assert_leads(key.negatives, _features_of(tracker, seq.frames[40], _away(seq, 40)))
    plain = _tracker(seq)
    plain.learn_keyframes([(seq.frames[40], _box(seq, 40))], iterations=2)
    assert not torch.equal(key.negatives, plain._memories.long.frames()[1].negatives)
