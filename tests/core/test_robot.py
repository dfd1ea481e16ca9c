"""The CRAM model: URDF generation, FK and Jacobians against an independent DH product."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from cram_teleop.core import description
from cram_teleop.core.robot import load_robot
from cram_teleop.errors import FrameNotFound, InvalidInput, RobotModelError

# Table 1 of the paper, typed in here independently of robot_description/ (mm, rad).
# (d_mm or None for the prismatic variable, theta offset, a_mm, alpha)
PAPER_TABLE = [
    (None, math.pi / 2, 105.0, -math.pi / 2),
    (0.0, -math.pi / 2, 0.0, math.pi / 2),
    (0.0, 0.0, 250.0, -math.pi / 2),
    (0.0, 0.0, 0.0, math.pi / 2),
    (0.0, 0.0, 250.0, -math.pi / 2),
    (0.0, 0.0, 0.0, math.pi / 2),
    (0.0, 0.0, 250.0, -math.pi / 2),
    (0.0, 0.0, 0.0, math.pi / 2),
    (0.0, 0.0, 250.0, -math.pi / 2),
    (0.0, 0.0, 0.0, math.pi / 2),
    (0.0, math.pi / 2, 0.0, math.pi / 2),
    (69.0, math.pi, 0.0, 0.0),
]


def dh(theta: float, d: float, a: float, alpha: float) -> np.ndarray:
    """Standard DH: Rz(theta) Tz(d) Tx(a) Rx(alpha), written out."""
    ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
    return np.array(
        [
            [ct, -st * ca, st * sa, a * ct],
            [st, ct * ca, -ct * sa, a * st],
            [0.0, sa, ca, d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def paper_frames(q: np.ndarray) -> list[np.ndarray]:
    """T_1_j for j = 1..13 (frame {1} first), in metres."""
    T = np.eye(4)
    frames = [T]
    for qi, (d_mm, th, a_mm, al) in zip(q, PAPER_TABLE, strict=True):
        if d_mm is None:
            A = dh(th, qi, a_mm * 1e-3, al)
        else:
            A = dh(th + qi, d_mm * 1e-3, a_mm * 1e-3, al)
        T = T @ A
        frames.append(T)
    return frames


def paper_jacobian(q: np.ndarray) -> np.ndarray:
    """Eq. (6): columns [z_1; 0] and [z_j x p_j; z_j] from the DH frames."""
    frames = paper_frames(q)
    p_ee = frames[-1][:3, 3]
    J = np.zeros((6, 12))
    for j in range(12):
        z = frames[j][:3, 2]
        if j == 0:
            J[:3, j] = z
        else:
            J[:3, j] = np.cross(z, p_ee - frames[j][:3, 3])
            J[3:, j] = z
    return J


@pytest.fixture(scope="module")
def robot():
    return load_robot()


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


def test_committed_urdf_matches_generator():
    table = description.read_dh_table()
    committed = description.default_urdf_path().read_text(encoding="utf-8")
    assert committed == description.generate_urdf(table), "run `make urdf` to regenerate"


def test_dh_table_is_read_in_si_units():
    table = description.read_dh_table()
    assert table.n == 12
    assert table.links[0].joint == "prismatic"
    assert all(lk.joint == "revolute" for lk in table.links[1:])
    assert table.links[0].q_max == pytest.approx(1.3)
    assert table.links[0].a == pytest.approx(0.105)
    assert table.links[11].d == pytest.approx(0.069)
    assert table.links[11].theta == pytest.approx(math.pi)
    assert all(lk.q_min == pytest.approx(-math.pi / 2) for lk in table.links[1:])


def test_robot_frames_and_limits(robot):
    assert robot.n == 12
    assert robot.ee_frame == "frame_13"
    assert list(robot.is_revolute) == [False] + [True] * 11
    assert robot.limits.q_min[0] == 0.0 and robot.limits.q_max[0] == pytest.approx(1.3)
    assert np.allclose(robot.limits.q_max[1:], math.pi / 2)


def test_fk_matches_independent_dh_product(robot, rng):
    for _ in range(50):
        q = robot.random_q(rng)
        T = robot.fk(q)
        np.testing.assert_allclose(T, paper_frames(q)[-1], atol=1e-12, rtol=0)


def test_every_paper_frame_matches(robot, rng):
    q = robot.random_q(rng)
    poses = robot.frame_poses(q, [f"frame_{j}" for j in range(1, 14)])
    for j, T in enumerate(paper_frames(q), start=1):
        np.testing.assert_allclose(poses[f"frame_{j}"], T, atol=1e-12, rtol=0)


def test_straight_pose_is_along_the_rail(robot):
    q = np.zeros(12)
    q[0] = 0.65
    T = robot.fk(q)
    # Four 250 mm links plus the 69 mm tool offset, along z of {1}, offset a_1 = 105 mm in y.
    np.testing.assert_allclose(T[:3, 3], [0.0, 0.105, 0.65 + 4 * 0.25 + 0.069], atol=1e-12)


def test_jacobian_matches_eq6_and_finite_differences(robot, rng):
    for _ in range(20):
        q = robot.random_q(rng)
        J = robot.kinematics(q).J_base
        np.testing.assert_allclose(J, paper_jacobian(q), atol=1e-12, rtol=0)
        # finite differences of the position and of the orientation (via the log map)
        h = 1e-6
        J_fd = np.zeros_like(J)
        for k in range(12):
            dq = np.zeros(12)
            dq[k] = h
            Tp, Tm = robot.fk(q + dq), robot.fk(q - dq)
            J_fd[:3, k] = (Tp[:3, 3] - Tm[:3, 3]) / (2 * h)
            from cram_teleop.core.transforms import rotation_log

            J_fd[3:, k] = rotation_log(Tp[:3, :3] @ Tm[:3, :3].T) / (2 * h)
        np.testing.assert_allclose(J, J_fd, atol=1e-8, rtol=0)


def test_jacobian_derivative_matches_finite_differences(robot, rng):
    for _ in range(10):
        q = robot.random_q(rng)
        dJ = robot.jacobian_derivative(q)
        h = 1e-6
        for k in range(12):
            dq = np.zeros(12)
            dq[k] = h
            fd = (robot.kinematics(q + dq).J_base - robot.kinematics(q - dq).J_base) / (2 * h)
            np.testing.assert_allclose(dJ[k], fd, atol=1e-8, rtol=0)


def test_check_q_rejects_bad_vectors(robot):
    with pytest.raises(InvalidInput, match="shape"):
        robot.check_q(np.zeros(11))
    with pytest.raises(InvalidInput, match="non-finite"):
        robot.check_q([math.nan] + [0.0] * 11)


# --- a second robot: the loader is not CRAM-specific --------------------------------------

SECOND_URDF = """<?xml version="1.0"?>
<robot name="gantry_arm">
  <link name="base"/>
  <link name="slide"/>
  <link name="upper"/>
  <link name="fore"/>
  <link name="tool"/>
  <joint name="x" type="prismatic">
    <parent link="base"/><child link="slide"/>
    <origin xyz="0.1 0 0.2" rpy="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-0.5" upper="0.5" velocity="0.3" effort="1"/>
  </joint>
  <joint name="shoulder" type="revolute">
    <parent link="slide"/><child link="upper"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2" upper="2" velocity="1" effort="1"/>
  </joint>
  <joint name="elbow" type="revolute">
    <parent link="upper"/><child link="fore"/>
    <origin xyz="0 0 0.4" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2" upper="2" velocity="1" effort="1"/>
  </joint>
  <joint name="wrist" type="revolute">
    <parent link="fore"/><child link="tool"/>
    <origin xyz="0 0 0.3" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" velocity="2" effort="1"/>
  </joint>
</robot>
"""


def _rot_y(t):
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rot_z(t):
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _second_fk(q):
    x, a, b, c = q
    p = np.array([0.1 + x, 0.0, 0.3])
    R1 = _rot_y(a)
    p = p + R1 @ np.array([0, 0, 0.4])
    R2 = R1 @ _rot_y(b)
    p = p + R2 @ np.array([0, 0, 0.3])
    return p, R2 @ _rot_z(c)


@pytest.fixture
def second_urdf(tmp_path: Path) -> Path:
    path = tmp_path / "gantry_arm.urdf"
    path.write_text(SECOND_URDF)
    return path


def test_second_robot_fk_and_jacobian(second_urdf, rng):
    robot = load_robot(second_urdf, "tool")
    assert robot.n == 4
    assert list(robot.is_revolute) == [False, True, True, True]
    np.testing.assert_allclose(robot.limits.a_max, 10 * robot.limits.v_max)
    for _ in range(20):
        q = robot.random_q(rng)
        T = robot.fk(q)
        p, R = _second_fk(q)
        np.testing.assert_allclose(T[:3, 3], p, atol=1e-12)
        np.testing.assert_allclose(T[:3, :3], R, atol=1e-12)
        J = robot.kinematics(q).J_base
        h = 1e-6
        for k in range(4):
            dq = np.zeros(4)
            dq[k] = h
            fd = (_second_fk(q + dq)[0] - _second_fk(q - dq)[0]) / (2 * h)
            np.testing.assert_allclose(J[:3, k], fd, atol=1e-8)
        dJ = robot.jacobian_derivative(q)
        for k in range(4):
            dq = np.zeros(4)
            dq[k] = h
            fd = (robot.kinematics(q + dq).J_base - robot.kinematics(q - dq).J_base) / (2 * h)
            np.testing.assert_allclose(dJ[k], fd, atol=1e-8)


def test_unknown_frame_lists_the_frames(second_urdf):
    with pytest.raises(FrameNotFound, match="frames: .*tool"):
        load_robot(second_urdf, "gripper")


def test_custom_urdf_needs_an_ee_frame(second_urdf):
    with pytest.raises(InvalidInput, match="ee_frame"):
        load_robot(second_urdf)


def test_branching_and_continuous_urdfs_are_refused(tmp_path):
    branching = SECOND_URDF.replace(
        '<parent link="fore"/><child link="tool"/>', '<parent link="slide"/><child link="tool"/>'
    )
    path = tmp_path / "branch.urdf"
    path.write_text(branching)
    with pytest.raises(RobotModelError, match="serial"):
        load_robot(path, "tool")
    continuous = SECOND_URDF.replace(
        'name="wrist" type="revolute"', 'name="wrist" type="continuous"'
    )
    path.write_text(continuous)
    with pytest.raises(RobotModelError, match="1-DoF|supported"):
        load_robot(path, "tool")


def test_missing_urdf_is_a_clear_error(tmp_path):
    with pytest.raises(RobotModelError, match="not found"):
        load_robot(tmp_path / "nope.urdf", "tool")


def test_bad_dh_table_is_refused(tmp_path):
    text = description.default_dh_path().read_text()
    bad = tmp_path / "dh.toml"
    bad.write_text(text.replace('theta = "q"', 'theta = "q + __import__(1)"', 1))
    with pytest.raises(RobotModelError, match="not an expression"):
        description.read_dh_table(bad)
    bad.write_text(text.replace('d_mm = "q"', "d_mm = 0", 1))
    with pytest.raises(RobotModelError, match="needs q"):
        description.read_dh_table(bad)
