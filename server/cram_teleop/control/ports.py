"""The small interface the web-side adapters (API, viser scene) use to reach the controller.

`cram_teleop.adapters.ctrl_bus.ControllerClient` implements it over Zenoh; the API and the
scene depend only on this Protocol, never on each other or on Zenoh.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

from cram_teleop.control.status import StatusCode
from cram_teleop.core.environment import LoadedEnvironment

CONTROLLER_TIMEOUT_S = 0.5
"""No status for this long [s] means the controller is gone (crashed, restarting, hung or
unreachable); it publishes about 100 a second."""
CONTROLLER_LOST = StatusCode.CONTROLLER_LOST
"""The status code the web side shows while the controller is gone."""


def controller_gone(status: dict) -> dict:
    """The last status of a controller that is gone: `controller_connected` false, code
    `CONTROLLER_LOST`, not enabled (nothing it said about motion holds any more); the other
    fields are its last values."""
    gone = {"controller_connected": False, "code": CONTROLLER_LOST.value, "enabled": False}
    return {**status, **gone}


class ControllerPort(Protocol):
    """Send inputs to the controller; read its newest status (a JSON-like dict).

    Every `send_*` is fire-and-forget and never blocks for long; the controller validates
    again and reports rejections as INVALID_INPUT in its status.

    The status dict has the keys of `cram_teleop.control.status.Status.to_json` plus
    `"loop"` (the loop's statistics, keys as `cram_teleop.control.loop.LOOP`) and
    `"controller_connected"` (absent means true): after `CONTROLLER_TIMEOUT_S` without a new
    status it is `controller_gone(last status)`.
    """

    def send_target(self, pose: dict, source: str) -> None:
        """`pose` = {"position": [x, y, z] (m, base frame), "wxyz": [w, x, y, z]}."""

    def send_twist(self, twist: dict, source: str) -> None:
        """{"linear": [m/s]*3, "angular": [rad/s]*3, "frame": "base"|"tool", "duration": s}."""

    def send_joint_jog(self, jog: dict, source: str) -> None:
        """{"velocity": [n values] or {"<index>": value}, "duration": s}."""

    def stop(self, source: str) -> None:
        """Latch the software stop (never needs the lease); while the controller is gone,
        the stop is sent again once it is back."""

    def enable(self, source: str) -> None:
        """Clear a latched stop or drive loss; starts no motion."""

    def configure(self, patch: dict, source: str) -> None:
        """Patch the controller configuration (keys as in `ControllerConfig.to_json`)."""

    def report_rejected(self, reason: str, source: str) -> None:
        """Tell the controller an input was refused upstream (it shows INVALID_INPUT)."""

    def get_config(self, timeout: float = 1.0) -> dict | None:
        """The controller's configuration, or None when it does not answer in time."""

    def send_environment(
        self, loaded: LoadedEnvironment | None, urdf: str | None, source: str
    ) -> None:
        """Replace the controller's environment (`urdf`: its URDF text, validated as
        `loaded`; both None: none). The controller swaps it in between ticks and counts it
        in its status's `environment_version` (or refuses it: INVALID_INPUT)."""

    @property
    def environment(self) -> LoadedEnvironment | None:
        """The environment in force (a sent one once the controller reported it)."""

    @property
    def status(self) -> dict | None:
        """The newest status, or None before the first one."""

    def wait_status(self, predicate: Callable[[dict], bool], timeout: float) -> dict | None:
        """Block until a status satisfies `predicate`; the status, or None on timeout."""

    def add_status_listener(self, fn: Callable[[dict], None]) -> None:
        """Call `fn(status)` on every status (from a bus thread: hand over, do not block)."""
