"""The Zenoh joint bus over real sessions on 127.0.0.1 (multicast scouting off, free ports)."""

from __future__ import annotations

import json
import socket
import threading
import time

import numpy as np
import pytest
import zenoh

from cram_teleop.adapters import bus as busmod
from cram_teleop.adapters import wire
from cram_teleop.adapters.bus import BusError, JointBus, build_config, keys, open_session
from cram_teleop.adapters.wire import Flags
from cram_teleop.errors import InvalidInput

N = 12
Q = np.array([0.65] + [0.0] * (N - 1))
ZERO = np.zeros(N)


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def wait_until(predicate, timeout: float = 5.0, period: float = 0.005) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period)
    return predicate()


class Inbox:
    """Collects callback arguments from Zenoh threads."""

    def __init__(self) -> None:
        self.items: list = []
        self._lock = threading.Lock()

    def __call__(self, item) -> None:
        with self._lock:
            self.items.append(item)

    def snapshot(self) -> list:
        with self._lock:
            return list(self.items)


def publish_until_received(publish, inbox: Inbox, timeout: float = 5.0) -> None:
    """Subscriptions propagate asynchronously: publish until the first message gets through."""
    deadline = time.monotonic() + timeout
    while not inbox.snapshot():
        if time.monotonic() > deadline:
            raise AssertionError("no message got through")
        publish()
        time.sleep(0.01)


@pytest.fixture
def peer_pair():
    """(server session listening, drive session connecting), peer to peer."""
    endpoint = free_endpoint()
    with (
        open_session("peer", [endpoint], []) as server,
        open_session("peer", [], [endpoint], lease_ms=500) as drive,
    ):
        yield server, drive


@pytest.fixture
def router_endpoint():
    endpoint = free_endpoint()
    config = zenoh.Config()
    config.insert_json5("mode", '"router"')
    config.insert_json5("listen/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(config):
        yield endpoint


def exchange(server_session, drive_session) -> None:
    """Commands server -> drive and states drive -> server, decoded and in order."""
    with JointBus(server_session, "t1", N) as server, JointBus(drive_session, "t1", N) as drive:
        commands, states = Inbox(), Inbox()
        drive.on_command(commands)
        server.on_state(states)
        publish_until_received(lambda: server.publish_command(Q, ZERO, Flags.ENABLED), commands)
        publish_until_received(lambda: drive.publish_state(Q, ZERO, Flags.ENABLED, 1), states)
        time.sleep(0.05)
        n_before = len(commands.snapshot())
        sent = {}
        for i in range(20):  # at 500 Hz, like a control loop
            sent[server.publish_command(Q + 0.01 * i, ZERO + i, Flags.ENABLED)] = i
            time.sleep(0.002)
        assert list(sent) == list(range(min(sent), min(sent) + 20))  # seq +1 per message
        wait_until(lambda: len(commands.snapshot()) >= n_before + 20, timeout=2)
        got = commands.snapshot()[n_before:]
        # DROP may lose a few on a heavily loaded machine, never reorder or corrupt
        assert len(got) >= 15, f"{len(got)} of 20 arrived"
        seqs = [c.seq for c in got]
        assert seqs == sorted(set(seqs)) and set(seqs) <= set(sent)
        for c in got:
            i = sent[c.seq]
            assert isinstance(c, wire.JointCommand) and c.flags == Flags.ENABLED
            assert np.allclose(c.position, Q + 0.01 * i) and np.allclose(c.velocity, i)
            assert abs(c.stamp_ns - time.time_ns()) < 5e9
        state = states.snapshot()[-1]
        assert isinstance(state, wire.JointState) and state.last_command_seq == 1
        assert server.dropped == drive.dropped == 0


def test_peer_to_peer(peer_pair):
    exchange(*peer_pair)


def test_client_to_router(router_endpoint):
    with (
        open_session("client", [], [router_endpoint]) as server,
        open_session("client", [], [router_endpoint], lease_ms=500) as drive,
    ):
        exchange(server, drive)


def test_malformed_payloads_are_dropped_and_counted(peer_pair):
    server_session, drive_session = peer_pair
    k = keys("t2")
    good = wire.encode_command(42, Flags.ENABLED, 0, Q, ZERO)
    bad = [
        b"XRAM" + good[4:],  # magic
        good[:4] + b"\x02" + good[5:],  # version
        good[:-8],  # truncated
        good + b"\0",  # too long
        wire.encode_command(1, 0, 0, Q[:11], ZERO[:11]),  # n
        wire.encode_state(1, 0, 0, Q, ZERO, 0),  # a state on the command key
        b"",
    ]
    with JointBus(drive_session, "t2", N) as drive:
        commands = Inbox()
        drive.on_command(commands)
        publisher = server_session.declare_publisher(k.command)
        publish_until_received(lambda: publisher.put(good), commands)
        before = len(commands.snapshot())
        for payload in bad:
            publisher.put(payload)
        publisher.put(good)
        assert wait_until(lambda: drive.dropped == len(bad) and len(commands.snapshot()) > before)
        time.sleep(0.05)
        got = commands.snapshot()[before:]
        assert [c.seq for c in got] == [42]
        assert drive.dropped == len(bad)
        publisher.undeclare()


def test_liveliness_appears_and_disappears(peer_pair):
    server_session, drive_session = peer_pair
    with JointBus(server_session, "t3", N) as server:
        events = Inbox()
        server.watch_alive("drive", events)
        drive = JointBus(drive_session, "t3", N)
        drive.declare_alive("drive")
        assert wait_until(lambda: events.snapshot() == [True])
        drive.close()
        assert wait_until(lambda: events.snapshot() == [True, False])
        # A token present before the watcher exists is reported at once (history).
        with JointBus(drive_session, "t3", N) as drive2:
            drive2.declare_alive("drive")
            late = Inbox()
            time.sleep(0.1)
            server.watch_alive("drive", late)
            assert wait_until(lambda: late.snapshot() == [True])


def test_callback_errors_do_not_break_the_subscriber(peer_pair):
    server_session, drive_session = peer_pair
    good = Inbox()

    def flaky(command):
        good(command)
        if len(good.snapshot()) == 1:
            raise RuntimeError("boom")

    with JointBus(server_session, "t4", N) as server, JointBus(drive_session, "t4", N) as drive:
        drive.on_command(flaky)
        publish_until_received(lambda: server.publish_command(Q, ZERO, 0), good)
        n = len(good.snapshot())
        server.publish_command(Q, ZERO, 0)
        assert wait_until(lambda: len(good.snapshot()) > n)


def test_publishing_never_waits_for_subscribers(peer_pair):
    server_session, _ = peer_pair
    with JointBus(server_session, "t5", N) as server:
        t0 = time.perf_counter()
        for _ in range(2000):
            server.publish_command(Q, ZERO, Flags.ENABLED)
        elapsed = time.perf_counter() - t0
    assert elapsed < 1.0, f"2000 puts took {elapsed:.3f} s"


def test_publish_checks_n(peer_pair):
    with JointBus(peer_pair[0], "t6", N) as server, pytest.raises(wire.WireError, match="n"):
        server.publish_command(Q[:6], ZERO[:6], 0)


def test_closed_bus_refuses_new_declarations(peer_pair):
    bus = JointBus(peer_pair[0], "t7", N)
    bus.close()
    bus.close()  # idempotent
    with pytest.raises(BusError):
        bus.declare_alive("server")
    with pytest.raises(BusError):
        bus.publish_command(Q, ZERO, 0)


# --- configuration ---------------------------------------------------------------------------


def test_keys():
    k = keys("cram")
    assert k == (
        "cram/cram/joint/command",
        "cram/cram/joint/state",
        "cram/cram/alive/server",
        "cram/cram/alive/drive",
    )
    assert k.alive("drive") == "cram/cram/alive/drive"
    for bad in ("", "a/b", "a*", "a b", "$x"):
        with pytest.raises(InvalidInput):
            keys(bad)
    with pytest.raises(InvalidInput):
        k.alive("router")


def test_build_config_sets_mode_endpoints_lease_and_no_multicast():
    config = build_config("client", [], ["tcp/127.0.0.1:7447"], lease_ms=500)
    assert json.loads(config.get_json("mode")) == "client"
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(config.get_json("listen/endpoints")) == []
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    assert json.loads(config.get_json("transport/link/tx/lease")) == 500


def test_build_config_file(tmp_path):
    plain = tmp_path / "plain.json5"
    plain.write_text(
        "{ // a comment: multicast: { enabled: true }\n"
        '  listen: { endpoints: ["tcp/127.0.0.1:7999"] } }\n'
    )
    config = build_config("peer", None, None, plain)
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7999"]
    assert json.loads(config.get_json("mode")) == "peer"
    on = tmp_path / "on.json5"
    on.write_text("{ scouting: { multicast: { enabled: true } } }\n")
    assert json.loads(build_config("peer", [], [], on).get_json("scouting/multicast/enabled"))
    assert busmod._file_enables_multicast(on)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"mode": "router"},
        {"lease_ms": 0},
        {"listen": ["nonsense"]},
        {"config_file": "/nonexistent/zenoh.json5"},
    ],
)
def test_build_config_errors(kwargs):
    args = {"mode": "peer", "listen": [], "connect": [], "config_file": None, "lease_ms": None}
    args.update(kwargs)
    with pytest.raises(BusError):
        open_session(**args).close()  # some endpoint errors only show when opening


def test_client_without_router_fails_clearly():
    with pytest.raises(BusError, match="client"):
        open_session("client", [], [free_endpoint()])


def test_listen_port_taken_fails_clearly():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        taken = f"tcp/127.0.0.1:{s.getsockname()[1]}"
        with pytest.raises(BusError, match="cannot open"):
            open_session("peer", [taken], [])
