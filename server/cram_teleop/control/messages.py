"""What one controller tick reads and writes besides its status: the drive's measured state,
discrete events, the inputs the loop gathered for the tick, and the motor command.

Plain immutable values (`TickInputs` is filled once per tick by the loop); the recorder
writes them and replay reads them back (`cram_teleop.adapters.recording_format`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum

import numpy as np

from cram_teleop.control.drive_guard import DriveFaultReport
from cram_teleop.core.inputs import JointJog, PoseTarget, TwistJog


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
    drive_fault: DriveFaultReport | None = None  # the newest state rejected at the boundary


@dataclass(frozen=True)
class Command:
    """A motor command: position (n,) [m, rad], velocity (n,) [m/s, rad/s], flags."""

    position: np.ndarray
    velocity: np.ndarray
    enabled: bool
    stop_latched: bool

    @classmethod
    def of(cls, position: np.ndarray, velocity: np.ndarray, enabled: bool, stop_latched: bool):
        """`Command(position, velocity, enabled, stop_latched)` without the frozen
        dataclass's per-field `object.__setattr__` (the controller makes one every tick)."""
        cmd = object.__new__(cls)
        cmd.__dict__.update(
            position=position, velocity=velocity, enabled=enabled, stop_latched=stop_latched
        )
        return cmd


__all__ = ["Command", "Event", "EventKind", "MeasuredState", "TickInputs"]
