"""The fast path of GET /state and PUT /target gives the routes' own answers.

Two apps over two identical controller fakes, one built with the fast path and one without
(`create_app(fast_path=False)`: FastAPI's routes answer everything). Each request goes to
both, and the answers (status, headers, body bytes) and what each sent to its controller
and left in its lease are compared: the app without the fast path is the reference. The
counter of the fast path says which requests it answered itself, so that a comparison is
known to cover the fast path and not only the requests it passes on.
"""

from __future__ import annotations

import copy
import json
import math

import pytest
from fastapi.testclient import TestClient
from test_api import AUTH, TOKEN, FakeController

from cram_teleop.adapters.api import create_app
from cram_teleop.adapters.api.fast_path import FastPathMiddleware
from cram_teleop.control.lease import ControlLease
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

    def __init__(self, status: dict | None = BASE_STATUS) -> None:
        self.ports, self.leases, self.clients = [], [], []
        for fast in (True, False):
            port, lease = StaticPort(status), ControlLease(idle_timeout_s=3.0)
            app = create_app(
                client=port, lease=lease, token=TOKEN, robot=ROBOT, clock=clock, fast_path=fast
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
        assert self.ports[0].sent == self.ports[1].sent
        holders = [lease.holder(NOW_S) for lease in self.leases]
        assert holders[0] == holders[1]
        return fast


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
        ({"Authorization": f"Bearer  {TOKEN}"}, "", False),
        ({"Authorization": f"Bearer {TOKEN} "}, "", False),
    ],
    ids=["token", "lower-case-scheme", "query", "none", "wrong", "basic", "two-spaces", "trail"],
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
    assert norm == pytest.approx(1.0, abs=4e-16)  # two ulps of 1.0: one rounding per step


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
    }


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
