"""Access control of the API: the bearer token, the WebSocket Origin allow-list, body limits.

* HTTP: `Authorization: Bearer <token>` on every endpoint except `/api/v1/health`, the console
  page and its assets; compared in constant time (`secrets.compare_digest`). A missing or
  wrong token is a 401 with `WWW-Authenticate: Bearer`.
* WebSocket: the token as the query parameter `token`, as a subprotocol `bearer.<token>`
  (what a browser can send) or as the Authorization header; and a browser's `Origin` must be
  the server's own (http://host:api_port), the viser scene's, or one of `allowed_origins`.
  A request without `Origin` (not a browser) is allowed: it still needs the token.
* Bodies: larger than 64 KiB is a 413, decided on Content-Length and on the bytes actually
  streamed, before anything parses them; a body not received within `BODY_TIMEOUT_S` is a
  408 (the connection is closed); JSON nested deeper than 32 levels or holding an integer
  of more than 4300 digits is a 422, like any other malformed JSON. All of this happens
  before authentication.
"""

from __future__ import annotations

import asyncio
import json
import secrets
from collections.abc import Iterable
from urllib.parse import urlsplit

from fastapi import HTTPException, Request
from fastapi.security import HTTPBearer
from fastapi.security.utils import get_authorization_scheme_param
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from cram_teleop.adapters.api.jsonlimits import JsonLimitError, parse_json

MAX_BODY_BYTES = 64 * 1024
BODY_TIMEOUT_S = 5.0
"""A request body must arrive whole within this long after its headers [s]."""
SUBPROTOCOL = "cram.v1"
"""The WebSocket subprotocol the server selects when a client offers it."""
BEARER_PREFIX = "bearer."
LOOPBACK = ("127.0.0.1", "localhost", "[::1]")
WILDCARD = ("0.0.0.0", "::", "[::]", "")


def token_matches(presented: str | None, expected: str) -> bool:
    """Constant-time comparison of a presented token with the expected one."""
    if presented is None:
        return False
    return secrets.compare_digest(presented.encode(), expected.encode())


def _unauthorized(detail: str, error: str | None = None) -> HTTPException:
    challenge = "Bearer" if error is None else f'Bearer error="{error}"'
    return HTTPException(status_code=401, detail=detail, headers={"WWW-Authenticate": challenge})


def authorization_refusal(authorization: str | None, expected: str) -> HTTPException | None:
    """The 401 a request with this `Authorization` header value gets, or None: accepted.

    The one decision of the token check (`require_token` and the fast path call it). The
    header is read as FastAPI's `HTTPBearer` reads it (`get_authorization_scheme_param`: the
    scheme up to the first space, in any case; the credentials after it, stripped), then the
    credentials compared with `expected` in constant time.

    Args:
        authorization: the header's value (Latin-1 decoded, as Starlette gives it), or None.
        expected: the token.
    """
    scheme, credentials = get_authorization_scheme_param(authorization)
    if not (authorization and scheme and credentials) or scheme.lower() != "bearer":
        return _unauthorized("missing bearer token: send 'Authorization: Bearer <token>'")
    if not token_matches(credentials, expected):
        return _unauthorized("invalid bearer token", "invalid_token")
    return None


class TokenBearer(HTTPBearer):
    """Dependency: refuse the request (401) unless it carries the right bearer token.

    One dependency that both documents the scheme in OpenAPI (as `HTTPBearer`) and checks
    the header (`authorization_refusal`): a request solves one dependency for
    authentication, not two.
    """

    async def __call__(self, request: Request) -> None:  # type: ignore[override]
        refusal = authorization_refusal(
            request.headers.get("Authorization"), request.app.state.cram.token
        )
        if refusal is not None:
            raise refusal


require_token = TokenBearer(
    auto_error=False,
    scheme_name="HTTPBearer",
    description="the token printed by `cram-teleop serve` (or set with --token / CRAM_TOKEN)",
)


def websocket_credentials(
    query_token: str | None, subprotocols: Iterable[str], authorization: str | None
) -> tuple[str | None, str | None]:
    """The token a WebSocket handshake presents, and the subprotocol to answer with.

    Returns:
        (token or None, subprotocol to select or None). `cram.v1` is selected when offered;
        otherwise the `bearer.<token>` one (a browser fails the handshake when it offered
        subprotocols and the server selects none).
    """
    offered = list(subprotocols)
    token = query_token
    chosen = SUBPROTOCOL if SUBPROTOCOL in offered else None
    for proto in offered:
        if proto.startswith(BEARER_PREFIX):
            token = token or proto[len(BEARER_PREFIX) :]
            chosen = chosen or proto
    if token is None and authorization:
        scheme, _, value = authorization.partition(" ")
        if scheme.lower() == "bearer" and value:
            token = value.strip()
    return token, chosen


def _origin_of(url: str) -> str | None:
    """`scheme://host:port` of a URL, lower case, default port made explicit."""
    try:
        parts = urlsplit(url.strip())
        port = parts.port
    except ValueError:
        return None
    if parts.scheme not in ("http", "https") or not parts.hostname:
        return None
    host = parts.hostname.lower()
    if ":" in host:
        host = f"[{host}]"
    port = port or (443 if parts.scheme == "https" else 80)
    return f"{parts.scheme}://{host}:{port}"


class OriginPolicy:
    """Which browser Origins may open the WebSocket.

    Args:
        host: the interface the API binds to.
        api_port: its port.
        viser_url: the scene's URL (its origin is allowed), or None.
        extra: more allowed origins (`--allowed-origin`).
    """

    def __init__(
        self, host: str, api_port: int, viser_url: str | None, extra: Iterable[str] = ()
    ) -> None:
        host = host.lower()
        if ":" in host and not host.startswith("["):
            host = f"[{host}]"
        self.wildcard = host in WILDCARD
        hosts = set(LOOPBACK) if host in LOOPBACK or self.wildcard else {host}
        allowed = {f"{scheme}://{h}:{api_port}" for h in hosts for scheme in ("http", "https")}
        if viser_url:
            parsed = _origin_of(viser_url)
            if parsed:
                allowed.add(parsed)
                scheme, rest = parsed.split("://")
                h, _, port = rest.rpartition(":")
                if h in LOOPBACK:
                    allowed.update(f"{scheme}://{lh}:{port}" for lh in LOOPBACK)
        for origin in extra:
            parsed = _origin_of(origin)
            if parsed:
                allowed.add(parsed)
        self.allowed = frozenset(allowed)

    def allows(self, origin: str | None, host_header: str | None = None) -> bool:
        """Whether a handshake with this `Origin` header may proceed (None: not a browser).

        Bound to a wildcard address, the page's own origin is whatever host name the browser
        used: then an Origin equal to the `Host` the request was sent to is allowed too.
        """
        if origin is None:
            return True
        parsed = _origin_of(origin)
        if parsed is None:
            return False
        if parsed in self.allowed:
            return True
        if self.wildcard and host_header:
            own = _origin_of(f"{parsed.split('://')[0]}://{host_header}")
            return own == parsed
        return False


def _is_json(scope: Scope) -> bool:
    for name, value in scope.get("headers", ()):
        if name == b"content-type":
            media = value.split(b";")[0].strip().lower()
            return media == b"application/json" or media.endswith(b"+json")
    return False


class BodyGuardMiddleware:
    """Answer 413 to an HTTP request body over `max_bytes`, before any parsing; 408 to one
    that does not arrive within `timeout_s`; 422 to a JSON body that is not UTF-8 text, is
    nested too deeply or holds an integer too long to convert.

    Checks the Content-Length header, then reads the body (at most `max_bytes` + one chunk)
    and replays it to the application. `path_limits` gives other limits for exact paths
    (`PUT /environment`: a URDF of 1 MiB). An HTTP/1 request that has no body (no
    Content-Length or 0, no Transfer-Encoding: `GET /state`) is passed on as it is.
    """

    def __init__(
        self,
        app: ASGIApp,
        max_bytes: int = MAX_BODY_BYTES,
        timeout_s: float = BODY_TIMEOUT_S,
        path_limits: dict[str, int] | None = None,
    ) -> None:
        self.app = app
        self.max_bytes = max_bytes
        self.timeout_s = timeout_s
        self.path_limits = dict(path_limits or {})

    async def _reply(self, send: Send, status: int, detail: str | list, **extra: str) -> None:
        body = json.dumps({"detail": detail, **extra}).encode()
        await send(
            {
                "type": "http.response.start",
                "status": status,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                    (b"connection", b"close"),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        max_bytes = self.path_limits.get(scope.get("path", ""), self.max_bytes)
        too_large = f"request body exceeds {max_bytes} bytes"
        has_body = False
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                try:
                    length = int(value)
                except ValueError:
                    await self._reply(send, 400, "invalid Content-Length header")
                    return
                if length > max_bytes:
                    await self._reply(send, 413, too_large)
                    return
                has_body = has_body or length > 0
            elif name == b"transfer-encoding":
                has_body = True
        if not has_body and scope.get("http_version") in ("1.0", "1.1"):
            # HTTP/1: no Content-Length (or 0) and no Transfer-Encoding is no body at all
            await self.app(scope, receive, send)
            return
        chunks: list[bytes] = []
        total = 0
        try:
            async with asyncio.timeout(self.timeout_s):
                while True:
                    message = await receive()
                    if message["type"] != "http.request":  # the client went away
                        return
                    chunk = message.get("body", b"")
                    total += len(chunk)
                    if total > max_bytes:
                        await self._reply(send, 413, too_large)
                        return
                    chunks.append(chunk)
                    if not message.get("more_body", False):
                        break
        except TimeoutError:
            detail = f"request body not received within {self.timeout_s:g} s"
            await self._reply(send, 408, detail)
            return
        body = b"".join(chunks)
        if body and _is_json(scope):
            msg = None
            try:
                parse_json(body.decode("utf-8"))
            except UnicodeDecodeError as exc:
                msg = f"malformed JSON: not UTF-8 text (byte {exc.start})"
            except JsonLimitError as exc:
                msg = str(exc)
            except ValueError:
                pass  # other malformed JSON: FastAPI's 422 gives the position
            if msg is not None:
                issue = {"loc": ["body"], "msg": msg, "type": "json_invalid"}
                await self._reply(send, 422, [issue], message=f"body: {msg}")
                return
        await self.app(scope, replaying(body, receive), send)


def replaying(body: bytes, receive: Receive) -> Receive:
    """A `receive` that hands on `body`, already read whole, as one message, then defers
    to `receive` (a disconnect, for the app that reads on)."""
    replayed = False

    async def replay() -> Message:
        nonlocal replayed
        if not replayed:
            replayed = True
            return {"type": "http.request", "body": body, "more_body": False}
        return await receive()

    return replay
