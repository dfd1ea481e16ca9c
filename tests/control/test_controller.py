"""The controller's tick, driven deterministically (no threads, explicit time)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, precondition, rule

from cram_teleop.control.config import ControllerConfig
from cram_teleop.control.controller import (
    DRIVE_SETTLE_S,
    Controller,
    Event,
    EventKind,
    MeasuredState,
    Mode,
    StatusCode,
    TickInputs,
)
from cram_teleop.core.inputs import parse_joint_jog, parse_pose, parse_twist
from cram_teleop.core.robot import load_robot
from cram_teleop.core.transforms import matrix_to_wxyz
from cram_teleop.errors import InvalidInput

ROBOT = load_robot()
# A well-conditioned pose (Delta_H ~ 0.65), inside the +-45 deg dead zone except joint 6.
HOME = np.array([0.65, 0.51, -0.54, -0.3, 0.67, -0.84, 0.74, -0.89, 0.01, -0.54, -0.3, 0.34])
DT = 0.002


class Rig:
    """A controller plus an ideal drive that reports the last commanded position."""

    def __init__(self, q0=HOME, settle=True, **config):
        self.config = ControllerConfig.from_robot(ROBOT, **config)
        self.ctrl = Controller(ROBOT, self.config, q0)
        self.t = 0.0
        self.drive_q = np.array(q0, dtype=float)
        self.seq = 0
        self.drive_on = True
        self.commands = []
        self.statuses = []
        if settle:  # the first connection enables after a steady state stream
            while not self.tick()[1].enabled:
                pass

    def tick(self, **inputs):
        self.t += self.ctrl.config.dt
        if self.drive_on:
            self.seq += 1
            inputs.setdefault("measured", MeasuredState(self.drive_q.copy(), self.seq, self.t))
        cmd, status = self.ctrl.tick(self.t, TickInputs(**inputs))
        if self.drive_on and cmd.enabled:
            self.drive_q = cmd.position.copy()
        self.commands.append(cmd)
        self.statuses.append(status)
        return cmd, status

    def run(self, n, **inputs):
        out = None
        for i in range(n):
            out = self.tick(**(inputs if i == 0 else {}))
        return out


def pose_of(q):
    T = ROBOT.fk(q)
    return parse_pose(T[:3, 3], matrix_to_wxyz(T[:3, :3]))


def test_waits_for_a_steady_drive_then_enables_idle():
    rig = Rig(settle=False)
    rig.drive_on = False
    _, st0 = rig.tick()
    assert st0.code is StatusCode.DRIVE_LOST and not st0.enabled
    rig.drive_on = True
    settle_ticks = round(DRIVE_SETTLE_S / DT)
    for _ in range(settle_ticks // 2):
        _, st = rig.tick()
        assert st.code is StatusCode.DRIVE_LOST and st.drive_connected  # settling
    rig.drive_on = False  # a hiccup while settling restarts the wait
    for _ in range(60):
        rig.tick()
    rig.drive_on = True
    codes = [rig.tick()[1].code for _ in range(settle_ticks + 2)]
    assert codes[settle_ticks - 2] is StatusCode.DRIVE_LOST
    cmd, st1 = rig.tick()
    assert st1.code is StatusCode.IDLE and st1.enabled and st1.drive_connected
    np.testing.assert_allclose(cmd.position, HOME)
    np.testing.assert_array_equal(cmd.velocity, 0.0)


def test_tracks_a_target_to_convergence_within_speed_limits():
    rig = Rig()
    rig.tick()
    goal = HOME + 0.05
    target = pose_of(goal)
    rig.tick(target=(target, rig.t, "test"))
    codes = []
    for _ in range(1500):
        _, status = rig.tick()
        codes.append(status.code)
    assert status.code is StatusCode.CONVERGED, status
    assert status.error_position < 5e-4
    assert StatusCode.TRACKING in codes
    positions = np.array([ROBOT.fk(c.position)[:3, 3] for c in rig.commands[1:]])
    speed = np.linalg.norm(np.diff(positions, axis=0), axis=1) / DT
    assert speed.max() <= 0.25 * (1 + 1e-6)  # ISO 10218 reduced speed default


def test_stop_latches_and_enable_starts_no_motion():
    rig = Rig()
    rig.tick()
    rig.tick(target=(pose_of(HOME + 0.2), rig.t, "test"))
    rig.run(50)
    _, status = rig.tick(events=[Event(EventKind.STOP)])
    assert status.code is StatusCode.ESTOP and status.stop_latched
    held = rig.drive_q.copy()
    for _ in range(50):
        cmd, status = rig.tick(target=(pose_of(HOME), rig.t, "test"))  # ignored while stopped
        assert status.code is StatusCode.ESTOP
        assert not cmd.enabled and cmd.stop_latched
        np.testing.assert_array_equal(cmd.velocity, 0.0)
        np.testing.assert_allclose(cmd.position, held)
    cmd, status = rig.tick(events=[Event(EventKind.ENABLE)])
    assert status.enabled and status.target is None
    for _ in range(100):
        cmd, status = rig.tick()
        np.testing.assert_allclose(cmd.position, held, atol=1e-12)  # no motion after enable
    assert status.code is StatusCode.IDLE


def test_drive_loss_is_detected_and_needs_a_re_enable_without_jump():
    rig = Rig()
    rig.tick()
    rig.tick(target=(pose_of(HOME + 0.2), rig.t, "test"))
    rig.run(20)
    rig.drive_on = False
    lost_at = None
    for _ in range(100):
        cmd, status = rig.tick()
        if status.code is StatusCode.DRIVE_LOST:
            lost_at = lost_at or rig.t
            assert not cmd.enabled
    assert lost_at is not None
    # the drive comes back somewhere else (it was restarted): no motion until enable
    rig.drive_on = True
    rig.drive_q = HOME - 0.1
    for _ in range(20):
        cmd, status = rig.tick()
        assert status.code is StatusCode.DRIVE_LOST and not cmd.enabled
    cmd, status = rig.tick(events=[Event(EventKind.ENABLE)])
    np.testing.assert_allclose(cmd.position, HOME - 0.1)  # re-synced, the old target gone
    assert status.target is None


def test_drive_liveliness_loss_is_immediate():
    rig = Rig()
    rig.tick()
    _, status = rig.tick(drive_alive=False)
    assert status.code is StatusCode.DRIVE_LOST


def test_twist_jog_is_hold_to_run():
    rig = Rig()
    rig.tick()
    jog = parse_twist([0.05, 0, 0], [0, 0, 0], "base", 0.1)
    p0 = ROBOT.fk(rig.drive_q)[:3, 3]
    for _ in range(40):  # refreshed every tick for 80 ms
        rig.tick(twist=(jog, rig.t, "test"))
    p1 = ROBOT.fk(rig.drive_q)[:3, 3]
    assert p1[0] - p0[0] > 0.8 * 0.05 * 40 * DT
    assert abs(p1[1] - p0[1]) < 1e-4
    codes = [rig.tick()[1].code for _ in range(200)]  # no refresh
    assert StatusCode.HALTED_STALE_INPUT in codes
    vel = np.array([c.velocity for c in rig.commands[-200:]])
    assert np.all(np.abs(vel[-1]) < 1e-9)  # stopped
    # stopping stayed within the acceleration limits
    assert np.all(np.abs(np.diff(vel, axis=0)) <= ROBOT.limits.a_max * DT * (1 + 1e-9) + 1e-12)


def test_joint_jog_moves_one_joint_and_respects_its_limit():
    rig = Rig()
    rig.tick()
    jog = parse_joint_jog({2: 1.0}, 12, 1.0)
    q_before = rig.drive_q.copy()
    for _ in range(5000):  # the EE speed limit slows this joint to ~0.25 rad/s
        rig.tick(joint_jog=(jog, rig.t, "test"))
    moved = rig.drive_q - q_before
    assert abs(moved[2]) > 0.1
    assert np.count_nonzero(np.abs(moved) > 1e-12) == 1
    assert rig.drive_q[2] <= ROBOT.limits.q_max[2] - math.radians(1.0) + 1e-12
    assert rig.statuses[-1].code is StatusCode.JOINT_LIMIT


def test_bad_config_patch_is_reported_and_not_applied():
    rig = Rig()
    rig.tick()
    _, status = rig.tick(events=[Event(EventKind.CONFIG, config={"rate_hz": 5000})])
    assert status.code is StatusCode.INVALID_INPUT
    assert "rate_hz" in status.last_rejection
    assert rig.ctrl.config.rate_hz == 500
    _, status = rig.tick(
        events=[Event(EventKind.CONFIG, config={"lambda_max": 0.05, "W": [1, 1, 10]})]
    )
    assert rig.ctrl.config.ik.lambda_max == 0.05
    assert rig.ctrl.config.ik.W[2, 2] == 10
    assert status.config_version == 1


def test_config_rejects_unknown_fields_and_limits_above_the_drive():
    cfg = ControllerConfig.from_robot(ROBOT)
    with pytest.raises(InvalidInput, match="unknown"):
        cfg.patched({"turbo": True})
    with pytest.raises(InvalidInput, match="exceeds"):
        cfg.patched({"v_max": [10.0] * 12})
    with pytest.raises(InvalidInput, match="damping"):
        cfg.patched({"damping": "magic"})


def test_status_reports_near_singular_at_the_straight_pose():
    straight = np.array([0.65] + [0.0] * 11)
    rig = Rig(q0=straight)
    rig.tick()
    rig.tick(
        target=(pose_of(straight + np.array([0, 0.2, 0.1, 0, 0, 0, 0, 0, 0, 0, 0, 0])), rig.t, "t")
    )
    _, status = rig.tick()
    assert status.code is StatusCode.NEAR_SINGULAR
    assert status.lam > 0
    assert status.mode is Mode.TARGET


# --- a random state machine: every command stays finite and inside every limit -------------


class ControllerMachine(RuleBasedStateMachine):
    def __init__(self):
        super().__init__()
        self.rig = Rig()
        self.rig.tick()
        self.lim = self.rig.ctrl.config.joint_limits(ROBOT)

    @rule(scale=st.floats(0.0, 0.6), seed=st.integers(0, 10_000))
    def reachable_target(self, scale, seed):
        rng = np.random.default_rng(seed)
        q = np.clip(HOME + rng.normal(0, scale, 12), ROBOT.limits.q_min, ROBOT.limits.q_max)
        self._ticks(target=(pose_of(q), self.rig.t, "hyp"))

    @rule(x=st.floats(-50, 50), y=st.floats(-50, 50), z=st.floats(-50, 50))
    def unreachable_or_huge_target(self, x, y, z):
        self._ticks(target=(parse_pose([x, y, z], [1, 0, 0, 0]), self.rig.t, "hyp"))

    @rule()
    def near_singular_target(self):
        self._ticks(target=(pose_of(np.array([0.65] + [0.0] * 11)), self.rig.t, "hyp"))

    @rule(bad=st.sampled_from([[math.nan, 0, 0], [math.inf, 0, 0], [1e400, 0, 0]]))
    def invalid_target(self, bad):
        with pytest.raises(InvalidInput):
            parse_pose(bad, [1, 0, 0, 0])
        with pytest.raises(InvalidInput):
            parse_pose([0, 0, 0], [0, 0, 0, 0])
        self._ticks(events=[Event(EventKind.REJECTED, reason="bad pose")])

    @rule(
        v=st.lists(st.floats(-3, 3), min_size=3, max_size=3),
        frame=st.sampled_from(["base", "tool"]),
    )
    def twist(self, v, frame):
        jog = parse_twist(v, [v[2], v[0], v[1]], frame, 0.1)
        self._ticks(n=30, twist=(jog, self.rig.t, "hyp"))

    @rule(j=st.integers(0, 11), v=st.floats(-5, 5))
    def joint_jog(self, j, v):
        self._ticks(n=30, joint_jog=(parse_joint_jog({j: v}, 12, 0.5), self.rig.t, "hyp"))

    @rule()
    def stop(self):
        self._ticks(events=[Event(EventKind.STOP)])

    @rule()
    def enable(self):
        self._ticks(events=[Event(EventKind.ENABLE)])

    @rule(seed=st.integers(0, 1000))
    def drive_restart(self, seed):
        self.rig.drive_on = False
        self._ticks(n=40)
        self.rig.drive_on = True
        self.rig.drive_q = ROBOT.random_q(np.random.default_rng(seed))
        self._ticks(n=5)

    @precondition(lambda self: True)
    @rule(n=st.integers(1, 200))
    def wait(self, n):
        self._ticks(n=n)

    def _ticks(self, n=20, **first):
        self.rig.tick(**first)
        for _ in range(n - 1):
            self.rig.tick()

    @invariant()
    def commands_are_safe(self):
        cmds = self.rig.commands
        lim, dt = self.lim, self.rig.ctrl.config.dt
        for k, c in enumerate(cmds[-250:], start=max(0, len(cmds) - 250)):
            assert np.all(np.isfinite(c.position)) and np.all(np.isfinite(c.velocity))
            assert np.all(c.position >= lim.q_min - 1e-12) and np.all(
                c.position <= lim.q_max + 1e-12
            )
            if not c.enabled:
                assert np.all(c.velocity == 0.0)
                continue
            prev = cmds[k - 1] if k > 0 else None
            if prev is None or not prev.enabled:
                continue  # a new enabled segment starts from the measured position
            dq = c.position - prev.position
            assert np.all(np.abs(dq) <= lim.v_max * dt * (1 + 1e-9) + 1e-15)
            prev2 = cmds[k - 2] if k > 1 else None
            dq_prev = (
                prev.position - prev2.position
                if prev2 is not None and prev2.enabled
                else np.zeros(12)
            )
            assert np.all(np.abs(dq - dq_prev) <= lim.a_max * dt * dt * (1 + 1e-9) + 1e-15)


TestControllerMachine = ControllerMachine.TestCase
TestControllerMachine.settings = settings(max_examples=25, stateful_step_count=15, deadline=None)
