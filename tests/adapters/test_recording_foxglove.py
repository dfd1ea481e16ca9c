"""What Foxglove's 3D panel needs in a recording: the URDF attached as ``cram.urdf`` and the
link transforms on ``/tf`` (``foxglove.FrameTransforms``), checked against Pinocchio's FK."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
import pinocchio as pin
import pytest
from mcap.reader import make_reader
from tests.adapters.test_recorder import ROBOT, TARGET_TICK, _protobuf_class, record_session

from cram_teleop.adapters.recorder import iter_messages, read_recording
from cram_teleop.core import description

URDF = description.default_urdf_path()
# every value is a product of at most ~30 rigid transforms of entries <= ~1 m: rounding
# stays within ~1e-14, far inside this bound
TOL = 1e-12


def _tf_messages(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        (channel,) = [c for c in summary.channels.values() if c.topic == "/tf"]
        schema = summary.schemas[channel.schema_id]
        assert (schema.name, schema.encoding) == ("foxglove.FrameTransforms", "protobuf")
        cls = _protobuf_class(schema)
        messages = reader.iter_messages(topics=["/tf"])
        return [(m.sequence, m.log_time, cls.FromString(m.data)) for _, _, m in messages]


def _wxyz(R):
    q = pin.Quaternion(R)
    v = np.array([q.w, q.x, q.y, q.z])
    return -v if v[0] < 0 else v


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


def test_tf_transforms_match_pinocchio_fk_at_the_commanded_q(tmp_path):
    path = tmp_path / "s.mcap"
    record_session(path, 240)
    rec = read_recording(path)
    q_by_tick = {t.tick: np.array(t.command["position"]) for t in rec.ticks}
    target = rec.ticks[TARGET_TICK - 1].inputs["target"]
    joints = {
        (j.find("parent").get("link"), j.find("child").get("link"))
        for j in ET.parse(URDF).getroot().iter("joint")
    }
    model = ROBOT.model
    data = model.createData()
    (root,) = {p for p, _ in joints} - {c for _, c in joints}  # the URDF's root link
    seen_target = False
    for tick, log_ns, msg in _tf_messages(path):
        pin.framesForwardKinematics(model, data, q_by_tick[tick])
        edges = {(t.parent_frame_id, t.child_frame_id) for t in msg.transforms}
        assert len(edges) == len(msg.transforms)
        for t in msg.transforms:
            assert t.timestamp.seconds * 10**9 + t.timestamp.nanos == log_ns
            p = np.array([t.translation.x, t.translation.y, t.translation.z])
            w = np.array([t.rotation.w, t.rotation.x, t.rotation.y, t.rotation.z])
            w = -w if w[0] < 0 else w
            if t.child_frame_id == "target":
                seen_target = True
                assert np.abs(p - target["position"]).max() <= TOL
                w_target = np.asarray(target["wxyz"]) * np.sign(target["wxyz"][0])
                assert np.abs(w - w_target).max() <= TOL
                continue
            child = ROBOT.ee_frame if t.child_frame_id == "ee" else t.child_frame_id
            T = (
                data.oMf[model.getFrameId(t.parent_frame_id)].inverse()
                * data.oMf[model.getFrameId(child)]
            )
            assert np.abs(p - T.translation).max() <= TOL, t
            assert np.abs(w - _wxyz(T.rotation)).max() <= TOL, t
        assert joints <= edges
        assert edges - joints <= {(ROBOT.ee_frame, "ee"), (root, "target")}
    assert seen_target


@pytest.mark.parametrize("status_every", [10, 3, 1])
def test_tf_is_written_every_status_every_ticks(tmp_path, status_every):
    path = tmp_path / "s.mcap"
    ticks = 95
    record_session(path, ticks, status_every=status_every)
    msgs = _tf_messages(path)
    assert [s for s, _, _ in msgs] == [k for k in range(1, ticks + 1) if k % status_every == 0]


def test_a_json_recording_has_no_tf_and_readers_see_tf_decoded(tmp_path):
    record_session(tmp_path / "j.mcap", 20, encoding="json")
    with open(tmp_path / "j.mcap", "rb") as f:
        assert "/tf" not in {c.topic for c in make_reader(f).get_summary().channels.values()}
    record_session(tmp_path / "p.mcap", 20)
    tf = [m for topic, _, m in iter_messages(tmp_path / "p.mcap") if topic == "/tf"]
    assert len(tf) == 2 and all(len(m["transforms"]) >= 24 for m in tf)
