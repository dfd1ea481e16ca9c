"""The scripted sessions and the simulated runner (control loop + drive model)."""

from __future__ import annotations

import numpy as np
import pytest

from cram_teleop.control.config import ControllerConfig
from cram_teleop.research.scenarios import (
    CRAM_STRAIGHT,
    comparison_scenarios,
    gamepad_session,
    run_session,
)


def test_gamepad_session_starts_straight_and_streams_at_50_hz(research_robot):
    s = gamepad_session(research_robot)
    assert s.q0 == CRAM_STRAIGHT and 55.0 <= s.duration_s <= 65.0
    t = np.array([x.t for x in s.targets])
    np.testing.assert_allclose(np.diff(t), 0.02, atol=1e-12)
    first = s.targets[0].target
    T0 = research_robot.fk(np.array(CRAM_STRAIGHT))
    np.testing.assert_allclose(first.position, T0[:3, 3], atol=1e-9)
    # the desired pose moves continuously (no jumps faster than a gamepad would go)
    p = np.array([x.target.position for x in s.targets])
    assert np.max(np.linalg.norm(np.diff(p, axis=0), axis=1)) / 0.02 < 0.5  # [m/s]


def test_comparison_scenarios(research_robot):
    names = [s.name for s in comparison_scenarios(research_robot)]
    assert names == ["mid", "straighten", "fold", "boundary"]
    for s in comparison_scenarios(research_robot):
        assert s.steps == tuple(x.t for x in s.targets) and s.steps[-1] < s.duration_s
        short = s.shortened(0.5)
        assert short.duration_s == 0.5 and all(x.t < 0.5 for x in short.targets)


def test_run_session_closes_the_loop_on_the_drive(research_robot):
    config = ControllerConfig.from_robot(research_robot)
    s = gamepad_session(research_robot, 0.6)
    trace = run_session(research_robot, config, s, probe_ik=True)
    assert len(trace) == 300 and trace.t[0] == pytest.approx(0.002)
    # the drive follows the commands with its lag, within the joint limits
    lag = np.abs(trace.q_command - trace.q_actual).max()
    assert 0 < lag < 0.01
    assert np.all(trace.q_actual >= trace.q_min - 1e-9) and np.all(trace.q_actual <= trace.q_max)
    assert trace.mode[-1] == "TARGET" and trace.code[0] in ("IDLE", "NEAR_SINGULAR")
    assert np.all(trace.measures["harmonic_isotropy"][:50] < 1e-3)  # straight: singular
    assert np.isfinite(trace.ik_speed[trace.t > 0.05]).all()
    np.testing.assert_allclose(
        trace.actual_position[-1], research_robot.fk(trace.q_actual[-1])[:3, 3]
    )
    again = run_session(research_robot, config, s, actual_pose=False)
    assert again.q_command.tobytes() == trace.q_command.tobytes()  # deterministic
