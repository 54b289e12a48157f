"""The viser server of the debugger, started and stopped by the backend's lifespan.

It runs in the backend's process (viser serves its own HTTP + WebSocket from a thread) and
uses the backend's services directly: the store, the frame server, the runs manager, the
data dir. Actions that the API also offers (start a run, correct) call the very functions
the routers call, hopped onto the backend's event loop with
``asyncio.run_coroutine_threadsafe`` (they open event logs that live there).

**Binding.** viser has no authentication of its own, so it always binds 127.0.0.1, and
browsers reach it through the backend, on the backend's origin, at ``/debugger/``
(:mod:`app.debugger.proxy`): behind the same token or login cookie as the API, with an
Origin check on the WebSocket. ``/api/health`` reports that URL. The loopback port itself
(``$TIMR_VISER_PORT``, default 8080) stays reachable on the machine without a login, as any
local viser: left open (processes and users of the same machine; a page in a browser on the
same machine that guesses the port).
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import logging
import threading
from collections.abc import Callable
from typing import Any, TypeVar

import viser

from app.debugger.session import Session
from app.deps import Services

log = logging.getLogger(__name__)

T = TypeVar("T")
PROXY_PATH = "/debugger/"  # where browsers open it (app.debugger.proxy)
TICK_SECONDS = 0.4  # live following: how often each tab polls its run's trace


def _url_host(host: str) -> str:
    return f"[{host}]" if ":" in host else host


class Debugger:
    def __init__(self, services: Services, loop: asyncio.AbstractEventLoop) -> None:
        self.services = services
        self.loop = loop
        settings = services.settings
        self.host = "127.0.0.1"  # never public: browsers come through app.debugger.proxy
        self.backend_url = ""  # links in the panel are same-origin paths ("/api/...")
        self.sessions: dict[int, Session] = {}
        self._sessions_lock = threading.Lock()
        self.stopping = threading.Event()
        # viser prints a banner with rich: keep it out of the server's stdout.
        with contextlib.redirect_stdout(io.StringIO()):
            self.server = viser.ViserServer(
                host=self.host, port=settings.viser_port, label="TIMR debugger", verbose=False
            )
        self.port = self.server.get_port()
        self.url = f"http://{_url_host(self.host)}:{self.port}/"  # direct, loopback only
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)
        self._ticker = threading.Thread(target=self._tick, name="timr-debugger", daemon=True)
        self._ticker.start()
        log.info("viser debugger on %s", self.url)

    def _connect(self, client: viser.ClientHandle) -> None:
        session = Session(self, client)  # the debugger is the session's Host
        with self._sessions_lock:
            self.sessions[client.client_id] = session

    def _disconnect(self, client: viser.ClientHandle) -> None:
        with self._sessions_lock:
            session = self.sessions.pop(client.client_id, None)
        if session is not None:
            session.playing = False

    def _tick(self) -> None:
        while not self.stopping.wait(TICK_SECONDS):
            with self._sessions_lock:
                sessions = list(self.sessions.values())
            for session in sessions:
                try:
                    session.tick()
                except Exception:  # a closed tab mid-update, a deleted run...
                    log.debug("debugger tick failed", exc_info=True)

    def call(self, fn: Callable[..., T], *args: Any, timeout: float = 30.0) -> T:
        """Run ``fn(*args)`` on the backend's event loop (from a viser thread) and return
        its result (exceptions travel back)."""

        async def on_loop() -> T:
            return fn(*args)

        return asyncio.run_coroutine_threadsafe(on_loop(), self.loop).result(timeout)

    def session_list(self) -> list[Session]:
        with self._sessions_lock:
            return list(self.sessions.values())

    def stop(self) -> None:
        self.stopping.set()
        for session in self.session_list():
            session.playing = False
        self._ticker.join(timeout=5.0)
        self.server.stop()


def start_debugger(services: Services, loop: asyncio.AbstractEventLoop) -> Debugger | None:
    """Start the debugger unless ``settings.viser_port`` is 0; sets ``services.viser_url``
    to the proxied path."""
    if services.settings.viser_port == 0:
        return None
    try:
        debugger = Debugger(services, loop)
    except Exception:  # the API works without it: say so and go on
        log.exception("the viser debugger did not start")
        return None
    services.viser_url = PROXY_PATH
    return debugger
