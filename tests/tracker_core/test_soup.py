"""`timr soup`: averaging the kept weights of training runs of one config."""

from __future__ import annotations

import pytest
import torch

from app.cli import main
from tests.clips import FAST, easy_clip
from tests.tracker_core.test_training import _tiny_config, _train, _write_root
from tracker_core.boxes import Box
from tracker_core.models import random_checkpoint
from tracker_core.network import build_network, load_checkpoint, save_checkpoint
from tracker_core.runner import track_sequence
from tracker_core.tracker import TIMRTracker
from tracker_core.training import loop as training_loop
from tracker_core.training.soup import read_run, soup


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return _write_root(tmp_path_factory.mktemp("data") / "train", ["A", "B", "V"])


@pytest.fixture(scope="module")
def runs(root, tmp_path_factory):
    """Two seeds kept by validation, one seed's moving average kept at its last visit."""
    folder = tmp_path_factory.mktemp("runs")
    return {
        "s0": _train(_tiny_config(lr=0.01), [root], folder / "s0.pt"),
        "s1": _train(_tiny_config(lr=0.01, seed=1), [root], folder / "s1.pt"),
        "ema": _train(
            _tiny_config(lr=0.01, weight_average=0.9), [root], folder / "ema.pt", keep="last"
        ),
    }


def _weights(path):
    return load_checkpoint(path).state_dict


@pytest.mark.parametrize("name", ["s0", "ema"])
def test_a_soup_of_one_run_is_that_run(runs, root, tmp_path, name):
    """The weights a run kept (best by validation, or its last moving average) are read back
    from its state exactly: the one-run soup's checkpoint equals the run's own."""
    out = soup([runs[name]], [root], tmp_path / "one.pt")
    mine, theirs = _weights(out), _weights(runs[name])
    assert mine.keys() == theirs.keys()
    for key, value in theirs.items():
        torch.testing.assert_close(mine[key], value, rtol=0, atol=0, msg=key)


def test_a_soup_averages_the_kept_weights_and_tracks(runs, root, tmp_path):
    out = tmp_path / "soup.pt"
    assert (
        main(["soup", str(runs["s0"]), str(runs["s1"]), "--data", str(root), "--out", str(out)])
        == 0
    )
    a, b = read_run(runs["s0"]).state, read_run(runs["s1"]).state
    mean = {k: (a[k].float() + b[k].float()) / 2 for k in a}
    config = read_run(runs["s0"]).config
    basis = training_loop.prepare(config, [root], tmp_path / ".timr-cache")
    expected = training_loop.export_network(config, mean, basis.probe, basis.ref).state_dict()
    got = _weights(out)
    for key in ("conv4.weight", "fc5.weight", "fc5.bias"):
        torch.testing.assert_close(got[key], expected[key].half().float(), rtol=0, atol=0)
        assert not torch.equal(got[key], _weights(runs["s0"])[key])
    meta = load_checkpoint(out).meta
    assert meta["kept"] == "soup of 2 runs"
    assert [m["seed"] for m in meta["soup"]] == [0, 1]
    assert meta["command"] == ""  # not run as `timr soup` from a shell
    tracker = TIMRTracker(build_network(load_checkpoint(out)), FAST, seed=0)
    seq = easy_clip(4, seed=10).to_sequence("A")
    frames = list(track_sequence(tracker, seq, Box.from_xywh(*seq.groundtruth[0]), 0, 4))
    assert len(frames) == 4


def test_runs_of_other_configs_and_other_files_are_refused(runs, root, tmp_path):
    st = _train(_tiny_config(mode="st", visits=2, validate_every=2), [root], tmp_path / "st.pt")
    with pytest.raises(ValueError, match="mode='st'.*not one soup"):
        soup([runs["s0"], st], [root], tmp_path / "x.pt")
    foreign = tmp_path / "random.pt"
    save_checkpoint(foreign, build_network(random_checkpoint()), {"kind": "random-backbone"})
    with pytest.raises(ValueError, match="not a checkpoint of `timr train`"):
        soup([foreign], [root], tmp_path / "x.pt")
    lonely = tmp_path / "lonely.pt"
    lonely.write_bytes(runs["s1"].read_bytes())  # the checkpoint without its state
    with pytest.raises(FileNotFoundError, match="training state"):
        soup([lonely], [root], tmp_path / "x.pt")
    assert main(["soup", str(lonely), "--data", str(root), "--out", str(tmp_path / "x.pt")]) == 2
    assert not (tmp_path / "x.pt").exists()
