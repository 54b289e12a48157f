"""The TIMR network (thesis 3.5.2, SPEC section 1) and its checkpoint format.

    crop 3x107x107
    conv1 96x7x7/2, ReLU, LRN, maxpool 3/2     -> 96x25x25
    conv2 256x5x5/2, ReLU, LRN, maxpool 3/2    -> 256x5x5
    conv3 512x3x3, ReLU                         -> 512x3x3   (the cached "features")
    conv4 512x3x3 over the 3x3 map, ReLU        -> 512       (MDNet's fc4)
    dropout, fc5 512, ReLU                      -> 512
    dropout, fc6-fc8: one softmax per group     -> 3x3       (Transformation-Net, MT)
             or one 11-way softmax              -> 1x11      (ST)
             fc9: 2-way softmax                 -> 2         (Confidence-Net)

``Backbone.dense`` runs the same conv1-conv3 weights over a whole search region with
pool2's stride removed and conv3 dilated by 2 (the "a trous" trick), which gives the
crop network's conv3 cells for every 8-pixel offset at once; see tracker_core.patches.

Multi-domain offline training keeps one head set (fc6-fc9) per training sequence:
``ModelConfig.n_domains``. Online tracking uses domain 0 with freshly initialised heads.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from tracker_core.actions import GROUPS, Mode, STAction
from tracker_core.backbones import (
    BACKBONES,
    FeatureMaps,
    LiteBackbone,
    check_backbone,
    image_tensor,
)
from tracker_core.patches import CELL_OFFSET, DENSE_STRIDE, VGG_M_GEOMETRY

CHECKPOINT_FORMAT = "timr-checkpoint"
CHECKPOINT_VERSION = 1
TRUNK_KEY = "backbone.trunk."  # state-dict prefix of a Lite trunk's (fine-tuned) blocks
FEATURE_SHAPE = (512, 3, 3)  # VGG-M's conv3 cells; other backbones: (channels, 3, 3)


@dataclass(frozen=True, slots=True)
class ModelConfig:
    mode: Mode = "mt"
    backbone: str = "vggm"  # tracker_core.backbones.BACKBONES; older checkpoints: VGG-M
    # the trunk's last blocks fine-tuned offline (their weights in the checkpoint; lite0)
    tuned_blocks: int = 0
    n_domains: int = 1
    fc_dim: int = 512
    dropout: float = 0.5  # MDNet's dropout before fc5 and the heads
    lrn_size: int = 5  # VGG-M / MDNet LRN
    lrn_alpha: float = 1e-4
    lrn_beta: float = 0.75
    lrn_k: float = 2.0

    @property
    def head_shape(self) -> tuple[int, int]:
        """(groups, actions per group) of the Transformation-Net."""
        return (len(GROUPS), 3) if self.mode == "mt" else (1, len(STAction))

    def __post_init__(self) -> None:
        check_backbone(self.backbone)
        if self.tuned_blocks and BACKBONES[self.backbone] is None:
            raise ValueError(f"only a Lite trunk can be fine-tuned, not {self.backbone!r}")


def local_response_norm(
    x: torch.Tensor, size: int, alpha: float, beta: float, k: float
) -> torch.Tensor:
    """Exactly ``nn.LocalResponseNorm`` (across channels), several times faster on CPU.

    PyTorch's CPU LRN was the slowest op of the conv stack here (NOTES-cpu), and of the
    rewrite ``pow`` alone cost 10x an element-wise pass: for VGG-M's beta = 0.75 the
    power is ``rsqrt(d) * sqrt(rsqrt(d))``. The window sum adds shifted channel slices of
    the squares in place (no padded copy), with ``alpha / size`` folded into the adds:
    ~10 element-wise passes instead of ~13 (conv1's LRN: 12.6 -> ~8 ms, one thread).
    """
    lo, hi = size // 2, (size - 1) // 2
    scale = alpha / size
    sq = x * x
    denom = torch.add(torch.tensor(k, dtype=x.dtype), sq, alpha=scale)  # k + scale * x_c^2
    for offset in range(1, max(lo, hi) + 1):
        if offset <= lo:  # channel c sums c - offset
            denom[:, offset:].add_(sq[:, :-offset], alpha=scale)
        if offset <= hi:  # ... and c + offset
            denom[:, :-offset].add_(sq[:, offset:], alpha=scale)
    if beta == 0.75:
        r = denom.rsqrt_()
        if x.requires_grad and torch.is_grad_enabled():  # autograd needs r unchanged
            return x * r * r.sqrt()
        out = x * r
        return out.mul_(r.sqrt_())
    return x * denom.pow_(-beta)


def max_pool_3x3(x: torch.Tensor, stride: int) -> torch.Tensor:
    """``F.max_pool2d(x, 3, stride)`` as separable strided maxima (~6x faster here on NCHW)."""
    h, w = x.shape[-2:]
    ho, wo = (h - 3) // stride + 1, (w - 3) // stride + 1
    span_w, span_h = stride * (wo - 1) + 1, stride * (ho - 1) + 1
    cols = torch.maximum(x[..., :, 0:span_w:stride], x[..., :, 1 : 1 + span_w : stride])
    cols = torch.maximum(cols, x[..., :, 2 : 2 + span_w : stride])
    rows = torch.maximum(cols[..., 0:span_h:stride, :], cols[..., 1 : 1 + span_h : stride, :])
    return torch.maximum(rows, cols[..., 2 : 2 + span_h : stride, :])


class Backbone(nn.Module):
    """conv1-conv3 of VGG-M; frozen during online tracking."""

    geometry = VGG_M_GEOMETRY
    channels = FEATURE_SHAPE[0]

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.conv1 = nn.Conv2d(3, 96, kernel_size=7, stride=2)
        self.conv2 = nn.Conv2d(96, 256, kernel_size=5, stride=2)
        self.conv3 = nn.Conv2d(256, 512, kernel_size=3)

    def _lrn(self, x: torch.Tensor) -> torch.Tensor:
        c = self.config
        return local_response_norm(x, c.lrn_size, c.lrn_alpha, c.lrn_beta, c.lrn_k)

    def forward(self, crops: torch.Tensor) -> torch.Tensor:
        """(N, 3, 107, 107) mean-subtracted crops -> (N, 512, 3, 3)."""
        x = max_pool_3x3(self._lrn(F.relu(self.conv1(crops))), 2)
        x = max_pool_3x3(self._lrn(F.relu(self.conv2(x))), 2)
        return F.relu(self.conv3(x))

    def dense(self, region: torch.Tensor) -> torch.Tensor:
        """(1, 3, 107+8b, 107+8a) region -> (1, 512, b+5, a+5) conv3 map at stride 8."""
        x = max_pool_3x3(self._lrn(F.relu(self.conv1(region))), 2)
        x = max_pool_3x3(self._lrn(F.relu(self.conv2(x))), 1)
        return F.relu(F.conv2d(x, self.conv3.weight, self.conv3.bias, dilation=2))

    @torch.no_grad()
    def dense_maps(self, image: np.ndarray, bf16_tail: bool = False) -> FeatureMaps:
        """An HxWx3 uint8 search region -> its conv3 map (tracker_core.backbones; one map:
        no tail to run in bfloat16)."""
        return FeatureMaps((self.dense(to_input(image)),), (DENSE_STRIDE,), (CELL_OFFSET,))


def make_backbone(config: ModelConfig) -> Backbone | LiteBackbone:
    spec = BACKBONES[config.backbone]
    return Backbone(config) if spec is None else LiteBackbone(spec, config.tuned_blocks)


@functools.cache
def onednn_linear_available() -> bool:
    """Whether this torch has oneDNN's fused linear (``torch.ops.mkldnn._linear_pointwise``)."""
    return torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_linear_pointwise")


def linear(layer: nn.Linear, x: torch.Tensor, onednn: bool = False) -> torch.Tensor:
    """``layer(x)``; with ``onednn``, a float32 batch of 4 rows or more outside autograd and
    autocast runs on oneDNN's GEMM instead of MKL's. The sums differ in the last bits. On
    this team's AMD machine (conv4, 1368 -> 512, one thread) oneDNN takes 0.09 / 0.11 /
    0.40 ms for 4 / 8 / 64 rows against MKL's 0.10 / 0.15 / 0.81, and MKL is as fast or
    faster on 1-2 rows."""
    if (
        onednn
        and len(x) >= 4
        and x.dtype == torch.float32
        and not torch.is_grad_enabled()
        and not torch.is_autocast_enabled("cpu")
        and onednn_linear_available()
    ):
        return torch.ops.mkldnn._linear_pointwise(x, layer.weight, layer.bias, "none", [], "")
    return layer(x)


class TIMRNet(nn.Module):
    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.backbone: Backbone | LiteBackbone = make_backbone(config)
        # = a Cx3x3 conv over the 3x3 cells
        self.conv4 = nn.Linear(self.backbone.channels * 9, config.fc_dim)
        self.fc5 = nn.Linear(config.fc_dim, config.fc_dim)
        groups, actions = config.head_shape
        # fc6-fc8 as one linear layer: its per-group blocks are independent softmaxes.
        self.transform_heads = nn.ModuleList(
            nn.Linear(config.fc_dim, groups * actions) for _ in range(config.n_domains)
        )
        self.confidence_heads = nn.ModuleList(
            nn.Linear(config.fc_dim, 2) for _ in range(config.n_domains)
        )
        # Dropout masks come from this generator, not torch's global one, so concurrent runs
        # in one process stay reproducible from their own seeds (TIMRTracker sets it).
        self.dropout_generator = torch.Generator().manual_seed(0)
        self.reset_heads(torch.Generator().manual_seed(0))

    def train(self, mode: bool = True) -> TIMRNet:
        """Train (dropout on) or eval mode for conv4-fc9. The backbone has no layer that
        depends on it (LRN, pooling, folded BatchNorm) and is not walked: the walk over the
        trunk's ~40 modules took ~0.5 ms a frame on the update thread, which toggles the
        mode around every hard-negative scoring."""
        self.training = mode
        for module in self.children():
            if module is not self.backbone:
                module.train(mode)
        return self

    @property
    def vgg_backbone(self) -> Backbone:
        """The VGG-M conv1-conv3 (random init, calibration, MatConvNet import work on it)."""
        if not isinstance(self.backbone, Backbone):
            raise ValueError(f"backbone {self.config.backbone!r} is not VGG-M")
        return self.backbone

    def reset_heads(self, generator: torch.Generator | None = None) -> None:
        """Fresh fc6-fc9 (Algorithm 1, line 1): MDNet's N(0, 0.01) weights, zero bias."""
        with torch.no_grad():
            for head in [*self.transform_heads, *self.confidence_heads]:
                head.weight.normal_(0.0, 0.01, generator=generator)
                head.bias.zero_()

    def embed(self, features: torch.Tensor, onednn: bool = False) -> torch.Tensor:
        """(N, C, 3, 3) cell features -> (N, fc_dim) fc5 activations (``onednn``: see
        ``linear``)."""
        x = F.relu(linear(self.conv4, features.flatten(1), onednn))
        return F.relu(linear(self.fc5, self.dropout(x), onednn))

    def dropout(self, x: torch.Tensor) -> torch.Tensor:
        p = self.config.dropout
        if not self.training or p == 0.0:
            return x
        # a uniform draw compared to p: ~3x cheaper here than ``bernoulli_`` (~1 ms a frame)
        keep = torch.rand(x.shape, generator=self.dropout_generator) >= p
        return x * keep * (1.0 / (1.0 - p))

    def heads(
        self, embedding: torch.Tensor, domain: int = 0, onednn: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (transformation logits (N, groups, actions), confidence logits (N, 2))."""
        x = self.dropout(embedding)
        groups, actions = self.config.head_shape
        trans_head = cast(nn.Linear, self.transform_heads[domain])
        conf_head = cast(nn.Linear, self.confidence_heads[domain])
        trans = linear(trans_head, x, onednn).view(-1, groups, actions)
        return trans, linear(conf_head, x, onednn)

    def forward(
        self, features: torch.Tensor, domain: int = 0, onednn: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor]:
        return self.heads(self.embed(features, onednn), domain, onednn)

    def online_parameters(self) -> list[nn.Parameter]:
        """conv4-fc9: what online adaptation trains (conv1-conv3 stay fixed)."""
        frozen = {id(p) for p in self.backbone.parameters()}
        return [p for p in self.parameters() if id(p) not in frozen]


def to_input(images: np.ndarray) -> torch.Tensor:
    """(N, H, W, 3) or (H, W, 3) uint8 -> (N, 3, H, W) float32, mean-subtracted (MDNet)."""
    arr = np.asarray(images)
    if arr.ndim == 3:
        arr = arr[None]
    return image_tensor(arr) - 128.0


@torch.no_grad()
def calibrate_backbone(backbone: Backbone, crops: torch.Tensor) -> list[float]:
    """Rescale each conv so its output has unit std on ``crops`` (random-backbone init).

    A Kaiming-initialised VGG-M stack passes very different feature scales through
    LRN and into conv4; unit-variance layers make online learning rates behave the same
    for a random and a trained backbone (NOTES-cpu). Returns the applied factors.
    """
    factors = []
    layers = [backbone.conv1, backbone.conv2, backbone.conv3]
    for i, layer in enumerate(layers):
        x = crops
        for j, prev in enumerate(layers[: i + 1]):
            x = prev(x)
            if j < i:
                x = max_pool_3x3(backbone._lrn(F.relu(x)), 2)
        std = float(x.std())
        factor = 1.0 / max(std, 1e-8)
        layer.weight.mul_(factor)
        if layer.bias is not None:
            layer.bias.mul_(factor)
        factors.append(factor)
    return factors


def random_backbone_init(net: TIMRNet, seed: int) -> None:
    """Seeded Kaiming init of every layer (heads get reset_heads' init)."""
    gen = torch.Generator().manual_seed(seed)
    for module in net.modules():
        if isinstance(module, nn.Conv2d | nn.Linear):
            fan_in = module.weight[0].numel()
            with torch.no_grad():
                module.weight.copy_(
                    torch.randn(module.weight.shape, generator=gen) * (2.0 / fan_in) ** 0.5
                )
                if module.bias is not None:
                    module.bias.zero_()
    net.reset_heads(gen)


@dataclass(frozen=True, slots=True)
class Checkpoint:
    config: ModelConfig
    state_dict: dict[str, torch.Tensor]
    meta: dict[str, Any] = field(default_factory=dict)


def save_checkpoint(
    path: Path | str, net: TIMRNet, meta: dict[str, Any] | None = None, half: bool = False
) -> Path:
    """Weights + model config + free-form metadata (training command, seed, code version).

    ``half``: fp16 weights, but for fine-tuned trunk blocks, which stay float32 (fp16
    would round ImageNet's weights as well as the fine-tuning's small changes to them)."""
    from tracker_core import __version__

    state = {
        k: (
            v.half() if half and v.is_floating_point() and not k.startswith(TRUNK_KEY) else v
        ).clone()
        for k, v in net.state_dict().items()
    }
    payload = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "code_version": __version__,
        "model_config": dataclasses.asdict(net.config),
        "state_dict": state,
        "meta": dict(meta or {}),
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)
    return path


def load_checkpoint(path: Path | str) -> Checkpoint:
    try:
        payload = torch.load(Path(path), map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for truncated/garbage files
        raise ValueError(f"{path}: not a readable TIMR checkpoint ({exc})") from exc
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not a TIMR checkpoint")
    if payload.get("version") != CHECKPOINT_VERSION:
        raise ValueError(f"{path}: checkpoint version {payload.get('version')} is not supported")
    config = ModelConfig(**payload["model_config"])
    state = {k: v.float() if v.is_floating_point() else v for k, v in payload["state_dict"].items()}
    return Checkpoint(config=config, state_dict=state, meta=payload.get("meta", {}))


def build_network(checkpoint: Checkpoint, mode: Mode | None = None) -> TIMRNet:
    """A network from a checkpoint, with one fresh head set for online tracking.

    Only the shared layers (conv1-fc5) are taken from the checkpoint: online tracking
    starts every sequence with new fc6-fc9 (Algorithm 1), in the requested ``mode``.
    """
    config = dataclasses.replace(
        checkpoint.config, n_domains=1, mode=mode or checkpoint.config.mode
    )
    net = TIMRNet(config)
    shared = {
        k: v
        for k, v in checkpoint.state_dict.items()
        if not k.endswith("_heads") and not k.startswith(("transform_heads.", "confidence_heads."))
    }
    missing, _ = net.load_state_dict(shared, strict=False)
    not_heads = [k for k in missing if not k.startswith(("transform_heads.", "confidence_heads."))]
    if not_heads:
        raise ValueError(f"checkpoint lacks shared layers: {not_heads}")
    return net
