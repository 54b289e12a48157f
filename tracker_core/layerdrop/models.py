"""The benchmark models as :class:`BlockModel` unit lists (our code; no torchvision).

VGG-11/16 with batch norm and ResNet-18/50 follow the published layer tables; for a shared
2-core CPU every channel count is scaled by ``width`` (default 1/8: VGG 8..64 channels,
ResNet stages 8..64 wide) and inputs are 32x32 (MNIST's 28x28 padded), so the stems are the
CIFAR variants (ResNet: one 3x3 conv, no max-pool) and VGG's classifier is
``C -> 4C -> classes`` instead of 4096-wide. The thesis does not say how dense its VGG
classifier was on 28-32 pixel inputs; this keeps the conv stack dominant, as it is there.

``timr`` is the tracker's own network (tracker_core.network): conv1-conv3 of VGG-M,
conv4 (a 3x3 conv over the 3x3 map, kept as a ``Linear`` there), fc5, plus a 2-way
target/background head, on 107x107 patches. Its conv4 counts as a conv unit (that is what
it is), so conv1-conv3 are the droppable units and ``L0`` = 3 (fc5, head, conv4).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from tracker_core.layerdrop.blocks import BlockModel, Carry, Lambda, Unit
from tracker_core.network import (
    FEATURE_SHAPE,
    ModelConfig,
    TIMRNet,
    max_pool_3x3,
)

VGG_LAYERS: dict[str, list[int | str]] = {
    "vgg11": [64, "M", 128, "M", 256, 256, "M", 512, 512, "M", 512, 512, "M"],
    "vgg16": [64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M",
              512, 512, 512, "M"],
}  # fmt: skip
RESNET_LAYERS: dict[str, tuple[str, tuple[int, int, int, int]]] = {
    "resnet18": ("basic", (2, 2, 2, 2)),
    "resnet50": ("bottleneck", (3, 4, 6, 3)),
}
MODELS = ("vgg11", "vgg16", "resnet18", "resnet50", "timr")


@dataclass(frozen=True, slots=True)
class ModelSpec:
    """What a builder needs besides the architecture name."""

    in_channels: int = 1
    num_classes: int = 10
    image_size: int = 32
    width: float = 0.125  # channel multiplier against the published widths


def _ch(c: int, width: float) -> int:
    return max(4, round(c * width))


def conv_bn(cin: int, cout: int, stride: int = 1, k: int = 3) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, k, stride=stride, padding=k // 2, bias=False), nn.BatchNorm2d(cout)
    )


# ---------------------------------------------------------------------------------- VGG


def build_vgg(name: str, spec: ModelSpec) -> BlockModel:
    """VGG-BN: one unit per conv+BN+ReLU (with the max-pool that follows it, if any)."""
    layers = VGG_LAYERS[name]
    units: list[tuple[str, Unit]] = []
    cin, size = spec.in_channels, spec.image_size
    for i, item in enumerate(layers):
        if item == "M":
            continue
        cout = _ch(int(item), spec.width)
        body: list[nn.Module] = [*conv_bn(cin, cout), nn.ReLU(inplace=True)]
        if i + 1 < len(layers) and layers[i + 1] == "M":
            body.append(nn.MaxPool2d(2))
            size //= 2
        units.append((f"conv{len(units) + 1}", Lambda(nn.Sequential(*body))))
        cin = cout
    flat = cin * size * size
    hidden = 4 * cin
    units.append(
        ("fc1", Lambda(nn.Sequential(nn.Flatten(), nn.Linear(flat, hidden), nn.ReLU()), "dense"))
    )
    units.append(("fc2", Lambda(nn.Linear(hidden, spec.num_classes), "dense")))
    return BlockModel(units)


# ------------------------------------------------------------------------------- ResNet


class ResidualEntry(Unit):
    """First unit of a residual block: ``(x,) -> (relu(bn(conv(x))), x)``; keeps the skip."""

    def __init__(self, cin: int, cout: int, stride: int, k: int) -> None:
        super().__init__()
        self.conv = conv_bn(cin, cout, stride, k)

    def forward(self, *carry: torch.Tensor) -> Carry:
        (x,) = carry
        return (F.relu(self.conv(x)), x)


class ResidualMiddle(Unit):
    """A bottleneck's 3x3 conv: ``(h, skip) -> (relu(bn(conv(h))), skip)``."""

    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__()
        self.conv = conv_bn(cin, cout, stride)

    def forward(self, *carry: torch.Tensor) -> Carry:
        h, skip = carry
        return (F.relu(self.conv(h)), skip)


class ResidualExit(Unit):
    """Last unit: ``(h, skip) -> (relu(bn(conv(h)) + shortcut(skip)),)``.

    The projection shortcut (1x1 conv + BN when shape changes) is on the skip path of
    Fig. 5.3 and belongs to this unit, so it is scored and dropped together with it.
    """

    def __init__(self, cin: int, cout: int, skip_in: int, stride: int, k: int) -> None:
        super().__init__()
        self.conv = conv_bn(cin, cout, 1, k)
        self.shortcut: nn.Module = (
            conv_bn(skip_in, cout, stride, 1) if stride != 1 or skip_in != cout else nn.Identity()
        )

    def forward(self, *carry: torch.Tensor) -> Carry:
        h, skip = carry
        return (F.relu(self.conv(h) + self.shortcut(skip)),)


def _basic_block(cin: int, cout: int, stride: int) -> list[Unit]:
    return [ResidualEntry(cin, cout, stride, 3), ResidualExit(cout, cout, cin, stride, 3)]


def _bottleneck(cin: int, width: int, stride: int) -> list[Unit]:
    # torchvision-style ResNet-50 v1.5: the stride sits on the 3x3 conv.
    cout = 4 * width
    return [
        ResidualEntry(cin, width, 1, 1),
        ResidualMiddle(width, width, stride),
        ResidualExit(width, cout, cin, stride, 1),
    ]


class Classifier(Unit):
    """Global average pool + linear: ResNet's only dense layer."""

    kind = "dense"

    def __init__(self, cin: int, num_classes: int) -> None:
        super().__init__()
        self.fc = nn.Linear(cin, num_classes)

    def forward(self, *carry: torch.Tensor) -> Carry:
        (x,) = carry
        return (self.fc(x.mean(dim=(2, 3))),)


def build_resnet(name: str, spec: ModelSpec) -> BlockModel:
    kind, counts = RESNET_LAYERS[name]
    stem = _ch(64, spec.width)
    units: list[tuple[str, Unit]] = [
        ("stem", Lambda(nn.Sequential(*conv_bn(spec.in_channels, stem), nn.ReLU())))
    ]
    cin = stem
    for stage, n_blocks in enumerate(counts, start=1):
        width = _ch(64 * 2 ** (stage - 1), spec.width)
        for b in range(n_blocks):
            stride = 2 if stage > 1 and b == 0 else 1
            parts = (
                _basic_block(cin, width, stride)
                if kind == "basic"
                else _bottleneck(cin, width, stride)
            )
            for j, unit in enumerate(parts, start=1):
                units.append((f"layer{stage}.{b}.conv{j}", unit))
            cin = width if kind == "basic" else 4 * width
    units.append(("fc", Classifier(cin, spec.num_classes)))
    return BlockModel(units)


# --------------------------------------------------------------------------------- TIMR


class TIMRConv(Unit):
    """conv1 / conv2 of the TIMR backbone: conv, ReLU, LRN, 3x3/2 max-pool.

    LRN is PyTorch's own ``F.local_response_norm`` (what ``network.local_response_norm``
    reproduces faster for tracking): training needs its backward, and the tracker's fast
    version is free to work in place for inference.
    """

    def __init__(self, config: ModelConfig, conv: nn.Conv2d) -> None:
        super().__init__()
        self.conv = conv
        self.config = config

    def forward(self, *carry: torch.Tensor) -> Carry:
        (x,) = carry
        c = self.config
        y = F.local_response_norm(
            F.relu(self.conv(x)), c.lrn_size, c.lrn_alpha, c.lrn_beta, c.lrn_k
        )
        return (max_pool_3x3(y, 2),)


class TIMRConv4(Unit):
    """conv4: the 512x3x3 conv over the 3x3 conv3 map (a Linear in TIMRNet), ReLU."""

    def __init__(self, linear: nn.Linear) -> None:
        super().__init__()
        self.conv4 = linear

    def scored_weights(self) -> list[torch.Tensor]:
        return [self.conv4.weight]

    def forward(self, *carry: torch.Tensor) -> Carry:
        (x,) = carry
        return (F.relu(self.conv4(x.flatten(1))),)


def build_timr(spec: ModelSpec) -> BlockModel:
    """TIMRNet's conv1-conv3, conv4, fc5 (with MDNet's dropout) and a 2-way patch head."""
    if spec.image_size != 107 or spec.in_channels != 3:
        raise ValueError("the TIMR backbone takes 3x107x107 patches (use --data patches)")
    net = TIMRNet(ModelConfig())
    bb = net.vgg_backbone
    p = net.config.dropout
    units: list[tuple[str, Unit]] = [
        ("conv1", TIMRConv(net.config, bb.conv1)),
        ("conv2", TIMRConv(net.config, bb.conv2)),
        ("conv3", Lambda(nn.Sequential(bb.conv3, nn.ReLU()))),
        ("conv4", TIMRConv4(net.conv4)),
        ("fc5", Lambda(nn.Sequential(nn.Dropout(p), net.fc5, nn.ReLU()), "dense")),
        ("cls", Lambda(nn.Sequential(nn.Dropout(p), nn.Linear(net.fc5.out_features, 2)), "dense")),
    ]
    assert net.conv4.in_features == FEATURE_SHAPE[0] * FEATURE_SHAPE[1] * FEATURE_SHAPE[2]
    return BlockModel(units)


BUILDERS: dict[str, Callable[[ModelSpec], BlockModel]] = {
    "vgg11": lambda s: build_vgg("vgg11", s),
    "vgg16": lambda s: build_vgg("vgg16", s),
    "resnet18": lambda s: build_resnet("resnet18", s),
    "resnet50": lambda s: build_resnet("resnet50", s),
    "timr": build_timr,
}


def build_model(name: str, spec: ModelSpec, seed: int) -> BlockModel:
    """A freshly initialised model; the same ``seed`` gives the same weights."""
    if name not in BUILDERS:
        raise ValueError(f"unknown model {name!r} (known: {', '.join(MODELS)})")
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        return BUILDERS[name](spec)
