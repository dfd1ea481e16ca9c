"""The web side keeps its newest target pending until a status shows the controller tracking
it (`ControllerClient`, `TARGET_RESEND_S`): a target whose put was lost is sent again.

Two real Zenoh sessions on tcp/127.0.0.1 (multicast scouting off): the client's, and a
controller side that subscribes to the target key. A put made while nothing subscribes is
really lost, as a dropped one is. Statuses are handed to the client's status callback as the
bus would, under a clock the test sets, so the resend times are exact. After each status the
test puts a witness on the client's own target publisher: Zenoh keeps one publisher's
messages in order, so once the witness arrived, every resend the status caused has too.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import queue
import socket
import time
from types import SimpleNamespace

import pytest

from cram_teleop.adapters.bus import open_session
from cram_teleop.adapters.ctrl_bus import (
    TARGET_RESEND_GIVE_UP_S,
    TARGET_RESEND_S,
    ControllerClient,
    ctrl_keys,
)

ROBOT = "targettest"
T1 = {"position": [0.1, 0.2, 0.3], "wxyz": [1.0, 0.0, 0.0, 0.0]}
T2 = {"position": [0.1, 0.2, 0.35], "wxyz": [0.0, 1.0, 0.0, 0.0]}
OTHER = {"position": [0.5, 0.0, 0.3], "wxyz": [1.0, 0.0, 0.0, 0.0]}
GIVE_UP_S = 10.0  # a message on loopback between two open sessions: far below this


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def wait_subscribed(client: ControllerClient, received: queue.Queue) -> None:
    """Probe until a put of the client's reaches the subscriber feeding `received` (a new
    subscriber becomes known to the publishing session some time after it is declared)."""
    deadline = time.monotonic() + GIVE_UP_S
    while True:
        client._pubs["target"].put(json.dumps({"witness": -1}))
        try:
            # 0.1 s: how often to probe (a put before the subscriber is known is lost), not
            # a bound; GIVE_UP_S is the only one
            if received.get(timeout=0.1).get("witness") == -1:
                return
        except queue.Empty:
            assert time.monotonic() < deadline, "the subscriber never got a put"


class Rig:
    def __init__(self, client: ControllerClient, received: queue.Queue, clock: list[float]):
        self.client, self.received, self.clock = client, received, clock
        self._witness = itertools.count()

    def status(self, at_s: float, target: dict | None, **extra) -> list[dict]:
        """Hand the client a status at time `at_s`; the targets it sent because of it."""
        self.clock[0] = at_s
        d = {"enabled": True, "stop_latched": False, "target": target, **extra}
        payload = json.dumps(d).encode()
        self.client._on_status(SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: payload)))
        return self.sync()

    def sync(self) -> list[dict]:
        """Every target message sent until now (the witness after them has arrived)."""
        n = next(self._witness)
        self.client._pubs["target"].put(json.dumps({"witness": n}))
        got = []
        while True:
            m = self.received.get(timeout=GIVE_UP_S)
            if m.get("witness") == n:
                return got
            if "witness" not in m:
                got.append(m)


@pytest.fixture
def rig():
    endpoint = free_endpoint()
    clock = [0.0]
    received: queue.Queue = queue.Queue()
    with (
        open_session("peer", [endpoint], []) as web,
        open_session("peer", [], [endpoint]) as ctrl,
    ):
        client = ControllerClient(web, ROBOT, clock=lambda: clock[0])
        key = ctrl_keys(ROBOT)["target"]
        # connected once a put reaches the subscriber
        sub = ctrl.declare_subscriber(key, lambda s: received.put(json.loads(s.payload.to_bytes())))
        wait_subscribed(client, received)
        r = Rig(client, received, clock)
        r.sync()  # drain the connection probes
        yield r, ctrl, key, sub
        client.close()
        with contextlib.suppress(Exception):  # the first test undeclares it itself
            sub.undeclare()


def pose(m: dict) -> dict:
    return {"position": m["position"], "wxyz": m["wxyz"]}


def test_a_lost_target_is_sent_again_once_the_resend_interval_has_passed(rig):
    r, ctrl, key, sub = rig
    sub.undeclare()  # nothing subscribes: this put is lost
    r.client.send_target(T1, "op")
    got: queue.Queue = queue.Queue()
    r.received = got
    ctrl.declare_subscriber(key, lambda s: got.put(json.loads(s.payload.to_bytes())))
    wait_subscribed(r.client, got)
    r.sync()  # the probes drained
    assert r.status(TARGET_RESEND_S / 2, OTHER) == []  # not yet due
    sent = r.status(TARGET_RESEND_S, OTHER)
    assert [pose(m) for m in sent] == [T1] and sent[0]["source"] == "op"
    assert r.status(TARGET_RESEND_S * 1.5, OTHER) == []  # the next is due a full interval on
    assert [pose(m) for m in r.status(TARGET_RESEND_S * 2, OTHER)] == [T1]


def test_a_target_a_status_shows_is_not_sent_again(rig):
    r, *_ = rig
    r.client.send_target(T1, "op")
    assert [pose(m) for m in r.sync()] == [T1]
    # the controller re-normalises the quaternion: a few ulps off is the same target
    shown = {"position": T1["position"], "wxyz": [1.0 - 2.2e-16, 0.0, 0.0, 0.0]}
    assert r.status(0.01, shown) == []
    assert r.status(TARGET_RESEND_S * 5, OTHER) == []  # done: a later other target is not ours


def test_only_the_newest_target_is_sent_again(rig):
    r, *_ = rig
    r.client.send_target(T1, "op")
    r.client.send_target(T2, "op")
    assert [pose(m) for m in r.sync()] == [T1, T2]
    assert [pose(m) for m in r.status(TARGET_RESEND_S, T1)] == [T2]


def test_resending_gives_up_after_its_bound(rig):
    r, *_ = rig
    r.client.send_target(T1, "op")
    r.sync()
    steps = round((TARGET_RESEND_GIVE_UP_S + 5 * TARGET_RESEND_S) / TARGET_RESEND_S)
    times = [TARGET_RESEND_S * k for k in range(1, steps + 1)]
    sent_at = [t for t in times if r.status(t, OTHER)]
    assert sent_at[0] == times[0]  # sent again while it lasted
    assert max(sent_at) <= TARGET_RESEND_GIVE_UP_S  # and never after the bound


@pytest.mark.parametrize(
    "supersede",
    [
        lambda c: c.send_twist({"linear": [0.0, 0.0, 0.01], "angular": [0.0, 0.0, 0.0]}, "op"),
        lambda c: c.send_joint_jog({"velocity": [0.0] * 12}, "op"),
        lambda c: c.stop("op"),
    ],
    ids=["twist", "joint_jog", "stop"],
)
def test_a_later_jog_or_stop_supersedes_the_pending_target(rig, supersede):
    r, *_ = rig
    r.client.send_target(T1, "op")
    supersede(r.client)
    r.sync()
    assert r.status(TARGET_RESEND_S * 2, None) == []


@pytest.mark.parametrize(
    "status", [{"enabled": False}, {"stop_latched": True}], ids=["disabled", "stopped"]
)
def test_a_disabled_or_stopped_controller_drops_the_pending_target(rig, status):
    """A stale target must not reach a controller enabled later."""
    r, *_ = rig
    r.client.send_target(T1, "op")
    r.sync()
    assert r.status(TARGET_RESEND_S, OTHER, **status) == []
    assert r.status(TARGET_RESEND_S * 3, OTHER) == []  # enabled again: still not sent
