"""The lever arms of `core._reach` and the damper's test without gradients
(`CollisionChecker.near_reach`, `core.damper.met_by_reach`): each lever bounds the speed of
points of its shape under Pinocchio's own point Jacobians, each pair's reach bounds its row's
g . dq, and a step that `met_by_reach` passes meets the rows themselves."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from cram_teleop.core import collision
from cram_teleop.core._reach import LEVER_SLACK_M, joint_levers
from cram_teleop.core.collision import CollisionChecker
from cram_teleop.core.damper import (
    REACH_ROUNDING,
    damper_bounds,
    damper_rows,
    met_by_reach,
    met_within_rows,
    satisfied,
)
from cram_teleop.core.robot import load_robot

BAY_URDF = collision.default_environments_dir() / "wing_bay.urdf"
D_I, D_S, XI, DT = 0.05, 0.005, 0.25, 0.002  # the controller's defaults


@pytest.fixture(scope="module")
def robot():
    return load_robot()


@pytest.fixture(scope="module")
def checker(robot):
    return CollisionChecker(robot, collision.load_environment(BAY_URDF))


def _bay_configurations(robot, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    qs = robot.random_q(rng, n)
    qs[:, 0] = rng.uniform(0.6, 1.3, size=len(qs))  # the carriage under the port: near walls
    return qs


def test_each_lever_bounds_the_speed_of_every_point_of_its_shape(robot, checker):
    # points drawn in each shape's bounding sphere (the shape lies inside it), their
    # Jacobian columns from Pinocchio's joint Jacobian at the shape's joint, shifted to the
    # point: J_v(p) = J_v(o) - [p - o]x J_w (LOCAL_WORLD_ALIGNED: o, the joint's origin)
    model, data = robot.model, robot.model.createData()
    gm = checker.geometry
    rng = np.random.default_rng(2)
    levers = checker._lever
    assert levers is not None
    worst = 0.0
    for q in _bay_configurations(robot, 40, 3):
        pin.computeJointJacobians(model, data, q)
        for g, obj in enumerate(gm.geometryObjects):
            j = obj.parentJoint
            if j == 0:
                assert not levers[g].any()
                continue
            J = pin.getJointJacobian(model, data, j, pin.LOCAL_WORLD_ALIGNED)
            shape = obj.geometry
            shape.computeLocalAABB()
            centre = obj.placement.act(np.array(shape.aabb_center, dtype=float))
            for _ in range(8):
                u = rng.normal(size=3)
                p_local = centre + float(shape.aabb_radius) * rng.uniform() * u / np.linalg.norm(u)
                r = data.oMi[j].rotation @ p_local  # p - o in the base frame
                Jv = J[:3] - np.cross(r[:, None], J[3:], axis=0)
                speed = np.linalg.norm(Jv, axis=0)
                # each lever >= the column's norm; rounding of the products: 1e-12 m
                assert np.all(speed <= levers[g] + 1e-12), (g, speed - levers[g])
                moved = levers[g] > 0
                worst = max(worst, float(np.max(speed[moved] / levers[g][moved])))
    assert worst > 0.5  # the bound is not vacuous: some point reaches half of its lever


def test_each_pairs_reach_bounds_its_rows_rate(robot, checker):
    rng = np.random.default_rng(4)
    pairs = 0
    for q in _bay_configurations(robot, 60, 5):
        for scale in (1e-4, 1e-2):
            dq = rng.normal(size=q.shape) * scale
            rows = checker.near_rows(q, D_I)
            d, reach = checker.near_reach(q, dq, D_I)
            # the same pairs: near_reach's in the broad phase's order (its candidates), the
            # rows' nearest first, ties in pair order
            listed = checker._candidates[: checker._n_candidates].tolist()
            ks = [k for k in listed if checker._exact_m[k] < D_I]
            order = sorted(range(len(ks)), key=lambda i: (d[i], ks[i]))
            np.testing.assert_array_equal(d[order], rows.distances_m)
            reach = reach[order]
            rate = rows.gradients @ dq
            # the row's rate is n'(J_b(p_b) - J_a(p_a)) dq: at most the two points' speeds
            assert np.all(np.abs(rate) <= reach), (rate, reach)
            pairs += len(d)
    assert pairs > 100


def test_a_step_met_by_reach_meets_the_rows(robot, checker):
    rng = np.random.default_rng(6)
    shown = not_shown = 0
    for q in _bay_configurations(robot, 80, 7):
        dq = rng.normal(size=q.shape) * 10 ** rng.uniform(-6, -3)
        d, reach = checker.near_reach(q, dq, D_I)
        rows = damper_rows(*checker.near_rows(q, D_I), D_I, D_S, XI, DT)
        if met_by_reach(damper_bounds(d, D_I, D_S, XI, DT), reach):
            assert satisfied(rows, dq)
            shown += 1
        else:
            not_shown += 1
    assert shown > 10 and not_shown > 10  # both outcomes occur in the sample


def test_met_by_reach_is_reach_within_minus_b():
    b = np.array([-1e-3, -2e-3])
    assert met_by_reach(b, np.array([0.5e-3, 2e-3 / (1 + 1e-8)]))
    assert not met_by_reach(b, np.array([0.5e-3, 2e-3]))  # no margin for the rounding
    # a pair below d_s must move apart (b > 0): no bound of |g . dq| shows that
    assert not met_by_reach(np.array([1e-6]), np.array([0.0]))
    assert met_by_reach(np.zeros(0), np.zeros(0))  # no rows


def test_met_within_rows_is_met_by_reach_of_the_damper_bounds():
    """The guard's float form against its definition, on random pairs and on reaches at
    the boundary -b / (1 + REACH_ROUNDING) of the NumPy bounds and one ulp either side:
    the same outcome everywhere (so the same bounds, to the last bit, at the boundary)."""
    rng = np.random.default_rng(11)
    boundary = 0
    for trial in range(3000):
        m = int(rng.integers(0, 6))
        d = rng.uniform(-0.01, D_I, size=m)  # below d_s (b > 0) too
        b = damper_bounds(d, D_I, D_S, XI, DT)
        reach = np.abs(rng.normal(size=m)) * 10 ** rng.uniform(-7, -3)
        if m and trial % 2:  # one pair exactly at the boundary, or an ulp beside it
            k = int(rng.integers(m))
            at = -b[k] / (1.0 + REACH_ROUNDING)
            reach[k] = np.nextafter(at, (-np.inf, at, np.inf)[trial % 3]) if at > 0 else 0.0
            reach[np.arange(m) != k] = 0.0
            boundary += 1
        expected = met_by_reach(b, reach)
        assert met_within_rows(d, reach, D_I, D_S, XI, DT) is expected, (d, reach)
    assert boundary > 1000


def test_a_prismatic_joint_after_a_revolute_one_has_no_levers():
    model = pin.Model()
    j1 = model.addJoint(0, pin.JointModelRZ(), pin.SE3.Identity(), "r")
    j2 = model.addJoint(j1, pin.JointModelPX(), pin.SE3(np.eye(3), np.array([0.5, 0, 0])), "p")
    assert joint_levers(model, [j2], np.zeros((1, 3)), np.array([0.1])) is None
    # the other order is bounded: the slider's unit axis, then the arm's 0.5 m + 0.1 m
    model = pin.Model()
    j1 = model.addJoint(0, pin.JointModelPX(), pin.SE3.Identity(), "p")
    j2 = model.addJoint(j1, pin.JointModelRZ(), pin.SE3(np.eye(3), np.array([0.5, 0, 0])), "r")
    lever = joint_levers(model, [j2], np.array([[0.3, 0.0, 0.0]]), np.array([0.1]))
    np.testing.assert_allclose(lever, [[1.0, 0.3 + 0.1 + LEVER_SLACK_M]], rtol=1e-15)


def test_with_lower_bounds_the_distances_are_at_most_the_exact_ones_and_the_pairs_a_superset(
    robot, checker
):
    """`near_reach(..., lower=True)` lists, for a pair coal has not measured, its tight bound
    (a lower bound of its distance) instead: each listed pair is either one of the exact
    call's (its distance no larger, its reach the same) or one whose exact distance is not
    within d_i; so a step it passes (`met_within_rows`, whose allowance grows with the
    distance) the exact pairs pass too."""
    rng = np.random.default_rng(9)
    lowered = passed = 0
    for q in _bay_configurations(robot, 120, 10):  # each a new q: nothing measured at it
        dq = rng.normal(0.0, 1e-4, size=q.shape)
        d_low, r_low = checker.near_reach(q, dq, D_I, lower=True)
        used = checker.near_reach_lowered
        tight = checker._tight
        listed = checker._candidates[: checker._n_candidates].tolist()
        near = [k for k in listed if tight[k] < D_I or tight[k] <= 0.0]
        # measured by the first call: the pairs whose bound is not positive (no bound to use)
        low_pairs = [k for k in near if tight[k] > 0.0 or checker._exact_m[k] < D_I]
        d_ex, r_ex = checker.near_reach(q, dq, D_I)
        assert not checker.near_reach_lowered
        exact = checker._exact_m
        ex_pairs = [k for k in near if exact[k] < D_I]
        assert len(d_low) == len(low_pairs) and len(d_ex) == len(ex_pairs)
        assert used == any(tight[k] > 0.0 for k in near)
        by_pair = dict(zip(low_pairs, zip(d_low, r_low, strict=True), strict=True))
        for k, d, r in zip(ex_pairs, d_ex, r_ex, strict=True):
            assert by_pair[k][0] <= d
            assert by_pair[k][1] == r
        for k in set(low_pairs) - set(ex_pairs):
            assert not exact[k] < D_I  # listed by its bound only: not within d_i
        lowered += used
        if met_within_rows(d_low, r_low, D_I, D_S, XI, DT):
            passed += 1
            assert met_within_rows(d_ex, r_ex, D_I, D_S, XI, DT)
    assert lowered > 20 and passed > 5


def test_reach_met_decides_as_met_within_rows_of_near_reach(robot):
    """`reach_met` is `met_within_rows(*near_reach(q, dq, d_i), ...)` in one compiled call
    (the same operations, so the same decision, not only a consistent one), also when its
    first try with the bounds is not enough: steps of several sizes, about half of them met,
    on configurations near the bay's walls, each against a checker that has measured nothing
    at q (the bounds tried first) and the exact path of a second checker."""
    tried = CollisionChecker(robot, collision.load_environment(BAY_URDF))
    checker_b = CollisionChecker(robot, collision.load_environment(BAY_URDF))
    rng = np.random.default_rng(21)
    decided = {True: 0, False: 0}
    for q in _bay_configurations(robot, 150, 22):
        for size in (1e-5, 1e-4, 1e-3):
            dq = rng.normal(0.0, size, size=q.shape)
            got = tried.reach_met(q, dq, (D_I, D_S, XI, DT))
            d, reach = checker_b.near_reach(q, dq, D_I)
            want = met_within_rows(d, reach, D_I, D_S, XI, DT)
            assert got == want
            decided[want] += 1
    assert decided[True] > 50 and decided[False] > 50
