"""Small synthetic clips shared by the tests."""

from __future__ import annotations

from tracker_core.params import TrackerParams
from tracker_core.synthetic import SyntheticConfig, SyntheticSequence, make_sequence


def easy_clip(n_frames: int, seed: int) -> SyntheticSequence:
    """160x120, one slow 40-50 px target, no occluder, blur, lighting change or pan."""
    config = SyntheticConfig(
        n_frames=n_frames,
        seed=seed,
        width=160,
        height=120,
        target_size=(40.0, 50.0),
        speed=2.0,
        camera_pan=0.0,
        occlusion=False,
        illumination=False,
        blur=False,
    )
    return make_sequence(config)


#: The real tracker with far less work per frame (~0.15 s on one thread here), as JSON-able
#: keyword arguments of ``TrackerParams`` (``bench/_server.py`` hands them to a server
#: subprocess).
FAST_PARAMS: dict[str, int] = {
    "init_positives": 20,
    "init_negatives": 50,
    "init_transform_pool": 81,
    "init_transform_batch": 81,
    "init_iterations": 2,
    "n_candidates": 16,
    "update_iterations": 1,
    "max_iter": 3,
    "hard_negative_pool": 32,
    "hard_negatives": 8,
    "init_memory_positives": 20,
    "init_memory_negatives": 50,
    "frame_negatives": 5,
    "confidence_batch": 16,
    "transform_batch": 27,
}
FAST = TrackerParams(**FAST_PARAMS)
