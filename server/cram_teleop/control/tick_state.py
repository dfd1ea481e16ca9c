"""The controller's mutable state between ticks: the commanded configuration, what drives
it, the latches and the progress of the current target (`track_activity`). Owned by one
`Controller`, touched only in its tick."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from cram_teleop.control.config import ControllerConfig
from cram_teleop.control.messages import MeasuredState
from cram_teleop.control.status import Activity, Mode, StatusCode
from cram_teleop.core.inputs import JointJog, PoseTarget, TwistJog


@dataclass
class TickState:
    """What the controller carries from one tick to the next (owned by `Controller`)."""

    q: np.ndarray  # commanded configuration
    dq_prev: np.ndarray
    target: PoseTarget | None = None
    source: str = ""
    twist: tuple[TwistJog, float] | None = None
    joint_jog: tuple[JointJog, float] | None = None
    stale_halt: bool = False
    stop_latched: bool = False
    drive_lost_latched: bool = True  # until the drive is first seen
    ever_connected: bool = False
    measured: MeasuredState | None = None
    last_seq: int | None = None
    last_seq_change: float = -math.inf
    last_tick_at: float | None = None
    own_stall_s: float = 0.0  # the controller's own stalls since the last new drive state [s]
    fresh_since: float | None = None
    dead_at: float = -math.inf  # when the drive's liveliness token last vanished
    rejected: int = 0
    last_rejection: str = ""
    rejected_at: float = -math.inf
    tick: int = 0
    config_version: int = 0
    environment_version: int = 0  # environments replaced since the start
    mode: Mode = Mode.HOLD
    last_code: StatusCode | None = None  # the previous tick's status code
    # the current target's progress (reset by every new target)
    polish: bool = False  # final approach: no self-motion (it would keep the arm moving)
    settled_since: float | None = None  # in tolerance and at rest since
    best_error: float = math.inf  # smallest error seen [in tolerances], for the stall detector
    best_at: float = -math.inf  # when it last shrank by STALL_PROGRESS
    stalled: bool = False  # given up: the error stopped decreasing
    drive_fault: str = ""  # latched DRIVE_FAULT reason
    drive_fault_at: float = -math.inf  # newest bad state
    boundary_faults: dict[str, int] = field(default_factory=dict)  # the guard's counts
    own_faults: dict[str, int] = field(default_factory=dict)  # caught by `_screen_drive_state`
    # the confined space (`control.space`)
    damper_limited: bool = False  # this tick: the velocity damper changed the step
    collision_stop: bool = False  # this tick: the guard held the configuration
    damper_at: float = -math.inf  # when the damper last limited a step
    blocked: bool = False  # the target was given up while the damper held the arm back
    # the compiled tick's motion at rest, kept while the next tick would compute it again
    # (`tick_motion.compiled_motion`); any object, read only there
    rest: object | None = None


STALL_PROGRESS = 0.02
"""A target's error must shrink by this fraction within `stall_time_s`, else it is stalled."""


def track_activity(
    s: TickState, cfg: ControllerConfig, now: float, err_p: float, err_r: float, dq_abs_max: float
) -> Activity:
    """What the arm does this tick; tracks a target's convergence and stall.

    Converged means settled: both errors within `converged_position_m` /
    `converged_rotation_rad` with every joint speed at most `rest_velocity`, for
    `settle_time_s` in a row. Stalled means the error (in multiples of the tolerances)
    has not shrunk by `STALL_PROGRESS` for `stall_time_s` while outside the tolerance:
    the target is given up, the arm brakes, and once at rest the activity is
    UNREACHABLE until a new target; `dq_abs_max` is the tick's largest joint step
    max |dq| [m or rad]; `blocked` when the velocity damper limited the
    motion within the last `stall_time_s` (a wall in the way).
    """
    if s.mode in (Mode.TWIST_JOG, Mode.JOINT_JOG):
        return Activity.JOGGING
    if s.mode is not Mode.TARGET:
        return Activity.HOLDING
    if s.stalled:
        return Activity.TRACKING if dq_abs_max > 0.0 else Activity.UNREACHABLE
    tol_p, tol_r = cfg.converged_position_m, cfg.converged_rotation_rad
    if err_p <= tol_p and err_r <= tol_r:
        s.best_at = now  # settling, not stalled
        if dq_abs_max > cfg.rest_velocity * cfg.dt:
            s.settled_since = None
            return Activity.TRACKING
        if s.settled_since is None:
            s.settled_since = now
        if now - s.settled_since >= cfg.settle_time_s - 1e-9:
            return Activity.CONVERGED
        return Activity.TRACKING
    s.settled_since = None
    progress = max(err_p / tol_p, err_r / tol_r)
    if progress < s.best_error * (1.0 - STALL_PROGRESS):
        s.best_error, s.best_at = progress, now
    elif now - s.best_at >= cfg.stall_time_s:
        s.stalled = True
        # blocked: the damper held the arm back while the error stopped shrinking
        s.blocked = now - s.damper_at <= cfg.stall_time_s
    return Activity.TRACKING


__all__ = ["STALL_PROGRESS", "TickState", "track_activity"]
