"""Layer dropping (tracker_core.layerdrop): score, n*, median rule, split + cache, training."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from tracker_core.layerdrop.blocks import BlockModel, Split, forward_macs, set_tail_trainable
from tracker_core.layerdrop.cache import ImageSource, build_cache
from tracker_core.layerdrop.data import ImageData, make_split, permutation_test_mask
from tracker_core.layerdrop.models import MODELS, ModelSpec, build_model
from tracker_core.layerdrop.score import (
    CONFIRM_EPOCHS,
    RULES,
    GradientStats,
    confirmations,
    decide,
    layer_score,
    median_rule,
    n_candidates,
    n_confirmed,
    n_positive_lead,
    standardise,
)
from tracker_core.layerdrop.train import TrainConfig, replayed_cut, train

pytestmark = pytest.mark.usefixtures("one_torch_thread")


# ----------------------------------------------------------------------------- score


def test_score_is_zero_when_all_gradients_agree_in_sign() -> None:
    # 2 weights, 3 iterations, every weight's gradients of one sign
    g = torch.tensor([[0.5, -1.0], [1.5, -2.0], [1.0, -0.5]])
    assert layer_score([g.sum(0)], [g.abs().sum(0)]) == pytest.approx(0.0)


def test_score_is_one_when_gradients_cancel() -> None:
    g = torch.tensor([[1.0, -3.0], [-1.0, 3.0]])
    assert layer_score([g.sum(0)], [g.abs().sum(0)]) == pytest.approx(1.0)


def test_score_hand_computed_over_two_tensors() -> None:
    # weight a: grads 1, -1, 2 -> |sum| 2, sum|.| 4; weight b (other tensor): 3, 1 -> 4, 4
    a = torch.tensor([1.0, -1.0, 2.0])
    b = torch.tensor([3.0, 1.0])
    p = layer_score([a.sum().reshape(1), b.sum().reshape(1)], [a.abs().sum(), b.abs().sum()])
    assert p == pytest.approx(1 - (2 + 4) / (4 + 4))


def test_score_of_a_layer_without_gradient_is_one() -> None:
    assert layer_score([torch.zeros(3)], [torch.zeros(3)]) == 1.0


def test_gradient_stats_accumulate_over_iterations() -> None:
    w = torch.nn.Parameter(torch.zeros(2))
    stats = GradientStats({"l": [w]})
    for grad in ([1.0, 2.0], [-1.0, 2.0], [1.0, -2.0]):
        w.grad = torch.tensor(grad)
        stats.update()
    # weight 0: |1| / 3, weight 1: |2| / 6 -> 1 - 3/9
    assert stats.iterations == 3
    assert stats.score("l") == pytest.approx(1 - 3 / 9)


# -------------------------------------------------------------------- n* and the median


def test_standardise_zero_mean_unit_std_and_constant_case() -> None:
    s = standardise([0.1, 0.2, 0.6])
    assert s.mean() == pytest.approx(0.0) and s.std() == pytest.approx(1.0)
    assert np.all(standardise([0.3, 0.3, 0.3]) == 0.0)
    assert standardise([]).size == 0


@pytest.mark.parametrize(
    ("scores", "expected"),
    [
        ([1.0, 0.5, -0.2, -1.3], 2),  # first + followed by -: index 1 -> 2 layers
        ([0.8, -0.1, 0.9, -1.6], 1),  # the *first* transition wins
        ([-0.5, 1.2, -0.7], 2),  # literal eq. 5.4: a leading negative is a candidate too
        ([-1.0, -0.5, 0.4, 1.1], 0),  # rising scores: no + -> - transition
        ([1.0, 0.5, 0.2], 0),  # the last layer is never a candidate
        ([1.0, 0.0, -1.0], 0),  # 0 is neither positive nor negative
        ([0.7], 0),
        ([], 0),
    ],
)
def test_n_candidates_eq_5_4(scores: list[float], expected: int) -> None:
    assert n_candidates(scores) == expected


@pytest.mark.parametrize(
    ("candidates", "dropped", "expected"),
    [
        ([0.5, 1.5], [], True),  # nothing dropped yet
        ([], [0.1], False),  # no candidates
        ([0.2, 0.4, 1.0], [0.4, 0.1], True),  # M_c 0.4 >= M_d 0.25
        ([0.2, 0.3], [0.4, 0.6, 0.2], False),  # M_c 0.25 < M_d 0.4
        ([0.4], [0.4], True),  # equality drops
    ],
)
def test_median_rule(candidates: list[float], dropped: list[float], expected: bool) -> None:
    assert median_rule(candidates, dropped) is expected


def test_decide_combines_standardisation_candidates_and_median() -> None:
    scores = [0.9, 0.8, 0.1, 0.2]  # standardised: +, +, -, -
    d = decide(scores, [])
    assert d.n_drop == 2 and d.dropped_scores == d.standardised[:2]
    blocked = decide(scores, [5.0])  # earlier drops had much higher scores
    assert blocked.n_drop == 0 and blocked.median_candidates is not None


@pytest.mark.parametrize(
    ("scores", "expected"),
    [
        ([1.0, 0.5, -0.2, -1.3], 2),
        ([-0.5, 1.2, -0.7], 0),  # a leading layer that still learns is never dropped
        ([0.8, 0.9, 1.0], 2),  # the last conv unit stays
        ([0.0, 1.0, -1.0], 0),
        ([], 0),
    ],
)
def test_positive_lead(scores: list[float], expected: int) -> None:
    assert n_positive_lead(scores) == expected


def test_thesis_rule_makes_the_first_drop_a_bar_and_raw_does_not() -> None:
    """VGG's pattern: conv1 goes alone with a high P'; later candidates have higher raw P."""
    first = decide([0.40, 0.30, 0.31, 0.30, 0.29], [], "thesis")
    assert first.n_drop == 1 and first.dropped_scores[0] == pytest.approx(2.0, abs=0.1)
    later = [0.45, 0.46, 0.30, 0.31]  # conv2-3 now change less than conv4-5: +, +, -, -
    assert decide(later, first.dropped_scores, "thesis").n_drop == 0  # M_c ~1.0 < M_d 2.0
    raw_first = decide([0.40, 0.30, 0.31, 0.30, 0.29], [], "raw")
    assert raw_first.dropped_scores == (0.40,)  # the raw score is what raw keeps
    raw = decide(later, raw_first.dropped_scores, "raw")
    assert raw.n_drop == 2 and raw.median_candidates == pytest.approx(0.455)
    assert decide([0.35, 0.36, 0.30, 0.31], [0.40], "raw").n_drop == 0  # 0.355 < 0.40


def test_rules_on_a_leading_negative_score() -> None:
    scores = [0.20, 0.60, 0.30, 0.25]  # standardised: -, +, -, -  (ResNet's stem pattern)
    assert decide(scores, [], "thesis").n_drop == 2  # eq. 5.4 literally: stem included
    assert decide(scores, [], "none").n_drop == 2
    assert decide(scores, [], "lead").n_drop == 0 == decide(scores, [], "positive").n_drop
    assert decide([0.6, 0.5, 0.2, 0.1], [0.9], "lead").n_drop == 0  # median test on raw P
    assert decide([0.6, 0.5, 0.2, 0.1], [0.9], "positive").n_drop == 2  # no median test
    assert decide([0.6, 0.5, 0.2, 0.1], [9.0], "none").n_drop == 2
    with pytest.raises(ValueError, match="rule"):
        decide(scores, [], "median")  # type: ignore[arg-type]
    assert set(RULES) == {
        "thesis", "raw", "lead", "positive", "settled", "steady", "confirmed", "none"
    }  # fmt: skip


@pytest.mark.parametrize(
    ("scores", "dropped"),
    [([0.20, 0.60, 0.30, 0.25], []), ([0.6, 0.5, 0.2, 0.1], [0.9]), ([0.4, 0.3], [0.1])],
)
def test_settled_decides_as_positive(scores: list[float], dropped: list[float]) -> None:
    """``settled`` differs from ``positive`` only in when it decides (in train)."""
    s, p = decide(scores, dropped, "settled"), decide(scores, dropped, "positive")
    assert (s.n_drop, s.n_candidates, s.median_dropped) == (p.n_drop, p.n_candidates, None)
    assert s.rule == "settled" and s.dropped_scores == p.dropped_scores


def test_confirmations_per_rule() -> None:
    """``steady`` confirms before the final lr only, ``confirmed`` always, the rest never."""
    assert CONFIRM_EPOCHS == 2
    assert [confirmations("steady", settled) for settled in (False, True)] == [2, 1]
    assert [confirmations("confirmed", settled) for settled in (False, True)] == [2, 2]
    for rule in ("thesis", "raw", "lead", "positive", "settled", "none"):
        assert [confirmations(rule, settled) for settled in (False, True)] == [1, 1]


@pytest.mark.parametrize(
    ("n_now", "earlier", "need", "expected"),
    [
        (3, [], 1, 3),  # no confirmation needed
        (3, [], 2, 0),  # the first scored epoch cannot confirm anything
        (3, [1], 2, 1),  # only conv1 led the positive run in the epoch before
        (3, [5], 2, 3),
        (0, [5], 2, 0),  # not a candidate now
        (4, [0, 5], 2, 4),  # only the last earlier epoch counts for need 2
        (4, [2, 5], 3, 2),
        (4, [5], 3, 0),  # too few epochs for need 3
    ],
)
def test_n_confirmed(n_now: int, earlier: list[int], need: int, expected: int) -> None:
    assert n_confirmed(n_now, earlier, need) == expected


def test_decide_with_confirmation_keeps_the_candidates_and_drops_what_held() -> None:
    scores = [0.6, 0.5, 0.2, 0.1]  # standardised: +, +, -, -: two candidates
    p = decide(scores, [], "positive")
    first = decide(scores, [], "steady", [], 2)
    assert (p.n_candidates, p.n_drop) == (2, 2)
    assert (first.n_candidates, first.n_drop) == (2, 0)  # not confirmed yet
    assert decide(scores, [], "steady", [1], 2).n_drop == 1
    assert decide(scores, [], "confirmed", [3], 2).n_drop == 2
    at_final_lr = decide(scores, [], "steady", [], confirmations("steady", True))
    assert at_final_lr == dataclasses.replace(p, rule="steady")
    assert decide(scores, [0.99], "steady", [2], 2).median_dropped is None  # no median test


# ------------------------------------------------------------------ split and cache


@pytest.mark.parametrize("name", ["vgg11", "vgg16", "resnet18", "resnet50"])
def test_models_forward_and_floor(name: str) -> None:
    model = build_model(name, ModelSpec(in_channels=1, num_classes=10, image_size=32), seed=0)
    assert model(torch.zeros(2, 1, 32, 32)).shape == (2, 10)
    assert model.dense_floor == len(model) - model.n_conv + 1
    assert forward_macs(model, (torch.zeros(1, 1, 32, 32),)) > forward_macs(
        model, model.run((torch.zeros(1, 1, 32, 32),), 0, 2), 2
    )


def test_same_seed_same_weights() -> None:
    a, b = (build_model("vgg11", ModelSpec(), seed=3) for _ in range(2))
    for pa, pb in zip(a.parameters(), b.parameters(), strict=True):
        assert torch.equal(pa, pb)


def _tiny_data(n: int = 48, channels: int = 1, size: int = 32, classes: int = 10) -> ImageData:
    g = torch.Generator().manual_seed(0)
    images = torch.randint(0, 256, (n, channels, size, size), generator=g, dtype=torch.uint8)
    return ImageData(images, torch.arange(n) % classes, 0.5, 0.25)


def _train_bn_a_bit(model: BlockModel, data: ImageData) -> None:
    """Move batch-norm running statistics away from their initial values."""
    model.train()
    with torch.no_grad():
        for _ in range(3):
            model(data.batch(torch.arange(len(data))))


@pytest.mark.parametrize(
    ("name", "cut"),
    [("vgg11", 3), ("resnet18", 4), ("resnet18", 5), ("resnet50", 8), ("resnet50", 10)],
)
def test_tail_cache_plus_head_equals_full_model(
    name: str, cut: int, tmp_path: pytest.TempPathFactory
) -> None:
    """Cut between and *inside* residual blocks (the skip input is cached): same logits."""
    data = _tiny_data()
    model = build_model(name, ModelSpec(), seed=1)
    _train_bn_a_bit(model, data)
    split = Split(model, cut)
    set_tail_trainable(split)
    model.eval()
    cache = build_cache(split.tail, ImageSource(data), chunk=20, directory=tmp_path)  # type: ignore[arg-type]
    assert cache.on_disk and len(cache) == len(data)
    idx = torch.tensor([7, 0, 31, 47, 12])
    with torch.no_grad():
        full = model(data.batch(idx))
        via_cache = split.head(cache.get(idx))[0]
    torch.testing.assert_close(via_cache, full, rtol=1e-5, atol=1e-5)
    inside_block = name.startswith("resnet") and model.names[cut].endswith(("conv2", "conv3"))
    assert len(cache.arrays) == (2 if inside_block else 1)
    cache.close()
    assert not list(tmp_path.iterdir())  # type: ignore[attr-defined]


def test_small_cache_stays_in_memory() -> None:
    data = _tiny_data(8)
    model = build_model("vgg11", ModelSpec(), seed=0).eval()
    cache = build_cache(Split(model, 2).tail, ImageSource(data), memory_limit=1 << 30)
    assert not cache.on_disk and len(cache) == 8


def test_replayed_cut_takes_leading_units_only() -> None:
    model = build_model("vgg11", ModelSpec(), seed=0)
    schedule = {"conv1": 3, "conv2": 3, "conv3": 5}
    assert [replayed_cut(model, schedule, k) for k in (2, 3, 4, 5)] == [0, 2, 2, 3]
    assert replayed_cut(model, {"conv2": 1}, 4) == 0


# ------------------------------------------------------------------------- training


def _random_split(n: int = 160) -> object:
    rng = np.random.default_rng(0)
    labels = rng.integers(0, 4, n)
    images = rng.integers(0, 60, (n, 1, 32, 32)).astype(np.uint8)
    for k in range(4):  # a learnable signal: a bright quadrant per class
        sel = labels == k
        r, c = divmod(k, 2)
        images[sel, :, r * 16 : r * 16 + 16, c * 16 : c * 16 + 16] += 150
    return make_split("toy", images, labels, permutation_test_mask(n))


def test_drop_and_freeze_with_same_schedule_compute_the_same_model() -> None:
    data = _random_split()
    spec = ModelSpec(num_classes=4)
    base = TrainConfig(epochs=4, warmup=1, batch_size=32, lr=0.02)
    schedule = {"conv1": 1, "conv2": 1, "conv3": 2}
    m_freeze = build_model("vgg11", spec, seed=0)
    r_freeze = train(
        m_freeze, data, TrainConfig(**{**_fields(base), "strategy": "freeze", "schedule": schedule})
    )
    assert r_freeze.dropped_at == schedule
    m_drop = build_model("vgg11", spec, seed=0)
    r_drop = train(
        m_drop, data, TrainConfig(**{**_fields(base), "strategy": "drop", "schedule": schedule})
    )
    assert [e.cut for e in r_drop.log] == [e.cut for e in r_freeze.log] == [0, 2, 3, 3]
    for a, b in zip(m_freeze.parameters(), m_drop.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    assert (
        r_drop.log[1].cache_seconds > 0
        and r_drop.log[1].forward_macs < r_freeze.log[1].forward_macs
    )
    assert r_drop.accuracy == pytest.approx(r_freeze.accuracy)


def test_sgd_trains_everything_and_tail_weights_stay_fixed_when_dropping() -> None:
    data = _random_split()
    r_sgd = train(
        build_model("vgg11", ModelSpec(num_classes=4), 0),
        data,
        TrainConfig(strategy="sgd", epochs=3, warmup=1, batch_size=32, lr=0.02),
    )
    assert r_sgd.dropped_at == {} and all(e.cut == 0 for e in r_sgd.log)
    assert r_sgd.cpu_s > 0 and r_sgd.to_json()["cpu_s"] == r_sgd.cpu_s
    assert r_sgd.accuracy > 40.0  # 4 classes: well above chance
    model = build_model("vgg11", ModelSpec(num_classes=4), 0)
    schedule = {"conv1": 1}
    before = model.units[0].body[0].weight.detach().clone()  # type: ignore[index]
    r = train(
        model,
        data,
        TrainConfig(strategy="drop", epochs=3, warmup=1, batch_size=32, lr=0.02, schedule=schedule),
    )
    assert r.dropped_at == schedule
    # conv1 trained in epoch 1 only; the rest (the head, shared with the model) later too
    assert not torch.equal(before, model.units[0].body[0].weight)  # type: ignore[index]
    assert all(p.requires_grad for p in model.parameters())


def _fields(config: TrainConfig) -> dict[str, object]:
    return {f: getattr(config, f) for f in config.__dataclass_fields__}


@pytest.mark.parametrize("name", MODELS[:4])
def test_rule_driven_drop_runs(name: str) -> None:
    data = _random_split(96)
    r = train(
        build_model(name, ModelSpec(num_classes=4, width=0.0625), 0),
        data,
        TrainConfig(strategy="drop", epochs=3, warmup=1, batch_size=32, lr=0.02),
    )
    assert len(r.log) == 3 and 0.0 <= r.accuracy <= 100.0
    decided = [e.decision for e in r.log if e.decision is not None]
    assert decided  # epoch 2 (after the warm-up, not the last) decides
    assert all(0.0 <= p <= 1.0 for d in decided for p in d.scores)


def test_timr_backbone_trains_and_splits() -> None:
    """The tracker's own network: gradients reach conv1; tail+cache+head == full model."""
    model = build_model("timr", ModelSpec(in_channels=3, num_classes=2, image_size=107), 0)
    assert model.names == ["conv1", "conv2", "conv3", "conv4", "fc5", "cls"]
    assert model.dense_floor == 3 and model.n_conv == 4
    data = _tiny_data(2, channels=3, size=107, classes=2)
    x = data.batch(torch.arange(2))
    torch.nn.functional.cross_entropy(model(x), data.labels).backward()
    assert model.unit(0).scored_weights()[0].grad is not None
    model.eval()
    cache = build_cache(Split(model, 2).tail, ImageSource(data), memory_limit=1 << 30)
    with torch.no_grad():
        torch.testing.assert_close(Split(model, 2).head(cache.get(torch.arange(2)))[0], model(x))


def test_lr_steps_and_best_accuracy() -> None:
    config = TrainConfig(epochs=6, warmup=2, lr=0.1, lr_steps=(2, 4))
    assert [config.lr_at(k) for k in range(1, 7)] == pytest.approx(
        [0.1, 0.1, 0.01, 0.01, 0.001, 0.001]
    )
    data = _random_split(96)
    r = train(
        build_model("vgg11", ModelSpec(num_classes=4), 0),
        data,
        TrainConfig(strategy="sgd", epochs=4, warmup=1, batch_size=32, lr=0.02, lr_steps=(2,),
                    eval_every=1),
    )  # fmt: skip
    assert [e.lr for e in r.log] == pytest.approx([0.02, 0.02, 0.002, 0.002])
    validated = [e.accuracy for e in r.log]
    assert None not in validated and r.best_accuracy == max(validated)  # type: ignore[type-var]
    assert r.log[-1].accuracy == r.accuracy
    assert r.to_json()["best_accuracy"] == r.best_accuracy


def test_settled_waits_for_the_last_lr_step_and_is_positive_at_a_fixed_lr() -> None:
    config = TrainConfig(epochs=8, warmup=1, rule="settled", lr_steps=(3, 5))
    assert [config.lr_settled(k) for k in (5, 6)] == [False, True]
    assert [k for k in range(1, 9) if config.decides(k)] == [6, 7, 8]
    assert [k for k in range(1, 9) if dataclasses.replace(config, rule="positive").decides(k)] == [
        2, 3, 4, 5, 6, 7, 8
    ]  # fmt: skip
    data = _random_split(96)
    base = TrainConfig(epochs=6, warmup=1, batch_size=32, lr=0.02)
    runs = {}
    for rule, steps in (("settled", (3,)), ("settled", ()), ("positive", ())):
        runs[rule, steps] = train(
            build_model("vgg11", ModelSpec(num_classes=4), 0),
            data,
            dataclasses.replace(base, rule=rule, lr_steps=steps),  # type: ignore[arg-type]
        )
    stepped = runs["settled", (3,)]
    assert [e.epoch for e in stepped.log if e.decision is not None][:1] == [4]
    assert all(e.cut == 0 for e in stepped.log[:4])  # epochs 1-4 train everything
    assert min(stepped.dropped_at.values(), default=4) >= 4
    fixed, positive = runs["settled", ()], runs["positive", ()]
    assert fixed.dropped_at == positive.dropped_at != {}  # the toy data drops something
    assert [e.loss for e in fixed.log] == [e.loss for e in positive.log]
    assert fixed.accuracy == positive.accuracy and fixed.rule == "settled"


def _replayed_streaks(result: object, need_before: int, need_after: int, last_step: int) -> None:
    """Every decision drops exactly the candidates that held over the consecutive scored
    epochs with the same cut and lr (re-derived from the log, not from the run's state)."""
    streak: list[int] = []
    key: tuple[int, float] | None = None
    for e in result.log:  # type: ignore[attr-defined]
        if e.decision is None:
            continue
        if (e.cut, e.lr) != key:
            streak, key = [], (e.cut, e.lr)
        need = need_before if e.epoch <= last_step else need_after
        n = e.decision.n_candidates
        want = (
            n if need == 1 else (min(n, *streak[-(need - 1) :]) if len(streak) >= need - 1 else 0)
        )
        assert e.decision.n_drop == want, (e.epoch, streak, n)
        streak.append(n)


def test_steady_confirms_before_the_last_lr_step_and_is_positive_at_a_fixed_lr() -> None:
    data = _random_split(96)
    base = TrainConfig(epochs=8, warmup=1, batch_size=32, lr=0.02)
    runs = {}
    for rule, steps in (("steady", (3,)), ("steady", ()), ("positive", ()), ("confirmed", ())):
        runs[rule, steps] = train(
            build_model("vgg11", ModelSpec(num_classes=4), 0),
            data,
            dataclasses.replace(base, rule=rule, lr_steps=steps),  # type: ignore[arg-type]
        )
    stepped, confirmed = runs["steady", (3,)], runs["confirmed", ()]
    for run in (stepped, confirmed):
        first = next(e.decision for e in run.log if e.decision is not None)
        assert first.n_candidates > 0 == first.n_drop  # the toy data has candidates at once
        assert run.dropped_at != {}
    _replayed_streaks(stepped, 2, 1, last_step=3)
    _replayed_streaks(confirmed, 2, 2, last_step=8)
    fixed, positive = runs["steady", ()], runs["positive", ()]
    assert fixed.dropped_at == positive.dropped_at != {}
    assert [e.loss for e in fixed.log] == [e.loss for e in positive.log]
    assert fixed.accuracy == positive.accuracy and fixed.rule == "steady"
    assert confirmed.dropped_at != positive.dropped_at  # the confirmation changes something


def test_tail_seconds_and_cache_bytes_are_logged(tmp_path: pytest.TempPathFactory) -> None:
    """Drop logs its cache's size and read time, freeze the frozen forward it replaces."""
    data = _random_split(96)
    schedule = {"conv1": 1, "conv2": 1}
    logs = {}
    for strategy in ("drop", "freeze"):
        r = train(
            build_model("vgg11", ModelSpec(num_classes=4), 0),
            data,
            TrainConfig(strategy=strategy, epochs=3, warmup=1, batch_size=32, lr=0.02,
                        schedule=schedule, cache_dir=tmp_path),  # type: ignore[arg-type]
        )  # fmt: skip
        logs[strategy] = r.log
        assert r.rule is None  # a replayed schedule, no rule decided
    drop, freeze = logs["drop"], logs["freeze"]
    assert drop[0].tail_seconds == 0.0 == freeze[0].tail_seconds  # nothing cut yet
    assert all(e.tail_seconds > 0 for e in drop[1:] + freeze[1:])
    # conv2 output: 16 channels (width 1/8 of 128) x 8 x 8 after the two pools, float32
    n_train = len(data.train)  # type: ignore[attr-defined]
    assert drop[1].cache_bytes == drop[2].cache_bytes == n_train * 16 * 8 * 8 * 4
    assert all(e.cache_bytes == 0 for e in freeze)
