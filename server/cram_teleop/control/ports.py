"""The small interface the web-side adapters (API, viser scene) use to reach the controller.

`cram_teleop.adapters.ctrl_bus.ControllerClient` implements it over Zenoh; the API and the
scene depend only on this Protocol, never on each other or on Zenoh.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol


class ControllerPort(Protocol):
    """Send inputs to the controller; read its newest status (a JSON-like dict).

    Every `send_*` is fire-and-forget and never blocks for long; the controller validates
    again and reports rejections as INVALID_INPUT in its status.

    The status dict has the keys of `cram_teleop.control.controller.Status.to_json` plus
    `"loop"`: `{"rate_hz", "period_error_p99_s", "overruns", "rate_setpoint_hz"}`.
    """

    def send_target(self, pose: dict, source: str) -> None:
        """`pose` = {"position": [x, y, z] (m, base frame), "wxyz": [w, x, y, z]}."""

    def send_twist(self, twist: dict, source: str) -> None:
        """{"linear": [m/s]*3, "angular": [rad/s]*3, "frame": "base"|"tool", "duration": s}."""

    def send_joint_jog(self, jog: dict, source: str) -> None:
        """{"velocity": [n values] or {"<index>": value}, "duration": s}."""

    def stop(self, source: str) -> None:
        """Latch the software stop (never needs the lease)."""

    def enable(self, source: str) -> None:
        """Clear a latched stop or drive loss; starts no motion."""

    def configure(self, patch: dict, source: str) -> None:
        """Patch the controller configuration (keys as in `ControllerConfig.to_json`)."""

    def report_rejected(self, reason: str, source: str) -> None:
        """Tell the controller an input was refused upstream (it shows INVALID_INPUT)."""

    def get_config(self, timeout: float = 1.0) -> dict | None:
        """The controller's configuration, or None when it does not answer in time."""

    @property
    def status(self) -> dict | None:
        """The newest status, or None before the first one."""

    def wait_status(self, predicate: Callable[[dict], bool], timeout: float) -> dict | None:
        """Block until a status satisfies `predicate`; the status, or None on timeout."""

    def add_status_listener(self, fn: Callable[[dict], None]) -> None:
        """Call `fn(status)` on every status (from a bus thread: hand over, do not block)."""
