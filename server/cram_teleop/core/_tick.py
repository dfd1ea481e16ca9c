"""The controller tick's motion, compiled (numba, nopython): from the mode and the commanded
state to the next command, in two calls around the (Python) space guard.

`motion_begin` chooses the goal of the tick and takes the step:

* TARGET: the approach pose, a fixed fraction of the way from the current pose to the target
  (`transforms.interpolate_pose`), and the IK step toward it (`_kernels.ik_step`), or, once the
  target was given up, braking to rest;
* TWIST: the pose one period along the twist (`motion.integrate_twist`) and the IK step;
* JOINT: the jog's joint velocity times dt, clipped to the step box;
* HOLD: braking to rest within the step box;

`motion_finish` bounds the end-effector speed (`motion.limit_ee_speed`), clips to the joint
limits, and says whether a joint sits at its limit. `hold_kinematics` is the pose and
Jacobian of a held (stopped) arm, `state_in_bounds` the drive state's check.

The Python tick that composes `StepPlan.step`, `integrate_twist`, `limit_ee_speed` and
`np.clip` is the reference these kernels follow (`control.reference_tick`); the tests compare
the two tick by tick. Nothing here validates its input; the controller does, at the boundary.
Arrays are float64, lengths in m, angles in rad, times in s.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numba import types as nt

from cram_teleop.core._kernels import (
    _IK_STEP_ARGS,
    _JIT,
    CODE,
    DAMP_HARMONIC,
    FLOAT,
    ROW,
    _ro,
    _rw,
    block_measure,
    chain_kinematics,
    ik_step_at,
    pose_error,
    rotation_log,
    step_bounds,
)

# motion codes (control.status.Mode, as the controller chose it this tick)
MOTION_HOLD, MOTION_TARGET, MOTION_TWIST, MOTION_JOINT = range(4)
AT_LIMIT_EPS = 1e-6  # [m or rad] closer than this to a limit counts as at it (as the controller)

_PLAN = _IK_STEP_ARGS[2]  # a StepArgs as a plain tuple


@njit(**_JIT)
def _exp3(w, R):
    """R (3, 3) = exp([w]x): Rodrigues' formula; the Taylor series below 1e-4 rad."""
    theta2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
    theta = math.sqrt(theta2)
    if theta < 1e-4:
        a = 1.0 - theta2 / 6.0
        b = 0.5 - theta2 / 24.0
    else:
        a = math.sin(theta) / theta
        b = (1.0 - math.cos(theta)) / theta2
    x, y, z = w[0], w[1], w[2]
    R[0, 0] = 1.0 - b * (y * y + z * z)
    R[1, 1] = 1.0 - b * (x * x + z * z)
    R[2, 2] = 1.0 - b * (x * x + y * y)
    R[0, 1] = -a * z + b * x * y
    R[1, 0] = a * z + b * x * y
    R[0, 2] = a * y + b * x * z
    R[2, 0] = -a * y + b * x * z
    R[1, 2] = -a * x + b * y * z
    R[2, 1] = a * x + b * y * z


@njit(**_JIT)
def _rotate_onto(R, T_from, T_goal):
    """T_goal[:3, :3] = R @ T_from[:3, :3]."""
    for r in range(3):
        for c in range(3):
            T_goal[r, c] = R[r, 0] * T_from[0, c] + R[r, 1] * T_from[1, c] + R[r, 2] * T_from[2, c]


@njit(**_JIT)
def _interpolate(T_from, T_to, g, T_goal):
    """The pose a fraction g of the way from T_from to T_to (transforms.interpolate_pose)."""
    for r in range(4):
        for c in range(4):
            T_goal[r, c] = 1.0 if r == c else 0.0
    for r in range(3):
        T_goal[r, 3] = T_from[r, 3] + g * (T_to[r, 3] - T_from[r, 3])
    Rd = np.empty((3, 3))
    for r in range(3):
        for c in range(3):
            Rd[r, c] = (
                T_to[r, 0] * T_from[c, 0] + T_to[r, 1] * T_from[c, 1] + T_to[r, 2] * T_from[c, 2]
            )
    w = np.empty(3)
    rotation_log(Rd, w)
    for r in range(3):
        w[r] *= g
    R = np.empty((3, 3))
    _exp3(w, R)
    _rotate_onto(R, T_from, T_goal)


@njit(**_JIT)
def _along_twist(T, twist, tool, dt, v_max, w_max, T_goal):
    """The pose one period dt along twist (6,) = (v, w) [m/s, rad/s], in the base frame or
    in T's tool frame, each part capped at its speed limit (motion.integrate_twist)."""
    v = np.empty(3)
    w = np.empty(3)
    for r in range(3):
        if tool:
            v[r] = T[r, 0] * twist[0] + T[r, 1] * twist[1] + T[r, 2] * twist[2]
            w[r] = T[r, 0] * twist[3] + T[r, 1] * twist[4] + T[r, 2] * twist[5]
        else:
            v[r] = twist[r]
            w[r] = twist[3 + r]
    nv = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    nw = math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    if nv > v_max:
        for r in range(3):
            v[r] *= v_max / nv
    if nw > w_max:
        for r in range(3):
            w[r] *= w_max / nw
    T_goal[:, :] = T
    for r in range(3):
        T_goal[r, 3] += v[r] * dt
    nw = math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    angle = nw * dt
    if angle > 0.0:
        ax, ay, az = w[0] / nw, w[1] / nw, w[2] / nw
        s, c1 = math.sin(angle), 1.0 - math.cos(angle)
        # R = I + sin K + (1 - cos) K^2, K = [axis]x, K^2 = a a^T - I
        R = np.empty((3, 3))
        R[0, 0] = 1.0 + c1 * (ax * ax - 1.0)
        R[1, 1] = 1.0 + c1 * (ay * ay - 1.0)
        R[2, 2] = 1.0 + c1 * (az * az - 1.0)
        R[0, 1] = -s * az + c1 * ax * ay
        R[1, 0] = s * az + c1 * ax * ay
        R[0, 2] = s * ay + c1 * ax * az
        R[2, 0] = -s * ay + c1 * ax * az
        R[1, 2] = -s * ax + c1 * ay * az
        R[2, 1] = s * ax + c1 * ay * az
        _rotate_onto(R, T, T_goal)


@njit(**_JIT)
def _kinematics(q, plan, T, J):
    placements, axes, revolute = plan[0], plan[1], plan[2]
    n = q.shape[0]
    chain_kinematics(q, placements[:n], axes, revolute, plan[5][CODE.ee_joint], placements[n], T, J)


@njit(**_JIT)
def _harmonic(J, plan):
    iparams = plan[5]
    return block_measure(J, iparams[CODE.row0], iparams[CODE.row1], plan[6], DAMP_HARMONIC, plan[7])


_BEGIN_ARGS = (
    nt.int64,  # motion: a MOTION_* code
    _ro(1),  # q (n,): the commanded configuration
    _ro(1),  # dq_prev (n,): the previous step
    _ro(2),  # lim (6, n): the joint limits in force (JointLimits.packed)
    _PLAN,  # plan: the tick's step
    _PLAN,  # plan_polish: the step without self-motion (the final approach)
    _ro(2),  # T_target (4, 4): TARGET's target pose
    _ro(1),  # twist (6,): TWIST's (v, w) [m/s, rad/s]
    nt.boolean,  # tool: the twist is in the tool frame
    _ro(1),  # jog (n,): JOINT's joint velocity [m/s, rad/s]
    _ro(1),  # H_given (n,): the null-space gradient for NULL_GIVEN, else empty
    nt.float64,  # dt [s]
    nt.float64,  # approach: the fraction of the remaining error asked for per tick
    nt.float64,  # v_ee_max [m/s]
    nt.float64,  # w_ee_max [rad/s]
    nt.boolean,  # stalled: the target was given up (brake to rest)
    nt.boolean,  # polish: the final approach has begun (no self-motion)
    *(_rw(2), _rw(2), _rw(1), _rw(1), _rw(1)),  # out: T (4, 4), J (6, n), dq, lo, hi (n,)
)


@njit(nt.UniTuple(nt.float64, 6)(*_BEGIN_ARGS), **_JIT)
def motion_begin(
    motion, q, dq_prev, lim, plan, plan_polish, T_target, twist, tool, jog, H_given,
    dt, approach, v_ee_max, w_ee_max, stalled, polish, T, J, dq, lo, hi,
):  # fmt: skip
    """The tick's step before the speed limit. Writes T, J (at q), dq and the step box.

    Returns (lam, damping measure value or nan, harmonic isotropy of J's block, position
    error [m], rotation error [rad] (nan unless TARGET), polish (1.0 or 0.0)).
    """
    n = q.shape[0]
    nan = math.nan
    step_bounds(q, lim, dt, dq_prev, True, lo, hi)
    err_p = err_r = nan
    T_goal = np.empty((4, 4))
    goal = False
    use = plan
    if motion == MOTION_TWIST:
        _kinematics(q, plan, T, J)
        _along_twist(T, twist, tool, dt, v_ee_max, w_ee_max, T_goal)
        goal = True
    elif motion == MOTION_TARGET:
        _kinematics(q, plan, T, J)
        e = np.empty(6)
        pose_error(T_target, T, e)
        err_p = math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
        err_r = math.sqrt(e[3] * e[3] + e[4] * e[4] + e[5] * e[5])
        if not stalled:
            _interpolate(T, T_target, approach, T_goal)
            fparams = plan[4]
            if (
                approach * err_p <= fparams[FLOAT.max_linear_step]
                and approach * err_r <= fparams[FLOAT.max_angular_step]
            ):
                polish = True
            if polish:
                use = plan_polish
            goal = True
    if goal:
        q_next = np.empty(n)
        lam, value, _, _, _ = ik_step_at(
            q, T_goal, use, H_given, dt, dq_prev, lo, hi, q_next, dq, T, J
        )
        harmonic = value if use[5][CODE.damping] == DAMP_HARMONIC else _harmonic(J, plan)
        return lam, value, harmonic, err_p, err_r, 1.0 if polish else 0.0
    if motion != MOTION_TARGET:
        _kinematics(q, plan, T, J)
    for j in range(n):
        v = jog[j] * dt if motion == MOTION_JOINT else 0.0
        dq[j] = min(max(v, lo[j]), hi[j])
    return 0.0, nan, _harmonic(J, plan), err_p, err_r, 1.0 if polish else 0.0


@njit(**_JIT)
def _displacement(q, c, plan, T):
    """|FK(q + c).p - T.p| [m]."""
    n = q.shape[0]
    qc = np.empty(n)
    for j in range(n):
        qc[j] = q[j] + c[j]
    T2 = np.empty((4, 4))
    J2 = np.empty((6, n))
    _kinematics(qc, plan, T2, J2)
    dx, dy, dz = T2[0, 3] - T[0, 3], T2[1, 3] - T[1, 3], T2[2, 3] - T[2, 3]
    return math.sqrt(dx * dx + dy * dy + dz * dz)


@njit(**_JIT)
def _scaled_clip(x, f, lo, hi, out):
    for j in range(x.shape[0]):
        out[j] = min(max(x[j] * f, lo[j]), hi[j])


@njit(**_JIT)
def _shrink_to(q, cand, plan, T, v_lim, lo, hi, rounds):
    """Scale cand down on the true displacement until it is within v_lim (at most `rounds`
    tries). Returns whether it is."""
    for _ in range(rounds):
        moved = _displacement(q, cand, plan, T)
        if moved <= v_lim:
            return True
        _scaled_clip(cand, 0.999 * v_lim / moved, lo, hi, cand)
    return False


@njit(**_JIT)
def _limit_ee_speed(q, dq_prev, T, J, dq, lim, dt, lo, hi, v_max, w_max, plan, out):
    """motion.limit_ee_speed, written to out (n,)."""
    n = q.shape[0]
    v_lim, w_lim = v_max * dt, w_max * dt
    nv2 = nw2 = 0.0
    for r in range(3):
        v = w = 0.0
        for j in range(n):
            v += J[r, j] * dq[j]
            w += J[3 + r, j] * dq[j]
        nv2 += v * v
        nw2 += w * w
    nv, nw = math.sqrt(nv2), math.sqrt(nw2)
    scale = min(1.0, v_lim / nv if nv > 0 else 1.0, w_lim / nw if nw > 0 else 1.0)
    if scale < 1.0:
        _scaled_clip(dq, scale, lo, hi, out)
    else:
        out[:] = dq
    moving = False
    for j in range(n):
        if out[j] != 0.0:
            moving = True
    if not moving:
        return
    if _shrink_to(q, out, plan, T, v_lim, lo, hi, 3):
        return
    box_lo = np.empty(n)
    box_hi = np.empty(n)
    step_bounds(q, lim, dt, dq_prev, False, box_lo, box_hi)
    brake = math.inf
    for j in range(n):
        mag = abs(dq_prev[j])
        if mag > 0:
            brake = min(brake, lim[ROW.a_max, j] * dt * dt / mag)
    if brake < math.inf:
        _scaled_clip(dq_prev, max(0.0, 1.0 - brake), box_lo, box_hi, out)
        if _displacement(q, out, plan, T) <= v_lim:
            return
    _scaled_clip(dq, scale, box_lo, box_hi, out)
    _shrink_to(q, out, plan, T, v_lim, box_lo, box_hi, 3)


@njit(**_JIT)
def _matrix_to_wxyz(T, out):
    """Unit quaternion (w, x, y, z), w >= 0, of T[:3, :3] (transforms.matrix_to_wxyz)."""
    r00, r01, r02 = T[0, 0], T[0, 1], T[0, 2]
    r10, r11, r12 = T[1, 0], T[1, 1], T[1, 2]
    r20, r21, r22 = T[2, 0], T[2, 1], T[2, 2]
    trace = r00 + r11 + r22
    if trace >= max(r00, r11, r22):
        s = 2.0 * math.sqrt(max(0.0, 1.0 + trace))
        out[0], out[1], out[2], out[3] = 0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s
    elif r00 >= r11 and r00 >= r22:
        s = 2.0 * math.sqrt(max(0.0, 1.0 + r00 - r11 - r22))
        out[0], out[1], out[2], out[3] = (r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s
    elif r11 >= r22:
        s = 2.0 * math.sqrt(max(0.0, 1.0 + r11 - r00 - r22))
        out[0], out[1], out[2], out[3] = (r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s
    else:
        s = 2.0 * math.sqrt(max(0.0, 1.0 + r22 - r00 - r11))
        out[0], out[1], out[2], out[3] = (r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s
    norm = math.sqrt(out[0] * out[0] + out[1] * out[1] + out[2] * out[2] + out[3] * out[3])
    sign = -1.0 if out[0] / norm < 0 else 1.0
    for k in range(4):
        out[k] = sign * out[k] / norm


_FINISH_ARGS = (
    _ro(1),  # q (n,)
    _ro(1),  # dq_prev (n,)
    _ro(2),  # T (4, 4) at q
    _ro(2),  # J (6, n) at q
    _ro(1),  # dq (n,): the step to bound
    _ro(2),  # lim (6, n)
    nt.float64,  # dt [s]
    _ro(1),  # lo (n,): the step box
    _ro(1),  # hi (n,)
    nt.float64,  # v_ee_max [m/s]
    nt.float64,  # w_ee_max [rad/s]
    _PLAN,  # plan (its kinematics)
    *(_rw(1), _rw(1), _rw(1)),  # out: q_next, dq_out (n,), wxyz (4,) of T
)


@njit(nt.Tuple((nt.boolean, nt.float64))(*_FINISH_ARGS), **_JIT)
def motion_finish(
    q, dq_prev, T, J, dq, lim, dt, lo, hi, v_ee_max, w_ee_max, plan, q_next, dq_out, wxyz
):
    """The speed limit, then the joint limits: writes q_next, dq_out = q_next - q and the
    quaternion of T. Returns (whether a joint sits at its limit (within AT_LIMIT_EPS),
    max |dq_out|)."""
    n = q.shape[0]
    _matrix_to_wxyz(T, wxyz)
    _limit_ee_speed(q, dq_prev, T, J, dq, lim, dt, lo, hi, v_ee_max, w_ee_max, plan, dq_out)
    at_limit = False
    largest = 0.0
    for j in range(n):
        x = min(max(q[j] + dq_out[j], lim[ROW.q_min, j]), lim[ROW.q_max, j])
        q_next[j] = x
        dq_out[j] = x - q[j]
        largest = max(largest, abs(dq_out[j]))
        if x <= lim[ROW.q_min, j] + AT_LIMIT_EPS or x >= lim[ROW.q_max, j] - AT_LIMIT_EPS:
            at_limit = True
    return at_limit, largest


@njit((_ro(1), _ro(1), _ro(1)), **_JIT)
def state_in_bounds(position, lo, hi):
    """Whether every value of `position` (n,) is finite and within [lo, hi] (n,)."""
    for j in range(position.shape[0]):
        p = position[j]
        if not (lo[j] <= p <= hi[j]):  # also false for nan
            return False
    return True


_HOLD_ARGS = (_ro(1), _PLAN, *(_rw(2), _rw(2), _rw(1)))


@njit(nt.float64(*_HOLD_ARGS), **_JIT)
def hold_kinematics(q, plan, T, J, wxyz):
    """T (4, 4), J (6, n) and T's quaternion at q; returns the harmonic isotropy of J's block."""
    _kinematics(q, plan, T, J)
    _matrix_to_wxyz(T, wxyz)
    return _harmonic(J, plan)
