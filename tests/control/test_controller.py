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
    DRIVE_DELETE_GRACE_S,
    DRIVE_SETTLE_S,
    Activity,
    Condition,
    Controller,
    Event,
    EventKind,
    MeasuredState,
    Mode,
    StatusCode,
    TickInputs,
)
from cram_teleop.core import measures as core_measures
from cram_teleop.core.configurations import cram_configurations
from cram_teleop.core.inputs import parse_joint_jog, parse_pose, parse_twist
from cram_teleop.core.robot import load_robot
from cram_teleop.core.transforms import matrix_to_wxyz
from cram_teleop.errors import InvalidInput

ROBOT = load_robot()
# A well-conditioned pose (Delta_H ~ 0.65), inside the +-45 deg dead zone except joint 6.
HOME = np.array(cram_configurations().q("research_home"))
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


def test_a_liveliness_delete_followed_by_states_is_no_drive_loss():
    """Zenoh sends a DELETE of the drive's key when a twin declaration of it goes (a route
    through a relaying peer, a restarted drive's old token) although the drive lives on
    (tests/adapters/test_bus.py shows it on real sessions): its states keep coming, so the
    arm stays enabled."""
    rig = Rig()
    rig.tick()
    rig.tick(target=(pose_of(HOME + 0.05), rig.t, "test"))
    _, status = rig.tick(drive_alive=False)  # the DELETE; this tick's state predates it
    for _ in range(round(2 * DRIVE_DELETE_GRACE_S / DT)):
        _, status = rig.tick()
        assert status.enabled and status.drive_connected, status.code
    assert status.code in (StatusCode.TRACKING, StatusCode.NEAR_SINGULAR, StatusCode.CONVERGED)


def test_a_liveliness_delete_without_states_is_a_loss_before_the_timeout():
    rig = Rig()
    rig.tick()
    rig.tick(drive_alive=False)
    deleted_at = rig.t
    rig.drive_on = False  # the drive was killed: no state follows its token's removal
    lost_at = None
    while lost_at is None and rig.t - deleted_at < 1.0:
        cmd, status = rig.tick()
        if status.code is StatusCode.DRIVE_LOST:
            lost_at = rig.t
            assert not cmd.enabled
    assert lost_at is not None
    # lost once the grace has passed (one tick of quantisation), well before the timeout
    assert DRIVE_DELETE_GRACE_S < lost_at - deleted_at <= DRIVE_DELETE_GRACE_S + DT + 1e-9
    assert lost_at - deleted_at < rig.config.drive_timeout_s


def test_a_restarted_controller_starts_stopped_and_needs_an_explicit_enable():
    config = ControllerConfig.from_robot(ROBOT)
    ctrl = Controller(ROBOT, config, HOME, enable_on_connect=True, stopped=True)
    jog = parse_joint_jog({"0": 0.05}, ROBOT.n, duration=0.5)
    t, seq = 0.0, 0
    for _ in range(round(3 * DRIVE_SETTLE_S / DT)):  # the drive connects and stays steady
        t, seq = t + DT, seq + 1
        cmd, st = ctrl.tick(
            t,
            TickInputs(measured=MeasuredState(HOME, seq, t), joint_jog=(jog, t, "ws")),
        )
        assert st.code is StatusCode.ESTOP and st.stop_latched and not st.enabled
        assert not cmd.enabled
        np.testing.assert_array_equal(cmd.position, HOME)
        np.testing.assert_array_equal(cmd.velocity, 0.0)
    t, seq = t + DT, seq + 1
    cmd, st = ctrl.tick(
        t, TickInputs(measured=MeasuredState(HOME, seq, t), events=[Event(EventKind.ENABLE)])
    )
    assert st.enabled and not st.stop_latched
    # the jogs sent while it was stopped were dropped: nothing moves after the enable
    for _ in range(50):
        t, seq = t + DT, seq + 1
        cmd, st = ctrl.tick(t, TickInputs(measured=MeasuredState(HOME, seq, t)))
        np.testing.assert_allclose(cmd.position, HOME, atol=1e-12)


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
    straight = np.array(cram_configurations().q("straight"))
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
        self._ticks(
            target=(pose_of(np.array(cram_configurations().q("straight"))), self.rig.t, "hyp")
        )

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


# --- activity, conditions, settled convergence, stall --------------------------------------


def independent_errors(q, target) -> tuple[float, float]:
    """Position [m] and rotation [rad] errors of FK(q) to `target`, without the controller."""
    T = ROBOT.fk(q)
    Td = target.T_base_target
    cos = (np.trace(Td[:3, :3] @ T[:3, :3].T) - 1.0) / 2.0
    return float(np.linalg.norm(Td[:3, 3] - T[:3, 3])), math.acos(min(1.0, max(-1.0, cos)))


@pytest.mark.parametrize("distance_m", [0.03, 0.05])
def test_step_response_settles_without_leaving_the_tolerance(distance_m):
    """Once the command is within the configured tolerance it never leaves it (no overshoot
    under the acceleration limits), and CONVERGED means in tolerance and at rest for
    settle_time_s."""
    rig = Rig()
    cfg = rig.config
    tol_p, tol_r = cfg.converged_position_m, cfg.converged_rotation_rad
    T0 = ROBOT.fk(rig.drive_q)
    target = parse_pose(T0[:3, 3] + [distance_m, 0.0, 0.0], matrix_to_wxyz(T0[:3, :3]))
    rig.tick(target=(target, rig.t, "test"))
    start = len(rig.statuses)
    rig.run(round(2.0 / DT))
    cmds, statuses = rig.commands[start:], rig.statuses[start:]
    errs = np.array([independent_errors(c.position, target) for c in cmds])
    inside = (errs[:, 0] <= tol_p) & (errs[:, 1] <= tol_r)
    first_in = int(np.argmax(inside))
    assert inside[first_in], "never within the tolerance"
    assert inside[first_in:].all(), (
        f"left the tolerance after reaching it: {errs[first_in:, 0].max() * 1e3:.3f} mm"
    )
    codes = [s.code for s in statuses]
    first_conv = codes.index(StatusCode.CONVERGED)
    assert statuses[first_conv].activity is Activity.CONVERGED
    settle = round(cfg.settle_time_s / DT)
    # the status of tick k reports the pose before its command: commands k-settle .. k
    window = cmds[first_conv - settle : first_conv + 1]
    speeds = np.array([np.abs(c.velocity).max() for c in window])
    assert speeds.max() <= cfg.rest_velocity, "CONVERGED before the command was at rest"
    assert inside[first_conv - settle - 1 : first_conv].all()
    assert all(c is StatusCode.CONVERGED for c in codes[first_conv:])  # and it stays
    assert all(s.activity is Activity.TRACKING for s in statuses[:first_conv])


def test_converged_is_not_hidden_by_near_singular():
    """At the straight (singular) start pose a target on the spot converges: the code says
    CONVERGED and NEAR_SINGULAR is still listed among the conditions."""
    q_straight = np.array(cram_configurations().q("straight"))
    rig = Rig(q0=q_straight)
    rig.tick(target=(pose_of(q_straight), rig.t, "test"))
    rig.run(round(3 * rig.config.settle_time_s / DT))
    status = rig.statuses[-1]
    assert status.activity is Activity.CONVERGED
    assert Condition.NEAR_SINGULAR in status.conditions
    assert status.code is StatusCode.CONVERGED
    d = status.to_json()
    assert d["code"] == "CONVERGED" and d["activity"] == "CONVERGED"
    assert "NEAR_SINGULAR" in d["conditions"]


def test_a_jog_that_expires_normally_ends_holding_not_halted():
    rig = Rig()
    jog = parse_twist([0.05, 0, 0], [0, 0, 0], "base", 0.1)
    for _ in range(40):
        rig.tick(twist=(jog, rig.t, "test"))
    assert rig.statuses[-1].activity is Activity.JOGGING
    start = len(rig.statuses)
    rig.run(round(1.0 / DT))  # released: no refresh
    statuses, cmds = rig.statuses[start:], rig.commands[start:]
    braking = [i for i, s in enumerate(statuses) if Condition.INPUT_STALE in s.conditions]
    assert braking, "the expiry is reported while the arm brakes"
    at_rest = next(i for i, c in enumerate(cmds) if not c.velocity.any())
    assert max(braking) <= at_rest  # ... and only until it is at rest
    for s in statuses[at_rest + 1 :]:
        assert s.activity is Activity.HOLDING and s.code is StatusCode.IDLE
        assert Condition.INPUT_STALE not in s.conditions
        assert s.code is not StatusCode.HALTED_STALE_INPUT


def test_unreachable_target_is_given_up_after_the_stall_and_the_command_rests():
    rig = Rig()
    T0 = ROBOT.fk(rig.drive_q)
    target = parse_pose(T0[:3, 3] + [5.0, 0.0, 0.0], matrix_to_wxyz(T0[:3, :3]))
    rig.tick(target=(target, rig.t, "test"))
    start = len(rig.statuses)
    rig.run(round(8.0 / DT))
    statuses, cmds = rig.statuses[start:], rig.commands[start:]
    activities = [s.activity for s in statuses]
    assert Activity.UNREACHABLE in activities, "never given up"
    k = activities.index(Activity.UNREACHABLE)
    assert statuses[k].code is StatusCode.UNREACHABLE
    assert all(a is Activity.UNREACHABLE for a in activities[k:])
    # the stall: from when on the error never again shrinks by 1 mm (FK of the commands)
    errs = np.array([independent_errors(c.position, target)[0] for c in cmds])
    later_min = np.minimum.accumulate(errs[::-1])[::-1]
    stall = int(np.argmax(later_min >= errs - 1e-3))
    assert (k - stall) * DT <= 2.0, f"given up {(k - stall) * DT:.2f} s after the stall"
    after = np.array([c.position for c in cmds[k:]])
    assert np.ptp(after, axis=0).max() <= 1e-5
    assert errs[k] > 1.0 and math.isclose(statuses[k].error_position, errs[k], rel_tol=1e-9)


def test_a_change_of_code_carries_its_measures_even_on_a_tick_without_detail():
    """The loop publishes every change of code, also on ticks it asked without detail (to
    save the eigen-decomposition): such a status must still carry its measures, since
    readers (GET /state) take the newest status whole. Measures checked against the block's
    own `all_measures`."""
    rig = Rig()
    ctrl, t = rig.ctrl, rig.t
    target = pose_of(HOME + 0.05)
    codes, seen = [], 0
    q_before = rig.drive_q.copy()  # the measures are those of the tick's start configuration
    for i in range(1500):
        t += DT
        inputs = TickInputs(measured=MeasuredState(rig.drive_q.copy(), 10_000 + i, t))
        if i == 0:
            inputs.target = (target, t, "test")
        cmd, st = ctrl.tick(t, inputs, detail=False)
        rig.drive_q = cmd.position.copy()
        q_start, q_before = q_before, cmd.position.copy()
        if codes and st.code is not codes[-1]:
            seen += 1
            assert st.measures is not None, f"{codes[-1].value} -> {st.code.value} without measures"
            _, J = ROBOT.kinematics(q_start)
            block = J[:3][:, ROBOT.is_revolute]
            want = core_measures.all_measures(block, ctrl.config.ik.W)
            np.testing.assert_allclose(tuple(st.measures), tuple(want), rtol=1e-12, atol=1e-15)
        elif codes:
            assert st.measures is None  # no detail asked, nothing changed: not computed
        codes.append(st.code)
    assert seen >= 1, f"the target never changed the code: {sorted({c.value for c in codes})}"


def test_the_controllers_own_stall_is_not_the_drives_silence():
    """The controller is not scheduled for 120 ms (both processes starved on a busy machine,
    as in the load bench); the drive's states of that time are still in flight at the first
    tick after it: no DRIVE_LOST, and the arm stays enabled."""
    rig = Rig()
    rig.tick()
    stall = 0.12  # over drive_timeout_s, under the restart silence of the seq check
    assert rig.config.drive_timeout_s < stall < 2 * rig.config.drive_timeout_s
    rig.t += stall  # no tick and no state delivered meanwhile
    rig.drive_on = False  # this tick sees no new state yet (they arrive a moment later)
    _, status = rig.tick()
    assert status.drive_connected and status.enabled, status.code
    rig.drive_on = True
    _, status = rig.tick()
    assert status.drive_connected and status.enabled, status.code


def lost_after(rig: Rig) -> float:
    """Tick on time with no drive state until the drive is lost; the time that took [s]."""
    rig.drive_on = False
    start = rig.t
    while rig.t - start < 1.0:
        cmd, status = rig.tick()
        if not status.drive_connected:
            assert not cmd.enabled
            return rig.t - start
    raise AssertionError("the silent drive was never lost")


def test_a_drive_silent_while_the_controller_runs_on_time_is_lost_at_the_timeout():
    """Forgiving the controller's own stalls does not delay detection while it runs on
    time: lost after drive_timeout_s (to one tick) of silence."""
    rig = Rig()
    timeout = rig.config.drive_timeout_s
    assert timeout < lost_after(rig) <= timeout + DT + 1e-9


def test_a_drive_silent_after_an_own_stall_is_lost_a_timeout_later():
    """A stall with no state in it, then silence on time: the stall is forgiven (beyond
    its first two periods), the silence after it is not."""
    rig = Rig()
    rig.tick()
    rig.drive_on = False
    rig.t += 0.12
    rig.tick()  # the first tick after the stall: no state yet, not lost
    timeout = rig.config.drive_timeout_s
    assert timeout - 2 * DT - 1e-9 < lost_after(rig) <= timeout + DT + 1e-9
