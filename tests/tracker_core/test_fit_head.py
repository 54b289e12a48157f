"""`timr fit-head` and ``TrackerParams.init_transform_head``: a generic transform head fitted
over a trained checkpoint's frozen layers, which a tracker's first frame may start from."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from app.cli import main
from tests.clips import FAST, easy_clip
from tests.tracker_core.test_training import _tiny_config, _train, _write_root
from tracker_core.boxes import Box
from tracker_core.models import random_checkpoint
from tracker_core.network import build_network, load_checkpoint
from tracker_core.runner import boxes_xywh, track_sequence
from tracker_core.tracker import TIMRTracker
from tracker_core.training.head import fit_head


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return _write_root(tmp_path_factory.mktemp("data") / "train", ["A", "B", "V"])


@pytest.fixture(scope="module")
def trained(root, tmp_path_factory):
    return _train(_tiny_config(lr=0.01), [root], tmp_path_factory.mktemp("run") / "m.pt")


@pytest.fixture(scope="module")
def fitted(trained, root):
    out = trained.with_name("head.pt")
    args = ["fit-head", str(trained), "--data", str(root), "--out", str(out), "--visits", "60"]
    assert main(args) == 0
    return out


def _head(ckpt):
    return {k: v for k, v in ckpt.state_dict.items() if k.startswith("transform_heads.0.")}


def test_the_fitted_head_is_stored_and_the_shared_layers_are_the_checkpoints(trained, fitted):
    before, after = load_checkpoint(trained), load_checkpoint(fitted)
    assert after.config == dataclasses.replace(before.config, transform_head=True)
    for key, value in before.state_dict.items():
        if not key.startswith(("transform_heads.", "confidence_heads.")):
            torch.testing.assert_close(after.state_dict[key], value, rtol=0, atol=0, msg=key)
    assert not all(torch.equal(after.state_dict[k], v) for k, v in _head(before).items())
    fit = after.meta["transform_head"]
    assert fit["visits"] == 60 and fit["from"] == str(trained)
    assert 1 / 3 < fit["accuracy"] <= 1.0  # better than chance on its own samples
    assert after.meta["train_config"] == before.meta["train_config"]


def test_a_network_keeps_the_fitted_head_in_its_own_mode_only(fitted):
    ckpt = load_checkpoint(fitted)
    net = build_network(ckpt)
    assert net.config.transform_head
    for key, value in _head(ckpt).items():
        got = net.state_dict()[key]
        torch.testing.assert_close(got, value, rtol=0, atol=0)
    st = build_network(ckpt, "st")  # an ST tracker on an MT checkpoint: fresh heads
    assert not st.config.transform_head
    assert not build_network(random_checkpoint()).config.transform_head  # older files


def _track(weights, init_transform_head: bool, iterations: int) -> list:
    params = dataclasses.replace(
        FAST, init_transform_head=init_transform_head, init_iterations=iterations
    )
    tracker = TIMRTracker(build_network(load_checkpoint(weights)), params, seed=0)
    seq = easy_clip(5, seed=11).to_sequence("A")
    frames = list(track_sequence(tracker, seq, Box.from_xywh(*seq.groundtruth[0]), 0, 5))
    return boxes_xywh(frames).tolist()


def test_the_first_frame_starts_from_the_fitted_head_only_when_asked(trained, fitted):
    ckpt = load_checkpoint(fitted)
    # no first-frame iterations: the transform head the tracker ends the frame with is the
    # fitted one (the online layers are copied from the trainer when it publishes)
    for on in (True, False):
        params = dataclasses.replace(FAST, init_transform_head=on, init_iterations=0)
        tracker = TIMRTracker(build_network(ckpt), params, seed=0)
        seq = easy_clip(2, seed=11).to_sequence("A")
        tracker.initialize(seq.frame(0), Box.from_xywh(*seq.groundtruth[0]))
        head = tracker.net.transform_heads[0].state_dict()
        same = [torch.equal(head[k.split(".")[-1]], v) for k, v in _head(ckpt).items()]
        assert same == [on, on]
    # off: the head is ignored, and the tracks are those of the checkpoint without it
    assert _track(fitted, False, 2) == _track(trained, False, 2)
    assert _track(trained, True, 2) == _track(trained, False, 2)  # nothing to start from


def test_fit_head_refuses_a_checkpoint_without_a_training_config(tmp_path, root):
    from tracker_core.network import save_checkpoint

    path = save_checkpoint(tmp_path / "r.pt", build_network(random_checkpoint()))
    with pytest.raises(ValueError, match="training config"):
        fit_head(path, [root], tmp_path / "out.pt", visits=1)
    assert main(["fit-head", str(path), "--data", str(root), "--out", str(tmp_path / "o.pt")]) == 2
