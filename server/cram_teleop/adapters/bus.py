"""The Zenoh joint bus: configuration, session, typed publishers/subscribers and liveliness.

The only adapter that imports `zenoh`. Key expressions, with `<id>` the robot id::

    cram/<id>/joint/command   server -> drive, one `JointCommand` per control tick
    cram/<id>/joint/state     drive -> server, one `JointState` per drive tick (500 Hz)
    cram/<id>/alive/server    liveliness token of the server
    cram/<id>/alive/drive     liveliness token of the drive

Publishers use `CongestionControl.DROP` (a `put` never blocks on a slow or hung peer: a
control loop must not stall on the bus), `express=True` (no batching delay) and
`Priority.REAL_TIME`. Payloads are `cram_teleop.adapters.wire` version 1. States carry
Zenoh's source info (the publisher's id and the seq), so that a receiver can tell two
publishers on the state key apart (`on_state(..., with_source=True)`).

Callbacks given to `JointBus.on_command`, `on_state` and `watch_alive` run in Zenoh's own
threads: they must only validate and hand the message over (e.g. put it into a one-slot
mailbox), never touch controller state or do slow work.
"""

from __future__ import annotations

import json
import logging
import re
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Literal, NamedTuple

import zenoh

from cram_teleop.adapters import wire
from cram_teleop.errors import CramError, InvalidInput

__all__ = [
    "CONNECT_RETRY",
    "BusError",
    "JointBus",
    "Keys",
    "Mode",
    "Role",
    "build_config",
    "keys",
    "open_session",
    "sample_source",
]

log = logging.getLogger(__name__)

Mode = Literal["peer", "client"]
Role = Literal["server", "drive"]
ROLES: tuple[Role, ...] = ("server", "drive")
ROBOT_ID_PATTERN = re.compile(r"[A-Za-z0-9_-]+")
_U32_MASK = 0xFFFFFFFF


class BusError(CramError):
    """The Zenoh session could not be configured or opened (the message says why)."""


class Keys(NamedTuple):
    """The key expressions of one robot."""

    command: str
    state: str
    alive_server: str
    alive_drive: str

    def alive(self, role: Role) -> str:
        """Liveliness key of `role` ("server" or "drive")."""
        return self.alive_server if _check_role(role) == "server" else self.alive_drive


def keys(robot_id: str = "cram") -> Keys:
    """Key expressions for robot `robot_id` (letters, digits, `_` and `-` only).

    Raises:
        InvalidInput: the id has other characters (it would change the key's meaning).
    """
    if not ROBOT_ID_PATTERN.fullmatch(robot_id):
        raise InvalidInput(f"robot id {robot_id!r}: only letters, digits, '_' and '-' allowed")
    base = f"cram/{robot_id}"
    return Keys(
        f"{base}/joint/command",
        f"{base}/joint/state",
        f"{base}/alive/server",
        f"{base}/alive/drive",
    )


def _check_role(role: str) -> Role:
    if role not in ROLES:
        raise InvalidInput(f"role {role!r}: expected one of {', '.join(ROLES)}")
    return role  # type: ignore[return-value]


# --- configuration -------------------------------------------------------------------------

CONNECT_RETRY = {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}
"""How a session retries an endpoint on `connect` that does not answer yet (`connect/retry`,
unless a config file sets it). Zenoh's default starts at 1 s and doubles up to 4 s: a drive
or web process that opened before the controller listened waited up to 4 s after it did (3 s
of each start of `serve`, and as long to come back after a controller restart). From 0.1 s up
to 1 s, it connects within about a second of the listener; a refused connect on a LAN costs a
SYN and its reset."""

_COMMENTS = re.compile(r"//[^\n]*|/\*.*?\*/", re.DOTALL)
_MULTICAST_ON = re.compile(r"multicast['\"]?\s*:\s*\{[^{}]*?enabled['\"]?\s*:\s*true", re.DOTALL)


def _file_enables_multicast(path: Path) -> bool:
    """Whether a JSON5 config file's text sets `scouting.multicast.enabled: true`."""
    text = _COMMENTS.sub("", path.read_text(encoding="utf-8"))
    return bool(_MULTICAST_ON.search(text))


def build_config(
    mode: Mode,
    listen: Sequence[str] | None,
    connect: Sequence[str] | None,
    config_file: str | Path | None = None,
    lease_ms: int | None = None,
) -> zenoh.Config:
    """A Zenoh configuration with explicit endpoints and multicast scouting off.

    Starts from `config_file` (Zenoh's JSON5/YAML format) when given, else from Zenoh's
    defaults, then sets:

    - `mode` ("peer" or "client"), always;
    - `listen/endpoints` and `connect/endpoints` when not None (None keeps the file's value,
      or Zenoh's default without a file);
    - `scouting/multicast/enabled: false`, unless the file itself turns multicast on (its
      text has `multicast: { ... enabled: true ...}`), so processes only meet through the
      endpoints given;
    - `transport/link/tx/lease` [ms] when `lease_ms` is given: the peers detect this
      session's death (and drop its liveliness tokens) within about that time;
    - `connect/retry` to `CONNECT_RETRY` unless the file sets it.

    Args:
        mode: "peer" or "client".
        listen: endpoints to listen on, e.g. ["tcp/127.0.0.1:7447"].
        connect: endpoints to connect to.
        config_file: a Zenoh configuration file, or None.
        lease_ms: Zenoh session lease [ms], or None for Zenoh's default (10 s).

    Raises:
        BusError: bad mode, lease, endpoint or config file.
    """
    if mode not in ("peer", "client"):
        raise BusError(f"zenoh mode {mode!r}: expected 'peer' or 'client'")
    try:
        if config_file is not None:
            path = Path(config_file)
            if not path.is_file():
                raise BusError(f"zenoh config file not found: {path}")
            config = zenoh.Config.from_file(str(path))
            multicast = _file_enables_multicast(path)
        else:
            config = zenoh.Config()
            multicast = False
        config.insert_json5("mode", json.dumps(mode))
        if listen is not None:
            config.insert_json5("listen/endpoints", json.dumps(list(listen)))
        if connect is not None:
            config.insert_json5("connect/endpoints", json.dumps(list(connect)))
        if not multicast:
            config.insert_json5("scouting/multicast/enabled", "false")
        if lease_ms is not None:
            if int(lease_ms) <= 0:
                raise BusError(f"zenoh lease must be > 0 ms, got {lease_ms}")
            config.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
        if json.loads(config.get_json("connect/retry")) is None:
            config.insert_json5("connect/retry", json.dumps(CONNECT_RETRY))
    except zenoh.ZError as exc:
        raise BusError(f"invalid zenoh configuration: {exc}") from exc
    return config


def open_session(
    mode: Mode,
    listen: Sequence[str] | None,
    connect: Sequence[str] | None,
    config_file: str | Path | None = None,
    lease_ms: int | None = None,
) -> zenoh.Session:
    """Open a Zenoh session configured by `build_config` (same arguments).

    The session is a context manager; close it when done. In peer mode the session opens even
    when nothing listens on `connect` yet (Zenoh keeps retrying); in client mode it needs a
    reachable router or peer at once.

    Raises:
        BusError: bad configuration, or the session cannot be opened (e.g. the listen port is
            taken, or no router answers in client mode).
    """
    config = build_config(mode, listen, connect, config_file, lease_ms)
    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        raise BusError(
            f"cannot open a zenoh {mode} session (listen={list(listen or [])}, "
            f"connect={list(connect or [])}): {exc}"
        ) from exc


# --- the joint bus -------------------------------------------------------------------------


def sample_source(sample: zenoh.Sample) -> str | None:
    """The id of the publisher that sent `sample`, "<zenoh id>/<entity id>", or None.

    Zenoh carries it only when the publisher attaches it (`put(..., source_info=...)`, as
    `JointBus.publish_state` does); it is not authenticated.
    """
    info = sample.source_info
    if info is None:
        return None
    sid = info.source_id
    if sid is None:
        return None
    key = (sid.zid, sid.eid)  # a ZenohId hashes by value (its EntityGlobalId does not)
    name = _SOURCE_NAMES.get(key)
    if name is None:
        name = f"{key[0]}/{key[1]}"
        if len(_SOURCE_NAMES) < _SOURCE_NAMES_CACHED:
            _SOURCE_NAMES[key] = name
    return name


_SOURCE_NAMES: dict[tuple, str] = {}
_SOURCE_NAMES_CACHED = 256  # publishers whose id string is kept (formatting one costs ~1 µs)


class _Counter:
    """A thread-safe counter."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._value = 0

    def increment(self) -> int:
        with self._lock:
            self._value += 1
            return self._value

    @property
    def value(self) -> int:
        with self._lock:
            return self._value


class JointBus:
    """Typed joint commands/states and liveliness for one robot over an open Zenoh session.

    The bus does not own the session (it never closes it). Publishers are declared on first
    use and reused; each keeps its own `seq`, which starts at 1 and goes up by one per message
    (wrapping at 2**32). Publishing never blocks (`CongestionControl.DROP`): a message to a
    congested peer is dropped, not queued.

    Subscriber and liveliness callbacks run in Zenoh's threads, possibly concurrently with
    each other and with the caller: they must only validate and hand over (a one-slot
    mailbox), and return quickly. Payloads that do not decode (or carry another n or the
    wrong kind) are counted in `dropped` and never passed on.

    Args:
        session: an open Zenoh session (see `open_session`).
        robot_id: robot id in the key expressions.
        n: number of joints every message must carry.

    Example::

        with open_session("peer", [], ["tcp/127.0.0.1:7447"]) as session, \\
                JointBus(session, "cram", 12) as bus:
            bus.on_command(mailbox.put)
            bus.publish_state(q, dq, Flags.ENABLED, last_command_seq=0)
    """

    def __init__(self, session: zenoh.Session, robot_id: str, n: int):
        if not 1 <= n <= 0xFFFF:
            raise InvalidInput(f"n: expected 1..65535 joints, got {n}")
        self.keys = keys(robot_id)
        self.n = n
        self._session = session
        self._lock = threading.Lock()  # guards declarations and close, not the hot path
        self._command_pub: zenoh.Publisher | None = None
        self._state_pub: zenoh.Publisher | None = None
        self._command_seq = 0
        self._state_seq = 0
        self._command_size = wire.command_size(n)
        self._state_size = wire.state_size(n)
        self._dropped = _Counter()
        self._declared: list = []  # subscribers and tokens, undeclared on close
        self._closed = False

    # --- lifetime ----------------------------------------------------------------------

    def __enter__(self) -> JointBus:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def close(self) -> None:
        """Undeclare subscribers, liveliness tokens and publishers (idempotent)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            entities = [*reversed(self._declared), self._command_pub, self._state_pub]
            self._declared.clear()
        for entity in entities:
            if entity is None:
                continue
            try:
                entity.undeclare()
            except zenoh.ZError as exc:  # the session may already be closed
                log.debug("undeclare failed: %s", exc)

    @property
    def dropped(self) -> int:
        """Number of received payloads dropped as malformed (any subscriber of this bus)."""
        return self._dropped.value

    # --- publishing --------------------------------------------------------------------

    def _publisher(self, key: str) -> zenoh.Publisher:
        with self._lock:
            if self._closed:
                raise BusError("the joint bus is closed")
            return self._session.declare_publisher(
                key,
                congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.REAL_TIME,
                express=True,
            )

    def _check_size(self, payload: bytes, size: int) -> None:
        if len(payload) != size:
            got = (len(payload) - size) // 16 + self.n
            raise wire.WireError("n", f"this bus carries {self.n} joints, got {got}")

    def publish_command(self, position, velocity, flags: int) -> int:
        """Publish one joint command; never blocks.

        Call it from one thread (the control loop): `seq` is not locked.

        Args:
            position: (n,) commanded joint positions [m or rad].
            velocity: (n,) feed-forward joint velocities [m/s or rad/s].
            flags: `wire.Flags` (ENABLED, STOP_LATCHED).

        Returns:
            The seq the command was sent with (a congested link may still drop the message).

        Raises:
            WireError: position/velocity are not (n,) arrays.
            BusError: the bus is closed.
        """
        seq = (self._command_seq + 1) & _U32_MASK
        payload = wire.encode_command(seq, flags, time.time_ns(), position, velocity)
        self._check_size(payload, self._command_size)
        if self._command_pub is None:
            self._command_pub = self._publisher(self.keys.command)
        self._command_pub.put(payload)
        self._command_seq = seq
        return seq

    def publish_state(self, position, velocity, flags: int, last_command_seq: int) -> int:
        """Publish one joint state; never blocks.

        Call it from one thread (the drive loop): `seq` is not locked.

        Args:
            position: (n,) joint positions [m or rad].
            velocity: (n,) joint velocities [m/s or rad/s].
            flags: any of `wire.Flags`.
            last_command_seq: seq of the last command applied (0: none yet).

        Returns:
            The seq the state was sent with (a congested link may still drop the message).

        Raises:
            WireError: position/velocity are not (n,) arrays, or a field does not fit.
            BusError: the bus is closed.
        """
        seq = (self._state_seq + 1) & _U32_MASK
        payload = wire.encode_state(
            seq, flags, time.time_ns(), position, velocity, last_command_seq
        )
        self._check_size(payload, self._state_size)
        if self._state_pub is None:
            self._state_pub = self._publisher(self.keys.state)
        self._state_pub.put(payload, source_info=zenoh.SourceInfo(self._state_pub.id, seq))
        self._state_seq = seq
        return seq

    # --- subscribing -------------------------------------------------------------------

    def _declare(self, declare: Callable[[], object]) -> None:
        with self._lock:
            if self._closed:
                raise BusError("the joint bus is closed")
            self._declared.append(declare())

    def _subscribe(
        self, key: str, decode: Callable, callback: Callable, with_source: bool = False
    ) -> None:
        n = self.n

        def handler(sample: zenoh.Sample) -> None:
            if sample.kind != zenoh.SampleKind.PUT:
                return  # a DELETE carries no message
            try:
                msg = decode(sample.payload.to_bytes(), n)
            except wire.WireError as exc:
                count = self._dropped.increment()
                level = logging.WARNING if count == 1 else logging.DEBUG
                log.log(level, "dropped malformed payload on %s (%d so far): %s", key, count, exc)
                return
            try:
                if with_source:
                    callback(msg, sample_source(sample))
                else:
                    callback(msg)
            except Exception:  # zenoh would swallow it; make it visible
                log.exception("callback for %s raised", key)

        self._declare(lambda: self._session.declare_subscriber(key, handler))

    def on_command(self, callback: Callable[[wire.JointCommand], None]) -> None:
        """Call `callback(command)` for every well-formed command with n joints.

        Runs in a Zenoh thread: the callback must only validate and hand over.
        """
        self._subscribe(self.keys.command, wire.decode_command, callback)

    def on_state(self, callback: Callable, *, with_source: bool = False) -> None:
        """Call `callback(state)` for every well-formed state with n joints.

        With `with_source`, `callback(state, source)`: `source` is the publisher's id
        (`sample_source`), or None when the publisher attached none.

        Runs in a Zenoh thread: the callback must only validate and hand over.
        """
        self._subscribe(self.keys.state, wire.decode_state, callback, with_source)

    # --- liveliness --------------------------------------------------------------------

    def declare_alive(self, role: Role) -> None:
        """Declare the liveliness token `cram/<id>/alive/<role>` for this session's lifetime.

        Peers see it vanish when the bus is closed or the process dies (after the lease).
        """
        key = self.keys.alive(role)
        self._declare(lambda: self._session.liveliness().declare_token(key))

    def watch_alive(self, role: Role, callback: Callable[[bool], None]) -> None:
        """Call `callback(True)` when `role`'s token appears, `callback(False)` when it goes.

        A token already present is reported at once (history). Runs in a Zenoh thread: the
        callback must only hand over.
        """
        key = self.keys.alive(role)

        def handler(sample: zenoh.Sample) -> None:
            try:
                callback(sample.kind == zenoh.SampleKind.PUT)
            except Exception:
                log.exception("liveliness callback for %s raised", key)

        self._declare(
            lambda: self._session.liveliness().declare_subscriber(key, handler, history=True)
        )
