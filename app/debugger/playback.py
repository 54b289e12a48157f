"""Play/Pause: a thread per playing tab that steps its frame at :data:`PLAY_FPS`."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

PLAY_FPS = 12.0


class Player:
    def __init__(
        self, lock: threading.RLock, advance: Callable[[], bool], stopping: threading.Event
    ) -> None:
        """``advance()`` (called under ``lock``) shows the next frame; False at the end."""
        self._lock = lock
        self._advance = advance
        self._stopping = stopping
        self.playing = False

    def start(self) -> None:
        if self.playing:
            return
        self.playing = True
        threading.Thread(target=self._loop, name="timr-debugger-play", daemon=True).start()

    def stop(self) -> None:
        self.playing = False

    def _loop(self) -> None:
        while self.playing and not self._stopping.is_set():
            with self._lock:
                if not self.playing or not self._advance():
                    self.playing = False
                    break
            time.sleep(1.0 / PLAY_FPS)
