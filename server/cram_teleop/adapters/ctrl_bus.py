"""The Zenoh link between the web process and the controller process (JSON messages).

Key expressions, with `<id>` the robot id::

    cram/<id>/ctrl/target    web -> controller   {"position": [..], "wxyz": [..], "source": ".."}
    cram/<id>/ctrl/twist     web -> controller   {"linear", "angular", "frame", "duration", ...}
    cram/<id>/ctrl/joints    web -> controller   {"velocity", "duration", "source"}
    cram/<id>/ctrl/event     web -> controller   {"type": "stop"|"enable"|"config"|"rejected", ...}
    cram/<id>/ctrl/status    controller -> web   the controller's Status as JSON (~100 Hz)
    cram/<id>/ctrl/config    queryable on the controller: its current configuration

Everything arriving at the controller is validated again here (the bus is a boundary too):
a malformed message never reaches a mailbox; it is counted and reported as INVALID_INPUT.
Stop events use `CongestionControl.BLOCK` so that a stop is never dropped; everything else
uses DROP and never blocks.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import threading
from collections.abc import Callable
from typing import Any

import zenoh

from cram_teleop.control.controller import Event, EventKind, Status
from cram_teleop.control.loop import ControlLoop
from cram_teleop.core.inputs import joint_jog_from_json, pose_from_json, twist_from_json
from cram_teleop.errors import InvalidInput

log = logging.getLogger(__name__)

MAX_MESSAGE_BYTES = 64 * 1024


def ctrl_keys(robot_id: str) -> dict[str, str]:
    base = f"cram/{robot_id}/ctrl"
    return {k: f"{base}/{k}" for k in ("target", "twist", "joints", "event", "status", "config")}


def _finite_json(obj: Any) -> str:
    return json.dumps(obj, allow_nan=False, separators=(",", ":"))


def _json_safe(obj: Any) -> Any:
    """Replace non-finite floats by None (JSON has no NaN)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_json_safe(v) for v in obj]
    return obj


def _parse(payload: bytes) -> dict:
    if len(payload) > MAX_MESSAGE_BYTES:
        raise InvalidInput(f"message of {len(payload)} bytes exceeds {MAX_MESSAGE_BYTES}")

    def no_constants(name: str):
        raise InvalidInput(f"non-finite number {name} in message")

    try:
        d = json.loads(payload, parse_constant=no_constants)
    except (ValueError, UnicodeDecodeError) as exc:
        if isinstance(exc, InvalidInput):
            raise
        raise InvalidInput(f"malformed JSON: {exc}") from exc
    if not isinstance(d, dict):
        raise InvalidInput("expected a JSON object")
    return d


class ControllerEndpoint:
    """Controller side: feeds validated inputs into the loop, publishes status, serves config.

    Args:
        session: open Zenoh session.
        robot_id: robot id.
        loop: the control loop to feed.
        n: number of joints (for joint jogs).
    """

    def __init__(self, session: zenoh.Session, robot_id: str, loop: ControlLoop, n: int):
        self._session = session
        self._loop = loop
        self._n = n
        self.keys = ctrl_keys(robot_id)
        self.rejected = 0
        self._lock = threading.Lock()
        self._status_pub = session.declare_publisher(
            self.keys["status"], congestion_control=zenoh.CongestionControl.DROP, express=True
        )
        self._entities = [
            session.declare_subscriber(self.keys["target"], self._wrap(self._on_target)),
            session.declare_subscriber(self.keys["twist"], self._wrap(self._on_twist)),
            session.declare_subscriber(self.keys["joints"], self._wrap(self._on_joints)),
            session.declare_subscriber(self.keys["event"], self._wrap(self._on_event)),
            session.declare_queryable(self.keys["config"], self._on_config_query),
        ]

    def _wrap(self, handler: Callable[[dict], None]) -> Callable[[zenoh.Sample], None]:
        def callback(sample: zenoh.Sample) -> None:
            try:
                handler(_parse(sample.payload.to_bytes()))
            except InvalidInput as exc:
                with self._lock:
                    self.rejected += 1
                log.warning("rejected %s: %s", sample.key_expr, exc)
                self._loop.submit_event(Event(EventKind.REJECTED, reason=str(exc)))
            except Exception:
                log.exception("handling %s failed", sample.key_expr)

        return callback

    def _on_target(self, d: dict) -> None:
        source = str(d.pop("source", "bus"))
        self._loop.submit_target(pose_from_json(d), source)

    def _on_twist(self, d: dict) -> None:
        source = str(d.pop("source", "bus"))
        self._loop.submit_twist(twist_from_json(d), source)

    def _on_joints(self, d: dict) -> None:
        source = str(d.pop("source", "bus"))
        self._loop.submit_joint_jog(joint_jog_from_json(d, self._n), source)

    def _on_event(self, d: dict) -> None:
        kind = d.get("type")
        source = str(d.get("source", "bus"))
        try:
            event_kind = EventKind(kind)
        except ValueError as exc:
            raise InvalidInput(
                f"event type {kind!r}: expected stop, enable, config or rejected"
            ) from exc
        if event_kind is EventKind.CONFIG:
            config = d.get("config")
            if not isinstance(config, dict):
                raise InvalidInput("config event needs a 'config' object")
            self._loop.submit_event(Event(EventKind.CONFIG, config=config, source=source))
        else:
            self._loop.submit_event(
                Event(event_kind, reason=str(d.get("reason", "")), source=source)
            )

    def _on_config_query(self, query: zenoh.Query) -> None:
        try:
            query.reply(self.keys["config"], _finite_json(self._loop.controller.config.to_json()))
        except Exception:
            log.exception("answering a config query failed")

    def publish_status(self, status: Status) -> None:
        """StatusSink: put the status as JSON (never blocks)."""
        d = status.to_json()
        stats = self._loop.stats()
        d["loop"] = {
            "rate_hz": stats.rate_hz,
            "period_error_median_s": stats.period_error_median_s,
            "period_error_p99_s": stats.period_error_p99_s,
            "period_error_max_s": stats.period_error_max_s,
            "overruns": stats.overruns,
            "rate_setpoint_hz": self._loop.controller.config.rate_hz,
        }
        self._status_pub.put(json.dumps(_json_safe(d), separators=(",", ":")))

    def close(self) -> None:
        for e in [*self._entities, self._status_pub]:
            try:
                e.undeclare()
            except zenoh.ZError:
                pass


class ControllerClient:
    """Web side: sends inputs to the controller and keeps the newest status.

    Args:
        session: open Zenoh session.
        robot_id: robot id.
    """

    def __init__(self, session: zenoh.Session, robot_id: str):
        self._session = session
        self.keys = ctrl_keys(robot_id)
        drop = zenoh.CongestionControl.DROP
        self._pubs = {
            name: session.declare_publisher(self.keys[name], congestion_control=drop, express=True)
            for name in ("target", "twist", "joints")
        }
        self._event_pub = session.declare_publisher(
            self.keys["event"], congestion_control=zenoh.CongestionControl.BLOCK, express=True
        )
        self._status: dict | None = None
        self._status_lock = threading.Lock()
        self._status_cond = threading.Condition(self._status_lock)
        self._listeners: list[Callable[[dict], None]] = []
        self._sub = session.declare_subscriber(self.keys["status"], self._on_status)

    def _on_status(self, sample: zenoh.Sample) -> None:
        try:
            d = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        with self._status_cond:
            self._status = d
            self._status_cond.notify_all()
        for listener in list(self._listeners):
            try:
                listener(d)
            except Exception:
                log.exception("status listener failed")

    def add_status_listener(self, fn: Callable[[dict], None]) -> None:
        """Call `fn(status_dict)` on every status (in a Zenoh thread: hand over, do not block)."""
        self._listeners.append(fn)

    def remove_status_listener(self, fn: Callable[[dict], None]) -> None:
        """Stop calling `fn` (no-op if it was not added)."""
        with contextlib.suppress(ValueError):
            self._listeners.remove(fn)

    @property
    def status(self) -> dict | None:
        """The newest status received, or None."""
        with self._status_lock:
            return self._status

    def wait_status(self, predicate: Callable[[dict], bool], timeout: float) -> dict | None:
        """Block until a status satisfies `predicate` (or timeout); returns it or None."""
        with self._status_cond:
            ok = self._status_cond.wait_for(
                lambda: self._status is not None and predicate(self._status), timeout
            )
            return self._status if ok else None

    def send_target(self, pose: dict, source: str) -> None:
        self._pubs["target"].put(_finite_json({**pose, "source": source}))

    def send_twist(self, twist: dict, source: str) -> None:
        self._pubs["twist"].put(_finite_json({**twist, "source": source}))

    def send_joint_jog(self, jog: dict, source: str) -> None:
        self._pubs["joints"].put(_finite_json({**jog, "source": source}))

    def send_event(self, kind: str, source: str, **extra) -> None:
        self._event_pub.put(_finite_json({"type": kind, "source": source, **extra}))

    def stop(self, source: str) -> None:
        self.send_event("stop", source)

    def enable(self, source: str) -> None:
        self.send_event("enable", source)

    def configure(self, patch: dict, source: str) -> None:
        self.send_event("config", source, config=patch)

    def report_rejected(self, reason: str, source: str) -> None:
        self.send_event("rejected", source, reason=reason)

    def get_config(self, timeout: float = 1.0) -> dict | None:
        """The controller's current configuration, or None if it does not answer in time."""
        for reply in self._session.get(self.keys["config"], timeout=timeout):
            try:
                return json.loads(reply.ok.payload.to_bytes())
            except (AttributeError, ValueError, TypeError):
                continue
        return None

    def close(self) -> None:
        for e in [*self._pubs.values(), self._event_pub, self._sub]:
            try:
                e.undeclare()
            except zenoh.ZError:
                pass
