"""Small synthetic clips shared by the tests."""

from __future__ import annotations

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
