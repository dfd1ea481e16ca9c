"""Bad drive states injected on the real bus into a real controller process.

NaN, infinite, out-of-range and out-of-sequence states, and a second drive simulator with the
same robot id: the controller logs no traceback, reports DRIVE_FAULT with counts, holds the
arm, and enables again once the bad states have stopped (and only then), without a jump.
"""

from __future__ import annotations

import math
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from test_faults import Observer, assert_latched_for, stop_all

from cram_teleop.adapters import wire
from cram_teleop.adapters.bus import keys
from cram_teleop.core.robot import load_robot
from cram_teleop.testing import CI_CONFIG, WELL_CONDITIONED_Q, free_port, spawn_cram

ROBOT = load_robot()
N = ROBOT.n
KEYS = keys("cram")
EE_SPEED_CAP = 0.25  # [m/s] the default cap (docs/safety.md)
Q0 = np.array(WELL_CONDITIONED_Q)


def spawn_controller(endpoint: str, log: Path) -> subprocess.Popen:
    """The controller with its log (stderr) kept, to look for tracebacks."""
    return subprocess.Popen(
        [sys.executable, "-m", "cram_teleop.cli", "controller", "--zenoh-listen", endpoint],
        stdout=subprocess.DEVNULL,
        stderr=log.open("wb"),
    )


def injector(obs: Observer) -> zenoh.Publisher:
    """A publisher on the state key that attaches no source info (like a foreign program);
    BLOCK, so that every injected state arrives and the counts are exact."""
    return obs.session.declare_publisher(
        KEYS.state, congestion_control=zenoh.CongestionControl.BLOCK
    )


def inject(pub: zenoh.Publisher, positions, seqs, period_s: float = 0.002) -> None:
    for p, seq in zip(positions, seqs, strict=True):
        pub.put(wire.encode_state(seq, 0, time.time_ns(), p, np.zeros(N), 0))
        time.sleep(period_s)


def enable(obs: Observer, timeout: float = 10.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        obs.client.enable("test")
        st = obs.client.wait_status(lambda s: s["enabled"], 0.5)
        if st is not None:
            return st
    raise AssertionError(f"did not enable: {obs.client.status}")


def log_size(log: Path) -> int:
    return log.stat().st_size


def check_log(log: Path, since: int, max_rejection_lines: int) -> None:
    """No traceback in the whole log; from byte `since` on, 1..max lines on rejections."""
    whole = log.read_bytes()
    text = whole.decode(errors="replace")
    assert "Traceback" not in text and "control tick failed" not in text, text[-3000:]
    new = whole[since:].decode(errors="replace")
    lines = [ln for ln in new.splitlines() if "drive state rejected" in ln]
    assert 1 <= len(lines) <= max_rejection_lines, lines


@pytest.fixture(scope="module")
def drive_rig():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    log = Path(tempfile.mkdtemp(prefix="cram-drive-faults-")) / "controller.log"
    controller = spawn_controller(endpoint, log)
    obs = Observer(endpoint)
    drive = spawn_cram(
        "drive-sim", "--zenoh-connect", endpoint, "--initial-q", ",".join(map(str, Q0))
    )
    try:
        assert obs.client.wait_status(lambda s: s["drive_connected"], 30), "no drive"
        obs.client.configure(dict(CI_CONFIG), "test")
        assert obs.client.wait_status(lambda s: s["config_version"] >= 1, 5)
        enable(obs, 20)
        yield obs, endpoint, log
    finally:
        obs.close()
        stop_all(drive, controller)


@pytest.mark.parametrize("bad", ["nan", "inf", "out_of_range"])
def test_bad_states_latch_drive_fault_hold_the_arm_and_clear_on_enable(drive_rig, bad):
    obs, _, log = drive_rig
    enable(obs)
    since = log_size(log)
    st0 = obs.client.status
    counts0 = dict(st0["drive_faults"])
    kind = "non_finite" if bad in ("nan", "inf") else "out_of_range"
    p = np.array(st0["q_measured"])
    if bad == "nan":
        p[6] = math.nan
    elif bad == "inf":
        p[6] = -math.inf
    else:
        p[6] = ROBOT.limits.q_max[6] + 0.1
    pub = injector(obs)
    t0 = time.monotonic()
    inject(pub, [p] * 500, range(1, 501))
    pub.undeclare()
    hit = obs.first_status_after(t0, lambda s: s["code"] == "DRIVE_FAULT")
    assert hit is not None, "no DRIVE_FAULT"
    st = obs.client.wait_status(lambda s: s["drive_faults"][kind] - counts0[kind] == 500, 10)
    assert st is not None, obs.client.status["drive_faults"]
    assert not st["enabled"] and st["drive_fault"]
    # the arm holds: no enabled command after the fault, and the position does not change
    time.sleep(0.2)
    held = obs.commands_after(hit[0] + 0.01)
    assert held and not any(c.flags & wire.Flags.ENABLED for c in held)
    assert np.ptp([c.position for c in held], axis=0).max() < 1e-9
    assert all(np.all(np.isfinite(c.position)) for c in held)
    # the fault latched: still there after the bad states stopped, until an explicit enable.
    # Judged on the controller's own clock (its tick count), on every status it sent over
    # half a second, not on one reading of the client: a pause of this test process (a
    # garbage collection over the module's recorded streams) delays the statuses, and the
    # client then says CONTROLLER_LOST, which is about the link, not the latch.
    assert_latched_for(obs, hit, st, "DRIVE_FAULT", 0.5)
    st = enable(obs)
    assert st["drive_fault"] == "" and st["code"] != "DRIVE_FAULT"
    # 500 bad states in about 1.5 s: one log line a second at most
    check_log(log, since, max_rejection_lines=math.ceil(time.monotonic() - t0) + 1)


def test_a_second_drive_on_the_state_key_stops_the_arm_and_says_so(drive_rig):
    obs, endpoint, log = drive_rig
    enable(obs)
    since = log_size(log)
    q_first = np.array(obs.client.status["q_measured"])
    q_second = q_first.copy()
    q_second[6] += 0.4  # the second drive sits 0.4 rad away on joint 6
    t0 = time.monotonic()
    second = spawn_cram(
        "drive-sim", "--zenoh-connect", endpoint, "--initial-q", ",".join(map(str, q_second))
    )
    try:
        hit = obs.first_status_after(
            t0, lambda s: "two drives publish states" in s["drive_fault"], timeout=20
        )
        assert hit is not None, obs.client.status
        assert hit[1]["code"] == "DRIVE_FAULT" and not hit[1]["enabled"]
        time.sleep(0.5)
        # the measured joints never took the second drive's values
        with obs.lock:
            measured = [s["q_measured"][6] for t, s in obs.statuses if t >= t0]
        assert np.max(np.abs(np.array(measured) - q_first[6])) < 1e-6
        # no enable while both publish
        obs.client.enable("test")
        time.sleep(0.3)
        st = obs.client.status
        assert not st["enabled"] and "bad drive states" in st["last_rejection"]
    finally:
        stop_all(second)
    time.sleep(0.6)
    st = obs.client.status
    assert not st["enabled"], "the fault latches until an explicit enable"
    q_drive = np.array(st["q_measured"])
    t_enable = time.monotonic()
    enable(obs)
    time.sleep(0.3)
    commands = [c for c in obs.commands_after(t_enable) if c.flags & wire.Flags.ENABLED]
    assert commands
    # no jump: the first enabled command starts where the (remaining) drive is, and the tip
    # moves no faster than the cap from there on
    tips = [ROBOT.fk(q_drive)[:3, 3]] + [ROBOT.fk(c.position)[:3, 3] for c in commands]
    dt = 1.0 / 500.0
    steps = np.linalg.norm(np.diff(tips, axis=0), axis=1)
    assert steps.max() <= EE_SPEED_CAP * dt * (1 + 1e-6), steps.max() / dt
    check_log(log, since, max_rejection_lines=math.ceil(time.monotonic() - t0) + 1)


@pytest.fixture
def stream_rig():
    """The controller, and the test as a drive that attaches no source info (the seq is the
    only way to tell its states apart)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    log = Path(tempfile.mkdtemp(prefix="cram-drive-seq-")) / "controller.log"
    controller = spawn_controller(endpoint, log)
    obs = Observer(endpoint)
    token = obs.session.liveliness().declare_token(KEYS.alive_drive)
    pub = injector(obs)
    stop = threading.Event()
    seq = [0]

    def run() -> None:
        while not stop.is_set():
            seq[0] += 1
            pub.put(wire.encode_state(seq[0], 0, time.time_ns(), Q0, np.zeros(N), 0))
            time.sleep(0.002)

    thread = threading.Thread(target=run, daemon=True)
    try:
        thread.start()
        assert obs.client.wait_status(lambda s: s["drive_connected"], 30), "not connected"
        obs.client.configure(dict(CI_CONFIG), "test")
        assert obs.client.wait_status(lambda s: s["config_version"] >= 1, 5)
        enable(obs, 20)
        yield obs, pub, seq, log
    finally:
        stop.set()
        thread.join(2)
        token.undeclare()
        obs.close()
        stop_all(controller)


def test_states_whose_seq_goes_back_latch_drive_fault(stream_rig):
    obs, pub, seq, log = stream_rig
    since = log_size(log)
    t0 = time.monotonic()
    back = max(1, seq[0] - 1000)
    inject(pub, [Q0] * 50, range(back, back + 50))
    hit = obs.first_status_after(t0, lambda s: s["code"] == "DRIVE_FAULT")
    assert hit is not None
    st = obs.client.wait_status(lambda s: s["drive_faults"]["sequence"] == 50, 10)
    assert st is not None, obs.client.status["drive_faults"]
    assert "seq went from" in st["drive_fault"] and not st["enabled"]
    time.sleep(0.5)
    st = enable(obs)
    assert st["code"] != "DRIVE_FAULT"
    check_log(log, since, max_rejection_lines=math.ceil(time.monotonic() - t0) + 1)
