"""Session recording to MCAP: every controller tick, in a writer thread; and reading it back.

The one adapter around the `mcap` library. One file per session; format 4 (3 before) writes
`/cram/tick` and `/cram/status` in protobuf (`cram_teleop.adapters.recording_channels`) and the rare
channels in JSON with JSON Schemas, so Foxglove opens a file as it is (``encoding="json"``:
format 2, all JSON). Channels (docs/research.md has the full format):

=====================  ====================================================================
``/cram/session``      once, at the start: format version, robot (URDF, its SHA-256, limits),
                       initial joint vector, ``enable_on_connect``, clock offset
``/cram/config``       the controller configuration (`ControllerConfig.to_json`) at the start
                       and after every change, with its ``config_version``
``/cram/tick``         per tick: the tick time ``now``, the `TickInputs` the controller
                       consumed (new target / twist / joint jog with receive time and source,
                       measured state, drive liveliness, events): what replay feeds back; and
                       the command it produced (position, velocity, flags); format 4: the
                       command only on the ticks with a status, with a CRC-32 of the
                       commands since the one before, and the time and measured position
                       predicted from the ticks before (lossless, `TickEncoder`)
``/cram/status``       every `status_every` ticks and at every change (format 2: every
                       tick): `Status.to_json` (target, q, pose, all measures, λ, errors,
                       code); non-finite numbers become ``null``; its schema is derived
                       from `Status` (format version 2; version 1 files read the same)
``/cram/event``        each safety transition when it happens (`Transition.to_json`: kind,
                       tick, time, reason, source): controller start, stop, enable, drive
                       lost and back, fault, configuration change
``/cram/environment``  the environment in force (name, URDF text; null without one) at
                       the start of each file and after every change, with its
                       ``environment_version``
``/cram/recorder``     a few times a second and at the end: ticks written, dropped, flushed
``/tf_static``         format 3, once at the start of each file: the constant link transforms
                       (fixed joints) and ``ee`` (``foxglove.FrameTransforms``, protobuf)
``/tf``                format 3, every `status_every` ticks while the commanded q or the
                       target changes (`recording_foxglove.RobotTransforms.due`), else
                       every second: the movable joints' transforms and ``target``
                       (``foxglove.FrameTransforms``)
=====================  ====================================================================

Each file also has the URDF as an attachment ``cram.urdf`` (for Foxglove's 3D panel).

``/cram/event`` and the session's ``start_stopped`` were added within format version 1:
older files have neither and read as having no events and a start without the stop latched.
The session's ``tick`` (``"compiled"``; added with the compiled tick) names the tick that
recorded it; replay runs the same one, and a file without it (recorded before) through the
NumPy reference tick it was recorded with, so that both stay bit-exact.

Floats are written as their 8 bytes (protobuf `double`; format 2: Python's `json` shortest
repr), so every value read back is the same float, bit for bit: the basis of bit-exact replay.
Format 4 keeps that: the predicted fields are integer differences of the doubles' bits,
and the first tick of each chunk (a key tick) writes them as doubles, so a chunk decodes on
its own. The encodings and schemas are in `cram_teleop.adapters.recording_format` (JSON) and
`recording_channels` (protobuf; the status from the `Status` object: `recording_status`),
the MCAP writing in `recording_mcap`, the reading in `cram_teleop.adapters.recording_reader`
(the JSON ones and the reading re-exported here).

Bounded on disk and in memory: a file that grows past `max_file_bytes`, or reaches
`max_file_chunks` chunks (the writer holds an index entry per chunk until the file is
closed), is closed (with its summary) and the session goes on in a new file, which starts
again with the session message (``part`` 2, 3, ..., ``previous`` file, the commanded joint
vector of the last tick as ``q_initial``) and the configuration in force. After each new
file, the oldest ``session-*.mcap`` files of the folder are deleted until the others take at
most ``max_total_bytes - max_file_bytes``, so the folder stays within ``max_total_bytes``.
Only the first part of a session replays from tick 1; a later part starts mid-session
(replay warns so).

Never blocking the loop: `SessionRecorder.on_tick` (a `ControlLoop` tick hook, run in the loop
thread) only appends the tick's (already immutable) objects to a bounded deque and counts what
it has to drop when the deque is full. A writer thread serialises, writes and, every
`flush_interval_s`, closes the chunk and flushes the file, so a SIGKILL loses at most that
interval; `close` drains everything and writes the summary. The writer yields the GIL after
each tick (`time.sleep(0)`), so the loop thread never waits on it for long. Format 4 keeps
the ticks in a list until the flush (or `MAX_BATCH`) and encodes them together
(`TickEncoder.encode_batch`): the same loss at a SIGKILL (they were in the open chunk's
memory before), no NumPy call per tick.
"""

from __future__ import annotations

import collections
import contextlib
import json
import logging
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path

from mcap.writer import Writer

from cram_teleop.adapters import (
    recording_channels,
    recording_foxglove,
    recording_proto,
    recording_status,
)
from cram_teleop.adapters.recording_files import new_session_path, prune_recordings
from cram_teleop.adapters.recording_format import (
    FORMAT,
    FORMAT_VERSION,
    SCHEMA_NAMES,
    SCHEMAS,
    TOPICS,
    RecordingError,
    command_to_json,
    config_from_json,
    finite_json,
    floats,
    json_default,
    robot_info,
    status_to_json,
    tick_inputs_from_json,
    tick_inputs_to_json,
)
from cram_teleop.adapters.recording_mcap import MESSAGE_RECORD_BYTES, MessageAppender, new_writer
from cram_teleop.adapters.recording_reader import (
    RecordedTick,
    Recording,
    iter_messages,
    read_recording,
)
from cram_teleop.control.config import ControllerConfig
from cram_teleop.control.controller import Controller
from cram_teleop.control.messages import Command, TickInputs
from cram_teleop.control.status import Status
from cram_teleop.control.transitions import Transition
from cram_teleop.core.frame_tree import FrameTree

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
    "prune_recordings",
    "read_recording",
    "robot_info",
    "status_to_json",
    "tick_inputs_from_json",
    "tick_inputs_to_json",
]

log = logging.getLogger(__name__)

DEFAULT_QUEUE_TICKS = 5000  # 10 s at 500 Hz
MAX_BATCH = 250
"""Format 4 encodes the ticks waiting at each flush together (4 times a second: about 125
at 500 Hz); at most this many, and at most a chunk's worth (`TICK_BYTES_BOUND`), so that a
file is closed within a few chunks of `max_file_chunks`."""
TICK_BYTES_BOUND = 2048
"""Bytes a tick's messages take at most before compression (tick, status and /tf: about
170 + 500 + 1100 with 12 joints)."""
DEFAULT_STATUS_EVERY = 10
"""Format 3 writes `/cram/status` every this many ticks (50 Hz at 500 Hz, 100 Hz at 1 kHz)
and on every tick whose code, activity, mode or flags differ from the tick before: replay
recomputes every tick's status from `/cram/tick`, so the file keeps only what a plot needs."""
ENCODINGS = ("protobuf", "json")
DEFAULT_FLUSH_INTERVAL_S = 0.25
IDLE_WAIT_S = 0.02
"""The writer's sleep when the queue is empty [s]: it then writes the ticks queued meanwhile
(10 at 500 Hz) in one go, instead of waking for every tick (500 wake-ups a second at 2 ms)."""
DEFAULT_CHUNK_BYTES = 256 * 1024
MIB = 1024 * 1024
DEFAULT_MAX_FILE_BYTES = 100 * MIB
DEFAULT_MAX_TOTAL_BYTES = 1024 * MIB
DEFAULT_MAX_FILE_CHUNKS = 4096
"""The MCAP writer keeps an index entry of about 600 bytes per chunk of the open file until
the file is closed (it goes into the summary), and the writer closes a chunk at every flush
(4 a second): about 8 MB an hour of one file. This many chunks (about 17 min, 2.5 MB of
index) close the file whatever `max_file_bytes` allows."""


# --- writing -------------------------------------------------------------------------------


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
        max_file_bytes: a file past this size is closed and the session continues in a new
            one (`new_session_path` in the same folder) [bytes]; None: never.
        max_total_bytes: old `session-*.mcap` files in the folder are deleted (oldest
            first) at the start and at every new file so that the folder stays within this
            [bytes]; None: never. Must be at least `max_file_bytes`.
        max_file_chunks: a file that has this many chunks is closed the same way: what
            bounds the writer's in-memory chunk index (`DEFAULT_MAX_FILE_CHUNKS`).
        encoding: "protobuf" (format version 4: `/cram/tick` and `/cram/status` in
            protobuf) or "json" (format version 2, every message JSON, a status every tick).
        status_every: format 3 writes a status every this many ticks and at every change
            of code, activity, mode or flags (`DEFAULT_STATUS_EVERY`); 1: every tick.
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
        max_file_bytes: int | None = None,
        max_total_bytes: int | None = None,
        max_file_chunks: int = DEFAULT_MAX_FILE_CHUNKS,
        encoding: str = "protobuf",
        status_every: int = DEFAULT_STATUS_EVERY,
    ) -> None:
        if encoding not in ENCODINGS or status_every < 1:
            raise ValueError(f"encoding must be one of {ENCODINGS}, status_every at least 1")
        if queue_ticks < 1 or not flush_interval_s > 0 or chunk_bytes < 1 or max_file_chunks < 2:
            raise ValueError(
                "queue_ticks, flush_interval_s and chunk_bytes must be positive, "
                "max_file_chunks at least 2"
            )
        if max_file_bytes is not None and max_file_bytes < 1:
            raise ValueError("max_file_bytes must be positive")
        if max_total_bytes is not None and max_total_bytes < (max_file_bytes or 1):
            raise ValueError("max_total_bytes must be positive and at least max_file_bytes")
        self.path = Path(path)
        self.paths = [self.path]
        """Every file of this session so far, the current one last."""
        self._max_file_bytes = max_file_bytes
        self._max_file_chunks = int(max_file_chunks)
        self._file_chunks = 0  # chunks the writer has closed in the current file
        self._open_chunk_bytes = 0  # bytes of the chunk being built
        self._pending: list[tuple] = []  # format 4: ticks waiting for `_write_pending`
        self._max_batch = max(1, min(MAX_BATCH, int(chunk_bytes) // TICK_BYTES_BOUND))
        self._max_total_bytes = max_total_bytes
        self._last_config: ControllerConfig | None = None
        self._last_tick = 0
        self._last_q = None  # the newest command's position (n,)
        self._proto = encoding == "protobuf"
        self._status_every = int(status_every) if self._proto else 1
        self._prev_key: tuple | None = None  # status_change_key of the tick before
        self._tick_encoder = recording_channels.TickEncoder(len(controller.q), json_default)
        self._status_schema = recording_channels.status_schema(Status)
        self._encode_status = recording_status.StatusEncoder(self._status_schema, Status)
        self._controller = controller
        self._robot = robot
        self._urdf = recording_foxglove.urdf_text(robot)  # attached to every file
        self._tf = recording_foxglove.RobotTransforms(
            FrameTree(controller.robot.model),
            controller.robot.ee_frame,
            keepalive_ticks=recording_foxglove.keepalive_ticks(
                controller.config.rate_hz, self._status_every
            ),
            resolution=recording_foxglove.TF_RESOLUTION,
        )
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
        self._environment_version = 0  # the newest environment_version seen by on_tick
        self._last_environment = (0, controller.environment)  # (version, in force) written
        self._config_written = 0  # config_version of the newest configuration written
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
        ctrl = self._controller
        self._open(ctrl.config, floats(ctrl.q), 0, self._clock())
        self._thread = threading.Thread(target=self._run, name="cram-recorder", daemon=True)
        self._thread.start()
        return self

    def _open(self, config: ControllerConfig, q: list[float], tick: int, now: float) -> None:
        """Create `self.path`, write the session and configuration messages (the writer
        thread calls this again for each new part)."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._prune()
        self._file = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self._file_chunks = self._open_chunk_bytes = 0
        self._prev_key = None  # a new file starts with a status
        self._tick_encoder.reset(file=True)  # and the commands' CRC from 0
        self._writer = new_writer(self._file, self._chunk_bytes, protobuf=self._proto)
        self._writer.start(profile="", library="cram-teleop recorder")
        self._add_message = MessageAppender(self._writer).add
        log_ns = self._log_ns(now)
        if self._urdf is not None:  # for Foxglove's 3D panel, with /tf
            self._writer.add_attachment(
                log_ns,
                log_ns,
                recording_foxglove.URDF_ATTACHMENT,
                recording_foxglove.URDF_MEDIA_TYPE,
                self._urdf,
            )
        binary = {"tick": recording_channels.tick_schema(), "status": self._status_schema}
        for key, topic in TOPICS.items():
            if self._proto and key in binary:
                data = recording_proto.descriptor_set(binary[key])
                schema = self._writer.register_schema(SCHEMA_NAMES[key], "protobuf", data)
                self._channels[key] = self._writer.register_channel(topic, "protobuf", schema)
                continue
            schema = self._writer.register_schema(
                SCHEMA_NAMES[key], "jsonschema", json.dumps(SCHEMAS[key]).encode()
            )
            self._channels[key] = self._writer.register_channel(topic, "json", schema)
        if self._proto:
            data = recording_proto.descriptor_set(recording_foxglove.frame_transforms_schema())
            schema = self._writer.register_schema(recording_foxglove.SCHEMA_NAME, "protobuf", data)
            for key, topic in (
                ("tf_static", recording_foxglove.STATIC_TOPIC),
                ("tf", recording_foxglove.TOPIC),
            ):
                self._channels[key] = self._writer.register_channel(topic, "protobuf", schema)
        from cram_teleop import __version__

        ctrl = self._controller
        session = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION if self._proto else 2,
            "software_version": __version__,
            "source": self._source,
            "started_at_unix_s": time.time(),
            "clock_offset_s": self._offset,
            "rate_hz": config.rate_hz,
            "q_initial": q,
            "enable_on_connect": bool(ctrl.enable_on_connect),
            "start_stopped": bool(ctrl.started_stopped),
            "tick": ctrl.tick_implementation,
            "robot": self._robot,
            "notes": self._notes,
        }
        if len(self.paths) > 1:
            session["part"] = len(self.paths)
            session["previous"] = self.paths[-2].name
        self._write("session", log_ns, tick, session)
        msg = {"tick": tick, "config_version": self._config_written, "config": config.to_json()}
        self._write("config", log_ns, tick, msg)
        self._last_config = config
        self._write_environment(log_ns, tick)
        if self._proto:  # each file stands alone: its own constant transforms
            self._write("tf_static", log_ns, tick, self._tf.static(log_ns))
            self._tf.new_file()
        self._writer.add_metadata("cram-teleop", {"format": FORMAT, "source": self._source})
        self._flush()

    def _prune(self) -> None:
        if self._max_total_bytes is not None:
            budget = self._max_total_bytes - (self._max_file_bytes or 0)
            prune_recordings(self.path.parent, budget, keep=self.path)

    def _finish_file(self) -> None:
        """Final statistics, the summary, and close the current file."""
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

    def _file_full(self) -> bool:
        """The current file has reached max_file_bytes or max_file_chunks."""
        full_bytes = self._max_file_bytes is not None and self._file.tell() >= self._max_file_bytes
        return full_bytes or self._file_chunks >= self._max_file_chunks

    def _rotate_if_full(self) -> None:
        """Writer thread: go on in a new file once this one has reached max_file_bytes or
        max_file_chunks, after a tick whose command is in the file (format 4: once its
        waiting ticks are written, the last with its command)."""
        if self._pending or not self._file_full():
            return
        self._finish_file()
        self.path = new_session_path(self.path.parent)
        self.paths.append(self.path)
        log.info("recording continues in %s", self.path)
        q = floats(self._last_q if self._last_q is not None else self._controller.q)
        self._open(self._last_config, q, self._last_tick, self._last_ns / 1e9 - self._offset)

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
        self._finish_file()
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
        if status.environment_version != self._environment_version:  # never dropped either
            self._environment_version = status.environment_version
            q.append(("environment", status, self._controller.environment))
        if len(q) >= self._max:
            if not self._block:
                self.dropped_ticks += 1
                return
            while len(q) >= self._max and self._thread is not None and self._thread.is_alive():
                time.sleep(0.001)
        q.append(("tick", cmd, status, inputs))
        if len(q) > self.queue_high_water:
            self.queue_high_water = len(q)

    def on_transition(self, transition: Transition) -> None:
        """Transition sink (loop thread, or before the loop starts): queue it; never
        dropped (transitions are rare)."""
        if not self._closed:
            self._queue.append(("event", transition))

    # --- the writer thread -------------------------------------------------------------

    def _log_ns(self, now: float) -> int:
        return max(0, round((now + self._offset) * 1e9))

    def _write(self, key: str, log_ns: int, seq: int, msg: dict | bytes) -> None:
        if isinstance(msg, bytes):
            data = msg
        else:
            data = json.dumps(
                msg, separators=(",", ":"), allow_nan=False, default=json_default
            ).encode()
        self._add_message(self._channels[key], log_ns, data, seq)
        if log_ns > self._last_ns:
            self._last_ns = log_ns
        self._open_chunk_bytes += MESSAGE_RECORD_BYTES + len(data)
        if self._open_chunk_bytes > self._chunk_bytes:  # the writer has just closed the chunk
            self._file_chunks += 1
            self._open_chunk_bytes = 0

    def _flush(self) -> None:
        """Close the chunk being built (if any) and flush the file."""
        self._writer.flush()
        if self._open_chunk_bytes:
            self._file_chunks += 1
            self._open_chunk_bytes = 0

    def _write_item(self, item: tuple) -> None:
        if item[0] != "tick":
            self._write_rare(item)
            return
        _, cmd, status, inputs = item
        ns = self._log_ns(status.time)
        k = status.tick
        if self._proto:
            # format 4: the ticks wait for the next flush (or MAX_BATCH of them) and are
            # encoded together (`_write_pending`); the status is due now (a change is
            # seen tick by tick)
            self._pending.append((k, ns, cmd, status, inputs, self._status_due(status)))
            if len(self._pending) >= self._max_batch:
                self._write_pending()
            return
        else:
            msg = {
                "tick": k,
                "now": status.time,
                "inputs": tick_inputs_to_json(inputs),
                "command": command_to_json(cmd),
            }
            self._write("tick", ns, k, msg)
            self._write("status", ns, k, status_to_json(status))
        self.written_ticks += 1
        self._last_tick = k
        self._last_q = cmd.position

    def _write_pending(self) -> None:
        """Format 4: encode and write the ticks waiting (`TickEncoder.encode_batch`), their
        statuses and `/tf`. The first tick of a batch is a key tick (so a chunk closed at a
        flush decodes on its own) and the last one carries its command (so every flushed
        part of a file, and every file, ends with a command)."""
        pending, self._pending = self._pending, []
        if not pending:
            return
        encoder = self._tick_encoder
        encoder.reset()
        last = len(pending) - 1
        datas = encoder.encode_batch(
            [
                (k, st.time, cmd, inputs, due or j == last)
                for j, (k, _, cmd, st, inputs, due) in enumerate(pending)
            ]
        )
        every = self._status_every
        for (k, ns, cmd, status, _, due), data in zip(pending, datas, strict=True):
            self._write("tick", ns, k, data)
            if due:
                self._write("status", ns, k, self._encode_status(status))
            # the 3D panel's link poses: 50 Hz at 500 Hz while moving, 1 Hz at rest
            if k % every == 0 and self._tf.due(k, cmd.position, status.target):
                self._write("tf", ns, k, self._tf.encode(ns, cmd.position, status))
        self.written_ticks += len(pending)
        self._last_tick = pending[-1][0]
        self._last_q = pending[-1][2].position

    def _write_rare(self, item: tuple) -> None:
        """A configuration, environment or event item of the queue (after the ticks before
        it)."""
        self._write_pending()
        if item[0] == "config":
            _, status, config = item
            msg = {
                "tick": status.tick,
                "config_version": status.config_version,
                "config": config.to_json(),
            }
            self._write("config", self._log_ns(status.time), status.tick, msg)
            self._last_config, self._config_written = config, status.config_version
            return
        if item[0] == "environment":
            _, status, environment = item
            self._last_environment = (status.environment_version, environment)
            self._write_environment(self._log_ns(status.time), status.tick)
            return
        t = item[1]  # an event
        self._write("event", self._log_ns(t.time), t.tick, finite_json(t.to_json()))

    def _write_environment(self, log_ns: int, tick: int) -> None:
        """`/cram/environment`: the environment in force (its URDF: what rebuilds it)."""
        version, env = self._last_environment
        msg = {
            "tick": tick,
            "environment_version": version,
            "name": None if env is None else env.name,
            "urdf": None if env is None else env.urdf,
        }
        self._write("environment", log_ns, tick, msg)

    def _status_due(self, status: Status) -> bool:
        """Format 3: every `status_every` ticks, the first of a file, and every change of
        `recording_channels.status_change_key` (kept for the next tick)."""
        key = recording_channels.status_change_key(status)
        changed = key != self._prev_key  # enum members compare by identity first
        self._prev_key = key
        return changed or status.tick % self._status_every == 0

    def _write_stats(self, final: bool = False) -> None:
        try:
            self._write_pending()
        except Exception:
            self.write_errors += 1
            log.exception("writing the recorded ticks failed")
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
            self._flush()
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
                if time.monotonic() >= next_flush and (
                    self._pending or self.flushed_ticks != self.written_ticks
                ):
                    self._write_stats()
                    self._rotate_if_full()
                    next_flush = time.monotonic() + self._flush_interval
                time.sleep(IDLE_WAIT_S)
                continue
            try:
                self._write_item(item)
                self._rotate_if_full()
            except Exception:
                self.write_errors += 1
                if self.write_errors <= 3:
                    log.exception("writing a recorded tick failed")
            if time.monotonic() >= next_flush:
                self._write_stats()
                self._rotate_if_full()
                next_flush = time.monotonic() + self._flush_interval
            time.sleep(0)  # hand the GIL to the loop thread if it is waiting for it
