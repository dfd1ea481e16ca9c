"""The witness search (research.witness): what it returns puts the tip on the point with
every pair at least the asked clearance apart, checked by an independent checker."""

from __future__ import annotations

import numpy as np

from cram_teleop.core import description
from cram_teleop.core.collision import CollisionChecker, load_environment
from cram_teleop.core.robot import load_robot
from cram_teleop.research.witness import TIP_TOL_M, find_witness

BAY = description.robot_description_dir() / "environments" / "wing_bay.urdf"


def test_the_search_finds_a_witness_for_an_inspection_point_of_the_bay():
    robot = load_robot()
    env = load_environment(BAY)
    point = env.inspection_points["inspection_wall_aft"]
    q = find_witness(robot, CollisionChecker(robot, env), point)
    assert q is not None
    assert np.all(q >= robot.limits.q_min) and np.all(q <= robot.limits.q_max)
    assert np.linalg.norm(robot.fk(q)[:3, 3] - point) < TIP_TOL_M
    oracle = CollisionChecker(robot, env)
    # every pair, unfiltered; GJK's tolerance 1e-6 m below the search's own 20 mm check
    assert float(oracle.distances_unfiltered(q).min()) >= 0.02 - 1e-6


def test_an_unreachable_point_has_no_witness():
    robot = load_robot()
    env = load_environment(BAY)
    far = np.array([3.0, 0.0, 1.5])  # 3 m from the rail: CRAM reaches 1.07 m from joint 2
    assert find_witness(robot, CollisionChecker(robot, env), far, starts=2, iterations=50) is None
