"""The IK step and solver: convergence, singular start, null space, hard limits."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cram_teleop.core import measures
from cram_teleop.core.configurations import cram_configurations
from cram_teleop.core.ik import (
    DampingMeasure,
    IKParams,
    NullSpace,
    ik_step,
    null_space_objective,
    solve,
)
from cram_teleop.core.limits import step_bounds
from cram_teleop.core.robot import load_robot
from cram_teleop.core.transforms import pose_error, pose_matrix
from cram_teleop.errors import InvalidInput

ROBOT = load_robot()
STRAIGHT = np.array(cram_configurations().q("straight"))


def err_norm(T_target, q):
    e = pose_error(T_target, ROBOT.fk(q))
    return float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:]))


def test_error_decreases_at_every_step_on_a_reachable_target():
    rng = np.random.default_rng(7)
    for _ in range(10):
        q = ROBOT.random_q(rng) * 0.6 + 0.4 * ROBOT.limits.q_centre
        q_goal = np.clip(q + rng.normal(0, 0.15, 12), ROBOT.limits.q_min, ROBOT.limits.q_max)
        T_goal = ROBOT.fk(q_goal)
        params = IKParams(null_space=NullSpace.NONE)
        prev = sum(err_norm(T_goal, q))
        for _step in range(25):
            q = ik_step(ROBOT, q, T_goal, params).q
            now = sum(err_norm(T_goal, q))
            assert now < prev or now < 1e-9, f"error rose from {prev} to {now}"
            prev = now
        assert prev < 1e-6


def test_converges_from_the_straight_singular_start_without_blow_up():
    block = measures.jacobian_block(ROBOT.kinematics(STRAIGHT).J_base, ROBOT.is_revolute)
    assert measures.harmonic_isotropy(block) == 0.0  # the start really is singular
    target = ROBOT.fk(np.array([0.7, 0.3, -0.2, 0.25, 0.1, -0.3, 0.2, 0.1, -0.2, 0.15, 0.2, 0.1]))
    q = STRAIGHT.copy()
    dt = 0.002
    for _ in range(3000):
        r = ik_step(
            ROBOT, q, target, IKParams(max_linear_step=0.25 * dt, max_angular_step=1.0 * dt), dt=dt
        )
        assert np.all(np.abs(r.dq) <= ROBOT.limits.v_max * dt + 1e-12)  # no blow-up
        q = r.q
    ep, er = err_norm(target, q)
    assert ep < 1e-4 and er < math.radians(0.1)


def test_damping_is_active_only_near_singularities():
    lam_singular, h = IKParams().lambda_max, 0.0
    J = ROBOT.kinematics(STRAIGHT).J_base
    from cram_teleop.core.ik import damping_lambda

    lam, value = damping_lambda(J, ROBOT.is_revolute, IKParams())
    assert value == h and lam == pytest.approx(lam_singular)
    bent = np.array([0.2, 0.41, 1.3, 0.57, 0.73, -0.58, -1.56, 0.64, -1.46, 1.55, -1.05, -0.14])
    lam, value = damping_lambda(ROBOT.kinematics(bent).J_base, ROBOT.is_revolute, IKParams())
    assert value > 0.1 and lam == 0.0


def test_null_space_keeps_joints_inside_limits_where_plain_dls_does_not():
    # A target whose plain-DLS path (no position box at all) runs joints past +-90 deg; the
    # paper's self-motion (eq. 23, alpha = 0.3) reaches the same pose inside the limits.
    q_goal = np.array(
        [0.086, -0.474, 0.077, -0.376, 0.726, 0.764, 1.246, -0.097, -0.822, 1.292, 1.207, -1.172]
    )
    T_goal = ROBOT.fk(q_goal)
    lim = ROBOT.limits
    unbounded = type(lim)(lim.q_min - 10, lim.q_max + 10, lim.v_max, lim.a_max)

    def run(params):
        q = np.array([0.65] + [0.1] * 11)
        worst = 0.0
        for _ in range(300):
            q = ik_step(ROBOT, q, T_goal, params, limits=unbounded).q
            s = (q - lim.q_centre) * lim.angle_scale  # eq. (24) scaling; q itself for +-90 deg
            worst = max(worst, float(np.max(np.abs(s))))
        return q, worst

    q_plain, worst_plain = run(IKParams(null_space=NullSpace.NONE))
    q_ns, worst_ns = run(IKParams(null_space=NullSpace.PAPER, alpha=0.3))
    assert sum(err_norm(T_goal, q_plain)) < 1e-6
    assert worst_plain > math.pi / 2, "the test target must push plain DLS past the limits"
    assert worst_ns <= math.pi / 2
    assert lim.contains(q_ns)
    assert sum(err_norm(T_goal, q_ns)) < 1e-4


def test_paper_null_space_vector_matches_eqs_23_24():
    q = np.zeros(12)
    q[0] = 0.65
    assert null_space_objective(ROBOT, q, None, IKParams()) is None  # dead zone
    q[5] = -1.0
    H = null_space_objective(ROBOT, q, None, IKParams())
    expected = np.zeros(12)
    expected[5] = -1.0
    np.testing.assert_array_equal(H, expected)
    q[0] = 1.3  # prismatic at its top: eq. (24) gives (1.3 / 0.65 - 1) pi/2 = pi/2 > 1.0
    H = null_space_objective(ROBOT, q, None, IKParams())
    assert H[0] == pytest.approx(math.pi / 2) and np.count_nonzero(H) == 1


def test_whim_ascent_raises_the_whim_without_moving_the_tip():
    q = np.array([0.65, 0.2, 0.1, -0.2, 0.1, 0.1, -0.1, 0.05, 0.1, -0.1, 0.1, 0.0])
    T = ROBOT.fk(q)
    W = cram_configurations().weights("peg_in_hole").matrix
    params = IKParams(null_space=NullSpace.WHIM_ASCENT, alpha=0.05, W=W)
    block = lambda q: measures.jacobian_block(ROBOT.kinematics(q).J_base, ROBOT.is_revolute)
    before = measures.whim(block(q), W)
    for _ in range(30):
        q = ik_step(ROBOT, q, T, params).q
    assert measures.whim(block(q), W) > before
    assert sum(err_norm(T, q)) < 1e-4


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    reach=st.floats(0.0, 3.0),
    dt=st.sampled_from([None, 0.001, 0.002, 0.02]),
)
def test_step_never_leaves_the_limits(seed, reach, dt):
    rng = np.random.default_rng(seed)
    q = ROBOT.random_q(rng)
    target = pose_matrix(rng.normal(0, reach, 3), _unit(rng))  # often unreachable
    params = IKParams(
        damping=list(DampingMeasure)[rng.integers(len(DampingMeasure))],
        null_space=[NullSpace.PAPER, NullSpace.SMOOTH, NullSpace.NONE][rng.integers(3)],
    )
    dq_prev = None
    for _ in range(15):
        r = ik_step(ROBOT, q, target, params, dt=dt, dq_prev=dq_prev)
        assert np.all(np.isfinite(r.q))
        assert ROBOT.limits.contains(r.q, tol=1e-12)
        if dt is not None:
            assert np.all(np.abs(r.dq) <= ROBOT.limits.v_max * dt * (1 + 1e-9) + 1e-15)
            if dq_prev is not None:
                assert np.all(
                    np.abs(r.dq - dq_prev) <= ROBOT.limits.a_max * dt * dt * (1 + 1e-9) + 1e-15
                )
        q, dq_prev = r.q, r.dq


def _unit(rng):
    w = rng.normal(size=4)
    return w / np.linalg.norm(w)


def test_saturated_joint_still_lets_the_others_converge():
    # Joint 4 is pinned (a zero-width box around its value); the target needs it to move.
    # The step fixes it at the box edge and re-solves with the other 11 joints, so the error
    # still falls at every step and reaches zero, while plain clipping of the same step does not.
    q = np.array([0.65, 0.3, -0.2, 0.25, 0.1, -0.3, 0.2, 0.1, -0.2, 0.15, 0.2, 0.1])
    q_goal = q + np.array(
        [0.02, 0.05, -0.04, 0.3, 0.05, 0.03, -0.05, 0.04, 0.02, -0.03, 0.05, 0.02]
    )
    T_goal = ROBOT.fk(q_goal)
    lim = ROBOT.limits
    q_min, q_max = lim.q_min.copy(), lim.q_max.copy()
    q_min[3], q_max[3] = q[3] - 1e-12, q[3] + 1e-12
    pinned = type(lim)(q_min, q_max, lim.v_max, lim.a_max)
    params = IKParams(null_space=NullSpace.NONE)

    q_resolve, q_clip = q.copy(), q.copy()
    prev = sum(err_norm(T_goal, q))
    for _ in range(30):
        r = ik_step(ROBOT, q_resolve, T_goal, params, limits=pinned)
        assert r.q[3] == pytest.approx(q[3], abs=1e-12)
        now = sum(err_norm(T_goal, r.q))
        assert now < prev or now < 1e-9
        prev, q_resolve = now, r.q
        free = ik_step(
            ROBOT,
            q_clip,
            T_goal,
            params,
            limits=type(lim)(lim.q_min - 9, lim.q_max + 9, lim.v_max, lim.a_max),
        )
        q_clip = np.clip(free.q, q_min, q_max)
    assert prev < 1e-8
    assert sum(err_norm(T_goal, q_clip)) > 100 * prev


def test_solve_reports_result_fields_and_restarts():
    rng = np.random.default_rng(3)
    q_goal = ROBOT.random_q(rng)
    res = solve(ROBOT, np.array([0.65] + [0.1] * 11), ROBOT.fk(q_goal))
    assert res.success and res.iterations >= 1
    assert res.error_position <= 1e-4 and res.error_rotation <= math.radians(0.1)
    assert res.lambdas.shape == res.harmonic_isotropy.shape
    far = pose_matrix([5.0, 5.0, 5.0], [1, 0, 0, 0])
    res = solve(ROBOT, STRAIGHT, far, max_iterations=40, max_restarts=2)
    assert not res.success and res.restarts == 2
    assert ROBOT.limits.contains(res.q)


def test_step_bounds_brake_before_the_limit():
    """Near a limit the step is the largest one after which the joint can still stop.

    With d left to the limit, a step dq taken in dt leaves the joint at speed dq/dt, which
    needs (dq/dt)^2 / (2 a_max) to stop: the braking bound is the root of
    dq + dq^2 / (2 a_max dt^2) = d. It binds (is below both d and v_max dt) inside
    d < v_max^2 / (2 a_max) + v_max dt; q is put at half that from each limit, with no
    previous step (no acceleration box) and then coasting at the braking bound itself (the
    acceleration box contains it). Catches the braking constraint removed or mis-derived:
    without it the bound is min(d, v_max dt), well above the root.
    """
    lim = ROBOT.limits
    dt = 0.002
    vdt, adt2 = lim.v_max * dt, lim.a_max * dt * dt
    zone = vdt**2 / (2 * adt2) + vdt  # braking binds closer than this to a limit
    q_hi, q_lo = lim.q_max - 0.5 * zone, lim.q_min + 0.5 * zone
    d_hi, d_lo = lim.q_max - q_hi, q_lo - lim.q_min  # the distances as rounded in q

    def root(d):  # of dq^2 / (2 adt2) + dq - d = 0, cancellation-free: 2d / (1 + sqrt(...))
        return 2 * d / (1 + np.sqrt(1 + 2 * d / adt2))

    assert np.all(root(d_hi) < 0.9 * np.minimum(d_hi, vdt))  # braking is the binding bound
    # a sqrt, a division and a few products, each rounded: a few eps relative
    rtol = 1e-14
    for coasting in (False, True):
        _, hi = step_bounds(q_hi, lim, dt, root(d_hi) if coasting else None)
        np.testing.assert_allclose(hi, root(d_hi), rtol=rtol)
        np.testing.assert_allclose(hi + hi**2 / (2 * adt2), d_hi, rtol=rtol)  # stops in time
        lo, _ = step_bounds(q_lo, lim, dt, -root(d_lo) if coasting else None)
        np.testing.assert_allclose(lo, -root(d_lo), rtol=rtol)


def test_bad_params_are_refused():
    with pytest.raises(InvalidInput, match="lambda_max"):
        IKParams(lambda_max=-1)
    with pytest.raises(InvalidInput, match="threshold"):
        IKParams(threshold=0)
    with pytest.raises(InvalidInput, match="W"):
        IKParams(W=np.eye(2))
    with pytest.raises(InvalidInput, match="alpha"):
        IKParams(alpha=math.nan)
    with pytest.raises(InvalidInput, match="q0"):
        solve(ROBOT, [math.nan] * 12, np.eye(4))
