"""Shared fixtures of the research tests: the robot, and one short recorded session."""

from __future__ import annotations

import pytest

from cram_teleop.control.config import ControllerConfig
from cram_teleop.core.robot import load_robot
from cram_teleop.research.scenarios import comparison_scenarios, run_session


@pytest.fixture(scope="session")
def research_robot():
    return load_robot()


@pytest.fixture(scope="session")
def research_recording(research_robot, tmp_path_factory):
    """A 0.8 s simulated session (straight-up target steps) recorded to MCAP, and its trace."""
    path = tmp_path_factory.mktemp("rec") / "session.mcap"
    scenario = next(s for s in comparison_scenarios(research_robot) if s.name == "straighten")
    config = ControllerConfig.from_robot(research_robot)
    trace = run_session(research_robot, config, scenario.shortened(0.8), record_to=path)
    return path, trace
