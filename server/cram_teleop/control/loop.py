"""The fixed-rate control loop: one thread owns the controller; inputs arrive via mailboxes.

Callbacks from other threads (zenoh, viser, HTTP) only call the `submit_*` methods, which
put a validated value into a one-slot mailbox (newest wins) or, for discrete events such as
stop, into a bounded queue (never dropped silently). The loop thread reads them once per
tick, calls `Controller.tick`, and hands the command to a `CommandSink` that must not block.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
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
from cram_teleop.core.inputs import JointJog, PoseTarget, TwistJog

log = logging.getLogger(__name__)

T = TypeVar("T")
MAX_PENDING_EVENTS = 256
STATS_REFRESH_S = 0.5  # how often the loop recomputes its timing statistics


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


@dataclass(frozen=True)
class LoopStats:
    """Timing of the loop over its recent ticks.

    Attributes:
        rate_hz: achieved tick rate [Hz].
        period_error_median_s: median |actual - nominal period| [s].
        period_error_p99_s: 99th percentile of it [s].
        period_error_max_s: maximum of it [s].
        overruns: ticks whose computation exceeded the period.
    """

    rate_hz: float
    period_error_median_s: float
    period_error_p99_s: float
    period_error_max_s: float
    overruns: int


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
        self._events: collections.deque[Event] = collections.deque()
        self.dropped_events = 0
        self._events_lock = threading.Lock()
        self._stop_requested = threading.Event()
        self._thread: threading.Thread | None = None
        self._periods = collections.deque(maxlen=stats_window)
        self._overruns = 0
        self._stats = LoopStats(math.nan, math.nan, math.nan, math.nan, 0)
        self._last_status: Status | None = None
        self._status_lock = threading.Lock()

    # --- inputs (any thread) ------------------------------------------------------------

    def submit_target(self, target: PoseTarget, source: str = "") -> None:
        self._target.put((target, self._clock(), source))

    def submit_twist(self, jog: TwistJog, source: str = "") -> None:
        self._twist.put((jog, self._clock(), source))

    def submit_joint_jog(self, jog: JointJog, source: str = "") -> None:
        self._joint_jog.put((jog, self._clock(), source))

    def submit_measured(self, position: np.ndarray, seq: int, flags: int = 0) -> None:
        self._measured.put(MeasuredState(position, seq, self._clock(), flags))

    def submit_drive_alive(self, alive: bool) -> None:
        self._alive.put(alive)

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
            return LoopStats(math.nan, math.nan, math.nan, math.nan, self._overruns)
        err = np.abs(periods - self.controller.config.dt)
        return LoopStats(
            float(1.0 / periods.mean()),
            float(np.median(err)),
            float(np.percentile(err, 99)),
            float(err.max()),
            self._overruns,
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
        )
        now = self._clock()
        tick = self.controller.ticks + 1
        detail = bool(self._tick_hooks) or tick % self._status_every == 0
        cmd, status = self.controller.tick(now, inputs, detail=detail)
        try:
            self._sink.publish_command(cmd.position, cmd.velocity, command_flags(cmd))
        except Exception:  # the bus must never stop the loop
            log.exception("publishing a command failed")
        prev = self._last_status
        with self._status_lock:
            self._last_status = status
        if detail or prev is None or prev.code is not status.code:
            for sink in self._status_sinks:
                try:
                    sink.publish_status(status)
                except Exception:
                    log.exception("publishing the status failed")
        for hook in self._tick_hooks:
            try:
                hook(cmd, status, inputs)
            except Exception:
                log.exception("a tick hook failed")
        return cmd, status

    def _run(self) -> None:
        clock = time.perf_counter
        next_deadline = clock()
        last_start = None
        stats_at = next_deadline
        while not self._stop_requested.is_set():
            dt = self.controller.config.dt
            now = clock()
            if last_start is not None:
                self._periods.append(now - last_start)
                if now - stats_at > STATS_REFRESH_S:
                    self._stats = self._compute_stats()
                    stats_at = now
            last_start = now
            try:
                self.step_once()
            except Exception:  # never let a bug end the loop silently: log and hold
                log.exception("control tick failed; stopping motion")
                self.stop_motion("loop")
            next_deadline += dt
            remaining = next_deadline - clock()
            if remaining > 0:
                time.sleep(remaining)
            else:
                self._overruns += 1
                if remaining < -5 * dt:  # far behind: re-phase instead of bursting
                    next_deadline = clock()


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
