"""The fast path of GET /state and PUT /target gives the routes' own answers.

Two apps over two identical controller fakes, one built with the fast path and one without
(`create_app(fast_path=False)`: FastAPI's routes answer everything). Each request goes to
both, and the answers (status, headers, body bytes) and what each sent to its controller
and left in its lease are compared: the app without the fast path is the reference. The
counter of the fast path says which requests it answered itself, so that a comparison is
known to cover the fast path and not only the requests it passes on.
"""

from __future__ import annotations

import asyncio
import copy
import json
import math
import sys

import pytest
from fastapi.testclient import TestClient
from test_api import AUTH, TOKEN, FakeController

from cram_teleop.adapters.api import create_app
from cram_teleop.adapters.api.fast_path import FastPathMiddleware
from cram_teleop.adapters.api.security import MAX_BODY_BYTES
from cram_teleop.control.lease import ControlLease
from cram_teleop.core.inputs import MAX_POSITION_M
from cram_teleop.core.robot import load_robot

ROBOT = load_robot()
NOW_S = 1000.0  # both apps' clock: a fixed time, so that `age_s` is the same in both


def clock() -> float:
    return NOW_S


class StaticPort:
    """The part of `ControllerPort` the two routes use: one fixed status, recorded targets."""

    def __init__(self, status: dict | None) -> None:
        self.status = copy.deepcopy(status)
        self.sent: list[tuple[dict, str]] = []
        self.listeners = []

    def add_status_listener(self, fn) -> None:
        self.listeners.append(fn)

    def send_target(self, pose: dict, source: str) -> None:
        self.sent.append((copy.deepcopy(pose), source))


BASE_STATUS = FakeController(ROBOT).status


class Rig:
    """An app with the fast path and one without, over identical ports and leases."""

    def __init__(self, status: dict | None = BASE_STATUS, token: str = TOKEN) -> None:
        self.ports, self.leases, self.clients = [], [], []
        for fast in (True, False):
            port, lease = StaticPort(status), ControlLease(idle_timeout_s=3.0)
            app = create_app(
                client=port, lease=lease, token=token, robot=ROBOT, clock=clock, fast_path=fast
            )
            for fn in port.listeners:
                fn(port.status)  # the status clock: a status received now
            self.ports.append(port)
            self.leases.append(lease)
            self.clients.append(TestClient(app, base_url="http://127.0.0.1:18000"))
        self.fast_client, self.route_client = self.clients

    def answered(self) -> int:
        """How many requests the fast path has answered itself."""
        layer = self.fast_client.app.middleware_stack
        while not isinstance(layer, FastPathMiddleware):
            layer = layer.app
        return layer.answered

    def both(self, method: str, url: str, **kwargs) -> tuple:
        """The request sent to both apps: (fast path's answer, the route's answer)."""
        return tuple(c.request(method, url, **kwargs) for c in self.clients)

    def assert_same(self, method: str, url: str, **kwargs):
        fast, route = self.both(method, url, **kwargs)
        assert fast.status_code == route.status_code, (fast.text[:300], route.text[:300])
        headers = [dict(r.headers) for r in (fast, route)]
        for h in headers:
            h.pop("date", None)
        assert headers[0] == headers[1]
        assert fast.content == route.content
        self.assert_same_effects()
        return fast

    def assert_same_effects(self) -> None:
        """Both apps sent the same targets and left their leases with the same holder."""
        assert self.ports[0].sent == self.ports[1].sent
        holders = [lease.holder(NOW_S) for lease in self.leases]
        assert holders[0] == holders[1]

    def assert_same_raw(
        self, method: str, path: str, headers: list[tuple[bytes, bytes]], body: bytes = b""
    ) -> tuple[int, list, bytes]:
        """As `assert_same`, with the request given to each app as an ASGI scope: header
        bytes that an HTTP client library would not send as they are (non-ASCII, a newline)."""
        fast, route = (asgi_request(c.app, method, path, headers, body) for c in self.clients)
        assert fast == route, (fast, route)
        self.assert_same_effects()
        return fast


def asgi_request(
    app, method: str, path: str, headers: list[tuple[bytes, bytes]], body: bytes
) -> tuple[int, list, bytes]:
    """One HTTP request straight into an ASGI app: (status, response headers, body)."""
    scope = {
        "type": "http",
        "asgi": {"version": "3.0"},
        "http_version": "1.1",
        "method": method,
        "scheme": "http",
        "path": path,
        "raw_path": path.encode(),
        "query_string": b"",
        "root_path": "",
        "headers": [(b"host", b"127.0.0.1:18000"), *headers],
        "client": ("127.0.0.1", 50000),
        "server": ("127.0.0.1", 18000),
        "state": {},
    }
    if body:
        scope["headers"].append((b"content-length", str(len(body)).encode()))
    incoming = [{"type": "http.request", "body": body, "more_body": False}]
    sent: list[dict] = []

    async def receive() -> dict:
        return incoming.pop(0) if incoming else {"type": "http.disconnect"}

    async def send(message: dict) -> None:
        sent.append(message)

    asyncio.run(app(scope, receive, send))
    start, *rest = sent
    return start["status"], list(start["headers"]), b"".join(m.get("body", b"") for m in rest)


@pytest.fixture
def rig():
    return Rig()


def pose_of(status: dict) -> dict:
    return copy.deepcopy(status["ee"])


STATE = "/api/v1/state"
TARGET = "/api/v1/target"
JSON = {"Content-Type": "application/json"}


@pytest.mark.parametrize(
    ("headers", "query", "fast"),
    [
        (AUTH, "", True),
        ({"Authorization": f"bearer {TOKEN}"}, "", True),  # the scheme in any case
        (AUTH, "?rate=5&x", True),  # the route ignores a query string, so does the fast path
        ({}, "", False),
        ({"Authorization": "Bearer wrong"}, "", False),
        ({"Authorization": f"Basic {TOKEN}"}, "", False),
        # the route strips the credentials (FastAPI's HTTPBearer): accepted by both
        ({"Authorization": f"Bearer  {TOKEN}"}, "", True),
        ({"Authorization": f"Bearer {TOKEN} "}, "", True),
        ({"Authorization": f"Bearer {TOKEN}x"}, "", False),
        ({"Authorization": "Bearer"}, "", False),
        ({"Authorization": f"Bearer{TOKEN}"}, "", False),
    ],
    ids=[
        "token",
        "lower-case-scheme",
        "query",
        "none",
        "wrong",
        "basic",
        "two-spaces",
        "trail",
        "longer",
        "scheme-only",
        "no-space",
    ],
)
def test_get_state_answers_are_the_routes(rig, headers, query, fast):
    r = rig.assert_same("GET", STATE + query, headers=headers)
    assert rig.answered() == int(fast)
    if fast:
        body = r.json()
        assert body["tick"] == BASE_STATUS["tick"] and body["age_s"] == 0.0
        assert body["fresh"] is True


def test_two_authorization_headers_are_left_to_the_route(rig):
    for values in ([f"Bearer {TOKEN}", "Bearer wrong"], ["Bearer wrong", f"Bearer {TOKEN}"]):
        headers = [("Authorization", v) for v in values]
        rig.assert_same("GET", STATE, headers=headers)
    assert rig.answered() == 0


def test_get_state_without_a_status_or_with_a_malformed_one_is_the_routes_503():
    for status in (None, {**BASE_STATUS, "q_command": "not a list"}):
        rig = Rig(status)
        r = rig.assert_same("GET", STATE, headers=AUTH)
        assert r.status_code == 503, r.text
        assert rig.answered() == 0


def test_a_put_target_is_sent_once_with_the_routes_answer(rig):
    pose = pose_of(BASE_STATUS)
    r = rig.assert_same("PUT", TARGET, json=pose, headers=AUTH)
    assert r.status_code == 202 and r.json()["reason"] == "not_waited"
    assert rig.answered() == 1
    ((sent, source),) = rig.ports[0].sent
    assert source == "api" and sent["position"] == pose["position"]
    assert rig.leases[0].holder(NOW_S) == "api"


def test_a_put_target_with_a_client_id_takes_the_lease_for_it(rig):
    rig.assert_same("PUT", TARGET, json=pose_of(BASE_STATUS), headers={**AUTH, "X-Client-Id": "ui"})
    assert rig.answered() == 1
    assert rig.ports[0].sent[0][1] == "ui" and rig.leases[0].holder(NOW_S) == "ui"


def test_a_quaternion_off_unit_is_normalised_as_the_route_does(rig):
    scale = 1.0 + 5e-4  # within QUAT_UNIT_TOLERANCE (1e-3) of a unit norm
    pose = pose_of(BASE_STATUS)
    pose["wxyz"] = [scale * v for v in pose["wxyz"]]
    rig.assert_same("PUT", TARGET, json=pose, headers=AUTH)
    assert rig.answered() == 1
    norm = math.sqrt(sum(v * v for v in rig.ports[0].sent[0][0]["wxyz"]))
    # The normalised quaternion's norm is 1 within (n/2 + 2) u (the norm's rounding, then a
    # division per component; n = 4, u = eps / 2), and recomputing it here adds (n/2 + 1) u
    # (Higham, Accuracy and Stability of Numerical Algorithms, sec. 3.1): 7 u in all.
    assert norm == pytest.approx(1.0, abs=7 * sys.float_info.epsilon / 2)


def _put_cases():
    pose = pose_of(BASE_STATUS)
    good = json.dumps(pose)
    return {
        "no-token": (good, JSON),
        "wrong-token": (good, {**JSON, "Authorization": "Bearer nope"}),
        "bad-client-id": (good, {**JSON, **AUTH, "X-Client-Id": "a b"}),
        "empty-client-id": (good, {**JSON, **AUTH, "X-Client-Id": ""}),
        "text-plain": (good, {"Content-Type": "text/plain", **AUTH}),
        "no-content-type": (good, AUTH),
        "malformed": ('{"position": [0, 0', {**JSON, **AUTH}),
        "empty": ("", {**JSON, **AUTH}),
        "nan": (good.replace(str(pose["position"][0]), "NaN", 1), {**JSON, **AUTH}),
        "extra-field": (json.dumps({**pose, "x": 1}), {**JSON, **AUTH}),
        "string-number": (json.dumps({**pose, "position": ["0.1", 0, 0]}), {**JSON, **AUTH}),
        "not-unit": (json.dumps({**pose, "wxyz": [2.0, 0, 0, 0]}), {**JSON, **AUTH}),
        "array": ("[1, 2]", {**JSON, **AUTH}),
        "latin-1": ('{"position": "\xe9"}'.encode("latin-1"), {**JSON, **AUTH}),
        "infinity": (with_pos("Infinity"), {**JSON, **AUTH}),
        "minus-infinity": (with_pos("-Infinity"), {**JSON, **AUTH}),
        "overflow-to-inf": (with_pos("1e400"), {**JSON, **AUTH}),
        "nan-quaternion": (with_wxyz("[NaN, 0, 0, 0]"), {**JSON, **AUTH}),
        "inf-quaternion": (with_wxyz("[Infinity, 0, 0, 0]"), {**JSON, **AUTH}),
        "zero-quaternion": (with_wxyz("[0, 0, 0, 0]"), {**JSON, **AUTH}),
        "tiny-quaternion": (with_wxyz("[1e-300, 0, 0, 0]"), {**JSON, **AUTH}),
        "three-quaternion": (with_wxyz("[1, 0, 0]"), {**JSON, **AUTH}),
        "out-of-range": (with_pos(repr(MAX_POSITION_M * (1 + 1e-9))), {**JSON, **AUTH}),
        "out-of-range-neg": (with_pos(repr(-2 * MAX_POSITION_M)), {**JSON, **AUTH}),
        "bool-number": (with_pos("true"), {**JSON, **AUTH}),
        "null-number": (with_pos("null"), {**JSON, **AUTH}),
        "four-position": (json.dumps({**pose, "position": [0.1, 0.2, 0.3, 0.4]}), {**JSON, **AUTH}),
        "missing-wxyz": (json.dumps({"position": pose["position"]}), {**JSON, **AUTH}),
        "nested-too-deep": (with_pos("[" * 40 + "]" * 40), {**JSON, **AUTH}),
        "huge-integer": (with_pos("1" * 4301), {**JSON, **AUTH}),
        "not-utf-8": (good.encode("utf-16"), {**JSON, **AUTH}),
        "json-subtype": (good, {"Content-Type": "application/jsonx", **AUTH}),
    }


def with_pos(text: str) -> str:
    """A pose whose first coordinate is the JSON text `text`."""
    pose = pose_of(BASE_STATUS)
    return json.dumps({**pose, "position": ["@", *pose["position"][1:]]}).replace('"@"', text)


def with_wxyz(text: str) -> str:
    """A pose whose quaternion is the JSON text `text`."""
    return json.dumps({**pose_of(BASE_STATUS), "wxyz": "@"}).replace('"@"', text)


@pytest.mark.parametrize("case", sorted(_put_cases()))
def test_a_refused_put_target_is_the_routes_answer(rig, case):
    body, headers = _put_cases()[case]
    r = rig.assert_same("PUT", TARGET, content=body, headers=headers)
    assert 400 <= r.status_code < 500, r.text
    assert rig.answered() == 0 and rig.ports[0].sent == []


def test_a_put_target_with_a_charset_is_passed_on_and_accepted_by_the_route(rig):
    headers = {"Content-Type": "application/json; charset=utf-8", **AUTH}
    r = rig.assert_same("PUT", TARGET, content=json.dumps(pose_of(BASE_STATUS)), headers=headers)
    assert r.status_code == 202
    assert rig.answered() == 0 and len(rig.ports[0].sent) == 1


def test_a_put_target_with_a_query_is_the_routes(rig):
    r = rig.assert_same("PUT", TARGET + "?timeout=40", json=pose_of(BASE_STATUS), headers=AUTH)
    assert r.status_code == 422
    r = rig.assert_same("PUT", TARGET + "?wait=false", json=pose_of(BASE_STATUS), headers=AUTH)
    assert r.status_code == 202
    assert rig.answered() == 0 and len(rig.ports[0].sent) == 1


def test_a_put_target_while_another_holds_the_lease_is_the_routes_409(rig):
    for lease in rig.leases:
        lease.acquire("scene", NOW_S)
    r = rig.assert_same("PUT", TARGET, json=pose_of(BASE_STATUS), headers=AUTH)
    assert r.status_code == 409 and r.json()["holder"] == "scene"
    assert rig.answered() == 0 and rig.ports[0].sent == []


@pytest.mark.parametrize(
    "changes",
    [
        {"enabled": False, "stop_latched": True, "code": "ESTOP", "activity": "STOPPED"},
        {"controller_connected": False},
    ],
    ids=["stopped", "controller-gone"],
)
def test_a_put_target_to_a_controller_that_would_drop_it_is_the_routes(changes):
    rig = Rig({**BASE_STATUS, **changes})
    r = rig.assert_same("PUT", TARGET, json=pose_of(BASE_STATUS), headers=AUTH)
    assert r.status_code in (409, 503), r.text
    assert rig.answered() == 0 and rig.ports[0].sent == []


@pytest.mark.parametrize(
    "position",
    [[1e-5, 0.25, 0.5], [-1e-7, 1e-16, 0.5], [5e-324, 0.0, -0.0], [MAX_POSITION_M, 0, 1]],
    ids=["1e-5", "1e-7", "subnormal", "at-the-bound"],
)
def test_numbers_are_written_as_the_route_writes_them(rig, position):
    """Floats whose JSON text differs between `json.dumps` ("1e-05") and pydantic
    ("0.00001"): the route's response model and the fast path must agree on them."""
    pose = {**pose_of(BASE_STATUS), "position": position}
    r = rig.assert_same("PUT", TARGET, json=pose, headers=AUTH)
    assert r.status_code == 202 and rig.answered() == 1
    assert r.json()["target"]["position"] == position


@pytest.mark.parametrize("ctype", ["Application/JSON", "application/merge-patch+json"])
def test_other_json_content_types_are_the_routes(rig, ctype):
    headers = {"Content-Type": ctype, **AUTH}
    r = rig.assert_same("PUT", TARGET, content=json.dumps(pose_of(BASE_STATUS)), headers=headers)
    assert r.status_code == 202 and rig.answered() == 0 and len(rig.ports[0].sent) == 1


def test_two_content_types_are_left_to_the_route(rig):
    headers = [("Content-Type", "application/json"), ("Content-Type", "text/plain"), *AUTH.items()]
    rig.assert_same("PUT", TARGET, content=json.dumps(pose_of(BASE_STATUS)), headers=headers)
    assert rig.answered() == 0


@pytest.mark.parametrize("extra", [0, 1], ids=["at-the-limit", "one-byte-over"])
def test_the_body_limit_is_the_same(rig, extra):
    """A valid pose padded with spaces to the body limit is taken; one byte more is a 413
    (from BodyGuardMiddleware, before either path), both with a Content-Length and chunked."""
    text = json.dumps(pose_of(BASE_STATUS)).encode()
    body = text + b" " * (MAX_BODY_BYTES - len(text) + extra)
    # a list of chunks: streamed (Transfer-Encoding: chunked), and re-iterable for each app
    for content in (body, [body[: len(body) // 2], body[len(body) // 2 :]]):
        r = rig.assert_same("PUT", TARGET, content=content, headers={**JSON, **AUTH})
        assert r.status_code == (413 if extra else 202), r.text[:200]
    assert rig.answered() == (0 if extra else 2)
    assert len(rig.ports[0].sent) == (0 if extra else 2)


@pytest.mark.parametrize(
    ("token", "presented", "accepted"),
    [
        ("t\xf6ken-pass", "Bearer t\xf6ken-pass".encode(), False),  # UTF-8 bytes: refused
        ("t\xf6ken-pass", "Bearer t\xf6ken-pass".encode("latin-1"), True),  # read as Latin-1
        (" lead-space-token", b"Bearer  lead-space-token", False),  # the route strips
        ("trail-space-token ", b"Bearer trail-space-token ", False),
        ("ascii-token-1", b"bearer ascii-token-1", True),
    ],
    ids=["utf-8", "latin-1", "leading-space", "trailing-space", "ascii"],
)
def test_a_token_is_accepted_exactly_when_the_route_accepts_it(token, presented, accepted):
    """The route reads the header as Latin-1 and strips the credentials; the fast path once
    compared raw bytes and let in what the route refuses (its own copy of the check)."""
    rig = Rig(token=token)
    body = json.dumps(pose_of(BASE_STATUS)).encode()
    status, _, _ = rig.assert_same_raw("GET", STATE, [(b"authorization", presented)])
    assert status == (200 if accepted else 401)
    headers = [(b"authorization", presented), (b"content-type", b"application/json")]
    status, _, _ = rig.assert_same_raw("PUT", TARGET, headers, body)
    assert status == (202 if accepted else 401)
    assert len(rig.ports[0].sent) == int(accepted)
    assert rig.answered() == 2 * int(accepted)


@pytest.mark.parametrize("cid", [b"ui\n", b"\nui", b"u i", b"ui\xe9", b"x" * 65, b"x" * 64])
def test_a_client_id_is_accepted_exactly_when_the_route_accepts_it(rig, cid):
    """Python's `re` matches `$` before a final newline, the route's pydantic pattern does
    not: "ui\\n" must be the route's 422, never a lease holder."""
    body = json.dumps(pose_of(BASE_STATUS)).encode()
    headers = [
        (b"authorization", f"Bearer {TOKEN}".encode()),
        (b"content-type", b"application/json"),
    ]
    status, _, _ = rig.assert_same_raw("PUT", TARGET, [*headers, (b"x-client-id", cid)], body)
    ok = cid == b"x" * 64
    assert status == (202 if ok else 422)
    assert rig.leases[0].holder(NOW_S) == ("x" * 64 if ok else None)
    assert rig.answered() == int(ok)
