"""The Zenoh link between the web process and the controller process (JSON messages).

Key expressions, with `<id>` the robot id::

    cram/<id>/ctrl/target    web -> controller   {"position": [..], "wxyz": [..], "source": ".."}
    cram/<id>/ctrl/twist     web -> controller   {"linear", "angular", "frame", "duration", ...}
    cram/<id>/ctrl/joints    web -> controller   {"velocity", "duration", "source"}
    cram/<id>/ctrl/event     web -> controller   {"type": "stop"|"enable"|"config"|"rejected", ...}
    cram/<id>/ctrl/status    controller -> web   the controller's Status as JSON (~100 Hz)
    cram/<id>/ctrl/config    queryable on the controller: its current configuration
    cram/<id>/ctrl/environment  web -> controller  {"urdf": "<URDF text>" | null, "source"}

An environment message (at most `MAX_ENVIRONMENT_MESSAGE_BYTES`) is validated and its
`CollisionChecker` built in the endpoint's own worker thread (100 ms or more, never in a
Zenoh callback nor in the control loop), then handed to the loop, which swaps it in at a
tick boundary (`ControlLoop.submit_environment`); the status's `environment_version` counts
the swaps. The client keeps the environment in force (`ControllerClient.environment`): a
sent one becomes it once a status reports the swap.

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
import os
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from cram_teleop.control.loop import ControlLoop
from cram_teleop.control.messages import Event, EventKind
from cram_teleop.control.ports import CONTROLLER_TIMEOUT_S, controller_gone
from cram_teleop.control.status import Status
from cram_teleop.core.collision import CollisionChecker
from cram_teleop.core.environment import LoadedEnvironment
from cram_teleop.core.inputs import joint_jog_from_json, pose_from_json, twist_from_json
from cram_teleop.errors import InvalidInput

log = logging.getLogger(__name__)

MAX_MESSAGE_BYTES = 64 * 1024
MAX_ENVIRONMENT_MESSAGE_BYTES = 4 * 1024 * 1024
"""An environment message: a URDF of at most 1 MiB (the API's limit), JSON-escaped."""
STOP_RESEND_S = 0.1  # a stop asked for while the controller was gone: re-sent this often
TARGET_RESEND_S = 0.1
"""A target that no status shows after this long is sent again (its put may have been dropped:
targets go with `CongestionControl.DROP`, which a saturated machine's queue does drop)."""
TARGET_RESEND_GIVE_UP_S = 1.0
"""How long a target is sent again at most (a controller that will not take it: logged)."""
POSE_MATCH_TOL = 1e-9  # the controller re-normalises the quaternion: allow a few ulps


def same_pose(a: dict | None, b: dict, tol: float = POSE_MATCH_TOL) -> bool:
    """Whether two `{"position", "wxyz"}` dicts are the same pose (within `tol`)."""
    if not a:
        return False
    try:
        pairs = [*zip(a["position"], b["position"], strict=True)]
        pairs += [*zip(a["wxyz"], b["wxyz"], strict=True)]
        return all(math.isclose(x, y, rel_tol=0.0, abs_tol=tol) for x, y in pairs)
    except (KeyError, TypeError, ValueError):
        return False


def ctrl_keys(robot_id: str) -> dict[str, str]:
    base = f"cram/{robot_id}/ctrl"
    names = ("target", "twist", "joints", "event", "status", "config", "environment")
    return {k: f"{base}/{k}" for k in names}


def _finite_json(obj: Any) -> str:
    return json.dumps(obj, allow_nan=False, separators=(",", ":"))


def _parse(payload: bytes, limit: int = MAX_MESSAGE_BYTES) -> dict:
    if len(payload) > limit:
        raise InvalidInput(f"message of {len(payload)} bytes exceeds {limit}")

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
        build_checker: builds the checker of an environment's URDF text (None: no
            environment), raising InvalidInput; None: environment messages are refused.
    """

    def __init__(
        self,
        session: zenoh.Session,
        robot_id: str,
        loop: ControlLoop,
        n: int,
        build_checker: Callable[[str | None], CollisionChecker | None] | None = None,
    ):
        self._session = session
        self._loop = loop
        self._n = n
        self._build_checker = build_checker
        self._env_pending: list[dict] = []  # newest last; the worker takes the newest
        self._env_cond = threading.Condition()
        self._env_closed = False
        self._env_worker: threading.Thread | None = None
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
            session.declare_subscriber(
                self.keys["environment"],
                self._wrap(self._on_environment, MAX_ENVIRONMENT_MESSAGE_BYTES),
            ),
        ]

    def _wrap(
        self, handler: Callable[[dict], None], limit: int = MAX_MESSAGE_BYTES
    ) -> Callable[[zenoh.Sample], None]:
        def callback(sample: zenoh.Sample) -> None:
            try:
                handler(_parse(sample.payload.to_bytes(), limit))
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

    def _on_environment(self, d: dict) -> None:
        urdf = d.get("urdf")
        if urdf is not None and not isinstance(urdf, str):
            raise InvalidInput("environment message: 'urdf' must be URDF text or null")
        if self._build_checker is None:
            raise InvalidInput("environment refused: this controller cannot load environments")
        with self._env_cond:  # hand over to the worker: building takes 100 ms or more
            self._env_pending = [{"urdf": urdf, "source": str(d.get("source", "bus"))}]
            if self._env_worker is None:
                self._env_worker = threading.Thread(
                    target=self._environment_worker, name="cram-environment", daemon=True
                )
                self._env_worker.start()
            self._env_cond.notify()

    def _environment_worker(self) -> None:
        """Build each environment's checker off the control thread, then hand it over.

        The thread drops the real-time policy it inherited from the controller process
        (SCHED_FIFO, `app.harness`): a build must never compete with the loop at its
        priority. The loop can still wait for the GIL during one Pinocchio call of the build
        (boost.python holds it; a few ms each), which is why it happens while the arm is
        stopped only.
        """
        with contextlib.suppress(AttributeError, OSError):  # Linux: 0 is this thread
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        while True:
            with self._env_cond:
                self._env_cond.wait_for(lambda: self._env_pending or self._env_closed)
                if self._env_closed:
                    return
                d = self._env_pending.pop()
                self._env_pending.clear()
            try:
                checker = self._build_checker(d["urdf"])
            except InvalidInput as exc:
                reason = f"environment refused: {exc}"
                self._loop.submit_event(
                    Event(EventKind.REJECTED, reason=reason, source=d["source"])
                )
                continue
            except Exception:
                log.exception("building the environment's checker failed")
                reason = "environment refused: building its checker failed (see the log)"
                self._loop.submit_event(
                    Event(EventKind.REJECTED, reason=reason, source=d["source"])
                )
                continue
            self._loop.submit_environment(checker)

    def _on_config_query(self, query: zenoh.Query) -> None:
        try:
            query.reply(self.keys["config"], _finite_json(self._loop.controller.config.to_json()))
        except Exception:
            log.exception("answering a config query failed")

    def publish_status(self, status: Status) -> None:
        """StatusSink: put the status as JSON (never blocks)."""
        d = status.to_json()  # strict JSON already
        d["loop"] = self._loop.stats().to_json(self._loop.controller.config.rate_hz)
        self._status_pub.put(json.dumps(d, separators=(",", ":")))

    def close(self) -> None:
        with self._env_cond:
            self._env_closed = True
            self._env_cond.notify()
        for e in [*self._entities, self._status_pub]:
            try:
                e.undeclare()
            except zenoh.ZError:
                pass


class ControllerClient:
    """Web side: sends inputs to the controller and keeps the newest status.

    The controller is *gone* when no status came for `CONTROLLER_TIMEOUT_S`: `status` is then
    `controller_gone(last status)` (code CONTROLLER_LOST, not enabled). A stop stays pending
    until a status reports the stop latched; statuses that do not are answered by sending it
    again (at most every `STOP_RESEND_S`), so a stop sent to a controller that dies, or while
    it is gone, reaches the one that comes back.

    The newest target stays pending too, until a status shows the controller tracking it:
    targets go with `CongestionControl.DROP` (a put never blocks the web process), and a
    saturated machine's queue drops some, the newest included. While statuses come from an
    enabled, unstopped controller that tracks another target, the pending one is sent again
    every `TARGET_RESEND_S`, for at most `TARGET_RESEND_GIVE_UP_S`. A twist, a joint jog or a
    stop supersedes it, and a status of a disabled or stopped controller drops it (the API
    takes no target then; a stale one must not reach a controller enabled later).

    Args:
        session: open Zenoh session.
        robot_id: robot id.
        clock: monotonic clock [s] (for tests).
    """

    def __init__(
        self, session: zenoh.Session, robot_id: str, clock: Callable[[], float] = time.monotonic
    ):
        self._session = session
        self._clock = clock
        self.keys = ctrl_keys(robot_id)
        drop = zenoh.CongestionControl.DROP
        self._pubs = {
            name: session.declare_publisher(self.keys[name], congestion_control=drop, express=True)
            for name in ("target", "twist", "joints")
        }
        self._event_pub = session.declare_publisher(
            self.keys["event"], congestion_control=zenoh.CongestionControl.BLOCK, express=True
        )
        # BLOCK: a dropped environment would only time out; the API's thread may wait
        self._environment_pub = session.declare_publisher(
            self.keys["environment"], congestion_control=zenoh.CongestionControl.BLOCK
        )
        self._initial_environment: LoadedEnvironment | None = None
        self._environment: LoadedEnvironment | None = None
        self._sent_environment: tuple[LoadedEnvironment | None, int] | None = None
        self._environment_version = 0
        self._status: dict | None = None
        self._status_at = -math.inf
        self._pending_stop: str | None = None  # source of a stop sent while it was gone
        # the newest target no status has shown yet: (message, pose, first sent, last sent at)
        self._pending_target: tuple[str, dict, float, float] | None = None
        self._stop_resent_at = -math.inf
        self._status_lock = threading.Lock()
        self._status_cond = threading.Condition(self._status_lock)
        self._listeners: list[Callable[[dict], None]] = []
        self._sub = session.declare_subscriber(self.keys["status"], self._on_status)

    def _on_status(self, sample: zenoh.Sample) -> None:
        try:
            d = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        if not isinstance(d, dict):
            return
        d["controller_connected"] = True
        resend = None
        with self._status_cond:
            self._status = d
            self._status_at = now = self._clock()
            self._follow_environment(d)
            if self._pending_stop is not None:
                if d.get("stop_latched"):
                    self._pending_stop = None
                elif now - self._stop_resent_at >= STOP_RESEND_S:
                    resend, self._stop_resent_at = self._pending_stop, now
            if self._pending_target is not None and self._follow_target(d, now):
                # under the lock, as send_target's put: a newer target is never overtaken
                self._pubs["target"].put(self._pending_target[0])
            self._status_cond.notify_all()
        if resend is not None:
            log.warning("the controller is back: sending again the stop asked by %s", resend)
            self.send_event("stop", resend, reason="stop asked while the controller was gone")
        for listener in list(self._listeners):
            try:
                listener(d)
            except Exception:
                log.exception("status listener failed")

    def _follow_target(self, d: dict, now: float) -> bool:
        """The pending target after status `d` (under the status lock): done when `d` tracks
        it, dropped when the controller is disabled or stopped or after
        `TARGET_RESEND_GIVE_UP_S`; True when it is due to be sent again (`TARGET_RESEND_S`)."""
        message, pose, first, last = self._pending_target
        if same_pose(d.get("target"), pose) or d.get("stop_latched") or not d.get("enabled"):
            self._pending_target = None
        elif now - first > TARGET_RESEND_GIVE_UP_S:
            self._pending_target = None
            log.warning("no status shows the target sent %.1f s ago: not sent again", now - first)
        elif now - last >= TARGET_RESEND_S:
            self._pending_target = (message, pose, first, now)
            return True
        return False

    def _follow_environment(self, d: dict) -> None:
        """The environment in force after status `d` (under the status lock): a sent one
        once the controller's `environment_version` passed the one it was sent at; the
        start-up one when the version went back (a restarted controller loads its file)."""
        version = d.get("environment_version", 0)
        if not isinstance(version, int):
            return
        if version < self._environment_version:
            self._environment, self._sent_environment = self._initial_environment, None
        elif self._sent_environment is not None and version > self._sent_environment[1]:
            self._environment, self._sent_environment = self._sent_environment[0], None
        self._environment_version = version

    @property
    def environment(self) -> LoadedEnvironment | None:
        """The environment in force (None: none)."""
        with self._status_lock:
            return self._environment

    def set_environment(self, loaded: LoadedEnvironment | None) -> None:
        """The environment the controller starts with (serve's `--environment`)."""
        with self._status_lock:
            self._initial_environment = self._environment = loaded

    def send_environment(
        self, loaded: LoadedEnvironment | None, urdf: str | None, source: str
    ) -> None:
        """Replace the controller's environment by `loaded` (its URDF text `urdf`; both None:
        remove it). It becomes `environment` once a status reports the swap."""
        with self._status_lock:
            version = (self._status or {}).get("environment_version", 0)
            self._sent_environment = (loaded, version if isinstance(version, int) else 0)
        self._environment_pub.put(_finite_json({"urdf": urdf, "source": source}))

    def add_status_listener(self, fn: Callable[[dict], None]) -> None:
        """Call `fn(status_dict)` on every status (in a Zenoh thread: hand over, do not block)."""
        self._listeners.append(fn)

    def remove_status_listener(self, fn: Callable[[dict], None]) -> None:
        """Stop calling `fn` (no-op if it was not added)."""
        with contextlib.suppress(ValueError):
            self._listeners.remove(fn)

    @property
    def connected(self) -> bool:
        """Whether a status came within the last `CONTROLLER_TIMEOUT_S`."""
        with self._status_lock:
            return self._clock() - self._status_at <= CONTROLLER_TIMEOUT_S

    @property
    def status(self) -> dict | None:
        """The newest status received (as `controller_gone` of it when the controller is
        gone), or None."""
        with self._status_lock:
            s, fresh = self._status, self._clock() - self._status_at <= CONTROLLER_TIMEOUT_S
        return s if s is None or fresh else controller_gone(s)

    def wait_status(self, predicate: Callable[[dict], bool], timeout: float) -> dict | None:
        """Block until a status satisfies `predicate` (or timeout); returns it or None."""
        with self._status_cond:
            ok = self._status_cond.wait_for(
                lambda: self._status is not None and predicate(self._status), timeout
            )
            return self._status if ok else None

    def send_target(self, pose: dict, source: str) -> None:
        message = _finite_json({**pose, "source": source})
        with self._status_lock:  # the put too: a resend of an older one never follows it
            now = self._clock()
            self._pending_target = (message, pose, now, now)
            self._pubs["target"].put(message)

    def send_twist(self, twist: dict, source: str) -> None:
        self._supersede_target()
        self._pubs["twist"].put(_finite_json({**twist, "source": source}))

    def send_joint_jog(self, jog: dict, source: str) -> None:
        self._supersede_target()
        self._pubs["joints"].put(_finite_json({**jog, "source": source}))

    def _supersede_target(self) -> None:
        with self._status_lock:
            self._pending_target = None

    def send_event(self, kind: str, source: str, **extra) -> None:
        self._event_pub.put(_finite_json({"type": kind, "source": source, **extra}))

    def stop(self, source: str) -> None:
        # pending until a status says the stop is latched: a controller that dies before it
        # latches, or is gone, gets it again when it (or its successor) is back
        with self._status_lock:
            self._pending_stop = source
            self._stop_resent_at = self._clock()
            self._pending_target = None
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
        for e in [*self._pubs.values(), self._event_pub, self._environment_pub, self._sub]:
            try:
                e.undeclare()
            except zenoh.ZError:
                pass
