"""Cached tail outputs (thesis 5.3.2 steps 3-4, Algorithm 2 lines 11-19).

The tail runs once over the training set, in index order and in chunks, and every tensor
of its output carry (for a cut inside a residual block: the main-track activation *and*
the skip input, Fig. 5.3) is written to its own ``.npy`` file, memory-mapped for reading.
Peak memory is one chunk, whatever the data set size. The thesis pickles whole tensors
to disk; memory-mapped arrays give the head's shuffled mini-batches random access
without reading the whole file. A cache smaller than ``memory_limit`` bytes is kept in
RAM instead (0, the default of the CLI, means always on disk, as in the thesis).

A cache is itself a :class:`BatchSource`, so a later drop builds the new cache by running
only the newly dropped units over the previous cache.
"""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from tracker_core.layerdrop.blocks import Carry
from tracker_core.layerdrop.data import ImageData


class BatchSource(Protocol):
    """What the trainer draws mini-batches from: images or cached feature maps."""

    def __len__(self) -> int: ...

    def get(self, index: torch.Tensor) -> Carry: ...


class ImageSource:
    """The raw training images, normalised (the head's input before any drop)."""

    def __init__(self, data: ImageData) -> None:
        self.data = data

    def __len__(self) -> int:
        return len(self.data)

    def get(self, index: torch.Tensor) -> Carry:
        return (self.data.batch(index),)


class FeatureCache:
    """N samples' carries: one float32 array per carry tensor, on disk or in memory."""

    def __init__(self, arrays: list[np.ndarray], directory: Path | None) -> None:
        self.arrays = arrays
        self.directory = directory

    def __len__(self) -> int:
        return int(self.arrays[0].shape[0])

    @property
    def nbytes(self) -> int:
        return sum(int(a.nbytes) for a in self.arrays)

    @property
    def on_disk(self) -> bool:
        return self.directory is not None

    def get(self, index: torch.Tensor) -> Carry:
        idx = index.numpy()
        return tuple(torch.from_numpy(np.ascontiguousarray(a[idx])) for a in self.arrays)

    def close(self) -> None:
        """Drop the arrays and delete the files."""
        self.arrays = []
        if self.directory is not None:
            shutil.rmtree(self.directory, ignore_errors=True)
            self.directory = None


@torch.no_grad()
def build_cache(
    tail: Callable[[Carry], Carry],
    source: BatchSource,
    chunk: int = 256,
    directory: Path | None = None,
    memory_limit: int = 0,
) -> FeatureCache:
    """Run ``tail`` over every sample of ``source`` (index order) and store its carries.

    ``directory``: where the cache's own temporary folder goes (default: the system's).
    """
    n = len(source)
    first = tail(source.get(torch.arange(min(chunk, n))))
    shapes = [tuple(t.shape[1:]) for t in first]
    total = sum(n * int(np.prod(s)) * 4 for s in shapes)
    folder: Path | None = None
    if total <= memory_limit:
        arrays = [np.empty((n, *s), dtype=np.float32) for s in shapes]
    else:
        if directory is not None:
            directory.mkdir(parents=True, exist_ok=True)
        folder = Path(tempfile.mkdtemp(prefix="layerdrop-cache-", dir=directory))
        arrays = [
            np.lib.format.open_memmap(folder / f"carry{i}.npy", "w+", np.float32, (n, *s))
            for i, s in enumerate(shapes)
        ]
    for start in range(0, n, chunk):
        stop = min(start + chunk, n)
        out = first if start == 0 else tail(source.get(torch.arange(start, stop)))
        for arr, t in zip(arrays, out, strict=True):
            arr[start:stop] = t.numpy()
    if folder is not None:
        for a in arrays:
            a.flush()  # type: ignore[attr-defined]
        arrays = [np.load(folder / f"carry{i}.npy", mmap_mode="r") for i in range(len(arrays))]
    return FeatureCache(arrays, folder)
