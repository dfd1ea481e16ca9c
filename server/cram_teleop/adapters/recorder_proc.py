"""Session recording in a process of its own: the controller process only hands each tick's
raw fields to a pipe; a recorder process encodes and writes the MCAP file.

`SessionRecorder` (format 4) costs the controller process 27-56 µs of CPU per tick in its
writer thread (protobuf, the status, ``/tf``, MCAP records, zstd), over issue 15's 20 µs.
`RecorderProcess` has the same interface (`start`, `on_tick`, `on_transition`, `close`,
`dropped_ticks`) and the same bounded queue: `on_tick`, in the loop thread, appends the tick's
(immutable) command, status and inputs to it, or drops and counts the tick when it holds
`queue_ticks`. A sender thread wakes every `SEND_WAIT_S` and turns the ticks queued meanwhile
into one batch frame (`KIND_TICKS`: `BATCH_COLUMNS` of their scalars, gathered with C-level
maps into one `struct`; the command's position and velocity and the measured position as
their raw doubles; the motion inputs of a tick that has any and the whole `Status` of the
ticks whose status the file keeps, every `status_every` ticks and at every change of
`recording_channels.status_change_key`, decided here as the writer does, as `marshal`led
`plain` values; its measures as the `DeferredMeasures` the controller made, computed over
there), and writes it into a non-blocking pipe. Configurations, environments and safety
transitions go as frames of their own, in queue order.

The recorder process (`python -m cram_teleop.adapters.recorder_proc FD`, spawned by `start`)
rebuilds each tick's `Command`, `TickInputs` and `Status` (a stand-in with the tick and time
where the file keeps no status) from the frames, bit for bit, and hands them to a
`SessionRecorder` of its own: the same encoder, so the files are those format 4 writes and
replay stays bit-exact. It loads the robot from `robot_info` (for ``/tf``) as replay does; a
full file goes on in the next at a tick with a status (the first of a file has one).

Failures:

- the controller process dies (SIGKILL included): the pipe reaches its end; the recorder
  process writes what it has, the summary, and exits (what a SIGKILL loses is the ticks not
  yet framed: at most `SEND_WAIT_S` of them);
- the recorder process dies: the pipe breaks; the sender logs it once, drops the queued ticks
  and `on_tick` every tick from then on, counted (the file is readable up to its last flush,
  as when the writer thread is killed with its process);
- the recorder process is slow or not yet started: frames wait in the pipe (1 MiB where the
  system allows), then `OUT_BYTES` of them in this process, then the ticks stay queued, and
  beyond `queue_ticks` they are dropped and counted (configurations, environments and
  transitions never are); the count goes with every batch, so the recorder process's
  ``/cram/recorder`` messages report it as `SessionRecorder`'s do.

Never blocking the loop: the hook only queues and every write is non-blocking; `close` alone
waits (a bounded time). The recorder process ignores SIGINT and SIGTERM: it ends when the
pipe ends, so a terminal's Ctrl-C or a supervisor's SIGTERM of the controller never cuts it
off before the last ticks.
"""

from __future__ import annotations

import collections
import fcntl
import functools
import logging
import marshal
import operator
import os
import pickle
import select
import signal
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from enum import Enum
from itertools import chain, compress
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from cram_teleop.adapters import recording_channels
from cram_teleop.adapters.recording_format import floats

__all__ = ["BATCH_COLUMNS", "RecorderProcess", "main", "plain", "unplain"]

log = logging.getLogger(__name__)

FRAME = struct.Struct("<IB")
"""Every frame: the length of what follows the kind byte, and the kind."""
BATCH_HEAD = struct.Struct("<Iq")
"""A batch frame (`KIND_TICKS`), after FRAME: the number of ticks N and the ticks dropped so
far; then `BATCH_COLUMNS` (N values each, little-endian), the command's position, its
velocity and the measured position ((N, n) doubles each; zeros where no measured state),
then each tick's marshalled motion inputs and status (of the lengths in the columns)."""
BATCH_COLUMNS = (
    ("tick", "<i8"),
    ("now", "<f8"),
    ("enabled", "?"),
    ("stop_latched", "?"),
    ("drive_alive", "i1"),  # -1: None
    ("has_measured", "?"),
    ("seq", "<i8"),
    ("received_at", "<f8"),
    ("measured_flags", "<i8"),
    ("inputs_bytes", "<u4"),
    ("status_bytes", "<u4"),
)
KIND_START, KIND_TICKS, KIND_CONFIG, KIND_ENV, KIND_EVENT, KIND_END = b"sBcevz"
PIPE_BYTES = 1 << 20
F_SETPIPE_SZ = 1031  # Linux
DEFAULT_QUEUE_TICKS = 5000  # 10 s at 500 Hz, as SessionRecorder's
MAX_BATCH = 500
"""Ticks in one batch frame at most."""
SEND_WAIT_S = 0.02
"""The sender thread frames the ticks queued meanwhile (10 at 500 Hz) every this long."""
OUT_BYTES = 256 * 1024
"""Framed bytes waiting for room in the pipe beyond which the sender leaves the ticks queued
(where `queue_ticks` bounds them)."""
_PICKLE = pickle.HIGHEST_PROTOCOL


class RecorderProcess:
    """`SessionRecorder`'s interface, the encoding and writing in a process of its own.

    Args:
        path: the file to create (the recorder process names the next parts).
        controller: the controller being recorded (read at `start` and, in the loop
            thread, at each new configuration or environment).
        robot: `robot_info(...)` of the controller's robot; the recorder process loads the
            robot from it.
        source, notes, clock, clock_offset_s, status_every: as `SessionRecorder`'s.
        queue_ticks: ticks the queue holds before `on_tick` drops (and counts) them.
        recorder_kw: the rest of `SessionRecorder`'s arguments (flush_interval_s,
            chunk_bytes, max_file_bytes, max_total_bytes, max_file_chunks), passed on.
        python: the interpreter of the recorder process.
    """

    def __init__(
        self,
        path: str | Path,
        controller,
        robot: dict,
        *,
        source: str = "controller",
        notes: dict | None = None,
        queue_ticks: int = DEFAULT_QUEUE_TICKS,
        clock: Callable[[], float] = time.monotonic,
        clock_offset_s: float | None = None,
        status_every: int | None = None,
        python: str = sys.executable,
        **recorder_kw,
    ) -> None:
        from cram_teleop.adapters.recorder import DEFAULT_STATUS_EVERY

        if queue_ticks < 1:
            raise ValueError("queue_ticks must be positive")
        self.path = Path(path)
        self._controller = controller
        self._robot = robot
        self._source = source
        self._notes = dict(notes or {})
        self._clock = clock
        if clock_offset_s is None:
            clock_offset_s = time.time() - time.monotonic() if clock is time.monotonic else 0.0
        self._offset = float(clock_offset_s)
        self._every = int(status_every or DEFAULT_STATUS_EVERY)
        self._recorder_kw = recorder_kw
        self._python = python
        self._n = len(controller.q)
        self._max = int(queue_ticks)
        self._queue: collections.deque = collections.deque()
        self._out = bytearray()
        self._fd: int | None = None
        self._proc: subprocess.Popen | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._prev_key = None
        self._config_version = 0
        self._environment_version = 0
        self._closed = False
        self.dead = False
        """The recorder process is gone (the pipe broke): every tick since is dropped."""
        self._dropped_hook = 0  # the loop thread's count (the queue full)
        self._dropped_sender = 0  # the sender's (the ticks queued when the pipe broke)
        self.sent_ticks = 0
        """Ticks framed for the pipe (the sender thread)."""
        self.queue_high_water = 0

    @property
    def dropped_ticks(self) -> int:
        """Ticks not recorded: the queue was full, or the recorder process gone."""
        return self._dropped_hook + self._dropped_sender

    # --- lifetime ----------------------------------------------------------------------

    def start(self, thread: bool = True, ready_timeout_s: float = 120.0) -> RecorderProcess:
        """Spawn the recorder process, send it the session's start, wait until it has
        written the file's start (as `SessionRecorder.start` returns with it written; at
        most `ready_timeout_s`, then the frames wait in the pipe), start the sender thread
        (`thread` False: none; the caller calls `drain`, as a benchmark does)."""
        if self._proc is not None:
            raise RuntimeError("the recorder is already started")
        ready_r, ready_w = os.pipe2(os.O_CLOEXEC)
        r, w = os.pipe2(os.O_CLOEXEC)
        try:
            fcntl.fcntl(w, F_SETPIPE_SZ, PIPE_BYTES)
        except OSError:  # a lower pipe-max-size: the default (64 KiB)
            pass
        env = dict(os.environ)
        here = str(Path(__file__).resolve().parents[2])  # the folder of `cram_teleop`
        env["PYTHONPATH"] = os.pathsep.join(p for p in (here, env.get("PYTHONPATH")) if p)
        try:
            self._proc = subprocess.Popen(
                [self._python, "-m", "cram_teleop.adapters.recorder_proc", str(r), str(ready_w)],
                pass_fds=(r, ready_w),
                env=env,
                stdin=subprocess.DEVNULL,
            )
        finally:
            os.close(r)
            os.close(ready_w)
        os.set_blocking(w, False)
        self._fd = w
        ctrl = self._controller
        start = {
            "path": str(self.path),
            "robot": self._robot,
            "source": self._source,
            "notes": self._notes,
            "now": self._clock(),
            "clock_offset_s": self._offset,
            "status_every": self._every,
            "recorder_kw": self._recorder_kw,
            "config": ctrl.config,
            "q": floats(ctrl.q),
            "environment": _env(ctrl.environment),
            "enable_on_connect": bool(ctrl.enable_on_connect),
            "started_stopped": bool(ctrl.started_stopped),
            "tick_implementation": ctrl.tick_implementation,
        }
        self._out += _frame(KIND_START, pickle.dumps(start, _PICKLE))
        self._write()
        try:
            if not select.select([ready_r], [], [], ready_timeout_s)[0]:
                log.warning("the recorder process is not ready after %.0f s", ready_timeout_s)
            elif not os.read(ready_r, 1):
                log.error("the recorder process ended before the file was open")
        finally:
            os.close(ready_r)
        if thread:
            self._thread = threading.Thread(
                target=self._run, name="cram-recorder-feed", daemon=True
            )
            self._thread.start()
        return self

    @property
    def pid(self) -> int | None:
        """The recorder process's id (None before `start`)."""
        return None if self._proc is None else self._proc.pid

    def close(self, timeout_s: float = 30.0) -> None:
        """Send what is queued and the end; wait (at most `timeout_s`) for the recorder
        process to write it, the summary, and exit."""
        if self._closed or self._proc is None:
            self._closed = True
            return
        self._closed = True
        deadline = time.monotonic() + timeout_s
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
        while not self.dead and (self._queue or self._out):
            self.drain()
            left = deadline - time.monotonic()
            if self._out and (left <= 0 or not select.select([], [self._fd], [], left)[1]):
                log.error("the recorder process took no more frames in %.0f s", timeout_s)
                break
        if not self.dead:
            self._out += _frame(KIND_END, pickle.dumps({"dropped": self.dropped_ticks}))
            while self._out and not self.dead:
                left = deadline - time.monotonic()
                if left <= 0 or not select.select([], [self._fd], [], left)[1]:
                    break
                self._write()
        os.close(self._fd)
        if self.dropped_ticks:
            log.warning("recording: %d ticks dropped", self.dropped_ticks)
        try:
            code = self._proc.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            log.error("the recorder process did not finish in %.0f s: %s", timeout_s, self.path)
            return
        if code != 0:
            log.error("the recorder process exited with %s", code)

    def __enter__(self) -> RecorderProcess:
        return self.start() if self._proc is None else self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- the loop thread: queue only ---------------------------------------------------

    def on_tick(self, cmd, status, inputs) -> None:
        """Tick hook (loop thread): queue this tick (as `SessionRecorder.on_tick`); never
        blocks."""
        if self._closed:
            return
        q = self._queue
        if status.config_version != self._config_version:  # never dropped: replay needs it
            self._config_version = status.config_version
            q.append((KIND_CONFIG, status, self._controller.config))
        if status.environment_version != self._environment_version:  # never dropped either
            self._environment_version = status.environment_version
            q.append((KIND_ENV, status, self._controller.environment))
        if len(q) >= self._max or self.dead:
            self._dropped_hook += 1
            return
        q.append((cmd, status, inputs))

    def on_transition(self, transition) -> None:
        """Transition sink: queued; never dropped."""
        if not self._closed:
            self._queue.append((KIND_EVENT, transition))

    # --- the sender thread -------------------------------------------------------------

    def _run(self) -> None:
        while not self._stop.is_set():
            time.sleep(SEND_WAIT_S)
            try:
                self.drain()
            except Exception:  # never let a bad tick stop the recording
                log.exception("framing a recorded tick failed")

    def drain(self) -> None:
        """Frame the queued items (those the buffer takes: `OUT_BYTES`; the ticks between two
        rare items in one batch frame) and write what the pipe takes (non-blocking)."""
        q = self._queue
        if len(q) > self.queue_high_water:
            self.queue_high_water = len(q)
        if self.dead:
            self._discard()
            return
        out = self._out
        batch: list[tuple] = []
        while q and len(out) < OUT_BYTES:
            item = q.popleft()
            if type(item[0]) is int:
                if batch:
                    out += self._batch(batch)
                    batch = []
                out += self._rare(item)
                continue
            batch.append(item)
            if len(batch) >= MAX_BATCH:
                out += self._batch(batch)
                batch = []
        if batch:
            out += self._batch(batch)
        self._write()

    def _batch(self, batch: list[tuple]) -> bytes:
        """One frame of these ticks: their fields gathered column by column with C-level
        maps and `struct` (no NumPy call, no Python bytecode per tick but where a tick has
        motion inputs or a status: a NumPy call costs more here than a tick's bytecode)."""
        cmds, statuses, inputs = zip(*batch, strict=True)
        count = len(batch)
        ticks = list(map(_TICK, statuses))
        keys = list(map(_change_key, statuses))
        changed = map(operator.ne, keys, [self._prev_key, *keys[:-1]])
        self._prev_key = keys[-1]
        on_every = map(_ZERO.__eq__, map(self._every.__rmod__, ticks))
        due = list(map(operator.or_, changed, on_every))  # what the writer keeps a status of
        extras = list(map(_EXTRAS, inputs))
        # none (events as the loop's list or a tuple), or something to send
        has_extra = list(
            map(operator.and_, map(_NO_EXTRAS.__ne__, extras), map(_NO_EXTRAS_L.__ne__, extras))
        )
        measured = list(map(_MEASURED, inputs))
        if not all(measured):  # None before the first drive state (a state is truthy)
            have = [m is not None for m in measured]
            zero = _MeasuredZero(np.zeros(self._n))
            measured = [m if h else zero for m, h in zip(measured, have, strict=True)]
        else:
            have = (True,) * count
        in_len = [0] * count
        st_len = [0] * count
        blobs = []
        for i in compress(range(count), map(operator.or_, due, has_extra)):
            if has_extra[i]:
                b = _dumps(extras[i])
                in_len[i] = len(b)
                blobs.append(b)
            if due[i]:
                b = _dumps(statuses[i].__dict__.copy())
                st_len[i] = len(b)
                blobs.append(b)
        parts = [
            _batch_struct(count).pack(
                count,
                self.dropped_ticks,
                *chain(
                    ticks,
                    map(_TIME, statuses),
                    map(_ENABLED, cmds),
                    map(_STOP, cmds),
                    map(_ALIVE.__getitem__, map(_DRIVE, inputs)),
                    have,
                    map(_SEQ, measured),
                    map(_RECEIVED, measured),
                    map(_FLAGS, measured),
                    in_len,
                    st_len,
                ),
            )
        ]
        block = count * self._n * 8
        for arrays in (map(_POSITION, cmds), map(_VELOCITY, cmds), map(_POSITION, measured)):
            arrays = list(arrays)
            raw = b"".join(arrays)  # their buffers: C-contiguous float64 (n,), as the loop's
            if len(raw) != block:  # another dtype or layout: converted
                raw = np.array(arrays, np.float64).tobytes()
            parts.append(raw)
        parts += blobs
        self.sent_ticks += count
        return _frame(KIND_TICKS, b"".join(parts))

    def _rare(self, item: tuple) -> bytes:
        kind = item[0]
        if kind == KIND_EVENT:
            return _frame(kind, pickle.dumps(item[1], _PICKLE))
        status = item[1]
        if kind == KIND_CONFIG:
            msg = (status.tick, status.time, status.config_version, item[2])
        else:
            msg = (status.tick, status.time, status.environment_version, _env(item[2]))
        return _frame(kind, pickle.dumps(msg, _PICKLE))

    def _write(self) -> None:
        """Write what the pipe takes of the buffer (non-blocking)."""
        if self.dead or not self._out:
            return
        try:
            n = os.write(self._fd, self._out)
        except BlockingIOError:
            return
        except OSError as exc:  # BrokenPipeError: the recorder process is gone
            self.dead = True
            self._out.clear()
            log.error("the recorder process is gone (%s): ticks are dropped from now on", exc)
            self._discard()
            return
        del self._out[:n]

    def _discard(self) -> None:
        """The recorder process gone: the queued ticks are dropped (counted)."""
        q = self._queue
        while q:
            if type(q.popleft()[0]) is not int:
                self._dropped_sender += 1


# The status and the motion inputs as plain values for `marshal` (which takes only ints,
# floats, strings, bytes, None, tuples, lists and dicts, in C, about 5 times faster than
# pickle on a status: pickle imports the module of every class and function it names, and
# NumPy's reduction of an array costs about 20 µs here). Plain ints, floats, strings, bools
# and None stand for themselves; everything else becomes a list [tag, ...] (a list is never
# a value of its own: a list value is tagged too), classes by their "module:qualname".

_PLAIN = frozenset((int, float, str, bool, type(None), bytes))
_names: dict[type, str] = {}
_classes: dict[str, type] = {}


def _name(cls: type) -> str:
    try:
        return _names[cls]
    except KeyError:
        name = _names[cls] = f"{cls.__module__}:{cls.__qualname__}"
        return name


def _class(name: str) -> type:
    try:
        return _classes[name]
    except KeyError:
        import importlib

        module, _, qualname = name.partition(":")
        obj = importlib.import_module(module)
        for part in qualname.split("."):
            obj = getattr(obj, part)
        _classes[name] = obj
        return obj


def _array(v: np.ndarray) -> list:
    if v.dtype.hasobject:
        return ["p", pickle.dumps(v, _PICKLE)]
    return ["a", v.tobytes(), v.dtype.str, v.shape]


def _enum(v: Enum) -> list:
    return ["e", _name(type(v)), v._value_]


def _plain_dict(d: dict) -> dict:
    return {k: v if type(v) in _PLAIN else plain(v) for k, v in d.items()}


def _plain_items(v) -> list:
    return [x if type(x) in _PLAIN else plain(x) for x in v]


def _handler(t: type):
    """How `plain` converts a value of type `t` (chosen once per type)."""
    if t is np.ndarray:
        return _array
    if issubclass(t, Enum):
        return _enum
    if t is tuple:
        return lambda v: ["t", _plain_items(v)]
    if t is list:
        return lambda v: ["l", _plain_items(v)]
    if t is dict:
        return lambda v: ["d", _plain_dict(v)]
    if issubclass(t, tuple) and hasattr(t, "_fields"):  # a NamedTuple
        return lambda v: ["n", _name(type(v)), _plain_items(v)]
    if issubclass(t, np.generic):
        return lambda v: ["g", v.dtype.str, v.tobytes()]
    slots = getattr(t, "__slots__", None)
    if slots is not None and "__dict__" not in dir(t):
        return lambda v: ["s", _name(type(v)), {k: plain(getattr(v, k)) for k in slots}]
    if hasattr(t, "__dict__") and not isinstance(t.__dict__.get("__dict__"), type(None)):
        return lambda v: (
            ["o", _name(type(v)), _plain_dict(v.__dict__)]
            if hasattr(v, "__dict__")
            else ["p", pickle.dumps(v, _PICKLE)]
        )
    return lambda v: ["p", pickle.dumps(v, _PICKLE)]


_handlers: dict[type, Callable] = {}


def plain(v):
    """`v` as plain values (`unplain` is its inverse, bit for bit)."""
    t = type(v)
    if t in _PLAIN:
        return v
    try:
        h = _handlers[t]
    except KeyError:
        h = _handlers[t] = _handler(t)
    return h(v)


def unplain(v):
    """The value `plain` made `v` of."""
    if type(v) is not list:
        return v
    tag = v[0]
    if tag == "a":
        return np.frombuffer(bytearray(v[1]), v[2]).reshape(v[3])
    if tag == "e":
        return _class(v[1])(v[2])
    if tag == "t":
        return tuple(unplain(x) for x in v[1])
    if tag == "l":
        return [unplain(x) for x in v[1]]
    if tag == "d":
        return {k: unplain(x) for k, x in v[1].items()}
    if tag == "n":
        return _class(v[1])(*(unplain(x) for x in v[2]))
    if tag == "g":
        return np.frombuffer(v[2], v[1])[0]
    if tag in ("s", "o"):
        obj = object.__new__(_class(v[1]))
        for k, x in v[2].items():
            object.__setattr__(obj, k, unplain(x))
        return obj
    return pickle.loads(v[1])


def _dumps(obj) -> bytes:
    return marshal.dumps(plain(obj))


def _loads(data: bytes):
    return unplain(marshal.loads(data))


_TICK = operator.attrgetter("tick")
_TIME = operator.attrgetter("time")
_ENABLED = operator.attrgetter("enabled")
_STOP = operator.attrgetter("stop_latched")
_POSITION = operator.attrgetter("position")
_VELOCITY = operator.attrgetter("velocity")
_DRIVE = operator.attrgetter("drive_alive")
_MEASURED = operator.attrgetter("measured")
_SEQ = operator.attrgetter("seq")
_RECEIVED = operator.attrgetter("received_at")
_FLAGS = operator.attrgetter("flags")
_EXTRAS = operator.attrgetter("target", "twist", "joint_jog", "events", "drive_fault")
_NO_EXTRAS = (None, None, None, (), None)
_NO_EXTRAS_L = (None, None, None, [], None)
_ALIVE = {None: -1, False: 0, True: 1}
_ZERO = 0
_change_key = recording_channels.status_change_key


@functools.lru_cache(maxsize=MAX_BATCH)
def _batch_struct(count: int) -> struct.Struct:
    """BATCH_HEAD and the columns of `count` ticks, one `struct` (one call per batch)."""
    codes = {"<i8": "q", "<f8": "d", "?": "?", "i1": "b", "<u4": "I"}
    return struct.Struct(
        BATCH_HEAD.format + "".join(f"{count}{codes[dt]}" for _, dt in BATCH_COLUMNS)
    )


class _MeasuredZero:
    """A tick without a measured state, in the columns."""

    seq, received_at, flags = 0, 0.0, 0

    def __init__(self, position: np.ndarray) -> None:
        self.position = position


def _frame(kind: int, body: bytes) -> bytes:
    return FRAME.pack(len(body), kind) + body


def _env(environment) -> tuple[str, str] | None:
    """(name, URDF text) of an environment: what the file keeps of it."""
    return None if environment is None else (environment.name, environment.urdf)


# --- the recorder process --------------------------------------------------------------------


class _Light:
    """What the writer reads of a status the file does not keep, and of the status with a
    configuration or environment."""

    __slots__ = ("config_version", "environment_version", "tick", "time")

    def __init__(self, tick, time, config_version=0, environment_version=0) -> None:
        self.tick, self.time = tick, time
        self.config_version, self.environment_version = config_version, environment_version


def _child_recorder_class():
    from cram_teleop.adapters.recorder import SessionRecorder
    from cram_teleop.control.status import Status

    class ChildRecorder(SessionRecorder):
        """`SessionRecorder` fed by frames: the status is kept where the controller process
        sent one (`RecorderProcess.on_tick` decided as `_status_due` does), and a new file
        starts at a tick with a status (the first of a file has one)."""

        _rotate_due = False

        def _status_due(self, status) -> bool:
            return type(status) is Status

        def _rotate_if_full(self) -> None:
            if self._file_full():
                self._rotate_due = True

        def _write_item(self, item: tuple) -> None:
            if self._rotate_due and item[0] == "tick" and type(item[2]) is Status:
                self._write_pending()
                self._rotate_due = False
                SessionRecorder._rotate_if_full(self)
            super()._write_item(item)

    return ChildRecorder, Status


def _read_exact(f, n: int) -> bytes | None:
    data = f.read(n)
    return data if len(data) == n else None


def main(argv: list[str] | None = None) -> int:
    """The recorder process: frames from the pipe `argv[0]` (a file descriptor) to a file;
    one byte to `argv[1]` (a file descriptor) once the file's start is written."""
    argv = sys.argv[1:] if argv is None else argv
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # it ends with the pipe
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s recorder: %(message)s")
    from cram_teleop.control.messages import Command, MeasuredState, TickInputs
    from cram_teleop.core.robot import load_robot

    ChildRecorder, Status = _child_recorder_class()
    f = os.fdopen(int(argv[0]), "rb", buffering=PIPE_BYTES)
    head = _read_exact(f, FRAME.size)
    if head is None:
        return 1
    size, kind = FRAME.unpack(head)
    if kind != KIND_START:
        log.error("the first frame is not a start")
        return 1
    s = pickle.loads(_read_exact(f, size))
    info = s["robot"]
    robot = load_robot(info["urdf"], info.get("ee_frame")) if info.get("urdf") else load_robot()
    n = len(s["q"])
    env = s["environment"]
    stand_in = SimpleNamespace(
        q=np.asarray(s["q"], dtype=float),
        config=s["config"],
        environment=None if env is None else SimpleNamespace(name=env[0], urdf=env[1]),
        robot=robot,
        enable_on_connect=s["enable_on_connect"],
        started_stopped=s["started_stopped"],
        tick_implementation=s["tick_implementation"],
    )
    now = s["now"]
    rec = ChildRecorder(
        s["path"],
        stand_in,
        info,
        source=s["source"],
        notes=s["notes"],
        clock=lambda: now,
        clock_offset_s=s["clock_offset_s"],
        status_every=s["status_every"],
        **s["recorder_kw"],
    ).start()
    if len(argv) > 1:  # the file is open, its start written: the controller goes on
        os.write(int(argv[1]), b"r")
        os.close(int(argv[1]))
    q = rec._queue
    cap = 5000  # items waiting for the writer thread; beyond, the pipe fills instead
    n8 = 8 * n
    f64 = np.dtype("<f8")
    try:
        while True:
            head = _read_exact(f, FRAME.size)
            if head is None:
                break
            size, kind = FRAME.unpack(head)
            body = _read_exact(f, size)
            if body is None:
                break  # a frame cut by the controller's death
            if kind == KIND_TICKS:
                count, dropped = BATCH_HEAD.unpack_from(body)
                o = BATCH_HEAD.size
                col = {}
                for name, dt in BATCH_COLUMNS:
                    col[name] = np.frombuffer(body, dt, count, o).tolist()
                    o += count * np.dtype(dt).itemsize
                arrays = []
                for _ in range(3):  # position, velocity, measured position
                    a = np.frombuffer(body, f64, count * n, o).reshape(count, n)
                    arrays.append(a)
                    o += count * n8
                pos, vel, meas = arrays
                rec.dropped_ticks = dropped
                for i in range(count):
                    k, t = col["tick"][i], col["now"][i]
                    measured = None
                    if col["has_measured"][i]:
                        measured = MeasuredState(
                            meas[i],
                            col["seq"][i],
                            col["received_at"][i],
                            col["measured_flags"][i],
                        )
                    kw = {}
                    if ne := col["inputs_bytes"][i]:
                        target, twist, jog, events, fault = _loads(body[o : o + ne])
                        kw = dict(
                            target=target,
                            twist=twist,
                            joint_jog=jog,
                            events=events,
                            drive_fault=fault,
                        )
                        o += ne
                    if ns := col["status_bytes"][i]:
                        status = object.__new__(Status)
                        status.__dict__.update(_loads(body[o : o + ns]))
                        o += ns
                    else:
                        status = _Light(k, t)
                    alive = col["drive_alive"][i]
                    inputs = TickInputs(
                        measured=measured, drive_alive=None if alive < 0 else bool(alive), **kw
                    )
                    cmd = Command.of(
                        pos[i], vel[i], bool(col["enabled"][i]), bool(col["stop_latched"][i])
                    )
                    while len(q) >= cap:
                        time.sleep(0.005)
                    q.append(("tick", cmd, status, inputs))
                    if len(q) > rec.queue_high_water:
                        rec.queue_high_water = len(q)
            elif kind == KIND_CONFIG:
                k, t, version, config = pickle.loads(body)
                q.append(("config", _Light(k, t, config_version=version), config))
            elif kind == KIND_ENV:
                k, t, version, e = pickle.loads(body)
                e = None if e is None else SimpleNamespace(name=e[0], urdf=e[1])
                q.append(("environment", _Light(k, t, environment_version=version), e))
            elif kind == KIND_EVENT:
                q.append(("event", pickle.loads(body)))
            elif kind == KIND_END:
                rec.dropped_ticks = pickle.loads(body)["dropped"]
    finally:
        rec.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
