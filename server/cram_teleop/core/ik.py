"""Iterative IK: damped Jacobian pseudoinverse with variable damping and null-space motion.

One step (eq. 21 of the CRAM paper, with eq. 8 for J+ and eq. 20 for lambda):

    dq = J+ dx + alpha (J+ J - I) H(q),     J+ = J^T (J J^T + lambda I)^-1

computed with a single 6 x 6 solve:

    dq = J^T y - alpha H,     y = (J J^T + lambda I)^-1 (dx + alpha J H).

dx is the full 6-D pose error (position difference and the rotation vector of the orientation
error, both in the base frame), clamped per step. The result always stays in the box of
:func:`cram_teleop.core.limits.step_bounds`: joints that would leave it are fixed at its edge and
the remaining joints re-solve for the rest of dx, so saturation does not stop convergence.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, replace
from enum import Enum
from typing import NamedTuple

import numpy as np
from scipy.linalg import blas, lapack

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
        for name in (
            "lambda_max",
            "threshold",
            "constant_lambda",
            "alpha",
            "dead_zone",
            "max_linear_step",
            "max_angular_step",
        ):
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
            raise InvalidInput(
                f"IKParams.rows must be translational, rotational or all, got {self.rows!r}"
            )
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


def damping_lambda(
    J_base: np.ndarray, is_revolute: np.ndarray, params: IKParams
) -> tuple[float, float]:
    """(lambda, measure value) for the damping choice in `params` (eq. 9 / 20)."""
    kind = params.damping
    if kind is DampingMeasure.NONE:
        return 0.0, math.nan
    if kind is DampingMeasure.CONSTANT:
        return params.constant_lambda, math.nan
    block = J_base[block_index(is_revolute, params.rows, params.cols)]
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
    s = (q - lim.q_centre) * lim.angle_scale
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


@functools.lru_cache(maxsize=64)
def _block_index(mask_bytes: bytes, rows: str, cols: str) -> tuple[slice, slice | np.ndarray]:
    """(row slice, column slice or indices) of a measure's Jacobian block, cached.

    A contiguous column set becomes a slice, so taking the block is a view, not a copy.
    """
    is_revolute = np.frombuffer(mask_bytes, dtype=bool)
    idx = _block_columns(is_revolute, cols)
    if idx.size and np.all(np.diff(idx) == 1):
        return _block_rows(rows), slice(int(idx[0]), int(idx[-1]) + 1)
    return _block_rows(rows), idx


def block_index(is_revolute: np.ndarray, rows: str, cols: str) -> tuple[slice, slice | np.ndarray]:
    """Index of a measure's Jacobian block: `J_base[block_index(...)]` is the block.

    Same selection as `measures.jacobian_block`, but cached, and a view when the columns are
    contiguous (CRAM's revolute joints are), so it costs nothing per tick.
    """
    return _block_index(is_revolute.tobytes(), rows, cols)


def _block_rows(rows: str) -> slice:
    return {"translational": slice(0, 3), "rotational": slice(3, 6), "all": slice(0, 6)}[rows]


def _block_columns(is_revolute: np.ndarray, cols: str) -> np.ndarray:
    if cols == "revolute":
        return np.flatnonzero(is_revolute)
    if cols == "prismatic":
        return np.flatnonzero(~is_revolute)
    return np.arange(is_revolute.shape[0])


def _clamp_task_error(dx: np.ndarray, lin: float, ang: float, params: IKParams) -> np.ndarray:
    if lin <= params.max_linear_step and ang <= params.max_angular_step:
        return dx
    dx = dx.copy()
    if lin > params.max_linear_step:
        dx[:3] *= params.max_linear_step / lin
    if ang > params.max_angular_step:
        dx[3:] *= params.max_angular_step / ang
    return dx


_EYE = {m: np.asfortranarray(np.eye(m)) for m in (1, 2, 3, 4, 5, 6)}


def _damped_solve(J: np.ndarray, rhs: np.ndarray, lam: float) -> np.ndarray:
    """y = (J J^T + lam I)^-1 rhs (Cholesky); least squares when the system is singular."""
    m = J.shape[0]
    eye = _EYE.get(m)
    if eye is None:
        eye = np.eye(m)
    A = blas.dsyrk(1.0, J, beta=lam, c=eye)  # upper triangle of J J^T + lam I
    _, y, info = lapack.dposv(A, rhs)
    if info != 0:  # singular or not positive definite (undamped at a singularity)
        A = J @ J.T + lam * np.eye(m)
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
    bounds: tuple[np.ndarray, np.ndarray] | None = None,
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
        bounds: the step box (lo, hi) if the caller already has it from `step_bounds` with
            the same q, limits, dt and dq_prev (saves recomputing it).

    Returns:
        The next configuration and what the step saw.
    """
    limits = robot.limits if limits is None else limits
    T, J = robot.kinematics(q)
    e = pose_error(T_base_target, T)
    err_p = math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
    err_r = math.sqrt(e[3] * e[3] + e[4] * e[4] + e[5] * e[5])
    dx = _clamp_task_error(e, err_p, err_r, params)
    lam, value = damping_lambda(J, robot.is_revolute, params)
    H = null_space_objective(robot, q, J, params)
    dq = _direction(J, dx, lam, params.alpha, H)

    lo, hi = step_bounds(q, limits, dt, dq_prev) if bounds is None else bounds
    saturated = 0
    if (dq < lo).any() or (dq > hi).any():
        dq, saturated = _saturate(J, dx, lam, params.alpha, H, dq, lo, hi)
    return StepResult(q + dq, dq, lam, value, err_p, err_r, saturated, T, J)


MAX_SATURATION_ROUNDS = 4


def _saturate(J, dx, lam, alpha, H, dq, lo, hi):
    """Fix joints that leave [lo, hi] at its edge and re-solve dx with the others.

    Each round fixes the joints that the previous solution pushed out of the box; a few rounds
    settle it (after the last one, the rest is clipped).
    """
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
    max_iterations: int = 100,
    max_restarts: int = 3,
    stall_window: int = 15,
    polish_factor: float = 10.0,
    rng: np.random.Generator | None = None,
) -> SolveResult:
    """Iterate :func:`ik_step` (inside the position limits) until the target is reached.

    Self-motion (eq. 21) runs while the error is large; once both errors are within
    `polish_factor` x tolerance it is switched off, because a non-zero H(q) leaves a
    second-order error floor that would stop the last digits from converging.

    When the iteration stalls (error not halved over `stall_window` steps) or runs out of
    iterations, it restarts from a random configuration within the limits, up to
    `max_restarts` times, and says so in the result.

    Args:
        robot: the robot.
        q0: start configuration (n,); validated and clipped into the limits.
        T_base_target: target pose (4, 4) in the base frame; validated.
        params: step parameters (default: the paper's Delta_H damping and eq. 23 self-motion,
            with per-iteration task clamps of 0.3 m and 1 rad).
        tol_position: success tolerance on the position error [m].
        tol_rotation: success tolerance on the orientation error [rad].
        max_iterations: steps allowed per seed.
        max_restarts: extra seeds allowed.
        stall_window: steps over which the error must halve.
        polish_factor: errors below this multiple of the tolerances switch self-motion off.
        rng: random generator for restart seeds (seeded with 0 when None: deterministic).
    """
    params = SOLVE_PARAMS if params is None else params
    polish = params.with_changes(null_space=NullSpace.NONE)
    q = np.clip(robot.check_q(q0, "q0"), robot.limits.q_min, robot.limits.q_max)
    T_base_target = np.asarray(T_base_target, dtype=float)
    if T_base_target.shape != (4, 4) or not np.all(np.isfinite(T_base_target)):
        raise InvalidInput("T_base_target: expected a finite (4, 4) homogeneous transform")
    rng = np.random.default_rng(0) if rng is None else rng
    record_h = params.damping is not DampingMeasure.HARMONIC
    total = 0
    best: SolveResult | None = None
    for restart in range(max_restarts + 1):
        if restart:
            q = robot.random_q(rng)
        lams: list[float] = []
        hs: list[float] = []
        errs: list[float] = []
        step_params = params
        r = None
        for _ in range(max_iterations):
            r = ik_step(robot, q, T_base_target, step_params)
            total += 1
            lams.append(r.lam)
            hs.append(_harmonic_of(robot, r.J_base, params) if record_h else r.measure)
            if r.error_position <= tol_position and r.error_rotation <= tol_rotation:
                break
            if (
                r.error_position <= polish_factor * tol_position
                and r.error_rotation <= polish_factor * tol_rotation
            ):
                step_params = polish
            errs.append(r.error_position / tol_position + r.error_rotation / tol_rotation)
            q = r.q
            if len(errs) > stall_window and errs[-1] > 0.5 * errs[-1 - stall_window]:
                r = None  # stalled
                break
        else:
            r = None
        if r is not None:  # converged at q
            return SolveResult(
                True,
                q,
                total,
                r.error_position,
                r.error_rotation,
                restart,
                np.array(lams),
                np.array(hs),
            )
        e = pose_error(T_base_target, robot.fk(q))
        result = SolveResult(
            False,
            q,
            total,
            float(np.linalg.norm(e[:3])),
            float(np.linalg.norm(e[3:])),
            restart,
            np.array(lams),
            np.array(hs),
        )
        score = result.error_position / tol_position + result.error_rotation / tol_rotation
        if (
            best is None
            or score < best.error_position / tol_position + best.error_rotation / tol_rotation
        ):
            best = result
    return best._replace(iterations=total, restarts=max_restarts)


def _harmonic_of(robot: Robot, J_base: np.ndarray, params: IKParams) -> float:
    block = measures.jacobian_block(J_base, robot.is_revolute, params.rows, params.cols)
    return float(measures.harmonic_isotropy(block))


SOLVE_PARAMS = IKParams(max_linear_step=0.3, max_angular_step=1.0, alpha=0.02)
"""Default parameters of :func:`solve`: the paper's scheme with larger per-iteration clamps."""
