"""Reference implementation of the IK step in plain NumPy + Pinocchio, for the tests.

This is the readable form of `cram_teleop.core._kernels` (it was the product code before the
step was compiled): FK and the Jacobian from Pinocchio, the log map from `pin.log3`, the
measures from `cram_teleop.core.measures` (NumPy, checked against closed forms), the damped
solve with `np.linalg`. The kernel must agree with it to rounding.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

from cram_teleop.core import measures
from cram_teleop.core.ik import DampingMeasure, IKParams, NullSpace
from cram_teleop.core.limits import JointLimits
from cram_teleop.core.robot import Robot

MAX_SATURATION_ROUNDS = 4


def step_bounds(q, limits: JointLimits, dt=None, dq_prev=None):
    lo = limits.q_min - q
    hi = limits.q_max - q
    if dt is None:
        return lo, hi
    vdt = limits.v_max * dt
    adt2 = limits.a_max * dt * dt
    zone = vdt * vdt / (2.0 * adt2) + vdt
    if (hi < zone).any() or (lo > -zone).any():
        brake_hi = adt2 * (np.sqrt(1.0 + 2.0 * np.maximum(hi, 0.0) / adt2) - 1.0)
        brake_lo = -adt2 * (np.sqrt(1.0 + 2.0 * np.maximum(-lo, 0.0) / adt2) - 1.0)
        hi = np.minimum(hi, brake_hi)
        lo = np.maximum(lo, brake_lo)
        lo = np.where(lo > 0.0, np.minimum(lo, vdt), lo)
        hi = np.where(hi < 0.0, np.maximum(hi, -vdt), hi)
    lo, hi = _intersect(lo, hi, -vdt, vdt)
    if dq_prev is not None:
        lo, hi = _intersect(lo, hi, dq_prev - adt2, dq_prev + adt2)
    return lo, hi


def _intersect(lo, hi, lo2, hi2):
    new_lo = np.maximum(lo, lo2)
    new_hi = np.minimum(hi, hi2)
    empty = new_lo > new_hi
    nearest = np.where(hi2 < lo, lo, hi)
    return np.where(empty, nearest, new_lo), np.where(empty, nearest, new_hi)


def pose_error(T_target, T):
    e = np.empty(6)
    e[:3] = T_target[:3, 3] - T[:3, 3]
    e[3:] = pin.log3(T_target[:3, :3] @ T[:3, :3].T)
    return e


def damping_lambda(J, is_revolute, params: IKParams):
    kind = params.damping
    if kind is DampingMeasure.NONE:
        return 0.0, math.nan
    if kind is DampingMeasure.CONSTANT:
        return params.constant_lambda, math.nan
    block = measures.jacobian_block(J, is_revolute, params.rows, params.cols)
    value = float(
        {
            DampingMeasure.HARMONIC: lambda: measures.harmonic_isotropy(block),
            DampingMeasure.WHIM: lambda: measures.whim(block, params.W),
            DampingMeasure.LCI: lambda: measures.lci(block),
            DampingMeasure.ISOTROPY: lambda: measures.isotropy(block),
        }[kind]()
    )
    return params.lambda_max * max(0.0, 1.0 - value / params.threshold), value


def null_space(robot: Robot, q, params: IKParams):
    if params.null_space is NullSpace.NONE or params.alpha == 0.0:
        return None
    lim = robot.limits
    s = (q - 0.5 * (lim.q_min + lim.q_max)) * np.pi / (lim.q_max - lim.q_min)
    if params.null_space is NullSpace.PAPER:
        j = int(np.argmax(np.abs(s)))
        if abs(s[j]) <= params.dead_zone:
            return None
        H = np.zeros_like(q)
        H[j] = s[j]
        return H
    excess = np.abs(s) - params.dead_zone
    if not np.any(excess > 0):
        return None
    return np.sign(s) * np.maximum(excess, 0.0)


def _damped_solve(J, rhs, lam):
    """(J J^T + lam I)^-1 rhs; the minimum-norm least-squares solution when that matrix is
    singular: undamped with fewer columns than rows, or its smallest eigenvalue negligible."""
    m = J.shape[0]
    A = J @ J.T + lam * np.eye(m)
    if (lam == 0.0 and J.shape[1] < m) or np.linalg.eigvalsh(A)[0] <= 1e-13 * np.trace(A):
        return np.linalg.lstsq(A, rhs, rcond=None)[0]
    return np.linalg.solve(A, rhs)


def _direction(J, dx, lam, alpha, H):
    if H is None:
        return J.T @ _damped_solve(J, dx, lam)
    return J.T @ _damped_solve(J, dx + alpha * (J @ H), lam) - alpha * H


def _saturate(J, dx, lam, alpha, H, dq, lo, hi):
    free = np.ones(dq.shape[0], dtype=bool)
    fixed = np.zeros_like(dq)
    out = (dq < lo) | (dq > hi)
    for _ in range(MAX_SATURATION_ROUNDS):
        fixed[out] = np.clip(dq[out], lo[out], hi[out])
        free &= ~out
        if not free.any():
            break
        rest = dx - J[:, ~free] @ fixed[~free]
        sub = _direction(J[:, free], rest, lam, alpha, None if H is None else H[free])
        dq = fixed.copy()
        dq[free] = sub
        out = free & ((dq < lo) | (dq > hi))
        if not out.any():
            break
    dq = np.where(free, np.clip(dq, lo, hi), fixed)
    return dq, int((~free).sum())


def ik_step(robot: Robot, q, T_target, params: IKParams, *, dt=None, dq_prev=None, H=None):
    """(q_next, dq, lam, measure, err_p, err_r, saturated, T, J) of one step.

    `H` overrides the null-space objective (for WHIM ascent, whose H the caller computes).
    """
    T, J = robot.kinematics(q)
    T, J = T.copy(), J.copy()
    e = pose_error(T_target, T)
    err_p, err_r = float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:]))
    dx = e.copy()
    if err_p > params.max_linear_step:
        dx[:3] *= params.max_linear_step / err_p
    if err_r > params.max_angular_step:
        dx[3:] *= params.max_angular_step / err_r
    lam, value = damping_lambda(J, robot.is_revolute, params)
    if H is None:
        H = null_space(robot, q, params)
    dq = _direction(J, dx, lam, params.alpha, H)
    lo, hi = step_bounds(q, robot.limits, dt, dq_prev)
    saturated = 0
    if (dq < lo).any() or (dq > hi).any():
        dq, saturated = _saturate(J, dx, lam, params.alpha, H, dq, lo, hi)
    return q + dq, dq, lam, value, err_p, err_r, saturated, T, J
