"""What Foxglove's 3D panel needs in a recording: the URDF attached as ``cram.urdf`` and the
link transforms (``foxglove.FrameTransforms``): the constant ones on ``/tf_static`` once per
file, the moving ones on ``/tf``; composed, they give Pinocchio's FK."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
import pinocchio as pin
import pytest
from mcap.reader import make_reader
from tests.adapters.test_recorder import ROBOT, TARGET_TICK, _protobuf_class, record_session

from cram_teleop.adapters import recording_proto as proto
from cram_teleop.adapters.recorder import iter_messages, read_recording
from cram_teleop.adapters.recording_foxglove import (
    TF_RESOLUTION,
    FrameTransformsEncoder,
    frame_transforms_schema,
)
from cram_teleop.control.controller import Event, EventKind
from cram_teleop.core import description

URDF = description.default_urdf_path()
# every value is a product of at most ~30 rigid transforms of entries <= ~1 m (on both
# sides: Pinocchio's FK and the composition of the recorded edges): rounding stays within
# ~1e-14, far inside this bound
TOL = 1e-12
RATE_HZ = 500.0  # the sessions' rate (ControllerConfig.from_robot's default)


def _messages(path, topic):
    """[(sequence, log time, decoded FrameTransforms)] of `topic`, decoded by google.protobuf
    with the file's own descriptor set (what Foxglove does)."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        (channel,) = [c for c in summary.channels.values() if c.topic == topic]
        schema = summary.schemas[channel.schema_id]
        assert (schema.name, schema.encoding) == ("foxglove.FrameTransforms", "protobuf")
        cls = _protobuf_class(schema)
        messages = reader.iter_messages(topics=[topic])
        return [(m.sequence, m.log_time, cls.FromString(m.data)) for _, _, m in messages]


def _tf_messages(path):
    return _messages(path, "/tf")


def _urdf_joints():
    """(fixed, movable): the URDF's (parent, child) link pairs, read from the XML."""
    fixed, movable = set(), set()
    for j in ET.parse(URDF).getroot().iter("joint"):
        edge = (j.find("parent").get("link"), j.find("child").get("link"))
        (fixed if j.get("type") == "fixed" else movable).add(edge)
    return fixed, movable


def _edges(msg, log_ns):
    """{(parent, child): 4x4 T_parent_child} of a message, its stamps checked."""
    out = {}
    for t in msg.transforms:
        assert t.timestamp.seconds * 10**9 + t.timestamp.nanos == log_ns
        T = np.eye(4)
        T[:3, :3] = pin.Quaternion(t.rotation.w, t.rotation.x, t.rotation.y, t.rotation.z).matrix()
        T[:3, 3] = (t.translation.x, t.translation.y, t.translation.z)
        assert (t.parent_frame_id, t.child_frame_id) not in out
        out[t.parent_frame_id, t.child_frame_id] = T
    return out


def _wxyz(R):
    q = pin.Quaternion(R)
    v = np.array([q.w, q.x, q.y, q.z])
    return -v if v[0] < 0 else v


def _poses_in_root(edges, root):
    """{frame: T_root_frame} by composing the parent -> child transforms from the root."""
    parent_of = {c: (p, T) for (p, c), T in edges.items()}
    assert len(parent_of) == len(edges)  # a tree: one parent per frame
    poses = {root: np.eye(4)}

    def pose(frame):
        if frame not in poses:
            p, T = parent_of[frame]
            poses[frame] = pose(p) @ T
        return poses[frame]

    for frame in parent_of:
        pose(frame)
    return poses


def test_every_file_has_the_urdf_attached(tmp_path):
    recorder = record_session(
        tmp_path / "session-20260101-000000.mcap", 900, max_file_bytes=60_000, chunk_bytes=8192
    )
    assert len(recorder.paths) >= 2
    for path in recorder.paths:
        with open(path, "rb") as f:
            attachments = list(make_reader(f).iter_attachments())
        assert [(a.name, a.media_type) for a in attachments] == [("cram.urdf", "application/xml")]
        assert attachments[0].data == URDF.read_bytes()


def test_tf_static_and_tf_compose_to_pinocchio_fk_at_the_commanded_q(tmp_path):
    """Every link's pose in the root, composed along the URDF's joints from the file's
    ``/tf_static`` and one ``/tf`` message, is Pinocchio's FK at that tick's commanded q;
    ``ee`` is the end-effector frame's, ``target`` the tick's target."""
    path = tmp_path / "s.mcap"
    record_session(path, 240)
    rec = read_recording(path)
    # format 4 writes the command on the status ticks, which /tf is written on
    q_by_tick = {t.tick: np.array(t.command["position"]) for t in rec.ticks if t.command}
    target = rec.ticks[TARGET_TICK - 1].inputs["target"]
    fixed, movable = _urdf_joints()
    (root,) = {p for p, _ in fixed | movable} - {c for _, c in fixed | movable}
    ((_, static_ns, static_msg),) = _messages(path, "/tf_static")
    static = _edges(static_msg, static_ns)
    ee_link = {p for p, c in static if c == "ee"}
    assert set(static) == fixed | {(*ee_link, "ee")}  # the constant edges, and only those
    model = ROBOT.model
    data = model.createData()
    links = [f.name for f in model.frames if f.type == pin.FrameType.BODY]
    seen_target = False
    tf = _tf_messages(path)
    assert tf
    for tick, log_ns, msg in tf:
        dynamic = _edges(msg, log_ns)
        assert set(dynamic) - movable <= {(root, "target")}
        assert movable <= set(dynamic)
        poses = _poses_in_root({**static, **dynamic}, root)
        pin.framesForwardKinematics(model, data, q_by_tick[tick])
        T_world_root = data.oMf[model.getFrameId(root)]
        for frame in [*links, "ee"]:
            name = ROBOT.ee_frame if frame == "ee" else frame
            T = T_world_root.inverse() * data.oMf[model.getFrameId(name)]
            assert np.abs(poses[frame][:3, 3] - T.translation).max() <= TOL, frame
            assert np.abs(_wxyz(poses[frame][:3, :3]) - _wxyz(T.rotation)).max() <= TOL, frame
        if "target" in poses:
            seen_target = True
            assert np.abs(poses["target"][:3, 3] - target["position"]).max() <= TOL
            w_target = np.asarray(target["wxyz"]) * np.sign(target["wxyz"][0])
            assert np.abs(_wxyz(poses["target"][:3, :3]) - w_target).max() <= TOL
    assert seen_target


def test_tf_static_is_written_once_at_the_start_of_every_file(tmp_path):
    recorder = record_session(
        tmp_path / "session-20260101-000000.mcap", 900, max_file_bytes=60_000, chunk_bytes=8192
    )
    assert len(recorder.paths) >= 2
    fixed, _ = _urdf_joints()
    for path in recorder.paths:
        static = _messages(path, "/tf_static")
        assert len(static) == 1
        with open(path, "rb") as f:
            first_ns = min(m.log_time for _, _, m in make_reader(f).iter_messages())
        _, log_ns, msg = static[0]
        assert log_ns == first_ns
        assert fixed <= set(_edges(msg, log_ns))


@pytest.mark.parametrize("status_every", [10, 3, 1])
def test_tf_holds_the_commanded_pose_at_every_status_tick_and_is_kept_alive(tmp_path, status_every):
    """A transform holds until the next one: at every tick ``/tf`` can be written on (a
    multiple of `status_every`), the newest ``/tf`` so far is of that tick's target and of a q
    within `TF_RESOLUTION` of its commanded q; at rest (stopped) one is still written at least
    every second (500 ticks), and fewer than one per `status_every` ticks."""
    path = tmp_path / "s.mcap"
    ticks = 1300  # at rest (disabled) to ~151, moving from TARGET_TICK, stopped from 600
    stop = Event(EventKind.STOP, reason="test", source="test")
    record_session(path, ticks, status_every=status_every, events_at={600: [stop]})
    rec = read_recording(path)
    by_tick = {t.tick: t for t in rec.ticks}
    written = [tick for tick, _, _ in _tf_messages(path)]
    assert all(k % status_every == 0 for k in written)
    assert written[0] == status_every
    assert np.diff(written).max() <= RATE_HZ  # a reader starting anywhere has a pose in 1 s
    latest, target = None, None
    for k in range(1, ticks + 1):
        cmd = by_tick[k].command  # format 4: on the status ticks, every status_every-th
        q = None if cmd is None else np.array(cmd["position"])
        if by_tick[k].inputs["target"] is not None:
            target = by_tick[k].inputs["target"]
        if k in written:
            latest = (q, target)
        if k % status_every == 0:
            assert np.abs(latest[0] - q).max() <= TF_RESOLUTION and latest[1] == target, k
    moving = [k for k in written if TARGET_TICK <= k <= 600]
    assert len(moving) >= (600 - TARGET_TICK) // status_every - 1  # the arm moves to 600
    stopped = [k for k in written if k > 600 + status_every]
    assert 1 <= len(stopped) <= 2  # 700 ticks at rest: one or two keep-alives, no more


def test_a_json_recording_has_no_tf_and_readers_see_tf_decoded(tmp_path):
    record_session(tmp_path / "j.mcap", 20, encoding="json")
    with open(tmp_path / "j.mcap", "rb") as f:
        topics = {c.topic for c in make_reader(f).get_summary().channels.values()}
    assert not topics & {"/tf", "/tf_static"}
    record_session(tmp_path / "p.mcap", 20)
    messages = list(iter_messages(tmp_path / "p.mcap"))
    fixed, movable = _urdf_joints()
    tf = [m for topic, _, m in messages if topic == "/tf"]
    # 20 ticks at rest (the arm enables at ~151): the file's first /tf only
    assert len(tf) == 1 and len(tf[0]["transforms"]) == len(movable)
    (static,) = [m for topic, _, m in messages if topic == "/tf_static"]
    assert len(static["transforms"]) == len(fixed) + 1  # and ee


@pytest.mark.parametrize("stamp_ns", [0, 7, 10**9, 1_700_000_000_123_456_789, 2**63 - 1])
@pytest.mark.parametrize("split_last", [False, True])
def test_frame_transforms_are_the_generic_encoding_of_their_fields(stamp_ns, split_last):
    """`FrameTransformsEncoder`'s template bytes equal `recording_proto.encode` of the message
    as a dict (an independent encoder of the same schema), every double's bits included
    (NaN, -0.0), with the last edge given on its own or with the others; proto3: a zero
    second or nanosecond count is absent."""
    rng = np.random.default_rng(stamp_ns % 1000)
    edges = [("base", "a"), ("a", "bb"), ("bb", "c" * 130)]  # a name past one varint byte
    constant = [("base", "fixed")]
    cp, cq = rng.normal(size=(1, 3)), rng.normal(size=(1, 4))
    encoder = FrameTransformsEncoder(edges, constant, cp, cq)
    p, wxyz = rng.normal(size=(3, 3)), rng.normal(size=(3, 4))
    p[0, 1], wxyz[1, 0], wxyz[2, 3] = np.nan, -0.0, np.inf
    if split_last:
        data = encoder.encode(stamp_ns, p[:2], wxyz[:2], p[2], wxyz[2])
    else:
        data = encoder.encode(stamp_ns, p, wxyz)
    sec, nsec = divmod(stamp_ns, 10**9)
    stamp = {"seconds": sec or None, "nanos": nsec or None}

    def transform(names, t, q):
        return {
            "timestamp": stamp,
            "parent_frame_id": names[0],
            "child_frame_id": names[1],
            "translation": dict(zip("xyz", map(float, t), strict=True)),
            "rotation": dict(zip("wxyz", map(float, q), strict=True)),
        }

    want = {
        "transforms": [transform(e, t, q) for e, t, q in zip(edges, p, wxyz, strict=True)]
        + [transform(constant[0], cp[0], cq[0])]
    }
    assert data == proto.encode(frame_transforms_schema(), want)
