"""The confined space in the controller tick: the clearance, the velocity damper, the guard.

With an environment loaded, the controller hands each tick's step to `SpaceGuard.step`:

1. **Damper** (`core.damper`): if the commanded configuration's clearance is below the
   influence distance d_i, every pair within d_i gives a row g . dq >= b of the velocity
   damper, and the step becomes the nearest one that meets them and the joint box (nearest
   in the end effector's motion over its speed limits, weighted `TASK_WEIGHT`, plus each
   joint's change over its velocity limit): first the full box of `step_bounds`
   (position, braking, velocity, acceleration), else without the acceleration rows (not
   hitting a wall outranks a_max, as the speed limit does in `motion.limit_ee_speed`). A
   projected step that is faster at the end effector than the speed limits is scaled down,
   which keeps the damper rows (they allow dq = 0 while every pair is at least d_s apart).
   Where no pair is within d_i, or the step already meets the rows, the step is the same
   array: the paper's step, bit for bit. That the step meets them is first shown, where it
   can be, without the rows' gradients: each near pair's distance can change, to first
   order, by at most its points' motion under the step (lever arms, `core._reach`), and
   where that is within what its row allows, the row is met whatever its gradient.
2. **Guard**: a command that would bring the clearance of the resulting configuration below
   the security distance d_s is not published: the command holds the previous configuration
   (COLLISION_STOP). Where the broad phase's least bound (`CollisionChecker.least_bound`,
   no coal) is at least d_s plus coal's tolerance, every pair's exact distance is at least
   d_s, as the exact clearance would show: the step is admitted without it, and the exact
   clearance is computed only when read (`SpaceGuard.clearance`: the status, on the ticks
   it may be published). Else the clearance is computed exactly and decides. The one
   exception is a configuration that is already below d_s (reached only by a sync to the
   measured position, or by raising d_s): from there, steps that increase the clearance
   are allowed, so that the arm can leave. Every command published from a configuration
   at or above d_s is at or above d_s.

One guard per controller, used from its thread only (the checker holds workspaces).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from cram_teleop.core.clearance import Clearance
from cram_teleop.core.collision import COAL_TOLERANCE_M, CollisionChecker, NearPairs
from cram_teleop.core.damper import (
    Projection,
    clearance_null_step,
    damper_rows,
    project_step,
    satisfied,
    scale_step,
)
from cram_teleop.core.limits import JointLimits, step_bounds
from cram_teleop.core.robot import Robot

__all__ = ["SpaceGuard", "SpaceStep"]

TASK_WEIGHT = 10.0
"""Weight of the end effector's motion in the damper's metric (`core.damper`, problem (2)):
a change of the tip's motion by its per-tick speed limit costs as much as a change of 10
joints by their velocity limits each, so a correction goes into the redundancy first."""


class SpaceStep(NamedTuple):
    """Outcome of `SpaceGuard.step`.

    Attributes:
        q_next: the configuration to command (n,); the caller's array when unchanged.
        dq: the step (n,); the caller's array when unchanged.
        limited: the damper changed the step (NEAR_COLLISION).
        held: the guard refused the step and holds the configuration (COLLISION_STOP).
    """

    q_next: np.ndarray
    dq: np.ndarray
    limited: bool
    held: bool


class SpaceGuard:
    """The clearance of the commanded configuration, and the damper and guard of its steps.

    Args:
        checker: the robot's and the environment's pairs.
        q: the commanded configuration at the start (n,).

    The commanded configuration is kept with either its exact clearance or, where the broad
    phase shows every pair at least d_s apart without coal (`step`), only that bound; the
    exact clearance (`clearance`) is then computed when it is read.
    """

    def __init__(self, checker: CollisionChecker, q: np.ndarray) -> None:
        self.checker = checker
        self._q = q
        self._clearance: Clearance | None = checker.clearance(q)  # None: not computed
        # a lower bound of every coal distance at `_q` less COAL_TOLERANCE_M (the exact
        # minimum, or the broad phase's least bound), and whether it is the exact one
        self._least_m, self._least_exact = self._clearance.min_m, True
        self._near: tuple[np.ndarray, NearPairs] | None = None  # this tick's pairs
        # the end effector's position at the last configuration the speed check evaluated
        # (its bytes, the position): a binding tick's final FK is, bit for bit, the next
        # binding tick's FK at its commanded configuration (`_within_speed`)
        self._fk_at: tuple[bytes, np.ndarray] | None = None
        self._task: np.ndarray | None = None  # the projection's task matrix, reused

    @property
    def clearance(self) -> Clearance:
        """The clearance of the commanded configuration (kept in step with it by `observe`
        and `step`), exact: computed here when `step` did not need it."""
        if self._clearance is None:
            self._clearance = self.checker.clearance(self._q)
            self._least_m, self._least_exact = self._clearance.min_m, True
        return self._clearance

    def _within(self, d_i: float) -> bool:
        """Whether some pair may be nearer than d_i at the commanded configuration: its
        exact clearance is below d_i, or, when it was not computed, the broad phase's least
        bound is below d_i + coal's tolerance (where it is not, every coal distance is at
        least d_i, as the exact clearance would have shown)."""
        if self._least_exact:
            return self._least_m < d_i
        return self._least_m < d_i + COAL_TOLERANCE_M

    def _pairs(self, q: np.ndarray, d_i: float) -> NearPairs:
        """The pairs within d_i at q with their gradients, computed once per tick."""
        if self._near is None or self._near[0] is not q:
            self._near = (q, self.checker.near_rows(q, d_i))
        return self._near[1]

    def null_step(
        self,
        q: np.ndarray,
        J: np.ndarray,
        dq: np.ndarray,
        dt: float,
        box: tuple[np.ndarray, np.ndarray],
        rate: float,
        distances: tuple[float, float],
    ) -> np.ndarray:
        """`dq` plus the clearance null-space step (`core.damper.clearance_null_step`) of
        gain `rate` [1/s], shortened to stay within the step box; `dq` itself when the rate
        is 0 or no pair is within d_i (`distances` = (d_i, d_s) [m])."""
        d_i, d_s = distances
        if rate == 0.0 or not self._within(d_i):
            return dq
        near = self._pairs(q, d_i)
        if not near.distances_m.shape[0]:
            return dq
        dq0 = clearance_null_step(J, *near, d_i, d_s, rate, dt)
        # shortened as a whole to stay in the box (clipping joints would move the tip)
        lo, hi = box[0] - dq, box[1] - dq
        with np.errstate(divide="ignore", invalid="ignore"):
            room = np.where(dq0 > 0, hi / dq0, np.where(dq0 < 0, lo / dq0, np.inf))
        t = min(1.0, float(room.min()))
        return dq + max(t, 0.0) * dq0

    @classmethod
    def start(cls, checker: CollisionChecker, q: np.ndarray, min_clearance_m: float) -> SpaceGuard:
        """The guard at `q`, checked first (`CollisionChecker.check_start`).

        Raises:
            StartInCollision: `q`'s clearance is below `min_clearance_m` [m].
        """
        checker.check_start(q, min_clearance_m)
        return cls(checker, q)

    @property
    def environment_name(self) -> str | None:
        """The checker's environment's name (None: self pairs only)."""
        env = self.checker.environment
        return None if env is None else env.name

    def observe(self, q: np.ndarray) -> None:
        """The commanded configuration became `q` outside a step (a sync to the drive)."""
        self._q, self._clearance = q, self.checker.clearance(q)
        self._least_m, self._least_exact = self._clearance.min_m, True

    def step(
        self,
        robot: Robot,
        limits: JointLimits,
        q: np.ndarray,
        q_next: np.ndarray,
        dq: np.ndarray,
        dt: float,
        box: tuple[np.ndarray, np.ndarray],
        J: np.ndarray,
        speeds: tuple[float, float],
        distances: tuple[float, float, float],
        jog: bool = False,
    ) -> SpaceStep:
        """Constrain one step (`q` -> `q_next` = q + dq) and guard its result.

        Args:
            robot: the robot (forward kinematics for the speed check).
            limits: the joint limits in force.
            q: the commanded configuration (n,), the guard's (`self.clearance`'s).
            q_next: the controller's next configuration (n,), `q + dq` within the limits.
            dq: the controller's step (n,).
            dt: the tick period [s].
            box: (lo, hi), the full step box of `step_bounds` (n,).
            J: the Jacobian at q (6, n).
            speeds: (v_max, w_max), the end-effector speed limits [m/s], [rad/s].
            distances: (d_i, d_s, xi): influence and security distances [m], damper gain
                [m/s].
            jog: the step is a jog's: shortened along itself (`core.damper.scale_step`)
                rather than projected, so that a jog into a wall stops instead of sliding
                along it (the projection when no shortening meets the rows).
        """
        d_i, d_s, xi = distances
        limited = False
        if self._within(d_i) and not self._met(q, dq, dt, distances):
            near = self._pairs(q, d_i)
            rows = damper_rows(*near, d_i, d_s, xi, dt)
            scaled = None
            if jog and rows.G.shape[0] and not satisfied(rows, dq):
                scaled = scale_step(dq, rows, *box)
                if scaled is None:  # the acceleration rows forbid it: position and velocity
                    scaled = scale_step(dq, rows, *step_bounds(q, limits, dt))
            if scaled is not None:  # s dq, s < 1, is within the speed limits as dq is
                limited = True
                q_next = np.clip(q + scaled * dq, limits.q_min, limits.q_max)
                dq = q_next - q
            else:
                p = self._project(robot, limits, q, dq, dt, box, J, speeds, rows)
                if p is not None:
                    limited = True
                    q_next = np.clip(q + p, limits.q_min, limits.q_max)
                    dq = q_next - q
        self._near = None
        least = self.checker.least_bound(q_next)
        if least > 0.0 and least >= d_s + COAL_TOLERANCE_M:
            # every coal distance at q_next is >= least - tolerance >= d_s: the exact
            # clearance would not hold the step; it is computed when read
            self._q, self._clearance = q_next, None
            self._least_m, self._least_exact = least, False
            return SpaceStep(q_next, dq, limited, False)
        c = self.checker.clearance(q_next)
        if c.min_m < d_s:
            # held unless it increases the clearance of q, which, when not computed, the
            # broad phase showed at least d_s (> c.min_m)
            if self._least_exact and c.min_m > self._least_m:
                pass
            else:
                return SpaceStep(q.copy(), np.zeros_like(q), limited, True)
        self._q, self._clearance = q_next, c
        self._least_m, self._least_exact = c.min_m, True
        return SpaceStep(q_next, dq, limited, False)

    def _met(self, q: np.ndarray, dq: np.ndarray, dt: float, distances) -> bool:
        """Whether `dq` meets every damper row, shown without the rows' gradients: the
        step's first-order motion of each near pair's points (`near_reach`) is within what
        its row allows (`core.damper.met_by_reach`, as `met_within_rows`, compiled:
        `CollisionChecker.reach_met`, first with the broad phase's bounds of the pairs coal
        has not measured: a row's allowance grows with the distance, so what they meet the
        pairs' own rows meet). Then the rows would be met and the step kept as it is; False:
        not shown (the rows are built and tested)."""
        d_i, d_s, xi = distances
        return bool(self.checker.reach_met(q, dq, (d_i, d_s, xi, dt)))

    def _project(self, robot, limits, q, dq, dt, box, J, speeds, rows) -> np.ndarray | None:
        """The nearest step to `dq` meeting the rows (problem (2) of `core.damper`), within
        the speed limits; zeros when none does; None when `dq` meets them already."""
        if rows.G.shape[0] == 0 or satisfied(rows, dq):
            return None  # `project_step`'s own first test (not repeated: `unmet`), before its
            # metric is built
        scale = limits.v_max * dt
        v_lim, w_lim = speeds[0] * dt, speeds[1] * dt
        # TASK_WEIGHT * vstack([J[:3] / v_lim, J[3:] / w_lim]), the same operations per
        # element, into one reused array
        task = self._task
        if task is None or task.shape != J.shape:
            task = self._task = np.empty(J.shape)
        np.divide(J[:3], v_lim, out=task[:3])
        np.divide(J[3:], w_lim, out=task[3:])
        np.multiply(TASK_WEIGHT, task, out=task)
        p = project_step(dq, rows, *box, scale, task, unmet=True)
        if not p.feasible:  # the acceleration rows forbid it: keep position and velocity
            p = project_step(dq, rows, *step_bounds(q, limits, dt), scale, task, unmet=True)
        if p.limited:
            return self._within_speed(robot, q, J, p, dt, speeds)
        if not p.feasible:
            return np.zeros_like(q)  # nothing meets the rows: stand still
        return None

    def _within_speed(
        self,
        robot: Robot,
        q: np.ndarray,
        J: np.ndarray,
        p: Projection,
        dt: float,
        speeds: tuple[float, float],
    ) -> np.ndarray:
        """The projected step scaled down to the end-effector speed limits (linearised, then
        on the true displacement, as `motion.limit_ee_speed`). Scaling by s in [0, 1] keeps
        every damper row whose bound is <= 0 (a pair at or above d_s).

        The norms are `np.linalg.norm`'s own operations (the square root of `x.dot(x)`)
        without its dispatch; the end effector's position at q is the one this check
        evaluated last when q is that configuration bit for bit (the previous binding
        tick's final step, which the controller commanded), else `robot.fk(q)`: the same
        function of the same q, so the same bits."""
        dq = p.dq
        v_lim, w_lim = speeds[0] * dt, speeds[1] * dt
        lin, ang = J[:3] @ dq, J[3:] @ dq
        nv, nw = math.sqrt(lin.dot(lin)), math.sqrt(ang.dot(ang))
        scale = min(1.0, v_lim / nv if nv > 0 else 1.0, w_lim / nw if nw > 0 else 1.0)
        if scale < 1.0:
            dq = dq * scale
        key = q.tobytes()
        if self._fk_at is not None and self._fk_at[0] == key:
            p0 = self._fk_at[1]
        else:
            p0 = robot.fk(q)[:3, 3].copy()
        for _ in range(3):
            q_try = q + dq
            p1 = robot.fk(q_try)[:3, 3].copy()
            self._fk_at = (q_try.tobytes(), p1)
            d = p1 - p0
            moved = math.sqrt(d.dot(d))
            if moved <= v_lim or math.isclose(moved, 0.0):
                break
            dq = dq * (0.999 * v_lim / moved)
        return dq
