"""Recording through a recorder process (`RecorderProcess`): the file holds what the in-process
`SessionRecorder` writes of the same session and replays bit-exact; a SIGKILLed controller
leaves a complete file; a SIGKILLed or stalled recorder process leaves the controller running,
its ticks dropped and counted."""

from __future__ import annotations

import json
import marshal
import math
import os
import pickle
import signal
import subprocess
import sys
import textwrap
import time

from tests.adapters.test_recorder import HOME, ROBOT, SRC, _Sink, record_session
from tests.adapters.test_recording_environment import _checker
from tests.control.test_space_replace import FAR

from cram_teleop.adapters.recorder import SessionRecorder, read_recording, robot_info
from cram_teleop.adapters.recorder_proc import RecorderProcess, plain, unplain
from cram_teleop.app.replay import replay_recording
from cram_teleop.control.config import ControllerConfig
from cram_teleop.control.controller import Controller, Event, EventKind, MeasuredState, TickInputs
from cram_teleop.control.loop import ControlLoop
from cram_teleop.core.inputs import parse_joint_jog, parse_pose, parse_twist
from cram_teleop.core.transforms import matrix_to_wxyz


def _same(a, b) -> bool:
    """Equal, NaN equal to NaN (the decoded values of two files)."""
    return json.dumps(a, sort_keys=True, default=repr) == json.dumps(
        b, sort_keys=True, default=repr
    ) or (isinstance(a, float) and math.isnan(a) and math.isnan(b))


def _session(path, cls, **kw):
    patch = {"ik": {"lambda_max": 0.03}, "ee_speed_max": 0.2}
    stop = Event(EventKind.STOP, reason="operator stop", source="op")
    events = {
        250: [Event(EventKind.CONFIG, config=patch)],
        300: [stop],
        330: [Event(EventKind.ENABLE, source="op")],
    }
    return record_session(
        path, 600, events_at=events, environments_at={50: _checker(FAR)}, recorder_cls=cls, **kw
    )


def test_the_recorder_process_writes_what_the_writer_thread_writes_and_it_replays(tmp_path):
    """The same simulated session (a target, a configuration change, a stop and an enable, an
    environment) recorded in process and through the recorder process: the same ticks, inputs,
    statuses, configurations, environments and events; the commands written agree where
    both files have one (which ticks carry one depends on the writer's flush times); replay
    of the new file is bit-exact with every CRC checked."""
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    _session(a, SessionRecorder)
    proc = _session(b, RecorderProcess)
    assert proc.dropped_ticks == 0 and not proc.dead
    ra, rb = read_recording(a), read_recording(b)
    assert not rb.truncated and rb.stats["final"] and rb.stats["dropped_ticks"] == 0
    assert [t.tick for t in rb.ticks] == list(range(1, 601))
    for x, y in zip(ra.ticks, rb.ticks, strict=True):
        assert x.now == y.now and _same(x.inputs, y.inputs)
        assert (x.status is None) == (y.status is None)
        assert _same(x.status, y.status)
        if x.command is not None and y.command is not None:
            assert _same(x.command, y.command)
    assert _same(ra.configs, rb.configs) and len(rb.configs) == 2
    assert _same(ra.environments, rb.environments) and len(rb.environments) == 2
    assert _same(ra.events, rb.events) and len(rb.events) >= 3
    session_a, session_b = dict(ra.session), dict(rb.session)
    session_a.pop("started_at_unix_s"), session_b.pop("started_at_unix_s")
    assert session_a == session_b
    report = replay_recording(rb)
    assert report.bit_exact and report.ticks == 600 and report.code_mismatches == 0
    assert report.config_changes == 1 and report.crc_mismatches == 0
    assert report.crc_checked >= report.commands_compared > 0


def test_a_full_file_goes_on_in_the_next_at_a_tick_with_a_status(tmp_path):
    """Rotation in the recorder process: every part reads whole, starts with a status and a
    command on its first tick, and the parts together hold every tick once."""
    first = tmp_path / "session-20260101-000000.mcap"
    _session(first, RecorderProcess, max_file_bytes=30_000, chunk_bytes=4096)
    parts = {}
    for path in tmp_path.glob("session-*.mcap"):
        rec = read_recording(path)
        parts[rec.session.get("part", 1)] = rec
    assert len(parts) >= 2 and sorted(parts) == list(range(1, len(parts) + 1))
    ticks = []
    for i in sorted(parts):
        rec = parts[i]
        assert not rec.truncated
        assert rec.ticks[0].status is not None and rec.ticks[0].command is not None
        ticks += [t.tick for t in rec.ticks]
    assert ticks == list(range(1, 601))
    assert replay_recording(read_recording(first)).bit_exact


GIVE_UP_S = 60.0
"""How long a wait for an event (a flush, a process's exit) goes on before the test fails: a
bound on a hang, not a window on timing; each of them takes well under a second on an idle
machine, and an event that happens at all happens long before."""


CONTROLLER = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    sys.path.insert(0, {src!r})
    from cram_teleop.adapters.recorder import robot_info
    from cram_teleop.adapters.recorder_proc import RecorderProcess, plain, unplain
    from cram_teleop.control.config import ControllerConfig
    from cram_teleop.control.controller import Controller, MeasuredState, TickInputs
    from cram_teleop.core.robot import load_robot

    robot = load_robot()
    q0 = np.array({q0!r})
    ctrl = Controller(robot, ControllerConfig.from_robot(robot), q0)
    rec = RecorderProcess({path!r}, ctrl, robot_info(robot, None, None),
                          flush_interval_s=0.05, clock=lambda: 0.0).start()
    print("RECORDER", rec.pid, flush=True)
    k = 0
    told = False
    while True:  # until killed
        k += 1
        inputs = TickInputs(measured=MeasuredState(q0, k, k * 0.002))
        cmd, status = ctrl.tick(k * 0.002, inputs)
        rec.on_tick(cmd, status, inputs)
        if not told and rec.sent_ticks >= 500:  # framed and into the pipe
            print("SENT", rec.sent_ticks, flush=True)
            told = True
        time.sleep(0.001)
    """
)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_a_killed_controller_leaves_a_complete_file(tmp_path):
    """SIGKILL of the controller process: the recorder process reads the pipe to its end,
    writes the summary and exits; the file is whole (not truncated) and holds every tick
    from 1 on up to at least those sent before the kill, and replays exactly."""
    path = tmp_path / "killed.mcap"
    code = CONTROLLER.format(src=str(SRC), q0=HOME.tolist(), path=str(path))
    proc = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        line = proc.stdout.readline()
        assert line.startswith("RECORDER"), proc.stderr.read()
        recorder_pid = int(line.split()[1])
        line = proc.stdout.readline()
        assert line.startswith("SENT"), proc.stderr.read()
        sent = int(line.split()[1])
        time.sleep(0.3)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    assert proc.returncode == -signal.SIGKILL
    deadline = time.monotonic() + GIVE_UP_S
    while _alive(recorder_pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _alive(recorder_pid), "the recorder process outlived its pipe"
    rec = read_recording(path)
    assert not rec.truncated and rec.stats["final"]
    assert len(rec.ticks) >= sent >= 500
    assert [t.tick for t in rec.ticks] == list(range(1, len(rec.ticks) + 1))
    report = replay_recording(rec)
    assert report.bit_exact and report.ticks == len(rec.ticks)


def _controller():
    config = ControllerConfig.from_robot(ROBOT)
    return Controller(ROBOT, config, HOME), config


def _ticks(ctrl, rec, first: int, count: int) -> int:
    """`count` ticks from `first`, the sender's work (`drain`) done here every 10 ticks and
    at the end (the recorder started without its thread: deterministic)."""
    for k in range(first, first + count):
        inputs = TickInputs(measured=MeasuredState(HOME, k, k * 0.002))
        cmd, status = ctrl.tick(k * 0.002, inputs)
        rec.on_tick(cmd, status, inputs)
        if k % 10 == 0:
            rec.drain()
    rec.drain()
    return first + count


def _wait_flushed(path, ticks: int) -> None:
    deadline = time.monotonic() + GIVE_UP_S
    while time.monotonic() < deadline:
        try:
            if len(read_recording(path).ticks) >= ticks:
                return
        except Exception:  # not yet a readable file
            pass
        time.sleep(0.05)
    raise AssertionError(f"{ticks} ticks never reached {path}")


def test_a_killed_recorder_process_leaves_the_controller_running(tmp_path):
    """SIGKILL of the recorder process: `on_tick` goes on without an error, counts every
    tick from the broken pipe on as dropped, and `close` returns; the file reads up to its
    last flush."""
    path = tmp_path / "s.mcap"
    ctrl, _ = _controller()
    rec = RecorderProcess(
        path, ctrl, robot_info(ROBOT, None, None), clock=lambda: 0.0, flush_interval_s=0.05
    ).start(thread=False)
    k = _ticks(ctrl, rec, 1, 200)
    _wait_flushed(path, 200)
    os.kill(rec.pid, signal.SIGKILL)
    rec._proc.wait(10)
    k = _ticks(ctrl, rec, k, 300)  # the first write after the kill finds the pipe broken
    assert rec.dead and not rec._queue
    assert 0 < rec.dropped_ticks <= 300
    assert rec.sent_ticks + rec.dropped_ticks == k - 1
    t0 = time.monotonic()
    rec.close(timeout_s=5)
    assert time.monotonic() - t0 < 5
    got = read_recording(path)
    assert got.truncated and len(got.ticks) >= 200
    assert [t.tick for t in got.ticks] == list(range(1, len(got.ticks) + 1))


def test_a_stalled_recorder_process_makes_the_controller_drop_and_count(tmp_path):
    """The recorder process stopped (SIGSTOP): frames fill the pipe and the buffer, then
    `queue_ticks` ticks wait in the queue; every tick beyond is dropped and counted, never
    waited for; resumed, the file holds every tick sent and its final statistics the drops."""
    path = tmp_path / "s.mcap"
    ctrl, _ = _controller()
    rec = RecorderProcess(
        path, ctrl, robot_info(ROBOT, None, None), clock=lambda: 0.0, queue_ticks=50
    ).start(thread=False)
    k = _ticks(ctrl, rec, 1, 20)
    _wait_flushed(path, 20)
    os.kill(rec.pid, signal.SIGSTOP)
    try:
        k = _ticks(ctrl, rec, k, 6000)  # more than the pipe (1 MiB) and the buffer hold
        assert rec.dropped_ticks > 0 and not rec.dead
        assert len(rec._queue) == 50  # the ticks the buffer left queued, up to queue_ticks
        assert rec.sent_ticks + len(rec._queue) + rec.dropped_ticks == k - 1
    finally:
        os.kill(rec.pid, signal.SIGCONT)
    deadline = time.monotonic() + GIVE_UP_S  # the buffer drains into the pipe as the ticks go on
    while (rec._out or rec._queue) and time.monotonic() < deadline:
        k = _ticks(ctrl, rec, k, 10)
        time.sleep(0.01)
    k = _ticks(ctrl, rec, k, 100)
    rec.close()
    got = read_recording(path)
    assert not got.truncated
    assert got.stats["dropped_ticks"] == rec.dropped_ticks
    assert len(got.ticks) == rec.sent_ticks
    assert got.missing_ticks() and got.ticks[-1].tick == k - 1  # a gap, then ticks again


def test_plain_values_come_back_as_the_same_objects():
    """`plain`/`unplain` through `marshal`, on every status and motion input of a session
    (targets, twists and joint jogs, events, the deferred measures): pickle (an independent
    serialiser) makes the same bytes of the original and of what comes back."""
    seen = []
    ctrl, _ = _controller()
    loop = ControlLoop(ctrl, _Sink())
    loop.add_tick_hook(lambda c, s, i: seen.append((s, i)))
    T = ROBOT.fk(HOME)
    loop.submit_measured(HOME, 0)
    for k in range(1, 80):
        if k == 20:
            loop.submit_target(parse_pose(T[:3, 3] + 0.01, matrix_to_wxyz(T[:3, :3])), "t")
        if k == 40:
            loop.submit_twist(parse_twist([0.01, 0, 0], [0, 0, 0]), "t")
        if k == 60:
            loop.submit_joint_jog(parse_joint_jog([0.01] * 12, 12), "t")
        if k == 70:
            loop.submit_event(Event(EventKind.STOP, reason="r", source="t"))
        loop.step_once()
        loop.submit_measured(HOME, k)
    values = [s.__dict__.copy() for s, _ in seen] + [dict(i.__dict__) for _, i in seen]
    assert any(v.get("target") is not None for v in values[len(seen) :])
    for v in values:
        back = unplain(marshal.loads(marshal.dumps(plain(v))))
        assert pickle.dumps(back, 4) == pickle.dumps(v, 4)


def test_the_controller_records_through_a_recorder_process_unless_asked_in_process(tmp_path):
    """`controller_proc.start_recorder`: a `RecorderProcess` by default, the writer thread's
    `SessionRecorder` with `record_process` false; each has the file's start written when it
    returns (the restart test counts the files), and writes a whole file."""
    from cram_teleop.app.controller_proc import start_recorder
    from cram_teleop.app.settings import ControllerSettings, load_settings

    for in_process, cls in ((False, RecorderProcess), (True, SessionRecorder)):
        folder = tmp_path / str(in_process)
        values = {"data_dir": str(folder), "record_process": not in_process}
        settings = load_settings(ControllerSettings, values)
        ctrl, _ = _controller()
        rec = start_recorder(settings, ctrl)
        assert type(rec) is cls
        (path,) = folder.glob("session-*.mcap")  # started: the file's start is written
        assert read_recording(path).session["format_version"] == 4
        _ticks_with(ctrl, rec, 50)
        rec.close()
        (path,) = folder.glob("session-*.mcap")
        got = read_recording(path)
        assert not got.truncated and [t.tick for t in got.ticks] == list(range(1, 51))


def _ticks_with(ctrl, rec, count: int) -> None:
    for k in range(1, count + 1):
        inputs = TickInputs(measured=MeasuredState(HOME, k, k * 0.002))
        cmd, status = ctrl.tick(k * 0.002, inputs)
        rec.on_tick(cmd, status, inputs)
