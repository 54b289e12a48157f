"""ImageNet EfficientNet-Lite0 trunk, dense-map geometry, backbone choice in checkpoints."""

from __future__ import annotations

import copy
import dataclasses
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from tracker_core.backbones import (
    BACKBONES,
    LITE_GEOMETRY,
    FeatureMaps,
    LiteBackbone,
    LiteSpec,
    image_tensor,
    sample_cells,
)
from tracker_core.efficientnet import (
    BN_EPS,
    LiteClassifier,
    LiteTrunk,
    imagenet_lite_state,
    lite_blocks,
    normalise,
)
from tracker_core.models import (
    SHIPPED_BACKBONE,
    SHIPPED_WEIGHTS,
    load_network,
    random_checkpoint,
)
from tracker_core.network import (
    ModelConfig,
    TIMRNet,
    build_network,
    load_checkpoint,
    save_checkpoint,
)
from tracker_core.patches import region_around


@pytest.fixture(scope="module")
def state() -> dict[str, torch.Tensor]:
    return imagenet_lite_state()


@pytest.fixture(scope="module")
def lite() -> LiteBackbone:
    return LiteBackbone(lite_spec())


def lite_spec(name: str = "lite0") -> LiteSpec:
    spec = BACKBONES[name]
    assert spec is not None
    return spec


@pytest.mark.parametrize(("variant", "n_blocks"), [("lite0", 16), ("lite1", 21), ("lite2", 21)])
def test_lite_layout_matches_the_state_dict(variant: str, n_blocks: int) -> None:
    state = imagenet_lite_state(variant)
    blocks = lite_blocks(variant)
    assert len(blocks) == n_blocks
    assert not any(k.startswith(f"_blocks.{n_blocks}.") for k in state)
    for b in blocks:
        w = state[f"_blocks.{b.index}._project_conv.weight"]
        assert w.shape[:2] == (b.out_channels, b.in_channels * b.expand)
        dw = state[f"_blocks.{b.index}._depthwise_conv.weight"]
        assert dw.shape[-1] == b.kernel
    assert [b.stride for b in blocks].count(2) == 4  # stride 32 with the stem


def test_every_lite_backbone_taps_the_ends_of_stages_3_and_5() -> None:
    """Stride 8 and 16, 40 and 112 channels (Lite2 48 and 120), each tap the last block of
    its stage."""
    for name, spec in BACKBONES.items():
        if spec is None:
            continue
        blocks = lite_blocks(spec.variant)
        assert len(spec.scales) == len(spec.taps)
        for tap in spec.taps:
            assert tap + 1 == len(blocks) or blocks[tap + 1].stage != blocks[tap].stage, name
        assert [blocks[t].stage for t in spec.taps] == [3, 5][: len(spec.taps)], name
    lite1 = LiteBackbone(lite_spec("lite1"))
    assert lite1.trunk.strides == (8, 16)
    assert lite1.channels == 152
    maps = lite1.dense_maps(np.full((112, 112, 3), 128, np.uint8)).maps
    assert [m.shape[1] for m in maps] == [40, 112]
    lite2 = LiteBackbone(lite_spec("lite2"))  # ~1.1x wider: 48 and 120 channels
    assert lite2.trunk.strides == (8, 16)
    maps = lite2.dense_maps(np.full((112, 112, 3), 128, np.uint8)).maps
    assert [m.shape[1] for m in maps] == [48, 120] and lite2.channels == 168


def test_an_unknown_variant_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="variant"):
        imagenet_lite_state("lite9")


def test_folded_batchnorm_equals_conv_then_batchnorm(state: dict[str, torch.Tensor]) -> None:
    x = torch.randn(2, 3, 48, 64)
    ref = F.conv2d(x, state["_conv_stem.weight"], stride=2, padding=1)
    ref = F.batch_norm(
        ref,
        state["_bn0.running_mean"],
        state["_bn0.running_var"],
        state["_bn0.weight"],
        state["_bn0.bias"],
        eps=BN_EPS,
    )
    trunk = LiteTrunk(state, (0,))
    torch.testing.assert_close(trunk.stem(x), ref, rtol=1e-4, atol=1e-4)


def test_classifier_output_is_a_peaked_distribution(state: dict[str, torch.Tensor]) -> None:
    """A smooth natural-like image gives a valid, not uniform, ImageNet posterior."""
    yy, xx = np.mgrid[0:224, 0:224]
    img = np.stack([128 + 100 * np.sin(xx / 9.0), 128 + 90 * np.cos(yy / 13.0), 90 + 0 * xx], -1)
    x = normalise(torch.from_numpy(img).permute(2, 0, 1)[None].float())
    with torch.no_grad():
        p = LiteClassifier(state)(x).softmax(-1)[0]
    assert p.shape == (1000,)
    assert float(p.max()) > 10 / 1000


def test_trunk_taps_strides_and_channels(lite: LiteBackbone) -> None:
    assert lite.trunk.strides == (8, 16)
    assert lite.trunk.channels == (40, 112)
    assert lite.channels == 152
    assert not list(lite.parameters())  # frozen: nothing for an optimiser to touch


@pytest.mark.parametrize("hw", [(240, 208), (100, 100), (336, 288), (208, 256)])
def test_frozen_trunk_gives_the_eager_maps_bit_for_bit(hw: tuple[int, int]) -> None:
    """dense_maps runs the trunk traced once and frozen: every region size, any order."""
    lite = LiteBackbone(lite_spec())
    lite.dense_maps(np.zeros((240, 208, 3), np.uint8))  # traced on another size
    image = np.random.default_rng(hw[0]).integers(0, 256, (*hw, 3), dtype=np.uint8)
    got = lite.dense_maps(image)
    with torch.no_grad():
        eager = lite.trunk(normalise(image_tensor(image)))
    for m, e, s in zip(got.maps, eager, lite.scales, strict=True):
        assert torch.equal(m, e * s)


def test_backbone_copies_and_pickles_after_tracing() -> None:
    lite = LiteBackbone(lite_spec("lite0-s3"))
    image = np.random.default_rng(0).integers(0, 256, (112, 112, 3), dtype=np.uint8)
    first = lite.dense_maps(image).maps[0]
    for other in (copy.deepcopy(lite), pickle.loads(pickle.dumps(lite))):
        assert torch.equal(other.dense_maps(image).maps[0], first)


@pytest.mark.parametrize(("shift", "tap"), [(8, 0), (16, 1)])
def test_cell_c_sits_on_pixel_stride_times_c(lite: LiteBackbone, shift: int, tap: int) -> None:
    """Shifting the image by one cell's stride shifts the map by one cell (interior)."""
    rng = np.random.default_rng(0)
    big = rng.integers(0, 256, (160, 224 + 32, 3), dtype=np.uint8)
    big = np.ascontiguousarray(np.repeat(np.repeat(big[::4, ::4], 4, 0), 4, 1)[:160, : 224 + 32])
    a = lite.dense_maps(big[:, :224]).maps[tap]
    b = lite.dense_maps(big[:, shift : 224 + shift]).maps[tap]
    inner = slice(6, -6)  # cells whose receptive field stays clear of the zero padding
    torch.testing.assert_close(
        a[..., inner, 1:][..., inner], b[..., inner, :-1][..., inner], rtol=1e-3, atol=1e-2
    )


def test_feature_maps_sample_each_map_at_its_own_stride() -> None:
    fine = torch.arange(8 * 8, dtype=torch.float32).view(1, 1, 8, 8)
    coarse = torch.arange(4 * 4, dtype=torch.float32).view(1, 1, 4, 4) * 100
    maps = FeatureMaps((fine, coarse), (8, 16), (0.0, 0.0))
    grid = np.zeros((1, 3, 3, 2))
    grid[..., 0], grid[..., 1] = 4.0, 2.0  # fine cell (col 4, row 2) = pixel (32, 16)
    out = maps.sample(grid)
    assert out.shape == (1, 2, 3, 3)
    assert float(out[0, 0, 0, 0]) == 2 * 8 + 4
    assert float(out[0, 1, 0, 0]) == (1 * 4 + 2) * 100  # coarse cell (col 2, row 1)
    torch.testing.assert_close(maps.half().float().sample(grid), out)


def test_sample_cells_matches_the_map_on_integer_cells() -> None:
    fmap = torch.randn(1, 5, 6, 7)
    grid = np.zeros((1, 3, 3, 2))
    grid[..., 0] = [[1, 2, 3]] * 3
    grid[..., 1] = [[2], [3], [4]]
    out = sample_cells(fmap, grid)
    torch.testing.assert_close(out[0], fmap[0, :, 2:5, 1:4])


def test_a_bfloat16_tail_keeps_the_first_map_and_approximates_the_second() -> None:
    """bf16_tail: the stride-8 map is the float32 trunk's, bit for bit; the stride-16 map
    (stages 4-5 in bfloat16) is float32 and within a few percent of it."""
    image = np.random.default_rng(0).integers(0, 256, (208, 240, 3), dtype=np.uint8)
    backbone = LiteBackbone(lite_spec())
    exact, tail = backbone.dense_maps(image), backbone.dense_maps(image, bf16_tail=True)
    assert torch.equal(tail.maps[0], exact.maps[0])
    assert tail.maps[1].dtype == torch.float32 and tail.maps[1].shape == exact.maps[1].shape
    rel = float((tail.maps[1] - exact.maps[1]).norm() / exact.maps[1].norm())
    assert 0.0 < rel < 0.05
    one = LiteBackbone(lite_spec("lite0-s3"))  # one tap: no tail, the float32 map
    assert torch.equal(one.dense_maps(image, bf16_tail=True).maps[0], one.dense_maps(image).maps[0])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_sample_cells_normalises_the_grid_as_torch_does(dtype) -> None:
    """The grid is normalised in numpy: the same samples, bit for bit, as torch's ops on it."""
    rng = np.random.default_rng(0)
    fmap = torch.randn(1, 7, 13, 17, dtype=dtype)
    grid = rng.uniform(-2.0, 18.0, (40, 3, 3, 2))
    g = torch.as_tensor(grid, dtype=dtype)
    norm = torch.empty_like(g)
    norm[..., 0] = g[..., 0] * (2.0 / 16) - 1.0
    norm[..., 1] = g[..., 1] * (2.0 / 12) - 1.0
    flat = norm.permute(1, 0, 2, 3).reshape(1, 3, 40 * 3, 2)
    expected = F.grid_sample(fmap, flat, mode="bilinear", padding_mode="border", align_corners=True)
    expected = expected.view(7, 3, 40, 3).permute(2, 0, 1, 3)
    assert torch.equal(sample_cells(fmap, grid), expected)


def test_lite_regions_grow_in_aligned_steps() -> None:
    ref = np.array([200.0, 150.0, 60.0, 80.0])
    region = region_around(ref, None, 6, 427, geometry=LITE_GEOMETRY)
    assert region.width % 16 == 0 and region.height % 16 == 0
    assert region.cells == (region.width // 8, region.height // 8)
    assert region.covers(ref[None])[0]
    fine = region_around(ref, None, 6, 2000, geometry=LITE_GEOMETRY, scale=2.0)
    assert fine.frame_per_px_x == pytest.approx(region.frame_per_px_x / 2)


def test_lite_network_checkpoint_names_its_backbone(tmp_path: Path) -> None:
    net = TIMRNet(ModelConfig(backbone="lite0"))
    assert net.conv4.in_features == 152 * 9
    assert not any(k.startswith("backbone.") for k in net.state_dict())  # trunk not stored
    path = save_checkpoint(tmp_path / "lite.pt", net, half=True)
    ckpt = load_checkpoint(path)
    assert ckpt.config.backbone == "lite0"
    built = build_network(ckpt, "st")
    assert isinstance(built.backbone, LiteBackbone)
    feats = torch.rand(2, 152, 3, 3)
    trans, conf = built.eval()(feats)
    assert trans.shape == (2, 1, 11) and conf.shape == (2, 2)


def test_old_checkpoints_without_a_backbone_load_as_vggm(tmp_path: Path) -> None:
    net = TIMRNet(ModelConfig())
    path = save_checkpoint(tmp_path / "old.pt", net)
    payload = torch.load(path, weights_only=True)
    del payload["model_config"]["backbone"]
    torch.save(payload, path)
    assert load_checkpoint(path).config.backbone == "vggm"


def test_unknown_backbone_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown backbone"):
        ModelConfig(backbone="resnet")


def test_random_weights_take_a_backbone_and_checkpoints_refuse_another(tmp_path: Path) -> None:
    net, ckpt = load_network("random", "mt", "lite0-s3")
    assert ckpt.config.backbone == "lite0-s3" and net.conv4.in_features == 40 * 9
    path = save_checkpoint(tmp_path / "v.pt", TIMRNet(ModelConfig()))
    with pytest.raises(ValueError, match="uses backbone 'vggm'"):
        load_network(path, "mt", "lite0")
    assert dataclasses.asdict(random_checkpoint(backbone="lite0").config)["backbone"] == "lite0"


def test_random_weight_names_pick_their_trunk() -> None:
    from tracker_core.models import RANDOM_WEIGHTS, random_backbone

    assert random_backbone("random") == SHIPPED_BACKBONE
    assert random_backbone("random-vggm") == "vggm"
    assert random_backbone("model.pt") is None and random_backbone(None) is None
    assert set(RANDOM_WEIGHTS) == {
        "random",
        "random-vggm",
        "random-lite0",
        "random-lite0-s3",
        "random-lite1",
        "random-lite2",
    }
    _, ckpt = load_network("random-vggm", "st")
    assert ckpt.config.backbone == "vggm" and ckpt.meta["kind"] == "random-backbone"
    with pytest.raises(ValueError, match="disagree"):
        load_network("random-vggm", "mt", "lite0")


def test_fine_tuned_blocks_go_in_the_state_and_get_their_own_trace() -> None:
    """tuned_blocks: only the trunk's last blocks are stored; a trunk with other weights in
    them is traced apart (the package weights' trace is never reused for it), and weights
    loaded after a first frame are the ones the next frame runs on."""
    image = np.random.default_rng(1).integers(0, 256, (224, 224, 3), dtype=np.uint8)
    base = LiteBackbone(lite_spec()).dense_maps(image)
    tuned = LiteBackbone(lite_spec(), tuned_blocks=3)
    assert {k.split(".")[2] for k in tuned.state_dict()} == {"8", "9", "10"}  # stage 5
    same = tuned.dense_maps(image)  # ImageNet weights in the tuned blocks: the same maps
    assert torch.equal(same.maps[1], base.maps[1])
    state = {
        k: v * 1.05 if k.endswith("project.weight") else v for k, v in tuned.state_dict().items()
    }
    tuned.load_state_dict(state)
    got = tuned.dense_maps(image)
    assert torch.equal(got.maps[0], base.maps[0])  # before the tail: untouched
    assert not torch.allclose(got.maps[1], base.maps[1], rtol=1e-3, atol=1e-3)
    # the eager tail (what training runs on cached inputs) is the traced trunk's map
    first, tail_input = tuned.tail_inputs(image)
    eager = tuned.run_tail(first, tail_input)
    assert eager.strides == got.strides
    torch.testing.assert_close(eager.maps[0], got.maps[0])
    torch.testing.assert_close(eager.maps[1], got.maps[1])
    # a fresh ImageNet trunk still gets the package weights' maps
    assert torch.equal(LiteBackbone(lite_spec(), 3).dense_maps(image).maps[1], base.maps[1])
    tail = tuned.dense_maps(image, bf16_tail=True)  # the bfloat16 tail of the tuned weights
    rel = float((tail.maps[1] - got.maps[1]).norm() / got.maps[1].norm())
    assert 0.0 < rel < 0.05


def test_a_trainable_tail_has_gradients_under_its_state_names() -> None:
    tuned = LiteBackbone(lite_spec(), tuned_blocks=1)
    names = list(tuned.state_dict())
    params = tuned.make_tail_trainable()
    assert len(params) == 6 and list(tuned.state_dict()) == names  # expand/dw/project w, b
    image = np.random.default_rng(2).integers(0, 256, (112, 112, 3), dtype=np.uint8)
    first, tail_input = tuned.tail_inputs(image)
    maps = tuned.run_tail(first, tail_input)
    maps.maps[1].sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in params)


def test_tuned_blocks_are_checked() -> None:
    with pytest.raises(ValueError, match="0..6"):
        LiteBackbone(lite_spec(), tuned_blocks=7)
    with pytest.raises(ValueError, match="0..0"):
        LiteBackbone(lite_spec("lite0-s3"), tuned_blocks=1)
    with pytest.raises(ValueError, match="only a Lite trunk"):
        ModelConfig(backbone="vggm", tuned_blocks=1)


def test_both_shipped_models_run_the_shipped_trunk() -> None:
    """``--weights random`` means "the shipped trunk, untrained heads": both shipped models
    (MT and ST) are on that trunk, with its stage 5 fine-tuned."""
    for path in SHIPPED_WEIGHTS.values():
        config = load_checkpoint(path).config
        assert config.backbone == SHIPPED_BACKBONE
        assert config.tuned_blocks == 4  # lite1's stage 5
