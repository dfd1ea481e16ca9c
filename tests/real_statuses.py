"""Real controller statuses for the status tests (`Status`, its JSON form and its views).

`tracking_statuses()` runs the real controller from the well-conditioned ``research_home``
pose: it holds before the drive settles (no target, NaN errors), then tracks a target 2 cm
away along x (a target, finite errors, measures). It runs in an environment of one sphere far
from the arm, so that the statuses carry a clearance.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from cram_teleop.control.config import ControllerConfig
from cram_teleop.control.controller import Controller, MeasuredState, TickInputs
from cram_teleop.control.status import Status
from cram_teleop.core.collision import CollisionChecker, parse_environment
from cram_teleop.core.configurations import cram_configurations
from cram_teleop.core.inputs import parse_pose
from cram_teleop.core.robot import load_robot
from cram_teleop.core.transforms import matrix_to_wxyz

TICKS = 199
TARGET_AT = 180  # the tick the target arrives on
FAR_SPHERE = """<?xml version="1.0"?>
<robot name="far"><link name="root"/>
  <link name="ball"><collision><geometry><sphere radius="0.1"/></geometry></collision></link>
  <joint name="ball_j" type="fixed"><parent link="root"/><child link="ball"/>
    <origin xyz="3 3 3"/></joint>
</robot>
"""


@functools.cache
def tracking_statuses() -> tuple[Status, ...]:
    """The statuses of ticks 1..199: holding without a target, then tracking one."""
    robot = load_robot()
    home = np.array(cram_configurations().q("research_home"))
    config = ControllerConfig.from_robot(robot)
    checker = CollisionChecker(robot, parse_environment(FAR_SPHERE))  # gives a clearance
    ctrl = Controller(robot, config, home, checker=checker)
    T = robot.fk(home)
    target = parse_pose(T[:3, 3] + [0.02, 0.0, 0.0], matrix_to_wxyz(T[:3, :3]))
    out = []
    for k in range(1, TICKS + 1):
        t = k * config.dt
        inputs = TickInputs(measured=MeasuredState(ctrl.q, k, t), drive_alive=True)
        if k == TARGET_AT:
            inputs.target = (target, t, "test")
        out.append(ctrl.tick(t, inputs)[1])
    if not (out[0].target is None and math.isnan(out[0].error_position)):
        raise AssertionError("the first status should hold without a target")
    if out[-1].target is None or out[-1].measures is None:
        raise AssertionError("the last status should track a target, with measures")
    return tuple(out)
