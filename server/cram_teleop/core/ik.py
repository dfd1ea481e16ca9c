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

from cram_teleop.core import _kernels, measures
from cram_teleop.core.limits import JointLimits
from cram_teleop.core.robot import Robot
from cram_teleop.core.transforms import pose_error
from cram_teleop.errors import InvalidInput

__all__ = [
    "DampingMeasure",
    "IKParams",
    "NullSpace",
    "SolveResult",
    "StepPlan",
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


_DAMPING_CODE = {
    DampingMeasure.HARMONIC: _kernels.DAMP_HARMONIC,
    DampingMeasure.WHIM: _kernels.DAMP_WHIM,
    DampingMeasure.LCI: _kernels.DAMP_LCI,
    DampingMeasure.ISOTROPY: _kernels.DAMP_ISOTROPY,
    DampingMeasure.CONSTANT: _kernels.DAMP_CONSTANT,
    DampingMeasure.NONE: _kernels.DAMP_NONE,
}
_NULL_CODE = {
    NullSpace.PAPER: _kernels.NULL_PAPER,
    NullSpace.SMOOTH: _kernels.NULL_SMOOTH,
    NullSpace.WHIM_ASCENT: _kernels.NULL_GIVEN,
    NullSpace.NONE: _kernels.NULL_NONE,
}
_ROWS = {"translational": (0, 3), "rotational": (3, 6), "all": (0, 6)}
_NOTHING = np.zeros(0)


@dataclass(frozen=True, eq=False)
class StepPlan:
    """Everything of an IK step that does not change from step to step, built once.

    `StepPlan(robot, params, limits)` packs the chain, the limits and the parameters into the
    compiled kernel's fixed arguments (`_kernels.StepArgs`, read-only arrays in the layouts
    `_kernels` defines); :meth:`step` then runs one step with them. Build a plan when the
    parameters or the limits change (the controller does, on a new configuration), not per
    step.

    Attributes:
        robot: the robot. WHIM ascent computes its H(q) with the robot's Pinocchio workspace,
            so, like a `Robot`, a plan is for one thread at a time.
        params: the step parameters.
        limits: the limits whose box the step keeps to (default `robot.limits`; shrunk ones
            for a margin). H(q) is scaled by the robot's own limits (eq. 24) either way.
        args: the kernel's fixed arguments (`_kernels.StepArgs`).
    """

    robot: Robot
    params: IKParams
    limits: JointLimits | None = None
    args: _kernels.StepArgs = field(init=False, repr=False)
    _kernel_args: tuple = field(init=False, repr=False)  # `args` as the plain tuple it takes
    _whim_ascent: bool = field(init=False, repr=False)  # H(q) from NumPy, each step

    def __post_init__(self) -> None:
        robot, params = self.robot, self.params
        limits = robot.limits if self.limits is None else self.limits
        if limits.q_min.shape != (robot.n,):
            raise InvalidInput(f"limits are for {limits.q_min.shape[0]} joints, not {robot.n}")
        chain = robot.chain
        row0, row1 = _ROWS[params.rows]
        scalars = _kernels.StepScalars._make(
            getattr(params, f) for f in _kernels.StepScalars._fields
        )
        codes = _kernels.StepCodes(
            ee_joint=chain.ee_joint,
            damping=_DAMPING_CODE[params.damping],
            null_mode=_NULL_CODE[params.null_space],
            row0=row0,
            row1=row1,
        )
        rows = _kernels.LimitRows(
            q_min=limits.q_min,
            q_max=limits.q_max,
            v_max=limits.v_max,
            a_max=limits.a_max,
            q_centre=robot.limits.q_centre,
            angle_scale=robot.limits.angle_scale,
        )
        args = _kernels.StepArgs(
            placements=_frozen(np.concatenate([chain.placements, chain.M_ee[None]])),
            axes=chain.axes,
            revolute=chain.revolute,
            lim=_frozen(np.ascontiguousarray(rows, dtype=np.float64)),
            fparams=_frozen(np.array(scalars, dtype=np.float64)),
            iparams=_frozen(np.array(codes, dtype=np.int64)),
            cols=chain.columns[params.cols],
            W=params.W,  # validated, read-only float64
        )
        object.__setattr__(self, "limits", limits)
        object.__setattr__(self, "args", args)
        object.__setattr__(self, "_kernel_args", tuple(args))
        object.__setattr__(self, "_whim_ascent", codes.null_mode == _kernels.NULL_GIVEN)

    def with_params(self, params: IKParams) -> StepPlan:
        """A plan for the same robot and limits with other parameters."""
        return StepPlan(self.robot, params, self.limits)

    def step(
        self,
        q: np.ndarray,
        T_base_target: np.ndarray,
        *,
        dt: float | None = None,
        dq_prev: np.ndarray | None = None,
        bounds: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> StepResult:
        """One damped-least-squares IK step toward a target pose (eq. 21).

        Computed by one compiled kernel (`_kernels.ik_step`): FK and the Jacobian of the
        chain, the pose error, the damping measure and lambda, H(q), the 6 x 6 Cholesky
        solve, the step box and, where joints leave it, the re-solve with those joints fixed
        at its edge.

        Args:
            q: current joint vector (n,) [m, rad], float64; trusted.
            T_base_target: target pose (4, 4) of the end effector in the base frame; trusted.
            dt: tick period [s]: adds the velocity, acceleration and braking constraints.
            dq_prev: the previous increment (n,), for the acceleration constraint.
            bounds: the step box (lo, hi) if the caller already has it from `step_bounds`
                with the same q, limits, dt and dq_prev (saves recomputing it).

        Returns:
            The next configuration and what the step saw.
        """
        H = _NOTHING
        if self._whim_ascent and self.params.alpha != 0.0:  # H from the exact dJ/dq, in NumPy
            H = null_space_objective(self.robot, q, None, self.params)
        lo, hi = (_NOTHING, _NOTHING) if bounds is None else bounds
        n = self.robot.n
        q_next, dq, T, J = np.empty(n), np.empty(n), np.empty((4, 4)), np.empty((6, n))
        lam, value, err_p, err_r, saturated = _kernels.ik_step(
            q,
            T_base_target,
            self._kernel_args,
            H,
            -1.0 if dt is None else dt,
            _NOTHING if dq_prev is None or dt is None else dq_prev,
            lo,
            hi,
            q_next,
            dq,
            T,
            J,
        )
        return StepResult(q_next, dq, lam, value, err_p, err_r, saturated, T, J)


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


def damping_lambda(
    J_base: np.ndarray, is_revolute: np.ndarray, params: IKParams
) -> tuple[float, float]:
    """(lambda, measure value) for the damping choice in `params` (eq. 9 / 20).

    The value is nan for `CONSTANT` and `NONE`.
    """
    kind = params.damping
    if kind is DampingMeasure.NONE:
        return 0.0, math.nan
    if kind is DampingMeasure.CONSTANT:
        return params.constant_lambda, math.nan
    row0, row1 = _ROWS[params.rows]
    cols = _block_columns(np.asarray(is_revolute, dtype=bool), params.cols).astype(np.int64)
    J = np.ascontiguousarray(J_base, dtype=np.float64)
    value = float(_kernels.block_measure(J, row0, row1, cols, _DAMPING_CODE[kind], params.W))
    return float(measures.damping_factor(value, params.lambda_max, params.threshold)), value


def null_space_objective(
    robot: Robot, q: np.ndarray, J_base: np.ndarray | None, params: IKParams
) -> np.ndarray | None:
    """H(q) of eq. (21), or None when it is zero.

    Joint values are first scaled to s = (q - q_centre) / half_range * pi/2, which is q itself
    for CRAM's +-90 deg revolute joints and eq. (24) for its prismatic base joint. `J_base`
    (the Jacobian at q) is needed only by `WHIM_ASCENT`; None computes it.
    """
    mode = params.null_space
    if mode is NullSpace.NONE or params.alpha == 0.0:
        return None
    if mode is NullSpace.WHIM_ASCENT:
        if J_base is None:
            J_base = robot.kinematics(q).J_base
        block_cols = _block_columns(robot.is_revolute, params.cols)
        block_rows = _block_rows(params.rows)
        dJ = robot.jacobian_derivative(q, J_base)
        block = J_base[block_rows][:, block_cols]
        dblock = dJ[:, block_rows][:, :, block_cols]
        grad = measures.whim_gradient(block, params.W, dblock)
        return -np.asarray(grad, dtype=float)
    H = np.zeros(robot.n)
    q = np.ascontiguousarray(q, dtype=np.float64)
    if not _kernels.null_space(q, robot.limits.packed, params.dead_zone, _NULL_CODE[mode], H):
        return None
    return H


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
    return slice(*_ROWS[rows])


def _block_columns(is_revolute: np.ndarray, cols: str) -> np.ndarray:
    if cols == "revolute":
        return np.flatnonzero(is_revolute)
    if cols == "prismatic":
        return np.flatnonzero(~is_revolute)
    return np.arange(is_revolute.shape[0])


MAX_SATURATION_ROUNDS = _kernels.MAX_SATURATION_ROUNDS
"""Re-solve rounds when joints saturate; after the last one the rest is clipped."""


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
    """One damped-least-squares IK step toward a target pose (eq. 21): `StepPlan.step`.

    Builds the plan for (robot, params, limits) on every call (about 10 µs): a loop builds
    a :class:`StepPlan` once and calls its `step`.

    Args:
        robot: the robot.
        q: current joint vector (n,) [m, rad], float64; trusted.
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
    plan = StepPlan(robot, params, limits)
    return plan.step(q, T_base_target, dt=dt, dq_prev=dq_prev, bounds=bounds)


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
    plan = StepPlan(robot, params)
    polish = plan.with_params(params.with_changes(null_space=NullSpace.NONE))
    q = np.clip(robot.check_q(q0, "q0"), robot.limits.q_min, robot.limits.q_max)
    T_base_target = np.asarray(T_base_target, dtype=float)
    if T_base_target.shape != (4, 4) or not np.all(np.isfinite(T_base_target)):
        raise InvalidInput("T_base_target: expected a finite (4, 4) homogeneous transform")
    record_h = params.damping is not DampingMeasure.HARMONIC
    total = 0
    best: SolveResult | None = None
    for restart in range(max_restarts + 1):
        if restart:
            if rng is None:
                rng = np.random.default_rng(0)
            q = robot.random_q(rng)
        lams: list[float] = []
        hs: list[float] = []
        errs: list[float] = []
        step_plan = plan
        r = None
        for _ in range(max_iterations):
            r = step_plan.step(q, T_base_target)
            total += 1
            lams.append(r.lam)
            hs.append(_harmonic_of(robot, r.J_base, params) if record_h else r.measure)
            if r.error_position <= tol_position and r.error_rotation <= tol_rotation:
                break
            if (
                r.error_position <= polish_factor * tol_position
                and r.error_rotation <= polish_factor * tol_rotation
            ):
                step_plan = polish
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
