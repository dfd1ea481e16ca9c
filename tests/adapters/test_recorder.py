"""The MCAP session recorder: exact JSON round trips, a readable file, the loop never blocked,
drops counted, config changes recorded, and a file readable after a SIGKILL of its writer."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cram_teleop.adapters import recorder as rec_mod
from cram_teleop.adapters.recorder import (
    SessionRecorder,
    new_session_path,
    read_recording,
    robot_info,
    tick_inputs_from_json,
    tick_inputs_to_json,
)
from cram_teleop.app.replay import replay_recording
from cram_teleop.control.config import ControllerConfig
from cram_teleop.control.controller import (
    Command,
    Controller,
    Event,
    EventKind,
    MeasuredState,
    TickInputs,
)
from cram_teleop.control.loop import ControlLoop
from cram_teleop.core.configurations import cram_configurations
from cram_teleop.core.drive_model import DriveModel
from cram_teleop.core.inputs import JointJog, PoseTarget, TwistJog, parse_pose
from cram_teleop.core.robot import load_robot
from cram_teleop.core.transforms import matrix_to_wxyz

ROBOT = load_robot()
HOME = np.array(cram_configurations().q("research_home"))
SRC = Path(__file__).resolve().parents[2] / "server"
TARGET_TICK = 180  # the controller enables after 0.3 s of steady drive state (tick ~151)


def _strict_json(data: bytes):
    def no_constants(name):
        raise ValueError(f"non-standard JSON constant {name}")

    return json.loads(data, parse_constant=no_constants)


class _Sink:
    def publish_command(self, position, velocity, flags) -> None:
        pass


def record_session(
    path: Path,
    ticks: int,
    *,
    events_at: dict | None = None,
    after_tick=None,
    checker=None,
    environments_at: dict | None = None,
    compiled: bool = True,
    recorder_cls=SessionRecorder,
    **rec_kw,
):
    """A loop with a simulated clock closing on the drive model, recorded to `path`.

    `after_tick(k, recorder)`, if given, is called after every tick k; `checker` is the
    controller's initial environment, `environments_at` {tick: checker or None} those
    submitted to the loop before a tick; `compiled` the controller's tick; `recorder_cls`
    `SessionRecorder` (blocking when its queue is full) or `RecorderProcess`."""
    config = ControllerConfig.from_robot(ROBOT)
    ctrl = Controller(ROBOT, config, HOME, checker=checker, compiled=compiled)
    clock = {"t": 0.0}
    loop = ControlLoop(ctrl, _Sink(), clock=lambda: clock["t"])
    if recorder_cls is SessionRecorder:
        rec_kw["block_when_full"] = True
    recorder = recorder_cls(
        path,
        ctrl,
        robot_info(ROBOT, None, None),
        source="test",
        clock=lambda: clock["t"],
        **rec_kw,
    ).start()
    loop.add_tick_hook(recorder.on_tick)
    loop.add_transition_sink(recorder.on_transition)
    drive = DriveModel(ROBOT.limits, HOME)
    T = ROBOT.fk(HOME)
    target = parse_pose(T[:3, 3] + [0.05, -0.03, 0.02], matrix_to_wxyz(T[:3, :3]))
    loop.submit_measured(drive.position, 0)
    events_at = events_at or {}
    for k in range(1, ticks + 1):
        clock["t"] = k * config.dt
        if k == TARGET_TICK:
            loop.submit_target(target, "test")
        for ev in events_at.get(k, ()):
            loop.submit_event(ev)
        if k in (environments_at or {}):
            loop.submit_environment(environments_at[k])
        cmd, _ = loop.step_once()
        s = drive.step(config.dt, cmd.position, enabled=cmd.enabled, stop=cmd.stop_latched)
        loop.submit_measured(s.position, k)
        if after_tick is not None:
            after_tick(k, recorder)
    recorder.close()
    return recorder


# --- encodings -----------------------------------------------------------------------------

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)


@settings(max_examples=60, deadline=None)
@given(
    st.lists(finite, min_size=3, max_size=3),
    st.lists(finite, min_size=4, max_size=4),
    st.lists(finite, min_size=12, max_size=12),
    finite,
    st.integers(0, 2**63 - 1),
    st.sampled_from([None, True, False]),
)
def test_tick_inputs_round_trip_bit_for_bit(p, q, v, at, seq, alive):
    pose = PoseTarget(np.array(p), np.array(q))
    inputs = TickInputs(
        target=(pose, at, "gizmo"),
        twist=(TwistJog(np.array(p), np.array(p[::-1]), "tool", 0.25), at, "pad"),
        joint_jog=(JointJog(np.array(v), 0.5), at, "keys"),
        measured=MeasuredState(np.array(v), seq, at, 3),
        drive_alive=alive,
        events=[
            Event(EventKind.STOP, source="api"),
            Event(EventKind.CONFIG, config={"ik": {"lambda_max": 0.01}}, source="api"),
            Event(EventKind.REJECTED, reason="bad NaN input"),
        ],
    )
    wire = json.dumps(tick_inputs_to_json(inputs), allow_nan=False)
    back = tick_inputs_from_json(json.loads(wire))
    assert back.target[0].position.tobytes() == pose.position.tobytes()
    assert back.target[0].wxyz.tobytes() == pose.wxyz.tobytes()
    assert back.target[1:] == (at, "gizmo")
    assert back.twist[0].linear.tobytes() == np.array(p).tobytes()
    assert (back.twist[0].frame, back.twist[0].duration) == ("tool", 0.25)
    assert back.joint_jog[0].velocity.tobytes() == np.array(v).tobytes()
    assert back.measured.position.tobytes() == np.array(v).tobytes()
    assert (back.measured.seq, back.measured.received_at, back.measured.flags) == (seq, at, 3)
    assert back.drive_alive is alive
    assert [e.kind for e in back.events] == [EventKind.STOP, EventKind.CONFIG, EventKind.REJECTED]
    assert back.events[1].config == {"ik": {"lambda_max": 0.01}}
    assert back.events[2].reason == "bad NaN input"


def test_empty_inputs_round_trip():
    back = tick_inputs_from_json(json.loads(json.dumps(tick_inputs_to_json(TickInputs()))))
    assert back == TickInputs(events=[])


def test_new_session_paths_do_not_collide(tmp_path):
    a = new_session_path(tmp_path / "d")
    a.touch()
    b = new_session_path(tmp_path / "d", None)
    assert a != b and a.parent == b.parent and b.suffix == ".mcap"


# --- files ---------------------------------------------------------------------------------


def test_a_recorded_session_reads_back_complete(tmp_path):
    path = tmp_path / "s.mcap"
    recorder = record_session(path, 240)
    assert recorder.written_ticks == 240 and recorder.dropped_ticks == 0
    rec = read_recording(path)
    assert not rec.truncated
    assert [t.tick for t in rec.ticks] == list(range(1, 241))
    assert rec.session["format"] == "cram-teleop-session"
    assert rec.session["q_initial"] == HOME.tolist()
    assert rec.session["robot"]["n"] == 12 and rec.session["robot"]["urdf_sha256"]
    assert rec.configs[0]["config"] == ControllerConfig.from_robot(ROBOT).to_json()
    assert rec.stats["final"] and rec.stats["written_ticks"] == 240
    last = rec.ticks[-1]
    assert last.status["mode"] == "TARGET" and last.status["measures"]["harmonic_isotropy"] > 0
    assert last.command["enabled"] and len(last.command["position"]) == 12
    assert rec.ticks[TARGET_TICK - 1].inputs["target"]["source"] == "test"
    assert rec.ticks[0].status["error_position"] is None  # NaN when not tracking -> null


PROTOBUF_TOPICS = {rec_mod.TOPICS["tick"], rec_mod.TOPICS["status"]}


def _protobuf_class(schema):
    """The message class google.protobuf builds from a file's FileDescriptorSet (what
    Foxglove decodes with)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    pool = descriptor_pool.DescriptorPool()
    for fd in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))


@pytest.mark.parametrize("encoding", ["protobuf", "json"])
def test_every_message_decodes_with_the_schema_in_the_file(tmp_path, encoding):
    """Format 3 (protobuf): ticks and statuses are protobuf that google.protobuf decodes with
    the file's descriptor set, the rest strict JSON with a JSON Schema; format 2: all JSON."""
    from mcap.reader import make_reader

    path = tmp_path / "s.mcap"
    record_session(path, 30, encoding=encoding)
    binary = PROTOBUF_TOPICS if encoding == "protobuf" else set()
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.topic for c in summary.channels.values()}
        tf = {"/tf", "/tf_static"} if encoding == "protobuf" else set()
        assert topics == set(rec_mod.TOPICS.values()) | tf
        classes = {}
        for channel in summary.channels.values():
            schema = summary.schemas[channel.schema_id]
            if channel.topic in tf:
                assert schema.name == "foxglove.FrameTransforms"
                classes[channel.id] = _protobuf_class(schema)
            elif channel.topic in binary:
                assert (channel.message_encoding, schema.encoding) == ("protobuf", "protobuf")
                classes[channel.id] = _protobuf_class(schema)
            else:
                assert (channel.message_encoding, schema.encoding) == ("json", "jsonschema")
                assert _strict_json(schema.data)["type"] == "object"
        counts: dict[str, int] = {}
        for _, channel, message in reader.iter_messages():
            if channel.id in classes:
                decoded = classes[channel.id].FromString(message.data)
                if channel.topic in tf:
                    assert decoded.transforms
                else:
                    assert decoded.tick == message.sequence
            else:
                _strict_json(message.data)
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    topics = rec_mod.TOPICS
    assert counts[topics["tick"]] == 30
    if encoding == "json":
        assert counts[topics["status"]] == 30
    else:  # every 10th tick, and the first; the flags do not change in 30 ticks
        assert counts[topics["status"]] == 1 + 3
    assert counts[topics["session"]] == 1 and counts[topics["config"]] == 1
    assert counts[topics["recorder"]] >= 1  # periodic writer statistics, then the final ones


@pytest.mark.parametrize("encoding", ["protobuf", "json"])
def test_both_formats_replay_bit_exact(tmp_path, encoding):
    """Format 3 writes a status every 10th tick and at every change of the flags; format 2
    (JSON) every tick; both replay bit for bit, every tick's inputs and command recorded."""
    path = tmp_path / "s.mcap"
    record_session(path, 400, encoding=encoding)
    rec = read_recording(path)
    assert rec.session["format_version"] == {"protobuf": 4, "json": 2}[encoding]
    assert [t.tick for t in rec.ticks] == list(range(1, 401))
    with_status = [t.tick for t in rec.ticks if t.status is not None]
    with_command = [t.tick for t in rec.ticks if t.command is not None]
    if encoding == "json":
        assert with_status == with_command == list(range(1, 401))
    else:  # format 4: the command with the status, and on the last tick before a flush
        assert set(range(10, 401, 10)) | {1} <= set(with_status) < set(range(1, 401))
        assert set(with_status) <= set(with_command) < set(range(1, 401))
        assert with_command[-1] == 400
        enabled_at = next(t.tick for t in rec.ticks if t.status and t.status["enabled"])
        assert rec.ticks[enabled_at - 1].command["enabled"]  # the change at its tick
        assert not rec.ticks[enabled_at - 2].status["enabled"]  # a status the tick before
    report = replay_recording(rec)
    assert report.bit_exact and report.ticks == 400 and report.code_mismatches == 0
    assert report.commands_compared == len(with_command)
    if encoding == "protobuf":  # every command not written is checked by a CRC
        assert report.crc_mismatches == 0 and report.crc_checked >= len(with_command)


@pytest.mark.parametrize("encoding", ["protobuf", "json"])
@pytest.mark.parametrize("compiled", [True, False])
def test_the_session_names_its_tick_and_replay_runs_that_tick(
    tmp_path, monkeypatch, encoding, compiled
):
    """The session message of either encoding carries the recording controller's tick, one
    its schema in the file allows; replay builds its controller with that tick and replays
    bit for bit."""
    from mcap.reader import make_reader

    from cram_teleop.control import controller as ctrl_mod

    path = tmp_path / "s.mcap"
    record_session(path, 250, encoding=encoding, compiled=compiled)
    rec = read_recording(path)
    name = "compiled" if compiled else "reference"
    assert rec.session["tick"] == name
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    (channel,) = [c for c in summary.channels.values() if c.topic == rec_mod.TOPICS["session"]]
    schema = json.loads(summary.schemas[channel.schema_id].data)
    assert name in schema["properties"]["tick"]["enum"]
    built = []

    class Spy(Controller):
        def __init__(self, *args, **kw) -> None:
            super().__init__(*args, **kw)
            built.append(self.tick_implementation)

    monkeypatch.setattr(ctrl_mod, "Controller", Spy)
    report = replay_recording(rec)
    assert built == [name]
    assert report.bit_exact and report.ticks == 250


def test_a_config_change_is_recorded_and_replayed(tmp_path):
    path = tmp_path / "s.mcap"
    patch = {"ik": {"lambda_max": 0.03, "W": [1.0, 1.0, 10.0]}, "ee_speed_max": 0.2}
    record_session(path, 60, events_at={20: [Event(EventKind.CONFIG, config=patch)]})
    rec = read_recording(path)
    assert [c["config_version"] for c in rec.configs] == [0, 1]
    assert rec.configs[1]["tick"] == 20
    assert rec.configs[1]["config"]["ik"]["lambda_max"] == 0.03
    assert rec.configs[1]["config"]["ik"]["W"][2][2] == 10.0
    report = replay_recording(rec)
    assert report.bit_exact and report.config_changes == 1 and not report.warnings


def test_safety_transitions_are_recorded_with_their_reasons(tmp_path):
    path = tmp_path / "s.mcap"
    stop = Event(EventKind.STOP, reason="operator stop", source="op")
    record_session(path, 260, events_at={200: [stop], 230: [Event(EventKind.ENABLE, source="op")]})
    rec = read_recording(path)
    kinds = [(e["kind"], e["tick"], e["source"]) for e in rec.events]
    # a status is written at every change of the flags, so the enabling tick has one
    enabled_at = next(t.tick for t in rec.ticks if t.status and t.status["enabled"])
    assert kinds == [
        ("drive_back", 1, ""),
        ("enable", enabled_at, ""),
        ("stop", 200, "op"),
        ("enable", 230, "op"),
    ]
    assert rec.events[2]["reason"] == "operator stop"
    assert rec.session["start_stopped"] is False
    assert replay_recording(rec).bit_exact


def test_a_recording_without_events_still_reads_and_replays(tmp_path, monkeypatch):
    """Files written before `/cram/event` and `start_stopped` existed."""
    monkeypatch.delitem(rec_mod.TOPICS, "event")
    path = tmp_path / "old.mcap"
    record_session(path, 200)
    monkeypatch.undo()
    rec = read_recording(path)
    assert rec.events == [] and len(rec.ticks) == 200
    rec.session.pop("start_stopped")
    assert replay_recording(rec).bit_exact


def test_on_tick_never_blocks_and_counts_what_it_drops(tmp_path, monkeypatch):
    """A writer stuck on a hung disk: the loop's hook still returns, and the ticks it cannot
    queue are counted and reported in the file.

    The writer blocks in its first tick until the test releases it; the 199 ticks after it
    go into the 8-slot queue or are dropped, so exactly 199 - 8 are dropped. The ticks run in
    a thread of their own: a hook that waited for the writer would wait until the release,
    which comes only after the join (the join bounds the test, it times nothing). Catches an
    `on_tick` that blocks when the queue is full, or that loses or double-counts ticks.
    """
    config = ControllerConfig.from_robot(ROBOT)
    ctrl = Controller(ROBOT, config, HOME)
    path = tmp_path / "slow.mcap"
    queue_ticks = 8
    recorder = SessionRecorder(path, ctrl, robot_info(ROBOT, None, None), queue_ticks=queue_ticks)
    real_write = recorder._write_item
    stuck, release = threading.Event(), threading.Event()

    def hung_write(item):
        stuck.set()
        release.wait(30)
        real_write(item)

    monkeypatch.setattr(recorder, "_write_item", hung_write)
    recorder.start()

    def tick(k: int) -> None:
        cmd, status = ctrl.tick(
            k * config.dt, TickInputs(measured=MeasuredState(HOME, k, k * config.dt))
        )
        recorder.on_tick(cmd, status, TickInputs())

    ticks = 200
    try:
        tick(1)
        assert stuck.wait(10), "the writer never took the first tick"
        loop = threading.Thread(target=lambda: [tick(k) for k in range(2, ticks + 1)])
        loop.start()
        loop.join(20)
        assert not release.is_set()  # the writer was hung for the whole loop
        assert not loop.is_alive(), "on_tick waited for the hung writer"
        assert recorder.dropped_ticks == ticks - 1 - queue_ticks
    finally:
        release.set()

    def written(n: int) -> None:
        deadline = time.monotonic() + 10.0
        while recorder.written_ticks < n and time.monotonic() < deadline:
            time.sleep(0.005)

    written(1 + queue_ticks)
    after = 10  # written once the disk is back: the dropped ticks become a gap in the file
    for k in range(1, after + 1):
        tick(ticks + k)
        written(1 + queue_ticks + k)  # one at a time: none of these is dropped
    recorder.close()
    assert recorder.dropped_ticks == ticks - 1 - queue_ticks
    assert recorder.written_ticks == 1 + queue_ticks + after
    rec = read_recording(path)
    assert rec.stats["dropped_ticks"] == recorder.dropped_ticks
    assert len(rec.ticks) == recorder.written_ticks
    assert rec.missing_ticks()  # the gaps are visible, and replay refuses to go past them
    report = replay_recording(rec)
    assert report.missing_ticks and report.ticks < 200


KILLED_WRITER = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    sys.path.insert(0, {src!r})
    from cram_teleop.adapters.recorder import SessionRecorder, robot_info
    from cram_teleop.control.config import ControllerConfig
    from cram_teleop.control.controller import Controller, MeasuredState, TickInputs
    from cram_teleop.core.robot import load_robot

    robot = load_robot()
    q0 = np.array({q0!r})
    ctrl = Controller(robot, ControllerConfig.from_robot(robot), q0)
    rec = SessionRecorder({path!r}, ctrl, robot_info(robot, None, None),
                          flush_interval_s=0.05, clock=lambda: 0.0).start()
    k = 0
    def tick():
        global k
        k += 1
        inputs = TickInputs(measured=MeasuredState(q0, k, k * 0.002))
        cmd, status = ctrl.tick(k * 0.002, inputs)
        rec.on_tick(cmd, status, inputs)
    for _ in range(300):
        tick()
    while rec.flushed_ticks < 300:
        time.sleep(0.01)
    print("FLUSHED", rec.flushed_ticks, flush=True)
    while True:  # keep writing until killed: the tail is cut mid-chunk
        tick()
        time.sleep(0.001)
    """
)


def test_a_killed_writer_leaves_a_readable_file(tmp_path):
    path = tmp_path / "killed.mcap"
    code = KILLED_WRITER.format(src=str(SRC), q0=HOME.tolist(), path=str(path))
    proc = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        line = proc.stdout.readline()
        assert line.startswith("FLUSHED"), proc.stderr.read()
        flushed = int(line.split()[1])
        time.sleep(0.3)  # more ticks, some flushed, some not
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    assert proc.returncode == -signal.SIGKILL
    rec = read_recording(path)
    assert rec.truncated
    assert len(rec.ticks) >= flushed >= 300
    assert [t.tick for t in rec.ticks] == list(range(1, len(rec.ticks) + 1))
    report = replay_recording(rec)  # what survived replays exactly
    assert report.bit_exact and report.ticks == len(rec.ticks)


def test_a_file_cut_anywhere_reads_up_to_its_last_whole_chunk(tmp_path):
    path = tmp_path / "s.mcap"
    record_session(path, 200, chunk_bytes=4096)
    data = path.read_bytes()
    full = len(read_recording(path).ticks)
    counts = []
    for cut in np.linspace(200, len(data) - 1, 13).astype(int):
        part = tmp_path / f"cut{cut}.mcap"
        part.write_bytes(data[:cut])
        try:
            rec = read_recording(part)
        except rec_mod.RecordingError:  # cut before the session message
            counts.append(0)
            continue
        assert rec.truncated
        assert [t.tick for t in rec.ticks] == list(range(1, len(rec.ticks) + 1))
        counts.append(len(rec.ticks))
    assert counts == sorted(counts) and counts[-1] <= full and counts[-1] > 0.8 * full


def test_not_a_recording(tmp_path):
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"hello")
    with pytest.raises(rec_mod.RecordingError, match="not an MCAP"):
        read_recording(bad)
    with pytest.raises(rec_mod.RecordingError, match="no such file"):
        read_recording(tmp_path / "missing.mcap")


def test_status_json_has_no_non_finite_numbers():
    config = ControllerConfig.from_robot(ROBOT)
    ctrl = Controller(ROBOT, config, HOME)
    _, status = ctrl.tick(0.002, TickInputs(measured=MeasuredState(HOME, 1, 0.002)))
    assert math.isnan(status.error_position)
    d = rec_mod.status_to_json(status)
    assert d["error_position"] is None and d["error_rotation"] is None
    json.dumps(d, allow_nan=False)


# --- disk caps -----------------------------------------------------------------------------


def test_a_full_file_is_closed_and_the_session_goes_on_in_the_next(tmp_path):
    """Rotation at max_file_bytes: every part is a complete, readable recording that starts
    with the session and the configuration, and together they hold every tick once."""
    max_file, chunk = 60_000, 8 * 1024
    ticks = 900
    recorder = record_session(
        tmp_path / "session-20260101-000000.mcap",
        ticks,
        max_file_bytes=max_file,
        chunk_bytes=chunk,
    )
    paths = recorder.paths
    assert len(paths) >= 3, [p.stat().st_size for p in paths]
    assert sorted(tmp_path.glob("*.mcap")) == sorted(paths)
    seen = []
    for k, path in enumerate(paths):
        size = path.stat().st_size
        if k < len(paths) - 1:
            # closed once past the cap: at most one more chunk and the summary beyond it
            assert max_file <= size <= max_file + chunk + 32 * 1024, size
        rec = read_recording(path)
        assert rec.session["format"] == rec_mod.FORMAT
        assert rec.configs and rec.configs[0]["config"] == recorder._controller.config.to_json()
        if k:
            assert rec.session["part"] == k + 1 and rec.session["previous"] == paths[k - 1].name
            prev_last = read_recording(paths[k - 1]).ticks[-1]
            assert rec.session["q_initial"] == prev_last.command["position"]
        seen += [t.tick for t in rec.ticks]
    assert seen == list(range(1, ticks + 1))


def test_the_writer_index_is_bounded_by_max_file_chunks(tmp_path):
    """The MCAP writer keeps an index entry (about 600 bytes) per chunk of the open file until
    the file is closed, and the recorder closes a chunk at every flush (4 a second), so one
    long file grew the controller by 2 KB/s. Count-based: past a warm-up, 1500 more ticks
    (about as many chunks) leave at most `cap` chunks' worth of writer memory behind, and
    every closed part has at most `cap` chunks (its summary says)."""
    import tracemalloc

    from mcap.reader import make_reader

    cap, warmup, ticks = 40, 300, 1800
    held = {}

    def drained(k: int, recorder: SessionRecorder) -> None:
        if k not in (warmup, ticks):
            return
        while recorder.written_ticks < k:  # the writer thread has written tick k
            time.sleep(0.001)
        snap = tracemalloc.take_snapshot().filter_traces(
            (tracemalloc.Filter(True, "*/mcap/writer.py", all_frames=True),)
        )
        held[k] = sum(stat.size for stat in snap.statistics("filename"))

    tracemalloc.start(12)
    try:
        recorder = record_session(
            tmp_path / "session-20260101-000000.mcap",
            ticks,
            after_tick=drained,
            chunk_bytes=512,  # a chunk every tick or two: at least 20 files of `cap` chunks
            max_file_chunks=cap,
        )
    finally:
        tracemalloc.stop()
    chunks = []
    for path in recorder.paths[:-1]:
        with open(path, "rb") as f:
            chunks.append(make_reader(f).get_summary().statistics.chunk_count)
    grown = held[ticks] - held[warmup]
    assert grown <= cap * 2048, f"{grown / (ticks - warmup):.0f} bytes per tick"
    # checked after each tick (chunks this small: format 4 writes its ticks one by one),
    # whose messages (tick, status, /tf) can each close a chunk, after a flush may have
    # closed one: cap - 1 + 1 + 3; plus the chunk of the final statistics
    assert len(chunks) >= 20 and max(chunks) <= cap + 4, chunks


def test_old_recordings_beyond_the_total_cap_are_deleted_oldest_first(tmp_path):
    old = []
    for k in range(6):  # 6 x 40 kB of older sessions, oldest first
        p = tmp_path / f"session-2025010{k}-000000.mcap"
        p.write_bytes(b"x" * 40_000)
        os.utime(p, (1_000_000 + k, 1_000_000 + k))
        old.append(p)
    other = tmp_path / "notes.txt"
    other.write_bytes(b"y" * 100_000)  # not a recording: never touched
    max_file, max_total = 50_000, 200_000
    recorder = record_session(
        tmp_path / "session-20260101-000000.mcap",
        200,
        max_file_bytes=max_file,
        max_total_bytes=max_total,
    )
    left = sorted(p for p in tmp_path.glob("session-*.mcap") if p not in recorder.paths)
    # room was made for a whole new file: the others take at most max_total - max_file
    assert sum(p.stat().st_size for p in left) <= max_total - max_file
    assert left == old[-len(left) :] and len(left) == 3  # the newest kept, the oldest gone
    assert other.exists() and all(p.exists() for p in recorder.paths)


def test_caps_must_be_consistent(tmp_path):
    ctrl = Controller(ROBOT, ControllerConfig.from_robot(ROBOT), HOME)
    with pytest.raises(ValueError, match="max_total_bytes"):
        SessionRecorder(tmp_path / "a.mcap", ctrl, {}, max_file_bytes=2_000, max_total_bytes=1_000)


# --- format 4: the command on status ticks, predicted inputs -------------------------------


def _flip_last_bit(a: np.ndarray) -> np.ndarray:
    b = np.array(a, dtype="<f8")
    b.view("<i8")[0] ^= 1
    return b


@pytest.mark.parametrize("where", ["between status ticks", "the last tick without one"])
def test_a_command_that_differs_without_a_recorded_command_is_caught_by_its_crc(
    tmp_path, monkeypatch, where
):
    """Format 4 writes no command on most ticks: a replayed command one bit off on such a
    tick (and on no other: the controller's state is left alone) makes the replay not
    bit-exact through the CRC-32 of the next recorded command (the file's last tick has
    one)."""
    from cram_teleop.control import controller as ctrl_mod

    path = tmp_path / "s.mcap"
    record_session(path, 405)
    rec = read_recording(path)
    assert replay_recording(rec).bit_exact
    without = [t.tick for t in rec.ticks if t.command is None]
    if where == "between status ticks":
        flip = next(k for k in without if k > 300)
    else:  # status at 400; the file's last tick (405) has its command
        flip = max(without)
        assert rec.ticks[-1].command is not None and rec.ticks[-1].status is None
    assert flip in without

    class OneBitOff(Controller):
        def tick(self, now, inputs, **kw):
            cmd, status = super().tick(now, inputs, **kw)
            if status.tick == flip:
                cmd = Command(_flip_last_bit(cmd.position), cmd.velocity, *cmd_flags(cmd))
            return cmd, status

    monkeypatch.setattr(ctrl_mod, "Controller", OneBitOff)
    report = replay_recording(rec)
    assert not report.bit_exact and report.crc_mismatches == 1
    assert report.max_position_diff == 0.0 and report.max_velocity_diff == 0.0  # not seen there


def cmd_flags(cmd) -> tuple[bool, bool]:
    return cmd.enabled, cmd.stop_latched


V3_RECORDING = Path(__file__).parent / "data" / "session-v3.mcap"
"""Recorded by the code before format 4 (format 3: every tick's command, the measured state as
doubles): the loop of `record_session` closing on the drive model at 500 Hz for 240 ticks, a
target submitted at tick 170, the default `status_every`."""


def test_a_version_3_recording_reads_and_replays_bit_exact():
    rec = read_recording(V3_RECORDING)
    assert rec.session["format_version"] == 3 and not rec.truncated
    assert [t.tick for t in rec.ticks] == list(range(1, 241))
    assert all(t.command is not None and t.commands_crc32 is None for t in rec.ticks)
    assert any(t.status is None for t in rec.ticks)  # format 3 skips statuses too
    moving = [t for t in rec.ticks if any(t.command["velocity"])]
    assert len(moving) > 40, "the fixture moves the arm (else bit-exact replay proves little)"
    report = replay_recording(rec)
    assert report.bit_exact and report.ticks == 240 and report.code_mismatches == 0
    assert report.commands_compared == 240 and report.crc_checked == 0


def _tick_messages_by_chunk(path: Path) -> list[list[bytes]]:
    """The `/cram/tick` message bytes of each chunk of `path`, in file order."""
    from mcap.records import Channel, Chunk, Message
    from mcap.stream_reader import StreamReader, breakup_chunk

    out, tick_channels = [], set()
    with open(path, "rb") as f:
        for record in StreamReader(f, emit_chunks=True).records:
            if not isinstance(record, Chunk):
                continue
            msgs = []
            for r in breakup_chunk(record):
                if isinstance(r, Channel) and r.topic == rec_mod.TOPICS["tick"]:
                    tick_channels.add(r.id)
                elif isinstance(r, Message) and r.channel_id in tick_channels:
                    msgs.append(r.data)
            if msgs:
                out.append(msgs)
    return out


def _same(a: dict, b: dict) -> bool:
    """Equal with every float's bits (json.dumps tells -0.0 from 0.0 and keeps 17 digits)."""
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


def test_every_chunk_decodes_on_its_own_and_a_lost_tick_never_decodes_wrong(tmp_path):
    """The first tick of each chunk is a key tick: a fresh decoder reads each chunk into the
    ticks the whole file reads; with a tick message lost, the ticks after it in its chunk
    raise instead of decoding into other values."""
    from cram_teleop.adapters import recording_channels, recording_proto

    path = tmp_path / "s.mcap"
    record_session(path, 1200, flush_interval_s=0.02)  # chunks closed at the flushes
    by_tick = {t.tick: t for t in read_recording(path).ticks}
    chunks = _tick_messages_by_chunk(path)
    assert len(chunks) >= 5
    schema = recording_channels.tick_schema()
    for msgs in chunks:
        decode = recording_channels.TickDecoder(schema)
        for data in msgs:
            d = decode(data)
            t = by_tick[d["tick"]]
            assert _same(d["inputs"], t.inputs) and d["now"] == t.now
    msgs = max(chunks, key=len)
    predicted = [recording_proto.decode(schema, m)["now"] is None for m in msgs]
    lost = next(i for i in range(1, len(msgs) - 1) if predicted[i + 1])
    decode = recording_channels.TickDecoder(schema)
    for data in msgs[:lost]:
        decode(data)
    with pytest.raises(recording_proto.ProtoError):
        decode(msgs[lost + 1])  # predicted from the lost one
    for data in msgs[lost + 2 :]:
        try:
            d = decode(data)
        except recording_proto.ProtoError:  # until the next key tick
            continue
        assert _same(d["inputs"], by_tick[d["tick"]].inputs)  # never another value
