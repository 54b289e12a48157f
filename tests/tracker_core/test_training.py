"""Offline training: the VGG-M .mat loader, cached-domain batches, feature-scale export,
and `train` end to end on tiny synthetic data sets (checkpoint, validation, exact resume)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.io as scipy_io
import torch

from app.cli import main
from tests.clips import FAST, easy_clip
from tracker_core.backbones import BACKBONES, LiteBackbone
from tracker_core.boxes import Box
from tracker_core.datasets import write_otb_boxes
from tracker_core.models import random_checkpoint
from tracker_core.network import Backbone, ModelConfig, TIMRNet, build_network, load_checkpoint
from tracker_core.runner import track_sequence
from tracker_core.tracker import TIMRTracker
from tracker_core.training import TrainConfig, train
from tracker_core.training import loop as training_loop
from tracker_core.training.domains import build_domain, draw_samples, pick_frames
from tracker_core.training.loop import activation_rms, export_network, state_path
from tracker_core.training.matconvnet import VGG_M_SHAPES, load_vgg_m, read_vgg_m_convs

# --------------------------------------------------------------------------- .mat loader


def _write_vgg_m_like(path: Path, shapes=VGG_M_SHAPES, seed: int = 0) -> list[np.ndarray]:
    """A small MatConvNet SimpleNN file: conv/relu/norm/pool layers as structs in a cell."""
    rng = np.random.default_rng(seed)
    filters = []
    layers = []
    for i, (out, inp, kh, kw) in enumerate(shapes):
        f = rng.standard_normal((kh, kw, inp, out)).astype(np.float32)
        b = rng.standard_normal((out, 1)).astype(np.float32)
        filters.append((f, b))
        weights = np.empty((1, 2), dtype=object)
        weights[0, 0], weights[0, 1] = f, b
        layers.append({"name": f"conv{i + 1}", "type": "conv", "weights": weights})
        layers.append({"name": f"relu{i + 1}", "type": "relu"})
        if i < 2:
            layers.append({"name": f"norm{i + 1}", "type": "lrn", "param": [5, 1, 1e-4, 0.75]})
            layers.append({"name": f"pool{i + 1}", "type": "pool", "method": "max"})
    cell = np.empty((1, len(layers)), dtype=object)
    for j, layer in enumerate(layers):
        cell[0, j] = layer
    scipy_io.savemat(str(path), {"layers": cell, "meta": {"name": "vgg-m-like"}})
    return filters


def test_vgg_m_mat_loads_into_backbone(tmp_path):
    path = tmp_path / "imagenet-vgg-m.mat"
    written = _write_vgg_m_like(path)
    convs = read_vgg_m_convs(path)
    assert [w.shape for w, _ in convs] == list(VGG_M_SHAPES)
    backbone = Backbone(ModelConfig())
    load_vgg_m(backbone, path)
    for layer, (f, b) in zip(
        (backbone.conv1, backbone.conv2, backbone.conv3), written, strict=True
    ):
        # MatConvNet (h, w, in, out) -> torch (out, in, h, w); a tap stays a tap
        np.testing.assert_array_equal(layer.weight[2, 1, 2, 0].item(), f[2, 0, 1, 2])
        np.testing.assert_array_equal(layer.bias.detach().numpy(), b.ravel())


def test_vgg_m_mat_wrong_shapes_and_garbage(tmp_path):
    bad = tmp_path / "bad.mat"
    _write_vgg_m_like(bad, shapes=((96, 3, 7, 7), (256, 96, 5, 5), (384, 256, 3, 3)))
    with pytest.raises(ValueError, match="conv3 is"):
        read_vgg_m_convs(bad)
    garbage = tmp_path / "garbage.mat"
    garbage.write_bytes(b"not a mat file at all" * 10)
    with pytest.raises(ValueError, match="not a readable MATLAB"):
        read_vgg_m_convs(garbage)
    other = tmp_path / "other.mat"
    scipy_io.savemat(str(other), {"x": np.zeros(3)})
    with pytest.raises(ValueError, match="no 'layers'"):
        read_vgg_m_convs(other)


# --------------------------------------------------------------------------- batches


@pytest.fixture(scope="module")
def domain():
    seq = easy_clip(12, seed=3).to_sequence("clip")
    net = TIMRNet(ModelConfig())
    net.load_state_dict(random_checkpoint().state_dict)
    return build_domain(seq, net.backbone, n_frames=4, margin_cells=8)


def test_pick_frames_spreads_and_skips_missing_boxes():
    seq = easy_clip(10, seed=1).to_sequence("clip")
    assert list(pick_frames(seq, 4)) == [0, 3, 6, 9]
    assert list(pick_frames(seq, 50)) == list(range(10))


def test_drawn_samples_mt_are_balanced_and_labelled(domain):
    rng = np.random.default_rng(0)
    batch = draw_samples(domain, rng, "mt", 3, 32, 96).read()
    n = len(batch.transform_features)
    assert batch.transform_features.shape[1:] == (512, 3, 3)
    assert batch.transform_labels.shape == (n, 3)
    assert n == 81  # 3 frames x 27 composites, all inside the cached maps here
    composite = batch.transform_labels @ torch.tensor([9, 3, 1])
    assert torch.bincount(composite, minlength=27).tolist() == [3] * 27
    labels = batch.confidence_labels
    assert int(labels.sum()) == 32 and len(labels) == len(batch.confidence_features)
    assert 0 < int((labels == 0).sum()) <= 96


def test_drawn_samples_st(domain):
    batch = draw_samples(domain, np.random.default_rng(1), "st", 2, 8, 8).read()
    assert batch.transform_labels.shape[1] == 1
    assert int(batch.transform_labels.max()) < 11


def test_export_restores_activation_scale(domain):
    rng = np.random.default_rng(0)
    probe = [draw_samples(domain, rng, "mt", 2, 16, 16)]
    net = TIMRNet(ModelConfig())
    net.load_state_dict(random_checkpoint().state_dict)
    ref = activation_rms(net, probe)
    state = {k: v.clone() for k, v in net.state_dict().items()}
    state["conv4.weight"] *= 7.0  # a trained layer whose activations grew
    state["conv4.bias"] *= 7.0
    state["fc5.weight"] *= 3.0
    grown = TIMRNet(ModelConfig())
    grown.load_state_dict(state)
    assert activation_rms(grown, probe)[1] > 10 * ref[1]
    exported = export_network(TrainConfig(), state, probe, ref)
    got = activation_rms(exported, probe)
    np.testing.assert_allclose(got, ref, rtol=1e-4)


# --------------------------------------------------------------------------- end to end


def _write_root(root: Path, names: list[str], n_frames: int = 8) -> Path:
    for k, name in enumerate(names):
        clip = easy_clip(n_frames, seed=10 + k)
        folder = root / name / "img"
        folder.mkdir(parents=True)
        for i, frame in enumerate(clip.frames):
            cv2.imwrite(str(folder / f"{i + 1:04d}.jpg"), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        write_otb_boxes(root / name / "groundtruth_rect.txt", clip.groundtruth)
    return root


# Validation tracks with a cheap online tracker (FAST): these tests are about the training
# loop, not tracking quality.
def _train(config: TrainConfig, roots, out, **kw):
    return train(config, roots, out, tracker_params=FAST, **kw)


def _tiny_config(**kw) -> TrainConfig:
    base = dict(
        frames_per_domain=3,
        synthetic_domains=0,
        validation=("V",),
        validation_frames=3,
        visits=12,
        validate_every=6,
        patience=5,
    )
    base.update(kw)
    return TrainConfig(**base)


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return _write_root(tmp_path_factory.mktemp("data") / "train", ["A", "B", "V"])


def test_train_writes_a_loadable_checkpoint_with_history(root, tmp_path):
    out = _train(_tiny_config(), [root], tmp_path / "m.pt", command="test")
    ckpt = load_checkpoint(out)
    meta = ckpt.meta
    assert meta["kind"] == "offline-trained"
    assert meta["validation_sequences"] == ["V"]
    assert sorted(meta["data"]) == ["A", "B"]  # V is held out
    assert [h["visit"] for h in meta["history"]] == [0, 6, 12]
    assert meta["best_visit"] in (0, 6, 12)
    assert ckpt.config.n_domains == 1
    assert all(torch.isfinite(v).all() for v in ckpt.state_dict.values())
    # fp16 on disk: ~9 MB for 4.4 M parameters
    raw = torch.load(out, weights_only=True)["state_dict"]
    assert {v.dtype for v in raw.values() if v.is_floating_point()} == {torch.float16}
    # the training state is kept next to it, for resuming
    assert state_path(out).exists()


def test_sd_uses_one_head_set(root, tmp_path):
    _train(_tiny_config(domains="sd", visits=4, validate_every=4), [root], tmp_path / "s.pt")
    saved = torch.load(state_path(tmp_path / "s.pt"), weights_only=False)
    assert sum(k.startswith("transform_heads.") and k.endswith("weight") for k in saved["net"]) == 1


def _cut_and_resume(config, root, out, monkeypatch, cut_at: int, **kw):
    """Train ``config`` with a KeyboardInterrupt at visit call ``cut_at``, then again from
    its saved state: -> the resumed run's checkpoint weights."""
    real = training_loop.train_visit
    calls = {"n": 0}

    def dying(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == cut_at:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(training_loop, "train_visit", dying)
    with pytest.raises(KeyboardInterrupt):
        _train(config, [root], out, **kw)
    monkeypatch.setattr(training_loop, "train_visit", real)
    return load_checkpoint(_train(config, [root], out, **kw)).state_dict


def test_interrupted_training_resumes_to_the_same_weights(root, tmp_path, monkeypatch):
    config = _tiny_config()
    whole = load_checkpoint(_train(config, [root], tmp_path / "whole.pt")).state_dict
    # cut after the validation (and state save) at visit 6
    resumed = _cut_and_resume(config, root, tmp_path / "cut.pt", monkeypatch, 9)
    for key, value in whole.items():
        torch.testing.assert_close(resumed[key], value, rtol=0, atol=0, msg=key)


def test_fold_average_warms_up_then_decays():
    net = TIMRNet(ModelConfig(mode="mt"))
    average = training_loop.shared_state(net)
    with torch.no_grad():
        net.fc5.weight.add_(1.0)
    start = average["fc5.weight"].clone()
    training_loop.fold_average(average, net, 0.998, visit=0)  # warm-up: d = 1 / 10
    torch.testing.assert_close(average["fc5.weight"], start + 0.9)
    training_loop.fold_average(average, net, 0.5, visit=1000)  # d = min(0.5, ~1) = 0.5
    torch.testing.assert_close(average["fc5.weight"], start + 0.95)
    assert not any(k.startswith(("transform_heads.", "confidence_heads.")) for k in average)


def test_the_weight_average_is_what_validation_sees_and_ships(root, tmp_path, monkeypatch):
    """--weight-average: the checkpoint holds the moving average, not the last weights
    (the state keeps both), and an interrupted run resumes to the same average."""
    config = _tiny_config(weight_average=0.9, lr=0.01)
    whole = _train(config, [root], tmp_path / "whole.pt", keep="last")
    shipped = load_checkpoint(whole).state_dict
    saved = torch.load(state_path(whole), weights_only=False)
    _train(_tiny_config(lr=0.01), [root], tmp_path / "plain.pt", keep="last")
    plain = torch.load(state_path(tmp_path / "plain.pt"), weights_only=False)
    for key in ("conv4.weight", "fc5.weight"):
        # the same steps (the average does not feed back into training) ...
        torch.testing.assert_close(saved["net"][key], plain["net"][key], rtol=0, atol=0)
        # ... but another result (export rescales the layer: compare directions)
        last, avg = saved["net"][key].flatten(), saved["average"][key].flatten()
        assert float((last - avg).norm()) > 1e-4 * float(last.norm())
        direction = shipped[key].flatten().float()
        assert float(torch.nn.functional.cosine_similarity(direction, avg, dim=0)) > 0.999
    resumed = _cut_and_resume(config, root, tmp_path / "cut.pt", monkeypatch, 9, keep="last")
    for key, value in shipped.items():
        torch.testing.assert_close(resumed[key], value, rtol=0, atol=0, msg=key)


def test_keeping_the_untrained_network_is_said(root, tmp_path, caplog):
    """lr 0: no validation can beat the untrained network, and the log says it was kept."""
    with caplog.at_level("WARNING", logger="tracker_core.training.loop"):
        out = _train(_tiny_config(lr=0.0, visits=4, validate_every=2), [root], tmp_path / "m.pt")
    assert load_checkpoint(out).meta["best_visit"] == 0
    assert "the checkpoint is untrained" in caplog.text


def test_weight_average_range_is_checked():
    with pytest.raises(ValueError, match="weight_average"):
        TrainConfig(weight_average=1.0)


def test_fine_tuning_the_trunk_tail_ships_its_blocks_and_resumes(root, tmp_path, monkeypatch):
    """--tune-blocks: the last trunk blocks train (from ImageNet's weights), go in the
    checkpoint in float32, track, and an interrupted run resumes to the same weights."""
    config = _tiny_config(
        backbone="lite0",
        tune_blocks=1,
        trunk_lr_multiplier=1.0,
        lr=0.01,
        visits=4,
        validate_every=2,
    )
    whole = _train(config, [root], tmp_path / "whole.pt", keep="last")
    ckpt = load_checkpoint(whole)
    assert ckpt.config.tuned_blocks == 1
    raw = torch.load(whole, weights_only=True)["state_dict"]
    trunk = {k: v for k, v in raw.items() if k.startswith("backbone.")}
    assert {k.split(".")[3] for k in trunk} == {"10"}  # only the last block
    assert {v.dtype for v in trunk.values()} == {torch.float32}
    imagenet = LiteBackbone(BACKBONES["lite0"], tuned_blocks=1).state_dict()
    tuned = ckpt.state_dict
    assert any(not torch.equal(tuned[f"backbone.{k}"], v) for k, v in imagenet.items())
    net = build_network(ckpt)
    tracker = TIMRTracker(net, FAST, seed=0)
    seq = easy_clip(4, seed=10).to_sequence("A")
    frames = list(track_sequence(tracker, seq, Box.from_xywh(*seq.groundtruth[0]), 0, 4))
    assert len(frames) == 4
    # cut after the validation (and state save) at visit 2
    resumed = _cut_and_resume(config, root, tmp_path / "cut.pt", monkeypatch, 3, keep="last")
    for key, value in ckpt.state_dict.items():
        torch.testing.assert_close(resumed[key], value, rtol=0, atol=0, msg=key)


def test_a_tuned_checkpoint_as_the_source_needs_its_blocks(root, tmp_path):
    tuned = _train(
        _tiny_config(backbone="lite0", tune_blocks=1, visits=2, validate_every=2),
        [root],
        tmp_path / "t.pt",
    )
    with pytest.raises(ValueError, match="would drop"):
        _train(_tiny_config(backbone=str(tuned), visits=2), [root], tmp_path / "u.pt")


def test_resume_with_another_config_is_refused_but_a_longer_schedule_continues(root, tmp_path):
    out = tmp_path / "m.pt"
    _train(_tiny_config(visits=2, validate_every=2), [root], out)
    with pytest.raises(ValueError, match="another config"):
        _train(_tiny_config(visits=2, validate_every=2, lr=0.01), [root], out)
    _train(_tiny_config(visits=4, validate_every=2), [root], out)  # continues at visit 2
    history = load_checkpoint(out).meta["history"]
    assert [h["visit"] for h in history] == [0, 2, 4]
    _train(_tiny_config(visits=4, validate_every=2, lr=0.01), [root], out, restart=True)
    assert [h["visit"] for h in load_checkpoint(out).meta["history"]] == [0, 2, 4]


def test_bad_data_is_refused(root, tmp_path):
    with pytest.raises(ValueError, match="validation sequences not in the data"):
        _train(_tiny_config(validation=("Nope",)), [root], tmp_path / "m.pt")
    evaluation = _write_root(tmp_path / "eval", ["E"], n_frames=3)
    with pytest.raises(ValueError, match="evaluation set"):
        _train(_tiny_config(), [evaluation], tmp_path / "m.pt")


def test_cli_train_and_track_with_the_result(root, tmp_path):
    out = tmp_path / "cli.pt"
    code = main(
        [
            "train",
            "--data",
            str(root),
            "--out",
            str(out),
            "--visits",
            "4",
            "--validate-every",
            "4",
            "--validation",
            "",  # no held-out sequence: no validation, the last weights are kept
            "--frames-per-domain",
            "3",
            "--synthetic",
            "0",
        ]
    )
    assert code == 0 and out.exists()
    code = main(
        [
            "track",
            str(root / "A"),
            "--weights",
            str(out),
            "--max-frames",
            "3",
            "--out",
            str(tmp_path / "run"),
            "--quiet",
        ]
    )
    assert code == 0
    assert main(["train", "--data", str(tmp_path / "none"), "--out", str(out)]) == 2
