"""The inspection scenario (research.inspection, `cram-teleop inspect-bay`) runs on the sample
bay; with the damper on, no commanded configuration comes nearer than d_s (measured by an
independent checker over every pair)."""

from __future__ import annotations

import tomllib

from cram_teleop.core import description
from cram_teleop.core.collision import load_environment
from cram_teleop.core.robot import load_robot
from cram_teleop.research.inspection import run_inspection, to_markdown

BAY = description.robot_description_dir() / "environments" / "wing_bay.toml"
D_S = 0.005
CLEARANCE_TOL_M = 2e-6  # two GJK evaluations, each within 1e-6 m (tests/control/test_space.py)


def test_the_inspection_scenario_runs_on_the_bay_and_the_damper_keeps_d_s():
    spec = tomllib.loads(BAY.read_text(encoding="utf-8"))
    point = spec["inspection_point"][0]
    env = load_environment(BAY.with_suffix(".urdf"))
    results = run_inspection(
        load_robot(), env, {point["name"]: point["witness_q"]}, variants=("damper",)
    )
    assert [(r.point, r.variant) for r in results] == [(point["name"], "damper")]
    assert results[0].min_clearance_m >= D_S - CLEARANCE_TOL_M
    table = to_markdown(results)
    assert point["name"] in table and "| damper |" in table
