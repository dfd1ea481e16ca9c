"""The controller: one tick maps (inputs, measured state, time) to (motor command, status).

No threads, clocks or I/O here: the loop (`cram_teleop.control.loop`) passes the time in and
hands the command to a sink. That keeps every decision testable and replayable.

Safety rules applied every tick (docs/safety.md):

* a stop latches; commands then hold the measured position with zero velocity and the stop
  flag set, until an explicit enable; enabling re-syncs to the measured position, clears the
  target, and starts no motion;
* a drive whose state stream goes stale (or whose liveliness token vanishes and no state
  follows) is lost: the same hold, and no motion until re-enabled after it is back;
* a controller started with `stopped=True` (a restart) holds with the stop latched until an
  explicit enable, and never enables on connect;
* a drive state that is not finite, out of range, out of sequence or from a second source is
  never used: it latches DRIVE_FAULT (the same hold), counted in the status, until an
  explicit enable once the bad states have stopped (`cram_teleop.control.drive_guard`);
* jogs are hold-to-run: without refresh they expire and the arm decelerates within its
  acceleration limits;
* every command is inside the (margin-shrunk) joint limits, within the velocity and
  acceleration limits from the previous command, and the end effector moves no faster than
  the configured speed limits.

A target is approached without overshoot and counts as reached only when settled; one that
cannot be reached (the error stops decreasing) is given up and the command comes to rest.
The status separates what the arm is doing (`Activity`) from what holds (`Condition`s);
`StatusCode` is the single most important of both. The status type, its JSON form and that
choice (`classify`) live in `cram_teleop.control.status`, the tick's other values in
`cram_teleop.control.messages`; both are re-exported here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from cram_teleop.control.config import ControllerConfig
from cram_teleop.control.drive_guard import (
    RESTART_SILENCE_FACTOR,
    DriveFaultKind,
    seq_ahead,
    state_bounds,
    state_fault,
)
from cram_teleop.control.messages import Command, Event, EventKind, MeasuredState, TickInputs
from cram_teleop.control.rate import OWN_STALL_PERIODS
from cram_teleop.control.space import SpaceGuard
from cram_teleop.control.status import (
    Activity,
    Condition,
    DeferredMeasures,
    Mode,
    Status,
    StatusCode,
    classify,
)
from cram_teleop.control.tick_motion import (
    Held,
    MotionPlan,
    compiled_hold,
    compiled_motion,
    reference_hold,
    reference_motion,
)
from cram_teleop.control.tick_state import STALL_PROGRESS as STALL_PROGRESS  # re-exported
from cram_teleop.control.tick_state import TickState, track_activity
from cram_teleop.core import _tick, measures
from cram_teleop.core.clearance import Clearance
from cram_teleop.core.collision import CollisionChecker
from cram_teleop.core.environment import Environment
from cram_teleop.core.ik import NullSpace, StepPlan, block_index
from cram_teleop.core.robot import Robot
from cram_teleop.errors import InvalidInput


def _shared(a) -> np.ndarray:
    """`a` as an array the status may keep: itself when read-only (a drive state decoded
    from its message), else a copy."""
    if type(a) is np.ndarray and not a.flags.writeable:
        return a
    return np.array(a)


INVALID_INPUT_HOLD_S = 0.25  # how long INVALID_INPUT stays the status after a rejection
DRIVE_SETTLE_S = 0.3  # a first connection enables after this long of steady state messages
DRIVE_DELETE_GRACE_S = 0.02
"""After a liveliness DELETE of the drive's key, a state must arrive within this long [s]
(10 periods of a 500 Hz drive), else the drive is lost. Zenoh sends a DELETE for the key when
one of several declarations of it goes (a route through a relaying peer, the twin token of a
restarted drive), while the drive itself lives on: the DELETE alone proves nothing."""
AT_LIMIT_EPS = 1e-6  # [m or rad] closer than this to a limit counts as at it
APPROACH_BRAKE_FRACTION = 0.8
"""Share of the slowest joint's braking rate min(a_max / v_max) [1/s] used as the approach
gain: a task step of at most gain x dt x the remaining error can always be stopped in time."""
DRIVE_FAULT_QUIET_S = 0.3  # an enable clears DRIVE_FAULT once no bad state came for this long


class Controller:
    """The CRAM controller. Not thread-safe: one thread (the loop) owns it.

    Args:
        robot: the robot (the controller uses its own copy).
        config: initial configuration.
        q_initial: configuration to assume until the drive reports (n,).
        enable_on_connect: enable automatically when the drive is first seen (not after a
            loss: that always needs an explicit enable).
        stopped: start with the stop latched (a restarted controller): nothing moves until
            an explicit enable, and `enable_on_connect` does not apply.
        checker: the pairs of the robot and an environment, or None (no environment): the
            clearance is then computed every tick and every step is constrained by the
            velocity damper and guarded (`control.space`).
        compiled: run the tick's motion compiled (`tick_motion.compiled_motion`); False runs
            the NumPy reference it is tested against (`tick_motion.reference_motion`).

    Raises:
        StartInCollision: `q_initial`'s clearance is at or below the security distance.
    """

    def __init__(
        self,
        robot: Robot,
        config: ControllerConfig,
        q_initial: np.ndarray,
        *,
        enable_on_connect: bool = True,
        stopped: bool = False,
        checker: CollisionChecker | None = None,
        compiled: bool = True,
    ) -> None:
        self.robot = robot.copy()
        self._motion = compiled_motion if compiled else reference_motion
        self._held = compiled_hold if compiled else reference_hold
        self._held_kept: tuple | None = None  # (plan, q's bytes, Held): `_held_kinematics`
        self._faults_key: tuple | None = None  # (boundary, own) counts of `_faults`
        self._faults: dict[str, int] = {}
        self._detail = True
        self.enable_on_connect = enable_on_connect and not stopped
        self.started_stopped = stopped
        q0 = self.robot.check_q(q_initial, "q_initial")
        self._apply_config(config)
        q0 = np.clip(q0, self._limits.q_min, self._limits.q_max)
        self._s = TickState(q=q0, dq_prev=np.zeros_like(q0), stop_latched=stopped)
        self._space = None
        if checker is not None:
            self._space = SpaceGuard.start(checker, q0, self._config.security_distance_m)
        lim = self.robot.limits
        self._state_min, self._state_max = state_bounds(
            lim.q_min, lim.q_max, self.robot.is_revolute
        )

    # --- configuration -----------------------------------------------------------------

    @property
    def config(self) -> ControllerConfig:
        return self._config

    def _apply_config(self, config: ControllerConfig) -> None:
        # Build everything first, then commit: a configuration is in force whole or not at all.
        limits = config.joint_limits(self.robot)
        params = config.tick_params()
        plan = StepPlan(self.robot, params, limits)
        plan_polish = plan.with_params(params.with_changes(null_space=NullSpace.NONE))
        rate = np.asarray(config.a_max, dtype=float) / np.asarray(config.v_max, dtype=float)
        approach = min(1.0, APPROACH_BRAKE_FRACTION * float(rate.min()) * config.dt)
        index = block_index(self.robot.is_revolute, config.ik.rows, config.ik.cols)
        self._config, self._limits, self._params = config, limits, params
        self._plan, self._plan_polish, self._approach_fraction = plan, plan_polish, approach
        self._W, self._block_index = config.ik.W, index
        self._motion_plan = MotionPlan(self.robot, config, limits, plan, plan_polish, approach)
        self._dt, self._threshold = config.dt, config.ik.threshold

    # --- the tick -----------------------------------------------------------------------

    def tick(self, now: float, inputs: TickInputs, detail: bool = True) -> tuple[Command, Status]:
        """Advance one period. `now` is the loop's monotonic clock [s].

        With `detail=False` the status carries no `measures` (the eigen-decomposition is the
        costliest part of a tick): the loop asks for them only on ticks it publishes or a
        tick hook sees. With `detail=True` they are computed when first read
        (`status.DeferredMeasures`): a recorder that writes one status in ten pays for one
        in ten. Detail changes nothing else (`tests/control/test_status_detail.py`).
        """
        s = self._s
        self._detail = detail
        s.tick += 1
        self._handle_drive(now, inputs)
        self._handle_events(now, inputs.events)
        self._handle_motion_inputs(inputs)

        if self._holding():
            cmd, status = self._hold(now)
        else:
            cmd, status = self._move(now)
        return cmd, status

    def _handle_drive(self, now: float, inputs: TickInputs) -> None:
        s = self._s
        if inputs.drive_alive is not None:
            # A DELETE of the role key makes the drive lost unless a state follows within
            # DRIVE_DELETE_GRACE_S (see there): zenoh also sends one when a twin declaration
            # goes, and a restarted drive's token and the old one's removal can come in
            # either order.
            s.dead_at = -math.inf if inputs.drive_alive else now
        if s.last_tick_at is not None:
            stall = now - s.last_tick_at - OWN_STALL_PERIODS * self._dt
            if stall > 0:
                s.own_stall_s += stall
        s.last_tick_at = now
        m = self._screen_drive_state(now, inputs)
        if m is not None:
            s.measured = m
            if m.seq != s.last_seq:
                s.last_seq = m.seq
                s.last_seq_change = m.received_at
                s.own_stall_s = 0.0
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

    def _screen_drive_state(self, now: float, inputs: TickInputs) -> MeasuredState | None:
        """The validation step: latch DRIVE_FAULT on a state rejected at the boundary, and
        check the newest state again (finite, in range, seq not going back) before it is
        used. Returns it, or None when there is none or it is bad."""
        s = self._s
        report = inputs.drive_fault
        if report is not None:
            s.boundary_faults = dict(report.counts)
            self._latch_drive_fault(now, report.reason)
        m = inputs.measured
        if m is None:
            return None
        p = m.position
        if (
            type(p) is np.ndarray
            and p.dtype == np.float64
            and p.shape == self._state_min.shape
            and _tick.state_in_bounds(p, self._state_min, self._state_max)
        ):
            bad = None  # finite and in range: the common state, checked compiled
        else:
            bad = state_fault(p, None, self._state_min, self._state_max)
        if (
            bad is None
            and s.last_seq is not None
            and m.seq != s.last_seq
            and not seq_ahead(m.seq, s.last_seq)
            and m.received_at - s.last_seq_change
            < RESTART_SILENCE_FACTOR * self._config.drive_timeout_s
        ):
            bad = (DriveFaultKind.SEQUENCE, f"state seq went from {s.last_seq} to {m.seq}")
        if bad is None:
            return m
        kind, reason = bad
        s.own_faults[kind.value] = s.own_faults.get(kind.value, 0) + 1
        self._latch_drive_fault(now, reason)
        return None

    def _latch_drive_fault(self, now: float, reason: str) -> None:
        s = self._s
        if not s.drive_fault:
            self._clear_motion()
        s.drive_fault = reason
        s.drive_fault_at = now

    def _holding(self) -> bool:
        s = self._s
        return s.stop_latched or s.drive_lost_latched or bool(s.drive_fault)

    def drive_fresh(self, now: float) -> bool:
        """New state messages within the drive timeout, and, after a liveliness DELETE, a
        new one within `DRIVE_DELETE_GRACE_S` of it.

        The timeout counts the controller's own running time only: when the controller
        itself was not scheduled (ticks more than `OWN_STALL_PERIODS` apart), the states the
        drive sent meanwhile are still on their way in, and that stall is not the drive's
        silence. The ten-minute load bench (`bench/bench_drive_lost.py`) lost the drive
        twice this way, each time with the controller's ticks 10-40 ms apart and a state
        already in flight.
        """
        s = self._s
        if now - s.last_seq_change - s.own_stall_s > self._config.drive_timeout_s:
            return False
        return s.last_seq_change > s.dead_at or now - s.dead_at <= DRIVE_DELETE_GRACE_S

    def _handle_events(self, now: float, events: Sequence[Event]) -> None:
        s = self._s
        for ev in events:
            if ev.kind is EventKind.STOP:
                s.stop_latched = True
                self._clear_motion()
            elif ev.kind is EventKind.ENABLE:
                if not self._holding():
                    continue  # already enabled: nothing to do (and no re-sync mid-motion)
                if not self.drive_fresh(now):
                    self._reject(now, "enable refused: the drive is not connected")
                elif now - s.drive_fault_at < DRIVE_FAULT_QUIET_S:
                    self._reject(now, f"enable refused: bad drive states go on ({s.drive_fault})")
                else:
                    s.stop_latched = False
                    s.drive_lost_latched = False
                    s.drive_fault = ""
                    s.ever_connected = True
                    self._sync_to_measured()
                    self._clear_motion()
            elif ev.kind is EventKind.CONFIG:
                try:
                    self._apply_config(self._config.patched(ev.config or {}))
                except Exception as exc:  # a configuration never fails a tick: refuse it
                    self._reject(now, f"config: {exc}")
                else:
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
        if self._holding():
            return  # inputs arriving while stopped are dropped, never replayed later
        if inputs.target is not None:
            target, _, source = inputs.target
            s.target, s.source = target, source
            s.twist = s.joint_jog = None
            s.stale_halt = False
            self._reset_progress()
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
        self._reset_progress()

    def _reset_progress(self) -> None:
        s = self._s
        s.polish = s.stalled = s.blocked = False
        s.settled_since = None
        s.best_error, s.best_at = math.inf, -math.inf

    def _sync_to_measured(self) -> None:
        s = self._s
        if s.measured is not None:
            s.q = np.clip(s.measured.position, self._limits.q_min, self._limits.q_max)
            if self._space is not None:
                self._space.observe(s.q)
        s.dq_prev = np.zeros_like(s.q)

    # --- holding and moving -------------------------------------------------------------

    def _hold(self, now: float) -> tuple[Command, Status]:
        s = self._s
        # Follow the drive while holding, so that a later enable continues from where it is.
        if s.measured is not None and self.drive_fresh(now):
            self._sync_to_measured()
        s.damper_limited = s.collision_stop = False
        if s.stop_latched:
            s.mode, code = Mode.STOPPED, StatusCode.ESTOP
        elif s.drive_lost_latched:
            s.mode, code = Mode.DRIVE_LOST, StatusCode.DRIVE_LOST
        else:
            s.mode, code = Mode.DRIVE_FAULT, StatusCode.DRIVE_FAULT
        T, J, harmonic, wxyz = self._held_kinematics(s.q)
        zero = np.zeros_like(s.q)
        cmd = Command.of(s.q.copy(), zero, False, s.stop_latched)
        status = self._status(
            now, code, T, J, wxyz, 0.0, math.nan, math.nan, saturated=False, harmonic=harmonic
        )
        return cmd, status

    def _held_kinematics(self, q: np.ndarray) -> Held:
        """The held arm's kinematics at q; the compiled tick keeps the last (its arrays
        read-only) and returns it again for a q of the same bits under the same plan: a
        function of q and the plan alone, while the arm holds at rest on a drive that
        reports the same position (`tests/control/test_tick_rest.py`)."""
        mp = self._motion_plan
        if self._held is not compiled_hold:
            return self._held(mp, q)
        key = q.tobytes()
        kept = self._held_kept
        if kept is not None and kept[0] is mp and kept[1] == key:
            return kept[2]
        held = compiled_hold(mp, q)
        for a in (held.T, held.J, held.wxyz):
            a.setflags(write=False)  # shared by the held ticks' statuses
        self._held_kept = (mp, key, held)
        return held

    def _move(self, now: float) -> tuple[Command, Status]:
        s = self._s
        cfg = self._config
        dt = self._dt
        # expire jogs (hold-to-run)
        for attr in ("twist", "joint_jog"):
            jog = getattr(s, attr)
            if jog is not None and now - jog[1] > min(jog[0].duration, 1.0):
                setattr(s, attr, None)
                s.stale_halt = True
                s.target = None
        if s.joint_jog is not None:
            s.mode = Mode.JOINT_JOG
        elif s.twist is not None:
            s.mode = Mode.TWIST_JOG
        elif s.target is not None:
            s.mode = Mode.TARGET
        else:
            s.mode = Mode.HOLD
        T, J, q_next, dq, lam, err_p, err_r, harmonic, at_limit, wxyz, dq_abs_max = self._motion(
            self._motion_plan, s, self._space
        )
        if s.damper_limited or s.collision_stop:
            s.damper_at = now
        q_next.setflags(write=False)  # the command, the status and the next tick share it
        s.q = q_next
        s.dq_prev = dq
        activity = track_activity(s, cfg, now, err_p, err_r, dq_abs_max)
        cmd = Command.of(q_next, dq / dt, True, False)
        status = self._status(
            now,
            None,
            T,
            J,
            wxyz,
            lam,
            err_p,
            err_r,
            saturated=at_limit,
            harmonic=harmonic,
            activity=activity,
        )
        if s.mode is Mode.HOLD and dq_abs_max == 0.0:
            s.stale_halt = False  # the expired jog has braked to rest: nothing is wrong now
        return cmd, status

    # --- status -------------------------------------------------------------------------

    def _status(
        self,
        now,
        code,
        T,
        J,
        wxyz,
        lam,
        err_p,
        err_r,
        *,
        saturated: bool,
        harmonic: float | None = None,
        activity: Activity | None = None,
    ) -> Status:
        """The tick's status; `code` None: classified here; `activity` None: holding
        (stopped or drive lost)."""
        s = self._s
        m = None
        if harmonic is None:  # the reference tick: Δ_H as it always was, with or without detail
            if self._detail:
                m = measures.all_measures(J[self._block_index], self._W)
                harmonic = m.harmonic_isotropy
            else:
                harmonic = measures.harmonic_isotropy(J[self._block_index])
        elif self._detail:  # computed when read: a recorder reads one status in status_every
            m = DeferredMeasures(J[self._block_index], self._W)
        if activity is None:
            if s.stop_latched:
                activity = Activity.STOPPED
            elif s.drive_lost_latched:
                activity = Activity.DRIVE_LOST
            else:
                activity = Activity.DRIVE_FAULT
        conditions = self._conditions(now, harmonic, saturated)
        if code is None:
            code = classify(activity, conditions)
        published = self._detail or code is not s.last_code
        if m is None and published:
            # the loop publishes every change of code, also on ticks without detail: such a
            # status must carry its measures too (readers take the newest status as a whole)
            m = DeferredMeasures(J[self._block_index], self._W)
        s.last_code = code
        # the exact clearance as the measures: on the ticks the loop may publish (the guard
        # computes it then when its step did not need it, `control.space`)
        clearance = self.clearance if published else None
        return Status.of(
            tick=s.tick,
            time=now,
            code=code,
            mode=s.mode,
            source=s.source,
            q_command=s.q if not s.q.flags.writeable else s.q.copy(),
            q_measured=None if s.measured is None else _shared(s.measured.position),
            ee_position=T[:3, 3],  # a view: T is the tick's own, never written after it
            ee_wxyz=wxyz,
            target=s.target,
            measures=m,
            lam=lam,
            error_position=err_p,
            error_rotation=err_r,
            drive_connected=self.drive_fresh(now),
            enabled=not self._holding(),
            stop_latched=s.stop_latched,
            rejected=s.rejected,
            last_rejection=s.last_rejection,
            config_version=s.config_version,
            activity=activity,
            conditions=conditions,
            drive_fault=s.drive_fault,
            drive_faults=self._fault_counts(),
            clearance=clearance,
            environment=None if self._space is None else self._space.environment_name,
            environment_version=s.environment_version,
        )

    def _fault_counts(self) -> dict[str, int]:
        """Rejected drive states by kind (the guard's and the controller's own), a new dict
        only when a count changed: statuses share it and never change it."""
        s = self._s
        key = (s.boundary_faults, s.own_faults)
        if key != self._faults_key:
            self._faults = {
                k: s.boundary_faults.get(k, 0) + s.own_faults.get(k, 0)
                for k in (kind.value for kind in DriveFaultKind)
            }
            self._faults_key = (dict(s.boundary_faults), dict(s.own_faults))
        return self._faults

    def _conditions(self, now, harmonic, at_limit) -> tuple[Condition, ...]:
        s = self._s
        held = []
        if now - s.rejected_at <= INVALID_INPUT_HOLD_S:
            held.append(Condition.INVALID_INPUT)
        if s.stale_halt:
            held.append(Condition.INPUT_STALE)
        if at_limit:
            held.append(Condition.JOINT_LIMIT)
        if harmonic < self._threshold:
            held.append(Condition.NEAR_SINGULAR)
        if s.damper_limited or (s.stalled and s.blocked):
            held.append(Condition.NEAR_COLLISION)
        if s.collision_stop:
            held.append(Condition.COLLISION_STOP)
        return tuple(held)

    def replace_environment(self, now: float, checker: CollisionChecker | None) -> bool:
        """Put `checker` (None: no environment) in force between two ticks, unless the
        arm is enabled or the commanded configuration is nearer than d_s to it (refused:
        INVALID_INPUT, the old one stays). Builds nothing (the caller built the checker)."""
        try:
            if not self._holding():
                raise InvalidInput("the arm is enabled: stop it first")
            self._space = (
                None
                if checker is None
                else SpaceGuard.start(checker, self._s.q, self._config.security_distance_m)
            )
        except InvalidInput as exc:
            self._reject(now, f"environment refused: {exc}")
            return False
        self._s.environment_version += 1
        return True

    # --- read-only views for the loop ---------------------------------------------------

    @property
    def tick_implementation(self) -> str:
        """ "compiled" or "reference" (`tick_motion`): what a recording names for its replay."""
        return "compiled" if self._motion is compiled_motion else "reference"

    @property
    def ticks(self) -> int:
        """Ticks run so far."""
        return self._s.tick

    @property
    def q(self) -> np.ndarray:
        return self._s.q.copy()

    @property
    def clearance(self) -> Clearance | None:
        """The commanded configuration's clearance (None without an environment)."""
        return None if self._space is None else self._space.clearance

    @property
    def environment(self) -> Environment | None:
        """The environment in force (None: none), as its status's `environment_version`."""
        return None if self._space is None else self._space.checker.environment


__all__ = [
    "Activity",
    "Command",
    "Condition",
    "Controller",
    "Event",
    "EventKind",
    "MeasuredState",
    "Mode",
    "Status",
    "StatusCode",
    "TickInputs",
]
