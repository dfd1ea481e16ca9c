"""The motion part of a controller tick: from the mode and the commanded state to the next
command (goal pose, IK step, end-effector speed limit, joint limits, the confined space).

Two implementations of one contract:

* `compiled_motion`, what the controller runs: two compiled calls (`core._tick`) around the
  space guard, which stays in Python;
* `reference_motion`, the same tick as it was written in NumPy and Pinocchio calls
  (`StepPlan.step`, `integrate_twist`, `limit_ee_speed`, `np.clip`): the oracle that the
  tests hold the compiled one to (1e-12 over recorded sessions and generated input
  sequences, `tests/control/test_tick_compiled.py`).

Both read the tick's state `s` (`TickState`) and update only its `polish`,
`damper_limited` and `collision_stop` flags; the controller commits the rest.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from cram_teleop.control.config import ControllerConfig
from cram_teleop.control.motion import integrate_twist, limit_ee_speed
from cram_teleop.control.space import SpaceGuard
from cram_teleop.control.status import Mode
from cram_teleop.control.tick_state import TickState
from cram_teleop.core import _tick
from cram_teleop.core.ik import DampingMeasure, StepPlan, null_space_objective
from cram_teleop.core.limits import JointLimits, step_bounds
from cram_teleop.core.robot import Robot
from cram_teleop.core.transforms import interpolate_pose, matrix_to_wxyz, pose_error

AT_LIMIT_EPS = _tick.AT_LIMIT_EPS  # [m or rad] closer than this to a limit counts as at it
_NOTHING = np.empty(0)
_NOTHING.setflags(write=False)
_NO_POSE = np.eye(4)  # the target argument of a motion that has none
_NO_POSE.setflags(write=False)
_MOTION_CODE = {
    Mode.HOLD: _tick.MOTION_HOLD,
    Mode.TARGET: _tick.MOTION_TARGET,
    Mode.TWIST_JOG: _tick.MOTION_TWIST,
    Mode.JOINT_JOG: _tick.MOTION_JOINT,
}


@dataclass(frozen=True)
class MotionPlan:
    """What a tick's motion needs from the configuration, built once per configuration.

    Attributes:
        robot: the controller's robot.
        config: the configuration in force.
        limits: its (margin-shrunk) joint limits.
        plan: the IK step of a tick; `plan_polish` the same without self-motion.
        approach: the fraction of the remaining error asked for per tick.
        dt: the period [s]; `speeds` (v_max [m/s], w_max [rad/s]) of the end effector.
        whim_ascent: the null space needs H(q) from NumPy (WHIM ascent with alpha != 0).
    """

    robot: Robot
    config: ControllerConfig
    limits: JointLimits
    plan: StepPlan
    plan_polish: StepPlan
    approach: float
    dt: float = field(init=False)
    speeds: tuple[float, float] = field(init=False)
    whim_ascent: bool = field(init=False)

    def __post_init__(self) -> None:
        cfg, plan = self.config, self.plan
        object.__setattr__(self, "dt", cfg.dt)
        object.__setattr__(self, "speeds", (cfg.ee_speed_max, cfg.ee_angular_speed_max))
        whim = plan._whim_ascent and plan.params.alpha != 0.0
        object.__setattr__(self, "whim_ascent", whim)


class Motion(NamedTuple):
    """A tick's motion: the pose and Jacobian at the commanded q, the next command, and what
    the step saw (`harmonic` None: not computed, the status computes it)."""

    T: np.ndarray  # (4, 4) at q
    J: np.ndarray  # (6, n) at q
    q_next: np.ndarray  # (n,) [m, rad]
    dq: np.ndarray  # (n,) q_next - q
    lam: float
    err_p: float  # [m], nan unless TARGET
    err_r: float  # [rad]
    harmonic: float | None
    at_limit: bool
    wxyz: np.ndarray  # (4,) T's orientation (w, x, y, z), w >= 0
    dq_abs_max: float  # max |dq| [m or rad]


class Held(NamedTuple):
    """A held arm's kinematics at the commanded q (`harmonic` None: not computed)."""

    T: np.ndarray  # (4, 4)
    J: np.ndarray  # (6, n)
    harmonic: float | None
    wxyz: np.ndarray  # (4,)


class _Rest(NamedTuple):
    """A HOLD tick's motion that was a fixed point: q_next has q's bits and dq dq_prev's, so
    the next tick, from (q_next, dq), computes this same motion again (`compiled_motion`)."""

    mp: MotionPlan
    stalled: bool
    polish: bool
    motion: Motion


def _same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    return a.tobytes() == b.tobytes()


def _space_step(mp: MotionPlan, s: TickState, space: SpaceGuard, q_next, dq, lo, hi, J):
    cfg = mp.config
    ctx = (mp.robot, mp.limits, s.q, q_next, dq, cfg.dt, (lo, hi), J, mp.speeds)
    jog = s.mode in (Mode.TWIST_JOG, Mode.JOINT_JOG)  # shortened, not projected
    q_next, dq, s.damper_limited, s.collision_stop = space.step(*ctx, cfg.space_distances, jog)
    return q_next, dq


def _at_limit(q_next: np.ndarray, limits: JointLimits) -> bool:
    return bool(
        np.any(q_next <= limits.q_min + AT_LIMIT_EPS)
        or np.any(q_next >= limits.q_max - AT_LIMIT_EPS)
    )


def compiled_motion(mp: MotionPlan, s: TickState, space: SpaceGuard | None) -> Motion:
    """The tick's motion in two compiled calls (`core._tick`), with the space guard's
    clearance null space and step between and after them.

    At rest it computes nothing: a HOLD tick without an environment is a function of q,
    dq_prev, the plan and the stalled and polish flags alone; when one gave q_next with q's
    bits and dq with dq_prev's (the arm at rest), its motion is kept (`TickState.rest`,
    its arrays read-only) and returned while the next ticks start from those very arrays
    (the same objects: nothing wrote them) with the same plan and flags, which is what
    computing it again would give, bit for bit (`tests/control/test_tick_rest.py`).
    """
    rest = s.rest
    if (
        rest is not None
        and space is None
        and s.mode is Mode.HOLD
        and rest.mp is mp
        and s.q is rest.motion.q_next
        and s.dq_prev is rest.motion.dq
        and s.stalled == rest.stalled
        and s.polish == rest.polish
    ):
        s.damper_limited = s.collision_stop = False
        return rest.motion
    s.rest = None
    q, dq_prev, dt, polish_in = s.q, s.dq_prev, mp.dt, s.polish
    n = q.shape[0]
    lim = mp.limits.packed
    T, J = np.empty((4, 4)), np.empty((6, n))
    dq, lo, hi = np.empty(n), np.empty(n), np.empty(n)
    motion = _MOTION_CODE[s.mode]
    T_target, twist, jog = _NO_POSE, _NOTHING, _NOTHING
    tool = False
    if motion == _tick.MOTION_TARGET:
        T_target = s.target.T_base_target
    elif motion == _tick.MOTION_TWIST:
        tw = s.twist[0]
        twist = np.array((*tw.linear, *tw.angular), dtype=float)
        tool = tw.frame == "tool"
    elif motion == _tick.MOTION_JOINT:
        jog = s.joint_jog[0].velocity
    H = _NOTHING
    stepped = motion == _tick.MOTION_TWIST or (motion == _tick.MOTION_TARGET and not s.stalled)
    if mp.whim_ascent and stepped:
        H = null_space_objective(mp.robot, q, None, mp.plan.params)
    args = mp.plan._kernel_args
    v_max, w_max = mp.speeds
    lam, _, harmonic, err_p, err_r, polish = _tick.motion_begin(
        motion,
        q,
        dq_prev,
        lim,
        args,
        mp.plan_polish._kernel_args,
        T_target,
        twist,
        tool,
        jog,
        H,
        dt,
        mp.approach,
        v_max,
        w_max,
        s.stalled,
        s.polish,
        T,
        J,
        dq,
        lo,
        hi,
    )
    s.polish = polish != 0.0
    if space is not None and stepped:  # the clearance self-motion (off by default)
        cfg = mp.config
        rate, d_ds = cfg.clearance_null_space_rate, cfg.space_distances[:2]
        dq = space.null_step(q, J, dq, dt, (lo, hi), rate, d_ds)
    q_next, dq_out, wxyz = np.empty(n), np.empty(n), np.empty(4)
    at_limit, dq_abs_max = _tick.motion_finish(
        q, dq_prev, T, J, dq, lim, dt, lo, hi, v_max, w_max, args, q_next, dq_out, wxyz
    )
    s.damper_limited = s.collision_stop = False
    if space is not None:
        q_space, dq_space = _space_step(mp, s, space, q_next, dq_out, lo, hi, J)
        if q_space is not q_next or dq_space is not dq_out:  # changed (else: the same arrays)
            q_next, dq_out = q_space, dq_space
            at_limit = _at_limit(q_next, mp.limits)
            dq_abs_max = float(np.max(np.abs(dq_out)))
    out = Motion(T, J, q_next, dq_out, lam, err_p, err_r, harmonic, at_limit, wxyz, dq_abs_max)
    if (
        motion == _tick.MOTION_HOLD
        and space is None
        and s.polish == polish_in  # the flag it returned is the one it was given
        and _same_bits(q_next, q)
        and _same_bits(dq_out, dq_prev)
    ):
        for a in (T, J, q_next, dq_out, wxyz):
            a.setflags(write=False)  # shared by the ticks at rest and their statuses
        s.rest = _Rest(mp, s.stalled, s.polish, out)
    return out


def compiled_hold(mp: MotionPlan, q: np.ndarray) -> Held:
    """A held arm's kinematics in one compiled call."""
    T, J, wxyz = np.empty((4, 4)), np.empty((6, q.shape[0])), np.empty(4)
    harmonic = _tick.hold_kinematics(q, mp.plan._kernel_args, T, J, wxyz)
    return Held(T, J, harmonic, wxyz)


def reference_hold(mp: MotionPlan, q: np.ndarray) -> Held:
    """A held arm's kinematics through Pinocchio: the oracle of `compiled_hold`."""
    T, J = mp.robot.kinematics(q)
    return Held(T, J, None, matrix_to_wxyz(T[:3, :3]))


def reference_motion(mp: MotionPlan, s: TickState, space: SpaceGuard | None) -> Motion:
    """The tick's motion in NumPy and Pinocchio calls: the oracle of `compiled_motion`."""
    cfg, robot = mp.config, mp.robot
    dt = cfg.dt
    plan = mp.plan
    lam = 0.0
    err_p = err_r = math.nan
    harmonic = None
    lo, hi = step_bounds(s.q, mp.limits, dt, s.dq_prev)
    if s.mode is Mode.JOINT_JOG:
        T, J = robot.kinematics(s.q)
        dq = np.clip(s.joint_jog[0].velocity * dt, lo, hi)  # within a_max of dq_prev
    else:
        T_goal = None
        if s.mode is Mode.TWIST_JOG:
            T_cur = robot.fk(s.q)
            T_goal = integrate_twist(
                T_cur, s.twist[0], dt, cfg.ee_speed_max, cfg.ee_angular_speed_max
            )
        elif s.mode is Mode.TARGET:
            T_cur = robot.fk(s.q)
            e = pose_error(s.target.T_base_target, T_cur)
            err_p, err_r = float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:]))
            if not s.stalled:  # stalled: given up, brake to rest and stay there
                # Ask for a fixed fraction of the remaining error per tick (the IK step
                # clamps it to the speed limit further out): the commanded speed then falls
                # in proportion to the distance left, at a rate every joint's a_max / v_max
                # allows, so the approach stops at the target instead of overshooting it.
                g = mp.approach
                T_goal = interpolate_pose(T_cur, s.target.T_base_target, g)
                # Self-motion stops for the final approach (where the step is below the
                # speed limit): what it leaks into the task each tick would otherwise hold
                # the error at leak / g, and the arm must come to rest to settle.
                p = plan.params
                if g * err_p <= p.max_linear_step and g * err_r <= p.max_angular_step:
                    s.polish = True
                if s.polish:
                    plan = mp.plan_polish
        if T_goal is None:
            T, J = robot.kinematics(s.q)
            dq = np.clip(np.zeros_like(s.q), lo, hi)  # decelerate within a_max
        else:
            r = plan.step(s.q, T_goal, dt=dt, dq_prev=s.dq_prev, bounds=(lo, hi))
            T, J, dq, lam = r.T_base_ee, r.J_base, r.dq, r.lam
            if space is not None:  # the clearance self-motion (off by default)
                rate, d_ds = cfg.clearance_null_space_rate, cfg.space_distances[:2]
                dq = space.null_step(s.q, J, dq, dt, (lo, hi), rate, d_ds)
            if cfg.ik.damping is DampingMeasure.HARMONIC:
                harmonic = r.measure
    dq = limit_ee_speed(robot, mp.limits, s.q, s.dq_prev, T, J, dq, dt, (lo, hi), mp.speeds)
    q_next = np.clip(s.q + dq, mp.limits.q_min, mp.limits.q_max)
    dq = q_next - s.q
    s.damper_limited = s.collision_stop = False
    if space is not None:
        q_next, dq = _space_step(mp, s, space, q_next, dq, lo, hi, J)
    at_limit = _at_limit(q_next, mp.limits)
    wxyz, largest = matrix_to_wxyz(T[:3, :3]), float(np.max(np.abs(dq)))
    return Motion(T, J, q_next, dq, lam, err_p, err_r, harmonic, at_limit, wxyz, largest)


__all__ = [
    "Held",
    "Motion",
    "MotionPlan",
    "compiled_hold",
    "compiled_motion",
    "reference_hold",
    "reference_motion",
]
