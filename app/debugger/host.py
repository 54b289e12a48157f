"""What a tab's :class:`~app.debugger.session.Session` needs from the debugger that owns
it. A protocol, so ``session`` does not import ``server`` (which imports ``session``)."""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any, Protocol, TypeVar

from app.deps import Services

T = TypeVar("T")


class Host(Protocol):
    services: Services
    backend_url: str  # where the landing page and the API are, for links
    stopping: threading.Event  # set when the debugger shuts down

    def call(self, fn: Callable[..., T], *args: Any, timeout: float = 30.0) -> T:
        """Run ``fn(*args)`` on the backend's event loop and return its result."""
        ...
