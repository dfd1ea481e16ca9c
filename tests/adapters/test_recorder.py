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
from cram_teleop.control.controller import Controller, Event, EventKind, MeasuredState, TickInputs
from cram_teleop.control.loop import ControlLoop
from cram_teleop.core.drive_model import DriveModel
from cram_teleop.core.inputs import JointJog, PoseTarget, TwistJog, parse_pose
from cram_teleop.core.robot import load_robot
from cram_teleop.core.transforms import matrix_to_wxyz

ROBOT = load_robot()
HOME = np.array([0.65, 0.51, -0.54, -0.3, 0.67, -0.84, 0.74, -0.89, 0.01, -0.54, -0.3, 0.34])
SRC = Path(__file__).resolve().parents[2] / "server"
TARGET_TICK = 180  # the controller enables after 0.3 s of steady drive state (tick ~151)


def _strict_json(data: bytes):
    def no_constants(name):
        raise ValueError(f"non-standard JSON constant {name}")

    return json.loads(data, parse_constant=no_constants)


class _Sink:
    def publish_command(self, position, velocity, flags) -> None:
        pass


def record_session(path: Path, ticks: int, *, events_at: dict | None = None, **rec_kw):
    """A loop with a simulated clock closing on the drive model, recorded to `path`."""
    config = ControllerConfig.from_robot(ROBOT)
    ctrl = Controller(ROBOT, config, HOME)
    clock = {"t": 0.0}
    loop = ControlLoop(ctrl, _Sink(), clock=lambda: clock["t"])
    recorder = SessionRecorder(
        path,
        ctrl,
        robot_info(ROBOT, None, None),
        source="test",
        clock=lambda: clock["t"],
        block_when_full=True,
        **rec_kw,
    ).start()
    loop.add_tick_hook(recorder.on_tick)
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
        cmd, _ = loop.step_once()
        s = drive.step(config.dt, cmd.position, enabled=cmd.enabled, stop=cmd.stop_latched)
        loop.submit_measured(s.position, k)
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


def test_every_message_is_strict_json_with_a_json_schema(tmp_path):
    from mcap.reader import make_reader

    path = tmp_path / "s.mcap"
    record_session(path, 30)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.topic for c in summary.channels.values()}
        assert topics == set(rec_mod.TOPICS.values())
        for schema in summary.schemas.values():
            assert schema.encoding == "jsonschema"
            assert _strict_json(schema.data)["type"] == "object"
        for channel in summary.channels.values():
            assert channel.message_encoding == "json"
        counts: dict[str, int] = {}
        for _, channel, message in reader.iter_messages():
            _strict_json(message.data)
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    topics = rec_mod.TOPICS
    assert counts[topics["tick"]] == 30 and counts[topics["status"]] == 30
    assert counts[topics["session"]] == 1 and counts[topics["config"]] == 1
    assert counts[topics["recorder"]] >= 1  # periodic writer statistics, then the final ones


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


def test_on_tick_never_blocks_and_counts_what_it_drops(tmp_path, monkeypatch):
    """A writer stuck on a slow disk: the loop's hook still returns at once, and the ticks it
    cannot queue are counted and reported in the file."""
    config = ControllerConfig.from_robot(ROBOT)
    ctrl = Controller(ROBOT, config, HOME)
    path = tmp_path / "slow.mcap"
    recorder = SessionRecorder(path, ctrl, robot_info(ROBOT, None, None), queue_ticks=8)
    real_write = recorder._write_item

    def slow_write(item):
        time.sleep(0.02)
        real_write(item)

    monkeypatch.setattr(recorder, "_write_item", slow_write)
    recorder.start()
    worst = 0.0
    for k in range(1, 201):
        cmd, status = ctrl.tick(
            k * config.dt, TickInputs(measured=MeasuredState(HOME, k, k * config.dt))
        )
        t0 = time.perf_counter()
        recorder.on_tick(cmd, status, TickInputs())
        worst = max(worst, time.perf_counter() - t0)
    recorder.close()
    assert worst < 0.005  # the 20 ms writes never reach the loop
    assert recorder.dropped_ticks > 150
    assert recorder.written_ticks + recorder.dropped_ticks == 200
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
