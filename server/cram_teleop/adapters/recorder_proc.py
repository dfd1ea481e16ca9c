"""Session recording in a process of its own: the controller process only copies each tick's
raw fields into a pipe; a recorder process encodes and writes the MCAP file.

`SessionRecorder` (format 4) costs the controller process 27-56 µs of CPU per tick in its
writer thread (protobuf, the status, ``/tf``, MCAP records, zstd), over issue 15's 20 µs.
`RecorderProcess` has the same interface (`start`, `on_tick`, `on_transition`, `close`,
`dropped_ticks`) and does, in the loop thread, only this: one frame of bytes per tick
(`TICK_FRAME`: tick, time, the command's flags, the measured state's scalars, then the
command's position and velocity and the measured position as their raw doubles), appended to
a buffer that goes into a non-blocking pipe every `write_every_ticks` ticks. The rarer
parts are pickled into the same frame: the motion inputs and events of a tick that has any,
and the whole `Status` on the ticks whose status the file keeps (every `status_every` ticks
and at every change of `recording_channels.status_change_key`: decided here, as the writer
does; its measures go as the `DeferredMeasures` the controller made, computed over there).
Configurations, environments and safety transitions go as frames of their own.

The recorder process (`python -m cram_teleop.adapters.recorder_proc FD`, spawned by `start`)
rebuilds each tick's `Command`, `TickInputs` and `Status` (a stand-in with the tick and time
where the file keeps no status) from the frames, bit for bit, and hands them to a
`SessionRecorder` of its own: the same encoder, so the files are those format 4 writes and
replay stays bit-exact. It loads the robot from `robot_info` (for ``/tf``) as replay does.

Failures:

- the controller process dies (SIGKILL included): the pipe reaches its end; the recorder
  process writes what it has, the summary, and exits (what a SIGKILL loses is at most the
  frames not yet in the pipe: `write_every_ticks` ticks);
- the recorder process dies: the pipe breaks; `on_tick` logs it once and counts every tick
  from then on as dropped (the file is readable up to its last flush, as when the writer
  thread is killed with its process);
- the recorder process is slow or not yet started: frames wait in the pipe (1 MiB where the
  system allows) and then in the buffer, up to `queue_ticks` ticks' worth of bytes; beyond
  that ticks are dropped and counted (configurations, environments and transitions never
  are), and the count goes to the recorder process with every frame, so its
  ``/cram/recorder`` messages report them as `SessionRecorder`'s do.

Never blocking the loop: every write is non-blocking; `close` alone waits (a bounded time).
The recorder process ignores SIGINT and SIGTERM: it ends when the pipe ends, so a terminal's
Ctrl-C or a supervisor's SIGTERM of the controller never cuts it off before the last ticks.
"""

from __future__ import annotations

import fcntl
import logging
import marshal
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
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from cram_teleop.adapters import recording_channels
from cram_teleop.adapters.recording_format import floats

__all__ = ["TICK_FRAME", "RecorderProcess", "main"]

log = logging.getLogger(__name__)

FRAME = struct.Struct("<IB")
"""Every frame: the length of what follows the kind byte, and the kind."""
TICK_FRAME = struct.Struct("<IBqdBBbBqdqqII")
"""A tick frame's fixed part: FRAME, then tick, now, enabled, stop_latched, drive_alive (-1:
None), has measured, seq, received_at, measured flags, dropped so far, bytes of the pickled
inputs, bytes of the pickled status; then 8n bytes each of the command's position and
velocity and (when present) the measured position, then the two pickles."""
TICK_HEAD = TICK_FRAME.size - FRAME.size
KIND_START, KIND_TICK, KIND_CONFIG, KIND_ENV, KIND_EVENT, KIND_END = b"sTcevz"
PIPE_BYTES = 1 << 20
F_SETPIPE_SZ = 1031  # Linux
DEFAULT_QUEUE_TICKS = 5000
DEFAULT_WRITE_EVERY_TICKS = 10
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
        queue_ticks: ticks' worth of frames held in this process beyond the pipe before
            `on_tick` drops (and counts) them.
        write_every_ticks: the buffer goes into the pipe every this many ticks (and at
            every configuration, environment or transition).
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
        write_every_ticks: int = DEFAULT_WRITE_EVERY_TICKS,
        clock: Callable[[], float] = time.monotonic,
        clock_offset_s: float | None = None,
        status_every: int | None = None,
        python: str = sys.executable,
        **recorder_kw,
    ) -> None:
        from cram_teleop.adapters.recorder import DEFAULT_STATUS_EVERY

        if queue_ticks < 1 or write_every_ticks < 1:
            raise ValueError("queue_ticks and write_every_ticks must be positive")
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
        n = len(controller.q)
        self._n = n
        self._bound = int(queue_ticks) * (TICK_FRAME.size + 24 * n)
        self._write_every = int(write_every_ticks)
        self._out = bytearray()
        self._lock = threading.Lock()
        self._fd: int | None = None
        self._proc: subprocess.Popen | None = None
        self._since_write = 0
        self._prev_key = None
        self._config_version = 0
        self._environment_version = 0
        self._closed = False
        self.dead = False
        """The recorder process is gone (the pipe broke): every tick since is dropped."""
        self.dropped_ticks = 0
        """Ticks `on_tick` did not send (the buffer was full, or the recorder process gone)."""
        self.sent_ticks = 0

    # --- lifetime ----------------------------------------------------------------------

    def start(self) -> RecorderProcess:
        """Spawn the recorder process and send it the session's start."""
        if self._proc is not None:
            raise RuntimeError("the recorder is already started")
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
                [self._python, "-m", "cram_teleop.adapters.recorder_proc", str(r)],
                pass_fds=(r,),
                env=env,
                stdin=subprocess.DEVNULL,
            )
        finally:
            os.close(r)
        os.set_blocking(w, False)
        self._fd = w
        ctrl = self._controller
        env_in_force = ctrl.environment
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
            "environment": _env(env_in_force),
            "enable_on_connect": bool(ctrl.enable_on_connect),
            "started_stopped": bool(ctrl.started_stopped),
            "tick_implementation": ctrl.tick_implementation,
        }
        self._frame(KIND_START, pickle.dumps(start, _PICKLE))
        return self

    @property
    def pid(self) -> int | None:
        """The recorder process's id (None before `start`)."""
        return None if self._proc is None else self._proc.pid

    def close(self, timeout_s: float = 30.0) -> None:
        """Send what is left and the end; wait (at most `timeout_s`) for the recorder process
        to write it, the summary, and exit."""
        if self._closed or self._proc is None:
            self._closed = True
            return
        self._closed = True
        deadline = time.monotonic() + timeout_s
        with self._lock:
            self._out += _frame(KIND_END, pickle.dumps({"dropped": self.dropped_ticks}))
            while self._out and not self.dead:
                left = deadline - time.monotonic()
                if left <= 0 or not select.select([], [self._fd], [], left)[1]:
                    log.error("the recorder process took no more frames in %.0f s", timeout_s)
                    break
                self._send_locked()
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

    # --- the loop thread ---------------------------------------------------------------

    def on_tick(self, cmd, status, inputs) -> None:
        """Tick hook (loop thread): one frame of this tick's raw fields; never blocks."""
        if self._closed:
            return
        if status.config_version != self._config_version:  # never dropped: replay needs it
            self._config_version = status.config_version
            msg = (status.tick, status.time, status.config_version, self._controller.config)
            self._frame(KIND_CONFIG, pickle.dumps(msg, _PICKLE))
        if status.environment_version != self._environment_version:  # never dropped either
            self._environment_version = v = status.environment_version
            msg = (status.tick, status.time, v, _env(self._controller.environment))
            self._frame(KIND_ENV, pickle.dumps(msg, _PICKLE))
        if self.dead or len(self._out) > self._bound:
            self.dropped_ticks += 1
            if not self.dead:  # the buffer still drains into the pipe as the ticks go on
                with self._lock:
                    self._since_write += 1
                    if self._since_write >= self._write_every:
                        self._send_locked()
            return
        k = status.tick
        key = recording_channels.status_change_key(status)
        due = key != self._prev_key or k % self._every == 0  # what the writer keeps
        self._prev_key = key
        st = _dumps(status.__dict__.copy()) if due else b""
        if (
            inputs.target is None
            and inputs.twist is None
            and inputs.joint_jog is None
            and not inputs.events
            and inputs.drive_fault is None
        ):
            extra = b""
        else:
            extra = _dumps(
                (inputs.target, inputs.twist, inputs.joint_jog, inputs.events, inputs.drive_fault)
            )
        m = inputs.measured
        alive = inputs.drive_alive
        n8 = 8 * self._n
        size = TICK_HEAD + (3 if m is not None else 2) * n8 + len(extra) + len(st)
        head = TICK_FRAME.pack(
            size,
            KIND_TICK,
            k,
            status.time,
            cmd.enabled,
            cmd.stop_latched,
            -1 if alive is None else alive,
            m is not None,
            0 if m is None else m.seq,
            0.0 if m is None else m.received_at,
            0 if m is None else m.flags,
            self.dropped_ticks,
            len(extra),
            len(st),
        )
        parts = (
            (head, cmd.position, cmd.velocity, m.position, extra, st)
            if m is not None
            else (
                head,
                cmd.position,
                cmd.velocity,
                extra,
                st,
            )
        )
        frame = b"".join(parts)  # the arrays' raw doubles (C-contiguous float64)
        with self._lock:
            self._out += frame
            self.sent_ticks += 1
            self._since_write += 1
            if self._since_write >= self._write_every:
                self._send_locked()

    def on_transition(self, transition) -> None:
        """Transition sink: a frame of its own, sent now; never dropped."""
        if not self._closed:
            self._frame(KIND_EVENT, pickle.dumps(transition, _PICKLE))

    def _frame(self, kind: int, body: bytes) -> None:
        with self._lock:
            self._out += _frame(kind, body)
            self._send_locked()

    def _send_locked(self) -> None:
        """Write what the pipe takes of the buffer (non-blocking; the lock held)."""
        self._since_write = 0
        if self.dead or self._fd is None or not self._out:
            return
        try:
            n = os.write(self._fd, self._out)
        except BlockingIOError:
            return
        except OSError as exc:  # BrokenPipeError: the recorder process is gone
            self.dead = True
            self._out.clear()
            log.error("the recorder process is gone (%s): ticks are dropped from now on", exc)
            return
        del self._out[:n]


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


def plain(v):
    """`v` as plain values (`unplain` is its inverse, bit for bit)."""
    t = type(v)
    if t in _PLAIN:
        return v
    if t is np.ndarray and not v.dtype.hasobject:
        return ["a", v.tobytes(), v.dtype.str, v.shape]
    if isinstance(v, Enum):
        return ["e", _name(t), v._value_]
    if t is tuple:
        return ["t", [plain(x) for x in v]]
    if t is list:
        return ["l", [plain(x) for x in v]]
    if t is dict:
        return ["d", {k: plain(x) for k, x in v.items()}]
    if isinstance(v, tuple) and hasattr(t, "_fields"):  # a NamedTuple
        return ["n", _name(t), [plain(x) for x in v]]
    if isinstance(v, np.generic):
        return ["g", v.dtype.str, v.tobytes()]
    slots = getattr(t, "__slots__", None)
    if slots is not None and not hasattr(v, "__dict__"):
        return ["s", _name(t), {k: plain(getattr(v, k)) for k in slots}]
    if hasattr(v, "__dict__"):  # dataclasses (frozen too): their instance dict
        return ["o", _name(t), {k: plain(x) for k, x in v.__dict__.items()}]
    return ["p", pickle.dumps(v, _PICKLE)]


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
    """The recorder process: frames from the pipe `argv[0]` (a file descriptor) to a file."""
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
            if kind == KIND_TICK:
                (k, t, en, stop, alive, has_m, seq, at, mflags, dropped, ne, ns) = (
                    TICK_FRAME.unpack_from(head + body)[2:]
                )
                o = TICK_HEAD
                pos = np.frombuffer(body, f64, n, o)
                vel = np.frombuffer(body, f64, n, o + n8)
                o += 2 * n8
                measured = None
                if has_m:
                    measured = MeasuredState(np.frombuffer(body, f64, n, o), seq, at, mflags)
                    o += n8
                kw = {}
                if ne:
                    target, twist, jog, events, fault = _loads(body[o : o + ne])
                    kw = dict(
                        target=target, twist=twist, joint_jog=jog, events=events, drive_fault=fault
                    )
                    o += ne
                if ns:
                    status = object.__new__(Status)
                    status.__dict__.update(_loads(body[o : o + ns]))
                else:
                    status = _Light(k, t)
                inputs = TickInputs(
                    measured=measured, drive_alive=None if alive < 0 else bool(alive), **kw
                )
                rec.dropped_ticks = dropped
                while len(q) >= cap:
                    time.sleep(0.005)
                q.append(("tick", Command.of(pos, vel, bool(en), bool(stop)), status, inputs))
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
