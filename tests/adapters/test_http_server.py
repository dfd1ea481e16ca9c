"""The header limits of `http_server`, under each HTTP implementation `uvicorn_config` offers.

A real uvicorn server in a thread of the test process (`uvicorn_config`, the configuration
`serve` runs with), serving a minimal ASGI app that echoes the size of the body it read: the
limits are the protocol's, before any app runs. Raw sockets, to send what no HTTP client
sends on purpose. `test_http_limits.py` checks the same against a real `serve` (the default
implementation) with the whole API behind it.
"""

from __future__ import annotations

import socket
import threading
import time

import pytest
import uvicorn

from cram_teleop.adapters.api.http_server import (
    HEADER_TIMEOUT_S,
    MAX_HEADER_BYTES,
    PROTOCOLS,
    uvicorn_config,
)
from cram_teleop.testing import free_port

LOAD_MARGIN_S = 3.0  # scheduling delay allowed on a shared 2-core machine
GIVE_UP_S = 20.0  # a test never waits longer than this for the server to act


async def echo_length(scope, receive, send) -> None:
    """200 with the number of body bytes received, as text."""
    if scope["type"] != "http":
        return
    n = 0
    while True:
        message = await receive()
        n += len(message.get("body", b""))
        if not message.get("more_body", False):
            break
    body = str(n).encode()
    await send(
        {
            "type": "http.response.start",
            "status": 200,
            "headers": [(b"content-type", b"text/plain"), (b"content-length", b"%d" % len(body))],
        }
    )
    await send({"type": "http.response.body", "body": body})


@pytest.fixture(params=sorted(PROTOCOLS), scope="module")
def server_port(request):
    """The port of a uvicorn server with `request.param`'s protocol; stopped at the end."""
    port = free_port()
    server = uvicorn.Server(uvicorn_config(echo_length, "127.0.0.1", port, http=request.param))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30.0
    while not server.started:
        if time.monotonic() > deadline or not thread.is_alive():
            raise AssertionError("uvicorn did not start")
        time.sleep(0.05)
    yield port
    server.should_exit = True
    thread.join(timeout=10)


def exchange(port: int, *chunks: bytes) -> bytes:
    """Send `chunks` (one sendall each), then read until the server closes; everything read.

    A send that fails because the server has already closed ends the sending.
    """
    s = socket.create_connection(("127.0.0.1", port), timeout=GIVE_UP_S)
    out = b""
    try:
        s.settimeout(GIVE_UP_S)
        try:
            for chunk in chunks:
                s.sendall(chunk)
        except (BrokenPipeError, ConnectionResetError):
            pass
        try:
            while data := s.recv(65536):
                out += data
        except (ConnectionResetError, TimeoutError):
            pass
    finally:
        s.close()
    return out


def head_of(n_bytes: int, close: bool = True) -> bytes:
    """A GET request head of exactly `n_bytes` bytes (line, headers and the empty line)."""
    start = b"GET /x HTTP/1.1\r\nHost: 127.0.0.1\r\n"
    if close:
        start += b"Connection: close\r\n"
    pad = n_bytes - len(start) - len(b"X-Pad: \r\n\r\n")
    assert pad >= 0
    return start + b"X-Pad: " + b"a" * pad + b"\r\n\r\n"


def test_a_head_of_exactly_the_limit_is_served(server_port):
    reply = exchange(server_port, head_of(MAX_HEADER_BYTES))
    assert reply.startswith(b"HTTP/1.1 200"), reply[:200]


def test_a_head_one_byte_over_the_limit_in_one_read_gets_431(server_port):
    reply = exchange(server_port, head_of(MAX_HEADER_BYTES + 1))
    assert reply.startswith(b"HTTP/1.1 431"), reply[:200]
    assert f"exceed {MAX_HEADER_BYTES} bytes".encode() in reply


def test_a_head_streamed_without_end_gets_431_once_past_the_limit(server_port):
    """1 MiB of one header in 16 KiB writes, never ended: the server stops reading it."""
    start = b"GET /x HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Big: "
    reply = exchange(server_port, start, *([b"a" * 16384] * 64))
    assert reply.startswith(b"HTTP/1.1 431"), reply[:200]


def test_an_oversized_head_after_a_body_in_the_same_read_never_reaches_the_app(server_port):
    """A keep-alive PUT with a 5-byte body, then a request with an oversized head in the
    same write: the connection ends with a 431, and the only answer from the app, if any,
    is the first request's (h11 answers it first; httptools parses both heads in one call,
    refusing the second before the first has run)."""
    first = b"PUT /x HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: 5\r\n\r\nhello"
    reply = exchange(server_port, first + head_of(4 * MAX_HEADER_BYTES))
    answers = reply.split(b"HTTP/1.1 ")[1:]
    assert answers and answers[-1].startswith(b"431"), reply[:400]
    assert len(answers) <= 2, reply[:400]
    for served in answers[:-1]:
        assert served.startswith(b"200") and served.endswith(b"\r\n\r\n5"), served


def test_dripped_headers_are_cut_off_at_the_deadline(server_port):
    s = socket.create_connection(("127.0.0.1", server_port), timeout=GIVE_UP_S)
    try:
        t0 = time.monotonic()
        s.sendall(b"GET /x HTTP/1.1\r\nHost: 127.0.0.1\r\n")
        s.settimeout(0.5)
        reply, closed_at = b"", None
        while time.monotonic() - t0 < GIVE_UP_S:
            try:
                s.sendall(b"X")  # one byte of a header every 0.5 s, never the end
                chunk = s.recv(4096)
            except TimeoutError:
                continue
            except (BrokenPipeError, ConnectionResetError):
                closed_at = time.monotonic()
                break
            reply += chunk
            if not chunk:
                closed_at = time.monotonic()
                break
    finally:
        s.close()
    assert closed_at is not None, f"still open after {GIVE_UP_S} s of dripping"
    assert closed_at - t0 <= HEADER_TIMEOUT_S + LOAD_MARGIN_S
    assert reply.startswith(b"HTTP/1.1 408"), reply[:200]
