"""Joint limits and the per-step box they put on a joint increment. SI units."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from cram_teleop.core import _kernels
from cram_teleop.errors import InvalidInput, RobotModelError


@dataclass(frozen=True)
class JointLimits:
    """Per-joint limits, shape (n,) each, SI units [m, rad, m/s, rad/s, m/s^2, rad/s^2]."""

    q_min: np.ndarray
    q_max: np.ndarray
    v_max: np.ndarray
    a_max: np.ndarray

    def __post_init__(self) -> None:
        arrays = {}
        for name in ("q_min", "q_max", "v_max", "a_max"):
            a = np.array(getattr(self, name), dtype=float)
            a.setflags(write=False)
            arrays[name] = a
            object.__setattr__(self, name, a)
        n = arrays["q_min"].shape
        if any(a.shape != n or a.ndim != 1 for a in arrays.values()):
            raise RobotModelError("joint limits must be 1-D arrays of the same length")
        if not np.all(arrays["q_min"] < arrays["q_max"]):
            raise RobotModelError("joint limits need q_min < q_max for every joint")
        if not (np.all(arrays["v_max"] > 0) and np.all(arrays["a_max"] > 0)):
            raise RobotModelError("velocity and acceleration limits must be positive")

    @functools.cached_property
    def q_centre(self) -> np.ndarray:
        """Centre of each joint's range."""
        return 0.5 * (self.q_min + self.q_max)

    @functools.cached_property
    def angle_scale(self) -> np.ndarray:
        """pi / range: maps a joint's range onto [-pi/2, pi/2] about its centre (eq. 24)."""
        return np.pi / (self.q_max - self.q_min)

    @functools.cached_property
    def packed(self) -> np.ndarray:
        """(6, n) rows in the order of `_kernels.LimitRows`, for the kernels; read-only."""
        rows = {name: getattr(self, name) for name in _kernels.LimitRows._fields}
        packed = np.ascontiguousarray(_kernels.LimitRows(**rows), dtype=np.float64)
        packed.setflags(write=False)
        return packed

    def shrunk(self, margin: np.ndarray | float) -> JointLimits:
        """Position limits moved inwards by `margin` [m or rad] on each side."""
        margin = np.broadcast_to(np.asarray(margin, dtype=float), self.q_min.shape)
        if np.any(2 * margin >= self.q_max - self.q_min) or np.any(margin < 0):
            raise InvalidInput("joint-limit margin must be >= 0 and leave a non-empty range")
        return JointLimits(self.q_min + margin, self.q_max - margin, self.v_max, self.a_max)

    def contains(self, q: np.ndarray, tol: float = 0.0) -> bool:
        """Whether q lies within [q_min - tol, q_max + tol]."""
        return bool(np.all(q >= self.q_min - tol) and np.all(q <= self.q_max + tol))


def step_bounds(
    q: np.ndarray,
    limits: JointLimits,
    dt: float | None = None,
    dq_prev: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Box [lo, hi] (each (n,)) that one joint increment dq must stay in.

    Constraints, in order of priority (a lower one is dropped when it would empty the box):

    1. position: q + dq within [q_min, q_max], and, when `dt` is given, braking: the joint can
       still stop before its limit with deceleration a_max after the step;
    2. velocity (needs `dt`): |dq| <= v_max dt;
    3. acceleration (needs `dt` and `dq_prev`): |dq - dq_prev| <= a_max dt^2.

    If q itself is outside the position limits, the box points back inside (at the velocity
    limit when `dt` is given).

    Args:
        q: current joint vector (n,) [m or rad].
        limits: the limits to respect.
        dt: step period [s]; None means no velocity/acceleration/braking constraint.
        dq_prev: previous increment (n,), for the acceleration constraint.
    """
    n = q.shape[0]
    lo = np.empty(n)
    hi = np.empty(n)
    has_prev = dq_prev is not None and dt is not None
    _kernels.step_bounds(
        q, limits.packed, -1.0 if dt is None else dt, dq_prev if has_prev else q, has_prev, lo, hi
    )
    return lo, hi
