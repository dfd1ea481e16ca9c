"""The recording's protobuf encoding (format 3): exact round trips of every float, the bytes
decoded by google.protobuf from the descriptor set the file carries (what Foxglove uses), and
statuses that read back as `Status.to_json`."""

from __future__ import annotations

import json
import math
import struct

import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from hypothesis import given, settings
from hypothesis import strategies as st

from cram_teleop.adapters import recording_channels as channels
from cram_teleop.adapters import recording_proto as proto
from cram_teleop.adapters.recording_format import json_default, tick_inputs_to_json
from cram_teleop.control.config import ControllerConfig
from cram_teleop.control.controller import Controller
from cram_teleop.control.messages import Command, Event, EventKind, MeasuredState, TickInputs
from cram_teleop.core.inputs import JointJog, PoseTarget, TwistJog
from cram_teleop.core.robot import load_robot

N = 12
# every float64 bit pattern but NaN (NaN != NaN; its bits are checked on their own below)
any_float = st.floats(allow_nan=False, allow_infinity=True, width=64)
vector = st.lists(any_float, min_size=N, max_size=N)
int64 = st.integers(-(2**63), 2**63 - 1)


def protobuf_class(schema: proto.Schema):
    pool = descriptor_pool.DescriptorPool()
    for fd in descriptor_pb2.FileDescriptorSet.FromString(proto.descriptor_set(schema)).file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.full_name))


TICK = protobuf_class(channels.tick_schema())


def bits(values) -> bytes:
    return np.asarray(values, dtype="<f8").tobytes()


@settings(max_examples=80, deadline=None)
@given(
    tick=int64,
    now=any_float,
    pos=vector,
    vel=vector,
    flags=st.tuples(st.booleans(), st.booleans()),
    measured=st.none() | st.tuples(vector, int64, any_float, int64),
    alive=st.sampled_from([None, True, False]),
    rare=st.booleans(),
)
def test_a_tick_round_trips_bit_for_bit(tick, now, pos, vel, flags, measured, alive, rare):
    """Every float comes back with the same bits, through our decoder and through
    google.protobuf's, and the decoded inputs are `tick_inputs_to_json` of the inputs."""
    cmd = Command(np.array(pos), np.array(vel), *flags)
    m = None if measured is None else MeasuredState(np.array(measured[0]), *measured[1:])
    target = twist = jog = None
    events: list[Event] = []
    if rare:
        target = (PoseTarget(np.array(pos[:3]), np.array(vel[:4])), now, "gizmo")
        twist = (TwistJog(np.array(pos[3:6]), np.array(vel[3:6]), "tool", 0.25), now, "pad")
        jog = (JointJog(np.array(vel), 0.5), now, "keys")
        events = [
            Event(EventKind.STOP, source="api"),
            Event(EventKind.CONFIG, config={"ik": {"W": np.eye(3)}, "x": 0.1}, source="api"),
            Event(EventKind.REJECTED, reason="bad NaN input ✓"),
        ]
    inputs = TickInputs(target, twist, jog, m, alive, events)
    data = channels.TickEncoder(N, json_default).encode(tick, now, cmd, inputs)

    back = channels.tick_from_proto(proto.decode(channels.tick_schema(), data))
    assert back["tick"] == tick and bits([back["now"]]) == bits([now])
    assert bits(back["command"]["position"]) == bits(pos)
    assert bits(back["command"]["velocity"]) == bits(vel)
    want = json.loads(json.dumps(tick_inputs_to_json(inputs), default=json_default))
    got = back["inputs"]
    for key in ("target", "twist", "joint_jog", "measured"):
        if want[key] is None:
            assert got[key] is None
            continue
        for k, v in want[key].items():
            if isinstance(v, list):
                assert bits(got[key][k]) == bits(v), (key, k)
            elif isinstance(v, float):
                assert bits([got[key][k]]) == bits([v]), (key, k)
            else:
                assert got[key][k] == v, (key, k)
    assert got["drive_alive"] is alive and got["events"] == want["events"]

    pb = TICK.FromString(data)  # what Foxglove decodes with the file's descriptor set
    assert pb.tick == tick and bits(pb.command.position) == bits(pos)
    assert (pb.command.enabled, pb.command.stop_latched) == flags
    assert pb.HasField("measured") == (m is not None)
    if m is not None:
        assert bits(pb.measured.position) == bits(measured[0]) and pb.measured.seq == m.seq
    assert pb.HasField("drive_alive") == (alive is not None)
    if rare:
        assert pb.target.source == "gizmo" and bits(pb.target.wxyz) == bits(vel[:4])
        assert [e.kind for e in pb.events] == ["stop", "config", "rejected"]


def test_nan_payloads_and_negative_zero_keep_their_bits():
    odd = struct.unpack("<d", struct.pack("<Q", 0x7FF8_0000_DEAD_BEEF))[0]  # a NaN payload
    pos = np.array([odd, -0.0, math.inf, -math.inf, 5e-324, *range(7)], dtype=float)
    cmd = Command(pos, -pos, True, True)
    data = channels.TickEncoder(N).encode(1, -0.0, cmd, TickInputs())
    back = channels.tick_from_proto(proto.decode(channels.tick_schema(), data))
    assert bits(back["command"]["position"]) == pos.tobytes()
    assert bits(back["command"]["velocity"]) == (-pos).tobytes()
    assert bits([back["now"]]) == bits([-0.0])


def test_a_wrong_joint_count_is_refused_with_the_counts():
    cmd = Command(np.zeros(3), np.zeros(3), True, False)
    with pytest.raises(proto.ProtoError, match="expected 12"):
        channels.TickEncoder(N).encode(1, 0.0, cmd, TickInputs())


def test_cut_bytes_raise_a_proto_error():
    data = channels.TickEncoder(N).encode(
        1, 0.0, Command(np.ones(N), np.ones(N), True, False), TickInputs()
    )
    with pytest.raises(proto.ProtoError):
        proto.decode(channels.tick_schema(), data[:-5])


def test_the_descriptor_set_reads_back_as_the_same_schema():
    for schema in (channels.tick_schema(), channels.status_schema()):
        again = proto.schema_from_descriptor_set(proto.descriptor_set(schema), schema.full_name)
        assert again.root == schema.root and set(again.enums) == set(schema.enums)
        for name, m in schema.messages.items():
            got = again.messages[name]
            assert [(f.name, f.number, f.type, f.repeated) for f in got.fields] == [
                (f.name, f.number, f.type, f.repeated) for f in m.fields
            ]
        for name, e in schema.enums.items():
            assert again.enums[name].values == e.values


def statuses():
    robot = load_robot()
    config = ControllerConfig.from_robot(robot)
    q0 = np.array([0.65, 0.51, -0.54, -0.3, 0.67, -0.84, 0.74, -0.89, 0.01, -0.54, -0.3, 0.34])
    ctrl = Controller(robot, config, q0)
    T = robot.fk(q0)
    target = (PoseTarget(T[:3, 3] + 0.02, np.array([1.0, 0.0, 0.0, 0.0])), 0.0, "t")
    out = [ctrl.tick(0.002, TickInputs())[1]]  # no drive yet: q_measured null
    for k in range(2, 400):
        inputs = TickInputs(measured=MeasuredState(ctrl.q.copy(), k, k * config.dt))
        if k == 200:
            inputs.target = target
        out.append(ctrl.tick(k * config.dt, inputs, detail=True)[1])
    return out


def test_statuses_read_back_as_their_json_form():
    """Through our decoder: `Status.to_json`, nulls included; through google.protobuf: the
    enum names and the plotted numbers."""
    schema = channels.status_schema()
    encode = proto.compile_encoder(schema)
    cls = protobuf_class(schema)
    seen = set()
    for status in statuses():
        want = status.to_json()
        data = encode(want)
        assert channels.status_from_proto(proto.decode(schema, data)) == want
        pb = cls.FromString(data)
        code = cls.DESCRIPTOR.fields_by_name["code"].enum_type.values_by_number[pb.code]
        assert code.name == "STATUS_CODE_" + want["code"]
        assert pb.HasField("lambda") == (want["lambda"] is not None)
        seen.add((want["q_measured"] is None, want["target"] is None))
    assert (True, True) in seen and (False, False) in seen  # nulls and values both covered
