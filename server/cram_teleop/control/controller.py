"""The controller: one tick maps (inputs, measured state, time) to (motor command, status).

No threads, clocks or I/O here: the loop (`cram_teleop.control.loop`) passes the time in and
hands the command to a sink. That keeps every decision testable and replayable.

Safety rules applied every tick (docs/safety.md):

* a stop latches; commands then hold the measured position with zero velocity and the stop
  flag set, until an explicit enable; enabling re-syncs to the measured position, clears the
  target, and starts no motion;
* a drive whose state stream goes stale (or whose liveliness token vanishes) is lost: the same
  hold, and no motion until re-enabled after it is back;
* jogs are hold-to-run: without refresh they expire and the arm decelerates within its
  acceleration limits;
* every command is inside the (margin-shrunk) joint limits, within the velocity and
  acceleration limits from the previous command, and the end effector moves no faster than
  the configured speed limits.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum

import numpy as np

from cram_teleop.control.config import ControllerConfig
from cram_teleop.core import measures
from cram_teleop.core.ik import DampingMeasure, block_index, ik_step
from cram_teleop.core.inputs import JointJog, PoseTarget, TwistJog
from cram_teleop.core.limits import step_bounds
from cram_teleop.core.robot import Robot
from cram_teleop.core.transforms import matrix_to_wxyz

INVALID_INPUT_HOLD_S = 0.25  # how long INVALID_INPUT stays the status after a rejection
DRIVE_SETTLE_S = 0.3  # a first connection enables after this long of steady state messages
AT_LIMIT_EPS = 1e-6  # [m or rad] closer than this to a limit counts as at it


class StatusCode(str, Enum):
    """One code per tick, in priority order (the first that applies is reported)."""

    ESTOP = "ESTOP"
    DRIVE_LOST = "DRIVE_LOST"
    INVALID_INPUT = "INVALID_INPUT"
    HALTED_STALE_INPUT = "HALTED_STALE_INPUT"
    JOINT_LIMIT = "JOINT_LIMIT"
    NEAR_SINGULAR = "NEAR_SINGULAR"
    TRACKING = "TRACKING"
    CONVERGED = "CONVERGED"
    IDLE = "IDLE"


class Mode(str, Enum):
    """What is driving the arm."""

    HOLD = "HOLD"  # enabled, nothing to do
    TARGET = "TARGET"  # tracking an absolute pose target
    TWIST_JOG = "TWIST_JOG"
    JOINT_JOG = "JOINT_JOG"
    STOPPED = "STOPPED"  # stop latched
    DRIVE_LOST = "DRIVE_LOST"


@dataclass(frozen=True)
class MeasuredState:
    """The drive's newest state as seen by the controller.

    Attributes:
        position: (n,) [m, rad].
        seq: the drive's message sequence number.
        received_at: controller clock at reception [s].
        flags: the drive's flags word.
    """

    position: np.ndarray
    seq: int
    received_at: float
    flags: int = 0


class EventKind(str, Enum):
    STOP = "stop"
    ENABLE = "enable"
    CONFIG = "config"
    REJECTED = "rejected"  # an input that failed validation upstream (reason attached)


@dataclass(frozen=True)
class Event:
    """A discrete request: stop, enable, a config patch, or a rejection notice."""

    kind: EventKind
    config: dict | None = None
    reason: str = ""
    source: str = ""


@dataclass
class TickInputs:
    """What the loop read from its mailboxes for this tick (None: nothing new)."""

    target: tuple[PoseTarget, float, str] | None = None  # (target, received_at, source)
    twist: tuple[TwistJog, float, str] | None = None
    joint_jog: tuple[JointJog, float, str] | None = None
    measured: MeasuredState | None = None
    drive_alive: bool | None = None
    events: Sequence[Event] = ()


@dataclass(frozen=True)
class Command:
    """A motor command: position (n,) [m, rad], velocity (n,) [m/s, rad/s], flags."""

    position: np.ndarray
    velocity: np.ndarray
    enabled: bool
    stop_latched: bool


@dataclass(frozen=True)
class Status:
    """What the controller reports each tick (JSON via `to_json`)."""

    tick: int
    time: float
    code: StatusCode
    mode: Mode
    source: str
    q_command: np.ndarray
    q_measured: np.ndarray | None
    ee_position: np.ndarray
    ee_wxyz: np.ndarray
    target: PoseTarget | None
    measures: measures.Measures | None  # None on ticks without detail
    lam: float
    error_position: float
    error_rotation: float
    drive_connected: bool
    enabled: bool
    stop_latched: bool
    rejected: int
    last_rejection: str
    config_version: int

    def to_json(self) -> dict:
        m = self.measures
        return {
            "tick": self.tick,
            "time": self.time,
            "code": self.code.value,
            "mode": self.mode.value,
            "source": self.source,
            "q_command": self.q_command.tolist(),
            "q_measured": None if self.q_measured is None else self.q_measured.tolist(),
            "ee": {"position": self.ee_position.tolist(), "wxyz": self.ee_wxyz.tolist()},
            "target": None if self.target is None else self.target.to_json(),
            "measures": None if m is None else {k: float(v) for k, v in m._asdict().items()},
            "lambda": self.lam,
            "error_position": self.error_position,
            "error_rotation": self.error_rotation,
            "drive_connected": self.drive_connected,
            "enabled": self.enabled,
            "stop_latched": self.stop_latched,
            "rejected": self.rejected,
            "last_rejection": self.last_rejection,
            "config_version": self.config_version,
        }


@dataclass
class _State:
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
    fresh_since: float | None = None
    dead_at: float = -math.inf  # when the drive's liveliness token last vanished
    rejected: int = 0
    last_rejection: str = ""
    rejected_at: float = -math.inf
    tick: int = 0
    config_version: int = 0
    mode: Mode = Mode.HOLD


class Controller:
    """The CRAM controller. Not thread-safe: one thread (the loop) owns it.

    Args:
        robot: the robot (the controller uses its own copy).
        config: initial configuration.
        q_initial: configuration to assume until the drive reports (n,).
        enable_on_connect: enable automatically when the drive is first seen (not after a
            loss: that always needs an explicit enable).
    """

    def __init__(
        self,
        robot: Robot,
        config: ControllerConfig,
        q_initial: np.ndarray,
        *,
        enable_on_connect: bool = True,
    ) -> None:
        self.robot = robot.copy()
        self._detail = True
        self.enable_on_connect = enable_on_connect
        q0 = self.robot.check_q(q_initial, "q_initial")
        self._apply_config(config)
        q0 = np.clip(q0, self._limits.q_min, self._limits.q_max)
        self._s = _State(q=q0, dq_prev=np.zeros_like(q0))

    # --- configuration -----------------------------------------------------------------

    @property
    def config(self) -> ControllerConfig:
        return self._config

    def _apply_config(self, config: ControllerConfig) -> None:
        self._config = config
        self._limits = config.joint_limits(self.robot)
        self._params = config.tick_params()
        self._W = config.ik.W
        self._block_index = block_index(self.robot.is_revolute, config.ik.rows, config.ik.cols)

    # --- the tick -----------------------------------------------------------------------

    def tick(self, now: float, inputs: TickInputs, detail: bool = True) -> tuple[Command, Status]:
        """Advance one period. `now` is the loop's monotonic clock [s].

        With `detail=False` the status carries no `measures` (the eigen-decomposition is the
        costliest part of a tick): the loop asks for them only on ticks it publishes.
        """
        s = self._s
        self._detail = detail
        s.tick += 1
        self._handle_drive(now, inputs)
        self._handle_events(now, inputs.events)
        self._handle_motion_inputs(inputs)

        holding = s.stop_latched or s.drive_lost_latched
        if holding:
            cmd, status = self._hold(now)
        else:
            cmd, status = self._move(now)
        return cmd, status

    def _handle_drive(self, now: float, inputs: TickInputs) -> None:
        s = self._s
        if inputs.drive_alive is not None:
            # A vanished token makes the drive lost at once. Tokens are keyed by role, so a
            # restarted drive's token and the old one's removal can arrive in either order:
            # state messages received after the removal prove a live drive again.
            s.dead_at = -math.inf if inputs.drive_alive else now
        m = inputs.measured
        if m is not None:
            s.measured = m
            if m.seq != s.last_seq:
                s.last_seq = m.seq
                s.last_seq_change = m.received_at
        fresh = self.drive_fresh(now)
        if not fresh:
            s.fresh_since = None
            if not s.drive_lost_latched:
                s.drive_lost_latched = True
                self._clear_motion()
            return
        if s.fresh_since is None:
            s.fresh_since = now
        # The first connection enables only once the state stream has been steady for a
        # moment: a drive (or a bus) that is still starting up must not enable and then
        # immediately latch DRIVE_LOST on its first hiccup.
        settled = now - s.fresh_since >= DRIVE_SETTLE_S
        if s.drive_lost_latched and not s.ever_connected and settled:
            s.ever_connected = True
            self._sync_to_measured()
            if self.enable_on_connect:
                s.drive_lost_latched = False

    def drive_fresh(self, now: float) -> bool:
        """New state messages within the drive timeout, and none of them older than the last
        liveliness loss."""
        s = self._s
        return (
            s.last_seq_change > s.dead_at
            and (now - s.last_seq_change) <= self._config.drive_timeout_s
        )

    def _handle_events(self, now: float, events: Sequence[Event]) -> None:
        s = self._s
        for ev in events:
            if ev.kind is EventKind.STOP:
                s.stop_latched = True
                self._clear_motion()
            elif ev.kind is EventKind.ENABLE:
                if not (s.stop_latched or s.drive_lost_latched):
                    continue  # already enabled: nothing to do (and no re-sync mid-motion)
                if self.drive_fresh(now):
                    s.stop_latched = False
                    s.drive_lost_latched = False
                    s.ever_connected = True
                    self._sync_to_measured()
                    self._clear_motion()
                else:
                    self._reject(now, "enable refused: the drive is not connected")
            elif ev.kind is EventKind.CONFIG:
                try:
                    new = self._config.patched(ev.config or {})
                except ValueError as exc:
                    self._reject(now, f"config: {exc}")
                else:
                    self._apply_config(new)
                    s.config_version += 1
            elif ev.kind is EventKind.REJECTED:
                self._reject(now, ev.reason)

    def _reject(self, now: float, reason: str) -> None:
        s = self._s
        s.rejected += 1
        s.last_rejection = reason
        s.rejected_at = now

    def reject(self, now: float, reason: str) -> None:
        """Record an input refused before it reached the controller (shown as INVALID_INPUT)."""
        self._reject(now, reason)

    def _handle_motion_inputs(self, inputs: TickInputs) -> None:
        s = self._s
        if s.stop_latched or s.drive_lost_latched:
            return  # inputs arriving while stopped are dropped, never replayed later
        if inputs.target is not None:
            target, _, source = inputs.target
            s.target, s.source = target, source
            s.twist = s.joint_jog = None
            s.stale_halt = False
        if inputs.twist is not None:
            jog, at, source = inputs.twist
            s.twist, s.source = (jog, at), source
            s.joint_jog = None
            s.stale_halt = False
        if inputs.joint_jog is not None:
            jog, at, source = inputs.joint_jog
            s.joint_jog, s.source = (jog, at), source
            s.twist = None
            s.stale_halt = False

    def _clear_motion(self) -> None:
        s = self._s
        s.target = None
        s.twist = None
        s.joint_jog = None
        s.stale_halt = False
        s.dq_prev = np.zeros_like(s.q)

    def _sync_to_measured(self) -> None:
        s = self._s
        if s.measured is not None:
            s.q = np.clip(s.measured.position, self._limits.q_min, self._limits.q_max)
        s.dq_prev = np.zeros_like(s.q)

    # --- holding and moving -------------------------------------------------------------

    def _hold(self, now: float) -> tuple[Command, Status]:
        s = self._s
        # Follow the drive while holding, so that a later enable continues from where it is.
        if s.measured is not None and self.drive_fresh(now):
            self._sync_to_measured()
        s.mode = Mode.STOPPED if s.stop_latched else Mode.DRIVE_LOST
        T, J = self.robot.kinematics(s.q)
        zero = np.zeros_like(s.q)
        cmd = Command(s.q.copy(), zero, enabled=False, stop_latched=s.stop_latched)
        code = StatusCode.ESTOP if s.stop_latched else StatusCode.DRIVE_LOST
        return cmd, self._status(now, code, T, J, 0.0, math.nan, math.nan, saturated=False)

    def _move(self, now: float) -> tuple[Command, Status]:
        s = self._s
        cfg = self._config
        dt = cfg.dt
        # expire jogs (hold-to-run)
        for attr in ("twist", "joint_jog"):
            jog = getattr(s, attr)
            if jog is not None and now - jog[1] > min(jog[0].duration, 1.0):
                setattr(s, attr, None)
                s.stale_halt = True
                s.target = None
        lam = 0.0
        err_p = err_r = math.nan
        harmonic = None
        lo, hi = step_bounds(s.q, self._limits, dt, s.dq_prev)
        if s.joint_jog is not None:
            s.mode = Mode.JOINT_JOG
            T, J = self.robot.kinematics(s.q)
            dq = np.clip(s.joint_jog[0].velocity * dt, lo, hi)  # within a_max of dq_prev
        else:
            T_cur = None
            if s.twist is not None:
                s.mode = Mode.TWIST_JOG
                T_cur = self.robot.fk(s.q)
                T_goal = self._integrate_twist(T_cur, s.twist[0], dt)
            elif s.target is not None:
                s.mode = Mode.TARGET
                T_goal = s.target.T_base_target
            else:
                s.mode = Mode.HOLD
                T_goal = None
            if T_goal is None:
                T, J = self.robot.kinematics(s.q)
                dq = np.clip(np.zeros_like(s.q), lo, hi)  # decelerate within a_max
            else:
                r = ik_step(
                    self.robot,
                    s.q,
                    T_goal,
                    self._params,
                    dt=dt,
                    dq_prev=s.dq_prev,
                    limits=self._limits,
                    bounds=(lo, hi),
                )
                T, J, dq, lam = r.T_base_ee, r.J_base, r.dq, r.lam
                if self._config.ik.damping is DampingMeasure.HARMONIC:
                    harmonic = r.measure
                if s.mode is Mode.TARGET:
                    err_p, err_r = r.error_position, r.error_rotation
        dq = self._limit_ee_speed(T, J, dq, dt, lo, hi)
        q_next = np.clip(s.q + dq, self._limits.q_min, self._limits.q_max)
        dq = q_next - s.q
        # a joint sits at its (margin-shrunk) limit while something drives the arm
        at_limit = s.mode is not Mode.HOLD and bool(
            np.any(q_next <= self._limits.q_min + AT_LIMIT_EPS)
            or np.any(q_next >= self._limits.q_max - AT_LIMIT_EPS)
        )
        s.q = q_next
        s.dq_prev = dq
        cmd = Command(q_next.copy(), dq / dt, enabled=True, stop_latched=False)
        return cmd, self._status(
            now, None, T, J, lam, err_p, err_r, saturated=at_limit, harmonic=harmonic
        )

    def _integrate_twist(self, T: np.ndarray, jog: TwistJog, dt: float) -> np.ndarray:
        cfg = self._config
        v = np.asarray(jog.linear, dtype=float)
        w = np.asarray(jog.angular, dtype=float)
        if jog.frame == "tool":
            v = T[:3, :3] @ v
            w = T[:3, :3] @ w
        nv, nw = float(np.linalg.norm(v)), float(np.linalg.norm(w))
        if nv > cfg.ee_speed_max:
            v = v * (cfg.ee_speed_max / nv)
        if nw > cfg.ee_angular_speed_max:
            w = w * (cfg.ee_angular_speed_max / nw)
        T_goal = T.copy()
        T_goal[:3, 3] += v * dt
        angle = float(np.linalg.norm(w)) * dt
        if angle > 0:
            axis = w / np.linalg.norm(w)
            K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
            R = np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * (K @ K)
            T_goal[:3, :3] = R @ T[:3, :3]
        return T_goal

    def _limit_ee_speed(self, T, J, dq, dt, lo, hi) -> np.ndarray:
        """Bound the end-effector speed while keeping the joint limits of `step_bounds`.

        1. Scale dq on the linearisation J dq, then on the true displacement FK(q + dq) -
           FK(q), inside the full box (position, velocity, acceleration).
        2. If the acceleration box forbids that (it can force a joint to keep moving), brake
           every joint in proportion, as hard as the tightest joint's a_max allows: to first
           order this scales the previous, compliant, end-effector motion down.
        3. Last resort: the position and velocity box only (the speed limit outranks a_max).
        """
        s = self._s
        cfg = self._config
        v_lim, w_lim = cfg.ee_speed_max * dt, cfg.ee_angular_speed_max * dt
        v = J[:3] @ dq
        w = J[3:] @ dq
        nv, nw = math.sqrt(float(v @ v)), math.sqrt(float(w @ w))
        scale = min(1.0, v_lim / nv if nv > 0 else 1.0, w_lim / nw if nw > 0 else 1.0)

        def displacement(c):
            return float(np.linalg.norm(self.robot.fk(s.q + c)[:3, 3] - T[:3, 3]))

        cand = np.clip(dq * scale, lo, hi) if scale < 1.0 else dq
        if not cand.any():
            return cand
        for _ in range(3):
            moved = displacement(cand)
            if moved <= v_lim:
                return cand
            cand = np.clip(cand * (0.999 * v_lim / moved), lo, hi)
        adt2 = self._limits.a_max * dt * dt
        mag = np.abs(s.dq_prev)
        if np.any(mag > 0):
            brake = max(0.0, 1.0 - float(np.min(adt2[mag > 0] / mag[mag > 0])))
            cand = np.clip(brake * s.dq_prev, *step_bounds(s.q, self._limits, dt))
            if displacement(cand) <= v_lim:
                return cand
        lo, hi = step_bounds(s.q, self._limits, dt)
        cand = np.clip(dq * scale, lo, hi)
        for _ in range(3):
            moved = displacement(cand)
            if moved <= v_lim:
                break
            cand = np.clip(cand * (0.999 * v_lim / moved), lo, hi)
        return cand

    # --- status -------------------------------------------------------------------------

    def _status(
        self, now, code, T, J, lam, err_p, err_r, *, saturated: bool, harmonic: float | None = None
    ) -> Status:
        s = self._s
        block = J[self._block_index]
        m = measures.all_measures(block, self._W) if self._detail else None
        if code is None:
            if harmonic is None:
                harmonic = (
                    m.harmonic_isotropy if m is not None else measures.harmonic_isotropy(block)
                )
            code = self._classify(now, harmonic, err_p, err_r, saturated)
        return Status(
            tick=s.tick,
            time=now,
            code=code,
            mode=s.mode,
            source=s.source,
            q_command=s.q.copy(),
            q_measured=None if s.measured is None else np.asarray(s.measured.position).copy(),
            ee_position=T[:3, 3].copy(),
            ee_wxyz=matrix_to_wxyz(T[:3, :3]),
            target=s.target,
            measures=m,
            lam=lam,
            error_position=err_p,
            error_rotation=err_r,
            drive_connected=self.drive_fresh(now),
            enabled=not (s.stop_latched or s.drive_lost_latched),
            stop_latched=s.stop_latched,
            rejected=s.rejected,
            last_rejection=s.last_rejection,
            config_version=s.config_version,
        )

    def _classify(self, now, harmonic, err_p, err_r, saturated) -> StatusCode:
        s = self._s
        cfg = self._config
        if now - s.rejected_at <= INVALID_INPUT_HOLD_S:
            return StatusCode.INVALID_INPUT
        if s.stale_halt:
            return StatusCode.HALTED_STALE_INPUT
        if saturated:
            return StatusCode.JOINT_LIMIT
        if harmonic < cfg.ik.threshold and s.mode is not Mode.HOLD:
            return StatusCode.NEAR_SINGULAR
        if s.mode is Mode.TARGET:
            if err_p <= cfg.converged_position_m and err_r <= cfg.converged_rotation_rad:
                return StatusCode.CONVERGED
            return StatusCode.TRACKING
        if s.mode in (Mode.TWIST_JOG, Mode.JOINT_JOG):
            return StatusCode.TRACKING
        return StatusCode.IDLE

    # --- read-only views for the loop ---------------------------------------------------

    @property
    def ticks(self) -> int:
        """Ticks run so far."""
        return self._s.tick

    @property
    def q(self) -> np.ndarray:
        return self._s.q.copy()

    def current_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """(position [m], wxyz) of the commanded end-effector pose."""
        T = self.robot.fk(self._s.q)
        return T[:3, 3].copy(), matrix_to_wxyz(T[:3, :3])


__all__ = [
    "Command",
    "Controller",
    "Event",
    "EventKind",
    "MeasuredState",
    "Mode",
    "Status",
    "StatusCode",
    "TickInputs",
]
