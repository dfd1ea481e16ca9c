"""The velocity damper (core.damper): closed forms for one sphere at a wall, the projection's
optimality certified by its KKT conditions, and a step that meets the rows left untouched."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog, nnls
from tiny_robots import SLIDER

from cram_teleop.core import collision
from cram_teleop.core.collision import CollisionChecker
from cram_teleop.core.damper import (
    DamperRows,
    clearance_null_step,
    clearance_weights,
    damper_rows,
    project_step,
    satisfied,
    scale_step,
)
from cram_teleop.core.robot import load_robot

D_I, D_S, XI, DT = 0.05, 0.005, 0.25, 0.002

WALL = """<?xml version="1.0"?>
<robot name="env">
  <link name="root"/>
  <link name="wall"><collision><geometry><box size="0.1 2 2"/></geometry></collision></link>
  <joint name="wall_j" type="fixed"><parent link="root"/><child link="wall"/>
    <origin xyz="0.6 0 0"/></joint>
</robot>
"""
# The wall's face is at x = 0.55 and the ball's radius 0.05: d = 0.5 - q_1 exactly.


@pytest.fixture(scope="module")
def slider(tmp_path_factory):
    path = tmp_path_factory.mktemp("slider") / "slider.urdf"
    path.write_text(SLIDER, encoding="utf-8")
    robot = load_robot(path, "ball")
    return CollisionChecker(robot, collision.parse_environment(WALL), urdf_path=path)


def _rows(checker, q):
    near = checker.distances(q, D_I, gradients=True)
    return damper_rows(
        np.array([d.distance_m for d in near]),
        np.array([d.gradient for d in near]).reshape(len(near), q.shape[0]),
        D_I,
        D_S,
        XI,
        DT,
    )


def test_a_sphere_driven_at_a_wall_decays_geometrically_to_the_security_distance(slider):
    """Commanded at 1 m/s into the wall, the damper lets the distance shrink only by
    xi dt (d - d_s) / (d_i - d_s) a tick: d_k - d_s = (d_0 - d_s) rho^k, rho = 1 - xi dt /
    (d_i - d_s) (the gradient is exactly (-1, 0) and the metric diagonal: the projection is
    the bound itself)."""
    q = np.array([0.46, 0.0])  # d_0 = 40 mm, inside d_i
    box = np.full(2, 1.0 * DT)
    rho = 1.0 - XI * DT / (D_I - D_S)
    d0 = 0.5 - q[0]
    for k in range(1, 3001):
        dq = np.array([1.0 * DT, 0.0])
        p = project_step(dq, _rows(slider, q), -box, box, box)
        assert p.feasible and p.limited
        q = q + p.dq
        d = slider.clearance(q).min_m
        # d is exact for a sphere and a box (coal, ~1e-15); the recursion adds rounding only
        assert d - D_S == pytest.approx((d0 - D_S) * rho**k, rel=1e-9, abs=1e-12)
        assert d > D_S
    assert d - D_S < 1e-7  # 3000 ticks = 6 s = 33 time constants: at d_s


def test_moving_away_or_along_the_wall_is_free_and_the_same_array(slider):
    q = np.array([0.48, 0.0])  # 20 mm
    rows = _rows(slider, q)
    box = np.full(2, DT)
    for dq in (np.array([-DT, 0.0]), np.array([0.0, DT]), np.array([-DT, -DT])):
        p = project_step(dq, rows, -box, box, box)
        assert p.dq is dq and not p.limited and p.feasible


def test_far_from_the_wall_there_are_no_rows(slider):
    q = np.array([0.3, 0.0])  # 200 mm
    assert slider.distances(q, D_I, gradients=True) == ()
    dq = np.array([DT, DT])
    assert project_step(dq, _rows(slider, q), -dq, dq, dq).dq is dq


def test_a_sliding_step_keeps_its_tangential_part(slider):
    """Projection onto the half-plane dq_x <= a with an identity metric: (a, dq_y)."""
    q = np.array([0.48, 0.0])
    rows = _rows(slider, q)
    a = XI * DT * (0.02 - D_S) / (D_I - D_S)
    box = np.full(2, DT)
    p = project_step(np.array([DT, 0.7 * DT]), rows, -box, box, box)
    assert p.dq == pytest.approx([a, 0.7 * DT], abs=1e-15)


def test_a_scaled_sliding_step_keeps_its_direction(slider):
    """The jogs' alternative: the step at an angle into the wall shortened along itself to
    s = a / dq_x (the row dq_x <= a), its tangential part shortened alike (no sliding)."""
    q = np.array([0.48, 0.0])
    rows = _rows(slider, q)
    a = XI * DT * (0.02 - D_S) / (D_I - D_S)
    box = np.full(2, DT)
    dq = np.array([DT, 0.7 * DT])
    s = scale_step(dq, rows, -box, box)
    assert s == pytest.approx(a / DT, rel=1e-12)
    assert satisfied(rows, s * dq, tol_m=1e-18)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_the_scale_is_the_largest_feasible_one(seed):
    """s dq meets every row and the box, and (s + 1e-9) dq does not (unless s = 1)."""
    rng = np.random.default_rng(seed)
    n, m = 6, 3
    rows = DamperRows(rng.normal(size=(m, n)), -rng.uniform(0, 1e-3, m))
    dq = rng.normal(size=n) * 1e-3
    lo, hi = -np.full(n, 2e-3), np.full(n, 2e-3)
    s = scale_step(dq, rows, lo, hi)
    assert s is not None and 0.0 <= s <= 1.0  # s = 0 is feasible: every b <= 0, 0 in box
    assert satisfied(rows, s * dq, tol_m=1e-15) and np.all((lo <= s * dq) & (s * dq <= hi))
    if s < 1.0:
        t = (s + 1e-9) * dq
        assert not (satisfied(rows, t) and np.all((lo <= t) & (t <= hi)))


def test_a_pair_below_d_s_that_the_step_does_not_separate_has_no_scale():
    rows = DamperRows(np.array([[1.0, 0.0]]), np.array([1e-5]))
    assert scale_step(np.array([0.0, 1e-3]), rows, -np.ones(2), np.ones(2)) is None
    assert scale_step(np.array([-1e-3, 0.0]), rows, -np.ones(2), np.ones(2)) is None


def test_the_clearance_weight_rises_from_zero_at_d_i_to_one_at_d_s():
    w = clearance_weights(np.array([0.06, D_I, 0.5 * (D_I + D_S), D_S]), D_I, D_S)
    assert w == pytest.approx([0.0, 0.0, 0.25, 1.0], abs=1e-15)


def test_the_clearance_null_step_leaves_the_end_effector_and_opens_the_pair():
    """J dq_0 = 0 (the exact pseudoinverse's projector; rounding ~1e-15 x |q0_dot| dt), and
    g . dq_0 = |N g|^2 w k_c dt >= 0 for a single pair (N = I - J^+ J is a projector)."""
    rng = np.random.default_rng(3)
    J = rng.normal(size=(6, 12))
    g = rng.normal(size=(1, 12))
    dq0 = clearance_null_step(J, np.array([0.02]), g, D_I, D_S, 2.0, DT)
    assert np.abs(J @ dq0).max() < 1e-14
    N = np.eye(12) - np.linalg.pinv(J) @ J
    w = ((D_I - 0.02) / (D_I - D_S)) ** 2
    assert g[0] @ dq0 == pytest.approx(w * 2.0 * DT * (g[0] @ N @ g[0]), rel=1e-9)
    assert g[0] @ dq0 > 0


def test_the_metric_is_each_joints_velocity_unit():
    """min 1/2 |S^-1 (x - y)|^2 s.t. g.x >= b has x = y + S^2 g (b - g.y) / (g' S^2 g)."""
    y = np.array([0.3, -0.2])
    g = np.array([1.0, 1.0])
    rows = DamperRows(g[None, :], np.array([0.5]))
    S = np.array([1.0, 2.0])
    p = project_step(y, rows, np.full(2, -10.0), np.full(2, 10.0), S)
    expected = y + S**2 * g * (0.5 - g @ y) / (g @ (S**2 * g))
    assert p.dq == pytest.approx(expected, abs=1e-14)


def _kkt_certifies_optimum(x, y0, H, C, c) -> bool:
    """KKT of min 1/2 (x - y0)' H (x - y0) s.t. C x >= c: feasible, and H (x - y0) = C_A' lam
    with lam >= 0 on the tight rows A (found by non-negative least squares: an independent
    solver)."""
    slack = C @ x - c
    if slack.min() < -1e-9:
        return False
    tight = slack <= 1e-9
    if not tight.any():
        return bool(np.allclose(x, y0, atol=1e-12))
    _, residual = nnls(C[tight].T, H @ (x - y0))
    return residual <= 1e-8 * max(1.0, float(np.linalg.norm(H @ (x - y0))))


@settings(max_examples=300, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(1, 12),
    m=st.integers(1, 8),
    with_task=st.booleans(),
)
def test_the_projection_is_optimal_or_the_problem_infeasible(seed, n, m, with_task):
    rng = np.random.default_rng(seed)
    scale = rng.uniform(0.2, 2.0, n)
    lo = -rng.uniform(0.0, 1.0, n) * scale
    hi = rng.uniform(0.0, 1.0, n) * scale
    G = rng.normal(size=(m, n))
    if m > 1 and rng.random() < 0.3:  # nearly parallel rows: the same link at two plates
        G[1] = G[0] + 1e-3 * rng.normal(size=n)
    b = rng.uniform(-1.0, 0.3, m) * (np.abs(G) @ scale) / n
    dq = rng.uniform(-2.0, 2.0, n) * scale
    rows = DamperRows(G, b)
    task = 10.0 * rng.normal(size=(6, n)) if with_task else None
    p = project_step(dq, rows, lo, hi, scale, task)
    C = np.vstack([np.eye(n), -np.eye(n), G])
    c = np.concatenate([lo, -hi, b])
    H = np.diag(1.0 / scale**2) + (0.0 if task is None else task.T @ task)
    if satisfied(rows, dq):
        assert p.dq is dq and not p.limited
    elif p.feasible:
        assert _kkt_certifies_optimum(p.dq, dq, H, C, c)
    else:  # certify with a linear program that the polytope is empty
        lp = linprog(np.zeros(n), A_ub=-C, b_ub=-c + 1e-9, bounds=(None, None))
        assert lp.status == 2, "project_step said infeasible, linprog found a point"
