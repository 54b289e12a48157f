"""Short- and long-term sample memories of the online tracker (thesis 3.5.3).

Samples are stored as their conv3 features (conv1-conv3 never train online, so the
features of a stored box never change); updates then only run conv4-fc9. Features are
kept in float16 to halve the footprint; the long memory keeps a random subset of each
frame's samples once the frame has left the short memory, which bounds it at roughly
``long_frames * keep`` samples instead of every sample of 1000 frames.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
import torch


@dataclass(frozen=True, slots=True)
class FrameSamples:
    """Samples drawn on one frame, as conv3 features."""

    index: int
    transform_features: torch.Tensor  # (n, 512, 3, 3) float16
    transform_labels: torch.Tensor  # (n, groups) int64
    positives: torch.Tensor  # (p, 512, 3, 3) float16
    negatives: torch.Tensor  # (q, 512, 3, 3) float16

    def subsample(self, rng: np.random.Generator, fraction: float) -> FrameSamples:
        def pick(n: int) -> torch.Tensor:
            k = max(1, round(n * fraction)) if n else 0
            return torch.from_numpy(np.sort(rng.permutation(n)[:k]))

        t, p, q = (pick(len(x)) for x in (self.transform_features, self.positives, self.negatives))
        return FrameSamples(
            self.index,
            self.transform_features[t],
            self.transform_labels[t],
            self.positives[p],
            self.negatives[q],
        )


@dataclass(frozen=True, slots=True)
class SampleSet:
    """Memory contents concatenated for an update (fp16 from the memories, fp32 on the
    first frame; batches are converted to float32 row by row as they are drawn)."""

    transform_features: torch.Tensor
    transform_labels: torch.Tensor
    positives: torch.Tensor
    negatives: torch.Tensor
    frames: int


class Memory:
    """The frames of the last ``max_frames`` frames of the sequence (in tracking order:
    a backward pass's indices go down)."""

    def __init__(self, max_frames: int) -> None:
        self.max_frames = max_frames
        self._frames: deque[FrameSamples] = deque()

    def __len__(self) -> int:
        return len(self._frames)

    def push(self, samples: FrameSamples) -> list[FrameSamples]:
        """Add a frame; return the frames that fell out of the window, oldest first (several
        after a gap: failed frames store no samples)."""
        self._frames.append(samples)
        dropped = []
        while self._frames and abs(samples.index - self._frames[0].index) >= self.max_frames:
            dropped.append(self._frames.popleft())
        return dropped

    def replace_frame(self, index: int, samples: FrameSamples) -> None:
        for i, f in enumerate(self._frames):
            if f.index == index:
                self._frames[i] = samples
                return

    def frames(self) -> tuple[FrameSamples, ...]:
        """The frames held now (immutable: an update on another thread may read them)."""
        return tuple(self._frames)

    def collect(self) -> SampleSet:
        return collect(self.frames())


def sample_counts(frames: tuple[FrameSamples, ...]) -> tuple[int, int, int]:
    """(transformation samples, positives, negatives) that ``collect(frames)`` holds."""
    return (
        sum(len(f.transform_features) for f in frames),
        sum(len(f.positives) for f in frames),
        sum(len(f.negatives) for f in frames),
    )


def collect(frames: tuple[FrameSamples, ...]) -> SampleSet:
    """The frames' samples concatenated for an update."""

    def cat(xs: list[torch.Tensor], tail: tuple[int, ...]) -> torch.Tensor:
        # kept in fp16: an update reads a few hundred rows of up to ~30k (the caller
        # converts those), and a float copy of everything cost more than the update
        xs = [x for x in xs if len(x)]
        return torch.cat(xs) if xs else torch.empty((0, *tail), dtype=torch.float16)

    labels = [f.transform_labels for f in frames if len(f.transform_labels)]
    return SampleSet(
        transform_features=cat([f.transform_features for f in frames], (512, 3, 3)),
        transform_labels=torch.cat(labels) if labels else torch.empty((0, 1), dtype=torch.int64),
        positives=cat([f.positives for f in frames], (512, 3, 3)),
        negatives=cat([f.negatives for f in frames], (512, 3, 3)),
        frames=len(frames),
    )


class Memories:
    """Short (last 20 frames, everything) and long (last 1000, subsampled) memories."""

    def __init__(
        self, short_frames: int, long_frames: int, long_keep: float, rng: np.random.Generator
    ) -> None:
        self.short = Memory(short_frames)
        self.long = Memory(long_frames)
        self._long_keep = long_keep
        self._rng = rng

    def push(self, samples: FrameSamples) -> None:
        aged = self.short.push(samples)
        self.long.push(samples)
        for frame in aged:  # left the short window: thin it out in the long memory
            self.long.replace_frame(frame.index, frame.subsample(self._rng, self._long_keep))
