"""The Zenoh joint bus over real sessions on 127.0.0.1 (multicast scouting off, free ports)."""

from __future__ import annotations

import json
import socket
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest
import zenoh

from cram_teleop.adapters import bus as busmod
from cram_teleop.adapters import wire
from cram_teleop.adapters.bus import (
    BusError,
    JointBus,
    build_config,
    keys,
    open_session,
    sample_source,
)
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
        # lock-step: each command is sent once the one before it has arrived, so that no
        # queue ever holds more than one. Commands go with CongestionControl.DROP (the newest
        # wins, by design): under a loaded CI machine a burst of them can be dropped by a
        # stalled hop (the router's queue to the drive), which is the policy, not a fault;
        # one message into an empty queue is never dropped, so here every one must arrive,
        # once, in the order sent (the wait bounds the test, it times nothing)
        first = None
        sent: dict[int, int] = {}

        def received():
            return [c for c in commands.snapshot() if first is not None and c.seq >= first]

        for i in range(20):
            seq = server.publish_command(Q + 0.01 * i, ZERO + i, Flags.ENABLED)
            first = seq if first is None else first
            sent[seq] = i
            assert wait_until(lambda n=i + 1: len(received()) >= n, timeout=10), (
                f"command {i} (seq {seq}) did not arrive: {len(received())} of {i + 1}"
            )
        assert list(sent) == list(range(first, first + 20))  # seq +1 per message
        got = received()
        assert [c.seq for c in got] == list(sent), f"{len(got)} of 20 arrived"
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


def test_publishing_never_waits_for_subscribers():
    """A drive-side subscriber whose callback hangs: `publish_command` keeps returning.

    The callback blocks (until the test releases it) in the drive session's receive thread,
    so nothing reads the link any more; with `CongestionControl.BLOCK` on the publisher, the
    puts would fill the link's queues (about 19 000 commands here) and then wait for the hung
    peer. Zenoh gives up waiting and closes such a link after `block.wait_before_close`
    (5 s by default), which would let a blocking publisher finish; the server's session gets
    a minute, longer than the test waits. The publishing thread must finish all its puts while
    the subscriber is still hung. Catches a publisher declared with BLOCK (or any other wait
    on the subscriber in `publish_command`).
    """
    endpoint = free_endpoint()
    config = build_config("peer", [endpoint], [])
    config.insert_json5(
        "transport/link/tx/queue/congestion_control/block/wait_before_close", "60000000"
    )  # [µs]
    hung, release = threading.Event(), threading.Event()

    def hang(command) -> None:
        hung.set()
        release.wait(60)

    count = 100_000  # ~23 MB of commands: several times what the link's queues hold
    with (
        zenoh.open(config) as server_session,
        open_session("peer", [], [endpoint], lease_ms=500) as drive_session,
        JointBus(server_session, "t5", N) as server,
        JointBus(drive_session, "t5", N) as drive,
    ):
        drive.on_command(hang)
        try:
            deadline = time.monotonic() + 5.0
            while not hung.wait(0.01):  # subscriptions propagate asynchronously
                assert time.monotonic() < deadline, "no message got through"
                server.publish_command(Q, ZERO, Flags.ENABLED)
            sent: list[int] = []

            def publish_all() -> None:
                for _ in range(count):
                    sent.append(server.publish_command(Q, ZERO, Flags.ENABLED))

            publisher = threading.Thread(target=publish_all, daemon=True)
            publisher.start()
            # No speed limit here: a waiting put would wait for as long as the subscriber
            # hangs, i.e. until `release` below; the join bounds the test, not the speed.
            publisher.join(30)
            assert not release.is_set() and hung.is_set()  # the subscriber was hung throughout
            assert not publisher.is_alive(), f"publish_command waited: {len(sent)} of {count}"
            assert sent == list(range(sent[0], sent[0] + count))
        finally:
            release.set()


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


CONNECT_RETRY_MAX_S = busmod.CONNECT_RETRY["period_max_ms"] / 1e3


def test_a_session_connects_within_a_second_of_a_late_listener(tmp_path):
    """`connect/retry` is `CONNECT_RETRY` (0.1 s doubling to at most 1 s): a session opened
    before its peer listens connects within about a second of the listener. Beside it, one
    with Zenoh's own schedule from a config file (kept: a file's `connect/retry` wins), whose
    attempts 1 s, then 2 s apart, from the open, miss a listener that opens 1.2 s after it
    until 3 s after it."""
    endpoint = free_endpoint()
    zenoh_default = tmp_path / "zenoh_retry.json5"
    zenoh_default.write_text(
        "{ connect: { retry: { period_init_ms: 1000, period_max_ms: 4000, "
        "period_increase_factor: 2 } } }\n"
    )
    assert json.loads(build_config("peer", [], [endpoint]).get_json("connect/retry")) == (
        busmod.CONNECT_RETRY
    )
    kept = json.loads(build_config("peer", [], [endpoint], zenoh_default).get_json("connect/retry"))
    assert kept["period_init_ms"] == 1000 and kept["period_max_ms"] == 4000
    t_default = time.monotonic()
    default = open_session("peer", [], [endpoint], zenoh_default)
    ours = open_session("peer", [], [endpoint])
    connected: dict[str, float] = {}
    try:
        time.sleep(max(0.0, t_default + 1.2 - time.monotonic()))
        with open_session("peer", [endpoint], []):
            t_listen = time.monotonic()
            while len(connected) < 2 and time.monotonic() - t_listen < 10.0:
                for name, session in (("ours", ours), ("default", default)):
                    if name not in connected and list(session.info.peers_zid()):
                        connected[name] = time.monotonic()
                time.sleep(0.01)
    finally:
        ours.close()
        default.close()
    # ours: an attempt at most CONNECT_RETRY_MAX_S after the listener is up; the 0.5 s on
    # top is a handshake on loopback and this loop's 10 ms poll on a loaded machine (an
    # allowance, not a derived bound; Zenoh's schedule needs 1.8 s here, so it cannot pass)
    assert connected["ours"] - t_listen <= CONNECT_RETRY_MAX_S + 0.5, (connected, t_listen)
    # Zenoh's: attempts at >= 0, 1 and 3 s after t_default (taken before its open), the first
    # two before the listener: none sooner than 3 s; the 50 ms below it only absorbs timer
    # rounding (seen: 3.007-3.011 s), load can only make the attempt later
    assert connected["default"] - t_default >= 3.0 - 0.05, (connected, t_default)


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


def _sample(zid, eid):
    """What `sample_source` reads of a Zenoh sample (its source_info's source_id)."""
    source_id = None if zid is None else SimpleNamespace(zid=zid, eid=eid)
    return SimpleNamespace(source_info=SimpleNamespace(source_id=source_id))


def test_sample_source_names_each_publisher_by_its_zenoh_id_and_entity_id():
    """The name is "<zid>/<eid>" every time (the second time from the kept names), one per
    (zid, eid); a sample without an id has no source."""
    names = {(z, e): sample_source(_sample(z, e)) for z in ("a1b2", "c3d4") for e in (1, 2)}
    assert names == {(z, e): f"{z}/{e}" for z in ("a1b2", "c3d4") for e in (1, 2)}
    assert all(sample_source(_sample(z, e)) == n for (z, e), n in names.items())
    assert sample_source(_sample(None, None)) is None
    assert sample_source(SimpleNamespace(source_info=None)) is None
