"""The segment workflow's pure parts: the merge rule on crafted passes, interpolation
against hand-computed boxes, the review list, and the segments keyframes imply."""

from __future__ import annotations

import math

import pytest

from app.annotation.manager import wanted_segments
from app.annotation.merge import (
    MergedBox,
    PassBox,
    bridge_untrusted,
    doubtful,
    hold,
    interpolate,
    iou,
    keyframe_sizes,
    merge_passes,
)
from app.annotation.review import frame_scores, pass_signals, review_list, signal_score
from app.db import AnnotationRecord

NAN = float("nan")


def _p(x: float, conf: float = NAN, **kw) -> PassBox:
    return PassBox((x, 10.0, 20.0, 20.0), conf, **kw)


def test_interpolation_matches_hand_computed_boxes():
    out = interpolate(10, (0.0, 0.0, 10.0, 20.0), 14, (40.0, 8.0, 30.0, 20.0))
    assert sorted(out) == [11, 12, 13]
    assert out[11].box == (10.0, 2.0, 15.0, 20.0)
    assert out[12].box == (20.0, 4.0, 20.0, 20.0)
    assert out[13].box == (30.0, 6.0, 25.0, 20.0)
    assert {e.source for e in out.values()} == {"interpolated"}
    assert interpolate(3, (0, 0, 1, 1), 4, (5, 5, 1, 1)) == {}
    held = hold(7, (1.0, 2.0, 3.0, 4.0), 10)
    assert sorted(held) == [8, 9] and held[9].box == (1.0, 2.0, 3.0, 4.0)


def test_keyframe_sizes_keep_the_centres_and_take_the_keyframes_size():
    boxes = {
        11: MergedBox((100.0, 50.0, 20.0, 10.0), "forward"),  # centre (110, 55)
        13: MergedBox((0.0, 0.0, 4.0, 4.0), "merged"),  # centre (2, 2)
    }
    # keyframes 10 (30x40) and 14 (50x20): 11 is a quarter of the way, 13 three quarters
    out = keyframe_sizes(10, (0.0, 0.0, 30.0, 40.0), 14, (9.0, 9.0, 50.0, 20.0), boxes)
    assert out[11] == MergedBox((110.0 - 17.5, 55.0 - 17.5, 35.0, 35.0), "forward")
    assert out[13] == MergedBox((2.0 - 22.5, 2.0 - 12.5, 45.0, 25.0), "merged")
    # the tail (no keyframe after) holds the last keyframe's size, the head the first's
    tail = keyframe_sizes(10, (0.0, 0.0, 30.0, 40.0), 99, None, boxes)
    assert tail[11].box == (95.0, 35.0, 30.0, 40.0)
    head = keyframe_sizes(-1, None, 14, (9.0, 9.0, 50.0, 20.0), boxes)
    assert head[13].box == (-23.0, -8.0, 50.0, 20.0)
    assert keyframe_sizes(-1, None, 99, None, boxes) == boxes


def test_iou():
    assert iou((0, 0, 10, 10), (0, 0, 10, 10)) == 1.0
    assert iou((0, 0, 10, 10), (5, 0, 10, 10)) == pytest.approx(50 / 150)
    assert iou((0, 0, 10, 10), (20, 0, 10, 10)) == 0.0


def test_agreeing_passes_cross_fade_by_distance_to_each_keyframe():
    # a = 0, b = 4: t = 1/4, 2/4, 3/4; forward at x = 100, backward at x = 102 (IoU 0.82)
    fwd = {f: _p(100.0) for f in (1, 2, 3)}
    bwd = {f: _p(102.0) for f in (1, 2, 3)}
    out = merge_passes(0, 4, fwd, bwd)
    assert [out[f].box[0] for f in (1, 2, 3)] == [100.5, 101.0, 101.5]
    assert {e.source for e in out.values()} == {"merged"}
    # IoU 0.67 (x = 104) is below AGREE_IOU = 0.7: not blended, the forward pass keeps them
    far = merge_passes(0, 4, fwd, {f: _p(104.0) for f in (1, 2, 3)})
    assert {e.source for e in far.values()} == {"forward"}
    assert iou(fwd[1].box, _p(104.0).box) == pytest.approx(2 / 3)


def test_disagreement_keeps_the_forward_pass():
    # Frames 1..9 between keyframes 0 and 10; the passes never overlap.
    fwd = {f: _p(0.0, 0.99) for f in range(1, 10)}
    bwd = {f: _p(100.0, 1.0) for f in range(1, 10)}  # (more confident: does not matter)
    out = merge_passes(0, 10, fwd, bwd)
    assert {out[f].source for f in range(1, 10)} == {"forward"}
    assert out[8].box == fwd[8].box
    # nor does a failure the forward pass reports (Bolt2: a failing TIMR pass is often
    # still right, and a lost backward one confident)
    fwd.update({6: _p(0.0, 0.03, failed=True), 7: _p(0.0, 0.3, failed=True)})
    out = merge_passes(0, 10, fwd, bwd)
    assert {out[f].source for f in range(1, 10)} == {"forward"}
    assert out[6].box == fwd[6].box
    # the backward pass counts where the forward one is missing or agrees with it
    del fwd[9]
    fwd[1] = _p(99.0)
    out = merge_passes(0, 10, fwd, bwd)
    assert out[9].source == "backward" and out[1].source == "merged"


def test_switch_rule_places_one_switch_by_confidence_or_distance():
    # "switch" (the earlier default): passes agree at IoU >= 0.5 (x = 104: 0.67, blended)
    fwd = {f: _p(100.0) for f in (1, 2, 3)}
    out = merge_passes(0, 4, fwd, {f: _p(104.0) for f in (1, 2, 3)}, "switch")
    assert {e.source for e in out.values()} == {"merged"}
    # without confidences, the nearer keyframe's pass
    fwd = {f: _p(0.0) for f in range(1, 10)}
    bwd = {f: _p(100.0) for f in range(1, 10)}
    out = merge_passes(0, 10, fwd, bwd, "switch")
    # forward on 1..5 (t <= 0.5 ties keep forward), backward after
    assert [out[f].source for f in range(1, 10)] == ["forward"] * 5 + ["backward"] * 4
    # with confidences: where the summed scores are highest. Forward is confident up to
    # frame 7, then lost; backward is lost before frame 7.
    fwd = {f: _p(0.0, 0.9 if f <= 7 else 0.1) for f in range(1, 10)}
    bwd = {f: _p(100.0, 0.8 if f > 7 else 0.2) for f in range(1, 10)}
    out = merge_passes(0, 10, fwd, bwd, "switch")
    assert [out[f].source for f in range(1, 10)] == ["forward"] * 7 + ["backward"] * 2
    # what broke Freeman1: both at ~1.0, a hair more for backward: all backward
    fwd = {f: _p(0.0, 0.9990) for f in range(1, 10)}
    bwd = {f: _p(100.0, 0.9995) for f in range(1, 10)}
    assert {e.source for e in merge_passes(0, 10, fwd, bwd, "switch").values()} == {"backward"}
    assert {e.source for e in merge_passes(0, 10, fwd, bwd).values()} == {"forward"}


def test_merge_mixes_rules_per_stretch_and_takes_lone_passes():
    # agree on 1-2, disagree on 3-6 (forward fails on 5), forward only on 7 (backward not
    # there yet)
    fwd = {f: _p(0.0, failed=f == 5) for f in range(1, 8)}
    bwd = {1: _p(2.0), 2: _p(2.0), 3: _p(90.0), 4: _p(90.0), 5: _p(90.0), 6: _p(90.0)}
    out = merge_passes(0, 8, fwd, bwd)
    assert out[1].source == out[2].source == "merged"
    assert [out[f].source for f in (3, 4, 5, 6)] == ["forward"] * 4
    assert out[7].source == "forward"
    # the head (no keyframe before) and tail (none after): one pass each
    assert {e.source for e in merge_passes(-1, 3, {}, {0: _p(1), 1: _p(1), 2: _p(1)}).values()} == {
        "backward"
    }
    tail = merge_passes(5, 9, {6: _p(1), 7: _p(1), 8: _p(1)}, {})
    assert sorted(tail) == [6, 7, 8] and {e.source for e in tail.values()} == {"forward"}


def test_wanted_segments():
    def k(f, x=1.0):
        return AnnotationRecord("v", f, (x, 1.0, 5.0, 5.0), 0.0)

    assert wanted_segments([], 10) == []
    got = wanted_segments([k(4), k(0), k(5), k(9)], 10)
    assert [(a, b) for a, b, _, _ in got] == [(0, 4), (5, 9)]  # 4-5, 9-end: no frame
    got = wanted_segments([k(3, 2.0), k(6, 7.0)], 10)
    assert [(a, b) for a, b, _, _ in got] == [(-1, 3), (3, 6), (6, 10)]
    assert got[0][2] is None and got[1][2] == (2.0, 1.0, 5.0, 5.0) and got[2][3] is None


def test_pass_signals_on_a_crafted_pass():
    """The per-frame signals of one pass, against hand-computed values."""
    key = (0.0, 0.0, 10.0, 10.0)
    boxes = {
        1: PassBox((5.0, 0.0, 10.0, 10.0), 0.9, tracked_box=(5.0, 0.0, 10.0, 10.0)),
        2: PassBox((5.0, 0.0, 20.0, 10.0), 0.3, tracked_box=(5.0, 0.0, 10.0, 10.0)),
        3: PassBox((5.0, 0.0, 20.0, 10.0), 0.1, failed=True),
        4: PassBox((5.0, 0.0, 20.0, 10.0), 0.8, redetected=True),
    }
    sig = pass_signals(boxes, 0, key)
    assert sig[1]["jump"] == pytest.approx(0.5)  # 5 px at a size of 10
    assert sig[1]["held"] == 0 and sig[1]["size_key"] == 0 and sig[1]["doubt"] == pytest.approx(0.1)
    assert sig[1]["regression_offset"] == 0 and sig[1]["gap"] == pytest.approx(math.log(2))
    assert sig[2]["regression_offset"] == pytest.approx(0.5)  # IoU 0.5 with its refined box
    assert sig[2]["size_key"] == pytest.approx(math.log(2)) == sig[2]["aspect_key"]
    assert sig[2]["size_step"] == pytest.approx(math.log(2))
    assert sig[2]["confidence_drop"] == pytest.approx(0.6)  # 0.9 -> 0.3
    assert sig[2]["jump"] == pytest.approx(5 / math.sqrt(100))  # the centre moved 5 px
    assert sig[3]["failed"] == 1 and sig[3]["doubt"] == 1 and sig[3]["held"] == 1
    assert sig[4]["redetected"] == 1 and sig[4]["failed"] == 0
    assert [sig[f]["doubts_before"] for f in (1, 2, 3, 4)] == pytest.approx(
        [0, math.log(2), math.log(3), math.log(4)]
    )
    assert sig[1]["since_doubt"] == 0 and sig[4]["since_doubt"] == 1
    assert sig[1]["window_doubt"] == 1.0  # the failure on 3 is within reach
    # backward: the same boxes walked from keyframe 5 down
    back = pass_signals(boxes, 5, key, step=-1)
    assert back[4]["gap"] == pytest.approx(math.log(2)) and back[1]["held"] == 0
    assert back[3]["held"] == 1 and back[1]["jump"] == pytest.approx(5 / math.sqrt(200))


def _drift_pass(n: int, grow_from: int, conf: float = 0.99) -> dict[int, PassBox]:
    """A still, confident pass whose box starts growing 4 % a frame from ``grow_from``."""
    out = {}
    for f in range(1, n):
        side = 20.0 * 1.04 ** max(0, f - grow_from)
        out[f] = PassBox((100.0, 100.0, side, side), conf)
    return out


def _tail(boxes: dict[int, PassBox], keys: dict[int, tuple]) -> dict[int, MergedBox]:
    track = {f: MergedBox(p.box, "forward") for f, p in boxes.items()}
    track.update({k: MergedBox(b, "user") for k, b in keys.items()})
    return track


KEY = (100.0, 100.0, 20.0, 20.0)


def test_review_list_on_a_clean_pass_lists_nothing():
    fwd = _drift_pass(60, 1000)
    assert review_list(_tail(fwd, {0: KEY}), fwd, {}, {0}) == []


def test_review_list_flags_a_failure_and_the_doubtful_frames_after_it():
    """The tracker's failure tops the list; frames with a middling confidence (0.6, which
    the old rule ignored) are flagged right after a failure, not long after it."""
    fwd = _drift_pass(60, 1000)
    for f in range(20, 23):
        fwd[f] = PassBox(fwd[19].box, 0.05, failed=True)
    for f in (*range(23, 26), *range(45, 48)):
        fwd[f] = PassBox(fwd[f].box, 0.6)
    items = review_list(_tail(fwd, {0: KEY}), fwd, {}, {0})
    assert [(i.frame, i.first, i.last) for i in items] == [(20, 20, 25)]
    assert items[0].score == 1.0
    assert set(items[0].reasons) == {"redetection", "low_confidence", "doubt_earlier"}
    # accepting frame 23 (a keyframe with its box) starts the count afresh: the failure
    # before it no longer makes 24-25 suspicious
    keys = {0: KEY, 23: fwd[23].box}
    after = review_list(_tail(fwd, keys), fwd, {}, set(keys))
    assert [(i.frame, i.first, i.last) for i in after] == [(20, 20, 22)]


def test_review_list_ranks_by_score_and_keeps_the_tracker_word():
    fwd = _drift_pass(80, 1000)
    fwd[10] = PassBox(fwd[10].box, 0.9, redetected=True)
    for f in range(30, 33):
        fwd[f] = PassBox(fwd[29].box, 0.02, failed=True)
    fwd[50] = PassBox(fwd[50].box, 0.3)  # low: the model's ~0.8 above the old rule's 0.7
    fwd[70] = PassBox((130.0, 100.0, 20.0, 20.0), 0.99)  # a jump there and back
    items = review_list(_tail(fwd, {0: KEY}), fwd, {}, {0})
    assert [i.frame for i in items] == [30, 10, 50, 70]
    model_50 = signal_score({"doubt": 0.7, "since_doubt": 1.0, "size_key": 0.0})
    assert model_50 > 0.7
    assert [i.score for i in items] == pytest.approx([1.0, 0.8, model_50, 0.6], abs=1e-6)
    assert items[3].reasons == ("jump",) and (items[3].first, items[3].last) == (70, 71)
    assert all(math.isfinite(i.score) and 0.5 <= i.score <= 1 for i in items)
    assert all(i.first <= i.frame <= i.last for i in items)
    # scores come from the model where it says more: a confidence of 0.6 two frames
    # after a failure
    sig = pass_signals(fwd, 0, KEY)[34]
    assert signal_score(sig) < 0.5  # confident again: nothing
    assert signal_score({**sig, "doubt": 0.4}) > 0.5


def test_review_list_weighs_a_disagreement_by_each_pass_doubt():
    """Two passes that disagree: one of them is wrong. The shown (forward) box is
    suspicious as its own doubt says against the other pass's: even when both look sure,
    more when only it failed, less when only the other one did."""
    n = 20
    fwd = _drift_pass(n, 1000)
    end = (300.0, 100.0, 20.0, 20.0)
    keys = {0: KEY, n: end}

    def scores(fwd_fails: bool, bwd_fails: bool) -> dict[int, tuple[float, list[str]]]:
        forward = dict(fwd)
        backward = {g: PassBox(end, 0.99) for g in range(1, n)}
        if fwd_fails:
            forward[10] = PassBox(fwd[10].box, 0.05, failed=True)
        if bwd_fails:
            backward[10] = PassBox(end, 0.05, failed=True)
        track = merge_passes(0, n, forward, backward)
        track.update({k: MergedBox(b, "user") for k, b in keys.items()})
        return frame_scores(track, forward, backward, set(keys))

    even = scores(False, False)
    assert sorted(even) == list(range(1, n))  # keyframes are not scored
    assert all("disagreement" in r for _, r in even.values())
    assert 0.45 <= even[10][0] <= 0.55
    assert scores(True, False)[10][0] > 0.9
    assert scores(False, True)[10][0] < 0.1
    # passes that agree: both would have to be wrong (the lower score counts)
    same = {g: PassBox(fwd[g].box, 0.99) for g in range(1, n)}
    worse = dict(same)
    worse[10] = PassBox(fwd[10].box, 0.05, failed=True)
    track = merge_passes(0, n, worse, same)
    track.update({0: MergedBox(KEY, "user"), n: MergedBox(fwd[n - 1].box, "user")})
    got = frame_scores(track, worse, same, {0, n})
    assert track[10].source == "merged" and got[10][0] < 0.1


def test_the_comparison_rules_pick_one_pass_per_frame():
    # forward confident early, backward confident late; they never agree
    fwd = {f: _p(0.0, 0.9 if f <= 2 else 0.2) for f in range(1, 6)}
    bwd = {f: _p(100.0, 0.3 if f <= 2 else 0.8) for f in range(1, 6)}
    near = merge_passes(0, 6, fwd, bwd, "nearest")
    assert [near[f].source for f in range(1, 6)] == ["forward"] * 3 + ["backward"] * 2
    conf = merge_passes(0, 6, fwd, bwd, "confidence")
    assert [conf[f].source for f in range(1, 6)] == ["forward"] * 2 + ["backward"] * 3
    only = merge_passes(0, 6, fwd, bwd, "forward")
    assert {e.source for e in only.values()} == {"forward"}
    # even where the passes agree, no rule but crossfade blends
    same = {f: _p(1.0) for f in range(1, 6)}
    assert {e.source for e in merge_passes(0, 6, same, same, "nearest").values()} <= {
        "forward",
        "backward",
    }
    assert merge_passes(-1, 3, {}, {0: _p(4.0)}, "forward")[0].source == "backward"


def test_pass_cache_reads_a_growing_trace_incrementally(tmp_path):
    """The cache parses only appended complete lines, and starts over on a new file (a
    resume) or a shorter one; it always equals a full read of the trace."""
    import os

    from app.annotation.state import AnnotationManager
    from app.storage import DataDir
    from app.tracks import traced_boxes
    from tests.app.test_debugger_units import HEADER, crafted_frames
    from tracker_core.trace import write_trace

    data = DataDir(tmp_path)
    data.create()
    run_id = "0123456789abcdef"
    path = data.trace_path(run_id)
    frames = crafted_frames(8)
    write_trace(path, HEADER, frames[:3])
    cache = AnnotationManager()

    def same() -> None:
        got = cache.passes(data, run_id)
        assert {f: p.box for f, p in got.items()} == traced_boxes(path)

    same()
    lines = [line for line in path.read_text().splitlines(keepends=True)]
    full = tmp_path / "full.jsonl"
    write_trace(full, HEADER, frames)
    rest = full.read_text().splitlines(keepends=True)[4:]
    with path.open("a") as fh:  # a live writer: one frame and half of the next
        fh.write(rest[0] + rest[1][:25])
    got = cache.passes(data, run_id)
    assert sorted(got) == [f.index for f in frames[:4]]
    with path.open("a") as fh:
        fh.write(rest[1][25:] + "".join(rest[2:]))
    same()
    assert sorted(cache.passes(data, run_id)) == [f.index for f in frames]
    tmp = path.with_suffix(".tmp")  # a resume: a rewritten file swapped in
    tmp.write_text("".join(lines[:3]))
    os.replace(tmp, path)
    same()
    assert len(cache.passes(data, run_id)) == 2
    assert cache.passes(data, None) == {} and cache.passes(data, "fedcba9876543210") == {}


# --------------------------------------------------------------------------- the fallback

A, B = (0.0, 10.0, 20.0, 20.0), (100.0, 10.0, 20.0, 20.0)  # keyframes 0 and 10


def _bridged(fwd, bwd, threshold=0.5):
    merged = merge_passes(0, 10, fwd, bwd)
    return merged, bridge_untrusted(0, A, 10, B, merged, fwd, bwd, threshold)


def test_doubtful_boxes():
    assert doubtful(_p(0.0, 0.3), 0.5) and not doubtful(_p(0.0, 0.5), 0.5)
    assert doubtful(_p(0.0, 0.99, failed=True), 0.5)
    assert doubtful(_p(0.0, 0.99, redetected=True), 0.5)
    assert not doubtful(_p(0.0), 0.5)  # no score (CSRT): no doubt


def test_an_occlusion_is_bridged_between_the_trusted_boxes_around_it():
    # Frames 1..3: the forward pass is sure (x = 10, 20, 30), the backward one lost (x = 0,
    # unsure); 4..6: the target is hidden, both passes failed (boxes on the occluder at
    # x = 0); 7..9: it is back, both passes sure on it (x = 70, 80, 90).
    fwd = {f: _p(10.0 * f, 0.9) for f in (1, 2, 3, 7, 8, 9)}
    fwd |= {f: _p(0.0, 0.2, failed=True) for f in (4, 5, 6)}
    bwd = {f: _p(10.0 * f, 0.9) for f in (7, 8, 9)}
    bwd |= {f: _p(0.0, 0.4) for f in (1, 2, 3)} | {f: _p(0.0, 0.1) for f in (4, 5, 6)}
    merged, out = _bridged(fwd, bwd)
    assert {merged[f].source for f in (4, 5, 6)} == {"merged"}  # the lost passes agree
    # 4..6 on the line from frame 3 (x = 30) to frame 7 (x = 70): 40, 50, 60
    assert [out[f].box for f in (4, 5, 6)] == [(x, 10.0, 20.0, 20.0) for x in (40.0, 50.0, 60.0)]
    assert {out[f].source for f in (4, 5, 6)} == {"interpolated"}
    # frames where a pass is sure keep the merge
    assert all(out[f] == merged[f] for f in (1, 2, 3, 7, 8, 9))
    assert out[2] == MergedBox(fwd[2].box, "forward") and out[8].source == "merged"


def test_a_sure_pass_the_merge_did_not_take_still_trusts_the_frame():
    # 7..9: only the backward pass is sure; the forward one stays lost (failed). The merge
    # keeps the forward box where the passes disagree (see merge_passes), and the fallback
    # does not overrule it: one sure pass makes a frame trusted. So 4..6 are bridged from
    # frame 3 (x = 30) towards frame 7's merged (forward) box, x = 0.
    fwd = {f: _p(10.0 * f, 0.9) for f in (1, 2, 3)}
    fwd |= {f: _p(0.0, 0.2, failed=True) for f in range(4, 10)}
    bwd = {f: _p(10.0 * f, 0.9) for f in (7, 8, 9)} | {f: _p(0.0, 0.1) for f in range(1, 7)}
    merged, out = _bridged(fwd, bwd)
    assert [out[f].source for f in (7, 8, 9)] == ["forward"] * 3 and out[8].box[0] == 0.0
    assert [out[f].box[0] for f in (4, 5, 6)] == [22.5, 15.0, 7.5]


def test_one_sure_pass_is_enough_and_a_whole_untrusted_segment_is_interpolated():
    # the backward pass failed everywhere, the forward one only on 5: nothing changes
    fwd = {f: _p(10.0 * f, 0.9) for f in range(1, 10)} | {5: _p(50.0, 0.9, failed=True)}
    bwd = {f: _p(10.0 * f, 0.1, failed=True) for f in range(1, 10)}
    fwd_only = {f: p for f, p in fwd.items() if f != 5}
    merged, out = _bridged(fwd_only | {5: _p(50.0, 0.9)}, bwd)
    assert out == merged
    # both passes doubtful on every frame: CVAT's interpolation between the keyframes
    _, out = _bridged({f: _p(3.0, 0.3) for f in range(1, 10)}, bwd)
    assert out == interpolate(0, A, 10, B)
    # a lower threshold trusts the forward pass's 0.3
    merged, out = _bridged({f: _p(3.0, 0.3) for f in range(1, 10)}, bwd, threshold=0.25)
    assert out == merged


def test_frames_no_pass_reached_yet_bound_no_stretch():
    # A live segment: the forward pass reached 1..4 (doubtful from 3), nothing else yet.
    fwd = {1: _p(10.0, 0.9), 2: _p(20.0, 0.9), 3: _p(0.0, 0.1), 4: _p(0.0, 0.1)}
    merged, out = _bridged(fwd, {})
    assert sorted(out) == [1, 2, 3, 4] and out == merged  # 3, 4: not bridged towards 10
    # the backward pass arrives on 5..9, doubtful down to 5: 3..5 bridged from 2 to 6
    bwd = {f: _p(10.0 * f, 0.9) for f in (6, 7, 8, 9)} | {5: _p(0.0, 0.2, redetected=True)}
    _, out = _bridged(fwd, bwd)
    assert [out[f].box[0] for f in (3, 4, 5)] == [30.0, 40.0, 50.0]
    assert [out[f].source for f in (2, 3, 6)] == ["forward", "interpolated", "backward"]


def test_csrt_passes_are_never_bridged():
    fwd = {f: _p(0.0) for f in range(1, 10)}
    bwd = {f: _p(100.0) for f in range(1, 10)}
    merged, out = _bridged(fwd, bwd)
    assert out == merged and isinstance(out[1], MergedBox)


def test_pass_cache_reads_the_refined_box(tmp_path):
    """A pass box carries the refined box its regression started from (xywh), or None."""
    import dataclasses

    import numpy as np

    from app.annotation.state import AnnotationManager
    from app.storage import DataDir
    from tests.app.test_debugger_units import HEADER, crafted_frames
    from tracker_core.trace import write_trace

    data = DataDir(tmp_path)
    data.create()
    run_id = "0123456789abcdef"
    frames = crafted_frames(3)
    frames[1] = dataclasses.replace(frames[1], tracked_box=np.array([50.0, 40.0, 20.0, 10.0]))
    write_trace(data.trace_path(run_id), HEADER, frames)
    got = AnnotationManager().passes(data, run_id)
    assert got[frames[1].index].tracked_box == (40.0, 35.0, 20.0, 10.0)
    assert got[frames[0].index].tracked_box is None


def test_pass_cache_counts_a_recheck_move_as_a_re_detection(tmp_path):
    """A box a recheck moved jumped to a searched place: the review treats it as one."""
    import dataclasses

    import numpy as np

    from app.annotation.state import AnnotationManager
    from app.storage import DataDir
    from tests.app.test_debugger_units import HEADER, crafted_frames
    from tracker_core.trace import RecheckTrace, write_trace

    data = DataDir(tmp_path)
    data.create()
    run_id = "0123456789abcdef"
    frames = crafted_frames(4)
    cand = np.array([[50.0, 40.0, 20.0, 10.0]])
    for i, chosen in ((1, 0), (2, -1)):
        rc = RecheckTrace(cand, np.float32([0.9]), np.float32([0.9]), chosen, 2.0)
        frames[i] = dataclasses.replace(frames[i], reference_confidence=0.2, recheck=rc)
    write_trace(data.trace_path(run_id), HEADER, frames)
    got = AnnotationManager().passes(data, run_id)
    assert got[frames[1].index].redetected and not got[frames[2].index].redetected
    assert not got[frames[3].index].redetected
