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

    back = channels.TickDecoder(channels.tick_schema())(data)  # a key tick: decodes alone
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
        proto.decode(channels.tick_schema(), data[: len(data) // 2])  # within the command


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


# --- format 4: predicted ticks ---------------------------------------------------------------

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)  # -0.0, subnormals, ...
finite_vector = st.lists(finite, min_size=N, max_size=N)
step = st.fixed_dictionaries(
    {
        "now": finite,
        "measured": st.none() | st.tuples(finite_vector, finite),  # (position, received_at)
        "command": st.booleans(),  # written in full
        "reset": st.booleans(),  # a new chunk: a key tick
        "gap": st.integers(0, 2),  # ticks the recorder dropped before this one
        "flags": st.tuples(st.booleans(), st.booleans()),
        "vectors": st.tuples(finite_vector, finite_vector),  # command position, velocity
    }
)


def _signed64(v: int) -> int:
    v %= 1 << 64
    return v - (1 << 64) if v >= 1 << 63 else v


def _ieee(x: float) -> int:
    return struct.unpack("<q", struct.pack("<d", x))[0]


def _check_sequence(steps: list[dict]) -> None:
    """Encode `steps` with one `TickEncoder`, decode them with one `TickDecoder` and with
    google.protobuf: every double comes back with its bits, and the predicted fields are
    those of the documented predictor, computed here on Python integers."""
    import binascii

    enc = channels.TickEncoder(N)
    dec = channels.TickDecoder(channels.tick_schema())
    tick = 0
    now_hist: list[int] = []  # IEEE bits since the last key tick (the model of the format)
    m_hist: list[np.ndarray] = []
    pending = b""  # the command bytes since the last command written
    for s in steps:
        tick += 1 + s["gap"]
        if s["reset"]:
            enc.reset()
        if s["reset"] or s["gap"]:  # a key tick next
            now_hist, m_hist = [], []
        pos, vel = (np.array(v) for v in s["vectors"])
        cmd = Command(pos, vel, *s["flags"])
        m = None
        if s["measured"] is not None:
            m = MeasuredState(np.array(s["measured"][0]), tick, s["measured"][1], 7)
        data = enc.encode(tick, s["now"], cmd, TickInputs(measured=m), s["command"])
        back = dec(data)
        pb = TICK.FromString(data)  # what Foxglove decodes
        assert back["tick"] == pb.tick == tick
        assert bits([back["now"]]) == bits([s["now"]])
        b = _ieee(s["now"])
        if not now_hist:
            assert pb.HasField("now") and not pb.HasField("now_delta")
        else:
            pred = now_hist[-1] if len(now_hist) == 1 else 2 * now_hist[-1] - now_hist[-2]
            assert not pb.HasField("now") and pb.now_delta == _signed64(b - pred)
        now_hist.append(b)
        pending += bits(pos) + bits(vel) + bytes(s["flags"])
        if s["command"]:
            assert bits(back["command"]["position"]) == bits(pos)
            assert bits(back["command"]["velocity"]) == bits(vel)
            assert (back["command"]["enabled"], back["command"]["stop_latched"]) == s["flags"]
            assert back["commands_crc32"] == pb.commands_crc32 == binascii.crc32(pending)
            pending = b""
        else:
            assert back["command"] is None and not pb.HasField("command")
        got = back["inputs"]["measured"]
        if m is None:
            assert got is None and not pb.HasField("measured")
            continue
        assert bits(got["position"]) == bits(s["measured"][0])
        assert bits([got["received_at"]]) == bits([s["measured"][1]])
        assert pb.measured.received_at_delta == _signed64(_ieee(s["measured"][1]) - b)
        mb = [_ieee(x) for x in s["measured"][0]]
        if not m_hist:
            assert bits(pb.measured.position) == bits(s["measured"][0])
            assert not pb.measured.position_delta
        else:
            p1, p2 = m_hist[-1], m_hist[-2] if len(m_hist) > 1 else m_hist[-1]
            want = [_signed64(x - (2 * y - z)) for x, y, z in zip(mb, p1, p2, strict=True)]
            assert list(pb.measured.position_delta) == want and not pb.measured.position
        m_hist.append(mb)


@settings(max_examples=150, deadline=None)
@given(st.lists(step, min_size=1, max_size=25))
def test_predicted_ticks_round_trip_bit_for_bit(steps):
    """Any finite doubles (-0.0, subnormals, the largest, sign changes between ticks), key
    ticks and dropped ticks anywhere, commands written or not."""
    _check_sequence(steps)


def test_a_smooth_drive_state_and_odd_bit_patterns_round_trip_bit_for_bit():
    """A smooth trajectory through 0 (the predictor's usual case, with sign changes) and
    the bit patterns no drive sends (NaN payloads, infinities) round trip too: the
    prediction is integer arithmetic on the bits."""
    rng = np.random.default_rng(15)
    t = np.arange(300) * 0.002
    q = 0.4 * np.sin(2 * np.pi * 0.5 * t[:, None] + rng.uniform(0, 6, N))
    q[::37] += rng.normal(0, 1e-3, (len(t[::37]), N))  # jumps
    odd = struct.unpack("<d", struct.pack("<Q", 0x7FF8_0000_DEAD_BEEF))[0]
    q[150] = [odd, math.inf, -math.inf, -0.0, 5e-324, -5e-324, 1.7e308, *q[150, 7:]]
    steps = [
        {
            "now": 1e5 + float(tk) + rng.normal(0, 1e-5),
            "measured": (list(qk), 1e5 + float(tk) - 1e-4),
            "command": k % 10 == 0,
            "reset": k % 125 == 0,
            "gap": 0,
            "flags": (True, False),
            "vectors": (list(qk), list(-qk)),
        }
        for k, (tk, qk) in enumerate(zip(t, q, strict=True))
    ]
    _check_sequence(steps)


def _as_ticks(steps: list[dict]) -> list[tuple]:
    out, tick = [], 0
    for s in steps:
        tick += 1 + s["gap"]
        m = None
        if s["measured"] is not None:
            m = MeasuredState(np.array(s["measured"][0]), tick, s["measured"][1], 7)
        cmd = Command(*(np.array(v) for v in s["vectors"]), *s["flags"])
        out.append((tick, s["now"], cmd, TickInputs(measured=m), s["command"]))
    return out


def _same_as_tick_by_tick(ticks: list[tuple], cuts: list[int]) -> None:
    one, batched = channels.TickEncoder(N), channels.TickEncoder(N)
    want = [one.encode(*t) for t in ticks]
    got: list[bytes] = []
    for a, b in zip([0, *cuts], [*cuts, len(ticks)], strict=True):
        got += batched.encode_batch(ticks[a:b])
    assert got == want
    assert batched.crc == one.crc  # and the state goes on alike
    nxt = (ticks[-1][0] + 1, 1.0, ticks[-1][2], ticks[-1][3], True)
    assert batched.encode(*nxt) == one.encode(*nxt)


@settings(max_examples=100, deadline=None)
@given(st.lists(step, min_size=1, max_size=25), st.lists(st.integers(0, 25), max_size=4))
def test_a_batch_encodes_as_tick_by_tick(steps, cuts):
    """`encode_batch` (what the recorder calls at each flush) gives the bytes of `encode`
    tick by tick, for any batches of any ticks, and leaves the encoder in the same state."""
    ticks = _as_ticks(steps)
    _same_as_tick_by_tick(ticks, sorted({min(c, len(ticks)) for c in cuts}))


def test_a_batch_of_the_loop_s_ticks_encodes_as_tick_by_tick():
    """The batch's own path (consecutive ticks, each with a drive state), across keys and
    sign changes, with the commands written on some ticks."""
    rng = np.random.default_rng(4)
    q = np.cumsum(rng.normal(0, 1e-3, (400, N)), axis=0) - 0.01  # crosses 0
    steps = [
        {
            "now": 100.0 + 0.002 * k + rng.normal(0, 1e-6),
            "measured": (list(q[k]), 100.0 + 0.002 * k - 3e-4),
            "command": k % 10 == 3,
            "reset": False,
            "gap": 0,
            "flags": (bool(k % 7), k % 50 == 0),
            "vectors": (list(q[k] * 2), list(-q[k])),
        }
        for k in range(400)
    ]
    _same_as_tick_by_tick(_as_ticks(steps), [1, 2, 125, 250, 251, 399])
