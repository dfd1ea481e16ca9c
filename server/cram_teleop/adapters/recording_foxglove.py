"""The recording's `/tf` and `/tf_static` channels: link transforms on Foxglove's
``foxglove.FrameTransforms``.

Foxglove's 3D panel places a URDF's links (the ``cram.urdf`` attachment, see
`cram_teleop.adapters.recorder`) by the transforms of a channel whose schema is one of its
well-known ones. `frame_transforms_schema` declares ``foxglove.FrameTransforms`` with the field
numbers of Foxglove's published ``.proto`` files (``foxglove/FrameTransforms.proto``,
``FrameTransform.proto``, ``Vector3.proto``, ``Quaternion.proto``, proto3) and
``google.protobuf.Timestamp``; `recording_proto.descriptor_set` writes it into the file.

`FrameTransformsEncoder` writes one message with precomputed bytes: each transform is its
timestamp (the same for all), its two frame names (constant per edge) and 67 bytes of
translation and rotation (tags and eight doubles at fixed places); the constant edges (fixed
joints) are packed once. `RobotTransforms` splits a robot's transforms into the constant ones
(`/tf_static`, once per file) and the moving ones (`/tf`, at the status rate while they move).
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from cram_teleop.adapters.recording_proto import Field, Message, Schema, tag, varint
from cram_teleop.core.frame_tree import FrameTree

__all__ = [
    "SCHEMA_NAME",
    "STATIC_TOPIC",
    "TF_KEEPALIVE_S",
    "TF_RESOLUTION",
    "TOPIC",
    "URDF_ATTACHMENT",
    "FrameTransformsEncoder",
    "RobotTransforms",
    "frame_transforms_schema",
    "keepalive_ticks",
    "urdf_text",
]

SCHEMA_NAME = "foxglove.FrameTransforms"
TOPIC = "/tf"
STATIC_TOPIC = "/tf_static"
URDF_ATTACHMENT = "cram.urdf"
URDF_MEDIA_TYPE = "application/xml"
TF_KEEPALIVE_S = 1.0
"""At rest (the commanded q and the target unchanged), `/tf` is written at least this often
[s], so that a reader starting anywhere in a file has every link's pose within a second."""
TF_RESOLUTION = 1e-9
"""`/tf` treats joint motion below this [rad or m] per joint since its last message as rest
(a controller holding a target flickers q in its last bits for as long as it holds it). A
link then moves by at most the sum over the joints of this times its distance to the joint
(CRAM: 12 joints, links within about 1.3 m): about 16 nm, so a link seen through `/tf` is
that close to where the commanded q puts it (replay uses `/cram/tick`, never `/tf`)."""


def keepalive_ticks(rate_hz: float, status_every: int) -> int:
    """The most ticks between two `/tf` messages: the largest multiple of `status_every`
    (the ticks `/tf` can be written on) within `TF_KEEPALIVE_S`, at least `status_every`."""
    return max(1, int(TF_KEEPALIVE_S * rate_hz) // status_every) * status_every


def _msg(name: str, *fields: tuple) -> Message:
    return Message(name, tuple(Field(*f) for f in fields))


def frame_transforms_schema() -> Schema:
    """``foxglove.FrameTransforms`` (package ``foxglove``, proto3)."""
    messages = (
        _msg("FrameTransforms", ("transforms", 1, "FrameTransform", True)),
        _msg(
            "FrameTransform",
            ("timestamp", 1, "google.protobuf.Timestamp"),
            ("parent_frame_id", 2, "string"),
            ("child_frame_id", 3, "string"),
            ("translation", 4, "Vector3"),
            ("rotation", 5, "Quaternion"),
        ),
        _msg("google.protobuf.Timestamp", ("seconds", 1, "int64"), ("nanos", 2, "int32")),
        _msg("Vector3", ("x", 1, "double"), ("y", 2, "double"), ("z", 3, "double")),
        _msg(
            "Quaternion",
            ("x", 1, "double"),
            ("y", 2, "double"),
            ("z", 3, "double"),
            ("w", 4, "double"),
        ),
    )
    return Schema(
        "FrameTransforms", {m.name: m for m in messages}, {}, package="foxglove", syntax="proto3"
    )


# translation (4): Vector3 {x 1, y 2, z 3}; rotation (5): Quaternion {x 1, y 2, z 3, w 4}
_POSE = struct.Struct("<BBBdBdBdBBBdBdBdBd")
_POSE_HEAD = (tag(4, 2)[0], 27, 0x09)
_POSE_BYTES = _POSE.size  # 67
_POSE_DOUBLES = (3, 12, 21, 32, 41, 50, 59)  # where x y z qx qy qz w start in `_POSE`
_TRANSFORM = tag(1, 2)  # FrameTransforms.transforms


def _pose_bytes(p, wxyz) -> bytes:
    x, y, z = (float(v) for v in p)
    w, qx, qy, qz = (float(v) for v in wxyz)
    return _POSE.pack(
        *_POSE_HEAD, x, 0x11, y, 0x19, z, tag(5, 2)[0], 36, 0x09, qx, 0x11, qy, 0x19, qz, 0x21, w
    )


def _names(parent: str, child: str) -> bytes:
    p, c = parent.encode(), child.encode()
    return tag(2, 2) + varint(len(p)) + p + tag(3, 2) + varint(len(c)) + c


class FrameTransformsEncoder:
    """Encodes ``foxglove.FrameTransforms`` messages for a fixed list of edges.

    Args:
        edges: (parent, child) frame names whose transform changes each message.
        constant: (parent, child) frame names with a constant transform.
        constant_p: (k, 3) their translations [m].
        constant_wxyz: (k, 4) their rotations (w, x, y, z).
    """

    def __init__(self, edges, constant=(), constant_p=(), constant_wxyz=()) -> None:
        self._edge_names = [_names(p, c) for p, c in edges]
        self._constant = [
            _names(p, c) + _pose_bytes(t, r)
            for (p, c), t, r in zip(constant, constant_p, constant_wxyz, strict=True)
        ]
        self._heads: dict[int, tuple[list[bytes], list[bytes]]] = {}
        self._layouts: dict[int, tuple] = {}
        self._n = len(self._edge_names)

    def _heads_for(self, ts_len: int) -> tuple[list[bytes], list[bytes]]:
        """The (tag, length) of each transform when its timestamp field is `ts_len` bytes."""
        heads = self._heads.get(ts_len)
        if heads is None:
            edges = [_TRANSFORM + varint(ts_len + len(n) + _POSE_BYTES) for n in self._edge_names]
            const = [_TRANSFORM + varint(ts_len + len(b)) for b in self._constant]
            heads = self._heads[ts_len] = (edges, const)
        return heads

    def _layout(self, ts_len: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
        """(the message with zero doubles and timestamps, the byte indices of its
        timestamps, of its translations (x y z per edge), of its rotations (w x y z per
        edge), how many timestamps) when the timestamp field is `ts_len` bytes: every other
        byte is the same in every message."""
        layout = self._layouts.get(ts_len)
        if layout is not None:
            return layout
        heads, const_heads = self._heads_for(ts_len)
        blank_ts, blank_pose = bytes(ts_len), _pose_bytes((0.0,) * 3, (0.0,) * 4)
        parts: list[bytes] = []
        ts_at, doubles_at = [], []
        at = 0
        for head, names in zip(heads, self._edge_names, strict=True):
            ts_at.append(at + len(head))
            at += len(head) + ts_len + len(names)
            doubles_at.append([at + k for k in _POSE_DOUBLES])
            at += _POSE_BYTES
            parts += (head, blank_ts, names, blank_pose)
        for head, body in zip(const_heads, self._constant, strict=True):
            ts_at.append(at + len(head))
            at += len(head) + ts_len + len(body)
            parts += (head, blank_ts, body)
        ts_idx = (np.array(ts_at, dtype=np.intp)[:, None] + np.arange(ts_len)).ravel()
        d = np.array(doubles_at, dtype=np.intp).reshape(-1, 7, 1) + np.arange(8)
        p_idx = d[:, :3].ravel()  # x y z
        wxyz_idx = d[:, [6, 3, 4, 5]].ravel()  # the message has x y z w
        template = np.frombuffer(b"".join(parts), dtype=np.uint8)
        layout = self._layouts[ts_len] = (template, ts_idx, p_idx, wxyz_idx, len(ts_at))
        return layout

    def encode(
        self,
        stamp_ns: int,
        p: np.ndarray,
        wxyz: np.ndarray,
        p_last: np.ndarray | None = None,
        wxyz_last: np.ndarray | None = None,
    ) -> bytes:
        """The message at time `stamp_ns` [ns since the epoch] of the edges' transforms:
        translations `p` (n, 3) [m] and rotations `wxyz` (n, 4); with `p_last` (3,) and
        `wxyz_last` (4,), those of the last edge (`p` and `wxyz` then hold the others).

        The bytes of a message with the same timestamp length differ only in the
        timestamps and the doubles: they are written into the template (`_layout`) by
        indexed assignments of their bytes."""
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        inner = (tag(1, 0) + varint(sec) if sec else b"") + (
            tag(2, 0) + varint(nsec) if nsec else b""
        )
        ts = tag(1, 2) + varint(len(inner)) + inner
        template, ts_idx, p_idx, wxyz_idx, stamps = self._layout(len(ts))
        buf = template.copy()
        if stamps:
            buf[ts_idx] = np.frombuffer(ts * stamps, dtype=np.uint8)
        if self._n:
            rows = len(p)
            buf[p_idx[: 24 * rows]] = _bytes_of(p)
            buf[wxyz_idx[: 32 * rows]] = _bytes_of(wxyz)
            if p_last is not None:
                buf[p_idx[24 * rows :]] = _bytes_of(p_last)
                buf[wxyz_idx[32 * rows :]] = _bytes_of(wxyz_last)
        return buf.tobytes()


def _bytes_of(a) -> np.ndarray:
    """The bytes of `a`'s little-endian doubles, in C order, as a flat uint8 array."""
    return np.ascontiguousarray(a, dtype="<f8").reshape(-1).view(np.uint8)


def urdf_text(robot: dict) -> bytes | None:
    """The URDF file a `robot_info` dict names (CRAM's default when its ``urdf`` is None),
    as bytes; None when it cannot be read."""
    from cram_teleop.core import description

    urdf = robot.get("urdf")
    path = Path(urdf) if urdf else description.default_urdf_path()
    try:
        return path.read_bytes()
    except OSError:
        return None


class RobotTransforms:
    """The link transforms of a recording, split as ROS splits ``/tf`` and ``/tf_static``.

    `static` is the message of the constant transforms: every fixed URDF joint's parent ->
    child link transform and the frame ``ee`` (the end-effector frame `ee_frame`, fixed to
    its link), written once at the start of each file (`STATIC_TOPIC`). `encode` is the
    message of a tick (`TOPIC`): every movable joint's parent -> child link transform at the
    commanded joint vector (`FrameTree`) and ``target`` (the status's target, when there is
    one) in the root link. `due` says which ticks need one: a transform holds until the next
    one for the same edge (Foxglove's transform tree, as tf2's), so at rest a message every
    `keepalive_ticks` is enough for a reader that starts late in a file. "At rest" allows
    `resolution`: a controller holding a target goes on changing q in its last bits (about
    1e-17 rad a tick) for as long as it holds it.

    Args:
        tree: the robot's joint tree (used from the writer thread only).
        ee_frame: the model's end-effector frame.
        keepalive_ticks: `due` is true at least every this many ticks, moving or not.
        resolution: joint motion smaller than this since the last message written is rest
            [rad or m, per joint].
    """

    def __init__(
        self, tree: FrameTree, ee_frame: str, keepalive_ticks: int, resolution: float = 0.0
    ) -> None:
        self._tree = tree
        link, T_link_ee = tree.anchor(ee_frame)
        fixed = [*tree.fixed, (link, "ee")]
        ft = (
            np.vstack((tree.fixed_transforms[0], T_link_ee[0])),
            np.vstack((tree.fixed_transforms[1], T_link_ee[1])),
        )
        edges = list(tree.movable)
        self._static = FrameTransformsEncoder([], fixed, *ft)
        self._with_target = FrameTransformsEncoder([*edges, (tree.root, "target")])
        self._without_target = FrameTransformsEncoder(edges)
        self._keepalive = int(keepalive_ticks)
        self._resolution = float(resolution)
        self._last: tuple | None = None
        self.new_file()

    def new_file(self) -> None:
        """Forget what was written: the first `due` of a file is true."""
        self._last = None

    def static(self, stamp_ns: int) -> bytes:
        """The message of the constant transforms, stamped `stamp_ns` [ns since the epoch]."""
        return self._static.encode(stamp_ns, np.empty((0, 3)), np.empty((0, 4)))

    def due(self, tick: int, q: np.ndarray, target) -> bool:
        """Whether tick `tick` (commanded `q` (n,), the status's `target` or None) needs a
        message: the first of a file, a target other than the last one written, a `q` more
        than `resolution` from the last one written (in any joint), or `keepalive_ticks`
        since it; true means the caller writes it (remembered as written)."""
        target_key = None if target is None else target.position.tobytes() + target.wxyz.tobytes()
        last = self._last
        if (
            last is not None
            and tick - last[0] < self._keepalive
            and last[2] == target_key
            and float(np.abs(q - last[1]).max()) <= self._resolution
        ):
            return False
        self._last = (tick, np.array(q, dtype=float), target_key)
        return True

    def encode(self, stamp_ns: int, q: np.ndarray, status) -> bytes:
        """The message of the movable transforms for commanded `q` (n,) and `status` (its
        ``target``) at `stamp_ns` [ns since the epoch]."""
        p, wxyz = self._tree.movable_transforms(q)
        target = status.target
        if target is None:
            return self._without_target.encode(stamp_ns, p, wxyz)
        return self._with_target.encode(stamp_ns, p, wxyz, target.position, target.wxyz)
