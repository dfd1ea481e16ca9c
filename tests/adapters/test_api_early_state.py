"""The protocol's early answer of GET /state is the route's, byte for byte, over a socket.

Two real uvicorn servers in threads of the test process, each under `uvicorn_config` (what
`serve` runs): one serving `create_app()` (the fast path on: its protocol answers the plain
GET /state itself, `EarlyState`), one serving `create_app(fast_path=False)` (FastAPI's routes
answer everything), over identical controller fakes with one fixed status and a fixed clock.
Each request is sent to both as raw bytes and the raw answers are compared, less uvicorn's
`date` header (the second it is sent in). `EarlyState.answered` says which requests the
protocol answered itself, so that a comparison is known to cover it, or known not to.
"""

from __future__ import annotations

import json
import re
import socket
import threading
import time

import pytest
import uvicorn
from test_api import TOKEN
from test_api_fast_path import BASE_STATUS, ROBOT, StaticPort, clock

from cram_teleop.adapters.api import create_app
from cram_teleop.adapters.api.fast_path import EarlyState
from cram_teleop.adapters.api.http_server import (
    KEEP_ALIVE_TIMEOUT_S,
    MAX_HEADER_BYTES,
    GuardedH11Protocol,
    uvicorn_config,
)
from cram_teleop.adapters.api.security import MAX_BODY_BYTES
from cram_teleop.control.lease import ControlLease
from cram_teleop.testing import free_port

GIVE_UP_S = 20.0  # a test never waits longer than this for an answer
LOAD_MARGIN_S = 3.0  # scheduling delay allowed on a shared 2-core machine
CLOSE_WINDOW_S = 1.0
"""How long `exchange` waits for the server's close after its last answer. A server that
closes does it in the same step as that answer's write (the transport closes once its small
buffer is written), so the FIN is in the client's socket with or right after the answer and
only loopback delivery remains: any window far above that will do, and it must end before
the keep-alive timer could close a connection the server meant to keep."""
assert CLOSE_WINDOW_S < KEEP_ALIVE_TIMEOUT_S
AUTH_LINE = f"Authorization: Bearer {TOKEN}\r\n".encode()
GET_STATE = b"GET /api/v1/state HTTP/1.1\r\nHost: 127.0.0.1\r\n" + AUTH_LINE + b"\r\n"
DATE_LINE = re.compile(rb"\r\ndate: [^\r]*")


class Served:
    """`create_app` over a `StaticPort` under `uvicorn_config`, in a thread."""

    def __init__(self, fast_path: bool) -> None:
        self.port_fake = StaticPort(BASE_STATUS)
        self.lease = ControlLease(idle_timeout_s=3.0)  # any: the fixed clock never expires it
        self.app = create_app(
            client=self.port_fake,
            lease=self.lease,
            token=TOKEN,
            robot=ROBOT,
            clock=clock,
            fast_path=fast_path,
        )
        for fn in self.port_fake.listeners:
            fn(self.port_fake.status)  # the status clock: a status received now
        self.port = free_port()
        self.server = uvicorn.Server(uvicorn_config(self.app, "127.0.0.1", self.port))
        self.thread = threading.Thread(target=self.server.run, daemon=True)
        self.thread.start()
        deadline = time.monotonic() + GIVE_UP_S
        while not self.server.started:
            if time.monotonic() > deadline or not self.thread.is_alive():
                raise AssertionError("uvicorn did not start")
            time.sleep(0.05)

    def early_answered(self) -> int:
        early = getattr(self.app.state, "early_state", None)
        return 0 if early is None else early.answered

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=GIVE_UP_S)


@pytest.fixture(scope="module")
def servers():
    """(the server with the early answer, the routes' server)."""
    both = Served(True), Served(False)
    yield both
    for s in both:
        s.stop()


def read_answer(
    s: socket.socket, buffered: bytes = b"", head_only: bool = False
) -> tuple[bytes, bytes]:
    """One whole response read from `s` (its Content-Length; no body when `head_only`: the
    answer to a HEAD), and what was read past it."""
    data = buffered
    while b"\r\n\r\n" not in data:
        chunk = s.recv(65536)
        if not chunk:
            raise AssertionError(f"closed before a whole head: {data[:300]!r}")
        data += chunk
    head, _, rest = data.partition(b"\r\n\r\n")
    length = 0 if head_only else int(re.search(rb"\r\ncontent-length: (\d+)", head).group(1))
    while len(rest) < length:
        chunk = s.recv(65536)
        if not chunk:
            raise AssertionError("closed before the whole body")
        rest += chunk
    return head + b"\r\n\r\n" + rest[:length], rest[length:]


def exchange(port: int, request: bytes, n_answers: int = 1) -> tuple[list[bytes], bool]:
    """Send `request` (one write) on a new connection and read `n_answers` responses, then
    whether the server closed the connection after them (within CLOSE_WINDOW_S)."""
    s = socket.create_connection(("127.0.0.1", port), timeout=GIVE_UP_S)
    try:
        s.sendall(request)
        answers, rest = [], b""
        for _ in range(n_answers):
            answer, rest = read_answer(s, rest, head_only=request.startswith(b"HEAD "))
            answers.append(answer)
        assert rest == b"", rest[:200]
        s.settimeout(CLOSE_WINDOW_S)
        try:
            closed = s.recv(1) == b""
        except TimeoutError:
            closed = False
        except ConnectionResetError:
            closed = True
    finally:
        s.close()
    return answers, closed


def without_date(answer: bytes) -> bytes:
    assert len(DATE_LINE.findall(answer)) == 1, answer[:300]
    return DATE_LINE.sub(b"", answer)


def both(servers, request: bytes, n_answers: int = 1) -> tuple[list[bytes], int]:
    """The request sent to both servers: the early one's answers (less the date), and how
    many of them its protocol answered itself; both servers' answers and closing equal."""
    early, routes = servers
    for s in servers:  # each exchange from a free lease (the fixed clock never expires one)
        holder = s.lease.holder(clock())
        if holder is not None:
            s.lease.release(holder, clock())
    before = early.early_answered()
    (got, closed), (expected, closed_expected) = (
        exchange(s.port, request, n_answers) for s in servers
    )
    assert [without_date(a) for a in got] == [without_date(a) for a in expected]
    assert closed == closed_expected
    assert early.port_fake.sent == routes.port_fake.sent
    assert early.lease.holder(clock()) == routes.lease.holder(clock())
    assert routes.early_answered() == 0
    return [without_date(a) for a in got], early.early_answered() - before


def test_the_plain_get_state_is_answered_by_the_protocol_with_the_routes_bytes(servers):
    (answer,), early = both(servers, GET_STATE)
    assert early == 1
    head, _, body = answer.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 200 OK\r\n")
    assert b"\r\ncontent-type: application/json" in head
    state = json.loads(body)
    assert state["tick"] == BASE_STATUS["tick"] and state["fresh"] is True


def test_the_connection_stays_open_for_the_next_request(servers):
    answers, early = both(servers, GET_STATE * 3, n_answers=3)
    assert early == 3
    assert answers[0] == answers[1] == answers[2]


PUT_TARGET = (
    b"PUT /api/v1/target HTTP/1.1\r\nHost: 127.0.0.1\r\n"
    + AUTH_LINE
    + b"Content-Type: application/json\r\nContent-Length: %d\r\n\r\n%s"
)


POSE = json.dumps(BASE_STATUS["ee"]).encode()
PUT_PLAIN = PUT_TARGET % (len(POSE), POSE)
PUT_WAIT = PUT_PLAIN.replace(b"/target ", b"/target?wait=false ")


def status_lines(answers: list[bytes]) -> list[bytes]:
    return [a.split(b"\r\n", 1)[0] for a in answers]


def test_the_plain_put_target_is_answered_by_the_protocol_with_the_routes_bytes(servers):
    early, _ = servers
    sent = len(early.port_fake.sent)
    (answer,), n_early = both(servers, PUT_PLAIN)
    assert n_early == 1
    assert status_lines([answer]) == [b"HTTP/1.1 202 Accepted"]
    assert early.port_fake.sent[sent:] == [(BASE_STATUS["ee"], "api")]  # sent once


def test_pipelined_requests_are_answered_in_order(servers):
    """GET, PUT with a query (answered by the app, in a task), GET, PUT, in one write: the
    requests after the app's wait for its answer (they go to the app too); the first GET is
    the protocol's."""
    request = GET_STATE + PUT_WAIT + GET_STATE + PUT_PLAIN
    answers, early = both(servers, request, n_answers=4)
    assert early == 1
    assert status_lines(answers) == [b"HTTP/1.1 200 OK", b"HTTP/1.1 202 Accepted"] * 2
    answers, early = both(servers, GET_STATE + PUT_PLAIN + GET_STATE, n_answers=3)
    assert early == 3


def test_a_put_whose_body_comes_in_a_later_read_is_the_apps(servers):
    """The head and the first bytes of the body, then the rest 0.3 s later: the protocol
    hands the request to the app at the end of the first read, and the middleware's fast path
    answers it (the same bytes as the route's)."""
    results = []
    for s in servers:
        before = s.early_answered()
        sock = socket.create_connection(("127.0.0.1", s.port), timeout=GIVE_UP_S)
        try:
            sock.sendall(PUT_PLAIN[:-5])
            time.sleep(0.3)
            sock.sendall(PUT_PLAIN[-5:])
            answer, rest = read_answer(sock)
            assert rest == b""
        finally:
            sock.close()
        results.append((without_date(answer), s.early_answered() - before))
    (got, early), (expected, _) = results
    assert got == expected and early == 0
    assert status_lines([got]) == [b"HTTP/1.1 202 Accepted"]
    assert servers[0].port_fake.sent == servers[1].port_fake.sent


def put_with(body: bytes, extra: bytes = b"") -> bytes:
    """A PUT /target with this body, and `extra` header lines."""
    head = PUT_TARGET.split(b"Content-Length")[0] + extra
    return head + b"Content-Length: %d\r\n\r\n" % len(body) + body


NESTED = b'{"position": [0.5, 0.5, 1.0], "wxyz": [1, 0, 0, 0], "x": ' + b"[" * 40 + b"]" * 40 + b"}"


@pytest.mark.parametrize(
    "request_bytes",
    [
        PUT_WAIT,
        PUT_PLAIN.replace(b"HTTP/1.1", b"HTTP/1.0"),
        PUT_PLAIN.replace(b"\r\n\r\n", b"\r\nConnection: close\r\n\r\n", 1),
        PUT_PLAIN.replace(AUTH_LINE, b""),
        PUT_PLAIN.replace(TOKEN.encode(), b"wrong"),
        PUT_PLAIN.replace(b"application/json", b"application/json; charset=utf-8"),
        PUT_PLAIN.replace(b"application/json", b"text/plain"),
        put_with(POSE, b"X-Client-Id: ui\r\n"),
        put_with(POSE, b"X-Client-Id: not a valid id!\r\n"),
        put_with(b'{"position": [0.5, 0.5], "wxyz": [1, 0, 0, 0]}'),
        put_with(b'{"position": [0.5, 0.5, 1.0], "wxyz": [2, 0, 0, 0]}'),
        put_with(b'{"position": [0.5, 0.5, 1.0], '),
        put_with(b'{"position": [0.5, 0.5, 1.0], "wxyz": [1, 0, 0, 0], "a": "\xff"}'),
        put_with(NESTED),
        put_with(b'{"position": [0.5, 0.5, 1.0], "wxyz": [1, 0, 0, 0], "n": ' + b"1" * 5000 + b"}"),
        put_with(b" " * (MAX_BODY_BYTES + 1)),
    ],
    ids=[
        "query",
        "http-1.0",
        "connection-close",
        "no-token",
        "wrong-token",
        "charset",
        "text-plain",
        "client-id",
        "bad-client-id",
        "short-position",
        "not-unit",
        "truncated-json",
        "not-utf8",
        "nested-too-deep",
        "long-integer",
        "too-large",
    ],
)
def test_other_puts_are_the_apps_and_the_same(servers, request_bytes):
    _, early = both(servers, request_bytes)
    assert early == (1 if b"X-Client-Id: ui" in request_bytes else 0)


def test_a_put_while_another_holds_the_lease_is_the_routes_409(servers):
    first = put_with(POSE, b"X-Client-Id: someone-else\r\n")
    answers, early = both(servers, first + PUT_PLAIN, n_answers=2)
    assert early == 1  # the first takes the lease; the second is refused by the route
    answer = answers[1]
    assert status_lines([answer]) == [b"HTTP/1.1 409 Conflict"]


@pytest.mark.parametrize(
    "request_bytes",
    [
        GET_STATE.replace(b"/state ", b"/state?x=1 "),
        GET_STATE.replace(b"/state ", b"/./state "),
        GET_STATE.replace(b"/state ", b"/%73tate "),
        GET_STATE.replace(b"HTTP/1.1", b"HTTP/1.0"),
        GET_STATE.replace(b"\r\n\r\n", b"\r\nConnection: close\r\n\r\n"),
        GET_STATE.replace(b"\r\n\r\n", b"\r\nContent-Length: 0\r\n\r\n"),
        GET_STATE.replace(b"\r\n\r\n", b"\r\nExpect: 100-continue\r\n\r\n"),
        GET_STATE.replace(b"\r\n\r\n", b"\r\nConnection: upgrade\r\nUpgrade: h2c\r\n\r\n"),
        GET_STATE.replace(AUTH_LINE, b""),
        GET_STATE.replace(TOKEN.encode(), b"wrong"),
        GET_STATE.replace(b"Bearer ", b"Basic "),
        GET_STATE.replace(AUTH_LINE, AUTH_LINE * 2),
        GET_STATE.replace(b"GET ", b"HEAD "),
        GET_STATE.replace(b"GET ", b"POST "),
        GET_STATE.replace(b"/state ", b"/state/ "),
    ],
    ids=[
        "query",
        "dot-segment",
        "percent-encoded",
        "http-1.0",
        "connection-close",
        "content-length",
        "expect",
        "upgrade",
        "no-token",
        "wrong-token",
        "basic",
        "two-authorizations",
        "head",
        "post",
        "trailing-slash",
    ],
)
def test_other_requests_are_left_to_the_app(servers, request_bytes):
    _, early = both(servers, request_bytes)
    assert early == 0


def test_accepted_token_spellings_are_the_routes(servers):
    """The token dependency's own leniencies (the scheme's case, spaces around the token),
    taken by the protocol as by the route."""
    for auth in (f"bearer {TOKEN}", f"Bearer  {TOKEN}", f"Bearer {TOKEN}   "):
        request = GET_STATE.replace(AUTH_LINE, f"Authorization: {auth}\r\n".encode())
        _, early = both(servers, request)
        assert early == 1, auth


def test_an_oversized_head_of_get_state_gets_431_not_an_answer(servers):
    pad = b"X-Pad: " + b"a" * MAX_HEADER_BYTES + b"\r\n"
    request = GET_STATE.replace(AUTH_LINE, AUTH_LINE + pad)
    early, _ = servers
    before = early.early_answered()
    s = socket.create_connection(("127.0.0.1", early.port), timeout=GIVE_UP_S)
    try:
        s.sendall(request)
        reply = b""
        while chunk := s.recv(65536):
            reply += chunk
    finally:
        s.close()
    assert reply.startswith(b"HTTP/1.1 431"), reply[:200]
    assert early.early_answered() == before


def test_an_idle_connection_is_closed_at_the_keep_alive_timeout_after_an_early_answer(servers):
    early, _ = servers
    before = early.early_answered()
    s = socket.create_connection(("127.0.0.1", early.port), timeout=GIVE_UP_S)
    try:
        s.sendall(GET_STATE)
        read_answer(s)
        answered_at = time.monotonic()
        assert early.early_answered() == before + 1
        s.settimeout(KEEP_ALIVE_TIMEOUT_S + GIVE_UP_S)
        assert s.recv(1) == b""  # closed by the server, nothing sent
        closed_after = time.monotonic() - answered_at
    finally:
        s.close()
    # the server arms its timer as it writes the answer, before the client reads it: the
    # client's delay in between (a scheduling delay) is all that can make it look early
    lo, hi = KEEP_ALIVE_TIMEOUT_S - LOAD_MARGIN_S, KEEP_ALIVE_TIMEOUT_S + LOAD_MARGIN_S
    assert lo <= closed_after <= hi


def test_only_the_httptools_protocol_of_an_app_with_the_fast_path_answers_early():
    port = StaticPort(BASE_STATUS)
    kwargs = {"client": port, "lease": ControlLease(3.0), "token": TOKEN, "robot": ROBOT}
    app = create_app(**kwargs)
    assert isinstance(app.state.early_state, EarlyState)
    assert uvicorn_config(app, "127.0.0.1", 0).http.early is app.state.early_state
    assert uvicorn_config(app, "127.0.0.1", 0, http="h11").http is GuardedH11Protocol
    routes_only = create_app(**kwargs, fast_path=False)
    assert uvicorn_config(routes_only, "127.0.0.1", 0).http.early is None


def test_many_pipelined_gets_to_a_client_that_does_not_read_are_all_answered_in_order(servers):
    """20000 GETs (about 30 MB of answers) in one stream, read only after 1 s: the early
    answers stop when the write buffer passes its high-water mark (the app answers, with
    uvicorn's back-pressure), then resume; every answer arrives, whole and in order."""
    early, _ = servers
    n = 20000
    before = early.early_answered()
    s = socket.create_connection(("127.0.0.1", early.port), timeout=GIVE_UP_S)
    try:
        sender = threading.Thread(target=s.sendall, args=(GET_STATE * n,), daemon=True)
        sender.start()
        time.sleep(1.0)
        answers, rest = [], b""
        for _ in range(n):
            answer, rest = read_answer(s, rest)
            answers.append(without_date(answer))
        sender.join(GIVE_UP_S)
        assert rest == b""
    finally:
        s.close()
    assert set(answers) == {answers[0]}  # the fixed status: every answer the same
    assert answers[0].startswith(b"HTTP/1.1 200 OK\r\n")
    answered = early.early_answered() - before
    assert 0 < answered < n  # both: the protocol's answers and, once paused, the app's
