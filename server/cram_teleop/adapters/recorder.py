"""Session recording to MCAP: every controller tick, in a writer thread; and reading it back.

The one adapter around the `mcap` library. One file per session, JSON messages on channels
with JSON Schemas (`jsonschema` / `json`), so Foxglove opens a file as it is. Channels
(docs/research.md has the full format):

=================  ====================================================================
``/cram/session``  once, at the start: format version, robot (URDF, its SHA-256, limits),
                   initial joint vector, ``enable_on_connect``, clock offset
``/cram/config``   the controller configuration (`ControllerConfig.to_json`) at the start
                   and after every change, with its ``config_version``
``/cram/tick``     per tick: the tick time ``now``, the `TickInputs` the controller
                   consumed (new target / twist / joint jog with receive time and source,
                   measured state, drive liveliness, events): what replay feeds back; and
                   the command it produced (position, velocity, flags)
``/cram/status``   per tick: `Status.to_json` (target, q, pose, all measures, λ, errors,
                   code); non-finite numbers become ``null``
``/cram/recorder`` a few times a second and at the end: ticks written, dropped, flushed
=================  ====================================================================

Floats are written by Python's `json` (shortest repr), so every value read back is the same
float, bit for bit: the basis of bit-exact replay.

Never blocking the loop: `SessionRecorder.on_tick` (a `ControlLoop` tick hook, run in the loop
thread) only appends the tick's (already immutable) objects to a bounded deque and counts what
it has to drop when the deque is full. A writer thread serialises, writes and, every
`flush_interval_s`, closes the chunk and flushes the file, so a SIGKILL loses at most that
interval; `close` drains everything and writes the summary. The writer yields the GIL after
each tick (`time.sleep(0)`), so the loop thread never waits on it for long.
"""

from __future__ import annotations

import collections
import contextlib
import copy
import dataclasses
import datetime as _dt
import enum
import hashlib
import json
import logging
import math
import os
import struct
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import McapError
from mcap.records import Channel, Chunk, Footer, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from cram_teleop.control.config import ControllerConfig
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
from cram_teleop.core.robot import Robot
from cram_teleop.errors import CramError

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "TOPICS",
    "RecordedTick",
    "Recording",
    "RecordingError",
    "SessionRecorder",
    "command_to_json",
    "config_from_json",
    "finite_json",
    "iter_messages",
    "new_session_path",
    "read_recording",
    "robot_info",
    "status_to_json",
    "tick_inputs_from_json",
    "tick_inputs_to_json",
]

log = logging.getLogger(__name__)

FORMAT = "cram-teleop-session"
FORMAT_VERSION = 1
TOPICS = {
    "session": "/cram/session",
    "config": "/cram/config",
    "tick": "/cram/tick",
    "status": "/cram/status",
    "recorder": "/cram/recorder",
}
DEFAULT_QUEUE_TICKS = 5000  # 10 s at 500 Hz
DEFAULT_FLUSH_INTERVAL_S = 0.25
DEFAULT_CHUNK_BYTES = 256 * 1024


class RecordingError(CramError):
    """A file is not a readable CRAM session recording."""


# --- JSON encodings ------------------------------------------------------------------------


def finite_json(value: Any) -> Any:
    """`value` with every non-finite float replaced by None (strict JSON, as Foxglove wants)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_json(v) for v in value]
    return value


_STATUS_FLOATS = ("time", "lambda", "error_position", "error_rotation")


def status_to_json(status: Status) -> dict:
    """`Status.to_json` with its non-finite numbers (NaN errors when not tracking, ...) as
    None. Only the scalar fields can be non-finite: joint vectors, poses and targets are
    finite by construction (validated inputs, clipped commands)."""
    d = status.to_json()
    for key in _STATUS_FLOATS:
        if not math.isfinite(d[key]):
            d[key] = None
    m = d["measures"]
    if m is not None:
        for key, value in m.items():
            if not math.isfinite(value):
                m[key] = None
    return d


def _json_default(value: Any) -> Any:
    """numpy values and str enums in event payloads (`ControllerConfig.patched` converts the
    nested "ik" dict of a config event in place: W to an array, damping to an enum)."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, enum.Enum):
        return value.value
    raise TypeError(f"cannot record a {type(value).__name__} as JSON")


def _floats(a) -> list[float]:
    return np.asarray(a, dtype=float).tolist()


def tick_inputs_to_json(inputs: TickInputs) -> dict:
    """What the controller consumed in one tick, as JSON (the "inputs" of `/cram/tick`)."""
    target = twist = joint_jog = measured = None
    if inputs.target is not None:
        t, at, source = inputs.target
        target = {
            "position": _floats(t.position),
            "wxyz": _floats(t.wxyz),
            "received_at": at,
            "source": source,
        }
    if inputs.twist is not None:
        j, at, source = inputs.twist
        twist = {
            "linear": _floats(j.linear),
            "angular": _floats(j.angular),
            "frame": j.frame,
            "duration": j.duration,
            "received_at": at,
            "source": source,
        }
    if inputs.joint_jog is not None:
        j, at, source = inputs.joint_jog
        joint_jog = {
            "velocity": _floats(j.velocity),
            "duration": j.duration,
            "received_at": at,
            "source": source,
        }
    if inputs.measured is not None:
        m = inputs.measured
        measured = {
            "position": _floats(m.position),
            "seq": int(m.seq),
            "received_at": m.received_at,
            "flags": int(m.flags),
        }
    return {
        "target": target,
        "twist": twist,
        "joint_jog": joint_jog,
        "measured": measured,
        "drive_alive": inputs.drive_alive,
        "events": [
            {"kind": e.kind.value, "config": e.config, "reason": e.reason, "source": e.source}
            for e in inputs.events
        ],
    }


def _array(values) -> np.ndarray:
    a = np.array(values, dtype=float)
    a.setflags(write=False)
    return a


def tick_inputs_from_json(d: dict) -> TickInputs:
    """Rebuild the `TickInputs` of a tick exactly from its "inputs" JSON (values were
    validated when recorded, so they are not re-normalised: that could change the last bit)."""
    target = twist = joint_jog = measured = None
    if (t := d.get("target")) is not None:
        target = (
            PoseTarget(_array(t["position"]), _array(t["wxyz"])),
            t["received_at"],
            t["source"],
        )
    if (j := d.get("twist")) is not None:
        jog = TwistJog(_array(j["linear"]), _array(j["angular"]), j["frame"], j["duration"])
        twist = (jog, j["received_at"], j["source"])
    if (j := d.get("joint_jog")) is not None:
        joint_jog = (JointJog(_array(j["velocity"]), j["duration"]), j["received_at"], j["source"])
    if (m := d.get("measured")) is not None:
        measured = MeasuredState(
            np.array(m["position"], dtype=float), m["seq"], m["received_at"], m["flags"]
        )
    events = [
        Event(EventKind(e["kind"]), e.get("config"), e.get("reason", ""), e.get("source", ""))
        for e in d.get("events", ())
    ]
    return TickInputs(target, twist, joint_jog, measured, d.get("drive_alive"), events)


def command_to_json(cmd: Command) -> dict:
    """A command as JSON (the "command" of `/cram/tick`)."""
    return {
        "position": _floats(cmd.position),
        "velocity": _floats(cmd.velocity),
        "enabled": cmd.enabled,
        "stop_latched": cmd.stop_latched,
    }


def config_from_json(robot: Robot, d: dict) -> ControllerConfig:
    """The `ControllerConfig` of a recorded `to_json` dict, for `robot`.

    Raises:
        RecordingError: the rebuilt configuration does not give back the same JSON (a
            field this version cannot set, or limits beyond this robot's drive).
    """
    try:
        config = ControllerConfig.from_robot(robot).patched(copy.deepcopy(d))
    except ValueError as exc:
        raise RecordingError(f"recorded configuration not valid for this robot: {exc}") from exc
    if config.to_json() != d:
        raise RecordingError("recorded configuration cannot be rebuilt exactly")
    return config


def robot_info(robot: Robot, urdf: str | Path | None, ee_frame: str | None) -> dict:
    """What the session channel says about the robot: enough to load it again and to check
    that it is the same (SHA-256 of the URDF text; `urdf` None means CRAM's default)."""
    from cram_teleop.core import description

    path = Path(urdf) if urdf is not None else description.default_urdf_path()
    try:
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:
        digest = None
    lim = robot.limits
    return {
        "urdf": None if urdf is None else str(urdf),
        "ee_frame": ee_frame,
        "urdf_sha256": digest,
        "n": robot.n,
        "joint_names": list(robot.joint_names),
        "is_revolute": robot.is_revolute.tolist(),
        "q_min": _floats(lim.q_min),
        "q_max": _floats(lim.q_max),
        "v_max": _floats(lim.v_max),
        "a_max": _floats(lim.a_max),
    }


# --- JSON Schemas of the channels (for Foxglove) ------------------------------------------

_NUM = {"type": ["number", "null"]}
_VEC = {"type": "array", "items": {"type": "number"}}
_OBJ = "object"


def _obj(props: dict, nullable: bool = False) -> dict:
    return {"type": [_OBJ, "null"] if nullable else _OBJ, "properties": props}


_POSE = _obj({"position": _VEC, "wxyz": _VEC})
_SCHEMAS: dict[str, dict] = {
    "session": _obj(
        {
            "format": {"type": "string"},
            "format_version": {"type": "integer"},
            "software_version": {"type": "string"},
            "source": {"type": "string"},
            "started_at_unix_s": {"type": "number"},
            "clock_offset_s": {"type": "number"},
            "rate_hz": {"type": "number"},
            "q_initial": _VEC,
            "enable_on_connect": {"type": "boolean"},
            "robot": {"type": "object"},
            "notes": {"type": "object"},
        }
    ),
    "config": _obj(
        {
            "tick": {"type": "integer"},
            "config_version": {"type": "integer"},
            "config": {"type": "object"},
        }
    ),
    "tick": _obj(
        {
            "tick": {"type": "integer"},
            "now": {"type": "number"},
            "inputs": _obj(
                {
                    "target": _obj(
                        {
                            "position": _VEC,
                            "wxyz": _VEC,
                            "received_at": {"type": "number"},
                            "source": {"type": "string"},
                        },
                        nullable=True,
                    ),
                    "twist": _obj(
                        {
                            "linear": _VEC,
                            "angular": _VEC,
                            "frame": {"type": "string"},
                            "duration": {"type": "number"},
                            "received_at": {"type": "number"},
                            "source": {"type": "string"},
                        },
                        nullable=True,
                    ),
                    "joint_jog": _obj(
                        {
                            "velocity": _VEC,
                            "duration": {"type": "number"},
                            "received_at": {"type": "number"},
                            "source": {"type": "string"},
                        },
                        nullable=True,
                    ),
                    "measured": _obj(
                        {
                            "position": _VEC,
                            "seq": {"type": "integer"},
                            "received_at": {"type": "number"},
                            "flags": {"type": "integer"},
                        },
                        nullable=True,
                    ),
                    "drive_alive": {"type": ["boolean", "null"]},
                    "events": {
                        "type": "array",
                        "items": _obj(
                            {
                                "kind": {"type": "string"},
                                "config": {"type": ["object", "null"]},
                                "reason": {"type": "string"},
                                "source": {"type": "string"},
                            }
                        ),
                    },
                }
            ),
            "command": _obj(
                {
                    "position": _VEC,
                    "velocity": _VEC,
                    "enabled": {"type": "boolean"},
                    "stop_latched": {"type": "boolean"},
                }
            ),
        }
    ),
    "status": _obj(
        {
            "tick": {"type": "integer"},
            "time": {"type": "number"},
            "code": {"type": "string"},
            "mode": {"type": "string"},
            "source": {"type": "string"},
            "q_command": _VEC,
            "q_measured": {"type": ["array", "null"], "items": {"type": "number"}},
            "ee": _POSE,
            "target": _obj({"position": _VEC, "wxyz": _VEC}, nullable=True),
            "measures": _obj(
                {
                    k: _NUM
                    for k in (
                        "yoshikawa",
                        "lci",
                        "isotropy",
                        "hmmi",
                        "harmonic_isotropy",
                        "whim",
                    )
                },
                nullable=True,
            ),
            "lambda": _NUM,
            "error_position": _NUM,
            "error_rotation": _NUM,
            "drive_connected": {"type": "boolean"},
            "enabled": {"type": "boolean"},
            "stop_latched": {"type": "boolean"},
            "rejected": {"type": "integer"},
            "last_rejection": {"type": "string"},
            "config_version": {"type": "integer"},
        }
    ),
    "recorder": _obj(
        {
            "written_ticks": {"type": "integer"},
            "dropped_ticks": {"type": "integer"},
            "flushed_ticks": {"type": "integer"},
            "queue_high_water": {"type": "integer"},
            "write_errors": {"type": "integer"},
            "final": {"type": "boolean"},
        }
    ),
}
_SCHEMA_NAMES = {
    "session": "cram.Session",
    "config": "cram.ControllerConfig",
    "tick": "cram.Tick",
    "status": "cram.Status",
    "recorder": "cram.RecorderStats",
}


# --- writing -------------------------------------------------------------------------------


def new_session_path(data_dir: str | Path, when: _dt.datetime | None = None) -> Path:
    """A new file name in `data_dir` (created if needed): `session-YYYYmmdd-HHMMSS.mcap`,
    with `-2`, `-3`, ... appended if that name is taken."""
    data_dir = Path(data_dir)
    data_dir.mkdir(parents=True, exist_ok=True)
    when = when or _dt.datetime.now()
    stem = f"session-{when:%Y%m%d-%H%M%S}"
    path = data_dir / f"{stem}.mcap"
    k = 2
    while path.exists():
        path = data_dir / f"{stem}-{k}.mcap"
        k += 1
    return path


class SessionRecorder:
    """Writes a controller session to an MCAP file; `on_tick` is the loop's tick hook.

    Lifetime: construct, `start()` before the loop starts (writes the session and the initial
    configuration), add `on_tick` as a tick hook, `close()` after the loop has stopped.

    Args:
        path: the file to create.
        controller: the controller being recorded (its configuration, initial joint vector
            and robot are read at `start`; its configuration again, in the loop thread, when
            the status reports a new `config_version`).
        robot: `robot_info(...)` of the controller's robot (how to load it again).
        source: what produced the session ("controller", "simulation", ...).
        notes: free-form JSON-able facts stored in the session message.
        queue_ticks: ticks the queue holds before `on_tick` drops (and counts) them.
        flush_interval_s: how often the writer closes the chunk and flushes the file [s]:
            what a SIGKILL can lose at most.
        chunk_bytes: chunks are also closed at this (uncompressed) size.
        clock: the loop's clock [s] (the `now` of its ticks), read at `start` for the log
            time of the session message.
        clock_offset_s: added to the loop clock for MCAP log times [s]; default: the unix
            epoch offset `time.time() - time.monotonic()` with the default clock (that of
            `ControlLoop`), else 0 (a simulated clock starting at 0).
        block_when_full: wait for room instead of dropping: for simulations that run faster
            than real time, never for a live loop.
    """

    def __init__(
        self,
        path: str | Path,
        controller: Controller,
        robot: dict,
        *,
        source: str = "controller",
        notes: dict | None = None,
        queue_ticks: int = DEFAULT_QUEUE_TICKS,
        flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S,
        chunk_bytes: int = DEFAULT_CHUNK_BYTES,
        clock: Callable[[], float] = time.monotonic,
        clock_offset_s: float | None = None,
        block_when_full: bool = False,
    ) -> None:
        if queue_ticks < 1 or not flush_interval_s > 0 or chunk_bytes < 1:
            raise ValueError("queue_ticks, flush_interval_s and chunk_bytes must be positive")
        self.path = Path(path)
        self._controller = controller
        self._robot = robot
        self._source = source
        self._notes = dict(notes or {})
        self._max = int(queue_ticks)
        self._flush_interval = float(flush_interval_s)
        self._chunk_bytes = int(chunk_bytes)
        self._clock = clock
        if clock_offset_s is None:
            clock_offset_s = time.time() - time.monotonic() if clock is time.monotonic else 0.0
        self._offset = float(clock_offset_s)
        self._block = block_when_full
        self._queue: collections.deque = collections.deque()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._config_version = 0
        self._closed = False
        self._file = None
        self._writer: Writer | None = None
        self._channels: dict[str, int] = {}
        self._last_ns = 0
        self.dropped_ticks = 0
        """Ticks `on_tick` could not queue (the queue was full). Written to `/cram/recorder`."""
        self.written_ticks = 0
        self.flushed_ticks = 0
        """Ticks written and flushed to the operating system (survive a SIGKILL)."""
        self.write_errors = 0
        self.queue_high_water = 0

    # --- lifetime ----------------------------------------------------------------------

    def start(self) -> SessionRecorder:
        """Create the file, write the session and initial configuration, start the writer."""
        if self._writer is not None:
            raise RuntimeError("the recorder is already started")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        compression = CompressionType.LZ4
        try:
            import lz4.frame  # noqa: F401
        except ImportError:
            compression = CompressionType.NONE
        self._writer = Writer(self._file, chunk_size=self._chunk_bytes, compression=compression)
        self._writer.start(profile="", library="cram-teleop recorder")
        for key, topic in TOPICS.items():
            schema = self._writer.register_schema(
                _SCHEMA_NAMES[key], "jsonschema", json.dumps(_SCHEMAS[key]).encode()
            )
            self._channels[key] = self._writer.register_channel(topic, "json", schema)
        from cram_teleop import __version__

        ctrl = self._controller
        log_ns = self._log_ns(self._clock())
        session = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "software_version": __version__,
            "source": self._source,
            "started_at_unix_s": time.time(),
            "clock_offset_s": self._offset,
            "rate_hz": ctrl.config.rate_hz,
            "q_initial": _floats(ctrl.q),
            "enable_on_connect": bool(ctrl.enable_on_connect),
            "robot": self._robot,
            "notes": self._notes,
        }
        self._write("session", log_ns, 0, session)
        config = {"tick": 0, "config_version": 0, "config": ctrl.config.to_json()}
        self._write("config", log_ns, 0, config)
        self._writer.add_metadata("cram-teleop", {"format": FORMAT, "source": self._source})
        self._writer.flush()
        self._thread = threading.Thread(target=self._run, name="cram-recorder", daemon=True)
        self._thread.start()
        return self

    def close(self, timeout_s: float = 30.0) -> None:
        """Write everything queued, the final statistics and the summary; close the file."""
        if self._closed or self._writer is None:
            self._closed = True
            return
        self._closed = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():  # a stuck disk: leave the file as last flushed
                log.error(
                    "the recorder's writer did not finish in %.0f s: %s", timeout_s, self.path
                )
                return
        self._write_stats(final=True)
        self._writer.add_metadata(
            "cram-teleop-recorder",
            {"written_ticks": str(self.written_ticks), "dropped_ticks": str(self.dropped_ticks)},
        )
        self._writer.finish()
        self._file.flush()
        with contextlib.suppress(OSError):
            os.fsync(self._file.fileno())
        self._file.close()
        self.flushed_ticks = self.written_ticks

    def __enter__(self) -> SessionRecorder:
        return self.start() if self._writer is None else self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- the loop thread: queue only ---------------------------------------------------

    def on_tick(self, cmd: Command, status: Status, inputs: TickInputs) -> None:
        """Tick hook (loop thread): queue this tick; never blocks (unless `block_when_full`).

        Everything queued is immutable or not touched again by the loop (the status and
        command are new each tick, `inputs` is built each tick), so no copy is needed.
        """
        if self._closed:
            return
        q = self._queue
        if status.config_version != self._config_version:  # never dropped: replay needs it
            self._config_version = status.config_version
            q.append(("config", status, self._controller.config))
        if len(q) >= self._max:
            if not self._block:
                self.dropped_ticks += 1
                return
            while len(q) >= self._max and self._thread is not None and self._thread.is_alive():
                time.sleep(0.001)
        q.append(("tick", cmd, status, inputs))
        if len(q) > self.queue_high_water:
            self.queue_high_water = len(q)

    # --- the writer thread -------------------------------------------------------------

    def _log_ns(self, now: float) -> int:
        return max(0, round((now + self._offset) * 1e9))

    def _write(self, key: str, log_ns: int, seq: int, msg: dict) -> None:
        data = json.dumps(
            msg, separators=(",", ":"), allow_nan=False, default=_json_default
        ).encode()
        self._writer.add_message(self._channels[key], log_ns, data, log_ns, seq)
        self._last_ns = max(self._last_ns, log_ns)

    def _write_item(self, item: tuple) -> None:
        if item[0] == "config":
            _, status, config = item
            msg = {
                "tick": status.tick,
                "config_version": status.config_version,
                "config": config.to_json(),
            }
            self._write("config", self._log_ns(status.time), status.tick, msg)
            return
        _, cmd, status, inputs = item
        ns = self._log_ns(status.time)
        k = status.tick
        msg = {
            "tick": k,
            "now": status.time,
            "inputs": tick_inputs_to_json(inputs),
            "command": command_to_json(cmd),
        }
        self._write("tick", ns, k, msg)
        self._write("status", ns, k, status_to_json(status))
        self.written_ticks += 1

    def _write_stats(self, final: bool = False) -> None:
        msg = {
            "written_ticks": self.written_ticks,
            "dropped_ticks": self.dropped_ticks,
            "flushed_ticks": self.written_ticks,
            "queue_high_water": self.queue_high_water,
            "write_errors": self.write_errors,
            "final": final,
        }
        try:
            self._write("recorder", self._last_ns, 0, msg)  # in time order with the ticks
            self._writer.flush()
            self.flushed_ticks = self.written_ticks
        except Exception:
            self.write_errors += 1
            log.exception("writing the recorder statistics failed")

    def _run(self) -> None:
        q = self._queue
        next_flush = time.monotonic() + self._flush_interval
        while True:
            try:
                item = q.popleft()
            except IndexError:
                if self._stop.is_set():
                    break
                if time.monotonic() >= next_flush and self.flushed_ticks != self.written_ticks:
                    self._write_stats()
                    next_flush = time.monotonic() + self._flush_interval
                time.sleep(0.002)
                continue
            try:
                self._write_item(item)
            except Exception:
                self.write_errors += 1
                if self.write_errors <= 3:
                    log.exception("writing a recorded tick failed")
            if time.monotonic() >= next_flush:
                self._write_stats()
                next_flush = time.monotonic() + self._flush_interval
            time.sleep(0)  # hand the GIL to the loop thread if it is waiting for it


# --- reading -------------------------------------------------------------------------------


@dataclasses.dataclass
class RecordedTick:
    """One recorded tick: the decoded "inputs" and "command" of `/cram/tick`, and
    `/cram/status`."""

    tick: int
    now: float
    inputs: dict
    command: dict | None = None
    status: dict | None = None


@dataclasses.dataclass
class Recording:
    """A session read back.

    Attributes:
        path: the file.
        session: the `/cram/session` message.
        configs: the `/cram/config` messages, in order (the first is the initial one).
        ticks: the ticks, in tick order (those with both a tick and a status message).
        stats: the last `/cram/recorder` message, or None.
        truncated: the file ends before its footer (the writer was killed); everything up to
            the last complete chunk is here.
        messages: number of messages read.
    """

    path: Path
    session: dict
    configs: list[dict]
    ticks: list[RecordedTick]
    stats: dict | None
    truncated: bool
    messages: int

    def missing_ticks(self) -> list[int]:
        """Tick numbers absent between the first and the last recorded tick."""
        if not self.ticks:
            return []
        have = {t.tick for t in self.ticks}
        return [k for k in range(self.ticks[0].tick, self.ticks[-1].tick + 1) if k not in have]


_READ_ERRORS = (McapError, EOFError, struct.error, ValueError, RuntimeError, OSError)


def iter_messages(path: str | Path, state: dict | None = None) -> Iterator[tuple[str, int, dict]]:
    """(topic, log time [ns], decoded JSON) of every message, in file order.

    Reads the file as a stream, chunk by chunk, checking each chunk's CRC, so a file whose
    writer was killed reads up to its last complete chunk. With `state` (a dict), sets
    `state["truncated"]` to whether the footer was missing or the tail damaged.
    """
    state = {} if state is None else state
    state["truncated"] = True
    channels: dict[int, Channel] = {}
    with open(path, "rb") as f:
        reader = StreamReader(f, emit_chunks=True, validate_crcs=False)
        records = reader.records
        while True:
            try:
                record = next(records)
                inner = (
                    breakup_chunk(record, validate_crc=True)
                    if isinstance(record, Chunk)
                    else [record]
                )
            except StopIteration:
                break
            except _READ_ERRORS:  # cut short or damaged: stop at the last whole record
                state["truncated"] = True
                return
            for r in inner:
                if isinstance(r, Channel):
                    channels[r.id] = r
                elif isinstance(r, Message):
                    ch = channels.get(r.channel_id)
                    if ch is None or ch.message_encoding != "json":
                        continue
                    try:
                        msg = json.loads(r.data)
                    except ValueError:
                        continue
                    yield ch.topic, r.log_time, msg
                elif isinstance(r, Footer):
                    state["truncated"] = False
                elif isinstance(r, Schema):
                    pass


def read_recording(path: str | Path) -> Recording:
    """Read a session file (complete, or cut short by a kill).

    Raises:
        RecordingError: not an MCAP file, or no CRAM session message in it.
    """
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"no such file: {path}")
    with open(path, "rb") as f:
        if f.read(8) != b"\x89MCAP0\r\n":
            raise RecordingError(f"{path}: not an MCAP file")
    state: dict = {}
    session = None
    configs: list[dict] = []
    ticks: dict[int, RecordedTick] = {}
    stats = None
    n = 0
    rev = {v: k for k, v in TOPICS.items()}
    for topic, _, msg in iter_messages(path, state):
        n += 1
        key = rev.get(topic)
        if key == "session":
            session = msg
        elif key == "config":
            configs.append(msg)
        elif key == "tick":
            t = ticks.setdefault(msg["tick"], RecordedTick(msg["tick"], msg["now"], {}))
            t.now, t.inputs, t.command = msg["now"], msg["inputs"], msg["command"]
        elif key == "status":
            t = ticks.setdefault(msg["tick"], RecordedTick(msg["tick"], msg["time"], {}))
            t.status = msg
        elif key == "recorder":
            stats = msg
    if session is None or session.get("format") != FORMAT:
        raise RecordingError(f"{path}: no {FORMAT} session message (not a CRAM recording?)")
    if session.get("format_version", 0) > FORMAT_VERSION:
        raise RecordingError(
            f"{path}: format version {session['format_version']} is newer than this "
            f"software reads ({FORMAT_VERSION})"
        )
    # a tick is complete with both its messages (a kill can separate the two)
    ordered = [ticks[k] for k in sorted(ticks) if ticks[k].command is not None and ticks[k].status]
    return Recording(path, session, configs, ordered, stats, state["truncated"], n)
