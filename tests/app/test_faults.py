"""Fault handling with real processes: the controller and the drive as subprocesses on Zenoh.

The drive killed or hung -> DRIVE_LOST within 100 ms and no motion commands; back again ->
no motion until re-enable, and no jump. The controller killed -> the drive stops by itself
within 200 ms of the last command.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from cram_teleop.adapters import wire
from cram_teleop.adapters.bus import JointBus, open_session
from cram_teleop.adapters.ctrl_bus import ControllerClient
from cram_teleop.testing import free_port
from cram_teleop.testing import spawn_cram as spawn

N = 12


def stop_all(*procs: subprocess.Popen | None) -> None:
    for p in procs:
        if p is None or p.poll() is not None:
            continue
        try:
            os.kill(p.pid, signal.SIGCONT)
        except ProcessLookupError:
            continue
        p.terminate()
        try:
            p.wait(5)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)


class Observer:
    """The test's own Zenoh session: the status stream and the command stream, time-stamped.

    It connects to the controller's endpoint and listens on its own (`listen`), so that a drive
    connecting to both stays visible when the controller dies.
    """

    def __init__(self, endpoint: str, listen: str | None = None):
        self.session = open_session("peer", [listen] if listen else [], [endpoint])
        self.client = ControllerClient(self.session, "cram")
        self.bus = JointBus(self.session, "cram", N)
        self.lock = threading.Lock()
        self.statuses: list[tuple[float, dict]] = []
        self.commands: list[tuple[float, wire.JointCommand]] = []
        self.states: list[tuple[float, wire.JointState]] = []
        self.client.add_status_listener(self._on_status)
        self.bus.on_command(self._on_command)
        self.bus.on_state(self._on_state)

    def _on_status(self, st: dict) -> None:
        with self.lock:
            self.statuses.append((time.monotonic(), st))

    def _on_command(self, cmd) -> None:
        with self.lock:
            self.commands.append((time.monotonic(), cmd))

    def _on_state(self, state) -> None:
        with self.lock:
            self.states.append((time.monotonic(), state))

    def first_status_after(
        self, t0: float, pred, timeout: float = 10.0
    ) -> tuple[float, dict] | None:
        """The first status received at or after monotonic `t0` that satisfies `pred`, with
        its receive time; None if none came within `timeout` [s]. The timeout only bounds
        how long a failing test waits: no bound of the product is judged by it."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                for t, st in self.statuses:
                    if t >= t0 and pred(st):
                        return t, st
            time.sleep(0.005)
        return None

    def commands_after(self, t0: float) -> list[wire.JointCommand]:
        """Commands the controller *sent* after monotonic time `t0` (by their own stamp, so
        that a late delivery of an older command is not mistaken for a new one)."""
        wall_t0_ns = time.time_ns() - int((time.monotonic() - t0) * 1e9)
        with self.lock:
            return [c for _, c in self.commands if c.stamp_ns >= wall_t0_ns]

    def wait_commands_after(
        self, t0: float, n: int = 1, pred=lambda c: True, timeout: float = 5.0
    ) -> list[wire.JointCommand]:
        """`commands_after(t0)` that satisfy `pred`, once there are `n` of them (or at the
        timeout: then what there is). Waits for the commands rather than for a fixed time, so
        that a stall of this process or of the controller only makes the wait longer."""
        deadline = time.monotonic() + timeout
        while True:
            got = [c for c in self.commands_after(t0) if pred(c)]
            if len(got) >= n or time.monotonic() > deadline:
                return got
            time.sleep(0.005)

    def last_state(self) -> wire.JointState | None:
        """The state with the newest send stamp received so far (None: none)."""
        with self.lock:
            return max((s for _, s in self.states), key=lambda s: s.stamp_ns, default=None)

    def close(self) -> None:
        self.bus.close()
        self.client.close()
        self.session.close()


def wall_minus_monotonic_s() -> float:
    """This machine's wall clock minus its monotonic clock [s] (both system-wide: the
    controller's status `time` is the monotonic clock, message stamps are the wall clock).
    Read between two monotonic readings at most 1 ms apart, so that a stall of this process
    in between cannot skew it by more than that."""
    while True:
        m0 = time.monotonic_ns()
        w = time.time_ns()
        m1 = time.monotonic_ns()
        if m1 - m0 < 1_000_000:
            return (w - (m0 + m1) / 2) / 1e9


def assert_latched_for(obs: Observer, hit: tuple[float, dict], st: dict, code: str, s_: float):
    """Every status the controller sent from `hit` (the first with `code`) until `s_` seconds
    of its own ticks after `st` has `code` and is not enabled. Judged on the controller's
    clock (its tick count), not on one reading of the client: a pause of this test process
    delays the statuses, and the client then says CONTROLLER_LOST, which is about the link,
    not about the latch."""
    rate_hz = st["loop"]["rate_setpoint_hz"]
    until = st["tick"] + math.ceil(s_ * rate_hz)
    last = obs.client.wait_status(lambda s: s["tick"] >= until, 10 * s_ + 5)
    assert last is not None, "the controller sent no status for the latch to be judged on"
    with obs.lock:
        seen = [s for t, s in obs.statuses if t >= hit[0] and s["tick"] <= until]
    assert seen and seen[-1]["tick"] >= st["tick"]
    wrong = [
        (s["tick"], s["code"], s["enabled"]) for s in seen if s["code"] != code or s["enabled"]
    ]
    assert not wrong, wrong[:5]


@contextlib.contextmanager
def running_rig(*controller_args: str):
    """The controller (SCHED_FIFO, as deployed) and the drive as subprocesses, and an Observer;
    yields (observer, {"controller", "drive", "endpoint"}) once the arm is enabled."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    own = f"tcp/127.0.0.1:{free_port()}"
    controller = spawn("controller", "--zenoh-listen", endpoint, *controller_args)
    obs = Observer(endpoint, listen=own)
    drive = spawn("drive-sim", "--zenoh-connect", endpoint, "--zenoh-connect", own)
    state = {"controller": controller, "drive": drive, "endpoint": endpoint}
    try:
        st = obs.client.wait_status(lambda s: s["drive_connected"] and s["enabled"], 20)
        assert st is not None, "controller and drive did not connect"
        yield obs, state
    finally:
        obs.close()
        stop_all(state["drive"], state["controller"])


@pytest.fixture
def rig():
    with running_rig() as r:
        yield r


def move_somewhere(obs: Observer) -> None:
    st = obs.client.status
    p = np.array(st["ee"]["position"])
    obs.client.send_target(
        {"position": (p + np.array([0.15, 0.1, -0.2])).tolist(), "wxyz": st["ee"]["wxyz"]}, "test"
    )
    assert obs.client.wait_status(lambda s: s["code"] in ("TRACKING", "NEAR_SINGULAR"), 10), (
        f"the move did not start: {obs.client.status}"
    )


@pytest.mark.parametrize("fault", [signal.SIGKILL, signal.SIGSTOP], ids=["killed", "hung"])
def test_drive_fault_is_detected_within_100ms_and_motion_stops(rig, fault):
    obs, procs = rig
    move_somewhere(obs)
    time.sleep(0.3)
    t_fault = time.monotonic()
    os.kill(procs["drive"].pid, fault)
    hit = obs.first_status_after(t_fault, lambda s: s["code"] == "DRIVE_LOST")
    assert hit is not None, "no DRIVE_LOST"
    later = obs.wait_commands_after(hit[0] + 0.01, n=20)
    assert len(later) >= 20, "the controller keeps publishing (hold commands)"
    # The latency on the product's own clocks: from the drive's last state (its send stamp,
    # no later than the fault) to the controller's clock at the tick of the first status
    # that says DRIVE_LOST. A stall of this test process delays when it *sees* that status,
    # which is not the controller's latency (with this process's clock, the 100 ms bound
    # left about 20 ms for the SIGSTOP case, whose detection takes the 80 ms drive timeout).
    # A last state this process has not received (still in flight) only makes it longer.
    last_state = obs.last_state()
    assert last_state is not None and last_state.stamp_ns / 1e9 < time.time()
    t_last_state = last_state.stamp_ns / 1e9 - wall_minus_monotonic_s()
    latency = hit[1]["time"] - t_last_state
    assert 0.0 <= latency <= 0.100, f"DRIVE_LOST {latency * 1e3:.0f} ms after the last state"
    for cmd in later:
        assert not cmd.flags & wire.Flags.ENABLED
        assert np.all(cmd.velocity == 0.0)
    positions = np.array([c.position for c in later])
    assert np.ptp(positions, axis=0).max() == 0.0, "no motion while the drive is lost"


def test_drive_back_needs_re_enable_and_does_not_jump(rig):
    obs, procs = rig
    move_somewhere(obs)
    time.sleep(0.3)
    t_kill = time.monotonic()
    procs["drive"].kill()
    procs["drive"].wait(5)
    # the loss of *this* drive: a status after the kill (the start-up's DRIVE_LOST, before the
    # first connection, can lie within a second before it and once made this test look for
    # the drive's return before its loss had been noticed)
    lost = obs.first_status_after(t_kill, lambda s: s["code"] == "DRIVE_LOST")
    assert lost is not None, "the killed drive was not noticed"
    # a new drive starts at a different pose (its default pose, not where the arm went)
    procs["drive"] = spawn("drive-sim", "--zenoh-connect", procs["endpoint"])  # controller only
    back = obs.first_status_after(lost[0], lambda s: s["drive_connected"], timeout=15)
    assert back is not None
    # no motion until re-enable: every status over half a second of the controller's ticks
    # after the drive is back says DRIVE_LOST, not enabled (not one read of the client, which
    # says CONTROLLER_LOST after a stall of this process)
    assert_latched_for(obs, back, back[1], "DRIVE_LOST", 0.5)
    for cmd in obs.commands_after(back[0]):
        assert not cmd.flags & wire.Flags.ENABLED
    t_enable = time.monotonic()
    obs.client.enable("test")
    enabled = obs.first_status_after(t_enable, lambda s: s["enabled"])
    assert enabled is not None
    first = obs.wait_commands_after(t_enable, pred=lambda c: c.flags & wire.Flags.ENABLED)
    assert first, "no enabled command after the enable"
    first = min(first, key=lambda c: c.stamp_ns)
    # the first enabled command starts where the drive is (the arm held still since it came
    # back, so the enabling status's measurement is where it is), not at the old target
    assert np.abs(first.position - np.array(enabled[1]["q_measured"])).max() < 1e-3
    assert enabled[1]["target"] is None


def test_controller_killed_drive_stops_within_200ms(rig):
    obs, procs = rig
    move_somewhere(obs)
    time.sleep(0.3)
    procs["controller"].kill()
    procs["controller"].wait(5)
    # Judged on the product's own stamps: the controller's last command (its send stamp)
    # and the drive's first state that reports the watchdog stop at rest. With the times this
    # process received them, a stall of this process between the two counted as the
    # drive's. A last command still in flight to this process only makes it look longer.
    deadline = time.monotonic() + 2.0
    stopped = None
    while time.monotonic() < deadline and stopped is None:
        with obs.lock:
            last_cmd_ns = max(c.stamp_ns for _, c in obs.commands)
            stopped = min(
                (
                    s
                    for _, s in obs.states
                    if s.stamp_ns > last_cmd_ns
                    and s.flags & wire.Flags.WATCHDOG_STOP
                    and np.all(s.velocity == 0)
                ),
                key=lambda s: s.stamp_ns,
                default=None,
            )
        time.sleep(0.01)
    assert stopped is not None, "the drive did not stop by itself"
    with obs.lock:
        last_cmd_ns = max(c.stamp_ns for _, c in obs.commands)
    stopped_after_s = (stopped.stamp_ns - last_cmd_ns) / 1e9
    assert stopped_after_s <= 0.200, f"stopped {1e3 * stopped_after_s:.0f} ms after"


def test_stop_latches_through_the_bus_and_enable_starts_no_motion(rig):
    """After a stop, enabling again commands the drive to hold still, not to resume.

    Checked on the commands themselves: they must keep arriving, enabled, with zero velocity
    and one position. Catches an enable that resumes the target from before the stop, and,
    because the commands must arrive, a test passing only because none were seen.
    """
    obs, _ = rig
    move_somewhere(obs)
    obs.client.stop("test")
    assert obs.client.wait_status(lambda s: s["code"] == "ESTOP", 10), "no ESTOP"
    time.sleep(0.3)
    obs.client.enable("test")
    st = obs.client.wait_status(lambda s: s["enabled"] and s["code"] != "ESTOP", 10)
    assert st is not None and st["target"] is None
    t0 = time.monotonic()
    time.sleep(0.3)
    after = obs.wait_commands_after(t0, n=2)
    assert len(after) >= 2, f"{len(after)} commands arrived after the enable (two to compare)"
    assert all(c.flags & wire.Flags.ENABLED for c in after)
    moving = [c for c in after if np.any(c.velocity != 0)]
    assert not moving
    positions = np.array([c.position for c in after])
    assert np.ptp(positions, axis=0).max() == 0.0, "the held position must not change"


SMALL_SEND_BUFFER_B = 16384
"""The send buffer the controller's TCP links get in the hung-peer test (Zenoh's
`transport/link/tcp/so_sndbuf`; Linux doubles it). With the default, autotuned to megabytes,
a hung peer's commands (about 100 kB/s) take more than half a minute to fill it, so a hang
of a few seconds never reaches the congestion the test is about."""

HUNG_SUBSCRIBER = """
import sys, time, zenoh
conf = zenoh.Config()
conf.insert_json5("mode", '"peer"')
conf.insert_json5("connect/endpoints", '["%s"]')
conf.insert_json5("scouting/multicast/enabled", "false")
conf.insert_json5("transport/link/tcp", '{so_rcvbuf: 4096}')
def hang(sample):
    print("receiving", flush=True)  # the publisher routes to us: now hang
    time.sleep(60)
with zenoh.open(conf) as s:
    sub = s.declare_subscriber("%s", hang)
    time.sleep(60)
"""


def _tcp_rows() -> dict[tuple[str, str], tuple[int, int]]:
    """/proc/net/tcp: (local, remote) hex addresses -> (bytes queued to send, socket inode)."""
    rows = {}
    with open("/proc/net/tcp") as f:
        next(f)
        for line in f:
            cols = line.split()
            rows[(cols[1], cols[2])] = (int(cols[4].split(":")[0], 16), int(cols[9]))
    return rows


def queued_to(pid: int) -> int:
    """Bytes that the other ends of `pid`'s TCP connections on this machine hold in their send
    queues for it: what the kernel took from them and `pid` has not read (the largest)."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        with contextlib.suppress(OSError):
            link = os.readlink(f"/proc/{pid}/fd/{fd}")
            if link.startswith("socket:["):
                inodes.add(int(link[8:-1]))
    rows = _tcp_rows()
    ours = [(local, remote) for (local, remote), (_, ino) in rows.items() if ino in inodes]
    return max((rows.get((remote, local), (0, 0))[0] for local, remote in ours), default=0)


def wait_congested(pid: int, timeout_s: float) -> bool:
    """Wait until the send queue towards the stopped `pid` is full: non-empty and the same in
    three readings 0.2 s apart while commands are being published to it (the kernel takes no
    more, so Zenoh must drop)."""
    deadline = time.monotonic() + timeout_s
    last = []
    while time.monotonic() < deadline:
        last = [*last[-2:], queued_to(pid)]
        if len(last) == 3 and last[0] > 0 and len(set(last)) == 1:
            return True
        time.sleep(0.2)
    return False


def hung_subscriber(endpoint: str, key: str) -> subprocess.Popen:
    """A peer subscribed to `key`, returned once the first sample has reached it (the
    publisher then routes to it) and its callback has hung; it exits by itself after 60 s."""
    sub = subprocess.Popen(
        [sys.executable, "-c", HUNG_SUBSCRIBER % (endpoint, key)], stdout=subprocess.PIPE, text=True
    )
    assert sub.stdout.readline().strip() == "receiving"
    return sub


def test_a_hung_subscriber_does_not_stretch_the_loop(tmp_path):
    """A peer that subscribes to the commands and then hangs (its socket full, nobody reading)
    must not hold up the loop: the commands keep going out to everyone else at the loop rate.

    The test checks that the congestion really happened (the controller's send queue to the
    hung peer is full) before it counts. It counts the commands sent over 3 s of congestion on
    the controller's own stamps and seqs (a seq per published command; what this process
    missed while it was not scheduled still counts as sent). A publisher that blocked on the
    hung peer (`CongestionControl.BLOCK` waits up to Zenoh's `wait_before_close`, 5 s) would
    send none. The loop re-phases and loses
    ticks only when it falls more than `CATCH_UP_S` (0.1 s) behind, which this machine's own
    stalls can cause now and then; 80 % allows those and no blocking at all.
    """
    config = tmp_path / "zenoh.json5"
    config.write_text(
        json.dumps({"transport": {"link": {"tcp": {"so_sndbuf": SMALL_SEND_BUFFER_B}}}})
    )
    with running_rig("--zenoh-config", str(config)) as (obs, procs):
        move_somewhere(obs)
        sub = hung_subscriber(procs["endpoint"], "cram/cram/joint/command")
        try:
            os.kill(sub.pid, signal.SIGSTOP)  # hung: its socket fills up, nobody reads it
            assert wait_congested(sub.pid, 10.0), "the hung peer's socket never filled"
            # a window of 3 s on the wall clock, which the commands' stamps share
            w0_ns = time.time_ns()
            w1_ns = w0_ns + 3_000_000_000
            t0 = time.monotonic()
            # wait until the controller has sent past the window (and all in it has arrived)
            past = obs.wait_commands_after(t0, pred=lambda c: c.stamp_ns > w1_ns, timeout=15.0)
            assert past, "the controller sent nothing after the 3 s window"
            assert queued_to(sub.pid) > 0, "still congested at the end"
            # Sent, not received: the seqs of the first and last command stamped in the window
            # count every command the controller published in between, whether or not this
            # process (a peer like the others) read each one in time.
            inside = [c for c in obs.commands_after(t0) if w0_ns <= c.stamp_ns <= w1_ns]
            assert inside, "no command stamped in the 3 s window"
            first = min(inside, key=lambda c: c.stamp_ns)
            last = max(inside, key=lambda c: c.stamp_ns)
            rate_hz = obs.client.status["loop"]["rate_setpoint_hz"]
            sent = last.seq - first.seq
            assert sent >= 0.8 * rate_hz * 3.0, f"{sent} commands sent in the 3 s window"
        finally:
            os.kill(sub.pid, signal.SIGCONT)
            sub.kill()
            sub.wait(5)
