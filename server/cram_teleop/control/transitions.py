"""Safety transitions: stop, enable, drive lost and back, fault, configuration, start-up.

`TransitionMonitor.observe` compares each tick's status with the previous one and names what
changed, with its reason taken from the tick's inputs (who sent the stop or the enable, the
configuration patch, whether the drive's liveliness token vanished or its states stopped).
It runs in the loop thread after every tick and costs a few comparisons; a transition is
reported once, when it happens, never per tick. The loop logs each one and hands it to its
transition sinks (the session recorder).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from enum import Enum

from cram_teleop.control.controller import Controller, EventKind, Status, StatusCode, TickInputs


class TransitionKind(str, Enum):
    """What changed."""

    CONTROLLER_START = "controller_start"
    STOP = "stop"
    ENABLE = "enable"
    DRIVE_LOST = "drive_lost"
    DRIVE_BACK = "drive_back"
    FAULT = "fault"
    CONFIG = "config"


WARNING_KINDS = frozenset({TransitionKind.STOP, TransitionKind.DRIVE_LOST, TransitionKind.FAULT})
"""Kinds logged as warnings (the others as info)."""

_EXPLAINED_HOLDS = frozenset({StatusCode.ESTOP, StatusCode.DRIVE_LOST})


@dataclass(frozen=True)
class Transition:
    """One safety transition.

    Attributes:
        kind: what changed.
        tick: the controller tick it happened in (0: before the first tick).
        time: the loop clock [s].
        reason: why, in words.
        source: who asked for it (a client id), or "".
    """

    kind: TransitionKind
    tick: int
    time: float
    reason: str
    source: str = ""

    def to_json(self) -> dict:
        return {
            "kind": self.kind.value,
            "tick": self.tick,
            "time": self.time,
            "reason": self.reason,
            "source": self.source,
        }

    def log_line(self) -> str:
        who = f" (by {self.source})" if self.source else ""
        return f"safety: {self.kind.value} at tick {self.tick}{who}: {self.reason}"


class TransitionMonitor:
    """Finds the transitions between consecutive statuses (loop thread only).

    Args:
        controller: the controller observed (its configuration gives the drive timeout).
    """

    def __init__(self, controller: Controller) -> None:
        self._controller = controller
        self._prev: Status | None = None
        self._last_seq: int | None = None
        self._last_state_at = -math.inf  # loop clock of the newest state with a new seq
        self._token_gone_at = -math.inf  # loop clock of the newest liveliness DELETE

    def observe(self, status: Status, inputs: TickInputs) -> list[Transition]:
        """The transitions from the previous status to `status`, caused by `inputs`."""
        m = inputs.measured
        if m is not None and m.seq != self._last_seq:
            self._last_seq, self._last_state_at = m.seq, m.received_at
        if inputs.drive_alive is False:
            self._token_gone_at = status.time
        prev, self._prev = self._prev, status
        if prev is None:  # before the first tick: no drive, not enabled, as it started
            prev = dataclasses.replace(status, drive_connected=False, enabled=False)
        out: list[Transition] = []

        def add(kind: TransitionKind, reason: str, source: str = "") -> None:
            out.append(Transition(kind, status.tick, status.time, reason, source))

        events = list(inputs.events)
        if status.drive_connected and not prev.drive_connected:
            add(TransitionKind.DRIVE_BACK, "drive states arrive again")
        elif prev.drive_connected and not status.drive_connected:
            add(TransitionKind.DRIVE_LOST, self._loss_reason(status.time))
        if status.stop_latched and not prev.stop_latched:
            stops = [e for e in events if e.kind is EventKind.STOP]
            source = stops[0].source if stops else ""
            why = (stops[0].reason if stops else "") or "stop requested"
            add(TransitionKind.STOP, why, source)
        if status.enabled and not prev.enabled:
            enables = [e for e in events if e.kind is EventKind.ENABLE]
            if enables:
                add(TransitionKind.ENABLE, "explicit enable", enables[0].source)
            else:
                add(TransitionKind.ENABLE, "the drive's first connection (enable_on_connect)")
        held = not status.enabled and status.code not in _EXPLAINED_HOLDS
        if held and status.code is not prev.code:
            detail = f": {status.last_rejection}" if status.last_rejection else ""
            add(TransitionKind.FAULT, f"status {status.code.value}{detail}")
        if status.config_version != prev.config_version:
            patches = [e for e in events if e.kind is EventKind.CONFIG]
            keys = sorted({k for e in patches for k in (e.config or {})})
            source = patches[-1].source if patches else ""
            add(
                TransitionKind.CONFIG,
                f"configuration version {status.config_version}: {', '.join(keys) or 'patched'}",
                source,
            )
        return out

    def _loss_reason(self, now: float) -> str:
        if self._token_gone_at > self._last_state_at:
            return "the drive's liveliness token vanished and no state followed"
        timeout = self._controller.config.drive_timeout_s
        age = now - self._last_state_at
        if not math.isfinite(age):
            return "no drive state received yet"
        return f"no new drive state for {age * 1e3:.0f} ms (timeout {timeout * 1e3:.0f} ms)"


__all__ = ["WARNING_KINDS", "Transition", "TransitionKind", "TransitionMonitor"]
