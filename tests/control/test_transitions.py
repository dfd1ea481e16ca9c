"""Safety transitions: each one logged once with its reason and handed to the sinks."""

from __future__ import annotations

import logging

import numpy as np

from cram_teleop.control.config import ControllerConfig
from cram_teleop.control.controller import Controller, Event, EventKind
from cram_teleop.control.loop import ControlLoop
from cram_teleop.control.transitions import TransitionKind
from cram_teleop.core.configurations import cram_configurations
from cram_teleop.core.robot import load_robot

ROBOT = load_robot()
HOME = np.array(cram_configurations().q("research_home"))


class _Sink:
    def publish_command(self, position, velocity, flags) -> None:
        pass


class Rig:
    """A loop on a simulated clock, an ideal drive, and the transitions it reports."""

    def __init__(self, **controller_kw):
        self.config = ControllerConfig.from_robot(ROBOT)
        self.t = 0.0
        self.seq = 0
        self.loop = ControlLoop(
            Controller(ROBOT, self.config, HOME, **controller_kw),
            _Sink(),
            clock=lambda: self.t,
        )
        self.seen = []
        self.loop.add_transition_sink(self.seen.append)

    def run(self, ticks: int, drive: bool = True, events=(), alive=None) -> None:
        for k in range(ticks):
            self.t += self.config.dt
            if drive:
                self.seq += 1
                self.loop.submit_measured(HOME, self.seq)
            if k == 0:
                for ev in events:
                    self.loop.submit_event(ev)
                if alive is not None:
                    self.loop.submit_drive_alive(alive)
            self.loop.step_once()

    def kinds(self):
        return [t.kind for t in self.seen]


def test_each_transition_is_reported_once_with_its_reason(caplog):
    caplog.set_level(logging.INFO, logger="cram_teleop.control.loop")
    rig = Rig()
    rig.run(400)  # connects, settles, enables on connect; then 0.5 s enabled
    assert rig.kinds() == [TransitionKind.DRIVE_BACK, TransitionKind.ENABLE]
    assert "enable_on_connect" in rig.seen[-1].reason
    rig.run(200, events=[Event(EventKind.STOP, source="op", reason="operator stop")])
    rig.run(100, events=[Event(EventKind.ENABLE, source="op")])
    rig.run(100, events=[Event(EventKind.CONFIG, config={"lambda_max": 0.03}, source="op")])
    assert rig.kinds()[2:] == [TransitionKind.STOP, TransitionKind.ENABLE, TransitionKind.CONFIG]
    stop, enable, config = rig.seen[2:]
    assert (stop.source, stop.reason) == ("op", "operator stop")
    assert enable.source == "op" and enable.reason == "explicit enable"
    assert config.source == "op" and "lambda_max" in config.reason
    rig.run(100, drive=False)  # the drive falls silent: lost once, after the timeout
    lost = rig.seen[-1]
    assert lost.kind is TransitionKind.DRIVE_LOST and "no new drive state" in lost.reason
    age_ms = float(lost.reason.split("for ")[1].split(" ms")[0])
    timeout_ms = rig.config.drive_timeout_s * 1e3
    # past the timeout by at most a tick; the reason rounds to 1 ms
    assert timeout_ms - 0.5 <= age_ms <= timeout_ms + rig.config.dt * 1e3 + 0.5
    rig.run(100)
    assert rig.kinds()[-1] is TransitionKind.DRIVE_BACK
    lines = [r for r in caplog.records if r.getMessage().startswith("safety: ")]
    assert len(lines) == len(rig.seen) == 7  # one line each, never one per tick
    warned = {r.getMessage().split()[1] for r in lines if r.levelno == logging.WARNING}
    assert warned == {"stop", "drive_lost"}


def test_a_vanished_token_without_states_is_named_as_the_cause():
    rig = Rig()
    rig.run(400)
    rig.run(100, drive=False, alive=False)
    lost = rig.seen[-1]
    assert lost.kind is TransitionKind.DRIVE_LOST
    assert "liveliness token vanished" in lost.reason


def test_a_restarted_controller_reports_its_start_and_no_enable_on_connect():
    rig = Rig(stopped=True)
    rig.loop.note(TransitionKind.CONTROLLER_START, "restarted")
    rig.run(400)
    assert rig.kinds() == [TransitionKind.CONTROLLER_START, TransitionKind.DRIVE_BACK]
    assert rig.seen[0].tick == 0
    rig.run(10, events=[Event(EventKind.ENABLE, source="op")])
    assert rig.kinds()[-1] is TransitionKind.ENABLE and rig.seen[-1].source == "op"
