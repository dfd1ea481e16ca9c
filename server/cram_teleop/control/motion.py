"""Pure motion helpers of the controller tick: a twist jog's goal pose, and the bound on the
end-effector speed that keeps the joint limits of `step_bounds`.

Functions of their arguments only (no controller state), so the tick stays replayable.
"""

from __future__ import annotations

import math

import numpy as np

from cram_teleop.core.inputs import TwistJog
from cram_teleop.core.limits import JointLimits, step_bounds
from cram_teleop.core.robot import Robot


def integrate_twist(
    T: np.ndarray, jog: TwistJog, dt: float, v_max: float, w_max: float
) -> np.ndarray:
    """The goal pose one period `dt` [s] along `jog` from `T` (4, 4).

    The twist is taken in the base frame, or in the tool frame of `T` when `jog.frame` is
    "tool", and bounded by the speed limits `v_max` [m/s] and `w_max` [rad/s]; the
    rotation is applied by Rodrigues' formula about the base-frame axis.
    """
    v = np.asarray(jog.linear, dtype=float)
    w = np.asarray(jog.angular, dtype=float)
    if jog.frame == "tool":
        v = T[:3, :3] @ v
        w = T[:3, :3] @ w
    nv, nw = float(np.linalg.norm(v)), float(np.linalg.norm(w))
    if nv > v_max:
        v = v * (v_max / nv)
    if nw > w_max:
        w = w * (w_max / nw)
    T_goal = T.copy()
    T_goal[:3, 3] += v * dt
    angle = float(np.linalg.norm(w)) * dt
    if angle > 0:
        axis = w / np.linalg.norm(w)
        K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        R = np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * (K @ K)
        T_goal[:3, :3] = R @ T[:3, :3]
    return T_goal


def limit_ee_speed(
    robot: Robot,
    limits: JointLimits,
    q: np.ndarray,
    dq_prev: np.ndarray,
    T: np.ndarray,
    J: np.ndarray,
    dq: np.ndarray,
    dt: float,
    bounds: tuple[np.ndarray, np.ndarray],
    speeds: tuple[float, float],
) -> np.ndarray:
    """Bound the end-effector speed while keeping the joint limits of `step_bounds`.

    Args:
        robot: the robot.
        limits: the (margin-shrunk) joint limits in force.
        q: the commanded configuration (n,) [m, rad]; `T` (4, 4) and `J` (6, n) at it.
        dq_prev: the previous step (n,).
        dq: the step to bound (n,).
        dt: the period [s].
        bounds: (lo, hi), the full box of the step (position, velocity, acceleration) (n,).
        speeds: (v_max, w_max), the end-effector speed limits [m/s], [rad/s].

    1. Scale dq on the linearisation J dq, then on the true displacement FK(q + dq) -
       FK(q), inside the full box (position, velocity, acceleration).
    2. If the acceleration box forbids that (it can force a joint to keep moving), brake
       every joint in proportion, as hard as the tightest joint's a_max allows: to first
       order this scales the previous, compliant, end-effector motion down.
    3. Last resort: the position and velocity box only (the speed limit outranks a_max).
    """
    lo, hi = bounds
    v_lim, w_lim = speeds[0] * dt, speeds[1] * dt
    v = J[:3] @ dq
    w = J[3:] @ dq
    nv, nw = math.sqrt(float(v @ v)), math.sqrt(float(w @ w))
    scale = min(1.0, v_lim / nv if nv > 0 else 1.0, w_lim / nw if nw > 0 else 1.0)

    def displacement(c):
        return float(np.linalg.norm(robot.fk(q + c)[:3, 3] - T[:3, 3]))

    cand = np.clip(dq * scale, lo, hi) if scale < 1.0 else dq
    if not cand.any():
        return cand
    for _ in range(3):
        moved = displacement(cand)
        if moved <= v_lim:
            return cand
        cand = np.clip(cand * (0.999 * v_lim / moved), lo, hi)
    adt2 = limits.a_max * dt * dt
    mag = np.abs(dq_prev)
    if np.any(mag > 0):
        brake = max(0.0, 1.0 - float(np.min(adt2[mag > 0] / mag[mag > 0])))
        cand = np.clip(brake * dq_prev, *step_bounds(q, limits, dt))
        if displacement(cand) <= v_lim:
            return cand
    lo, hi = step_bounds(q, limits, dt)
    cand = np.clip(dq * scale, lo, hi)
    for _ in range(3):
        moved = displacement(cand)
        if moved <= v_lim:
            break
        cand = np.clip(cand * (0.999 * v_lim / moved), lo, hi)
    return cand


__all__ = ["integrate_twist", "limit_ee_speed"]
