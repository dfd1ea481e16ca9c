"""The compiled IK kernels against independent implementations.

* Kinematics of the chain against Pinocchio (CRAM, and a URDF with tilted origins, an
  unaligned axis and a tool frame that hangs mid-chain);
* the log map against `pin.log3`, including angles near 0 and near pi;
* the whole step, for every damping measure and null-space variant, with and without the time
  constraints, against the NumPy reference (`reference_ik.py`);
* the step box against the NumPy reference, also from outside the limits;
* the entry points accept read-only and strided arrays without compiling anything new.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
import reference_ik as ref
from hypothesis import given, settings
from hypothesis import strategies as st

from cram_teleop.core import _kernels
from cram_teleop.core.configurations import cram_configurations
from cram_teleop.core.ik import DampingMeasure, IKParams, NullSpace, ik_step
from cram_teleop.core.limits import step_bounds
from cram_teleop.core.robot import load_robot

ROBOT = load_robot()

TILTED_URDF = """<?xml version="1.0"?>
<robot name="tilted">
  <link name="base"/><link name="a"/><link name="b"/><link name="c"/><link name="d"/>
  <link name="tool"/>
  <joint name="j1" type="revolute">
    <parent link="base"/><child link="a"/>
    <origin xyz="0.1 -0.2 0.3" rpy="0.3 -0.2 0.5"/><axis xyz="0 0.6 0.8"/>
    <limit lower="-2" upper="2" velocity="1" effort="1"/>
  </joint>
  <joint name="j2" type="prismatic">
    <parent link="a"/><child link="b"/>
    <origin xyz="0 0.1 0.2" rpy="-0.4 0.1 0"/><axis xyz="0.48 0.6 0.64"/>
    <limit lower="-0.3" upper="0.3" velocity="0.2" effort="1"/>
  </joint>
  <joint name="j3" type="revolute">
    <parent link="b"/><child link="c"/>
    <origin xyz="0.25 0 0.05" rpy="0 0.7 0.2"/><axis xyz="1 0 0"/>
    <limit lower="-2" upper="2" velocity="1" effort="1"/>
  </joint>
  <joint name="tool_mount" type="fixed">
    <parent link="c"/><child link="tool"/>
    <origin xyz="0.05 0.02 0.15" rpy="0.1 0.2 0.3"/>
  </joint>
  <joint name="j4" type="revolute">
    <parent link="c"/><child link="d"/>
    <origin xyz="0 0 0.2" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2" upper="2" velocity="1" effort="1"/>
  </joint>
</robot>
"""


@pytest.fixture(scope="module")
def tilted(tmp_path_factory) -> object:
    path: Path = tmp_path_factory.mktemp("urdf") / "tilted.urdf"
    path.write_text(TILTED_URDF)
    return load_robot(path, "tool")


def kernel_kinematics(robot, q):
    c = robot.chain
    T, J = np.empty((4, 4)), np.empty((6, robot.n))
    _kernels.chain_kinematics(q, c.placements, c.axes, c.revolute, c.ee_joint, c.M_ee, T, J)
    return T, J


@pytest.mark.parametrize("which", ["cram", "tilted"])
def test_chain_kinematics_match_pinocchio(which, tilted):
    robot = ROBOT if which == "cram" else tilted
    rng = np.random.default_rng(3)
    for _ in range(200):
        q = robot.random_q(rng)
        T, J = kernel_kinematics(robot, q)
        T_pin, J_pin = robot.kinematics(q)
        np.testing.assert_allclose(T, T_pin, atol=1e-12)
        np.testing.assert_allclose(J, J_pin, atol=1e-12)


def test_a_tool_frame_mid_chain_gets_zero_columns_for_the_joints_after_it(tilted):
    assert tilted.chain.ee_joint == 2  # the tool hangs on j3; j4 moves another link
    _, J = kernel_kinematics(tilted, tilted.random_q(np.random.default_rng(0)))
    np.testing.assert_array_equal(J[:, 3], 0.0)
    assert np.abs(J[:, :3]).max() > 0.1


def _random_rotation(rng, angle):
    axis = rng.normal(size=3)
    return pin.exp3(axis / np.linalg.norm(axis) * angle)


@pytest.mark.parametrize(
    "angle",
    [0.0, 1e-12, 1e-7, 1e-3, 0.5, 2.0, 2.09, 2.1, 3.0, math.pi - 1e-4, math.pi - 1e-9],
)
def test_rotation_log_matches_pinocchio(angle):
    rng = np.random.default_rng(int(angle * 1e6) % 1000)
    for _ in range(50):
        R = _random_rotation(rng, angle)
        out = np.empty(3)
        _kernels.rotation_log(R, out)
        expected = pin.log3(R)
        if angle > math.pi - 1e-6:  # the axis sign is ambiguous at pi: compare the rotations
            np.testing.assert_allclose(pin.exp3(out), R, atol=1e-9)
            assert np.linalg.norm(out) == pytest.approx(angle, abs=1e-7)
        else:
            np.testing.assert_allclose(out, expected, atol=1e-10)


def test_rotation_log_of_an_exact_half_turn():
    R = np.diag([1.0, -1.0, -1.0])  # pi about x
    out = np.empty(3)
    _kernels.rotation_log(R, out)
    np.testing.assert_allclose(np.abs(out), [math.pi, 0.0, 0.0], atol=1e-12)


PARAMS = [
    IKParams(),
    IKParams(damping=DampingMeasure.WHIM, W=np.diag([1.0, 2.0, 0.5])),
    IKParams(damping=DampingMeasure.LCI, threshold=0.3),
    IKParams(damping=DampingMeasure.ISOTROPY, threshold=0.5),
    IKParams(damping=DampingMeasure.CONSTANT, constant_lambda=0.003),
    IKParams(damping=DampingMeasure.NONE, null_space=NullSpace.NONE),
    IKParams(null_space=NullSpace.SMOOTH, alpha=0.4, dead_zone=0.3),
    IKParams(null_space=NullSpace.WHIM_ASCENT, alpha=0.05),
    IKParams(rows="all", cols="all", threshold=0.5, W=np.eye(6)),
    IKParams(rows="rotational", damping=DampingMeasure.WHIM, threshold=0.9),
    IKParams(max_linear_step=0.3, max_angular_step=1.0, alpha=0.02),
]


# Parity tolerance of the step. Both sides solve the same damped system of at most 6 x 6
# (J_f J_f^T + lam I) y = rhs, each with a backward-stable method (Cholesky in the kernel,
# numpy's LAPACK solve in the reference), so each step is within about n eps kappa ||dq|| of
# the exact one: n <= 6, eps = 2.2e-16, kappa <= KAPPA_MAX for the random configurations
# below (checked there; about 1.2e3 at most, 74 median). Twice that, for the two sides,
# is STEP_RTOL = 2 * 6 * 2.2e-16 * 1.5e3 = 4e-12 relative to the largest |dq|. The sum
# q + dq adds one rounding of q (|q| <= 2.1): 4 eps absolute. Seen: 1.3e-14 at most.
KAPPA_MAX = 1.5e3
STEP_RTOL = 2 * 6 * np.finfo(float).eps * KAPPA_MAX
Q_ATOL = 4 * np.finfo(float).eps * 2.1


def _compare(robot, q, T_goal, params, **kw):
    H = None
    if params.null_space is NullSpace.WHIM_ASCENT:
        from cram_teleop.core.ik import null_space_objective

        H = null_space_objective(robot, q, None, params)
    got = ik_step(robot, q, T_goal, params, **kw)
    want = ref.ik_step(robot, q, T_goal, params, H=H, **kw)
    q_next, dq, lam, value, err_p, err_r, saturated, T, J = want
    np.testing.assert_allclose(got.T_base_ee, T, atol=1e-12)
    np.testing.assert_allclose(got.J_base, J, atol=1e-12)
    assert got.error_position == pytest.approx(err_p, abs=1e-12)
    assert got.error_rotation == pytest.approx(err_r, abs=1e-10)
    assert got.lam == pytest.approx(lam, abs=1e-14)
    if math.isnan(value):
        assert math.isnan(got.measure)
    else:
        assert got.measure == pytest.approx(value, abs=1e-11)
    assert got.saturated == saturated
    dq_scale = max(float(np.abs(dq).max()), 1e-3)  # a step of zero is compared at 1 mm
    np.testing.assert_allclose(got.dq, dq, rtol=0, atol=STEP_RTOL * dq_scale)
    np.testing.assert_allclose(got.q, q_next, rtol=0, atol=STEP_RTOL * dq_scale + Q_ATOL)
    return got


def _kappa(robot, q, lam) -> float:
    """Condition number of the damped 6 x 6 system of the unsaturated step at q."""
    J = robot.kinematics(q)[1]
    return float(np.linalg.cond(J @ J.T + lam * np.eye(6)))


@pytest.mark.parametrize("params", PARAMS, ids=lambda p: f"{p.damping.value}-{p.null_space.value}")
def test_step_matches_the_numpy_reference(params):
    rng = np.random.default_rng(11)
    saturated = 0
    for _ in range(60):
        q = ROBOT.random_q(rng)
        T_goal = ROBOT.fk(ROBOT.random_q(rng)).copy()
        r = _compare(ROBOT, q, T_goal, params)
        if not r.saturated:  # the tolerance's premise (saturated steps drop columns)
            assert _kappa(ROBOT, q, r.lam) <= KAPPA_MAX
        dq_prev = rng.uniform(-1, 1, ROBOT.n) * ROBOT.limits.v_max * 0.002
        r = _compare(ROBOT, q, T_goal, params, dt=0.002, dq_prev=dq_prev)
        saturated += r.saturated > 0
    assert saturated > 10, "the targets must exercise the saturation re-solve"


@pytest.mark.parametrize("params", PARAMS, ids=lambda p: f"{p.damping.value}-{p.null_space.value}")
def test_steps_stay_in_the_limits_and_the_box_and_reduce_the_error(params):
    """Beside parity (the reference is a port of the same design), properties of its own:
    every step stays inside the joint limits and, at 500 Hz, inside the box of `step_bounds`
    for its previous step; on targets a short way off, untimed steps of the same damping
    without the null-space term reduce the pose error at every step (a box clip per joint
    may turn a timed step away from descent, and the null-space term, under damping, trades
    some task error for its own objective).
    Catches a kernel and a reference wrong in the same way (a sign, a dropped clip)."""
    from cram_teleop.core.transforms import pose_error

    rng = np.random.default_rng(19)
    lim = ROBOT.limits
    for _ in range(6):
        q = ROBOT.random_q(rng) * 0.6 + 0.4 * lim.q_centre
        q_goal = np.clip(q + rng.normal(0, 0.1, ROBOT.n), lim.q_min, lim.q_max)
        T_goal = ROBOT.fk(q_goal).copy()
        q0, dq_prev = q, np.zeros(ROBOT.n)
        for _step in range(40):  # at 500 Hz: the box of limits, speed and acceleration
            lo, hi = step_bounds(q, lim, 0.002, dq_prev)
            r = ik_step(ROBOT, q, T_goal, params, dt=0.002, dq_prev=dq_prev)
            assert lim.contains(r.q)
            assert np.all(r.dq >= lo) and np.all(r.dq <= hi)
            q, dq_prev = r.q, r.dq
        q, prev = q0, np.inf
        task_only = dataclasses.replace(params, null_space=NullSpace.NONE)
        for _step in range(15):  # untimed full steps: the damped step descends
            r = ik_step(ROBOT, q, T_goal, task_only)
            assert lim.contains(r.q)
            e = pose_error(T_goal, ROBOT.fk(r.q))
            now = float(np.linalg.norm(e[:3]) + np.linalg.norm(e[3:]))
            assert now < prev or now < 1e-9, f"error rose from {prev} to {now}"
            q, prev = r.q, now


def test_step_matches_the_reference_on_another_robot(tilted):
    rng = np.random.default_rng(5)
    for params in (IKParams(cols="all"), IKParams(cols="all", null_space=NullSpace.SMOOTH)):
        for _ in range(40):
            q = tilted.random_q(rng)
            T_goal = tilted.fk(tilted.random_q(rng)).copy()
            _compare(tilted, q, T_goal, params, dt=0.01, dq_prev=np.zeros(tilted.n))


def test_step_matches_the_reference_at_the_straight_singular_start():
    q = np.array(cram_configurations().q("straight"))
    T_goal = ROBOT.fk(np.array([0.65] + [0.2] * 11)).copy()
    for params in (IKParams(), IKParams(damping=DampingMeasure.NONE)):  # undamped: lstsq
        r = _compare(ROBOT, q, T_goal, params)
        assert np.all(np.isfinite(r.q))


@settings(max_examples=200, deadline=None)
@given(
    q=st.lists(st.floats(-2.0, 2.0), min_size=12, max_size=12),
    dq_prev=st.lists(st.floats(-0.01, 0.01), min_size=12, max_size=12),
    dt=st.sampled_from([None, 0.001, 0.002, 0.02]),
)
def test_step_bounds_match_the_numpy_reference(q, dq_prev, dt):
    q, dq_prev = np.array(q), np.array(dq_prev)  # q may lie outside the limits
    lo, hi = step_bounds(q, ROBOT.limits, dt, dq_prev)
    lo_ref, hi_ref = ref.step_bounds(q, ROBOT.limits, dt, None if dt is None else dq_prev)
    np.testing.assert_allclose(lo, lo_ref, atol=1e-15)
    np.testing.assert_allclose(hi, hi_ref, atol=1e-15)
    assert np.all(lo <= hi)


def test_entry_points_take_read_only_and_strided_arrays_without_compiling():
    before = {f: len(f.signatures) for f in (_kernels.ik_step, _kernels.step_bounds)}
    q = ROBOT.random_q(np.random.default_rng(2))
    wide = np.zeros((12, 2))
    wide[:, 0] = q
    strided = wide[:, 0]  # not contiguous
    frozen = q.copy()
    frozen.setflags(write=False)
    T_goal = np.asfortranarray(ROBOT.fk(q + 0.05))
    a = ik_step(ROBOT, strided, T_goal, IKParams(), dt=0.002, dq_prev=np.zeros(12))
    b = ik_step(ROBOT, frozen, T_goal, IKParams(), dt=0.002, dq_prev=np.zeros(12))
    np.testing.assert_array_equal(a.q, b.q)
    step_bounds(frozen, ROBOT.limits, 0.002, strided * 0)
    assert {f: len(f.signatures) for f in before} == before  # one compiled signature each
    with pytest.raises(TypeError):  # a wrong dtype is refused, never compiled
        _kernels.step_bounds(
            q.astype(np.float32), ROBOT.limits.packed, 0.002, q, True, q.copy(), q.copy()
        )
