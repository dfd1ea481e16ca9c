"""Drive states are validated like commands: the guard at the boundary, the controller's own
check behind it, and the DRIVE_FAULT latch (deterministic, explicit time)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cram_teleop.control.config import ControllerConfig
from cram_teleop.control.controller import (
    DRIVE_FAULT_QUIET_S,
    Controller,
    Event,
    EventKind,
    MeasuredState,
    Mode,
    StatusCode,
    TickInputs,
)
from cram_teleop.control.drive_guard import (
    RESTART_SILENCE_FACTOR,
    STATE_TOL_PRISMATIC_M,
    STATE_TOL_REVOLUTE_RAD,
    DriveFaultKind,
    DriveStateGuard,
    seq_ahead,
)
from cram_teleop.control.loop import ControlLoop
from cram_teleop.core.configurations import cram_configurations
from cram_teleop.core.robot import load_robot

ROBOT = load_robot()
LIM = ROBOT.limits
HOME = np.array(cram_configurations().q("research_home"))
ZERO = np.zeros(ROBOT.n)
TIMEOUT = 0.08


def guard() -> DriveStateGuard:
    return DriveStateGuard(LIM.q_min, LIM.q_max, ROBOT.is_revolute)


def test_seq_ahead_is_modulo_2_to_the_32():
    assert seq_ahead(2, 1) and seq_ahead(0, 2**32 - 1) and seq_ahead(2**31 - 1 + 5, 5)
    assert not seq_ahead(5, 5) and not seq_ahead(4, 5) and not seq_ahead(5 + 2**31, 5)


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("where", ["position", "velocity"])
def test_non_finite_states_are_rejected_and_counted(value, where):
    g = guard()
    assert g.check(HOME, ZERO, 1, "a", 0.0, TIMEOUT) is None
    p, v = HOME.copy(), ZERO.copy()
    (p if where == "position" else v)[7] = value
    report = g.check(p, v, 2, "a", 0.002, TIMEOUT)
    assert report is not None and report.kind is DriveFaultKind.NON_FINITE
    assert "joint 7" in report.reason
    assert g.counts()[DriveFaultKind.NON_FINITE.value] == 1
    assert g.take_report() == report and g.take_report() is None
    # the rejected state did not advance the stream: seq 2 is still the next good one
    assert g.check(HOME, ZERO, 2, "a", 0.004, TIMEOUT) is None


def test_range_is_the_joint_limits_widened_by_the_tolerance():
    g = guard()
    j_rev = int(np.argmax(ROBOT.is_revolute))
    j_pri = int(np.argmin(ROBOT.is_revolute))
    assert not ROBOT.is_revolute[j_pri]
    seq = 0
    for j, tol in ((j_rev, STATE_TOL_REVOLUTE_RAD), (j_pri, STATE_TOL_PRISMATIC_M)):
        for limit, sign in ((LIM.q_max[j], 1.0), (LIM.q_min[j], -1.0)):
            inside, outside = HOME.copy(), HOME.copy()
            inside[j] = limit + sign * 0.99 * tol
            outside[j] = limit + sign * 1.01 * tol
            seq += 1
            assert g.check(inside, ZERO, seq, "a", seq * 0.002, TIMEOUT) is None
            seq += 1
            report = g.check(outside, ZERO, seq, "a", seq * 0.002, TIMEOUT)
            assert report is not None and report.kind is DriveFaultKind.OUT_OF_RANGE
            assert f"joint {j}" in report.reason
    assert g.counts()[DriveFaultKind.OUT_OF_RANGE.value] == 4


def test_a_seq_that_repeats_or_goes_back_is_rejected():
    g = guard()
    for seq in (10, 11, 13):  # gaps (dropped messages) are fine
        assert g.check(HOME, ZERO, seq, None, seq * 0.002, TIMEOUT) is None
    for seq in (13, 12, 1):
        report = g.check(HOME, ZERO, seq, None, 0.03, TIMEOUT)
        assert report is not None and report.kind is DriveFaultKind.SEQUENCE
        assert "from 13" in report.reason
    assert g.counts()[DriveFaultKind.SEQUENCE.value] == 3
    # 2**32 - 1 is 14 behind 13 modulo 2**32, not 2**32 - 14 ahead
    assert g.check(HOME, ZERO, 2**32 - 1, None, 0.032, TIMEOUT) is not None
    assert g.counts()[DriveFaultKind.SEQUENCE.value] == 4


def test_seq_wraps_at_2_to_the_32():
    g = guard()
    assert g.check(HOME, ZERO, 2**32 - 1, "a", 0.0, TIMEOUT) is None
    assert g.check(HOME, ZERO, 0, "a", 0.002, TIMEOUT) is None


def test_a_second_source_is_rejected_while_the_first_is_live():
    g = guard()
    t = 0.0
    for i in range(1, 50):  # two drives interleave, each with its own seq
        t += 0.001
        assert g.check(HOME, ZERO, 1000 + i, "drive-a", t, TIMEOUT) is None
        t += 0.001
        report = g.check(HOME + 0.4, ZERO, i, "drive-b", t, TIMEOUT)
        assert report is not None and report.kind is DriveFaultKind.TWO_SOURCES
        assert "two drives publish states" in report.reason
    assert g.counts()[DriveFaultKind.TWO_SOURCES.value] == 49


def test_interleaved_unnamed_publishers_are_caught_by_their_seq():
    g = guard()
    rejected = 0
    for i in range(1, 50):  # the same seq progression, neither attaches its id
        for _ in ("a", "b"):
            rejected += g.check(HOME, ZERO, i, None, i * 0.002, TIMEOUT) is not None
    assert rejected == 49


def test_a_restarted_drive_is_accepted_after_a_silence():
    g = guard()
    assert g.check(HOME, ZERO, 5000, "old", 1.0, TIMEOUT) is None
    early = 1.0 + 0.9 * RESTART_SILENCE_FACTOR * TIMEOUT
    assert g.check(HOME, ZERO, 1, "new", early, TIMEOUT) is not None
    late = 1.0 + 1.01 * RESTART_SILENCE_FACTOR * TIMEOUT
    assert g.check(HOME, ZERO, 1, "new", late, TIMEOUT) is None
    assert g.check(HOME, ZERO, 2, "new", late + 0.002, TIMEOUT) is None


# --- the controller --------------------------------------------------------------------------


class Rig:
    """The controller ticked by hand with an ideal drive (as in test_controller.py)."""

    def __init__(self):
        self.ctrl = Controller(ROBOT, ControllerConfig.from_robot(ROBOT), HOME)
        self.t = 0.0
        self.seq = 0
        self.drive_q = HOME.copy()
        while not self.tick()[1].enabled:
            pass

    def tick(self, measured=None, **inputs):
        self.t += self.ctrl.config.dt
        self.seq += 1
        if measured is None:
            measured = MeasuredState(self.drive_q.copy(), self.seq, self.t)
        cmd, st = self.ctrl.tick(self.t, TickInputs(measured=measured, **inputs))
        if cmd.enabled:
            self.drive_q = cmd.position.copy()
        return cmd, st


@pytest.mark.parametrize("bad", ["nan", "inf", "range", "seq"])
def test_a_bad_state_reaching_the_controller_latches_drive_fault_not_an_exception(bad):
    rig = Rig()
    rig.tick(joint_jog=None)
    p = rig.drive_q.copy()
    seq = rig.seq + 1
    if bad == "nan":
        p[3] = math.nan
    elif bad == "inf":
        p[3] = math.inf
    elif bad == "range":
        p[3] = LIM.q_max[3] + 0.5
    else:
        seq = rig.seq - 5
    cmd, st = rig.tick(measured=MeasuredState(p, seq, rig.t + rig.ctrl.config.dt))
    assert st.code is StatusCode.DRIVE_FAULT and st.mode is Mode.DRIVE_FAULT
    assert not st.enabled and not cmd.enabled and st.drive_fault
    assert sum(st.drive_faults.values()) == 1
    assert np.all(np.isfinite(cmd.position)) and np.all(cmd.velocity == 0.0)
    assert st.q_measured is not None and np.all(np.isfinite(st.q_measured))


def test_drive_fault_latches_until_an_enable_after_the_bad_states_stop():
    rig = Rig()
    from cram_teleop.core.inputs import parse_joint_jog

    jog = parse_joint_jog({2: 0.5}, ROBOT.n, 1.0)
    for _ in range(20):
        rig.tick(joint_jog=(jog, rig.t, "test"))
    g = guard()
    report = g.check(HOME * math.nan, ZERO, 1, "x", rig.t, TIMEOUT)
    cmd, st = rig.tick(drive_fault=report)
    assert st.code is StatusCode.DRIVE_FAULT and not cmd.enabled
    assert st.drive_faults[DriveFaultKind.NON_FINITE.value] == 1
    held = cmd.position.copy()
    # enable while bad states go on: refused, with the reason
    cmd, st = rig.tick(events=[Event(EventKind.ENABLE)])
    assert not st.enabled and "bad drive states" in st.last_rejection
    # the fault latches: good states alone do not clear it, and jogs are dropped
    n_quiet = math.ceil(DRIVE_FAULT_QUIET_S / rig.ctrl.config.dt) + 1
    for _ in range(n_quiet):
        cmd, st = rig.tick(joint_jog=(jog, rig.t, "test"))
        assert st.code is StatusCode.DRIVE_FAULT and not cmd.enabled
        np.testing.assert_array_equal(cmd.position, held)
    cmd, st = rig.tick(events=[Event(EventKind.ENABLE)])
    assert st.enabled and st.code is not StatusCode.DRIVE_FAULT and st.drive_fault == ""
    np.testing.assert_allclose(cmd.position, rig.drive_q)  # re-synced: no jump
    assert st.drive_faults[DriveFaultKind.NON_FINITE.value] == 1  # counts stay


def test_the_loop_turns_a_flood_of_nan_states_into_one_latched_fault():
    ctrl = Controller(ROBOT, ControllerConfig.from_robot(ROBOT), HOME)
    t = [0.0]

    class Sink:
        def publish_command(self, position, velocity, flags):
            assert np.all(np.isfinite(position)) and np.all(np.isfinite(velocity))

    loop = ControlLoop(ctrl, Sink(), clock=lambda: t[0])
    seq = 0
    status = None
    for _ in range(300):  # a good stream until the first connection has enabled
        t[0] += 0.002
        seq += 1
        assert loop.submit_measured(HOME, seq, velocity=ZERO, source="d")
        _, status = loop.step_once()
    assert status.enabled
    nan = np.full(ROBOT.n, math.nan)
    for _ in range(500):  # five bad states per tick, and good ones in between
        for _ in range(5):
            assert not loop.submit_measured(nan, seq + 1, velocity=ZERO, source="d")
        t[0] += 0.002
        seq += 1
        loop.submit_measured(HOME, seq, velocity=ZERO, source="d")
        cmd, status = loop.step_once()
        assert status.code is StatusCode.DRIVE_FAULT and not cmd.enabled
    assert status.drive_faults[DriveFaultKind.NON_FINITE.value] == 2500
