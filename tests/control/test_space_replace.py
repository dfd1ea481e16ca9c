"""Replacing the environment of a running controller (`Controller.replace_environment`,
`ControlLoop.submit_environment`): only while stopped, never into a collision, at a tick
boundary, counted in the status."""

from __future__ import annotations

import numpy as np

from cram_teleop.control.config import ControllerConfig
from cram_teleop.control.controller import (
    Condition,
    Controller,
    Event,
    EventKind,
    MeasuredState,
    TickInputs,
)
from cram_teleop.control.loop import ControlLoop
from cram_teleop.core.collision import CollisionChecker, parse_environment
from cram_teleop.core.robot import load_robot

ROBOT = load_robot()
HOME = np.array([0.65, 0.51, -0.54, -0.3, 0.67, -0.84, 0.74, -0.89, 0.01, -0.54, -0.3, 0.34])
TIP = ROBOT.fk(HOME)[:3, 3]


def _env(name: str, shape: str, xyz) -> str:
    return (
        f'<?xml version="1.0"?>\n<robot name="{name}">\n  <link name="root"/>\n'
        f'  <link name="thing"><collision><geometry>{shape}</geometry></collision></link>\n'
        '  <joint name="thing_j" type="fixed"><parent link="root"/><child link="thing"/>'
        f'<origin xyz="{" ".join(f"{v:.9f}" for v in xyz)}"/></joint>\n</robot>\n'
    )


FAR = _env("far", '<sphere radius="0.1"/>', [3.0, 3.0, 3.0])
AT_TIP = _env("at_tip", '<sphere radius="0.05"/>', TIP)  # the tip inside it


def checker(text: str) -> CollisionChecker:
    return CollisionChecker(ROBOT, parse_environment(text))


class Rig:
    """A controller fed by an ideal drive until enabled."""

    def __init__(self):
        self.config = ControllerConfig.from_robot(ROBOT)
        self.ctrl = Controller(ROBOT, self.config, HOME)
        self.t, self.seq = 0.0, 0
        while not self.tick()[1].enabled:
            pass

    def inputs(self, events=()) -> TickInputs:
        self.t += self.config.dt
        self.seq += 1
        return TickInputs(measured=MeasuredState(HOME.copy(), self.seq, self.t), events=events)

    def tick(self, events=()):
        return self.ctrl.tick(self.t + self.config.dt, self.inputs(events))

    def stop(self):
        return self.tick((Event(EventKind.STOP),))


def test_a_stopped_controller_takes_the_new_environment_and_reports_it():
    rig = Rig()
    rig.stop()
    assert rig.ctrl.replace_environment(rig.t, checker(FAR))
    _, status = rig.tick()
    assert status.environment == "far" and status.environment_version == 1
    assert status.clearance is not None


def test_an_enabled_controller_refuses_it_and_keeps_none():
    rig = Rig()
    assert not rig.ctrl.replace_environment(rig.t, checker(FAR))
    _, status = rig.tick()
    assert status.environment is None and status.environment_version == 0
    assert status.clearance is None
    assert Condition.INVALID_INPUT in status.conditions
    assert "enabled" in status.last_rejection


def test_an_environment_around_the_commanded_tip_is_refused_and_the_old_one_stays():
    rig = Rig()
    rig.stop()
    assert rig.ctrl.replace_environment(rig.t, checker(FAR))
    assert not rig.ctrl.replace_environment(rig.t, checker(AT_TIP))
    _, status = rig.tick()
    assert status.environment == "far" and status.environment_version == 1
    assert "environment refused" in status.last_rejection


def test_none_removes_the_environment():
    rig = Rig()
    rig.stop()
    rig.ctrl.replace_environment(rig.t, checker(FAR))
    assert rig.ctrl.replace_environment(rig.t, None)
    _, status = rig.tick()
    assert status.environment is None and status.clearance is None
    assert status.environment_version == 2


class Sink:
    def publish_command(self, position, velocity, flags) -> None:
        pass


def test_the_loop_swaps_a_submitted_checker_in_at_its_next_tick_not_before():
    rig = Rig()
    rig.stop()
    # every status published (status_every=1): the clearance is that of the statuses the
    # loop publishes (`Status.clearance`: null on the others, as the measures)
    loop = ControlLoop(rig.ctrl, Sink(), clock=lambda: rig.t, status_every=1)
    loop.submit_environment(checker(FAR))  # built in this thread, as the bus worker does
    assert rig.ctrl.clearance is None  # nothing changes between ticks
    loop.submit_measured(HOME.copy(), rig.seq + 1)
    _, status = loop.step_once()
    assert status.environment == "far" and status.environment_version == 1
    # the clearance is the one of the commanded configuration with the new pairs, within two
    # GJK evaluations of 1e-6 m each (coal's tolerance; the checker warm-starts its solver)
    want = CollisionChecker(ROBOT, parse_environment(FAR)).clearance(status.q_command)
    assert abs(status.clearance.min_m - want.min_m) <= 2e-6
    assert status.clearance.pair == want.pair
