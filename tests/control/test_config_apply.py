"""Configuration patches reaching the controller's tick: whole or not at all, never a failure.

The controller is driven tick by tick with an ideal drive (it reports the last command). Every
command is checked against bounds computed here from the robot description: joint limits,
velocity limits, and the end-effector's true displacement FK(q_k) - FK(q_k-1) per tick.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from cram_teleop.control import controller as controller_module
from cram_teleop.control.config import ControllerConfig, scalar_keys
from cram_teleop.control.controller import Controller, Event, EventKind, MeasuredState, TickInputs
from cram_teleop.core.configurations import cram_configurations
from cram_teleop.core.inputs import parse_joint_jog
from cram_teleop.core.robot import load_robot

ROBOT = load_robot()
LIM = ROBOT.limits
# A well-conditioned pose (as in test_controller.py): the arm bent, away from the straight pose.
HOME = np.array(cram_configurations().q("research_home"))
SIGNS = np.array([1, -1, 1, 1, -1, 1, -1, -1, 1, 1, -1, 1], dtype=float)
FLOAT_SLACK_M = 1e-12  # rounding of positions of order 1 m, far below cap x dt = 5e-4 m


class Rig:
    """A controller, an ideal drive, and every command kept for checking."""

    def __init__(self, config: ControllerConfig, q0=HOME):
        self.ctrl = Controller(ROBOT, config, q0)
        self.t, self.seq = 0.0, 0
        self.q = np.array(q0, dtype=float)
        self.commands = []
        while not self.tick().enabled:  # the drive settles, then the controller enables
            pass

    def tick(self, events=(), jog=None):
        self.t += self.ctrl.config.dt
        self.seq += 1
        inputs = TickInputs(
            measured=MeasuredState(self.q.copy(), self.seq, self.t),
            joint_jog=None if jog is None else (jog, self.t, "test"),
            events=list(events),
        )
        cmd, status = self.ctrl.tick(self.t, inputs)
        if cmd.enabled:
            self.q = cmd.position.copy()
        self.commands.append((self.ctrl.config.dt, cmd))
        return status

    def jog(self, ticks: int, velocity: np.ndarray, events_at: dict | None = None):
        """Hold a joint jog for `ticks` ticks (refreshed every 20 ms like the web side)."""
        statuses = []
        for k in range(ticks):
            jog = parse_joint_jog(velocity.tolist(), ROBOT.n, 0.1) if k % 10 == 0 else None
            statuses.append(self.tick((events_at or {}).get(k, ()), jog))
        return statuses


def max_joint_jog(config: ControllerConfig) -> np.ndarray:
    return SIGNS * np.asarray(config.caps.v_max)


def check_commands(commands, ee_cap: float) -> float:
    """Assert every command keeps the description's limits and the EE cap; the top speed."""
    top = 0.0
    for (_, prev), (dt, cmd) in itertools.pairwise(commands):
        assert np.all(np.isfinite(cmd.position)) and np.all(np.isfinite(cmd.velocity))
        assert np.all(cmd.position >= LIM.q_min) and np.all(cmd.position <= LIM.q_max)
        dq = cmd.position - prev.position
        assert np.all(np.abs(dq) <= LIM.v_max * dt * (1 + 1e-9) + FLOAT_SLACK_M)
        moved = np.linalg.norm(ROBOT.fk(cmd.position)[:3, 3] - ROBOT.fk(prev.position)[:3, 3])
        assert moved <= ee_cap * dt + FLOAT_SLACK_M, f"EE at {moved / dt:.4f} m/s > {ee_cap}"
        top = max(top, moved / dt)
    return top


@pytest.mark.parametrize("cap", [0.25, 0.5])
def test_a_joint_jog_at_max_speed_keeps_the_true_ee_displacement_under_the_cap(cap):
    config = ControllerConfig.from_robot(ROBOT, ee_speed_cap=cap, ee_speed_max=cap)
    rig = Rig(config)
    v = max_joint_jog(config)
    J = ROBOT.kinematics(HOME)[1]
    assert np.linalg.norm(J[:3] @ v) > 2 * cap  # unlimited, this jog would be far too fast
    rig.jog(1500, v)
    top = check_commands(rig.commands, cap)
    assert top > 0.9 * cap  # the jog does run: at the cap, not merely stopped


def test_a_margin_that_leaves_no_range_is_refused_in_the_tick_and_changes_nothing():
    rig = Rig(ControllerConfig.from_robot(ROBOT))
    before = rig.ctrl.config.to_json()
    statuses = rig.jog(300, 0.2 * max_joint_jog(rig.ctrl.config), {100: [bad("margin_revolute")]})
    after = statuses[-1]
    assert rig.ctrl.config.to_json() == before
    assert after.rejected == 1 and after.last_rejection.startswith("config: margin_revolute")
    assert after.config_version == 0
    assert after.enabled and not after.stop_latched  # nothing latched
    tail = [c.position for _, c in rig.commands[-150:]]
    assert min(np.abs(b - a).max() for a, b in itertools.pairwise(tail)) > 0, (
        "the jog goes on after the refused patch"
    )


def bad(field: str) -> Event:
    return Event(EventKind.CONFIG, config={field: 2.0 if field.startswith("margin") else 5.0})


@pytest.mark.parametrize("stage", ["tick_params", "block_index"])
def test_a_config_whose_derivation_fails_is_refused_whole(monkeypatch, stage):
    """Fault injection: what the controller derives from an accepted patch raises."""
    rig = Rig(ControllerConfig.from_robot(ROBOT))
    before = rig.ctrl.config.to_json()
    limits_before = rig.ctrl._limits  # the limits in force

    def boom(*args, **kwargs):
        raise RuntimeError(f"injected failure in {stage}")

    if stage == "tick_params":
        real = ControllerConfig.tick_params

        def tick_params(self):  # fails only for the new configuration
            return boom() if self.ee_speed_max == 0.1 else real(self)

        monkeypatch.setattr(ControllerConfig, "tick_params", tick_params)
    else:
        monkeypatch.setattr(controller_module, "block_index", boom)
    patch = {"ee_speed_max": 0.1, "margin_revolute": 0.05}
    status = rig.tick([Event(EventKind.CONFIG, config=patch)])
    assert status.rejected == 1 and "injected failure" in status.last_rejection
    assert rig.ctrl.config.to_json() == before
    assert rig.ctrl._limits is limits_before
    assert status.enabled and not status.stop_latched and status.config_version == 0


FIELDS = scalar_keys()  # every numeric key a patch may set


def test_a_sweep_of_1e308_over_every_field_leaves_every_command_within_the_limits():
    """The issue's sweep: each field, then all at once, set to 1e308 while jogging at max."""
    rig = Rig(ControllerConfig.from_robot(ROBOT))
    v = max_joint_jog(rig.ctrl.config)
    events = {
        20 * i + 5: [Event(EventKind.CONFIG, config={f: 1e308})] for i, f in enumerate(FIELDS)
    }
    events[20 * len(FIELDS) + 5] = [Event(EventKind.CONFIG, config=dict.fromkeys(FIELDS, 1e308))]
    events[20 * len(FIELDS) + 6] = [Event(EventKind.CONFIG, config={"W": [1e308, 1.0, 1.0]})]
    statuses = rig.jog(20 * len(FIELDS) + 200, v, events)
    last = statuses[-1]
    assert last.rejected + last.config_version == len(FIELDS) + 2  # each refused or applied whole
    assert last.rejected >= len(FIELDS)  # all but the harmless tolerances of convergence
    assert statuses[-1].enabled and not any(s.stop_latched for s in statuses)
    assert rig.ctrl.config.ee_speed_max == 0.25
    check_commands(rig.commands, 0.25)
    assert all(math.isfinite(s.ee_position[0]) for s in statuses)
