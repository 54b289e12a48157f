"""The short and long sample memories: windows by frame distance, in either direction."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tracker_core.memory import FrameSamples, Memories, Memory


def _frame(index: int, n: int = 10) -> FrameSamples:
    feats = torch.zeros((n, 512, 3, 3), dtype=torch.float16)
    return FrameSamples(index, feats, torch.zeros((n, 3), dtype=torch.int64), feats, feats)


@pytest.mark.parametrize("step", [1, -1])
def test_window_holds_the_last_frames_in_tracking_order(step):
    """A backward pass (indices going down) keeps the same window as a forward one."""
    memory = Memory(3)
    dropped = [memory.push(_frame(100 + step * k)) for k in range(6)]
    assert [f.index for f in memory.frames()] == [100 + step * k for k in (3, 4, 5)]
    assert [[d.index for d in ds] for ds in dropped] == [
        [],
        [],
        [],
        [100],
        [100 + step],
        [100 + 2 * step],
    ]


@pytest.mark.parametrize("step", [1, -1])
def test_frames_leaving_the_short_window_are_thinned_in_the_long_one(step):
    memories = Memories(2, 100, 0.3, np.random.default_rng(0))
    for k in range(4):
        memories.push(_frame(50 + step * k))
    sizes = [len(f.positives) for f in memories.long.frames()]
    assert sizes == [3, 3, 10, 10]  # the two oldest thinned to 30 %, the short window whole
    assert len(memories.short) == 2


@pytest.mark.parametrize("step", [1, -1])
def test_every_frame_a_gap_pushes_out_is_thinned(step):
    """Failed frames store nothing: the frame after a gap pushes several out at once, and
    each of them is thinned in the long memory, not only the last."""
    memories = Memories(3, 100, 0.3, np.random.default_rng(0))
    for k in (0, 1, 2, 8):  # frames 3-7 failed
        memories.push(_frame(50 + step * k))
    assert [len(f.positives) for f in memories.long.frames()] == [3, 3, 3, 10]
    assert [f.index for f in memories.short.frames()] == [50 + step * 8]
