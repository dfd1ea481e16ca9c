"""The simulated drive as a real process (`python -m cram_teleop.app.drive_sim`) on the bus.

The test plays the server: a peer session listening on a free port of 127.0.0.1 (multicast
scouting off), publishing commands and recording the drive's states. Times are compared on
the stamps (both sides use the same wall clock), not on when the test thread got to look.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from cram_teleop.adapters.bus import JointBus, open_session
from cram_teleop.adapters.wire import Flags, JointState
from cram_teleop.core.configurations import cram_configurations

N = 12
Q0 = np.array(cram_configurations().q("straight"))
ZERO = np.zeros(N)
ROOT = Path(__file__).resolve().parents[2]
ROBOT = "simtest"
MS = 1_000_000  # [ns]


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def wait_until(predicate, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.005)
    return predicate()


def clean_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("CRAM_")}
    env["PYTHONUNBUFFERED"] = "1"
    return env


class Drive:
    """A drive-sim subprocess, its log in a temp file; always killed by `stop`."""

    def __init__(self, endpoint: str, robot_id: str, *extra: str):
        self.log_file = tempfile.NamedTemporaryFile("w+", suffix=".log", delete=False)  # noqa: SIM115
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "cram_teleop.app.drive_sim",
                "--robot-id",
                robot_id,
                "--zenoh-connect",
                endpoint,
                "--initial-q",
                "straight",  # the paper's start (the default is the bent home pose)
                *extra,
            ],
            stdout=self.log_file,
            stderr=subprocess.STDOUT,
            env=clean_env(),
            cwd=ROOT,
        )

    def log(self) -> str:
        return Path(self.log_file.name).read_text()

    def stop(self) -> None:
        try:
            if self.proc.poll() is None:
                self.proc.kill()
            self.proc.wait(timeout=5)
        finally:
            self.log_file.close()
            os.unlink(self.log_file.name)


class Rig:
    """The test's server side: command publisher and state recorder for one robot id."""

    def __init__(self, bus: JointBus):
        self.bus = bus
        self._lock = threading.Lock()
        self.states: list[JointState] = []
        self.alive: list[bool] = []
        bus.on_state(self._on_state)
        bus.watch_alive("drive", self._on_alive)
        self.last_seq = 0
        self.sent: list[tuple[int, int]] = []

    def _on_state(self, state: JointState) -> None:
        with self._lock:
            self.states.append(state)

    def _on_alive(self, alive: bool) -> None:
        with self._lock:
            self.alive.append(alive)

    def latest(self) -> JointState:
        with self._lock:
            return self.states[-1]

    def since(self, stamp_ns: int) -> list[JointState]:
        with self._lock:
            return [s for s in self.states if s.stamp_ns >= stamp_ns]

    def send(self, q, flags, seconds: float, rate_hz: float = 200.0) -> int:
        """Publish commands for `seconds`; returns the stamp [ns] right after the last one.

        `sent` holds, per command, the wall clock [ns] read right before and right after the
        publish: the command's own stamp lies between. A bound that a stall of this process
        must not break is judged on the side of the bracket that the stall can only make
        easier (a lower bound on a delay from the stamp before, an upper bound from the one
        after)."""
        period = 1.0 / rate_hz
        end = time.perf_counter() + seconds
        next_t = time.perf_counter()
        self.sent = []
        while True:
            q_now = q(time.perf_counter()) if callable(q) else q
            before = time.time_ns()
            self.last_seq = self.bus.publish_command(q_now, ZERO, flags)
            stamp = time.time_ns()
            self.sent.append((before, stamp))
            next_t += period
            if next_t > end:
                return stamp
            time.sleep(max(0.0, next_t - time.perf_counter()))

    def first_state_after(self, stamp_ns: int, pred, timeout: float = 5.0) -> JointState | None:
        """The first state (by its stamp) sent after `stamp_ns` that satisfies `pred`, waited
        for (a stall of this process or of the drive only makes the wait longer)."""
        deadline = time.monotonic() + timeout
        while True:
            got = [s for s in self.since(stamp_ns) if pred(s)]
            if got or time.monotonic() > deadline:
                return min(got, key=lambda s: s.stamp_ns) if got else None
            time.sleep(0.005)

    def reset(self) -> None:
        """Release any latch and settle at the straight pose."""
        deadline = time.monotonic() + 3.0
        self.send(Q0, Flags.ENABLED, 0.3)
        while time.monotonic() < deadline and np.abs(self.latest().position - Q0).max() > 1e-7:
            self.send(Q0, Flags.ENABLED, 0.1)
        state = self.latest()
        assert not state.flags & (Flags.STOP_LATCHED | Flags.COMMAND_REJECTED)
        np.testing.assert_allclose(state.position, Q0, atol=1e-7)


@pytest.fixture(scope="module")
def server():
    endpoint = free_endpoint()
    with open_session("peer", [endpoint], []) as session:
        yield endpoint, session


@pytest.fixture(scope="module")
def rig(server):
    endpoint, session = server
    with JointBus(session, ROBOT, N) as bus:
        rig = Rig(bus)
        drive = Drive(endpoint, ROBOT, "--log-level", "INFO")
        try:
            if not wait_until(lambda: bool(rig.states), timeout=15):
                pytest.fail(f"the drive published no state; its log:\n{drive.log()}")
            rig.drive = drive
            yield rig
        finally:
            drive.stop()


# --- behaviour -------------------------------------------------------------------------------


def test_starts_at_the_named_straight_pose_and_publishes_at_500_hz(rig):
    """One state per 2 ms tick, in order, a loss only a rare event; the period from the stamps.

    The drive numbers each state (seq +1 per tick) and stamps it when it publishes it, on
    absolute 2 ms deadlines. States go with CongestionControl.DROP (the newest wins): under a
    loaded CI machine a stalled hop may drop one (two were lost in a clean-clone run), which
    is the policy, not the drive's fault; `tests/adapters/test_bus.py` checks that none is lost
    when none need be. So: the seqs received only go up (no reorder, no duplicate); at most
    a tenth of them is missing (a loss is a rare event under load, two in about 200 in that
    run; a tenth missing is a broken stream, and a quarter does not pass); and the median
    interval between received states is the period: an on-time tick lies within its wake-up
    jitter (well under 0.1 ms) of the grid, a late or lost one moves only its own intervals,
    so the median stays the period unless most are late, and a drive on another rate (or
    publishing twice per tick) moves it by 20 % or more. How steadily it keeps 500 Hz under
    load is a speed: `bench/bench_rates.py` measures it.
    """
    assert wait_until(lambda: len(rig.since(time.time_ns() - 400 * MS)) >= 150, timeout=10)
    state = rig.latest()
    np.testing.assert_allclose(state.position, Q0, atol=1e-4)
    window = rig.since(time.time_ns() - 400 * MS)
    seqs = np.array([s.seq for s in window])
    assert np.all(np.diff(seqs) > 0), "states reordered or repeated"
    span = int(seqs[-1] - seqs[0])
    assert len(seqs) - 1 >= 0.9 * span, f"{span + 1 - len(seqs)} of {span + 1} states missing"
    stamps_s = np.array([s.stamp_ns for s in window]) * 1e-9
    period = 1.0 / 500.0
    median = float(np.median(np.diff(stamps_s)))
    assert abs(median - period) < 0.1 * period, f"median interval {median * 1e3:.3f} ms"
    assert rig.alive and rig.alive[-1] is True


def test_follows_commands(rig):
    rig.reset()
    target = Q0.copy()
    target[0] = 0.67  # prismatic [m]
    target[2] = 0.3
    target[5] = -0.2
    rig.send(target, Flags.ENABLED, 0.6)
    # the state the drive sent right after the last command (not the newest this process has
    # received by now: after a stall of the drive or of this process that one is older)
    state = rig.first_state_after(rig.sent[-1][1], lambda s: True)
    assert state is not None
    np.testing.assert_allclose(state.position, target, atol=1e-3)
    assert state.flags & Flags.ENABLED
    assert not state.flags & (Flags.WATCHDOG_STOP | Flags.COMMAND_REJECTED | Flags.STOP_LATCHED)
    assert rig.last_seq - 10 <= state.last_command_seq <= rig.last_seq
    assert np.all(np.abs(state.velocity) < 1e-2)


def test_watchdog_stops_the_drive_when_commands_stop(rig):
    rig.reset()
    t0 = time.perf_counter()

    def moving(t):  # joint 4 at 0.4 rad/s when the commands stop
        q = Q0.copy()
        q[3] = 0.4 * (t - t0)
        return q

    rig.send(moving, Flags.ENABLED, 0.4)
    before_last, after_last = rig.sent[-1]  # the last command's stamp lies between
    stopped = rig.first_state_after(
        before_last, lambda s: s.flags & Flags.WATCHDOG_STOP and not s.velocity.any()
    )
    assert stopped is not None, "the drive did not stop by itself"
    after = rig.since(before_last - 5 * MS)
    moving_states = [s for s in after if not s.flags & Flags.WATCHDOG_STOP]
    assert moving_states and np.abs(moving_states[0].velocity[3]) > 0.1
    tripped = min((s for s in after if s.flags & Flags.WATCHDOG_STOP), key=lambda s: s.stamp_ns)
    # no earlier than 90 ms after the stamp before the last publish, no later than 200 ms
    # after the one after it: a stall of this test between the two cannot fail either bound
    trip_ms = ((tripped.stamp_ns - before_last) / MS, (tripped.stamp_ns - after_last) / MS)
    assert trip_ms[0] >= 90 and trip_ms[1] <= 200, f"watchdog after {trip_ms} ms"
    stop_ms = (stopped.stamp_ns - after_last) / MS
    assert stop_ms <= 250, f"standing still {stop_ms:.0f} ms after the last command"
    assert not tripped.flags & Flags.ENABLED
    final = rig.latest()
    assert final.flags & Flags.WATCHDOG_STOP and not final.velocity.any()
    np.testing.assert_array_equal(final.position, stopped.position)  # and it holds


def test_stop_flag_latches_until_enabled_without_stop(rig):
    rig.reset()
    held = rig.latest().position
    target = Q0.copy()
    target[6] = 0.5
    rig.send(target, Flags.ENABLED | Flags.STOP_LATCHED, 0.2)
    state = rig.first_state_after(rig.sent[-1][1], lambda s: True)  # sent after the last one
    assert state is not None
    assert state.flags & Flags.STOP_LATCHED and not state.flags & Flags.ENABLED
    np.testing.assert_allclose(state.position, held, atol=1e-6)
    assert state.last_command_seq >= rig.last_seq - 10  # a stop is applied

    rig.send(target, Flags.NONE, 0.2)  # neither enabled nor stopping: stays latched
    state = rig.latest()
    assert state.flags & Flags.STOP_LATCHED
    assert not state.flags & Flags.WATCHDOG_STOP  # such commands still feed the watchdog
    np.testing.assert_allclose(state.position, held, atol=1e-6)

    rig.send(target, Flags.ENABLED, 0.5)
    state = rig.latest()
    assert not state.flags & Flags.STOP_LATCHED and state.flags & Flags.ENABLED
    np.testing.assert_allclose(state.position, target, atol=1e-3)


@pytest.mark.parametrize(
    "bad",
    [
        np.where(np.arange(N) == 2, np.nan, Q0),
        np.where(np.arange(N) == 2, 2.0, Q0),  # joint 3 limit is pi/2
        np.where(np.arange(N) == 0, -0.1, Q0),  # prismatic below 0
    ],
    ids=["nan", "above-limit", "below-limit"],
)
def test_bad_commands_are_rejected_and_the_joints_hold(rig, bad):
    rig.reset()
    last_good_seq = rig.last_seq
    rig.send(bad, Flags.ENABLED, 0.2)
    stamp = rig.sent[0][1]  # right after the first bad command went out
    states = rig.since(rig.sent[0][0])
    first = next(i for i, s in enumerate(states) if s.flags & Flags.COMMAND_REJECTED)
    assert (states[first].stamp_ns - stamp) / MS < 100
    after = states[first:]
    assert len(after) > 20 and all(s.flags & Flags.COMMAND_REJECTED for s in after)
    # the last good command applied (the very last may be overwritten in the one-slot
    # mailbox by the first bad one when both land in the same tick)
    applied = {s.last_command_seq for s in after}
    assert len(applied) == 1 and last_good_seq - 10 <= applied.pop() <= last_good_seq
    for s in after:
        np.testing.assert_allclose(s.position, Q0, atol=1e-6)
    assert "command rejected" in rig.drive.log()


def test_reference_subscriber_decodes_live_commands(rig, server):
    endpoint, _ = server
    code = (
        "import sys; sys.path.insert(0, 'examples'); import reference_subscriber as r; "
        f"r.main(connect={endpoint!r}, robot_id={ROBOT!r}, count=5)"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", code],
        cwd=ROOT,
        env=clean_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 15
        while proc.poll() is None and time.monotonic() < deadline:
            rig.send(Q0, Flags.ENABLED, 0.05)
        out, err = proc.communicate(timeout=5)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=5)
    assert proc.returncode == 0, err
    lines = [line for line in out.splitlines() if line.startswith("command")]
    assert len(lines) == 5, out
    assert "flags=0x1" in lines[-1] and "q[0]=0.65" in lines[-1], lines[-1]


def test_reference_subscriber_in_the_docs_is_the_example_file():
    example = (ROOT / "examples" / "reference_subscriber.py").read_text()
    doc = (ROOT / "docs" / "protocol.md").read_text()
    assert f"```python\n{example}```" in doc
    assert len(example.splitlines()) < 40
    imports = [line for line in example.splitlines() if line.startswith(("import", "from"))]
    assert imports == ["import struct", "import zenoh"]


# --- process lifetime ------------------------------------------------------------------------


@pytest.fixture
def lone_drive(server):
    """A drive of its own robot id, and the rig watching it."""
    endpoint, session = server
    robot_id = f"lone{time.monotonic_ns() % 10**6}"
    with JointBus(session, robot_id, N) as bus:
        rig = Rig(bus)
        drive = Drive(endpoint, robot_id, "--lease-ms", "500")
        try:
            if not wait_until(lambda: rig.alive == [True] and rig.states, timeout=15):
                pytest.fail(f"the drive did not come up; its log:\n{drive.log()}")
            yield rig, drive
        finally:
            drive.stop()


def test_sigkill_drops_the_liveliness_token_fast(lone_drive):
    rig, drive = lone_drive
    t0 = time.monotonic()
    drive.proc.send_signal(signal.SIGKILL)
    assert wait_until(lambda: rig.alive == [True, False], timeout=3)
    assert time.monotonic() - t0 < 1.0


def test_hung_drive_is_detected_by_the_lease(lone_drive):
    """SIGSTOP keeps the TCP connection open: only the 500 ms lease can tell it is gone."""
    rig, drive = lone_drive
    t0 = time.monotonic()
    drive.proc.send_signal(signal.SIGSTOP)
    assert wait_until(lambda: rig.alive == [True, False], timeout=3)
    assert 0.2 < time.monotonic() - t0 < 1.5


def test_sigterm_stops_cleanly(lone_drive):
    rig, drive = lone_drive
    drive.proc.send_signal(signal.SIGTERM)
    assert drive.proc.wait(timeout=5) == 0
    assert wait_until(lambda: rig.alive == [True, False], timeout=2)
    assert "stopped after" in drive.log()


@pytest.mark.parametrize(
    "flags",
    [["--initial-q", "0.65,0"], ["--robot-id", "a/b"], ["--rate-hz", "-1"]],
    ids=["initial-q", "robot-id", "rate"],
)
def test_bad_settings_exit_with_2(flags):
    proc = subprocess.run(
        [sys.executable, "-m", "cram_teleop.app.drive_sim", *flags],
        capture_output=True,
        text=True,
        timeout=20,
        env=clean_env(),
        cwd=ROOT,
    )
    assert proc.returncode == 2, proc.stderr
