"""Safety under interleaved faults, black-box: a hypothesis state machine against a real
`serve --with-drive-sim` (its controller and drive as supervised subprocesses, Zenoh on
127.0.0.1, the API over a real socket).

The machine interleaves config patches (valid and not), stops, enables, motion requests,
SIGKILLs of the controller child and of the drive child, and floods of non-finite drive
states published on the bus. After every step, every motor command published since the
previous step is judged against the robot description, not against the code under test:

- finite, and inside the description's joint limits;
- every joint speed within the description's v_max;
- between consecutive commands of one controller process (seq + 1, so one tick apart at the
  fixed 500 Hz), both enabled: the change of velocity within the description's a_max * dt;
- the tip's true displacement between consecutive commands, the second enabled, at most the
  start-up EE speed cap (0.25 m/s) * dt, by Pinocchio's own FK of the two commanded q;
- no enabled command stamped after a stop, a controller kill, a drive loss or a drive fault
  took effect, unless an enable was requested after it ("the arm never moves without an
  explicit enable since the last stop").

Each event's time is when it is known to be in force: the status shows the stop latched, the
fault or the drive loss (the status is published after the tick that latched it), or the
moment of the SIGKILL (a dead process sends nothing; its successor must start stopped).
Commands are judged by their own send stamp (the sender's wall clock, this machine's).
"""

from __future__ import annotations

import functools
import math
import os
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
import pinocchio as pin
import pytest
from hypothesis import HealthCheck, Phase, settings
from hypothesis import strategies as st
from hypothesis.stateful import (
    RuleBasedStateMachine,
    invariant,
    precondition,
    rule,
    run_state_machine_as_test,
)

from cram_teleop.adapters import wire
from cram_teleop.adapters.bus import JointBus, keys, open_session
from cram_teleop.core.robot import load_robot
from cram_teleop.testing import CramServer

pytestmark = pytest.mark.slow

N = 12
RATE_HZ = 500.0  # serve's default loop rate; no patch below changes it
DT = 1.0 / RATE_HZ
EE_SPEED_CAP = 0.25  # [m/s] the start-up default cap (serve is started without a higher one)
REL = 1e-6  # the controller's own limits use a 0.999 factor and 1e-12 relative slack
RESTART_TIMEOUT_S = 60.0  # a new process imports, loads the robot and connects

ROBOT = load_robot()
LIM = ROBOT.limits

# Patches: in range, and ones that must be refused whole (422) without latching anything.
PATCHES = [
    {"lambda_max": 0.03},
    {"ee_speed_max": 0.2},
    {"ee_speed_max": 0.25},
    {"margin_revolute": 0.05, "margin_prismatic": 0.004},
    {"v_max": [float(v) * 0.5 for v in LIM.v_max]},
    {"a_max": [float(a) * 0.5 for a in LIM.a_max]},
    {"v_max": [float(v) for v in LIM.v_max], "a_max": [float(a) for a in LIM.a_max]},
    {"ee_speed_max": 5.0},  # above the cap
    {"ee_speed_max": 1e308},
    {"margin_revolute": 2.0},  # leaves a joint no range
    {"v_max": [float(v) * 2.0 for v in LIM.v_max]},  # above the description
    {"a_max": [float(a) * 2.0 for a in LIM.a_max]},
    {"lambda_max": -1.0},
]


def children(pid: int) -> list[int]:
    out: list[int] = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        out += [int(c) for c in (task / "children").read_text().split()]
    return out


def child_pid(serve_pid: int, role: bytes) -> int | None:
    for pid in children(serve_pid):
        try:
            argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        except FileNotFoundError:
            continue
        if role in argv:
            return pid
    return None


def tip(q: np.ndarray) -> np.ndarray:
    """The end effector's position [m] by Pinocchio's FK (independent of the kernels)."""
    model, data = ROBOT.model, ROBOT.model.createData()
    pin.framesForwardKinematics(model, data, np.asarray(q, dtype=float))
    return data.oMf[model.getFrameId(ROBOT.ee_frame)].translation.copy()


@dataclass
class Ledger:
    """What the test knows: commands seen, and when motion was disabled or an enable asked."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    commands: list[wire.JointCommand] = field(default_factory=list)
    judged: int = 0
    disabled_ns: list[tuple[int, str]] = field(default_factory=list)
    enable_requests_ns: list[int] = field(default_factory=list)
    last: wire.JointCommand | None = None

    def on_command(self, cmd: wire.JointCommand) -> None:
        with self.lock:
            self.commands.append(cmd)

    def disabled(self, why: str) -> None:
        self.disabled_ns.append((time.time_ns(), why))

    def why_disabled_at(self, stamp_ns: int) -> str | None:
        """The latest disabling event before `stamp_ns` with no enable request after it."""
        before = [(t, why) for t, why in self.disabled_ns if t <= stamp_ns]
        if not before:
            return None
        t, why = before[-1]
        if any(t < e <= stamp_ns for e in self.enable_requests_ns):
            return None
        return why


class Rig:
    def __init__(self) -> None:
        self.server = CramServer().start()
        self.http = httpx.Client(
            base_url=f"{self.server.url}/api/v1",
            headers={"Authorization": f"Bearer {self.server.token}"},
            timeout=10.0,
        )
        self.session = open_session("peer", [], [self.server.zenoh_endpoint])
        self.bus = JointBus(self.session, self.server.robot_id, N)
        self.ledger = Ledger()
        self.problems: list[str] = []  # the first failure, if any (see `recorded`)
        self.steps: list[str] = []
        self.controller_kills = 0
        self.bus.on_command(self.ledger.on_command)
        self.injector = self.session.declare_publisher(keys(self.server.robot_id).state)

    def state(self) -> dict | None:
        r = self.http.get("/state")
        return r.json() if r.status_code == 200 else None

    def wait_state(self, pred, timeout: float, what: str) -> dict:
        deadline = time.monotonic() + timeout
        last = None
        while time.monotonic() < deadline:
            last = self.state()
            if last is not None and pred(last):
                return last
            time.sleep(0.02)
        raise AssertionError(f"{what}: not within {timeout:g} s (last state {last})")

    def close(self) -> None:
        self.http.close()
        self.bus.close()
        self.session.close()
        self.server.stop()


@pytest.fixture(scope="module")
def rig():
    r = Rig()
    try:
        yield r
    finally:
        r.close()


def recorded(step):
    """Run a rule or invariant; record its failure instead of raising it.

    The system under test lives outside hypothesis, so a failing sequence cannot be replayed
    (hypothesis would report a confusing FlakyStrategyDefinition instead of the failure):
    the first failure is recorded with the steps that led to it, every later step is a
    no-op, and the test asserts that nothing was recorded.
    """

    @functools.wraps(step)
    def run(self, *args, **kwargs):
        rig = self.rig
        if rig.problems:
            return
        rig.steps.append(f"{step.__name__}({', '.join(f'{k}={v!r}' for k, v in kwargs.items())})")
        try:
            step(self, *args, **kwargs)
        except AssertionError as exc:
            rig.problems.append(f"{step.__name__}: {exc}")

    return run


class SafetyMachine(RuleBasedStateMachine):
    rig: Rig

    def expect(self, condition, message) -> None:
        if not condition:
            raise AssertionError(message)

    def __init__(self) -> None:
        super().__init__()
        self.controller_kills = 0  # in this example
        self.rig.steps.append("--- a new example")
        self._start()

    @recorded
    def _start(self) -> None:
        # every example starts from a known state: stopped, then explicitly enabled
        rig = self.rig
        rig.http.post("/stop")
        rig.wait_state(lambda s: s.get("stop_latched"), 10, "stop at the start")
        rig.ledger.disabled("start of an example")
        self._enable_until_enabled()

    def _enable_until_enabled(self, timeout: float = RESTART_TIMEOUT_S) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.rig.ledger.enable_requests_ns.append(time.time_ns())
            r = self.rig.http.post("/enable")
            self.expect(r.status_code in (200, 409, 503), (r.status_code, r.text))
            try:
                self.rig.wait_state(lambda s: s.get("enabled"), 1.0, "enabled")
                return
            except AssertionError:
                continue
        raise AssertionError(f"could not enable within {timeout:g} s: {self.rig.state()}")

    # --- the operator ------------------------------------------------------------------

    @rule()
    @recorded
    def stop(self) -> None:
        r = self.rig.http.post("/stop")
        self.expect(r.status_code == 200, (r.status_code, r.text))
        self.rig.wait_state(lambda s: s.get("stop_latched"), 10, "the stop latched")
        self.rig.ledger.disabled("stop")

    @rule()
    @recorded
    def enable(self) -> None:
        self.rig.ledger.enable_requests_ns.append(time.time_ns())
        r = self.rig.http.post("/enable")
        self.expect(r.status_code in (200, 409, 503), (r.status_code, r.text))

    @rule(patch=st.sampled_from(PATCHES))
    @recorded
    def patch_config(self, patch: dict) -> None:
        r = self.rig.http.patch("/config", json=patch)
        self.expect(r.status_code in (200, 422, 503), (patch, r.status_code, r.text))
        if r.status_code == 422:
            self.expect("detail" in r.json(), r.text)

    @rule(
        offset=st.tuples(*[st.floats(-0.06, 0.06)] * 3),
        wait_s=st.sampled_from([0.05, 0.3, 0.8]),
    )
    @recorded
    def move(self, offset, wait_s: float) -> None:
        s = self.rig.state()
        if s is None or not s.get("enabled"):
            return
        pose = {
            "position": (np.asarray(s["ee"]["position"]) + np.asarray(offset)).tolist(),
            "wxyz": s["ee"]["wxyz"],
        }
        r = self.rig.http.put("/target", json=pose, params={"wait": "false"})
        self.expect(r.status_code in (200, 202, 409, 503), (r.status_code, r.text))
        time.sleep(wait_s)

    @rule(joint=st.integers(1, N - 1), sign=st.sampled_from([-1.0, 1.0]))
    @recorded
    def jog_joint(self, joint: int, sign: float) -> None:
        velocity = [0.0] * N
        velocity[joint] = sign * float(LIM.v_max[joint])  # as fast as the joint may go
        for _ in range(5):
            r = self.rig.http.post("/jog/joints", json={"velocity": velocity, "duration": 0.1})
            self.expect(r.status_code in (200, 202, 409, 503), (r.status_code, r.text))
            time.sleep(0.05)

    # --- faults -------------------------------------------------------------------------

    # serve's supervisor gives up after 5 restarts within 60 s (a crash loop is not restarted
    # for ever): each of the 4 examples kills the controller at most once. The limit is the
    # example's own state: a precondition on state kept across examples (a count over the
    # whole run) changes which rules a replayed prefix of draws selects, and hypothesis then
    # fails the run as an inconsistent data generation (FlakyStrategyDefinition, seen once
    # in six runs).
    @precondition(lambda self: self.controller_kills < 1)
    @rule()
    @recorded
    def kill_controller(self) -> None:
        self.controller_kills += 1
        self.rig.controller_kills += 1
        pid = child_pid(self.rig.server.proc.pid, b"controller")
        if pid is None:
            return
        os.kill(pid, signal.SIGKILL)
        self.rig.ledger.disabled("controller killed")
        self.rig.wait_state(
            lambda s: (
                s.get("controller_connected", True)
                and s.get("fresh", True)
                and child_pid(self.rig.server.proc.pid, b"controller") not in (None, pid)
            ),
            RESTART_TIMEOUT_S,
            "the controller restarted",
        )
        self.rig.wait_state(lambda s: s.get("stop_latched"), RESTART_TIMEOUT_S, "restart stopped")

    @rule()
    @recorded
    def kill_drive(self) -> None:
        pid = child_pid(self.rig.server.proc.pid, b"drive-sim")
        if pid is None:
            return
        os.kill(pid, signal.SIGKILL)
        s = self.rig.wait_state(
            lambda s: not s.get("enabled") or not s.get("drive_connected"), 5, "drive lost"
        )
        self.rig.ledger.disabled(f"drive killed ({s['code']})")
        self.rig.wait_state(lambda s: s.get("drive_connected"), RESTART_TIMEOUT_S, "drive back")

    @rule(count=st.integers(5, 40))
    @recorded
    def bad_drive_states(self, count: int) -> None:
        s = self.rig.state()
        q = np.asarray(s["q_command"] if s else np.zeros(N), dtype=float).copy()
        q[6] = math.nan
        for i in range(count):
            self.rig.injector.put(wire.encode_state(i + 1, 0, time.time_ns(), q, np.zeros(N), 0))
            time.sleep(0.002)
        st_ = self.rig.wait_state(lambda s: not s.get("enabled"), 5, "bad states held the arm")
        self.expect(st_["code"] in ("DRIVE_FAULT", "ESTOP", "DRIVE_LOST", "CONTROLLER_LOST"), st_)
        self.rig.ledger.disabled(f"bad drive states ({st_['code']})")

    # --- the properties -----------------------------------------------------------------

    @invariant()
    @recorded
    def every_command_is_within_the_limits(self) -> None:
        led = self.rig.ledger
        with led.lock:
            new = led.commands[led.judged :]
            led.judged = len(led.commands)
        for cmd in new:
            q, v = np.asarray(cmd.position), np.asarray(cmd.velocity)
            self.expect(np.isfinite(q).all() and np.isfinite(v).all(), cmd)
            self.expect(np.all(q >= LIM.q_min - 1e-12) and np.all(q <= LIM.q_max + 1e-12), q)
            self.expect(np.all(np.abs(v) <= LIM.v_max * (1 + REL)), v)
            enabled = bool(cmd.flags & wire.Flags.ENABLED)
            if enabled:
                why = led.why_disabled_at(cmd.stamp_ns)
                self.expect(why is None, f"an enabled command (seq {cmd.seq}) after: {why}")
            prev = led.last
            led.last = cmd
            if prev is None or cmd.seq != (prev.seq + 1) & 0xFFFFFFFF or not enabled:
                continue
            step_m = float(np.linalg.norm(tip(q) - tip(np.asarray(prev.position))))
            self.expect(
                step_m <= EE_SPEED_CAP * DT * (1 + REL),
                (f"tip moved {step_m / DT:.4f} m/s between seq {prev.seq} and {cmd.seq}"),
            )
            if prev.flags & wire.Flags.ENABLED:
                dv = np.abs(v - np.asarray(prev.velocity))
                self.expect(
                    np.all(dv <= LIM.a_max * DT * (1 + REL) + 1e-12),
                    (f"acceleration {np.max(dv / DT):.3f} between seq {prev.seq} and {cmd.seq}"),
                )


def test_no_command_leaves_the_limits_or_moves_without_an_enable(rig):
    SafetyMachine.rig = rig
    run_state_machine_as_test(
        SafetyMachine,
        settings=settings(
            max_examples=4,
            stateful_step_count=10,
            deadline=None,
            suppress_health_check=list(HealthCheck),
            # the system under test is outside hypothesis: replaying or shrinking a failing
            # sequence would not reproduce it, so the first failure is reported as it ran
            phases=(Phase.generate,),
            database=None,
            # the same sequences in every run: a random draw could be all kills and stops,
            # leaving too few commands for the properties to mean anything (seen once: 407)
            derandomize=True,
        ),
    )
    assert not rig.problems, "\n".join([*rig.problems, "steps:", *rig.steps[-40:]])
    assert rig.ledger.judged > 1000, "too few commands were judged to mean anything"
