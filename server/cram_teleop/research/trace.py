"""A session as data: a scripted session (`Scenario` of `ScriptedTarget`s) and the per-tick
record of one, simulated or read from a recording (`SessionTrace`), with the interpolation and
quaternion helpers the scripts and the plots use. `scenarios` runs them and re-exports these."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from cram_teleop.core.inputs import PoseTarget


@dataclass(frozen=True)
class ScriptedTarget:
    """A pose target submitted at time `t` [s] of the session."""

    t: float
    target: PoseTarget


@dataclass(frozen=True)
class Scenario:
    """A scripted session.

    Attributes:
        name: short identifier (file names, tables).
        description: one line for the reports.
        q0: start configuration (n,) [m, rad].
        duration_s: simulated length [s].
        targets: pose targets in time order.
        steps: times [s] at which the target jumps (convergence is timed from each).
    """

    name: str
    description: str
    q0: tuple[float, ...]
    duration_s: float
    targets: tuple[ScriptedTarget, ...]
    steps: tuple[float, ...] = ()

    def shortened(self, duration_s: float) -> Scenario:
        """The same scenario cut at `duration_s` (for quick runs and tests)."""
        return Scenario(
            self.name,
            self.description,
            self.q0,
            min(duration_s, self.duration_s),
            tuple(s for s in self.targets if s.t < duration_s),
            tuple(t for t in self.steps if t < duration_s),
        )


@dataclass
class SessionTrace:
    """Per-tick arrays of a session (simulated or read from a recording), N ticks.

    Attributes:
        name: scenario or file name.
        t: tick times from the start (N,) [s].
        q_command: commanded joints (N, n) [m, rad].
        q_actual: the drive's joint positions (N, n) (simulation: after the tick's drive
            step; recording: the measured state the controller had).
        velocity_command: commanded joint velocities (N, n) [m/s, rad/s].
        target_position: target (N, 3) [m], NaN where there is none.
        target_wxyz: target orientation (N, 4), NaN where there is none.
        ee_position: commanded end-effector position (N, 3) [m].
        ee_wxyz: commanded end-effector orientation (N, 4).
        actual_position: FK of `q_actual` (N, 3) [m], or None.
        actual_wxyz: FK of `q_actual` (N, 4), or None.
        measures: name -> (N,) for the `MEASURE_NAMES` (NaN on ticks without).
        lam: damping factor λ used (N,) [m²].
        error_position: |position error| (N,) [m], NaN when not tracking a target.
        error_rotation: |orientation error| (N,) [rad], NaN when not tracking a target.
        code: status code per tick.
        mode: controller mode per tick.
        ik_speed: largest revolute joint speed the unconstrained IK step (eq. 21) asked for
            (N,) [rad/s] before the controller's limits, NaN when not probed.
        q_min, q_max: joint limits (n,) [m, rad]; is_revolute: (n,) mask; dt: period [s].
        steps: times of the target steps [s]; preroll_ticks: ticks run before t = 0 while
            the controller waited for a steady drive (in a recording, not in the arrays).
    """

    name: str
    t: np.ndarray
    q_command: np.ndarray
    q_actual: np.ndarray
    velocity_command: np.ndarray
    target_position: np.ndarray
    target_wxyz: np.ndarray
    ee_position: np.ndarray
    ee_wxyz: np.ndarray
    measures: dict[str, np.ndarray]
    lam: np.ndarray
    error_position: np.ndarray
    error_rotation: np.ndarray
    code: list[str]
    mode: list[str]
    ik_speed: np.ndarray
    q_min: np.ndarray
    q_max: np.ndarray
    is_revolute: np.ndarray
    dt: float
    actual_position: np.ndarray | None = None
    actual_wxyz: np.ndarray | None = None
    steps: tuple[float, ...] = field(default=())
    preroll_ticks: int = 0

    def __len__(self) -> int:
        return int(self.t.shape[0])


def min_jerk(s: np.ndarray | float) -> np.ndarray | float:
    """Minimum-jerk profile 10 s³ - 15 s⁴ + 6 s⁵ of s in [0, 1] (clipped)."""
    s = np.clip(s, 0.0, 1.0)
    return s**3 * (10.0 - 15.0 * s + 6.0 * s * s)


def slerp(q0: np.ndarray, q1: np.ndarray, s: float) -> np.ndarray:
    d = float(q0 @ q1)
    if d < 0.0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + s * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = math.acos(d)
    return (math.sin((1 - s) * theta) * q0 + math.sin(s * theta) * q1) / math.sin(theta)


def wxyz_to_rotvec(wxyz: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) [rad] (the log map, angle in [0, π]) of quaternions (..., 4)."""
    wxyz = np.asarray(wxyz, dtype=float)
    sign = np.where(wxyz[..., :1] < 0.0, -1.0, 1.0)
    w, v = wxyz[..., 0] * sign[..., 0], wxyz[..., 1:] * sign
    n = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(n, w)
    with np.errstate(invalid="ignore", divide="ignore"):
        scale = np.where(n > 1e-12, angle / np.where(n > 1e-12, n, 1.0), 2.0)
    return v * scale[..., None]


def wxyz_to_rpy(wxyz: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (..., 3) [rad] of quaternions (..., 4), R = Rz(yaw) Ry(pitch) Rx(roll)."""
    w, x, y, z = (wxyz[..., i] for i in range(4))
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)
