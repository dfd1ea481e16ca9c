"""Joint limits and the per-step box they put on a joint increment. Pure numpy, SI units."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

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
    lo = limits.q_min - q
    hi = limits.q_max - q
    if dt is None:
        return lo, hi
    vdt = limits.v_max * dt
    adt2 = limits.a_max * dt * dt
    # Braking: after the step at speed dq/dt, the stopping distance (dq/dt)^2 / (2 a) must fit
    # in what remains: dq^2 / (2 a dt^2) <= d - dq  =>  dq <= adt2 (sqrt(1 + 2 d / adt2) - 1).
    # It can only bind within v_max^2 / (2 a_max) + v_max dt of a limit: skip it elsewhere.
    zone = vdt * vdt / (2.0 * adt2) + vdt
    if (hi < zone).any() or (lo > -zone).any():
        with np.errstate(invalid="ignore"):
            brake_hi = adt2 * (np.sqrt(1.0 + 2.0 * np.maximum(hi, 0.0) / adt2) - 1.0)
            brake_lo = -adt2 * (np.sqrt(1.0 + 2.0 * np.maximum(-lo, 0.0) / adt2) - 1.0)
        hi = np.minimum(hi, brake_hi)
        lo = np.maximum(lo, brake_lo)
        # Outside the limits already: head back in, no faster than the velocity limit.
        lo = np.where(lo > 0.0, np.minimum(lo, vdt), lo)
        hi = np.where(hi < 0.0, np.maximum(hi, -vdt), hi)
    lo, hi = _intersect(lo, hi, -vdt, vdt)
    if dq_prev is not None:
        lo, hi = _intersect(lo, hi, dq_prev - adt2, dq_prev + adt2)
    return lo, hi


def _intersect(lo, hi, lo2, hi2):
    """Intersect [lo, hi] with the lower-priority [lo2, hi2], joint by joint.

    Where the two do not overlap, the result is the single point of [lo, hi] nearest to
    [lo2, hi2], so the higher-priority constraint always holds.
    """
    new_lo = np.maximum(lo, lo2)
    new_hi = np.minimum(hi, hi2)
    empty = new_lo > new_hi
    if empty.any():
        nearest = np.where(hi2 < lo, lo, hi)  # [lo2, hi2] lies below, or above, [lo, hi]
        new_lo = np.where(empty, nearest, new_lo)
        new_hi = np.where(empty, nearest, new_hi)
    return new_lo, new_hi
