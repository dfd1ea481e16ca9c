"""The velocity damper: a joint step that no pair of shapes can close below a security distance.

For every pair nearer than the influence distance d_i, the damper of Faverjon and
Tournassoud (1987), in the form of Kanoun, Lamiraux and Wieber (2011) and mc_rtc, bounds the
rate at which the pair's distance d may shrink:

    d_dot >= -xi (d - d_s) / (d_i - d_s),        d_dot = (dd/dq) q_dot

with the security distance d_s and the damper gain xi [m/s] (the approach speed allowed at
d = d_i; it falls linearly to zero at d = d_s). Per tick of period dt, for a joint step dq:

    g_k . dq >= b_k,     g_k = dd_k/dq,     b_k = -xi dt (d_k - d_s) / (d_i - d_s)      (1)

A pair below d_s gets b_k > 0: it must move apart. To first order the distance then decays
towards d_s as exp(-xi t / (d_i - d_s)) and never crosses it, provided xi dt < d_i - d_s
(checked by the configuration).

`project_step` returns the step nearest to the controller's step dq (the paper's damped step,
already inside the joint box) that satisfies (1) and the box lo <= dq <= hi:

    min_x  1/2 |S^-1 (x - dq)|^2 + 1/2 |A (x - dq)|^2   s.t.  G x >= b,  lo <= x <= hi   (2)

S = diag(v_max dt), so that every joint's change is measured in units of its own per-tick
velocity limit (metres and radians are not mixed), and A an optional task term: the
controller passes the end-effector Jacobian over its per-tick speed limits, weighted, so that
the correction changes the end effector's motion as little as the rows allow and goes into
the redundancy otherwise (a jog pressed into a wall stops there rather than sliding the tip
along it). A step that already satisfies (1) is
returned as it is, the same array: where no pair is inside d_i, or none is approaching too
fast, the paper's step is untouched, bit for bit.

(2) is, with H = S^-2 + A'A = L L' and w = L' x, a projection of L' dq onto a polytope with
a handful of rows (one per near pair plus the box). It is solved exactly by the dual
active-set method of Goldfarb and Idnani (1983), which with an identity Hessian needs only
least-squares projections on the active normals, starts from the unconstrained minimum (here
infeasible by construction) and adds the most violated row per iteration; it ends in a finite
number of iterations, or proves (2) infeasible. No extra dependency; see docs/space.md for
why not a general QP solver. It is compiled (numba, `core._active_set`): one call per
binding tick instead of NumPy calls per iteration.

`scale_step` is the jogs' alternative to (2): the step shortened along its own direction,
s dq with the largest s in [0, 1] that meets (1) and the box. A jog pressed into a wall then
slows and stops there, instead of keeping the feasible part of its motion (sliding along
the wall); while every pair is at least d_s apart, s = 0 meets (1).

`clearance_null_step` is a use of the redundancy beyond the paper: a self-motion that
increases the clearance, projected into the null space of the Jacobian as the paper's
joint-limit avoidance (eq. 21) is, so that the end effector does not move (to first order).

Units: metres, radians; a row per pair, (m, n).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from cram_teleop.core._active_set import FEASIBILITY_TOL
from cram_teleop.core._active_set import project as _project

__all__ = [
    "DamperRows",
    "Projection",
    "clearance_null_step",
    "damper_bounds",
    "damper_rows",
    "met_by_reach",
    "met_within_rows",
    "project_step",
    "satisfied",
    "scale_step",
]


class DamperRows(NamedTuple):
    """The inequalities (1) of one tick: `G @ dq >= b`.

    Attributes:
        G: (m, n) distance gradients dd/dq [m/m, m/rad].
        b: (m,) the least allowed change of each distance this tick [m].
    """

    G: np.ndarray
    b: np.ndarray


class Projection(NamedTuple):
    """Outcome of `project_step`.

    Attributes:
        dq: the step (n,); the input array itself when it satisfied (1) (`limited` False).
        limited: the damper changed the step.
        feasible: (2) has a solution; False: `dq` is the input, unusable (hold instead).
    """

    dq: np.ndarray
    limited: bool
    feasible: bool


def damper_rows(
    distances_m: np.ndarray,
    gradients: np.ndarray,
    influence_m: float,
    security_m: float,
    gain_m_per_s: float,
    dt: float,
) -> DamperRows:
    """The rows (1) for the pairs at `distances_m` (m,) with `gradients` (m, n).

    Args:
        distances_m: each pair's signed distance d [m] (all below `influence_m`).
        gradients: dd/dq of each pair (m, n).
        influence_m: d_i [m].
        security_m: d_s [m], < d_i.
        gain_m_per_s: xi [m/s].
        dt: the tick period [s].
    """
    b = damper_bounds(distances_m, influence_m, security_m, gain_m_per_s, dt)
    return DamperRows(np.asarray(gradients, dtype=float), b)


def damper_bounds(
    distances_m: np.ndarray, influence_m: float, security_m: float, gain_m_per_s: float, dt: float
) -> np.ndarray:
    """The right sides b (m,) [m] of the rows (1), for the pairs at `distances_m` (m,);
    the other arguments as `damper_rows`'."""
    d = np.asarray(distances_m, dtype=float)
    return -gain_m_per_s * dt * (d - security_m) / (influence_m - security_m)


REACH_ROUNDING = 1e-9
"""Relative margin of `met_by_reach` over the rounding of a computed row g . dq (about
1e-13 of its bound: sums of a dozen products of unit normals and lever arms of metres)."""


def met_by_reach(b: np.ndarray, reach_m: np.ndarray) -> bool:
    """Whether every row g_k . dq >= b_k (1) holds for any gradients with |g_k . dq| <=
    `reach_m[k]` (a bound of the step's first-order motion of pair k's points,
    `CollisionChecker.near_reach`): reach_k <= -b_k, so that `satisfied` holds for the
    rows themselves and the step is kept as it is, without computing the gradients. Never
    true for a pair below d_s that the step moves (b_k > 0)."""
    grow = 1.0 + REACH_ROUNDING  # (a handful of pairs: floats, not NumPy's dispatch)
    pairs = zip(np.ravel(reach_m).tolist(), np.ravel(b).tolist(), strict=True)
    return all(r * grow <= -bk for r, bk in pairs)


def met_within_rows(
    distances_m: np.ndarray,
    reach_m: np.ndarray,
    influence_m: float,
    security_m: float,
    gain_m_per_s: float,
    dt: float,
) -> bool:
    """`met_by_reach(damper_bounds(distances_m, ...), reach_m)` in Python floats, the same
    operations in the same order (the same bounds, bit for bit): the space guard's test of
    a handful of pairs per tick, without NumPy's per-call dispatch."""
    neg, span = -gain_m_per_s * dt, influence_m - security_m
    grow = 1.0 + REACH_ROUNDING
    for d, r in zip(distances_m.tolist(), reach_m.tolist(), strict=True):
        if not r * grow <= -(neg * (d - security_m) / span):
            return False
    return True


def satisfied(rows: DamperRows, dq: np.ndarray, tol_m: float = 0.0) -> bool:
    """Whether `dq` satisfies every row of (1), within `tol_m` [m]."""
    # b - 0.0 is b, element for element: the subtraction only when there is a tolerance
    b = rows.b if tol_m == 0.0 else rows.b - tol_m
    return bool((rows.G @ dq >= b).all())


def project_step(
    dq: np.ndarray,
    rows: DamperRows,
    lo: np.ndarray,
    hi: np.ndarray,
    scale: np.ndarray,
    task: np.ndarray | None = None,
    *,
    unmet: bool = False,
) -> Projection:
    """The step nearest to `dq` that satisfies the damper rows and the box, problem (2).

    Args:
        dq: the controller's step (n,).
        rows: the damper rows (1).
        lo: lower bound of the step (n,).
        hi: upper bound of the step (n,), >= lo.
        scale: S, each joint's unit of change (n,) > 0 (its velocity limit x dt).
        task: A (k, n), the task term of the metric, or None.
        unmet: the caller has shown that `dq` does not satisfy (1) (`satisfied` False,
            with at least one row): that test is not repeated.

    Returns:
        `dq` itself when it already satisfies (1) (wherever it lies in the box); else the
        solution of (2), or `feasible` False when (2) has none.
    """
    if not unmet and (rows.G.shape[0] == 0 or satisfied(rows, dq)):
        return Projection(dq, False, True)
    # (2) in w = L' x, H = L L', solved in one compiled call (`core._active_set`)
    out = np.empty(dq.shape[0])
    A = np.zeros((0, dq.shape[0])) if task is None else task
    if not _project(dq, rows.G, rows.b, lo, hi, scale, A, out):
        return Projection(dq, False, False)
    return Projection(out, True, True)


def scale_step(dq: np.ndarray, rows: DamperRows, lo: np.ndarray, hi: np.ndarray) -> float | None:
    """The largest s in [0, 1] such that s `dq` satisfies the rows (1) and lo <= s dq <= hi.

    Each row k, s (g_k . dq) >= b_k, and each joint's box bound, is an interval of s; the
    answer is the upper end of their intersection with [0, 1].

    Args:
        dq: the controller's step (n,).
        rows: the damper rows (1).
        lo: lower bound of the step (n,).
        hi: upper bound of the step (n,).

    Returns:
        s, or None when no s in [0, 1] meets every row and bound (a pair below d_s that
        `dq` does not separate, or a box that excludes the shorter steps).
    """
    s_lo, s_hi = 0.0, 1.0
    rate = rows.G @ dq
    for a, b in zip(rate, rows.b, strict=True):
        if a > 0.0:
            s_lo = max(s_lo, b / a)
        elif a < 0.0:
            s_hi = min(s_hi, b / a)
        elif b > FEASIBILITY_TOL:
            return None
    for x, l, h in zip(dq, lo, hi, strict=True):
        if x > 0.0:
            s_lo, s_hi = max(s_lo, l / x), min(s_hi, h / x)
        elif x < 0.0:
            s_lo, s_hi = max(s_lo, h / x), min(s_hi, l / x)
        elif not l <= 0.0 <= h:
            return None
    return float(s_hi) if s_lo <= s_hi else None


def clearance_weights(distances_m: np.ndarray, influence_m: float, security_m: float) -> np.ndarray:
    """w(d) = ((d_i - d) / (d_i - d_s))^2 for d < d_i, else 0: zero with a zero slope at d_i,
    1 at d_s, larger below."""
    x = (influence_m - np.asarray(distances_m, dtype=float)) / (influence_m - security_m)
    return np.where(x > 0.0, x, 0.0) ** 2


def clearance_null_step(
    J_base: np.ndarray,
    distances_m: np.ndarray,
    gradients: np.ndarray,
    influence_m: float,
    security_m: float,
    rate: float,
    dt: float,
) -> np.ndarray:
    """The null-space step that increases the clearance of the pairs within d_i:

        dq_0 = (I - J^+ J) q0_dot dt,    q0_dot = k_c sum_k w(d_k) g_k

    with g_k = dd_k/dq [m/rad] read per metre of lever (a unit lever gives k_c rad/s) and
    `clearance_weights` w. J^+ is the exact (Moore-Penrose) pseudoinverse, so J dq_0 = 0
    and the end effector stays where the task step puts it, to first order.

    Args:
        J_base: the end-effector Jacobian (6, n).
        distances_m: each pair's distance d [m] (m,).
        gradients: dd/dq of each pair (m, n).
        influence_m: d_i [m].
        security_m: d_s [m], < d_i.
        rate: k_c [1/s].
        dt: the tick period [s].

    Returns:
        dq_0 (n,) [m, rad].
    """
    w = clearance_weights(distances_m, influence_m, security_m)
    q0_dot = rate * (w @ np.asarray(gradients, dtype=float).reshape(len(w), J_base.shape[1]))
    J = np.asarray(J_base, dtype=float)
    return (q0_dot - np.linalg.pinv(J) @ (J @ q0_dot)) * dt
