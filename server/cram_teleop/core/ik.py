"""Iterative IK: damped Jacobian pseudoinverse with variable damping and null-space motion.

One step (eq. 21 of the CRAM paper, with eq. 8 for J+ and eq. 20 for lambda):

    dq = J+ dx + alpha (J+ J - I) H(q),     J+ = J^T (J J^T + lambda I)^-1

computed with a single 6 x 6 solve as dq = J^T y - alpha H, y = (J J^T + lambda I)^-1 (dx + alpha J H).
dx is the full 6-D pose error (position difference and the rotation vector of the orientation
error, both in the base frame), clamped per step. The result always stays in the box of
:func:`cram_teleop.core.limits.step_bounds`: joints that would leave it are fixed at its edge and
the remaining joints re-solve for the rest of dx, so saturation does not stop convergence.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from enum import Enum
from typing import NamedTuple

import numpy as np
from scipy.linalg import lapack

from cram_teleop.core import measures
from cram_teleop.core.limits import JointLimits, step_bounds
from cram_teleop.core.robot import Robot
from cram_teleop.core.transforms import pose_error
from cram_teleop.errors import InvalidInput

__all__ = [
    "DampingMeasure",
    "IKParams",
    "NullSpace",
    "SolveResult",
    "StepResult",
    "damping_lambda",
    "ik_step",
    "null_space_objective",
    "solve",
]


class DampingMeasure(str, Enum):
    """What drives the damping factor lambda (eq. 9 / 20)."""

    HARMONIC = "harmonic_isotropy"  # Delta_H, eq. (17): the paper's choice
    WHIM = "whim"  # Delta_W, eq. (18)
    LCI = "lci"  # eq. (11)
    ISOTROPY = "isotropy"  # Delta, eq. (12)
    CONSTANT = "constant"  # lambda = constant_lambda always
    NONE = "none"  # undamped pseudoinverse, eq. (7)


class NullSpace(str, Enum):
    """The optimisation vector H(q) of eq. (21)."""

    PAPER = "paper"  # eqs. (23)-(24): only the joint farthest from centre, with a dead zone
    SMOOTH = "smooth"  # every joint beyond the dead zone, proportionally
    WHIM_ASCENT = "whim_ascent"  # H = -grad Delta_W: climb the WHIM (beyond the paper)
    NONE = "none"


_IDENTITY3 = np.eye(3)
_IDENTITY3.setflags(write=False)


@dataclass(frozen=True)
class IKParams:
    """Parameters of the IK step. Validated on construction.

    Attributes:
        lambda_max: maximum damping factor [m^2] (eq. 20).
        threshold: H_0, the measure value below which damping starts (eq. 20), in (0, 1].
        damping: the measure that drives lambda.
        constant_lambda: lambda used with `DampingMeasure.CONSTANT`.
        alpha: null-space gain (eq. 21), >= 0.
        null_space: the form of H(q).
        dead_zone: no self motion while every scaled |q| is at or below this [rad] (eq. 23).
        W: task weight matrix (3, 3) of Delta_W (eq. 18); symmetric PSD.
        rows: which rows of J the measure sees.
        cols: which columns of J the measure sees.
        max_linear_step: clamp of the position part of dx per step [m].
        max_angular_step: clamp of the orientation part of dx per step [rad].
    """

    lambda_max: float = 0.02
    threshold: float = 0.1
    damping: DampingMeasure = DampingMeasure.HARMONIC
    constant_lambda: float = 0.01
    alpha: float = 0.1
    null_space: NullSpace = NullSpace.PAPER
    dead_zone: float = math.pi / 4
    W: np.ndarray = field(default_factory=lambda: _IDENTITY3)
    rows: measures.Rows = "translational"
    cols: measures.Cols = "revolute"
    max_linear_step: float = 0.05
    max_angular_step: float = 0.3

    def __post_init__(self) -> None:
        for name in ("lambda_max", "threshold", "constant_lambda", "alpha", "dead_zone",
                     "max_linear_step", "max_angular_step"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise InvalidInput(f"IKParams.{name} must be a finite number, got {v!r}")
            if v < 0:
                raise InvalidInput(f"IKParams.{name} must be >= 0, got {v}")
        if not 0 < self.threshold <= 1:
            raise InvalidInput(f"IKParams.threshold (H_0) must be in (0, 1], got {self.threshold}")
        if self.max_linear_step == 0 or self.max_angular_step == 0:
            raise InvalidInput("IKParams step clamps must be > 0")
        object.__setattr__(self, "damping", DampingMeasure(self.damping))
        object.__setattr__(self, "null_space", NullSpace(self.null_space))
        m = {"translational": 3, "rotational": 3, "all": 6}.get(self.rows)
        if m is None:
            raise InvalidInput(f"IKParams.rows must be translational, rotational or all, got {self.rows!r}")
        try:
            W = measures.validate_weight(self.W, m)
        except ValueError as exc:
            raise InvalidInput(f"IKParams.W: {exc}") from exc
        object.__setattr__(self, "W", W)

    def with_changes(self, **changes) -> IKParams:
        """A validated copy with some fields replaced."""
        return replace(self, **changes)


class StepResult(NamedTuple):
    """Outcome of one IK step.

    Attributes:
        q: the next joint vector (n,), inside the step box.
        dq: the increment applied (n,).
        lam: the damping factor used [m^2].
        measure: value of the damping measure at the current q (nan for CONSTANT/NONE).
        error_position: |position error| at the current q [m].
        error_rotation: |orientation error| at the current q [rad].
        saturated: number of joints held at the edge of the step box.
        T_base_ee: current end-effector pose (4, 4) (before the step).
        J_base: current base-aligned Jacobian (6, n) (before the step).
    """

    q: np.ndarray
    dq: np.ndarray
    lam: float
    measure: float
    error_position: float
    error_rotation: float
    saturated: int
    T_base_ee: np.ndarray
    J_base: np.ndarray


def damping_lambda(J_base: np.ndarray, is_revolute: np.ndarray, params: IKParams) -> tuple[float, float]:
    """(lambda, measure value) for the damping choice in `params` (eq. 9 / 20)."""
    kind = params.damping
    if kind is DampingMeasure.NONE:
        return 0.0, math.nan
    if kind is DampingMeasure.CONSTANT:
        return params.constant_lambda, math.nan
    block = measures.jacobian_block(J_base, is_revolute, params.rows, params.cols)
    if kind is DampingMeasure.HARMONIC:
        value = measures.harmonic_isotropy(block)
    elif kind is DampingMeasure.WHIM:
        value = measures.whim(block, params.W)
    elif kind is DampingMeasure.LCI:
        value = measures.lci(block)
    else:
        value = measures.isotropy(block)
    value = float(value)
    return float(measures.damping_factor(value, params.lambda_max, params.threshold)), value


def null_space_objective(
    robot: Robot, q: np.ndarray, J_base: np.ndarray, params: IKParams
) -> np.ndarray | None:
    """H(q) of eq. (21), or None when it is zero.

    Joint values are first scaled to s = (q - q_centre) / half_range * pi/2, which is q itself
    for CRAM's +-90 deg revolute joints and eq. (24) for its prismatic base joint.
    """
    mode = params.null_space
    if mode is NullSpace.NONE or params.alpha == 0.0:
        return None
    if mode is NullSpace.WHIM_ASCENT:
        block_cols = _block_columns(robot.is_revolute, params.cols)
        block_rows = _block_rows(params.rows)
        dJ = robot.jacobian_derivative(q, J_base)
        block = J_base[block_rows][:, block_cols]
        dblock = dJ[:, block_rows][:, :, block_cols]
        grad = measures.whim_gradient(block, params.W, dblock)
        return -np.asarray(grad, dtype=float)
    lim = robot.limits
    s = (q - lim.q_centre) * (math.pi / (lim.q_max - lim.q_min))
    if mode is NullSpace.PAPER:
        j = int(np.argmax(np.abs(s)))
        if abs(s[j]) <= params.dead_zone:
            return None
        H = np.zeros_like(q)
        H[j] = s[j]  # sgn(s_j) max|s|, eq. (23)
        return H
    excess = np.abs(s) - params.dead_zone
    if not np.any(excess > 0):
        return None
    return np.sign(s) * np.maximum(excess, 0.0)


def _block_rows(rows: str) -> slice:
    return {"translational": slice(0, 3), "rotational": slice(3, 6), "all": slice(0, 6)}[rows]


def _block_columns(is_revolute: np.ndarray, cols: str) -> np.ndarray:
    if cols == "revolute":
        return np.flatnonzero(is_revolute)
    if cols == "prismatic":
        return np.flatnonzero(~is_revolute)
    return np.arange(is_revolute.shape[0])


def _clamp_task_error(dx: np.ndarray, params: IKParams) -> np.ndarray:
    lin = math.sqrt(dx[0] * dx[0] + dx[1] * dx[1] + dx[2] * dx[2])
    ang = math.sqrt(dx[3] * dx[3] + dx[4] * dx[4] + dx[5] * dx[5])
    if lin <= params.max_linear_step and ang <= params.max_angular_step:
        return dx
    dx = dx.copy()
    if lin > params.max_linear_step:
        dx[:3] *= params.max_linear_step / lin
    if ang > params.max_angular_step:
        dx[3:] *= params.max_angular_step / ang
    return dx


def _damped_solve(J: np.ndarray, rhs: np.ndarray, lam: float) -> np.ndarray:
    """y = (J J^T + lam I)^-1 rhs; least squares when the system is singular."""
    A = J @ J.T
    if lam > 0.0:
        A.flat[:: A.shape[0] + 1] += lam
    _, y, info = lapack.dposv(A, rhs)
    if info != 0:  # singular or not positive definite (undamped at a singularity)
        y = np.linalg.lstsq(A, rhs, rcond=None)[0]
    return y


def _direction(J: np.ndarray, dx: np.ndarray, lam: float, alpha: float, H: np.ndarray | None):
    """dq = J+ dx + alpha (J+ J - I) H with one solve."""
    if H is None:
        return J.T @ _damped_solve(J, dx, lam)
    return J.T @ _damped_solve(J, dx + alpha * (J @ H), lam) - alpha * H


def ik_step(
    robot: Robot,
    q: np.ndarray,
    T_base_target: np.ndarray,
    params: IKParams,
    *,
    dt: float | None = None,
    dq_prev: np.ndarray | None = None,
    limits: JointLimits | None = None,
) -> StepResult:
    """One damped-least-squares IK step toward a target pose (eq. 21).

    Args:
        robot: the robot (its Data workspace is used).
        q: current joint vector (n,) [m, rad]; trusted.
        T_base_target: target pose (4, 4) of the end effector in the base frame; trusted.
        params: step parameters.
        dt: tick period [s]: adds the velocity, acceleration and braking constraints.
        dq_prev: the previous increment (n,), for the acceleration constraint.
        limits: limits to respect (default `robot.limits`; pass shrunk ones for a margin).

    Returns:
        The next configuration and what the step saw.
    """
    limits = robot.limits if limits is None else limits
    T, J = robot.kinematics(q)
    e = pose_error(T_base_target, T)
    err_p = math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
    err_r = math.sqrt(e[3] * e[3] + e[4] * e[4] + e[5] * e[5])
    dx = _clamp_task_error(e, params)
    lam, value = damping_lambda(J, robot.is_revolute, params)
    H = null_space_objective(robot, q, J, params)
    dq = _direction(J, dx, lam, params.alpha, H)

    lo, hi = step_bounds(q, limits, dt, dq_prev)
    saturated = 0
    out = (dq < lo) | (dq > hi)
    if out.any():
        dq, saturated = _saturate(J, dx, lam, params.alpha, H, dq, lo, hi, out)
    return StepResult(q + dq, dq, lam, value, err_p, err_r, saturated, T, J)


def _saturate(J, dx, lam, alpha, H, dq, lo, hi, out):
    """Fix joints that leave [lo, hi] at its edge and re-solve dx with the others."""
    free = np.ones(dq.shape[0], dtype=bool)
    fixed = np.zeros_like(dq)
    while out.any():
        fixed = np.where(out, np.clip(dq, lo, hi), fixed)
        free &= ~out
        if not free.any():
            break
        Jf = J[:, free]
        rest = dx - J[:, ~free] @ fixed[~free]
        sub = _direction(Jf, rest, lam, alpha, None if H is None else H[free])
        dq = fixed.copy()
        dq[free] = sub
        out = free & ((dq < lo) | (dq > hi))
    dq = np.where(free, np.clip(dq, lo, hi), fixed)
    return dq, int((~free).sum())


class SolveResult(NamedTuple):
    """Outcome of :func:`solve`.

    Attributes:
        success: both errors within tolerance and q within the limits.
        q: final joint vector (n,).
        iterations: total steps taken (over all seeds).
        error_position: final position error [m].
        error_rotation: final orientation error [rad].
        restarts: how many times the iteration restarted from a new seed.
        lambdas: lambda at every step of the final run.
        harmonic_isotropy: Delta_H at every step of the final run.
    """

    success: bool
    q: np.ndarray
    iterations: int
    error_position: float
    error_rotation: float
    restarts: int
    lambdas: np.ndarray
    harmonic_isotropy: np.ndarray


def solve(
    robot: Robot,
    q0: np.ndarray,
    T_base_target: np.ndarray,
    params: IKParams | None = None,
    *,
    tol_position: float = 1e-4,
    tol_rotation: float = math.radians(0.1),
    max_iterations: int = 200,
    max_restarts: int = 3,
    stall_window: int = 20,
    rng: np.random.Generator | None = None,
) -> SolveResult:
    """Iterate :func:`ik_step` (within the position limits) until the target is reached.

    When an iteration stalls (error not halved over `stall_window` steps) or runs out of
    iterations, it restarts from a random configuration within the limits, up to
    `max_restarts` times, and reports the restarts.

    Args:
        robot: the robot.
        q0: start configuration (n,); validated.
        T_base_target: target pose (4, 4) in the base frame; validated.
        params: step parameters (defaults: the paper's Delta_H damping, eq. 23 null space).
        tol_position: success tolerance on the position error [m].
        tol_rotation: success tolerance on the orientation error [rad].
        max_iterations: steps allowed per seed.
        max_restarts: extra seeds allowed.
        stall_window: steps over which the error must halve.
        rng: random generator for the restart seeds (seeded 0 when None: deterministic).
    """
    params = IKParams() if params is None else params
    q = np.clip(robot.check_q(q0, "q0"), robot.limits.q_min, robot.limits.q_max)
    T_base_target = np.asarray(T_base_target, dtype=float)
    if T_base_target.shape != (4, 4) or not np.all(np.isfinite(T_base_target)):
        raise InvalidInput("T_base_target: expected a finite (4, 4) homogeneous transform")
    rng = np.random.default_rng(0) if rng is None else rng
    total = 0
    restarts = 0
    best = None
    while True:
        lams, hs, errs = [], [], []
        success = False
        for _ in range(max_iterations):
            r = ik_step(robot, q, T_base_target, params)
            total += 1
            lams.append(r.lam)
            hs.append(r.measure)
            err = r.error_position + 0.1 * r.error_rotation  # 0.1 m/rad: a 1 deg error ~ 1.7 mm
            errs.append(err)
            if r.error_position <= tol_position and r.error_rotation <= tol_rotation:
                success = True
                q_final = q
                break
            q = r.q
            if len(errs) > stall_window and errs[-1] > 0.5 * errs[-1 - stall_window]:
                break
        else:
            r = None
        if not success:
            T = robot.fk(q)
            e = pose_error(T_base_target, T)
            ep, er = float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:]))
            q_final = q
        else:
            ep, er = r.error_position, r.error_rotation
        result = SolveResult(
            success and robot.limits.contains(q_final),
            q_final,
            total,
            ep,
            er,
            restarts,
            np.array(lams),
            np.array(hs),
        )
        if result.success:
            return result
        if best is None or ep + 0.1 * er < best.error_position + 0.1 * best.error_rotation:
            best = result
        if restarts >= max_restarts:
            return best._replace(iterations=total, restarts=restarts)
        restarts += 1
        q = robot.random_q(rng)
