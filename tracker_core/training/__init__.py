"""Offline training of TIMR's conv4-fc5 (thesis 3.5.3, SPEC section 2): `timr train`."""

from tracker_core.training.config import TrainConfig
from tracker_core.training.loop import train

__all__ = ["TrainConfig", "train"]
