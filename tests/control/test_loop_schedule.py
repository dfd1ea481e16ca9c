"""The control loop's schedule: how it meets, misses and catches up its deadlines.

The arm's wall-clock speed depends on it: every tick integrates one nominal period, so a
loop that drops late ticks moves the arm slower than commanded on a busy machine.
"""

from __future__ import annotations

import itertools

import pytest

from cram_teleop.control.loop import CATCH_UP_S, next_tick_deadline
from cram_teleop.core.configurations import cram_configurations

PERIOD_S = 0.002


def run_schedule(tick_starts_late_by: dict[int, float], n_ticks: int) -> tuple[float, int]:
    """Simulate the loop with a fake clock: tick k runs `tick_starts_late_by[k]` seconds late
    (a scheduling delay) and takes no time; returns (wall time at the end, ticks late)."""
    now = deadline = 0.0
    late_count = 0
    for k in range(n_ticks):
        now += tick_starts_late_by.get(k, 0.0)
        deadline, late = next_tick_deadline(deadline, now, PERIOD_S)
        late_count += late
        if not late:
            now = deadline  # sleeps until the deadline
    return now, late_count


def test_an_on_time_loop_sleeps_to_the_next_period():
    deadline, late = next_tick_deadline(1.0, 1.0005, PERIOD_S)
    assert deadline == pytest.approx(1.0 + PERIOD_S, abs=1e-15) and not late


@pytest.mark.parametrize("delay_s", [0.003, 0.021, 0.091])
def test_a_delay_within_the_catch_up_window_loses_no_ticks(delay_s):
    """n ticks span n periods of wall time when a delay (< CATCH_UP_S) hits mid-run: the
    missed ticks run back to back, so the integrated motion keeps the wall clock."""
    n = 1000
    end, late = run_schedule({300: delay_s}, n)
    assert end == pytest.approx(n * PERIOD_S, abs=1e-9)
    assert late == int(delay_s // PERIOD_S)  # the ticks that ran back to back


def test_a_stall_beyond_the_catch_up_window_re_phases_instead_of_bursting():
    stall = CATCH_UP_S + 0.5
    n = 1000
    end, late = run_schedule({300: stall}, n)
    assert late == 1  # one late tick, then the schedule restarts from now
    assert end == pytest.approx(stall + (n - 1) * PERIOD_S, abs=1e-9)


class _StatusSink:
    def __init__(self) -> None:
        self.statuses = []

    def publish_command(self, position, velocity, flags) -> None:
        pass

    def publish_status(self, status) -> None:
        self.statuses.append(status)


def test_a_tick_hook_does_not_raise_the_status_rate():
    """The recorder is a tick hook and needs every tick's status; the bus still gets one
    every `status_every` ticks (plus one per change of code), as the loop's docstring says.
    (With a hook, every tick's status went out: 500 status messages a second to serialise,
    send and parse whenever recording was on.)"""
    import numpy as np

    from cram_teleop.control.config import ControllerConfig
    from cram_teleop.control.controller import Controller
    from cram_teleop.control.loop import ControlLoop
    from cram_teleop.core.robot import load_robot

    robot = load_robot()
    config = ControllerConfig.from_robot(robot)
    home = np.array(cram_configurations().q("home"))
    t = [0.0]
    sink = _StatusSink()
    loop = ControlLoop(
        Controller(robot, config, home), sink, [sink], clock=lambda: t[0], status_every=5
    )
    hooked = []
    loop.add_tick_hook(lambda cmd, status, inputs: hooked.append(status))
    n = 500
    for k in range(n):
        t[0] += config.dt
        loop.submit_measured(home, k + 1)
        loop.step_once()
    codes = [s.code for s in hooked]
    changes = sum(a is not b for a, b in itertools.pairwise(codes))
    assert len(hooked) == n
    assert all(s.measures is not None for s in hooked)  # the hook still gets every detail
    assert n // 5 <= len(sink.statuses) <= n // 5 + changes + 1
