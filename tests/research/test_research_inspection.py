"""The inspection scenario (research.inspection, `cram-teleop inspect-bay`) runs on the sample
bay; with the damper on, the operator-like route through the port reaches the points and no
commanded configuration comes nearer than d_s (measured by an independent checker over every
pair)."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from cram_teleop.core import description
from cram_teleop.core.collision import CollisionChecker, load_environment
from cram_teleop.core.configurations import cram_configurations
from cram_teleop.core.robot import load_robot
from cram_teleop.research.inspection import STEP_M, route, route_tips, run_inspection, to_markdown

BAY = description.robot_description_dir() / "environments" / "wing_bay.toml"
D_S = 0.005
CLEARANCE_TOL_M = 2e-6  # two GJK evaluations, each within 1e-6 m (tests/control/test_space.py)
CONVERGED_M = 0.0005  # the controller's converged_position_m (the table's default)
TIP_TOL_M = 5e-5  # research.witness.TIP_TOL_M: the search's convergence on the tip


def _points() -> dict[str, list[float]]:
    spec = tomllib.loads(BAY.read_text(encoding="utf-8"))
    return {p["name"]: p["witness_q"] for p in spec["inspection_point"]}


def test_the_route_keeps_20_mm_and_puts_the_tip_on_each_waypoint():
    robot, env = load_robot(), load_environment(BAY.with_suffix(".urdf"))
    checker = CollisionChecker(robot, env)
    oracle = CollisionChecker(robot, env)  # not the one the route was searched with
    q0 = np.asarray(cram_configurations().q("research_home"), dtype=float)
    for name, witness in _points().items():
        w = np.asarray(witness, dtype=float)
        tips = route_tips(robot, q0, w)
        # the route ends on the point and no two waypoints are more than STEP_M apart
        assert np.linalg.norm(tips[-1] - robot.fk(w)[:3, 3]) < 1e-9, name
        gaps = np.linalg.norm(np.diff(np.array([robot.fk(q0)[:3, 3], *tips]), axis=0), axis=1)
        assert gaps.max() <= STEP_M + 1e-9, name
        path = route(robot, checker, q0, w)
        assert len(path) == len(tips)
        for q, tip in zip(path, tips, strict=True):
            assert np.linalg.norm(robot.fk(q)[:3, 3] - tip) < TIP_TOL_M, name
            assert oracle.clearance(q).min_m >= 0.02 - CLEARANCE_TOL_M, name


@pytest.mark.slow
def test_with_the_damper_the_route_reaches_the_points_and_keeps_d_s():
    """Two of the seven points: the ceiling (straight up through the port) and the fore rib
    (bent forward of the rib). One session is 12-17 s of simulated time at 500 Hz, 15-40 s
    of wall time on the loaded 2-core machine, so all seven would take minutes;
    `cram-teleop inspect-bay` runs all seven (docs/inspection.md)."""
    points = _points()
    chosen = {k: points[k] for k in ("inspection_ceiling_aft", "inspection_rib_fore")}
    env = load_environment(BAY.with_suffix(".urdf"))
    results = run_inspection(load_robot(), env, chosen, variants=("damper",))
    assert [(r.point, r.variant) for r in results] == [(k, "damper") for k in chosen]
    for r in results:
        assert r.reached, r
        assert r.final_error_m < CONVERGED_M, r
        assert r.min_clearance_m >= D_S - CLEARANCE_TOL_M, r
    table = to_markdown(results)
    assert "inspection_rib_fore" in table and "| damper |" in table
    assert "`damper`: 2 of 2 reached" in table
