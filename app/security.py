"""Who may talk to the server.

- With a token (required when bound to a non-loopback address): every request, API,
  static files and docs alike, needs ``Authorization: Bearer <token>`` or
  ``X-API-Token: <token>``; anything else gets 401.
- Without one (loopback only): requests must name a loopback host in ``Host`` (a page on
  another site whose name was re-pointed at 127.0.0.1, DNS rebinding, is refused), and
  state-changing requests carrying a foreign ``Origin`` are refused (cross-site form posts).
"""

from __future__ import annotations

import json
import secrets
from urllib.parse import urlsplit

from starlette.datastructures import Headers
from starlette.types import ASGIApp, Receive, Scope, Send

from app.settings import Settings

_SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})


def _hostname(value: str) -> str:
    """``host[:port]`` or ``[v6]:port`` -> host, lower case."""
    value = value.strip().lower()
    if value.startswith("["):
        return value[1 : value.find("]")] if "]" in value else value
    return value.rsplit(":", 1)[0] if value.count(":") == 1 else value


def _token_of(headers: Headers) -> str | None:
    auth = headers.get("authorization", "")
    scheme, _, credentials = auth.partition(" ")
    if scheme.lower() == "bearer" and credentials.strip():
        return credentials.strip()
    return headers.get("x-api-token")


class GuardMiddleware:
    def __init__(self, app: ASGIApp, settings: Settings) -> None:
        self.app = app
        self.token = settings.token
        self.hosts = {h.lower() for h in settings.allowed_hosts} | {settings.host.lower()}

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        problem = self._check(scope)
        if problem is None:
            await self.app(scope, receive, send)
            return
        status, detail, extra = problem
        if scope["type"] == "websocket":
            await send({"type": "websocket.close", "code": 1008})
            return
        body = json.dumps({"detail": detail}).encode()
        headers = [(b"content-type", b"application/json"), (b"content-length", b"%d" % len(body))]
        headers += extra
        await send({"type": "http.response.start", "status": status, "headers": headers})
        await send({"type": "http.response.body", "body": body})

    def _check(self, scope: Scope) -> tuple[int, str, list[tuple[bytes, bytes]]] | None:
        headers = Headers(scope=scope)
        if self.token is not None:
            supplied = _token_of(headers)
            if supplied is None or not secrets.compare_digest(
                supplied.encode(), self.token.encode()
            ):
                return (
                    401,
                    "missing or wrong API token (send Authorization: Bearer <token>)",
                    [(b"www-authenticate", b"Bearer")],
                )
            return None
        host = _hostname(headers.get("host", ""))
        if host not in self.hosts:
            return 400, f"unexpected Host header {host!r}: this server answers on loopback", []
        origin = headers.get("origin")
        if origin and scope.get("method", "GET") not in _SAFE_METHODS:
            origin_host = urlsplit(origin).hostname or ""
            if origin_host.lower() not in self.hosts:
                return 403, f"cross-site request from {origin!r} refused", []
        return None
