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
"""

from __future__ import annotations

import asyncio
from typing import Literal

import h11
import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol
from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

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

    _in_head = True  # the parser has not yet completed the head of the next request
    _head_bytes = 0  # the current head's URL and header bytes as parsed
    _head_refused = False

    def _awaiting_head(self) -> bool:
        return self._in_head

    def _head_started(self) -> bool:
        return bool(self._head) or self._head_bytes > 0

    def data_received(self, data: bytes) -> None:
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
        super().on_headers_complete()

    def on_message_complete(self) -> None:
        super().on_message_complete()
        self._in_head = True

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
        app: the ASGI application (`create_app`).
        host: interface to bind.
        port: TCP port (0: any free one).
        log_level: uvicorn's log level.
        http: the HTTP parser: "httptools" (C, the default) or "h11" (pure Python); both
            with the limits of this module.
    """
    return uvicorn.Config(
        app,
        host=host,
        port=port,
        log_level=log_level,
        http=PROTOCOLS[http],
        h11_max_incomplete_event_size=MAX_HEADER_BYTES,
        timeout_keep_alive=KEEP_ALIVE_TIMEOUT_S,
        access_log=False,  # at log level warning it would never print, yet cost every request
    )
