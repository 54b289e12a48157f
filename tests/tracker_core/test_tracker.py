"""The online tracker end to end on synthetic sequences (random backbone, online adaptation)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from tracker_core.boxes import Box, iou_cxcywh, xywh_to_cxcywh
from tracker_core.memory import sample_counts
from tracker_core.network import ModelConfig, TIMRNet
from tracker_core.params import TrackerParams
from tracker_core.runner import create_tracker, track_sequence
from tracker_core.synthetic import SyntheticConfig, make_sequence
from tracker_core.tracker import TIMRTracker

# A moving, scaling target without occluder or blur: what an online-adapted tracker with a
# random backbone must follow. Fast params keep the test short; the algorithm is unchanged.
EASY = SyntheticConfig(
    n_frames=30,
    seed=3,
    speed=2.5,
    occlusion=False,
    blur=False,
    illumination=False,
    target_size=(70.0, 100.0),
    camera_pan=0.0,
)
FAST = TrackerParams(init_positives=100, init_negatives=300, init_transform_pool=243)


@pytest.fixture(scope="module")
def easy():
    return make_sequence(EASY)


@pytest.fixture(scope="module")
def runs(easy):
    """One MT and one ST run over the easy sequence, shared by the tests that read them."""
    return {mode: _run(easy, mode) for mode in ("mt", "st")}


def _run(seq, mode: str, seed: int = 0, params: TrackerParams = FAST):
    setup = create_tracker(mode, None, seed, params)
    box = Box.from_xywh(*seq.groundtruth[0])
    return list(track_sequence(setup.tracker, seq.to_sequence(), box))


@pytest.mark.parametrize("mode", ["mt", "st"])
def test_follows_synthetic_target_better_than_a_fixed_box(easy, runs, mode):
    frames = runs[mode]
    gt = xywh_to_cxcywh(easy.groundtruth)
    tracked = iou_cxcywh(np.array([f.box for f in frames]), gt)[1:].mean()
    fixed = iou_cxcywh(np.repeat(gt[:1], len(gt), axis=0), gt)[1:].mean()
    assert fixed < 0.4  # the target really moves away
    assert tracked > fixed + 0.25, (tracked, fixed)


def test_trace_records_every_iteration_consistently(runs):
    frames = runs["mt"]
    assert frames[0].update is not None and frames[0].update.reason == "first_frame"
    assert len(frames[0].update.transform_losses) == FAST.init_iterations
    for f in frames[1:]:
        assert 1 <= f.n_iterations <= FAST.max_iter
        prop = f.proposals  # the refinement starts from the last box or the proposals' pick
        first = f.start_box if prop is None else prop.candidates[prop.chosen]
        np.testing.assert_array_equal(f.iterations[0].box_in, first)
        for a, b in zip(f.iterations, f.iterations[1:], strict=False):
            np.testing.assert_array_equal(a.box_out, b.box_in)  # a chain of refinements
        for it in f.iterations:
            assert it.probabilities.shape == (3, 3)
            np.testing.assert_allclose(it.probabilities.sum(axis=1), 1.0, atol=1e-5)
            assert list(it.actions) == list(it.probabilities.argmax(axis=1))
        if f.redetection is None and f.unconverged:  # wandered max_iter steps: kept its start
            assert f.n_iterations == FAST.max_iter
            np.testing.assert_array_equal(f.next_start, f.iterations[0].box_in)
        elif f.redetection is None:  # accepted: the refined box is the result (or regressed)
            last, refined = f.iterations[-1], f.next_start
            assert np.array_equal(refined, last.box_in) or np.array_equal(refined, last.box_out)
            assert f.confidence > 0.5 and not f.failed
        else:  # re-detection runs exactly when the refined box scored <= 0.5
            assert f.redetection.candidates.shape == (256, 4)
        if f.update is not None and f.update.reason == "periodic":  # collected on such a frame
            assert (f.index - f.update.lag_frames) % FAST.update_interval == 0
        assert f.timings.total >= f.timings.features


def test_same_seed_same_run_and_other_seed_differs(easy):
    short = make_sequence(dataclasses.replace(EASY, n_frames=8))
    a = _run(short, "mt", seed=1)
    b = _run(short, "mt", seed=1)
    c = _run(short, "mt", seed=2)
    boxes = [np.array([f.box for f in run]) for run in (a, b, c)]
    np.testing.assert_array_equal(boxes[0], boxes[1])
    assert [f.update.transform_losses for f in a[:1]] == [f.update.transform_losses for f in b[:1]]
    assert a[0].update.transform_losses != c[0].update.transform_losses


def test_failure_triggers_redetection_with_256_candidates(easy):
    """A frame of pure noise cannot look like the target: re-detection must run."""
    frames = easy.frames
    setup = create_tracker("mt", None, 0, dataclasses.replace(FAST, update_lag=0))
    setup.tracker.initialize(frames[0], Box.from_xywh(*easy.groundtruth[0]))
    setup.tracker.track(frames[1])
    noise = np.random.default_rng(0).integers(0, 256, frames[2].shape, dtype=np.uint8)
    ft = setup.tracker.track(noise)
    assert ft.confidence <= 0.5 and ft.failed
    assert ft.redetection is not None
    assert ft.redetection.candidates.shape == (256, 4)
    assert ft.redetection.scores.shape == (256,)
    assert ft.redetection.chosen == int(np.argmax(ft.redetection.scores))
    assert ft.update is not None and ft.update.reason == "failure" and ft.update.memory == "short"
    np.testing.assert_array_equal(ft.box, ft.start_box)  # lost: keep the last estimate


def _noise(frame: np.ndarray, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, frame.shape, dtype=np.uint8)


@pytest.mark.parametrize("fresh", [False, True])
def test_failure_updates_skip_an_unchanged_short_memory_when_fresh(easy, monkeypatch, fresh):
    """Lost from the first frame on, every failure update would retrain on its samples:
    ``failure_update_fresh`` trains once, then again only after a frame was remembered."""
    params = dataclasses.replace(
        FAST, init_iterations=3, update_lag=0, wide_redetect_every=0, failure_update_fresh=fresh
    )
    tracker = create_tracker("mt", None, 0, params).tracker
    tracker.initialize(easy.frames[0], Box.from_xywh(*easy.groundtruth[0]))
    lost = [tracker.track(_noise(easy.frames[0], i), i) for i in (1, 2, 3)]
    assert all(f.failed for f in lost)
    reasons = [f.update.reason if f.update else None for f in lost]
    assert reasons == (["failure", None, None] if fresh else ["failure"] * 3)
    refine = tracker._refine

    def confident(ff, start):
        iterations, box, _, unconverged = refine(ff, start)
        return iterations, box, 0.9, unconverged

    monkeypatch.setattr(tracker, "_refine", confident)
    remembered = tracker.track(easy.frames[4], 4)
    assert not remembered.failed and tracker._memories.short.frames()[-1].index == 4
    monkeypatch.setattr(tracker, "_refine", refine)
    again = tracker.track(_noise(easy.frames[0], 5), 5)
    assert again.failed and again.update is not None and again.update.reason == "failure"


@pytest.mark.parametrize("follow", [0.0, 1.0])
def test_a_lost_frame_moves_to_its_best_scored_box_with_lost_follow(easy, monkeypatch, follow):
    params = dataclasses.replace(FAST, init_iterations=3, update_lag=0, lost_follow=follow)
    tracker = create_tracker("mt", None, 0, params).tracker
    tracker.initialize(easy.frames[0], Box.from_xywh(*easy.groundtruth[0]))
    refine = tracker._refine

    def hopeless(ff, start):  # the refinement scores 0: re-detection's best beats it
        iterations, _, _, unconverged = refine(ff, start)
        return iterations, start, 0.0, unconverged

    monkeypatch.setattr(tracker, "_refine", hopeless)
    ft = tracker.track(_noise(easy.frames[0]), 1)
    assert ft.failed and ft.redetection is not None
    if follow > params.confidence_threshold:  # off: the box stays where it was lost ...
        np.testing.assert_array_equal(ft.box, ft.start_box)
        widened = params.candidate_trans * params.candidate_trans_growth
        assert tracker._trans == pytest.approx(widened)  # ... and the search widens
    else:  # the next search starts around the new box, at the usual width
        np.testing.assert_array_equal(ft.box, ft.redetection.candidates[ft.redetection.chosen])
        assert ft.confidence == pytest.approx(float(ft.redetection.scores.max()))
        assert tracker._trans == params.candidate_trans
    np.testing.assert_array_equal(tracker.box.to_array(), ft.box)  # the next frame starts here


def test_st_mode_uses_eleven_actions(runs):
    for f in runs["st"][1:]:
        for it in f.iterations:
            assert it.probabilities.shape == (1, 11) and len(it.actions) == 1


def test_rejects_misuse(easy):
    net = TIMRNet(ModelConfig(mode="mt"))
    with pytest.raises(ValueError, match="mode"):
        TIMRTracker(net, TrackerParams(mode="st"))
    tracker = TIMRTracker(net, FAST)
    with pytest.raises(RuntimeError, match="initialize"):
        tracker.track(easy.frames[0])
    tracker.initialize(easy.frames[0], Box.from_xywh(*easy.groundtruth[0]))
    with pytest.raises(ValueError, match="frame size"):
        tracker.track(easy.frames[0][:100])


def test_box_partly_outside_the_frame_and_grayscale_frames(easy):
    gray = easy.frames[:4].mean(axis=3).astype(np.uint8)  # HxW frames
    setup = create_tracker("mt", None, 0, FAST)
    h, w = gray.shape[1:]
    first = setup.tracker.initialize(gray[0], Box(w - 10.0, 20.0, 80.0, 60.0))
    assert 0 <= first.box[0] <= w and 0 <= first.box[1] <= h
    for frame in gray[1:]:
        ft = setup.tracker.track(frame)
        assert np.isfinite(ft.box).all() and 0 <= ft.box[0] <= w and 0 <= ft.box[1] <= h


@pytest.fixture(scope="module")
def initialised(easy):
    """A tracker after its first frame (few first-frame iterations: only the memory matters)."""
    params = dataclasses.replace(FAST, init_iterations=3)
    tracker = create_tracker("mt", None, 0, params).tracker
    tracker.initialize(easy.frames[0], Box.from_xywh(*easy.groundtruth[0]))
    return tracker


@pytest.mark.parametrize("rescore, expected_scorings", [(1, 10), (4, 3), (10, 1), (25, 1)])
def test_hard_negatives_are_scored_once_per_rescore_period(
    initialised, monkeypatch, rescore, expected_scorings
):
    """Pools of ``rescore`` iterations are scored in one eval pass (updates: 10, init: 1)."""
    tracker = initialised
    data = tracker._memories.long.collect()
    scored: list[int] = []
    score = tracker._score

    def counting(feats, net=None, bf16=False):
        scored.append(len(feats))
        return score(feats, net, bf16)

    monkeypatch.setattr(tracker, "_score", counting)
    counts = (len(data.transform_features), len(data.positives), len(data.negatives))
    draws = tracker._plan(counts, 10, 81)
    update = tracker._train(data, draws, tracker._update_opt, "periodic", "long", rescore)
    assert len(scored) == expected_scorings
    # each scoring covers the distinct negatives of its iterations' pools, no more
    pool = tracker.params.hard_negative_pool
    assert all(n <= min(len(data.negatives), rescore * pool) for n in scored)
    assert len(update.transform_losses) == len(update.confidence_losses) == 10
    assert (
        np.isfinite(update.transform_losses).all() and np.isfinite(update.confidence_losses).all()
    )


@pytest.mark.parametrize("native", [True, False])
def test_bfloat16_auto_is_training_where_the_cpu_multiplies_it_natively(easy, monkeypatch, native):
    import tracker_core.params as params_module

    monkeypatch.setattr(params_module, "bf16_native", lambda: native)
    auto = dataclasses.replace(FAST, bfloat16="auto", trunk_bfloat16="auto")
    tracker = create_tracker("mt", None, 0, auto).tracker
    assert tracker.params.bfloat16 == ("training" if native else "off")  # what ran is recorded
    assert tracker.params.trunk_bfloat16 == ("tail" if native else "off")
    assert TrackerParams().bfloat16 == "auto"
    with pytest.raises(ValueError, match="bfloat16 must be one of"):
        TrackerParams(bfloat16="half")
    with pytest.raises(ValueError, match="trunk_bfloat16 must be one of"):
        TrackerParams(trunk_bfloat16="all")


@pytest.mark.parametrize("mode", ["off", "mining", "training"])
def test_bfloat16_runs_mining_and_training_only_and_keeps_float32_weights(easy, monkeypatch, mode):
    """Only the hard-negative scorings (and, in "training", the SGD steps) run in bfloat16:
    every tracking score is float32, and the weights stay float32."""
    params = dataclasses.replace(FAST, init_iterations=3, bfloat16=mode, update_lag=0)
    tracker = create_tracker("mt", None, 0, params).tracker
    calls: list[tuple[bool, bool]] = []  # (inside a training run, bf16)
    score, train = tracker._score, tracker._train
    training = [False]

    def recording(feats, net=None, bf16=False):
        calls.append((training[0], bf16))
        return score(feats, net, bf16)

    def marking(*args, **kwargs):
        training[0] = True
        try:
            return train(*args, **kwargs)
        finally:
            training[0] = False

    monkeypatch.setattr(tracker, "_score", recording)
    monkeypatch.setattr(tracker, "_train", marking)
    autocast: list[bool] = []
    forward = type(tracker.net).forward

    def watching(net, x, **kwargs):
        out = forward(net, x, **kwargs)
        if torch.is_grad_enabled():  # a training step
            autocast.append(torch.is_autocast_enabled("cpu"))
        return out

    monkeypatch.setattr(type(tracker.net), "forward", watching)
    init = tracker.initialize(easy.frames[0], Box.from_xywh(*easy.groundtruth[0]))
    for i in range(1, 3):
        tracker.track(easy.frames[i], i)
    mining = [bf16 for inside, bf16 in calls if inside]
    assert mining == [mode != "off"] * 3  # one scoring per first-frame iteration
    assert not any(bf16 for inside, bf16 in calls if not inside)  # tracking: float32
    assert autocast == [mode == "training"] * 3
    assert all(q.dtype == torch.float32 for q in tracker.net.parameters())
    assert np.isfinite(init.update.confidence_losses).all()


def test_anchor_share_draws_that_share_of_every_update_from_the_given_boxes(easy):
    """The first frame's samples come first in an update's rows; ``anchor_share`` of each
    batch's transformation samples, positives and negatives' pool are theirs."""
    params = dataclasses.replace(FAST, init_iterations=3, anchor_share=0.25, update_lag=0)
    tracker = create_tracker("mt", None, 0, params).tracker
    tracker.initialize(easy.frames[0], Box.from_xywh(*easy.groundtruth[0]))
    given = tracker._anchors[0]
    assert given.index == 0 and len(given.positives) == params.init_memory_positives
    for frame in easy.frames[1:4]:
        tracker.track(frame)
    planned = []
    plan = tracker._plan

    def recording(counts, iterations, transform_batch, anchors=(0, 0, 0)):
        draws = plan(counts, iterations, transform_batch, anchors)
        planned.append((counts, anchors, draws))
        return draws

    tracker._plan = recording
    update = tracker._update("failure", 4)
    assert update is not None and update.memory == "short"
    (counts, anchors, draws) = planned[0]
    a_t, a_pos, a_neg = anchors
    assert anchors == (len(given.transform_features), len(given.positives), len(given.negatives))
    memory = tracker._memories.short.collect()  # the first frame is there as well
    assert counts == (
        a_t + len(memory.transform_features),
        a_pos + len(memory.positives),
        a_neg + len(memory.negatives),
    )
    for ti, pi, pool in draws:
        for rows, anchored in ((ti, a_t), (pi, a_pos), (pool, a_neg)):
            k = round(0.25 * len(rows))
            assert (rows[:k] < anchored).all() and (rows[k:] >= anchored).all()


@pytest.mark.parametrize("memory_threshold, remembered", [(0.5, True), (0.8, False)])
def test_memory_threshold_accepts_a_frame_without_remembering_it(
    easy, monkeypatch, memory_threshold, remembered
):
    params = dataclasses.replace(FAST, init_iterations=3, memory_threshold=memory_threshold)
    tracker = create_tracker("mt", None, 0, params).tracker
    tracker.initialize(easy.frames[0], Box.from_xywh(*easy.groundtruth[0]))
    refine = tracker._refine

    def middling(ff, start):  # the refinement ends at confidence 0.7
        iterations, box, _, unconverged = refine(ff, start)
        return iterations, box, 0.7, unconverged

    monkeypatch.setattr(tracker, "_refine", middling)
    before = len(tracker._memories.short)
    ft = tracker.track(easy.frames[1])
    assert not ft.failed and ft.redetection is None and ft.confidence == pytest.approx(0.7)
    assert len(tracker._memories.short) == before + remembered


@pytest.mark.parametrize(
    "field, value", [("memory_threshold", 0.0), ("memory_threshold", 1.0), ("anchor_share", 1.0)]
)
def test_memory_threshold_and_anchor_share_are_checked(field, value):
    with pytest.raises(ValueError, match=field):
        TrackerParams(**{field: value})


def test_without_anchor_share_updates_draw_from_the_memory_alone(initialised):
    tracker = initialised
    counts = sample_counts(tracker._memories.long.frames())
    state = tracker._rng.bit_generator.state
    with_default = tracker._plan(counts, 2, 81)
    tracker._rng.bit_generator.state = state
    explicit = tracker._plan(counts, 2, 81, anchors=(5, 5, 5))  # ignored: the share is 0
    for a, b in zip(with_default, explicit, strict=True):
        assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


@pytest.mark.parametrize("field", ["hard_negative_rescore", "init_hard_negative_rescore"])
def test_hard_negative_rescore_must_be_positive(field):
    with pytest.raises(ValueError, match="hard_negative_rescore"):
        TrackerParams(**{field: 0})


def _run_with(seq, params: TrackerParams, weights=None, backbone=None, seed: int = 0):
    setup = create_tracker(params.mode, weights, seed, params, backbone)
    box = Box.from_xywh(*seq.groundtruth[0])
    return setup, list(track_sequence(setup.tracker, seq.to_sequence(), box))


def test_proposals_are_scored_and_the_refinement_starts_from_their_best(easy):
    short = make_sequence(dataclasses.replace(EASY, n_frames=6))
    params = dataclasses.replace(FAST, proposals=16, proposal_top=4, motion_prior=1.0)
    _, frames = _run_with(short, params)
    assert frames[0].proposals is None  # the first frame is given
    assert frames[1].predicted_box is None  # no velocity yet
    assert any(ft.predicted_box is not None for ft in frames[2:])  # the target moves
    for ft in frames[1:]:
        prop = ft.proposals
        # drawn around the motion prior's prediction, which comes first, the last box next
        first = [ft.start_box] if ft.predicted_box is None else [ft.predicted_box, ft.start_box]
        n = 16 + len(first) - 1
        assert prop is not None and prop.candidates.shape == (n + 1, 4) and prop.chosen == n
        np.testing.assert_array_equal(prop.candidates[: len(first)], first)
        top = np.argsort(-prop.scores[:n])[:4]
        np.testing.assert_allclose(prop.candidates[n], prop.candidates[top].mean(0), atol=1e-9)
        np.testing.assert_array_equal(ft.iterations[0].box_in, prop.candidates[n])
        assert ft.timings.propose > 0.0
    back = type(frames[1]).from_json(frames[1].to_json())
    np.testing.assert_array_equal(back.proposals.scores, frames[1].proposals.scores)


@pytest.mark.parametrize("backbone, lag", [("vggm", 0), ("lite0", 0), ("lite0", 2)])
def test_same_seed_and_threads_give_identical_boxes(easy, backbone, lag):
    """Reproducibility as results record it: seed + thread count (+ weights, params), with
    updates on the tracking thread or (lag > 0) on their own."""
    import torch

    short = make_sequence(dataclasses.replace(EASY, n_frames=6))
    params = dataclasses.replace(
        FAST, proposals=8, init_iterations=8, update_interval=2, update_lag=lag
    )
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        runs = [_run_with(short, params, "random", backbone, seed=4) for _ in range(2)]
    finally:
        torch.set_num_threads(before)
    a, b = (np.array([f.box for f in frames]) for _, frames in runs)
    np.testing.assert_array_equal(a, b)
    from tracker_core.runner import trace_header

    assert trace_header(runs[0][0], threads=1).threads == 1


def test_parameter_overrides_are_typed():
    from tracker_core.params import with_overrides

    p = with_overrides(TrackerParams(), ["proposals=32", "region-scale=1.5", "max_iter=7"])
    assert (p.proposals, p.region_scale, p.max_iter) == (32, 1.5, 7)
    with pytest.raises(ValueError, match="unknown tracker parameter 'no_such'"):
        with_overrides(TrackerParams(), ["no_such=1"])
    with pytest.raises(ValueError, match="did you mean lost_follow"):
        with_overrides(TrackerParams(), ["lost_folow=0.3"])
    with pytest.raises(ValueError, match="expected KEY=VALUE"):
        with_overrides(TrackerParams(), ["proposals"])
    with pytest.raises(ValueError, match="proposals takes an integer"):
        with_overrides(TrackerParams(), ["proposals=lots"])
    with pytest.raises(ValueError, match="proposal_top"):
        with_overrides(TrackerParams(), ["proposals=4", "proposal_top=5"])


def test_json_changes_are_checked_by_the_fields_type_and_range():
    from tracker_core.params import FIXED_FIELDS, with_changes

    base = TrackerParams(proposals=32)
    p = with_changes(base, {"lost_follow": 1, "bbox_regression_feedback": True, "bfloat16": "off"})
    assert (p.lost_follow, p.bbox_regression_feedback, p.bfloat16) == (1.0, True, "off")
    assert type(p.lost_follow) is float and p.proposals == 32  # on the base, an int as a float
    assert with_changes(base, {}) == base
    bad = [
        ({"proposals": 1.5}, "proposals takes an integer"),
        ({"proposals": True}, "proposals takes an integer"),  # a bool is no number
        ({"lost_follow": "0.3"}, "lost_follow takes a number"),
        ({"lost_follow": float("nan")}, "lost_follow takes a number"),
        ({"bbox_regression_feedback": 1}, "takes true or false"),
        ({"bfloat16": 3}, "bfloat16 takes a string"),
        ({"bfloat16": "fast"}, "bfloat16 must be one of"),
        ({"confidence_threshold": 1.0}, "confidence_threshold must be in"),
        ({"__post_init__": 1}, "unknown tracker parameter"),
    ]
    for changes, message in bad:
        with pytest.raises(ValueError, match=message):
            with_changes(base, changes)
    assert with_changes(base, {"mode": "st"}).mode == "st"
    with pytest.raises(ValueError, match="mode is the run's own setting"):
        with_changes(base, {"mode": "st"}, FIXED_FIELDS)  # a run's mode comes from the run


def _weights(net) -> list[np.ndarray]:
    return [q.detach().numpy().copy() for q in net.online_parameters()]


def test_lagged_update_trains_on_a_thread_and_takes_over_k_frames_later(easy):
    """update_lag=3, an update every 2 frames: each is applied before the next starts."""
    params = dataclasses.replace(FAST, update_interval=2, update_lag=3, proposals=8)
    tracker = create_tracker("mt", None, 0, params).tracker
    tracker.initialize(easy.frames[0], Box.from_xywh(*easy.groundtruth[0]))
    assert tracker._trainer is not tracker.net
    assert tracker._trainer.backbone is tracker.net.backbone  # the trunk is shared
    first = _weights(tracker.net)
    np.testing.assert_array_equal(first[0], _weights(tracker._trainer)[0])
    traces = [tracker.track(easy.frames[i], i) for i in range(1, 6)]
    by_index = {ft.index: ft for ft in traces}
    assert [by_index[i].update for i in (1, 2, 3)] == [None] * 3  # 2's runs on its thread
    # frame 4's update was due while frame 2's ran: frame 2's took over then, one at a time
    four = by_index[4].update
    assert four is not None and (four.reason, four.lag_frames) == ("periodic", 2)
    assert len(four.transform_losses) == params.update_iterations and four.seconds > 0.0
    assert by_index[5].update is None  # frame 4's is due at frame 7 (or when 6's starts)
    back = type(by_index[4]).from_json(by_index[4].to_json())
    assert back.update is not None and back.update.lag_frames == 2


def test_lagged_update_weights_change_only_when_due(easy):
    params = dataclasses.replace(FAST, update_interval=2, update_lag=2, proposals=8)
    tracker = create_tracker("mt", None, 0, params).tracker
    tracker.initialize(easy.frames[0], Box.from_xywh(*easy.groundtruth[0]))
    before = _weights(tracker.net)
    for i in (1, 2, 3):  # frame 2 starts an update, due at frame 4
        tracker.track(easy.frames[i], i)
    for a, b in zip(before, _weights(tracker.net), strict=True):
        np.testing.assert_array_equal(a, b)
    ft = tracker.track(easy.frames[4], 4)
    assert ft.update is not None and ft.update.lag_frames == 2
    assert any(not np.array_equal(a, b) for a, b in zip(before, _weights(tracker.net), strict=True))


def test_lag_keeps_failure_updates_as_algorithm_1(easy):
    """Failure updates take over on the next frame: the same boxes as without a lag."""
    noise = np.random.default_rng(0).integers(0, 256, easy.frames[2].shape, dtype=np.uint8)
    frames = [easy.frames[0], easy.frames[1], noise, noise, easy.frames[2], easy.frames[3]]
    runs = []
    for lag in (0, 4):
        params = dataclasses.replace(FAST, update_interval=1000, update_lag=lag, proposals=8)
        tracker = create_tracker("mt", None, 0, params).tracker
        tracker.initialize(frames[0], Box.from_xywh(*easy.groundtruth[0]))
        runs.append([tracker.track(f, i) for i, f in enumerate(frames[1:], start=1)])
    sync, lagged = runs
    np.testing.assert_array_equal([f.box for f in sync], [f.box for f in lagged])
    assert sync[1].update is not None and sync[1].update.reason == "failure"
    assert lagged[1].update is None  # started on the failed frame ...
    assert lagged[2].update is not None and lagged[2].update.lag_frames == 1  # ... shown next
    assert lagged[2].update.transform_losses == sync[1].update.transform_losses


def test_unconverged_loop_keeps_its_start_box(easy, monkeypatch):
    """A loop that never stops (here: always "shrink") ends where it began, not shrunk."""
    import torch

    for fallback in (True, False):
        params = dataclasses.replace(FAST, unconverged_fallback=fallback, proposals=8, max_iter=6)
        tracker = create_tracker("mt", None, 0, params).tracker
        tracker.initialize(easy.frames[0], Box.from_xywh(*easy.groundtruth[0]))
        score = tracker._score

        def shrinking(feats, net=None, score=score):
            probs, conf = score(feats, net)
            forced = torch.zeros_like(probs)
            forced[:, 0, 2] = forced[:, 1, 2] = 1.0  # horizontal, vertical: stop ...
            forced[:, 2, 1] = 1.0  # ... scale: shrink (never all three "stop")
            return forced, torch.ones_like(conf)  # and every box is the target

        monkeypatch.setattr(tracker, "_score", shrinking)
        ft = tracker.track(easy.frames[1], 1)
        start = ft.iterations[0].box_in
        assert ft.n_iterations == 6 and ft.unconverged == fallback
        assert ft.redetection is None and not ft.failed
        if fallback:
            np.testing.assert_array_equal(ft.next_start, start)
        else:
            assert ft.next_start[2] < start[2] * 0.9  # the thesis: six 3 % shrinks
        assert type(ft).from_json(ft.to_json()).unconverged == fallback


def test_lag_must_not_be_negative():
    with pytest.raises(ValueError, match="update_lag"):
        TrackerParams(update_lag=-1)


def test_hard_frame_negatives_are_the_most_target_like_of_their_pool(initialised):
    from tracker_core.tracker import _FrameFeatures

    tracker = initialised
    boxes = np.array([[100.0 + 10 * i, 100.0, 40.0, 60.0] for i in range(12)])
    ff = _FrameFeatures(np.zeros((360, 480, 3), np.uint8), boxes[0], [])
    _, scores = tracker._score(tracker._features(ff, boxes))
    ordered = tracker._hardest_first(ff, boxes, 3)
    top = np.argsort(-scores.numpy())[:3]
    np.testing.assert_array_equal(np.sort(ordered[:3], axis=0), np.sort(boxes[top], axis=0))
    assert sorted(map(tuple, ordered)) == sorted(map(tuple, boxes))  # a reordering, no loss
    with pytest.raises(ValueError, match="frame_hard_negatives"):
        TrackerParams(frame_hard_negatives=-1)


def test_size_anchored_redetection_searches_at_the_typical_size(easy):
    """A box that collapsed onto a part of the target is searched for at the size the
    tracker accepted so far (the median), around the collapsed box's centre."""
    frames = easy.frames
    params = dataclasses.replace(FAST, update_lag=0, init_iterations=3, candidate_size_anchor=0.25)
    tracker = create_tracker("mt", None, 0, params).tracker
    first = Box.from_xywh(*easy.groundtruth[0])
    tracker.initialize(frames[0], first)
    tracker._box = np.array([*tracker._box[:2], 8.0, 10.0])  # collapsed
    noise = np.random.default_rng(0).integers(0, 256, frames[1].shape, dtype=np.uint8)
    ft = tracker.track(noise)
    assert ft.failed and ft.redetection is not None
    cand = ft.redetection.candidates
    assert cand.shape == (256, 4)
    typical = first.to_array()[2:]
    assert np.allclose(np.median(cand[192:, 2:], axis=0), typical, rtol=0.05)
    assert np.allclose(np.median(cand[:192, 2:], axis=0), [8.0, 10.0], rtol=0.05)
    centres = np.median(cand[192:, :2], axis=0)
    assert np.allclose(centres, ft.start_box[:2], atol=0.1 * typical.mean())
    with pytest.raises(ValueError, match="candidate_size_anchor"):
        TrackerParams(candidate_size_anchor=1.5)


def test_wide_first_frame_negatives_come_from_a_wider_region(easy):
    """``init_wide_negatives`` adds first-frame negatives beyond the near ones' +-1 box
    size, read from a second region; without it the first frame reads one region."""
    from tracker_core.tracker import _FrameFeatures

    frame = easy.frames[0]
    target = Box.from_xywh(*easy.groundtruth[0]).to_array()
    counts = {}
    for wide in (0, 400):
        params = dataclasses.replace(FAST, init_iterations=3, init_wide_negatives=wide)
        tracker = create_tracker("mt", None, 0, params).tracker
        ff = _FrameFeatures(frame, target, [])
        data = tracker._given_box_samples(ff, target, 27, 50, params.init_negatives)
        counts[wide] = (len(ff.regions), len(data.negatives))
        widths = [region.width * region.frame_per_px_x for region, _ in ff.regions]
        assert widths == sorted(widths)  # the second region spans more of the frame
    (regions0, near), (regions1, total) = counts[0], counts[400]
    assert regions0 == 1 and regions1 == 2 and widths[1] > 1.5 * widths[0]
    assert near <= 300 and total - near >= 200  # most of the wide ones are covered
    with pytest.raises(ValueError, match="init_wide_negatives"):
        TrackerParams(init_wide_negatives=-1)


def test_box_regression_moves_boxes_towards_the_target(easy):
    """Fitted on the first frame, the regression brings perturbed boxes of a later frame
    closer to the ground truth (widths and heights perturbed on their own)."""
    from tracker_core.tracker import _FrameFeatures

    params = dataclasses.replace(FAST, init_iterations=3, bbox_regression_samples=500)
    tracker = create_tracker("mt", None, 0, params).tracker
    tracker.initialize(easy.frames[0], Box.from_xywh(*easy.groundtruth[0]))
    assert tracker._regressor is not None
    gt = xywh_to_cxcywh(easy.groundtruth)
    rng = np.random.default_rng(1)
    before, after = [], []
    for k in (5, 15, 25):
        boxes = _perturbed(rng, gt[k], 20)
        ff = _FrameFeatures(easy.frames[k], gt[k], [])
        out = np.array([tracker._regress(ff, b) for b in boxes])
        before.append(iou_cxcywh(boxes, gt[k][None]).mean())
        after.append(iou_cxcywh(out, gt[k][None]).mean())
    # measured: 0.77 / 0.76 / 0.74 before, 0.91 / 0.92 / 0.89 after
    assert np.mean(after) > np.mean(before) + 0.08, (before, after)


def _perturbed(rng, box, n):
    out = np.tile(box, (n, 1)).astype(float)
    out[:, :2] += rng.normal(0, 0.08 * box[2:].mean(), (n, 2))
    out[:, 2:] *= 1.15 ** rng.uniform(-1, 1, (n, 2))
    return out


@pytest.mark.parametrize("feedback", [False, True])
def test_box_regression_reports_the_regressed_box(easy, feedback):
    """Without feedback the regressed box is the frame's result and the next frame starts
    from the refined one (``tracked_box``); with it, from the regressed one."""
    params = dataclasses.replace(
        FAST, init_iterations=10, bbox_regression_samples=300, bbox_regression_feedback=feedback
    )
    setup = create_tracker("mt", None, 0, params)
    seq = easy.to_sequence()
    frames = list(track_sequence(setup.tracker, seq, Box.from_xywh(*easy.groundtruth[0]), 0, 8))
    accepted = [f for f in frames[1:] if not f.failed]
    assert accepted
    for prev, cur in zip(frames, frames[1:], strict=False):
        np.testing.assert_array_equal(cur.start_box, prev.next_start)
    if feedback:
        assert all(f.tracked_box is None for f in frames)
    else:  # the same tracking as without the regression: only the reported boxes differ
        plain = create_tracker(
            "mt", None, 0, dataclasses.replace(params, bbox_regression_samples=0)
        )
        seq_box = Box.from_xywh(*easy.groundtruth[0])
        for f, g in zip(frames, track_sequence(plain.tracker, seq, seq_box, 0, 8), strict=True):
            np.testing.assert_array_equal(f.next_start, g.box)
        assert all(f.tracked_box is not None for f in accepted)
        assert any(not np.array_equal(f.tracked_box, f.box) for f in accepted)
        ft = accepted[0]
        back = type(ft).from_json(ft.to_json())
        np.testing.assert_array_equal(back.tracked_box, ft.tracked_box)
    with pytest.raises(ValueError, match="bbox_regression"):
        TrackerParams(bbox_regression_samples=-1)


def test_motion_prior_starts_the_search_ahead_of_the_last_box(easy):
    """The proposals are drawn around the last box moved by the velocity (candidate 0), the
    last box itself competes (candidate 1); a failed frame forgets the velocity."""
    params = dataclasses.replace(
        FAST, update_lag=0, init_iterations=3, proposals=8, motion_prior=0.5
    )
    tracker = create_tracker("mt", None, 0, params).tracker
    tracker.initialize(easy.frames[0], Box.from_xywh(*easy.groundtruth[0]))
    last = tracker._box.copy()
    tracker._velocity = np.array([12.0, -6.0])
    ft = tracker.track(easy.frames[1])
    np.testing.assert_allclose(ft.proposals.candidates[0], last + [6.0, -3.0, 0.0, 0.0])
    np.testing.assert_array_equal(ft.proposals.candidates[1], last)
    np.testing.assert_array_equal(ft.predicted_box, ft.proposals.candidates[0])
    back = type(ft).from_json(ft.to_json())
    np.testing.assert_array_equal(back.predicted_box, ft.predicted_box)
    assert ft.proposals.candidates.shape == (8 + 1 + 1, 4)  # 7 drawn, 2 given, their mean
    noise = np.random.default_rng(0).integers(0, 256, easy.frames[2].shape, dtype=np.uint8)
    for _ in range(3):
        if tracker.track(noise).failed:
            break
    assert not tracker._velocity.any() and tracker._last_centre is None
    with pytest.raises(ValueError, match="motion_prior"):
        TrackerParams(motion_prior=-1.0)


def test_velocity_averages_clipped_steps_of_accepted_frames():
    tracker = TIMRTracker(TIMRNet(ModelConfig(mode="mt")), TrackerParams(motion_smoothing=0.5))
    tracker._last_centre = np.array([100.0, 100.0])
    tracker._follow(np.array([110.0, 100.0, 20.0, 20.0]), failed=False, redetected=False)
    np.testing.assert_allclose(tracker._velocity, [5.0, 0.0])
    tracker._follow(np.array([110.0, 200.0, 20.0, 20.0]), failed=False, redetected=False)
    np.testing.assert_allclose(tracker._velocity, [2.5, 10.0])  # a 100 px step counts as 20
    tracker._follow(np.array([300.0, 300.0, 20.0, 20.0]), failed=False, redetected=True)
    assert not tracker._velocity.any()  # a re-detection's jump is no motion ...
    np.testing.assert_array_equal(tracker._last_centre, [300.0, 300.0])  # ... but a start


# ---------------------------------------------------------------- recheck_interval
def _rechecking(easy, monkeypatch, reference_score, interval: int = 1, online=None, **changes):
    """A tracker with rechecks on, after its first frame, whose reference model scores every
    box ``reference_score(boxes) -> (N,) array``; the online model scores as it does, or
    ``online(boxes, conf) -> conf``."""
    params = dataclasses.replace(FAST, init_iterations=3, recheck_interval=interval, **changes)
    tracker = create_tracker("mt", None, 0, params).tracker
    tracker.initialize(easy.frames[0], Box.from_xywh(*easy.groundtruth[0]))
    assert tracker._reference is not None and tracker._reference is not tracker.net
    boxes_of: dict[int, np.ndarray] = {}
    features, score = tracker._features, tracker._score

    def recording(ff, boxes):
        feats = features(ff, boxes)
        boxes_of[id(feats)] = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
        return feats

    def scored(feats, net=None, bf16=False):
        probs, conf = score(feats, net, bf16)
        boxes = boxes_of.get(id(feats))
        if boxes is None:  # an update's hard-negative mining: stored samples, not boxes
            return probs, conf
        if net is tracker._reference:
            conf = torch.as_tensor(reference_score(boxes), dtype=torch.float32)
        elif online is not None:
            conf = torch.as_tensor(online(boxes, conf.numpy()), dtype=torch.float32)
        return probs, conf

    monkeypatch.setattr(tracker, "_features", recording)
    monkeypatch.setattr(tracker, "_score", scored)
    return tracker


@pytest.mark.parametrize("wide", [0, 10])
def test_without_rechecks_there_is_no_reference_and_the_trace_says_nothing(easy, wide):
    """Rechecks off: accepted boxes are not rechecked; the reference exists only for the
    frame-wide re-detection (on by default)."""
    assert TrackerParams().wide_redetect_every == 10
    params = dataclasses.replace(
        FAST, init_iterations=3, recheck_interval=0, wide_redetect_every=wide
    )
    tracker = create_tracker("mt", None, 0, params).tracker
    tracker.initialize(easy.frames[0], Box.from_xywh(*easy.groundtruth[0]))
    assert (tracker._reference is None) == (wide == 0)
    for i in range(1, 4):
        ft = tracker.track(easy.frames[i], i)
        assert ft.reference_confidence is None and ft.recheck is None


def test_rechecks_are_on_by_default_and_score_every_accepted_box(runs):
    assert TrackerParams().recheck_interval == 3
    accepted = [f for f in runs["mt"][1:] if f.redetection is None and not f.failed]
    assert accepted and all(f.reference_confidence is not None for f in accepted)


def test_a_reference_that_agrees_changes_no_box(easy, monkeypatch):
    """Rechecks draw from their own stream and none runs while the reference accepts: the
    boxes are those of a run without them."""
    tracker = _rechecking(easy, monkeypatch, lambda b: np.full(len(b), 0.9))
    off = dataclasses.replace(FAST, init_iterations=3, recheck_interval=0)
    plain = create_tracker("mt", None, 0, off).tracker
    plain.initialize(easy.frames[0], Box.from_xywh(*easy.groundtruth[0]))
    for i in range(1, 8):
        a, b = tracker.track(easy.frames[i], i), plain.track(easy.frames[i], i)
        np.testing.assert_array_equal(a.box, b.box)
        assert a.recheck is None
        assert a.failed or a.reference_confidence == pytest.approx(0.9)


def test_doubt_searches_on_its_first_frame_and_then_every_interval(easy, monkeypatch):
    tracker = _rechecking(easy, monkeypatch, lambda b: np.full(len(b), 0.1), interval=3)
    searched = [tracker.track(easy.frames[i], i).recheck is not None for i in range(1, 9)]
    assert searched == [True, False, False, True, False, False, True, False]


@pytest.mark.parametrize("sightings", [1, 2])
def test_recheck_moves_to_what_both_models_accept_and_the_reference_prefers(
    easy, monkeypatch, sightings
):
    """The online model accepts the target and a look-alike 1.7 sides away; the reference
    accepts only the look-alike: once ``recheck_sightings`` rechecks in a row found it
    there, the box moves there and that frame stores nothing."""
    gt = xywh_to_cxcywh(easy.groundtruth)
    side = gt[1, 2:].mean()
    h, w = easy.frames[1].shape[:2]
    toward_middle = np.sign(np.array([w / 2, h / 2]) - gt[1, :2])
    elsewhere = gt[1, :2] + toward_middle * np.array([1.5, 0.8]) * side

    def near(boxes, point, radius):
        return np.hypot(*(boxes[:, :2] - point).T) < radius * side

    def reference(boxes):
        d = np.hypot(*(boxes[:, :2] - elsewhere).T) / side
        return np.exp(-(d**2) / 0.05)

    def online(boxes, conf):  # the look-alike scores as the target does
        return np.where(near(boxes, elsewhere, 0.5), 0.9, conf)

    tracker = _rechecking(
        easy,
        monkeypatch,
        reference,
        online=online,
        bbox_regression_samples=0,
        recheck_candidates=2000,
        recheck_sightings=sightings,
    )
    for i in range(1, sightings):  # sighted, not moved: the frame is remembered as usual
        before = len(tracker._memories.short)
        ft = tracker.track(easy.frames[i], i)
        assert ft.recheck is not None and ft.recheck.chosen == -1
        assert ft.recheck.sightings == i and not ft.recheck.confirmed
        assert len(tracker._memories.short) == before + 1
    i = sightings
    before = len(tracker._memories.short)
    sizes = np.array(tracker._sizes)
    ft = tracker.track(easy.frames[i], i)
    rc = ft.recheck
    assert rc is not None and ft.reference_confidence is not None
    assert ft.reference_confidence < 0.5 and rc.sightings == sightings
    typical = np.median(sizes, axis=0)
    np.testing.assert_allclose(rc.candidates[0, 2:], typical)
    ratio = rc.candidates[:, 2:] / typical
    inside = (rc.candidates[:, :2] - rc.candidates[:, 2:] / 2 > 0).all(axis=1)
    np.testing.assert_allclose(ratio[inside, 0], ratio[inside, 1])
    assert (ratio[inside] >= 1 / 1.05 - 1e-9).all() and (ratio[inside] <= 1.05 + 1e-9).all()
    offsets = np.abs(rc.candidates[:, :2] - ft.iterations[-1].box_in[:2]) / side
    assert offsets.max() <= 2.0 * 1.05 + 0.05
    scored = rc.reference_scores >= 0.8  # the online model scores what the reference accepts
    assert scored.any() and not scored.all()
    assert np.isnan(rc.scores[~scored]).all() and not np.isnan(rc.scores[scored]).any()
    accepted = rc.scores > 0.5
    expected = int(np.argmax(np.where(accepted, rc.reference_scores, -1.0)))
    assert accepted[expected] and rc.reference_scores[expected] >= 0.8
    assert rc.chosen == expected and near(rc.candidates[expected : expected + 1], elsewhere, 0.2)
    np.testing.assert_array_equal(ft.box, rc.candidates[expected])
    assert ft.confidence == pytest.approx(float(rc.scores[expected]))
    assert not ft.failed and len(tracker._memories.short) == before  # a moved box stores nothing
    back = type(ft).from_json(ft.to_json())
    assert back.recheck is not None and back.recheck.chosen == rc.chosen
    np.testing.assert_array_equal(back.recheck.reference_scores, rc.reference_scores)
    np.testing.assert_array_equal(back.recheck.scores, rc.scores)  # NaN where not scored
    assert back.reference_confidence == ft.reference_confidence


def _confirming(easy, monkeypatch, wait: int):
    """A rechecking tracker (every 3rd doubted frame, ±0.5 sides) whose reference doubts
    every refined box (the one box it is asked about alone) and accepts boxes 0.1-0.4
    sides beside it: each search confirms the box; ``recheck_confirm_wait`` ``wait``."""
    side = xywh_to_cxcywh(easy.groundtruth)[0, 2:].mean()
    refined: list[np.ndarray] = []

    def reference(boxes):
        if len(boxes) == 1:
            refined.append(boxes[0])
        d = np.hypot(*(boxes[:, :2] - refined[-1][:2]).T) / side
        return np.where((d > 0.1) & (d < 0.4), 0.95, 0.1)

    return _rechecking(
        easy, monkeypatch, reference, interval=3, recheck_trans=0.5, recheck_confirm_wait=wait
    )


def test_a_reference_that_finds_the_target_at_the_box_confirms_it(easy, monkeypatch):
    """The reference doubts the refined box but accepts a candidate overlapping it: the box
    stays, the frame stores its samples, and the doubt starts over (with no wait after a
    confirmation: a search next frame)."""
    tracker = _confirming(easy, monkeypatch, wait=0)
    for i in (1, 2):
        before = len(tracker._memories.short)
        ft = tracker.track(easy.frames[i], i)
        assert ft.recheck is not None and ft.recheck.confirmed and ft.recheck.chosen == -1
        assert len(tracker._memories.short) == before + 1
        assert ft.reference_confidence == pytest.approx(0.1)


def test_after_a_confirmation_the_wait_skips_that_many_doubted_frames(easy, monkeypatch):
    """recheck_confirm_wait 2: a search confirms the box, the next two doubted frames do not
    search, the third does (and confirms again)."""
    tracker = _confirming(easy, monkeypatch, wait=2)
    traces = [tracker.track(easy.frames[i], i) for i in range(1, 8)]
    assert all(ft.reference_confidence == pytest.approx(0.1) for ft in traces)
    searched = [ft.recheck is not None and ft.recheck.confirmed for ft in traces]
    assert searched == [True, False, False, True, False, False, True]


def test_the_frame_wide_search_covers_the_whole_frame_at_the_typical_size(easy, monkeypatch):
    from tracker_core.tracker import _FrameFeatures

    tracker = _rechecking(
        easy,
        monkeypatch,
        lambda b: np.full(len(b), 0.1),
        wide_redetect_span=100.0,
        wide_refine_top=0,
    )
    box = xywh_to_cxcywh(easy.groundtruth)[0]
    ff = _FrameFeatures(easy.frames[1], box, [])
    rc = tracker._search_frame(ff, box)
    h, w = easy.frames[1].shape[:2]
    size = tracker._typical_size()
    step = tracker.params.wide_redetect_step * size.mean()
    nx, ny = int((w - size[0]) // step) + 1, int((h - size[1]) // step) + 1
    assert len(rc.candidates) == nx * ny  # every grid box is scored (the tiles cover them)
    np.testing.assert_allclose(rc.candidates[:, 2:], np.broadcast_to(size, (nx * ny, 2)))
    lo, hi = rc.candidates[:, :2].min(axis=0), rc.candidates[:, :2].max(axis=0)
    assert (lo - size / 2 >= 0).all() and (lo - size / 2 < step).all()
    assert (hi + size / 2 <= [w, h]).all() and (hi + size / 2 > np.array([w, h]) - step).all()
    assert rc.chosen == -1 and rc.search_scale == float("inf")
    assert np.isnan(rc.scores).all()  # the reference accepted nothing: no online scoring
    assert not ff.regions and ff.seconds > 0  # its own regions, their time counted


def test_the_frame_wide_search_stays_within_its_span_of_the_held_box(easy, monkeypatch):
    from tracker_core.tracker import _FrameFeatures

    tracker = _rechecking(
        easy, monkeypatch, lambda b: np.full(len(b), 0.1), wide_redetect_span=2.0, wide_refine_top=0
    )
    box = xywh_to_cxcywh(easy.groundtruth)[0]
    rc = tracker._search_frame(_FrameFeatures(easy.frames[1], box, []), box)
    size = tracker._typical_size()
    side, step = size.mean(), tracker.params.wide_redetect_step * size.mean()
    lo = rc.candidates[:, :2] - size / 2
    hi = rc.candidates[:, :2] + size / 2
    assert (lo >= box[:2] - 2 * side - 1e-6).all() and (hi <= box[:2] + 2 * side + 1e-6).all()
    assert (lo.min(axis=0) < box[:2] - 2 * side + step).all()  # it reaches the span's edges
    assert (hi.max(axis=0) > box[:2] + 2 * side - step).all()


def test_a_lost_target_is_found_anywhere_by_the_frame_wide_search(easy, monkeypatch):
    """Nothing near the last box scores: every frame fails; on the 2nd failed frame of the
    streak (wide_redetect_every 2) the whole frame is searched and the box jumps to the one
    place both models accept, far beyond the re-detection's reach; that frame stores no
    samples."""
    gt = xywh_to_cxcywh(easy.groundtruth)
    side = gt[0, 2:].mean()
    h, w = easy.frames[1].shape[:2]
    frame = np.array([w, h], dtype=np.float64)
    elsewhere = np.where(gt[0, :2] < frame / 2, 0.85 * frame, 0.15 * frame)  # far corner
    assert np.hypot(*(elsewhere - gt[0, :2])) > 4 * side

    def distance(boxes):
        return np.hypot(*(boxes[:, :2] - elsewhere).T) / side

    tracker = _rechecking(
        easy,
        monkeypatch,
        lambda b: np.exp(-(distance(b) ** 2) / 0.5),
        online=lambda b, conf: np.where(distance(b) < 0.3, 0.9, 0.1),
        wide_redetect_every=2,
        bbox_regression_samples=0,
    )
    first = tracker.track(easy.frames[1], 1)
    assert first.failed and first.recheck is None and first.redetection is not None
    before = len(tracker._memories.short)
    ft = tracker.track(easy.frames[2], 2)
    rc = ft.recheck
    assert rc is not None and rc.search_scale == float("inf") and rc.chosen >= 0
    assert ft.redetection is not None  # the local re-detection ran first, and failed
    assert not ft.failed and ft.confidence == pytest.approx(0.9)
    assert distance(ft.box[None])[0] < 0.3
    np.testing.assert_array_equal(ft.box, rc.candidates[rc.chosen])
    assert len(tracker._memories.short) == before  # a found box is a guess: nothing stored
    back = type(ft).from_json(ft.to_json())
    assert back.recheck is not None and back.recheck.search_scale == float("inf")


def test_the_frame_wide_search_refines_around_its_best_boxes(easy, monkeypatch):
    """The reference peaks between four grid boxes, none of which it accepts: boxes drawn
    around the best grid boxes (wide_refine_top, on by default) reach the peak."""
    from tracker_core.tracker import _FrameFeatures

    assert TrackerParams().wide_refine_top == 4
    gt = xywh_to_cxcywh(easy.groundtruth)
    side = gt[0, 2:].mean()
    frame = _FrameFeatures(easy.frames[1], gt[0], [])
    probe = _rechecking(easy, monkeypatch, lambda b: np.full(len(b), 0.1), wide_refine_top=0)
    grid = probe._search_frame(frame, gt[0]).candidates
    far = grid[np.argmax(np.hypot(*(grid[:, :2] - gt[0, :2]).T))]
    step = probe.params.wide_redetect_step * probe._typical_size().mean()
    peak = far[:2] - np.sign(far[:2] - gt[0, :2]) * step / 2  # between four grid boxes

    def distance(boxes):
        return np.hypot(*(boxes[:, :2] - peak).T) / side

    tracker = _rechecking(
        easy,
        monkeypatch,
        lambda b: np.exp(-(distance(b) ** 2) / 0.02),
        online=lambda b, conf: np.where(distance(b) < 0.3, 0.9, conf),
    )
    rc = tracker._search_frame(_FrameFeatures(easy.frames[1], gt[0], []), gt[0])
    assert rc.frame_wide and rc.chosen >= len(grid)  # a box drawn around the grid's best
    np.testing.assert_array_equal(rc.candidates[: len(grid)], grid)
    assert len(rc.candidates) == len(grid) + 4 * tracker.params.wide_refine_samples
    assert rc.reference_scores[: len(grid)].max() < 0.8 <= rc.reference_scores[rc.chosen]
    assert distance(rc.candidates[rc.chosen : rc.chosen + 1])[0] < 0.1


def test_a_recheck_whose_region_covers_no_candidate_finds_nothing(easy, monkeypatch):
    tracker = _rechecking(easy, monkeypatch, lambda b: np.full(len(b), 0.1))
    new_region = tracker._new_region

    def covering_nothing(ff, boxes, max_px, margin=None):
        region, maps = new_region(ff, boxes, max_px, margin)
        monkeypatch.setattr(type(region), "covers", lambda *a, **k: np.zeros(len(boxes), bool))
        return region, maps

    monkeypatch.setattr(tracker, "_new_region", covering_nothing)
    box = xywh_to_cxcywh(easy.groundtruth)[0]
    from tracker_core.tracker import _FrameFeatures

    rc, best = tracker._recheck(_FrameFeatures(easy.frames[1], box, []), box)
    assert best == -1 and rc.chosen == -1 and not rc.confirmed
    assert rc.candidates.shape == (0, 4) and len(rc.scores) == len(rc.reference_scores) == 0


@pytest.mark.parametrize(
    "field, value",
    [
        ("recheck_sightings", 0),
        ("recheck_confirm_wait", -1),
        ("wide_redetect_every", -1),
        ("wide_refine_top", -1),
        ("wide_refine_samples", 0),
        ("wide_redetect_step", 0.0),
        ("wide_redetect_span", 0.0),
        ("recheck_overlap", 0.0),
        ("recheck_interval", -1),
        ("recheck_below", 1.0),
        ("recheck_accept", 0.0),
        ("recheck_candidates", 0),
        ("recheck_trans", 0.0),
    ],
)
def test_recheck_parameters_are_checked(field, value):
    with pytest.raises(ValueError, match=field):
        TrackerParams(**{field: value})
