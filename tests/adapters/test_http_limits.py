"""What a connection may send before the app runs, against a real `serve` on 127.0.0.1.

Raw sockets for what no HTTP client does on purpose: oversized headers, headers dripped a
byte at a time, a body that stalls. Every check is bounded in time and count; the deadlines
asserted are the documented ones (a requirement), with a margin for a loaded machine.
"""

from __future__ import annotations

import json
import socket
import time

import httpx
import pytest
from websockets.sync.client import connect

from cram_teleop.adapters.api.http_server import HEADER_TIMEOUT_S, MAX_HEADER_BYTES
from cram_teleop.adapters.api.security import BODY_TIMEOUT_S

pytestmark = pytest.mark.slow

LOAD_MARGIN_S = 3.0  # scheduling delay allowed on a shared 2-core machine
GIVE_UP_S = 20.0  # a test never waits longer than this for the server to act


def open_socket(server) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", server.api_port), timeout=GIVE_UP_S)
    s.settimeout(GIVE_UP_S)
    return s


def read_until_closed(s: socket.socket) -> bytes:
    """Everything the server sends until it closes (or a reset), bounded by the timeout."""
    out = b""
    try:
        while chunk := s.recv(65536):
            out += chunk
    except (ConnectionResetError, TimeoutError):
        pass
    return out


def test_headers_over_the_limit_get_431_and_the_connection_is_closed(cram_server):
    s = open_socket(cram_server)
    try:
        head = b"GET /api/v1/health HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Big: "
        sent = 0
        try:  # the issue sent 16 MB; 1 MiB is enough to see the server stop reading
            for _ in range(64):
                s.sendall(head if sent == 0 else b"a" * 16384)
                sent += 16384
        except (BrokenPipeError, ConnectionResetError):
            pass  # the server closed while we were still sending: it stopped reading
        reply = read_until_closed(s)
    finally:
        s.close()
    assert reply.startswith(b"HTTP/1.1 431"), reply[:200]
    assert f"{MAX_HEADER_BYTES}".encode() in reply


def test_a_whole_oversized_head_in_one_read_gets_431(cram_server):
    """A 100 KB header sent at once: h11's own limit only sees heads still incomplete in its
    buffer, so a head that arrives whole (as an ordinary client sends it) must be caught
    before it is parsed. Over a real socket, one sendall on loopback."""
    s = open_socket(cram_server)
    try:
        head = (
            b"GET /api/v1/health HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Big: "
            + b"a" * (MAX_HEADER_BYTES * 6)
            + b"\r\n\r\n"
        )
        try:
            s.sendall(head)
        except (BrokenPipeError, ConnectionResetError):
            pass
        reply = read_until_closed(s)
    finally:
        s.close()
    assert reply.startswith(b"HTTP/1.1 431"), reply[:200]


def test_headers_under_the_limit_are_served(cram_server):
    r = httpx.get(
        cram_server.url + "/api/v1/health",
        headers={"X-Padding": "a" * (MAX_HEADER_BYTES // 2)},
        timeout=10,
    )
    assert r.status_code == 200


def test_dripped_headers_are_cut_off_at_the_deadline_before_authentication(cram_server):
    s = open_socket(cram_server)
    try:
        t0 = time.monotonic()
        s.sendall(b"GET /api/v1/state HTTP/1.1\r\nHost: 127.0.0.1\r\n")  # no token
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
    assert reply == b"" or reply.startswith(b"HTTP/1.1 408"), reply[:200]


def test_an_idle_connection_is_closed_at_the_header_deadline(cram_server):
    s = open_socket(cram_server)
    try:
        t0 = time.monotonic()
        reply = read_until_closed(s)
        closed_after = time.monotonic() - t0
    finally:
        s.close()
    assert closed_after <= HEADER_TIMEOUT_S + LOAD_MARGIN_S
    assert not reply.startswith(b"HTTP/1.1 2"), reply[:200]


def test_a_stalled_body_gets_408_before_authentication(cram_server):
    s = open_socket(cram_server)
    try:
        t0 = time.monotonic()
        s.sendall(
            b"PATCH /api/v1/config HTTP/1.1\r\nHost: 127.0.0.1\r\n"
            b"Content-Type: application/json\r\nContent-Length: 100\r\n\r\n"
            b'{"lambda_'  # 9 of 100 bytes, then nothing; and no token
        )
        reply = read_until_closed(s)
        closed_after = time.monotonic() - t0
    finally:
        s.close()
    assert reply.startswith(b"HTTP/1.1 408"), reply[:200]
    assert b"request body not received" in reply
    assert closed_after <= BODY_TIMEOUT_S + LOAD_MARGIN_S


@pytest.fixture
def http(cram_server):
    with httpx.Client(
        base_url=cram_server.url + "/api/v1",
        headers={"Authorization": f"Bearer {cram_server.token}"},
        timeout=15.0,
    ) as client:
        yield client


@pytest.mark.parametrize(
    ("body", "reason"),
    [
        ('{"lambda_max": 1' + "0" * 4999 + "}", "more than 4300 digits"),
        ("[" * 100_000 + "]" * 100_000, "nested deeper than 32"),
        ('{"position": ' + "[" * 40 + "]" * 40 + "}", "nested deeper than 32"),
    ],
    ids=["5000-digit-integer", "100000-deep", "40-deep"],
)
def test_unparsable_json_is_422_with_the_reason(http, body, reason):
    for method, path in (("PATCH", "/config"), ("PUT", "/target")):
        r = http.request(
            method, path, content=body[:65536], headers={"Content-Type": "application/json"}
        )
        assert r.status_code == 422, (path, r.text[:300])
        assert reason in r.json()["message"], r.text[:300]


def test_a_websocket_message_nested_1000_deep_is_a_422_message_and_the_socket_stays_open(
    cram_server,
):
    uri = f"ws://127.0.0.1:{cram_server.api_port}/api/v1/stream?rate=1&token={cram_server.token}"
    with connect(uri, open_timeout=10, max_queue=None) as ws:
        assert json.loads(ws.recv(timeout=10))["type"] == "hello"
        for message in (
            "[" * 1000 + "]" * 1000,
            '{"type": "twist", "linear": 1' + "0" * 5000 + "}",
        ):
            ws.send(message)
            errors = []
            deadline = time.monotonic() + 10
            while not errors and time.monotonic() < deadline:
                m = json.loads(ws.recv(timeout=10))
                errors = [m] if m["type"] == "error" else []
            assert errors and errors[0]["status"] == 422, errors
            assert "malformed JSON" in errors[0]["detail"]
        ws.send(json.dumps({"type": "heartbeat", "extra": 1}))  # still read and answered
        deadline = time.monotonic() + 10
        m = {}
        while m.get("type") != "error" and time.monotonic() < deadline:
            m = json.loads(ws.recv(timeout=10))
        assert m.get("status") == 422 and "extra" in m["detail"]
