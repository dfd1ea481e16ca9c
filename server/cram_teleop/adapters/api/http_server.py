"""Serving the API with uvicorn: limits on what a connection may send before the app runs.

uvicorn's defaults read request headers of any size (its httptools parser has no limit of
its own) and wait for them for ever: a client that drips its headers a byte at a time, or
sends 16 MB of them, holds a connection and memory before authentication can refuse it.
`uvicorn_config` serves with `GuardedHttpToolsProtocol` (the C parser, llhttp; the default)
or `GuardedH11Protocol` (pure Python, about 0.2 ms more CPU per request: docs/benchmarks.md),
and both enforce:

* the request line and headers may take at most `MAX_HEADER_BYTES` (else 431, closed);
* they must arrive within `HEADER_TIMEOUT_S` of the request's first byte, or of the
  connection's opening (else 408 if something came, closed either way);
* an idle keep-alive connection is closed after `KEEP_ALIVE_TIMEOUT_S`.

The body's own deadline (`BODY_TIMEOUT_S`) and size limit are `BodyGuardMiddleware`'s.

**The early answers of GET /state and PUT /target.** An app built by `create_app` (fast path
on) carries an `EarlyState` (`app.state.early_state`); `uvicorn_config` then serves it with a
`GuardedHttpToolsProtocol` that answers the plain success of `GET /api/v1/state` and `PUT
/api/v1/target` itself, in the parser's callbacks, once the request is whole and within the
limits above: no ASGI task, scope or middleware (they cost more than the answer:
docs/benchmarks.md). It writes what uvicorn would write for the app's answer (status line,
uvicorn's default `date` and `server` headers, then `content-length` and `content-type`).
Anything else goes to the app as before, and so does a GET or PUT of those paths that is not
the plainest: a query string or any other spelling of the target, HTTP/1.0, `Connection:
close` (or any non-keep-alive request), an upgrade, `Expect`, `Transfer-Encoding`, a GET with
a `Content-Length`, a PUT without exactly one or with one over the body limit, an earlier
request on the connection still being answered (pipelining keeps its order), a write buffer
over its high-water mark (a client that does not read gets uvicorn's back-pressure), the
server retiring the connection, and whatever `EarlyState` declines (a refused token or body,
no valid status, a held lease: it returns None and the routes answer). A PUT is held back
from the app until its body is whole; a body not whole in the read that completed its head
is handed to the app (the cycle, its task and the bytes so far) at the end of that read, as
uvicorn would have had it, so the body's deadline is still `BodyGuardMiddleware`'s.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from typing import Literal, Protocol

import h11
import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol
from uvicorn.protocols.http.httptools_impl import STATUS_LINE, HttpToolsProtocol

logger = logging.getLogger(__name__)

MAX_HEADER_BYTES = 16 * 1024
"""Largest request line + headers accepted [bytes]."""
HEADER_TIMEOUT_S = 5.0
"""A request's line and headers must arrive whole within this long [s]."""
KEEP_ALIVE_TIMEOUT_S = 5
"""An idle keep-alive connection is closed after this long [s] (uvicorn takes an int)."""
HEAD_TOO_LARGE = f"request headers exceed {MAX_HEADER_BYTES} bytes"


def _raw_response(status: int, reason: str, detail: str) -> bytes:
    body = detail.encode()
    head = (
        f"HTTP/1.1 {status} {reason}\r\ncontent-type: text/plain; charset=utf-8\r\n"
        f"content-length: {len(body)}\r\nconnection: close\r\n\r\n"
    )
    return head.encode("ascii") + body


class _HeadGuard:
    """What both protocols share: the header deadline's timer, the size check of a head
    still arriving, and the answer that closes the connection. The protocol says, through
    `_awaiting_head` and `_head_started`, where its parser is."""

    loop: asyncio.AbstractEventLoop
    transport: asyncio.Transport
    _header_timer: asyncio.TimerHandle | None = None
    _head = b""  # the current request's head so far, while it is incomplete

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)  # type: ignore[misc]
        self._arm_header_deadline()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm_header_deadline()
        super().connection_lost(exc)  # type: ignore[misc]

    def _awaiting_head(self) -> bool:  # pragma: no cover - each protocol says
        raise NotImplementedError

    def _head_started(self) -> bool:  # pragma: no cover - each protocol says
        raise NotImplementedError

    def _head_too_long(self, data: bytes) -> bool:
        """Whether the request head arriving in `data` (with what came before it) is over
        `MAX_HEADER_BYTES`: checked before the parser sees `data`, so that neither parser
        buffers more than that of one head."""
        head = self._head + data
        end = head.find(b"\r\n\r\n")
        if end == -1:
            too_long = len(head) > MAX_HEADER_BYTES
            self._head = b"" if too_long else head
            return too_long
        self._head = b""
        return end + 4 > MAX_HEADER_BYTES

    def _arm_header_deadline(self) -> None:
        if self._header_timer is None:
            self._header_timer = self.loop.call_later(HEADER_TIMEOUT_S, self._headers_late)

    def _disarm_header_deadline(self) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None

    def _headers_late(self) -> None:
        self._header_timer = None
        if self.transport.is_closing() or not self._awaiting_head():
            return
        if self._head_started():
            detail = f"request headers not received within {HEADER_TIMEOUT_S:g} s"
            self._close_with(408, "Request Timeout", detail)
        else:
            self.transport.close()

    def _refuse_head(self) -> None:
        self._close_with(431, "Request Header Fields Too Large", HEAD_TOO_LARGE)

    def _close_with(self, status: int, reason: str, detail: str) -> None:
        self.transport.write(_raw_response(status, reason, detail))
        self.transport.close()


class GuardedH11Protocol(_HeadGuard, H11Protocol):
    """uvicorn's h11 protocol with a deadline on the request headers and a 431 for too many.

    The deadline starts when the connection opens and again at the first byte of each later
    request on it; it ends when h11 has the whole request head.
    """

    def _awaiting_head(self) -> bool:
        return self.conn.their_state is h11.IDLE

    def _head_started(self) -> bool:
        return bool(self.conn.trailing_data[0])

    def data_received(self, data: bytes) -> None:
        if self.conn.their_state is h11.IDLE:
            self._arm_header_deadline()  # the first bytes of a next request on this connection
            if self._head_too_long(data):  # h11's own limit: only for a head still incomplete
                self._refuse_head()
                return
        super().data_received(data)
        if self.conn.their_state is not h11.IDLE:
            self._disarm_header_deadline()

    def handle_events(self) -> None:
        """Refuse an oversized head already whole in h11's buffer: one that came in the same
        read as the previous request's body, parsed once that request is answered."""
        if self.conn.their_state is h11.IDLE:
            buffered = self.conn.trailing_data[0]
            end = buffered.find(b"\r\n\r\n")
            if (len(buffered) if end == -1 else end + 4) > MAX_HEADER_BYTES:
                self._refuse_head()
                return
        super().handle_events()

    def send_400_response(self, msg: str) -> None:
        if len(self.conn.trailing_data[0]) > MAX_HEADER_BYTES:  # h11's "buffer too long"
            self._refuse_head()
            return
        super().send_400_response(msg)


class EarlyAnswer(Protocol):
    """What `GuardedHttpToolsProtocol` answers itself (`fast_path.EarlyState`)."""

    state_target: bytes
    """The request target of the GET answered (exactly these bytes: no query)."""
    target_target: bytes
    """The request target of the PUT answered (exactly these bytes: no query)."""
    max_body_bytes: int
    """The largest PUT body taken (a larger one is the app's)."""

    def state(self, headers: list[tuple[bytes, bytes]]) -> bytes | None:
        """The 200's JSON body for a GET of `state_target` with these headers, or None."""

    def target(self, headers: list[tuple[bytes, bytes]], body: bytes) -> bytes | None:
        """The 202's JSON body for a PUT of `target_target` (its effect done), or None."""


class _HeadTooLarge(Exception):
    """Raised in a parser callback: the head parsed so far is over `MAX_HEADER_BYTES`."""


class GuardedHttpToolsProtocol(_HeadGuard, HttpToolsProtocol):
    """uvicorn's httptools protocol with the same deadline and 431 as `GuardedH11Protocol`.

    httptools has no limit: it buffers a header line until it ends. Two checks bound it:
    the bytes of a head still arriving are counted before the parser sees them (as for
    h11), and the parser's callbacks count the request line and each header as parsed,
    which also catches a whole oversized head that follows a body in the same read (a
    callback's exception stops the parser; uvicorn then answers 400, made a 431 here).
    """

    early: EarlyAnswer | None = None  # set on a subclass by `uvicorn_config`
    _in_head = True  # the parser has not yet completed the head of the next request
    _head_bytes = 0  # the current head's URL and header bytes as parsed
    _head_refused = False
    _answered_early = False  # the GET being parsed has been answered by `early`
    _early_body: list[bytes] | None = None  # a PUT's body, held for `early` until whole

    def _awaiting_head(self) -> bool:
        return self._in_head

    def _head_started(self) -> bool:
        return bool(self._head) or self._head_bytes > 0

    def _guarded_data_received(self, data: bytes) -> None:
        if self._in_head:
            self._arm_header_deadline()  # the first bytes of a next request on this connection
            if self._head_too_long(data):
                self._refuse_head()
                return
        super().data_received(data)

    def _count_head(self, n_bytes: int) -> None:
        self._head_bytes += n_bytes
        if self._head_bytes > MAX_HEADER_BYTES:
            self._head_refused = True
            raise _HeadTooLarge

    def on_message_begin(self) -> None:
        super().on_message_begin()
        self._in_head = True
        self._head_bytes = 0
        # a request has begun: no keep-alive timer while it is read and answered (one armed
        # by an early answer before it, in the same read, would otherwise still run)
        self._unset_keepalive_if_required()

    def on_url(self, url: bytes) -> None:
        self._count_head(len(url))
        super().on_url(url)

    def on_header(self, name: bytes, value: bytes) -> None:
        self._count_head(len(name) + len(value) + 4)  # "name: value\r\n"
        super().on_header(name, value)

    def on_headers_complete(self) -> None:
        self._in_head = False
        self._head = b""
        self._disarm_header_deadline()
        early = self.early
        if early is not None:
            kind = self._plain_request(early)
            if kind == "GET" and self._answer_early(200, self._early_call(early.state)):
                return
            if kind == "PUT":  # decided once the body is whole (`on_message_complete`)
                self._early_body = []
                return
        super().on_headers_complete()

    def on_body(self, body: bytes) -> None:
        if self._early_body is not None:  # at most `max_body_bytes`: its Content-Length
            self._early_body.append(body)
            return
        super().on_body(body)

    def on_message_complete(self) -> None:
        if self._early_body is not None:  # a plain PUT, whole: answered here or handed on
            body = b"".join(self._early_body)
            self._early_body = None
            early = self.early
            answer = self._early_call(early.target, body)  # type: ignore[union-attr]
            if not self._answer_early(202, answer):
                self._hand_over(body, whole=True)
        elif self._answered_early:  # no cycle was made for it: nothing more to do
            self._answered_early = False
        else:
            super().on_message_complete()
        self._in_head = True

    def data_received(self, data: bytes) -> None:
        self._guarded_data_received(data)
        if self._early_body is not None:  # a plain PUT's body not whole in this read
            body = b"".join(self._early_body)
            self._early_body = None
            if not self.transport.is_closing():  # (not after a 400 or 431)
                self._hand_over(body, whole=False)  # the app reads (and times) the rest

    def _hand_over(self, body: bytes, whole: bool) -> None:
        """Give a PUT held back for an early answer to the app, as uvicorn would have from
        its head on: the request cycle and its task, the body so far, its end if whole."""
        super().on_headers_complete()
        if body:
            super().on_body(body)
        if whole:
            super().on_message_complete()

    def _plain_request(self, early: EarlyAnswer) -> str | None:
        """`"GET"` or `"PUT"` when the request whose head was just parsed is one `early` may
        answer (module doc), else None: the app's."""
        url = self.url
        if url == early.state_target:
            method = b"GET"
        elif url == early.target_target:
            method = b"PUT"
        else:
            return None
        parser = self.parser
        if (
            parser.get_method() != method
            or parser.get_http_version() != "1.1"
            or not parser.should_keep_alive()
            or parser.should_upgrade()
        ):
            return None
        cycle = self.cycle
        if (
            (cycle is not None and not cycle.response_complete)
            or self.pipeline
            or self.flow.write_paused
            or self.transport.is_closing()
            or self.limit_concurrency is not None
            or time.monotonic() >= getattr(self, "deadline", math.inf)  # retiring (uvicorn)
        ):
            return None
        lengths = []
        for name, value in self.headers:
            if name == b"content-length":
                lengths.append(value)
            elif name in (b"transfer-encoding", b"expect"):
                return None
        if method == b"GET":
            return "GET" if not lengths else None
        if len(lengths) != 1 or not lengths[0].isdigit():
            return None
        return "PUT" if int(lengths[0]) <= early.max_body_bytes else None

    def _early_call(self, fn, *args) -> bytes | None:
        try:
            return fn(self.headers, *args)
        except Exception:  # a bug: the app answers (its 500, if the route fails the same)
            logger.exception("the early answer of %s failed", self.url.decode("latin-1"))
            return None

    def _answer_early(self, status: int, body: bytes | None) -> bool:
        """Write the response `body` (None: False, nothing written) as uvicorn's request
        cycle and `on_response_complete` would for the app's JSON answer."""
        if body is None:
            return False
        out = [STATUS_LINE[status]]
        for name, value in self.server_state.default_headers:
            out += (name, b": ", value, b"\r\n")
        out += (b"content-length: %d\r\ncontent-type: application/json\r\n\r\n" % len(body), body)
        self.transport.write(b"".join(out))
        self._answered_early = status == 200  # a GET: its message is not yet complete
        self.server_state.total_requests += 1
        self.timeout_keep_alive_task = self.loop.call_later(
            self.timeout_keep_alive, self.timeout_keep_alive_handler
        )
        return True

    def send_400_response(self, msg: str) -> None:
        if self._head_refused:  # our callback's exception, reported by the parser
            self._refuse_head()
            return
        super().send_400_response(msg)


HttpImplementation = Literal["httptools", "h11"]
PROTOCOLS: dict[str, type] = {"httptools": GuardedHttpToolsProtocol, "h11": GuardedH11Protocol}
"""The HTTP/1.1 protocol classes `uvicorn_config` serves with, by name."""


def uvicorn_config(
    app,
    host: str,
    port: int,
    *,
    log_level: str = "warning",
    http: HttpImplementation = "httptools",
) -> uvicorn.Config:
    """The uvicorn configuration `serve` runs the API with (and the tests run it with).

    Args:
        app: the ASGI application (`create_app`); one with an `EarlyState` on its state
            (`app.state.early_state`) has the plain success of GET /state and PUT /target
            answered by the protocol (httptools only; module doc).
        host: interface to bind.
        port: TCP port (0: any free one).
        log_level: uvicorn's log level.
        http: the HTTP parser: "httptools" (C, the default) or "h11" (pure Python); both
            with the limits of this module.
    """
    protocol = PROTOCOLS[http]
    early = getattr(getattr(app, "state", None), "early_state", None)
    if early is not None and http == "httptools":
        protocol = type(protocol.__name__, (protocol,), {"early": early})
    return uvicorn.Config(
        app,
        host=host,
        port=port,
        log_level=log_level,
        http=protocol,
        h11_max_incomplete_event_size=MAX_HEADER_BYTES,
        timeout_keep_alive=KEEP_ALIVE_TIMEOUT_S,
        access_log=False,  # at log level warning it would never print, yet cost every request
    )
