"""Serving the API with uvicorn: limits on what a connection may send before the app runs.

uvicorn's defaults read request headers of any size (its httptools parser has no limit) and
wait for them for ever: a client that drips its headers a byte at a time, or sends 16 MB of
them, holds a connection and memory before authentication can refuse it. `uvicorn_config`
serves with h11 and `GuardedH11Protocol`:

* the request line and headers may take at most `MAX_HEADER_BYTES` (else 431, closed);
* they must arrive within `HEADER_TIMEOUT_S` of the request's first byte, or of the
  connection's opening (else 408 if something came, closed either way);
* an idle keep-alive connection is closed after `KEEP_ALIVE_TIMEOUT_S`.

The body's own deadline (`BODY_TIMEOUT_S`) and size limit are `BodyGuardMiddleware`'s.
"""

from __future__ import annotations

import asyncio

import h11
import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

MAX_HEADER_BYTES = 16 * 1024
"""Largest request line + headers accepted [bytes]."""
HEADER_TIMEOUT_S = 5.0
"""A request's line and headers must arrive whole within this long [s]."""
KEEP_ALIVE_TIMEOUT_S = 5
"""An idle keep-alive connection is closed after this long [s] (uvicorn takes an int)."""


def _raw_response(status: int, reason: str, detail: str) -> bytes:
    body = detail.encode()
    head = (
        f"HTTP/1.1 {status} {reason}\r\ncontent-type: text/plain; charset=utf-8\r\n"
        f"content-length: {len(body)}\r\nconnection: close\r\n\r\n"
    )
    return head.encode("ascii") + body


class GuardedH11Protocol(H11Protocol):
    """uvicorn's h11 protocol with a deadline on the request headers and a 431 for too many.

    The deadline starts when the connection opens and again at the first byte of each later
    request on it; it ends when h11 has the whole request head.
    """

    _header_timer: asyncio.TimerHandle | None = None
    _head = b""  # the current request's head so far, while it is incomplete

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm_header_deadline()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm_header_deadline()
        super().connection_lost(exc)

    def data_received(self, data: bytes) -> None:
        if self.conn.their_state is h11.IDLE:
            self._arm_header_deadline()  # the first bytes of a next request on this connection
            if self._head_too_long(data):
                self._close_with(
                    431,
                    "Request Header Fields Too Large",
                    f"request headers exceed {MAX_HEADER_BYTES} bytes",
                )
                return
        super().data_received(data)
        if self.conn.their_state is not h11.IDLE:
            self._disarm_header_deadline()

    def _head_too_long(self, data: bytes) -> bool:
        """Whether the request head arriving in `data` (with what came before it) is over
        `MAX_HEADER_BYTES`. h11's own limit applies only to a head still incomplete in its
        buffer: a whole 100 KB head that arrives in one read would be parsed."""
        head = self._head + data
        end = head.find(b"\r\n\r\n")
        if end == -1:
            too_long = len(head) > MAX_HEADER_BYTES
            self._head = b"" if too_long else head
            return too_long
        self._head = b""
        return end + 4 > MAX_HEADER_BYTES

    def send_400_response(self, msg: str) -> None:
        if len(self.conn.trailing_data[0]) > MAX_HEADER_BYTES:  # h11's "buffer too long"
            self._close_with(
                431,
                "Request Header Fields Too Large",
                f"request headers exceed {MAX_HEADER_BYTES} bytes",
            )
            return
        super().send_400_response(msg)

    def _arm_header_deadline(self) -> None:
        if self._header_timer is None:
            self._header_timer = self.loop.call_later(HEADER_TIMEOUT_S, self._headers_late)

    def _disarm_header_deadline(self) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None

    def _headers_late(self) -> None:
        self._header_timer = None
        if self.transport.is_closing() or self.conn.their_state is not h11.IDLE:
            return
        if self.conn.trailing_data[0]:
            detail = f"request headers not received within {HEADER_TIMEOUT_S:g} s"
            self._close_with(408, "Request Timeout", detail)
        else:
            self.transport.close()

    def _close_with(self, status: int, reason: str, detail: str) -> None:
        self.transport.write(_raw_response(status, reason, detail))
        self.transport.close()


def uvicorn_config(app, host: str, port: int, *, log_level: str = "warning") -> uvicorn.Config:
    """The uvicorn configuration `serve` runs the API with (and the tests run it with).

    Args:
        app: the ASGI application (`create_app`).
        host: interface to bind.
        port: TCP port (0: any free one).
        log_level: uvicorn's log level.
    """
    return uvicorn.Config(
        app,
        host=host,
        port=port,
        log_level=log_level,
        http=GuardedH11Protocol,
        h11_max_incomplete_event_size=MAX_HEADER_BYTES,
        timeout_keep_alive=KEEP_ALIVE_TIMEOUT_S,
    )
