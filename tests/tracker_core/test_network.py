"""The network: fast LRN/max-pool equal torch's, shapes, calibration, checkpoints."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from tracker_core.backbones import sample_cells
from tracker_core.network import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    FEATURE_SHAPE,
    ModelConfig,
    TIMRNet,
    build_network,
    calibrate_backbone,
    linear,
    load_checkpoint,
    local_response_norm,
    max_pool_3x3,
    onednn_linear_available,
    random_backbone_init,
    save_checkpoint,
    to_input,
)


def _net(mode: str = "mt", seed: int = 0, **config: object) -> TIMRNet:
    torch.manual_seed(seed)
    net = TIMRNet(ModelConfig(mode=mode, **config))  # type: ignore[arg-type]
    random_backbone_init(net, seed)
    return net.eval()


@pytest.fixture(scope="module")
def net() -> TIMRNet:
    return _net()


# --------------------------------------------------------------------------- LRN and pooling


@pytest.mark.parametrize(
    "shape, size, alpha, beta, k",
    [
        ((2, 96, 7, 9), 5, 1e-4, 0.75, 2.0),  # VGG-M's LRN, the rsqrt fast path
        ((1, 256, 5, 5), 5, 1e-4, 0.75, 2.0),
        ((2, 3, 4, 4), 5, 1e-4, 0.75, 2.0),  # fewer channels than the window
        ((2, 16, 6, 5), 5, 1e-4, 0.5, 2.0),  # general pow path
        ((2, 16, 6, 5), 5, 1e-4, 1.0, 2.0),
        ((2, 16, 6, 5), 3, 1e-3, 0.75, 1.0),
        ((2, 16, 6, 5), 4, 1e-2, 0.6, 1.5),  # even window: asymmetric padding
        ((1, 1, 3, 3), 5, 1e-4, 0.75, 2.0),  # one channel
    ],
    ids=[
        "vgg-m-conv1",
        "vgg-m-conv2",
        "few-channels",
        "beta-0.5",
        "beta-1",
        "size-3",
        "size-4",
        "one-channel",
    ],
)
def test_local_response_norm_equals_torch(
    shape: tuple[int, ...], size: int, alpha: float, beta: float, k: float
) -> None:
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(shape, generator=gen) * 30  # positive (post-ReLU), large: LRN matters
    x[0, 0, 0, 0] = 0.0
    before = x.clone()
    expected = nn.LocalResponseNorm(size, alpha, beta, k)(x)
    out = local_response_norm(x, size, alpha, beta, k)
    assert out.shape == x.shape and out.dtype == x.dtype
    torch.testing.assert_close(out, expected, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(x, before, rtol=0, atol=0)  # input untouched
    # The normalisation is not the identity at these magnitudes (the test can fail).
    assert float((expected - x / k**beta).abs().max()) > 1e-3


@pytest.mark.parametrize("beta", [0.75, 0.5])
def test_local_response_norm_gradient_equals_torch(beta: float) -> None:
    """Backprop through it works (offline training of conv1-2, layer dropping)."""
    gen = torch.Generator().manual_seed(1)
    x = (torch.rand(2, 8, 5, 5, generator=gen) * 30).requires_grad_(True)
    ref = x.detach().clone().requires_grad_(True)
    weights = torch.rand(2, 8, 5, 5, generator=gen)
    (local_response_norm(x, 5, 1e-4, beta, 2.0) * weights).sum().backward()
    (nn.LocalResponseNorm(5, 1e-4, beta, 2.0)(ref) * weights).sum().backward()
    assert x.grad is not None and ref.grad is not None
    torch.testing.assert_close(x.grad, ref.grad, rtol=1e-5, atol=1e-7)


def test_local_response_norm_hand_value() -> None:
    """One channel of value v among zeros: v / (k + alpha/size * v^2)^beta."""
    x = torch.zeros(1, 7, 1, 1)
    x[0, 3] = 100.0
    out = local_response_norm(x, 5, 1e-4, 0.75, 2.0)
    expected = 100.0 / (2.0 + 1e-4 / 5 * 100.0**2) ** 0.75
    assert float(out[0, 3]) == pytest.approx(expected, rel=1e-6)
    assert float(out.abs().sum()) == pytest.approx(expected, rel=1e-6)


@pytest.mark.parametrize("stride", [1, 2])
@pytest.mark.parametrize(
    "hw", [(3, 3), (4, 4), (7, 7), (8, 8), (9, 10), (51, 51), (11, 6)], ids=str
)
def test_max_pool_3x3_equals_torch(hw: tuple[int, int], stride: int) -> None:
    gen = torch.Generator().manual_seed(1)
    x = torch.randn((2, 4, *hw), generator=gen)
    out = max_pool_3x3(x, stride)
    expected = F.max_pool2d(x, 3, stride)
    assert out.shape == expected.shape
    torch.testing.assert_close(out, expected, rtol=0, atol=0)


def test_max_pool_3x3_hand_value() -> None:
    x = torch.arange(25.0).view(1, 1, 5, 5)
    np.testing.assert_array_equal(max_pool_3x3(x, 2)[0, 0].numpy(), [[12, 14], [22, 24]])
    assert max_pool_3x3(x, 1).shape == (1, 1, 3, 3)


# --------------------------------------------------------------------------- shapes


def test_backbone_shape(net: TIMRNet) -> None:
    with torch.no_grad():
        out = net.backbone(torch.randn(2, 3, 107, 107))
    assert out.shape == (2, *FEATURE_SHAPE) == (2, 512, 3, 3)
    assert (out >= 0).all()  # ReLU output


@pytest.mark.parametrize("a, b", [(0, 0), (1, 0), (0, 2), (3, 1)], ids=str)
def test_dense_shape(net: TIMRNet, a: int, b: int) -> None:
    with torch.no_grad():
        out = net.backbone.dense(torch.randn(1, 3, 107 + 8 * b, 107 + 8 * a))
    assert out.shape == (1, 512, b + 5, a + 5)


def test_dense_on_a_crop_holds_its_cells(net: TIMRNet) -> None:
    """A 107-pixel region's 5x5 map holds the crop's 3x3 conv3 cells at 0, 2, 4."""
    x = torch.randn(1, 3, 107, 107, generator=torch.Generator().manual_seed(2)) * 50
    with torch.no_grad():
        crop = net.backbone(x)
        dense = net.backbone.dense(x)
    torch.testing.assert_close(dense[:, :, ::2, ::2], crop, rtol=1e-4, atol=1e-4)
    grid = np.stack(np.meshgrid([0.0, 2.0, 4.0], [0.0, 2.0, 4.0]), axis=-1)[None]  # (col, row)
    torch.testing.assert_close(sample_cells(dense, grid), crop, rtol=1e-4, atol=1e-4)


def test_sample_cells_interpolates_and_clamps() -> None:
    fmap = torch.arange(20.0).view(1, 1, 4, 5)  # value = 5 * row + col
    grid = np.zeros((2, 3, 3, 2))
    grid[0, ..., 0] = [[0.5, 1.0, 3.25]] * 3  # columns
    grid[0, ..., 1] = [[0.0], [1.5], [3.0]]  # rows
    grid[1] = -10.0  # far outside: border value
    out = sample_cells(fmap, grid)
    assert out.shape == (2, 1, 3, 3)
    expected = 5 * grid[0, ..., 1] + grid[0, ..., 0]
    np.testing.assert_allclose(out[0, 0].numpy(), expected, atol=1e-5)
    np.testing.assert_allclose(out[1, 0].numpy(), 0.0)


@pytest.mark.parametrize("mode, trans_shape", [("mt", (3, 3)), ("st", (1, 11))], ids=["mt", "st"])
@pytest.mark.parametrize("n", [1, 4])
def test_forward_shapes(mode: str, trans_shape: tuple[int, int], n: int) -> None:
    model = _net(mode)
    assert model.config.head_shape == trans_shape
    with torch.no_grad():
        trans, conf = model(torch.rand(n, *FEATURE_SHAPE))
    assert trans.shape == (n, *trans_shape)
    assert conf.shape == (n, 2)
    emb = model.embed(torch.rand(n, *FEATURE_SHAPE))
    assert emb.shape == (n, 512) and (emb >= 0).all()


def test_onednn_scoring_matches_the_layers_and_falls_back_where_it_does_not_apply() -> None:
    model = _net()
    feats = torch.rand(64, *FEATURE_SHAPE)
    with torch.no_grad():
        plain = model(feats)
        fast = model(feats, onednn=True)
        few = model(feats[:3], onednn=True)  # fewer than 4 rows: the layers themselves
        few_plain = model(feats[:3])
    for a, b in zip(plain, fast, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    for a, b in zip(few, few_plain, strict=True):
        assert torch.equal(a, b)
    layer = model.conv4
    x = feats.flatten(1)
    with torch.no_grad():
        assert torch.equal(linear(layer, x), layer(x))  # off unless asked
        with torch.autocast("cpu", dtype=torch.bfloat16):
            assert linear(layer, x, onednn=True).dtype == torch.bfloat16  # autocast's own path
    with_grad = linear(layer, x, onednn=True)
    assert with_grad.requires_grad and torch.equal(with_grad, layer(x))  # training: the layer
    assert onednn_linear_available()  # this torch has it (else the layers run everywhere)


def test_mode_changes_leave_the_backbone_alone() -> None:
    model = _net()
    model.backbone.train(False)
    model.train()
    assert model.training and model.conv4.training and model.confidence_heads[0].training
    assert not model.backbone.training and not any(m.training for m in model.backbone.modules())
    model.eval()
    assert not model.training and not model.fc5.training


def test_domains_have_their_own_heads() -> None:
    model = _net("mt", n_domains=3)
    assert len(model.transform_heads) == 3 and len(model.confidence_heads) == 3
    feats = torch.rand(2, *FEATURE_SHAPE)
    with torch.no_grad():
        t0, c0 = model(feats, domain=0)
        t2, c2 = model(feats, domain=2)
    assert t2.shape == (2, 3, 3) and c2.shape == (2, 2)
    assert not torch.equal(t0, t2) and not torch.equal(c0, c2)
    with pytest.raises(IndexError):
        model(feats, domain=3)


def test_reset_heads() -> None:
    model = _net()
    for head in [*model.transform_heads, *model.confidence_heads]:
        nn.init.constant_(head.weight, 1.0)
        nn.init.constant_(head.bias, 1.0)
    model.reset_heads()
    for head in [*model.transform_heads, *model.confidence_heads]:
        assert torch.all(head.bias == 0)
        assert 0.005 < float(head.weight.detach().std()) < 0.015


def test_online_parameters_exclude_the_backbone(net: TIMRNet) -> None:
    online = net.online_parameters()
    ids = {id(p) for p in online}
    named = dict(net.named_parameters())
    expected = {n for n in named if not n.startswith("backbone.")}
    assert {n for n, p in named.items() if id(p) in ids} == expected
    assert len(online) == len(expected) == 8  # conv4, fc5, fc6-8, fc9: weight + bias
    assert not ids & {id(p) for p in net.backbone.parameters()}


def test_to_input() -> None:
    img = np.zeros((2, 5, 6, 3), np.uint8)
    img[..., 0], img[..., 1], img[..., 2] = 0, 128, 255
    t = to_input(img)
    assert t.shape == (2, 3, 5, 6) and t.dtype == torch.float32
    assert torch.all(t[:, 0] == -128) and torch.all(t[:, 1] == 0) and torch.all(t[:, 2] == 127)
    assert to_input(img[0]).shape == (1, 3, 5, 6)


# --------------------------------------------------------------------------- calibration


def test_calibrate_backbone_gives_unit_std() -> None:
    model = _net(seed=3)
    bb = model.backbone
    crops = torch.rand(2, 3, 107, 107, generator=torch.Generator().manual_seed(4)) * 255 - 128
    factors = calibrate_backbone(bb, crops)
    assert len(factors) == 3 and all(f > 0 for f in factors)
    assert any(abs(f - 1.0) > 0.05 for f in factors)  # it did something
    with torch.no_grad():
        c1 = bb.conv1(crops)
        c2 = bb.conv2(max_pool_3x3(bb._lrn(F.relu(c1)), 2))
        c3 = bb.conv3(max_pool_3x3(bb._lrn(F.relu(c2)), 2))
    for out in (c1, c2, c3):
        assert float(out.std()) == pytest.approx(1.0, rel=1e-3)
    # Calibrating again is (nearly) the identity.
    again = calibrate_backbone(bb, crops)
    np.testing.assert_allclose(again, 1.0, rtol=1e-3)


def test_random_backbone_init_is_seeded() -> None:
    a, b, c = _net(seed=5), _net(seed=5), _net(seed=6)
    torch.testing.assert_close(a.backbone.conv1.weight, b.backbone.conv1.weight, rtol=0, atol=0)
    torch.testing.assert_close(a.conv4.weight, b.conv4.weight, rtol=0, atol=0)
    assert not torch.equal(a.backbone.conv1.weight, c.backbone.conv1.weight)
    # Kaiming: std sqrt(2 / fan_in), zero bias.
    assert float(a.backbone.conv1.weight.detach().std()) == pytest.approx(
        (2 / 147) ** 0.5, rel=0.05
    )
    assert torch.all(a.backbone.conv1.bias == 0)


# --------------------------------------------------------------------------- checkpoints


def _assert_same_state(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor], **tol) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].dtype == b[k].dtype, k
        torch.testing.assert_close(a[k], b[k], **tol)


def test_checkpoint_round_trip(tmp_path: Path) -> None:
    model = _net("st", seed=7, n_domains=2, dropout=0.25)
    meta = {"seed": 7, "command": "train --fast", "nested": {"a": [1, 2]}}
    path = save_checkpoint(tmp_path / "sub" / "model.pt", model, meta)
    assert path == tmp_path / "sub" / "model.pt" and path.exists()
    assert not path.with_suffix(".pt.tmp").exists()
    ckpt = load_checkpoint(path)
    assert ckpt.config == model.config
    assert ckpt.meta == meta
    _assert_same_state(ckpt.state_dict, model.state_dict(), rtol=0, atol=0)


def test_checkpoint_half(tmp_path: Path) -> None:
    model = _net(seed=8)
    full = save_checkpoint(tmp_path / "full.pt", model)
    half = save_checkpoint(tmp_path / "half.pt", model, half=True)
    assert half.stat().st_size < 0.6 * full.stat().st_size
    raw = torch.load(half, weights_only=True)
    assert raw["state_dict"]["conv4.weight"].dtype == torch.float16
    ckpt = load_checkpoint(half)
    assert ckpt.state_dict["conv4.weight"].dtype == torch.float32  # back to float32
    _assert_same_state(ckpt.state_dict, model.state_dict(), rtol=1e-3, atol=1e-4)


def test_checkpoint_payload(tmp_path: Path) -> None:
    path = save_checkpoint(tmp_path / "m.pt", _net())
    raw = torch.load(path, weights_only=True)
    assert raw["format"] == CHECKPOINT_FORMAT and raw["version"] == CHECKPOINT_VERSION
    assert raw["model_config"] == dataclasses.asdict(ModelConfig())
    assert raw["meta"] == {}


@pytest.mark.parametrize(
    "content",
    [b"", b"garbage, not a checkpoint", bytes(range(256)) * 10, b"PK\x03\x04truncated zip"],
    ids=["empty", "text", "binary", "truncated-zip"],
)
def test_load_checkpoint_rejects_garbage(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "bad.pt"
    path.write_bytes(content)
    with pytest.raises(ValueError):
        load_checkpoint(path)


def test_load_checkpoint_rejects_a_truncated_checkpoint(tmp_path: Path) -> None:
    path = save_checkpoint(tmp_path / "m.pt", _net())
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError):
        load_checkpoint(path)


def test_load_checkpoint_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ValueError):
        load_checkpoint(tmp_path / "nope.pt")


@pytest.mark.parametrize(
    "payload",
    [
        {"format": "something-else", "version": 1},
        {"version": 1},
        [1, 2, 3],
        {"format": CHECKPOINT_FORMAT, "version": 99},
        {"format": CHECKPOINT_FORMAT},
        torch.zeros(3),
    ],
    ids=["wrong-format", "no-format", "list", "future-version", "no-version", "tensor"],
)
def test_load_checkpoint_rejects_other_torch_files(tmp_path: Path, payload: object) -> None:
    path = tmp_path / "other.pt"
    torch.save(payload, path)
    with pytest.raises(ValueError):
        load_checkpoint(path)


def _checkpoint_with_marked_heads(tmp_path: Path, mode: str, n_domains: int = 1):
    model = _net(mode, seed=9, n_domains=n_domains)
    with torch.no_grad():
        for head in [*model.transform_heads, *model.confidence_heads]:
            head.weight.fill_(0.5)
            head.bias.fill_(0.25)
    return model, load_checkpoint(save_checkpoint(tmp_path / "m.pt", model))


@pytest.mark.parametrize("n_domains", [1, 4])
def test_build_network_keeps_shared_layers_and_resets_heads(tmp_path: Path, n_domains: int) -> None:
    source, ckpt = _checkpoint_with_marked_heads(tmp_path, "mt", n_domains)
    built = build_network(ckpt)
    assert built.config == dataclasses.replace(source.config, n_domains=1)
    src_state, new_state = source.state_dict(), built.state_dict()
    shared = [k for k in src_state if not k.startswith(("transform_heads", "confidence_heads"))]
    assert len(shared) == 10  # conv1-3, conv4, fc5: weight + bias
    for k in shared:
        torch.testing.assert_close(new_state[k], src_state[k], rtol=0, atol=0)
    assert len(built.transform_heads) == 1 and len(built.confidence_heads) == 1
    for head in [built.transform_heads[0], built.confidence_heads[0]]:
        assert torch.all(head.bias == 0)
        assert float(head.weight.detach().abs().max()) < 0.1  # N(0, 0.01), not the marked 0.5


def test_build_network_switches_mode(tmp_path: Path) -> None:
    source, ckpt = _checkpoint_with_marked_heads(tmp_path, "mt")
    built = build_network(ckpt, mode="st")
    assert built.config.mode == "st" and ckpt.config.mode == "mt"
    assert built.transform_heads[0].out_features == 11
    torch.testing.assert_close(built.fc5.weight, source.fc5.weight, rtol=0, atol=0)
    torch.testing.assert_close(
        built.backbone.conv2.weight, source.backbone.conv2.weight, rtol=0, atol=0
    )
    with torch.no_grad():
        trans, conf = built.eval()(torch.rand(2, *FEATURE_SHAPE))
    assert trans.shape == (2, 1, 11) and conf.shape == (2, 2)
    # And back: an ST checkpoint builds an MT network.
    _, st_ckpt = _checkpoint_with_marked_heads(tmp_path, "st")
    assert build_network(st_ckpt, mode="mt").config.head_shape == (3, 3)
    assert build_network(st_ckpt).config.mode == "st"


def test_build_network_rejects_missing_shared_layers(tmp_path: Path) -> None:
    _, ckpt = _checkpoint_with_marked_heads(tmp_path, "mt")
    del ckpt.state_dict["fc5.weight"]
    with pytest.raises(ValueError, match="fc5.weight"):
        build_network(ckpt)
