"""Who may talk to the server: one gate for everything on the origin (API, landing page,
static files, docs, the Rerun viewer, the debugger proxied under ``/debugger/`` and its
WebSocket).

- **Token mode** (a token is set; required off loopback): a request is let in with
  ``Authorization: Bearer <token>`` or ``X-API-Token: <token>`` (scripts), or with the
  session cookie a browser gets from the login page (``POST /login`` with the token,
  :mod:`app.routers.login`). Without either, a page load (``GET`` accepting HTML) is
  redirected to ``/login?next=...``; anything else gets 401. The login page, its form post,
  and the favicon are open.
- **Loopback mode** (no token): requests must name a loopback host in ``Host`` (a page on
  another site whose name was re-pointed at 127.0.0.1, DNS rebinding, is refused).
- **Both modes, CSRF:** a state-changing request (not GET/HEAD/OPTIONS) and every
  WebSocket handshake whose ``Origin`` is not this server's own origin (scheme-less
  ``host[:port]`` equal to the ``Host`` header) are refused with 403, as are state-changing
  requests a browser marks ``Sec-Fetch-Site: cross-site``. Clients that send no ``Origin``
  (scripts, curl) are not browsers and pass this check.

**The session cookie** (``timr_session``): ``<expiry>.<nonce>.<HMAC-SHA256>``, signed with
a key derived from the token and a random secret kept in the data dir (``session.key``,
mode 0600): a restart keeps browsers logged in, a new token logs everyone out. Set
``HttpOnly``, ``SameSite=Strict``, ``Path=/``, ``Max-Age`` = ``settings.session_hours``
(``Secure`` when the request came over HTTPS). Logout clears it and revokes its nonce for
the life of the process. One exception to cookies: the Rerun viewer's wasm fetches the
``.rrd`` without credentials, so its page passes a signed, expiring grant for that one path
(``?grant=``, :meth:`SessionSigner.grant`).
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import secrets
import threading
import time
from http.cookies import SimpleCookie
from pathlib import Path
from urllib.parse import parse_qs, quote, urlsplit

from starlette.datastructures import Headers
from starlette.types import ASGIApp, Receive, Scope, Send

from app.settings import Settings

_SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
COOKIE = "timr_session"
#: Open without authentication in token mode (the login page must load to log in).
PUBLIC_PATHS = frozenset({"/login", "/favicon.ico", "/favicon.svg"})

Problem = tuple[int, str, list[tuple[bytes, bytes]]]


def _hostname(value: str) -> str:
    """``host[:port]`` or ``[v6]:port`` -> host, lower case."""
    value = value.strip().lower()
    if value.startswith("["):
        return value[1 : value.find("]")] if "]" in value else value
    return value.rsplit(":", 1)[0] if value.count(":") == 1 else value


def _netloc(value: str, scheme: str) -> str:
    """``host[:port]`` lower case, without the scheme's default port."""
    value = value.strip().lower()
    for default in (":80",) if scheme in ("http", "ws") else (":443",):
        if value.endswith(default):
            return value[: -len(default)]
    return value


def same_origin(origin: str, host_header: str) -> bool:
    """Is ``origin`` (``scheme://host[:port]``) the origin a browser shows for a page
    served with ``Host: host_header``?"""
    parts = urlsplit(origin)
    if parts.scheme not in ("http", "https") or not parts.netloc:
        return False
    return _netloc(parts.netloc, parts.scheme) == _netloc(host_header, parts.scheme)


def _token_of(headers: Headers) -> str | None:
    auth = headers.get("authorization", "")
    scheme, _, credentials = auth.partition(" ")
    if scheme.lower() == "bearer" and credentials.strip():
        return credentials.strip()
    return headers.get("x-api-token")


def cookie_value(headers: Headers, name: str = COOKIE) -> str | None:
    raw = headers.get("cookie")
    if not raw:
        return None
    jar = SimpleCookie()
    try:
        jar.load(raw)
    except Exception:  # a malformed Cookie header is no session
        return None
    morsel = jar.get(name)
    return None if morsel is None else morsel.value


def load_secret(path: Path) -> bytes:
    """The data dir's random session secret (created once, owner read/write only)."""
    try:
        data = path.read_bytes()
        if len(data) >= 32:
            return data
    except FileNotFoundError:
        pass
    data = secrets.token_bytes(32)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)
    return data


class SessionSigner:
    """Issues and checks the signed, expiring session cookie values."""

    def __init__(self, token: str, secret: bytes, max_age_seconds: int) -> None:
        self._key = hmac.new(secret, b"timr-session-v1:" + token.encode(), "sha256").digest()
        self.max_age = max_age_seconds
        self._revoked: set[str] = set()
        self._lock = threading.Lock()

    def _sign(self, payload: str) -> str:
        return hmac.new(self._key, payload.encode(), hashlib.sha256).hexdigest()

    def issue(self, now: float | None = None) -> str:
        expiry = int((time.time() if now is None else now) + self.max_age)
        payload = f"{expiry}.{secrets.token_urlsafe(16)}"
        return f"{payload}.{self._sign(payload)}"

    def valid(self, value: str | None, now: float | None = None) -> bool:
        if not value or value.count(".") != 2:
            return False
        expiry, nonce, signature = value.split(".")
        if not hmac.compare_digest(signature, self._sign(f"{expiry}.{nonce}")):
            return False
        if not expiry.isdigit() or int(expiry) <= (time.time() if now is None else now):
            return False
        with self._lock:
            return nonce not in self._revoked

    def grant(self, path: str, ttl_seconds: int = 6 * 3600) -> str:
        """A capability for GETs of one path (``?grant=``), for clients that send no
        cookie: the Rerun viewer's wasm fetches its ``.rrd`` without credentials."""
        expiry = int(time.time() + ttl_seconds)
        return f"{expiry}.{self._sign(f'grant:{path}:{expiry}')}"

    def grant_valid(self, path: str, value: str | None) -> bool:
        if not value or value.count(".") != 1:
            return False
        expiry, signature = value.split(".")
        if not expiry.isdigit() or int(expiry) <= time.time():
            return False
        return hmac.compare_digest(signature, self._sign(f"grant:{path}:{expiry}"))

    def revoke(self, value: str | None) -> None:
        if self.valid(value):
            assert value is not None
            with self._lock:
                self._revoked.add(value.split(".")[1])


class GuardMiddleware:
    def __init__(self, app: ASGIApp, settings: Settings, signer: SessionSigner | None) -> None:
        self.app = app
        self.token = settings.token
        self.signer = signer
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
            # Before accepting: the handshake is answered with HTTP 403.
            await send({"type": "websocket.close", "code": 1008, "reason": detail[:120]})
            return
        body = json.dumps({"detail": detail}).encode()
        headers = [(b"content-type", b"application/json"), (b"content-length", b"%d" % len(body))]
        headers += extra
        await send({"type": "http.response.start", "status": status, "headers": headers})
        await send({"type": "http.response.body", "body": body})

    def authenticated(self, headers: Headers) -> bool:
        """Token mode: the header token or a valid session cookie."""
        assert self.token is not None
        supplied = _token_of(headers)
        if supplied is not None:
            return secrets.compare_digest(supplied.encode(), self.token.encode())
        return self.signer is not None and self.signer.valid(cookie_value(headers))

    def _check(self, scope: Scope) -> Problem | None:
        headers = Headers(scope=scope)
        method = "WEBSOCKET" if scope["type"] == "websocket" else scope.get("method", "GET")
        path = scope.get("path", "")
        problem = self._csrf(headers, method)
        if problem is not None:
            return problem
        if self.token is None:
            host = _hostname(headers.get("host", ""))
            if host not in self.hosts:
                return 400, f"unexpected Host header {host!r}: this server answers on loopback", []
            return None
        if path in PUBLIC_PATHS or self.authenticated(headers):
            return None
        if method in ("GET", "HEAD") and self.signer is not None:
            query = parse_qs(scope.get("query_string", b"").decode("latin-1"))
            if self.signer.grant_valid(path, (query.get("grant") or [None])[0]):
                return None
        if method in ("GET", "HEAD") and "text/html" in headers.get("accept", ""):
            query = scope.get("query_string", b"").decode("latin-1")
            target = path + ("?" + query if query else "")
            location = "/login?next=" + quote(target, safe="/")
            return 303, "log in first", [(b"location", location.encode())]
        return (
            401,
            "not logged in: log in at /login, or send Authorization: Bearer <token>",
            [(b"www-authenticate", b"Bearer")],
        )

    def _csrf(self, headers: Headers, method: str) -> Problem | None:
        if method in _SAFE_METHODS:
            return None
        origin = headers.get("origin")
        if origin and not same_origin(origin, headers.get("host", "")):
            return 403, f"cross-site request from {origin!r} refused", []
        if headers.get("sec-fetch-site") == "cross-site":
            return 403, "cross-site request refused", []
        return None
