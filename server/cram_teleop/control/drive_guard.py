"""Validation of the drive's state stream, where states enter the controller process.

A joint state is trusted only when it is

1. **finite**: every position and velocity;
2. **in range**: every position within the robot's joint limits widened by a small tolerance
   (`STATE_TOL_REVOLUTE_RAD`, `STATE_TOL_PRISMATIC_M`; the drive never goes past its limits,
   so a state beyond them is a sensor or drive fault);
3. **from one source**: Zenoh tells the subscriber which publisher sent a sample when the
   publisher attaches its id (`JointBus.publish_state` does); a state from another publisher
   while the current one is live means two drives publish states;
4. **in sequence**: its `seq` is ahead of the last accepted one (modulo 2**32, by less than
   2**31). Zenoh delivers one publisher's samples in order, so a seq that repeats or goes back
   means a second publisher that does not attach its id (or a drive that restarted without
   a pause).

A new stream (another source, a seq from the start) is accepted only after the current one
has been silent for `RESTART_SILENCE_FACTOR` x the drive timeout: a restarted drive. By then
the controller has latched DRIVE_LOST (silence longer than the drive timeout), so the arm
never switches from one drive's positions to another's while enabled.

A rejected state is counted by kind and never reaches the controller's mailbox; the
controller reports the newest reason as DRIVE_FAULT. Thread-safe (states arrive in Zenoh's
threads); time is passed in.
"""

from __future__ import annotations

import math
import operator
import threading
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

STATE_TOL_REVOLUTE_RAD = math.radians(2.0)
"""How far past its limit a revolute joint's measured position may be [rad]."""
STATE_TOL_PRISMATIC_M = 0.005
"""How far past its limit a prismatic joint's measured position may be [m]."""
RESTART_SILENCE_FACTOR = 2.0
"""A new state stream is accepted after this many drive timeouts of silence of the old one."""
_SEQ_MODULUS = 1 << 32
_F64 = np.dtype(np.float64)


class DriveFaultKind(str, Enum):
    """Why a drive state was rejected (the keys of the status' `drive_faults` counters)."""

    NON_FINITE = "non_finite"
    OUT_OF_RANGE = "out_of_range"
    SEQUENCE = "sequence"
    TWO_SOURCES = "two_sources"


@dataclass(frozen=True)
class DriveFaultReport:
    """The newest rejection and the counts so far.

    Attributes:
        kind: what the newest rejected state did wrong.
        reason: a sentence saying what was wrong with it.
        counts: rejected states so far, by `DriveFaultKind` value (cumulative).
    """

    kind: DriveFaultKind
    reason: str
    counts: dict[str, int] = field(default_factory=dict)


def seq_ahead(seq: int, last: int) -> bool:
    """Whether u32 `seq` comes after `last` (by 1 .. 2**31 - 1, modulo 2**32)."""
    return 0 < (seq - last) % _SEQ_MODULUS < _SEQ_MODULUS // 2


def state_fault(
    position: np.ndarray, velocity: np.ndarray | None, q_min: np.ndarray, q_max: np.ndarray
) -> tuple[DriveFaultKind, str] | None:
    """The first thing wrong with one state's values (finite, shape, range), or None.

    Args:
        position: (n,) measured positions [m, rad].
        velocity: (n,) measured velocities [m/s, rad/s], or None when not known.
        q_min: (n,) lowest acceptable position (limit minus tolerance) [m, rad].
        q_max: (n,) highest acceptable position [m, rad].
    """
    p = np.asarray(position, dtype=float)
    if p.shape != q_min.shape:
        return DriveFaultKind.OUT_OF_RANGE, f"state has shape {p.shape}, expected {q_min.shape}"
    bad = ~np.isfinite(p)
    if velocity is not None:
        v = np.asarray(velocity, dtype=float)
        bad = bad | (~np.isfinite(v) if v.shape == p.shape else True)
    if np.any(bad):
        j = int(np.argmax(bad))
        return DriveFaultKind.NON_FINITE, f"non-finite value in the state of joint {j}"
    outside = (p < q_min) | (p > q_max)
    if np.any(outside):
        j = int(np.argmax(outside))
        return (
            DriveFaultKind.OUT_OF_RANGE,
            f"joint {j} measured at {p[j]:.6g}, outside [{q_min[j]:.6g}, {q_max[j]:.6g}]",
        )
    return None


def state_bounds(
    q_min: np.ndarray, q_max: np.ndarray, is_revolute: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The acceptable range of measured positions: the joint limits widened by the
    tolerances, as read-only (n,) arrays [m, rad]."""
    revolute = np.asarray(is_revolute, dtype=bool)
    tol = np.where(revolute, STATE_TOL_REVOLUTE_RAD, STATE_TOL_PRISMATIC_M)
    lo = np.asarray(q_min, dtype=float) - tol
    hi = np.asarray(q_max, dtype=float) + tol
    lo.setflags(write=False)
    hi.setflags(write=False)
    return lo, hi


class DriveStateGuard:
    """Checks every state message before it may reach the controller (see the module doc).

    Args:
        q_min: (n,) joint lower limits of the robot [m, rad] (not margin-shrunk).
        q_max: (n,) joint upper limits [m, rad].
        is_revolute: (n,) bool, which joints are revolute (for the tolerance).
    """

    def __init__(self, q_min: np.ndarray, q_max: np.ndarray, is_revolute: np.ndarray) -> None:
        self.q_min, self.q_max = state_bounds(q_min, q_max, is_revolute)
        self._lo, self._hi = self.q_min.tolist(), self.q_max.tolist()  # for `_plainly_good`
        self._lock = threading.Lock()
        self._counts = {k.value: 0 for k in DriveFaultKind}
        self._last_seq: int | None = None
        self._last_at = -math.inf
        self._source: str | None = None
        self._report: DriveFaultReport | None = None

    def check(
        self,
        position: np.ndarray,
        velocity: np.ndarray | None,
        seq: int,
        source: str | None,
        now: float,
        drive_timeout_s: float,
    ) -> DriveFaultReport | None:
        """Judge one state received at `now` [s]; None when it may be used.

        An accepted state becomes the reference for the next one's source and seq; a rejected
        one changes nothing but the counts and the pending report.

        Args:
            position: (n,) [m, rad].
            velocity: (n,) [m/s, rad/s], or None.
            seq: the state's u32 sequence number.
            source: the publisher's id as Zenoh reports it, or None when it sent none.
            now: reception time, on the controller's clock [s].
            drive_timeout_s: the controller's drive timeout [s] (sets the restart silence).
        """
        bad = (
            None
            if self._plainly_good(position, velocity)
            else state_fault(position, velocity, self.q_min, self.q_max)
        )
        with self._lock:
            new_stream = now - self._last_at >= RESTART_SILENCE_FACTOR * drive_timeout_s
            if bad is None and not new_stream:
                if source != self._source:
                    bad = (
                        DriveFaultKind.TWO_SOURCES,
                        f"two drives publish states ({self._source or 'unnamed'} and "
                        f"{source or 'unnamed'})",
                    )
                elif not seq_ahead(seq, self._last_seq):
                    bad = (
                        DriveFaultKind.SEQUENCE,
                        f"state seq went from {self._last_seq} to {seq}: two drives publish "
                        "states (or the drive restarted without a pause)",
                    )
            if bad is None:
                self._last_seq, self._last_at, self._source = seq, now, source
                return None
            kind, reason = bad
            self._counts[kind.value] += 1
            self._report = DriveFaultReport(kind, reason, dict(self._counts))
            return self._report

    def _plainly_good(self, position, velocity) -> bool:
        """True only for values `state_fault` finds nothing wrong with (False says nothing):
        float64 arrays of the right shape, every position within [q_min, q_max] (a NaN
        compares False) and the velocities' sum finite (a NaN or infinity makes it NaN or
        infinite; finite values that overflow it leave the verdict to `state_fault`). In
        Python floats: a dozen numpy calls on 12 values cost about ten times more."""
        if type(position) is not np.ndarray or position.dtype != _F64:
            return False
        p = position.tolist()
        if len(p) != len(self._lo) or position.ndim != 1:
            return False
        if velocity is not None and (
            type(velocity) is not np.ndarray
            or velocity.dtype != _F64
            or velocity.shape != position.shape
            or not math.isfinite(sum(velocity.tolist()))
        ):
            return False
        return all(map(operator.le, self._lo, p)) and all(map(operator.le, p, self._hi))

    def take_report(self) -> DriveFaultReport | None:
        """The newest rejection since the last call (None if there was none)."""
        with self._lock:
            report, self._report = self._report, None
        return report

    def counts(self) -> dict[str, int]:
        """Rejected states so far, by kind."""
        with self._lock:
            return dict(self._counts)


__all__ = [
    "RESTART_SILENCE_FACTOR",
    "STATE_TOL_PRISMATIC_M",
    "STATE_TOL_REVOLUTE_RAD",
    "DriveFaultKind",
    "DriveFaultReport",
    "DriveStateGuard",
    "seq_ahead",
    "state_bounds",
    "state_fault",
]
