"""The fixed-rate control loop: one thread owns the controller; inputs arrive via mailboxes.

Callbacks from other threads (zenoh, viser, HTTP) only call the `submit_*` methods, which
put a validated value into a one-slot mailbox (newest wins) or, for discrete events such as
stop, into a bounded queue (never dropped silently). The loop thread reads them once per
tick, calls `Controller.tick`, and hands the command to a `CommandSink` that must not block.
The ticks follow `control.rate.FixedRate` (absolute deadlines; missed ones caught up within
`CATCH_UP_S`, re-phased beyond).
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import threading
import time
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Generic, Protocol, TypeVar

import numpy as np

from cram_teleop.control.controller import (
    Command,
    Controller,
    Event,
    EventKind,
    MeasuredState,
    Status,
    TickInputs,
)
from cram_teleop.control.drive_guard import DriveStateGuard
from cram_teleop.control.rate import CATCH_UP_S as CATCH_UP_S  # re-exported
from cram_teleop.control.rate import FixedRate
from cram_teleop.control.rate import next_tick_deadline as next_tick_deadline  # re-exported
from cram_teleop.control.status import Shape, WireField
from cram_teleop.control.transitions import (
    WARNING_KINDS,
    Transition,
    TransitionKind,
    TransitionMonitor,
)
from cram_teleop.core.collision import CollisionChecker
from cram_teleop.core.inputs import JointJog, PoseTarget, TwistJog
from cram_teleop.core.jsonsafe import json_safe

log = logging.getLogger(__name__)

T = TypeVar("T")
MAX_PENDING_EVENTS = 256
STATS_REFRESH_S = 0.5  # how often the loop recomputes its timing statistics
DRIVE_FAULT_LOG_EVERY_S = 1.0  # rejected drive states: at most one log line this often


class Mailbox(Generic[T]):
    """A thread-safe one-slot mailbox: `put` replaces, `take` empties.

    Attributes:
        overwritten: how many items were replaced before being taken.
    """

    __slots__ = ("_item", "_lock", "overwritten")

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._item: T | None = None
        self.overwritten = 0

    def put(self, item: T) -> None:
        """Store `item`, replacing one not yet taken."""
        with self._lock:
            if self._item is not None:
                self.overwritten += 1
            self._item = item

    def take(self) -> T | None:
        """The newest item, or None if nothing arrived since the last take."""
        with self._lock:
            item, self._item = self._item, None
        return item


class CommandSink(Protocol):
    """Where motor commands go (the Zenoh joint bus). Must never block."""

    def publish_command(self, position: np.ndarray, velocity: np.ndarray, flags: int) -> None: ...


class StatusSink(Protocol):
    """Where the status goes (the Zenoh status topic, a recorder). Must never block."""

    def publish_status(self, status: Status) -> None: ...


FLAG_ENABLED = 1 << 0
FLAG_STOP_LATCHED = 1 << 1


def command_flags(cmd: Command) -> int:
    """The wire flags word of a command (docs/protocol.md)."""
    return (FLAG_ENABLED if cmd.enabled else 0) | (FLAG_STOP_LATCHED if cmd.stop_latched else 0)


def _stat(description: str) -> dict:
    return {"description": description}


@dataclass(frozen=True)
class LoopStats:
    """Timing of the loop over its recent ticks (JSON: `to_json`, whose keys `LOOP` declares).

    Attributes:
        rate_hz: achieved tick rate [Hz].
        period_error_median_s: median |actual - nominal period| [s].
        period_error_p99_s: 99th percentile of it [s].
        period_error_max_s: maximum of it [s].
        overruns: ticks whose computation exceeded the period.
    """

    rate_hz: float = field(metadata=_stat("achieved loop rate [Hz]"))
    period_error_median_s: float = field(metadata=_stat("median period error [s]"))
    period_error_p99_s: float = field(metadata=_stat("p99 period error [s]"))
    period_error_max_s: float = field(metadata=_stat("max period error [s]"))
    overruns: int = field(metadata=_stat("ticks longer than the period"))

    def to_json(self, rate_setpoint_hz: float) -> dict:
        """The status's ``loop`` object (keys in `LOOP`'s order): these statistics and the
        configured rate [Hz], strict JSON (non-finite numbers are None)."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return json_safe({**d, "rate_setpoint_hz": rate_setpoint_hz})


LOOP = Shape(
    "Loop",
    (
        *(
            WireField(f.name, t, True, f.metadata["description"], default=(None,))
            for f, t in zip(
                dataclasses.fields(LoopStats),
                typing.get_type_hints(LoopStats).values(),
                strict=True,
            )
        ),
        WireField("rate_setpoint_hz", float, True, "configured rate [Hz]", default=(None,)),
    ),
)
"""The JSON form of `LoopStats.to_json`: the ``loop`` object that the controller's bus adapter
adds to each status; every key may be null (NaN before the loop has timed two ticks) or, from
a controller of another version, absent (then None)."""


class ControlLoop:
    """Runs `controller.tick` at the configured rate in one thread.

    Args:
        controller: owned by the loop thread once started.
        command_sink: receives one command per tick.
        status_sinks: receive the status every `status_every` ticks (and on code changes).
        clock: monotonic clock [s] (for tests).
        status_every: status decimation.
        stats_window: ticks kept for the timing statistics.
    """

    def __init__(
        self,
        controller: Controller,
        command_sink: CommandSink,
        status_sinks: list[StatusSink] | None = None,
        *,
        clock: Callable[[], float] = time.monotonic,
        status_every: int = 5,
        stats_window: int = 2000,
        tick_hooks: list[Callable[[Command, Status, TickInputs], None]] | None = None,
    ) -> None:
        self.controller = controller
        self._sink = command_sink
        self._status_sinks = list(status_sinks or [])
        self._tick_hooks = list(tick_hooks or [])
        self._clock = clock
        self._status_every = max(1, status_every)
        self._target: Mailbox[tuple[PoseTarget, float, str]] = Mailbox()
        self._twist: Mailbox[tuple[TwistJog, float, str]] = Mailbox()
        self._joint_jog: Mailbox[tuple[JointJog, float, str]] = Mailbox()
        self._measured: Mailbox[MeasuredState] = Mailbox()
        self._alive: Mailbox[bool] = Mailbox()
        self._environment: Mailbox[tuple[CollisionChecker | None]] = Mailbox()
        robot = controller.robot
        self.drive_guard = DriveStateGuard(
            robot.limits.q_min, robot.limits.q_max, robot.is_revolute
        )
        self._fault_log_lock = threading.Lock()
        self._fault_logged_at = -math.inf
        self._fault_unlogged = 0
        self._events: collections.deque[Event] = collections.deque()
        self.dropped_events = 0
        self._events_lock = threading.Lock()
        self._stop_requested = threading.Event()
        self._thread: threading.Thread | None = None
        self._periods = collections.deque(maxlen=stats_window)
        self._rate = FixedRate(lambda: self.controller.config.dt)
        self._stats = LoopStats(math.nan, math.nan, math.nan, math.nan, 0)
        self._last_status: Status | None = None
        self._status_lock = threading.Lock()
        self._monitor = TransitionMonitor(controller)
        self._transition_sinks: list[Callable[[Transition], None]] = []

    # --- inputs (any thread) ------------------------------------------------------------

    def submit_target(self, target: PoseTarget, source: str = "") -> None:
        self._target.put((target, self._clock(), source))

    def submit_twist(self, jog: TwistJog, source: str = "") -> None:
        self._twist.put((jog, self._clock(), source))

    def submit_joint_jog(self, jog: JointJog, source: str = "") -> None:
        self._joint_jog.put((jog, self._clock(), source))

    def submit_measured(
        self,
        position: np.ndarray,
        seq: int,
        flags: int = 0,
        *,
        velocity: np.ndarray | None = None,
        source: str | None = None,
    ) -> bool:
        """Validate a drive state (`DriveStateGuard`) and put it into the mailbox.

        A rejected state is counted, logged at most once a second, and reported to the
        controller (DRIVE_FAULT) instead; it never reaches the mailbox.

        Args:
            position: (n,) measured positions [m, rad].
            seq: the state's sequence number.
            flags: the drive's flags word.
            velocity: (n,) measured velocities [m/s, rad/s], when known.
            source: the publisher's id (from Zenoh), or None.

        Returns:
            Whether the state was accepted.
        """
        now = self._clock()
        timeout = self.controller.config.drive_timeout_s
        fault = self.drive_guard.check(position, velocity, seq, source, now, timeout)
        if fault is None:
            self._measured.put(MeasuredState(position, seq, now, flags))
            return True
        with self._fault_log_lock:
            self._fault_unlogged += 1
            if now - self._fault_logged_at < DRIVE_FAULT_LOG_EVERY_S:
                return False
            count, self._fault_unlogged = self._fault_unlogged, 0
            self._fault_logged_at = now
        log.warning(
            "drive state rejected: %s (%d rejected since the last report; totals %s)",
            fault.reason,
            count,
            fault.counts,
        )
        return False

    def submit_drive_alive(self, alive: bool) -> None:
        self._alive.put(alive)

    def submit_environment(self, checker: CollisionChecker | None) -> None:
        """Put a new environment's checker (None: no environment) in force at the next tick
        boundary (`Controller.replace_environment`). Build it in the caller's thread: a
        checker takes 100 ms or more to build, the swap nothing."""
        self._environment.put((checker,))

    def submit_event(self, event: Event) -> None:
        with self._events_lock:
            # A stop is never dropped; other events beyond the bound are counted and refused.
            if event.kind is not EventKind.STOP and len(self._events) >= MAX_PENDING_EVENTS:
                self.dropped_events += 1
                return
            self._events.append(event)

    def stop_motion(self, source: str = "") -> None:
        """Latch the software stop (takes effect on the next tick)."""
        self.submit_event(Event(EventKind.STOP, source=source))

    def add_status_sink(self, sink: StatusSink) -> None:
        """Add a status sink (before `start`)."""
        if self._thread is not None:
            raise RuntimeError("add status sinks before starting the loop")
        self._status_sinks.append(sink)

    def add_tick_hook(self, hook: Callable[[Command, Status, TickInputs], None]) -> None:
        """Call `hook(command, status, inputs)` after every tick, in the loop thread (before
        `start`). It must not block: a recorder queues, it does not write."""
        if self._thread is not None:
            raise RuntimeError("add tick hooks before starting the loop")
        self._tick_hooks.append(hook)

    def add_transition_sink(self, sink: Callable[[Transition], None]) -> None:
        """Call `sink(transition)` for every safety transition, in the loop thread (before
        `start`). It must not block: a recorder queues, it does not write."""
        if self._thread is not None:
            raise RuntimeError("add transition sinks before starting the loop")
        self._transition_sinks.append(sink)

    def note(self, kind: TransitionKind, reason: str, source: str = "") -> None:
        """Log and hand on a transition the loop cannot see in a status (the controller's
        start, a failed tick). Call it from the loop thread, or before `start`."""
        self._emit(Transition(kind, self.controller.ticks, self._clock(), reason, source))

    def _emit(self, transition: Transition) -> None:
        level = logging.WARNING if transition.kind in WARNING_KINDS else logging.INFO
        log.log(level, "%s", transition.log_line())
        for sink in self._transition_sinks:
            try:
                sink(transition)
            except Exception:
                log.exception("a transition sink failed")

    # --- outputs (any thread) -----------------------------------------------------------

    @property
    def last_status(self) -> Status | None:
        with self._status_lock:
            return self._last_status

    def stats(self) -> LoopStats:
        """Timing over the last `stats_window` ticks, refreshed by the loop about twice a
        second (so reading it, from any thread, costs nothing in the loop's hot path)."""
        return self._stats

    def _compute_stats(self) -> LoopStats:
        periods = np.array(self._periods, dtype=float)
        if periods.size < 2:
            return LoopStats(math.nan, math.nan, math.nan, math.nan, self._rate.late)
        err = np.abs(periods - self.controller.config.dt)
        return LoopStats(
            float(1.0 / periods.mean()),
            float(np.median(err)),
            float(np.percentile(err, 99)),
            float(err.max()),
            self._rate.late,
        )

    # --- lifetime -----------------------------------------------------------------------

    def start(self) -> None:
        if self._thread is not None:
            raise RuntimeError("the control loop is already running")
        self._stop_requested.clear()
        self._thread = threading.Thread(target=self._run, name="cram-control-loop", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 2.0) -> None:
        self._stop_requested.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def __enter__(self) -> ControlLoop:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def _drain_events(self) -> list[Event]:
        with self._events_lock:
            events = list(self._events)
            self._events.clear()
        return events

    def step_once(self) -> tuple[Command, Status]:
        """Run one tick now (the loop thread calls this; tests may too, without the thread)."""
        inputs = TickInputs(
            target=self._target.take(),
            twist=self._twist.take(),
            joint_jog=self._joint_jog.take(),
            measured=self._measured.take(),
            drive_alive=self._alive.take(),
            events=self._drain_events(),
            drive_fault=self.drive_guard.take_report(),
        )
        now = self._clock()
        environment = self._environment.take()
        if environment is not None:
            self.controller.replace_environment(now, environment[0])
        tick = self.controller.ticks + 1
        publish = tick % self._status_every == 0
        # a hook (the recorder) may read every tick's measures: they are computed when read
        detail = publish or bool(self._tick_hooks)
        cmd, status = self.controller.tick(now, inputs, detail=detail)
        try:
            self._sink.publish_command(cmd.position, cmd.velocity, command_flags(cmd))
        except Exception:  # the bus must never stop the loop
            log.exception("publishing a command failed")
        prev = self._last_status
        with self._status_lock:
            self._last_status = status
        if publish or prev is None or prev.code is not status.code:
            for sink in self._status_sinks:
                try:
                    sink.publish_status(status)
                except Exception:
                    log.exception("publishing the status failed")
        for transition in self._monitor.observe(status, inputs):
            self._emit(transition)
        for hook in self._tick_hooks:
            try:
                hook(cmd, status, inputs)
            except Exception:
                log.exception("a tick hook failed")
        return cmd, status

    def _run(self) -> None:
        last_start = None
        stats_at = -math.inf
        failing = False

        def tick(now: float) -> None:
            nonlocal last_start, stats_at, failing
            if last_start is not None:
                self._periods.append(now - last_start)
                if now - stats_at > STATS_REFRESH_S:
                    self._stats = self._compute_stats()
                    stats_at = now
            else:
                stats_at = now
            last_start = now
            try:
                self.step_once()
                failing = False
            except Exception as exc:  # never let a bug end the loop silently: log and hold
                log.exception("control tick failed; stopping motion")
                if not failing:  # one transition for a run of failing ticks
                    self.note(TransitionKind.FAULT, f"control tick failed: {exc!r}", "loop")
                failing = True
                self.submit_event(
                    Event(EventKind.STOP, reason="a control tick failed", source="loop")
                )

        self._rate.run(tick, self._stop_requested)


def try_realtime_priority(priority: int = 50) -> bool:
    """Ask for SCHED_FIFO for this process; log a warning and return False where refused."""
    import os

    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, PermissionError, OSError) as exc:
        log.warning("SCHED_FIFO not available (%s); running with normal priority", exc)
        return False
    log.info("running with SCHED_FIFO priority %d", priority)
    return True
