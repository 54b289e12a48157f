"""A model as an ordered list of units, split into tail and head (thesis 5.3.2, Fig. 5.3).

Every unit maps a *carry* -- a tuple of tensors -- to the next carry. A plain layer takes and
gives ``(x,)``. A residual block is cut into several units so that the network can be split
*inside* it, as in Fig. 5.3: the first unit returns ``(h, x)`` (main-track activation and
the still pending skip input), the last adds the shortcut and returns ``(y,)``. Caching the
carry at a cut therefore caches the skip inputs too.

Units of kind ``"conv"`` are scored and may be dropped; ``"dense"`` units never are. Conv
units must all come before the dense ones. The thesis's ``L0`` ("number of dense layers
+ 1") is :attr:`BlockModel.dense_floor` by default: dropping stops when the head holds
only the last conv unit and the dense units.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Literal, cast

import torch
from torch import nn

Carry = tuple[torch.Tensor, ...]
UnitKind = Literal["conv", "dense"]


class Unit(nn.Module):
    """One droppable step: ``forward(*carry) -> carry``."""

    kind: UnitKind = "conv"

    def scored_weights(self) -> list[torch.Tensor]:
        """The weights eq. 5.2 is computed over: every conv kernel of the unit."""
        return [m.weight for m in self.modules() if isinstance(m, nn.Conv2d)]

    def forward(self, *carry: torch.Tensor) -> Carry:  # pragma: no cover - abstract
        raise NotImplementedError


class Lambda(Unit):
    """A unit wrapping a module that maps ``x -> y`` (the common case)."""

    def __init__(self, body: nn.Module, kind: UnitKind = "conv") -> None:
        super().__init__()
        self.body = body
        self.kind = kind

    def forward(self, *carry: torch.Tensor) -> Carry:
        (x,) = carry
        return (self.body(x),)


class BlockModel(nn.Module):
    """The full model: named units applied in order; ``forward(x)`` gives the logits."""

    def __init__(self, units: Sequence[tuple[str, Unit]]) -> None:
        super().__init__()
        self.names = [n for n, _ in units]
        self.units = nn.ModuleList(u for _, u in units)
        self.kinds: list[UnitKind] = [u.kind for _, u in units]
        kinds = self.kinds
        if "dense" in kinds and "conv" in kinds[kinds.index("dense") :]:
            raise ValueError("conv units must all come before the dense units")
        if kinds.count("conv") == 0:
            raise ValueError("a BlockModel needs at least one conv unit")

    def __len__(self) -> int:
        return len(self.units)

    @property
    def n_conv(self) -> int:
        return self.kinds.count("conv")

    def unit(self, index: int) -> Unit:
        return cast(Unit, self.units[index])

    @property
    def dense_floor(self) -> int:
        """``L0`` of Algorithm 2: the dense units plus the last conv unit."""
        return len(self.units) - self.n_conv + 1

    def run(self, carry: Carry, start: int = 0, stop: int | None = None) -> Carry:
        """Units ``start:stop`` applied to ``carry``."""
        for unit in self.units[start:stop]:
            carry = unit(*carry)
        return carry

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.run((x,))[0]


@dataclass(frozen=True, slots=True)
class Split:
    """Tail ``units[:cut]`` (dropped / frozen) and head ``units[cut:]`` (trained)."""

    model: BlockModel
    cut: int = 0

    def __post_init__(self) -> None:
        if not 0 <= self.cut < self.model.n_conv:
            raise ValueError(f"cut {self.cut} must keep at least the last conv unit")

    def tail(self, carry: Carry) -> Carry:
        return self.model.run(carry, 0, self.cut)

    def head(self, carry: Carry) -> Carry:
        return self.model.run(carry, self.cut)

    @property
    def head_names(self) -> list[str]:
        return self.model.names[self.cut :]

    def head_parameters(self) -> list[nn.Parameter]:
        return [p for u in self.model.units[self.cut :] for p in u.parameters()]

    def tail_parameters(self) -> list[nn.Parameter]:
        return [p for u in self.model.units[: self.cut] for p in u.parameters()]


def set_tail_trainable(split: Split) -> None:
    """Tail weights stop learning and its batch norms use running statistics (eval mode).

    Applied identically by ``freeze`` and ``drop``, so that with the same schedule the two
    compute the same function; the head stays as the caller left it (train mode).
    """
    for p in split.tail_parameters():
        p.requires_grad_(False)
    for p in split.head_parameters():
        p.requires_grad_(True)
    for unit in split.model.units[: split.cut]:
        unit.eval()


@contextmanager
def evaluating(model: nn.Module) -> Iterator[None]:
    """``model`` in eval mode without autograd; every module's own mode restored after."""
    modes = [(m, m.training) for m in model.modules()]
    model.eval()
    try:
        with torch.no_grad():
            yield
    finally:
        for m, mode in modes:
            m.training = mode


def count_parameters(units: Iterable[nn.Module]) -> int:
    return sum(p.numel() for u in units for p in u.parameters())


def forward_macs(model: BlockModel, carry: Carry, start: int = 0) -> int:
    """Multiply-accumulates of one forward pass of units ``start:`` per sample.

    Counts conv and linear layers only (batch norm, activations and pooling are a few
    percent at most), from the shapes seen in one pass with hooks; ``carry`` is one sample's
    input to unit ``start``.
    """
    total = 0

    def hook(module: nn.Module, args: tuple[torch.Tensor, ...], out: torch.Tensor) -> None:
        nonlocal total
        if isinstance(module, nn.Conv2d):
            k = module.kernel_size[0] * module.kernel_size[1]
            total += out.numel() // out.shape[0] * (module.in_channels // module.groups) * k
        elif isinstance(module, nn.Linear):
            total += out.numel() // out.shape[0] * module.in_features

    handles = [
        m.register_forward_hook(hook)
        for u in model.units[start:]
        for m in u.modules()
        if isinstance(m, nn.Conv2d | nn.Linear)
    ]
    try:
        with evaluating(model):
            model.run(carry, start)
    finally:
        for h in handles:
            h.remove()
    return total
