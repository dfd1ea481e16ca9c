"""The compiled tick at rest reuses its motion (`TickState.rest`) and a held arm its
kinematics (`Controller._held_kinematics`), and that changes nothing.

A HOLD tick without an environment whose q_next has q's bits and dq dq_prev's is a fixed
point: the next tick starts from the same arrays and would compute the same motion. The
controller keeps it; these tests run one controller that does against one whose kept motion
is cleared before every tick (so it computes every motion), through rest, a joint jog and its
braking, a target, a configuration change, a stop and an enable, a drive loss (held), and
hold them to the same
commands and statuses bit for bit; and check that the ticks at rest do skip the kernels.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cram_teleop.control import tick_motion
from cram_teleop.control.config import ControllerConfig
from cram_teleop.control.controller import (
    Controller,
    Event,
    EventKind,
    MeasuredState,
    Mode,
    TickInputs,
)
from cram_teleop.control.status import Status
from cram_teleop.core.configurations import cram_configurations
from cram_teleop.core.inputs import parse_joint_jog, parse_pose
from cram_teleop.core.robot import load_robot
from cram_teleop.core.transforms import matrix_to_wxyz

ROBOT = load_robot()
HOME = np.array(cram_configurations().q("research_home"))
FIELDS = [f.name for f in dataclasses.fields(Status)]
TICKS = 1600
DRIVE_GONE = (1300, 1400)  # ticks without drive states (then held until an enable)


def pose_of(q):
    T = ROBOT.fk(q)
    return parse_pose(T[:3, 3], matrix_to_wxyz(T[:3, :3]))


def inputs_at(k: int, t: float) -> dict:
    """The scripted inputs of tick `k` (besides the drive's state)."""
    if k == 300:
        return {"joint_jog": (parse_joint_jog({2: 0.5}, ROBOT.n, 0.1), t, "test")}
    if k == 500:
        return {"target": (pose_of(HOME + 0.03), t, "test")}
    if k == 1000:
        return {"events": [Event(EventKind.CONFIG, config={"ee_speed_max": 0.2})]}
    if k == 1100:
        return {"events": [Event(EventKind.STOP)]}
    if k == 1200:
        return {"events": [Event(EventKind.ENABLE)]}
    return {}


def run(keep_rest: bool):
    """Every tick's command and status (detail on each), an ideal drive."""
    config = ControllerConfig.from_robot(ROBOT)
    ctrl = Controller(ROBOT, config, HOME)
    q, out = HOME.copy(), []
    for k in range(1, TICKS + 1):
        t = k * config.dt
        inputs = TickInputs(measured=MeasuredState(q.copy(), k, t), **inputs_at(k, t))
        if not keep_rest:
            ctrl._s.rest = ctrl._held_kept = None
        if DRIVE_GONE[0] <= k < DRIVE_GONE[1]:
            inputs.measured = None  # the drive is silent: DRIVE_LOST, held until enabled
        cmd, status = ctrl.tick(t, inputs, detail=True)
        if cmd.enabled:
            q = cmd.position.copy()
        out.append((cmd, status))
    return out


@pytest.fixture(scope="module")
def runs():
    return run(True), run(False)


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
    if isinstance(a, float):
        return np.float64(a).tobytes() == np.float64(b).tobytes()
    if isinstance(a, tuple) and a and isinstance(a[0], float):  # the measures
        return np.array(a).tobytes() == np.array(b).tobytes()
    if hasattr(a, "to_json"):  # the target
        return a.to_json() == b.to_json()
    return a == b


def test_keeping_the_motion_at_rest_changes_no_command_or_status(runs):
    kept, computed = runs
    modes = {s.mode for _, s in kept}
    assert {Mode.HOLD, Mode.JOINT_JOG, Mode.TARGET, Mode.STOPPED, Mode.DRIVE_LOST} <= modes
    for (c1, s1), (c2, s2) in zip(kept, computed, strict=True):
        for name in ("position", "velocity", "enabled", "stop_latched"):
            assert _same(getattr(c1, name), getattr(c2, name)), (s1.tick, name)
        for name in FIELDS:
            assert _same(getattr(s1, name), getattr(s2, name)), (s1.tick, name)


def test_the_ticks_at_rest_skip_the_kernels(monkeypatch):
    calls = {"n": 0}
    begin = tick_motion._tick.motion_begin

    def counted(*args):
        calls["n"] += 1
        return begin(*args)

    monkeypatch.setattr(tick_motion._tick, "motion_begin", counted)
    config = ControllerConfig.from_robot(ROBOT)
    ctrl = Controller(ROBOT, config, HOME)
    t, k = 0.0, 0
    while True:  # the drive settles, the controller enables
        k += 1
        t = k * config.dt
        cmd, _ = ctrl.tick(t, TickInputs(measured=MeasuredState(HOME.copy(), k, t)))
        if cmd.enabled:
            break
    q, before = cmd.position.copy(), calls["n"]
    for j in range(k + 1, k + 201):  # at rest: one tick computes, the others keep it
        t = j * config.dt
        cmd, status = ctrl.tick(t, TickInputs(measured=MeasuredState(q.copy(), j, t)))
        q = cmd.position.copy()
        assert status.mode is Mode.HOLD
    assert calls["n"] - before <= 2
    ctrl.tick(t + config.dt, TickInputs(target=(pose_of(HOME + 0.03), t, "test")))
    assert calls["n"] - before <= 3  # a target computes again


def test_a_held_arm_at_rest_computes_its_kinematics_once(monkeypatch):
    calls = {"n": 0}
    hold = tick_motion._tick.hold_kinematics

    def counted(*args):
        calls["n"] += 1
        return hold(*args)

    monkeypatch.setattr(tick_motion._tick, "hold_kinematics", counted)
    config = ControllerConfig.from_robot(ROBOT)
    ctrl = Controller(ROBOT, config, HOME, stopped=True)  # held until an enable
    for k in range(1, 201):  # the same drive state's bits every tick
        t = k * config.dt
        cmd, status = ctrl.tick(t, TickInputs(measured=MeasuredState(HOME.copy(), k, t)))
        assert not cmd.enabled and status.mode is Mode.STOPPED
    assert calls["n"] == 1
    q = HOME.copy()
    q[3] += 1e-3  # another state: computed again
    ctrl.tick(201 * config.dt, TickInputs(measured=MeasuredState(q, 201, 201 * config.dt)))
    assert calls["n"] == 2
