"""CRAM's named configurations and task weights (`robot_description/cram/configurations.toml`).

Expected values come from the CRAM paper (the straight start q = [0.65 m, 0, ..., 0]; the
peg-in-hole W of eq. (19)) or from properties computed here (singular, well-conditioned,
within the joint limits), not from the file under test.
"""

from __future__ import annotations

import fnmatch
import tomllib
from pathlib import Path

import numpy as np
import pytest

from cram_teleop.core import description, measures
from cram_teleop.core.configurations import cram_configurations, read_configurations
from cram_teleop.core.robot import load_robot
from cram_teleop.errors import InvalidInput, RobotModelError

ROOT = Path(__file__).resolve().parents[2]
H_0 = 0.1  # the damping threshold of the paper's Δ_H damping


@pytest.fixture(scope="module")
def robot():
    return load_robot()


def block(robot, q):
    J = robot.kinematics(np.asarray(q, dtype=float)).J_base
    return measures.jacobian_block(J, robot.is_revolute)


def test_straight_is_the_papers_singular_start(robot):
    q = cram_configurations().q("straight")
    assert q == (0.65,) + (0.0,) * 11  # the paper's start, typed from the paper
    m = measures.all_measures(block(robot, q))
    # rank-deficient block: the measures are exactly 0 (the module's numerical-rank rule)
    for name in ("yoshikawa", "lci", "isotropy", "hmmi", "harmonic_isotropy"):
        assert getattr(m, name) == 0.0, name


@pytest.mark.parametrize(
    ("name", "low", "high"), [("home", 0.15, 0.25), ("research_home", 0.6, 0.7)]
)
def test_the_home_poses_are_well_conditioned_as_documented(robot, name, low, high):
    """home: Δ_H about 0.19, above H_0; research_home: Δ_H about 0.65 (their descriptions)."""
    delta_h = measures.harmonic_isotropy(block(robot, cram_configurations().q(name)))
    assert delta_h > H_0
    assert low < delta_h < high


def test_every_configuration_lies_within_the_joint_limits_of_the_dh_table():
    table = description.read_dh_table()
    names = cram_configurations().names()
    assert {"straight", "home"} <= set(names)
    for name in names:
        q = np.array(cram_configurations().q(name))
        assert q.shape == (table.n,), name
        assert np.all(q >= [lk.q_min for lk in table.links]), name
        assert np.all(q <= [lk.q_max for lk in table.links]), name


def test_peg_in_hole_weights_are_eq_19():
    W = cram_configurations().weights("peg_in_hole").matrix
    np.testing.assert_array_equal(W, [[1, 0, 0], [0, 1, 0], [0, 0, 10]])
    assert not W.flags.writeable


def test_presets_are_the_configurations_with_a_label_in_file_order():
    presets = cram_configurations().presets()
    raw = tomllib.loads(description.default_configurations_path().read_text(encoding="utf-8"))
    labelled = [
        (e["preset"], tuple(e["q"])) for e in raw["configuration"].values() if "preset" in e
    ]
    assert list(presets.items()) == labelled
    assert presets["Straight (singular)"] == (0.65,) + (0.0,) * 11


def test_an_unknown_name_lists_the_known_ones():
    with pytest.raises(InvalidInput, match="named configurations are: straight, home"):
        cram_configurations().q("nowhere")
    with pytest.raises(InvalidInput, match="peg_in_hole"):
        cram_configurations().weights("nowhere")


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "configurations.toml"
    path.write_text(text, encoding="utf-8")
    return path


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[configuration.up]\nq = [1.4, 0,0,0,0,0,0,0,0,0,0,0]\n", "'up': q_1 = 1.4 is outside"),
        (
            "[configuration.bent]\nq = [0.6, 0,2.0,0,0,0,0,0,0,0,0,0]\n",
            "'bent': q_3 = 2 is outside",
        ),
        ("[configuration.short]\nq = [0.6, 0]\n", "'short': q has 2 values, the robot 12"),
        ("[configuration.word]\nq = 'home'\n", "expected a list of numbers"),
        ("[configuration.nan]\nq = [nan, 0,0,0,0,0,0,0,0,0,0,0]\n", "finite"),
        (
            "[task_weights.flat]\ndiagonal = [1, 0, 1]\n"
            "[configuration.a]\nq = [0.6,0,0,0,0,0,0,0,0,0,0,0]\n",
            "3 numbers > 0",
        ),
        ("[poses.a]\nq = []\n", "unknown section"),
        ("", "no \\[configuration"),
    ],
    ids=[
        "prismatic-limit",
        "revolute-limit",
        "length",
        "not-a-list",
        "nan",
        "weights",
        "section",
        "empty",
    ],
)
def test_a_bad_file_is_refused_naming_what_is_wrong(tmp_path, text, message):
    with pytest.raises(RobotModelError, match=message):
        read_configurations(_write(tmp_path, text))


def test_the_file_lies_beside_the_dh_table_and_ships_in_the_package():
    path = description.default_configurations_path()
    assert path.parent == description.default_dh_path().parent and path.is_file()
    # the installed package carries robot_description/cram/* (pyproject's package data)
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    globs = pyproject["tool"]["setuptools"]["package-data"]["cram_teleop"]
    rel = f"robot_description/cram/{path.name}"
    assert any(fnmatch.fnmatch(rel, g) for g in globs), globs
    # and the package's robot_description is the repository's (a link, never a stale copy)
    package_copy = ROOT / "server" / "cram_teleop" / "robot_description" / "cram" / path.name
    assert package_copy.resolve() == (ROOT / "robot_description" / "cram" / path.name).resolve()
