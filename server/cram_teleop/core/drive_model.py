"""The simulated drive: per-joint position servos with a first-order lag, and their safety.

Pure numpy; time only enters through the `dt` of each step, so the model runs the same in a
test and in the 500 Hz drive process (`cram_teleop.app.drive_sim`).

Motion. Each joint tracks its target q* like a first-order lag with time constant tau,
dq/dt = (q* - q) / tau, discretised exactly over a step dt:

    v_lag = (q* - q) (1 - exp(-dt / tau)) / dt                                      (1)

then bounded, in this order, by the speed from which the joint can still stop at q* with
deceleration a_max (discrete form, as in `limits.step_bounds`),

    |v| <= a_max dt (sqrt(1 + 2 |q* - q| / (a_max dt^2)) - 1),                      (2)

by the velocity limit |v| <= v_max, and by the acceleration limit |v - v_prev| <= a_max dt;
then q <- q + v dt. While none of the bounds is active the joint follows (1) exactly, so
q* - q(t) = (q* - q(0)) exp(-t / tau). Position limits are not enforced as hard stops:
commands outside them are rejected instead.

Safety lives here, in the model, so it is tested without a bus or a clock:

- watchdog: when no valid command arrived for `watchdog_s`, the joints ramp to zero velocity
  at a_max and `watchdog_stop` is set; the next valid command clears it;
- stop: a command with `stop` latches `stop_latched` and the joints ramp to zero velocity and
  hold; only a valid command with `enabled` and without `stop` releases it;
- rejection: a command with a non-finite value, the wrong shape or a position outside
  [q_min, q_max] is rejected (`command_rejected`, with `reject_reason`): the joints ramp to
  zero velocity and hold where they stop. A rejected command does not feed the watchdog;
- a valid command without `enabled` (and without `stop`) feeds the watchdog and holds.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from cram_teleop.core.limits import JointLimits
from cram_teleop.errors import InvalidInput

__all__ = ["DriveModel", "DriveSample"]

LIMIT_TOL = 1e-9
"""Tolerance on the position limits when checking a command [m or rad]."""


class DriveSample(NamedTuple):
    """Joint positions (n,) [m or rad] and velocities (n,) [m/s or rad/s] after a step."""

    position: np.ndarray
    velocity: np.ndarray


class DriveModel:
    """n position servos with first-order lag, velocity/acceleration limits and a watchdog.

    Not thread-safe: one loop owns it.

    Args:
        limits: joint limits (position for rejecting commands; velocity and acceleration for
            the motion).
        q0: initial joint positions (n,) [m or rad], finite and within the limits.
        time_constant_s: tau of the lag [s].
        watchdog_s: stop when no valid command arrived for this long [s].

    Raises:
        InvalidInput: q0 has the wrong shape, is not finite or outside the limits, or a time
            is not positive.
    """

    def __init__(
        self,
        limits: JointLimits,
        q0,
        time_constant_s: float = 0.02,
        watchdog_s: float = 0.1,
    ):
        if not (time_constant_s > 0 and math.isfinite(time_constant_s)):
            raise InvalidInput(f"time_constant_s must be > 0, got {time_constant_s}")
        if not (watchdog_s > 0 and math.isfinite(watchdog_s)):
            raise InvalidInput(f"watchdog_s must be > 0, got {watchdog_s}")
        self.limits = limits
        self.n = limits.q_min.shape[0]
        self.time_constant_s = float(time_constant_s)
        self.watchdog_s = float(watchdog_s)
        reason = self._invalid(q0)
        if reason:
            raise InvalidInput(f"initial position: {reason}")
        self._q = np.array(q0, dtype=float)
        self._v = np.zeros(self.n)
        self._target: np.ndarray | None = None  # None: hold (ramp to zero velocity)
        self._since_command_s = 0.0
        self._stop_latched = False
        self._rejected = False
        self.reject_reason = ""
        self.last_command_accepted = False
        """Whether the command given to the last `step` was accepted (False if none)."""

    # --- state ---------------------------------------------------------------------------

    @property
    def position(self) -> np.ndarray:
        """Joint positions (n,) [m or rad] (a copy)."""
        return self._q.copy()

    @property
    def velocity(self) -> np.ndarray:
        """Joint velocities (n,) [m/s or rad/s] (a copy)."""
        return self._v.copy()

    @property
    def watchdog_stop(self) -> bool:
        """No valid command arrived for longer than `watchdog_s`."""
        return self._since_command_s > self.watchdog_s

    @property
    def stop_latched(self) -> bool:
        """A stop command was received and not yet released."""
        return self._stop_latched

    @property
    def command_rejected(self) -> bool:
        """The last command received was rejected (cleared by the next accepted one)."""
        return self._rejected

    @property
    def following(self) -> bool:
        """The joints are tracking a commanded position (not stopping or holding)."""
        return self._target is not None and not (self._stop_latched or self.watchdog_stop)

    # --- stepping ------------------------------------------------------------------------

    def _invalid(self, q, name: str = "position") -> str:
        """Why q is not an acceptable joint vector, or "" when it is."""
        q = np.asarray(q, dtype=float)
        if q.shape != (self.n,):
            return f"{name}: expected shape ({self.n},), got {q.shape}"
        if not np.all(np.isfinite(q)):
            return f"{name}: non-finite value at joints {np.flatnonzero(~np.isfinite(q)).tolist()}"
        lo = self.limits.q_min - LIMIT_TOL
        hi = self.limits.q_max + LIMIT_TOL
        outside = np.flatnonzero((q < lo) | (q > hi))
        if outside.size:
            return f"{name}: outside the joint limits at joints {outside.tolist()}"
        return ""

    def _receive(self, position, velocity, enabled: bool, stop: bool) -> None:
        self.last_command_accepted = False
        if stop:  # honoured whatever the rest of the command holds
            self._stop_latched = True
            self._target = None
            reason = ""
        else:
            reason = self._invalid(position)
            if not reason and velocity is not None:
                v = np.asarray(velocity, dtype=float)
                if v.shape != (self.n,) or not np.all(np.isfinite(v)):
                    reason = f"velocity: expected {self.n} finite values"
        if reason:
            self._rejected = True
            self.reject_reason = reason
            self._target = None
            return
        self._rejected = False
        self.reject_reason = ""
        self._since_command_s = 0.0
        self.last_command_accepted = True
        if stop:
            return
        if enabled:
            self._stop_latched = False
            self._target = np.array(position, dtype=float)
        else:
            self._target = None

    def step(
        self,
        dt: float,
        command_position=None,
        *,
        command_velocity=None,
        enabled: bool = True,
        stop: bool = False,
        watchdog_dt: float | None = None,
    ) -> DriveSample:
        """Advance the drive by dt, taking a new command first if one arrived.

        Args:
            dt: time since the previous step [s], > 0.
            command_position: (n,) commanded positions [m or rad] of a command received
                since the previous step, or None when none arrived.
            command_velocity: (n,) feed-forward velocities of that command [m/s or rad/s];
                checked for finiteness, not used by the simulated servo.
            enabled: the command's ENABLED flag.
            stop: the command's stop (STOP_LATCHED) flag.
            watchdog_dt: the time the watchdog counts for this step [s] (default `dt`): a
                simulated drive that was itself not scheduled passes less than `dt`, so
                that its own stall is not taken for the controller's silence.

        Returns:
            Positions and velocities after the step (copies).

        Raises:
            InvalidInput: dt is not a positive finite number.
        """
        if not (dt > 0 and math.isfinite(dt)):
            raise InvalidInput(f"dt must be > 0 s, got {dt}")
        if command_position is not None:
            self._receive(command_position, command_velocity, enabled, stop)
        else:
            self.last_command_accepted = False
        self._since_command_s += dt if watchdog_dt is None else watchdog_dt

        limits = self.limits
        adt = limits.a_max * dt
        if self.following:
            d = self._target - self._q
            v_des = d * (-math.expm1(-dt / self.time_constant_s) / dt)  # eq. (1)
            v_brake = adt * (np.sqrt(1.0 + 2.0 * np.abs(d) / (adt * dt)) - 1.0)  # eq. (2)
            v_des = np.clip(v_des, -v_brake, v_brake)
        else:
            v_des = np.zeros(self.n)
        v_des = np.clip(v_des, -limits.v_max, limits.v_max)
        self._v = np.clip(v_des, self._v - adt, self._v + adt)
        self._q = self._q + self._v * dt
        return DriveSample(self._q.copy(), self._v.copy())
