"""The robot drawn with viser primitives from the URDF's visual geometry.

Only boxes, cylinders and spheres are drawn (the CRAM URDF generated from `dh.toml` uses no
meshes); a mesh visual is skipped with one warning. Each link that has visuals becomes a scene
frame `<root>/<link>` whose pose is set from `Robot.frame_poses(q)`; its primitives are
children at their URDF `<origin>`, so a whole layer moves by updating one pose per link.
"""

from __future__ import annotations

import logging
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import viser

from cram_teleop.core.robot import Robot
from cram_teleop.core.transforms import matrix_to_wxyz, wxyz_to_matrix
from cram_teleop.errors import RobotModelError

log = logging.getLogger(__name__)

RGB = tuple[int, int, int]
_DEFAULT_RGB: RGB = (180, 180, 185)
_Q_EPS = 1e-7  # [m or rad] a configuration closer than this to the last drawn is not resent


@dataclass(frozen=True)
class Visual:
    """One visual element of a link, in the link frame.

    Attributes:
        kind: "box", "cylinder" or "sphere".
        size: box (x, y, z) [m]; cylinder (radius, length) [m]; sphere (radius,) [m].
        position: origin of the element in the link frame [m].
        wxyz: orientation of the element in the link frame.
        rgb: colour, 0..255.
    """

    kind: str
    size: tuple[float, ...]
    position: tuple[float, float, float]
    wxyz: tuple[float, float, float, float]
    rgb: RGB


def _rpy_matrix(r: float, p: float, y: float) -> np.ndarray:
    """URDF rpy: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr, cp, sp, cy, sy = (
        math.cos(r),
        math.sin(r),
        math.cos(p),
        math.sin(p),
        math.cos(y),
        math.sin(y),
    )
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def _floats(text: str | None, n: int, default: float = 0.0) -> tuple[float, ...]:
    if text is None:
        return (default,) * n
    values = tuple(float(v) for v in text.split())
    if len(values) != n:
        raise RobotModelError(f"expected {n} numbers in URDF attribute, got {text!r}")
    return values


def _rgb(rgba: str) -> RGB:
    r, g, b, _ = _floats(rgba, 4)
    return (round(255 * r), round(255 * g), round(255 * b))


def read_visuals(urdf_path: str | Path) -> dict[str, list[Visual]]:
    """Visual geometry per link name (links without visuals are left out).

    Raises:
        RobotModelError: the file is not a readable URDF.
    """
    try:
        root = ET.parse(urdf_path).getroot()
    except (OSError, ET.ParseError) as exc:
        raise RobotModelError(f"cannot read URDF {urdf_path}: {exc}") from exc
    materials: dict[str, RGB] = {}
    for m in root.findall("material"):
        color = m.find("color")
        if color is not None and m.get("name"):
            materials[m.get("name", "")] = _rgb(color.get("rgba", "0.7 0.7 0.7 1"))
    out: dict[str, list[Visual]] = {}
    skipped = 0
    for link in root.findall("link"):
        visuals: list[Visual] = []
        for v in link.findall("visual"):
            origin = v.find("origin")
            xyz = _floats(origin.get("xyz") if origin is not None else None, 3)
            rpy = _floats(origin.get("rpy") if origin is not None else None, 3)
            wxyz = tuple(float(x) for x in matrix_to_wxyz(_rpy_matrix(*rpy)))
            rgb = _DEFAULT_RGB
            mat = v.find("material")
            if mat is not None:
                color = mat.find("color")
                if color is not None:
                    rgb = _rgb(color.get("rgba", "0.7 0.7 0.7 1"))
                else:
                    rgb = materials.get(mat.get("name", ""), _DEFAULT_RGB)
            geom = v.find("geometry")
            shape = None if geom is None or len(geom) == 0 else geom[0]
            if shape is None:
                continue
            if shape.tag == "box":
                size = _floats(shape.get("size"), 3)
            elif shape.tag == "cylinder":
                size = (float(shape.get("radius", 0)), float(shape.get("length", 0)))
            elif shape.tag == "sphere":
                size = (float(shape.get("radius", 0)),)
            else:
                skipped += 1
                continue
            visuals.append(Visual(shape.tag, size, xyz, wxyz, rgb))  # type: ignore[arg-type]
        if visuals:
            out[link.get("name", "")] = visuals
    if skipped:
        log.warning("%d URDF visual(s) of unsupported geometry (mesh?) not drawn", skipped)
    return out


def _outward(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Wind every triangle of a convex mesh centred at the origin counter-clockwise outside."""
    v = np.asarray(vertices, dtype=float)
    f = np.asarray(faces, dtype=np.int64)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    inward = np.einsum("ij,ij->i", np.cross(b - a, c - a), a + b + c) < 0.0
    f[inward] = f[inward][:, [0, 2, 1]]
    return v, f


def _box_mesh() -> tuple[np.ndarray, np.ndarray]:
    """Unit cube centred at the origin (drawn with flat shading)."""
    v = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    faces = [t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))]
    return _outward(v, faces)


def _cylinder_mesh(segments: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """Unit cylinder (radius 1, length 1) along z, centred; separate cap vertices."""
    a = np.linspace(0.0, 2 * math.pi, segments, endpoint=False)
    ring = np.stack([np.cos(a), np.sin(a)], axis=1)
    verts, faces = [], []
    for z in (-0.5, 0.5):  # side
        verts.extend([(x, y, z) for x, y in ring])
    for i in range(segments):
        j = (i + 1) % segments
        faces.extend([(i, j, segments + j), (i, segments + j, segments + i)])
    for z in (-0.5, 0.5):  # caps
        centre = len(verts)
        verts.append((0.0, 0.0, z))
        first = len(verts)
        verts.extend([(x, y, z) for x, y in ring])
        for i in range(segments):
            j = (i + 1) % segments
            faces.append((centre, first + i, first + j))
    return _outward(verts, faces)


def _sphere_mesh(rings: int = 10, segments: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """Unit UV sphere."""
    verts = []
    for i in range(rings + 1):
        theta = math.pi * i / rings
        for j in range(segments):
            phi = 2 * math.pi * j / segments
            verts.append(
                (math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi), math.cos(theta))
            )
    faces = []
    for i in range(rings):
        for j in range(segments):
            a, b = i * segments + j, i * segments + (j + 1) % segments
            c, d = a + segments, b + segments
            if i > 0:
                faces.append((a, c, b))
            if i < rings - 1:
                faces.append((b, c, d))
    return _outward(verts, faces)


_UNIT_MESHES = {"box": _box_mesh, "cylinder": _cylinder_mesh, "sphere": _sphere_mesh}


def _scale_of(v: Visual) -> tuple[float, float, float]:
    if v.kind == "box":
        return (v.size[0], v.size[1], v.size[2])
    if v.kind == "cylinder":
        return (v.size[0], v.size[0], v.size[1])
    return (v.size[0], v.size[0], v.size[0])


class RobotLayer:
    """One drawing of the robot (commanded solid, measured ghost), posed by `set_q`.

    Every visual of one kind (box, cylinder, sphere) is an instance of one batched mesh, so a
    new configuration costs two array updates per kind instead of a pose message per link.

    Args:
        scene: the server's scene API (shared by every client).
        robot: a Robot used only by the caller's thread (for `frame_poses`).
        visuals: from `read_visuals`; links missing from the model are ignored.
        root: scene-tree prefix, e.g. "/robot/command".
        opacity: None for solid, else 0..1.
        tint: if given, every element is drawn in this colour instead of its material.
    """

    def __init__(
        self,
        scene: viser.SceneApi,
        robot: Robot,
        visuals: dict[str, list[Visual]],
        root: str,
        *,
        opacity: float | None = None,
        tint: RGB | None = None,
    ) -> None:
        self._robot = robot
        self._links = [name for name in visuals if robot.model.existFrame(name)]
        self._root = scene.add_frame(root, show_axes=False)
        self._tint = tint
        self._last_q: np.ndarray | None = None
        # per kind: link index of each instance, the instance's pose in its link, colours
        self._batches: dict[str, dict] = {}
        for kind in _UNIT_MESHES:
            items = [
                (i, v)
                for i, link in enumerate(self._links)
                for v in visuals[link]
                if v.kind == kind
            ]
            if not items:
                continue
            T_link_visual = np.stack(
                [pose_matrix(v.position, v.wxyz) for _, v in items]
            )  # (k, 4, 4)
            colors = np.array([v.rgb for _, v in items], dtype=np.uint8)
            vertices, faces = _UNIT_MESHES[kind]()
            k = len(items)
            handle = scene.add_batched_meshes_simple(
                f"{root}/{kind}",
                vertices,
                faces,
                batched_wxyzs=np.tile([1.0, 0.0, 0.0, 0.0], (k, 1)),
                batched_positions=np.zeros((k, 3)),
                batched_scales=np.array([_scale_of(v) for _, v in items]),
                batched_colors=colors if tint is None else np.tile(tint, (k, 1)),
                lod="off",
                opacity=opacity,
                flat_shading=kind == "box",
                cast_shadow=False,
                receive_shadow=False,
            )
            self._batches[kind] = {
                "handle": handle,
                "link": np.array([i for i, _ in items]),
                "T_link_visual": T_link_visual,
                "colors": colors,
            }

    @property
    def links(self) -> list[str]:
        return list(self._links)

    def set_visible(self, visible: bool) -> None:
        if self._root.visible != visible:
            self._root.visible = visible

    def set_tint(self, tint: RGB | None) -> None:
        """Recolour every element (None: the URDF materials)."""
        if tint == self._tint:
            return
        self._tint = tint
        for b in self._batches.values():
            k = len(b["link"])
            b["handle"].batched_colors = b["colors"] if tint is None else np.tile(tint, (k, 1))

    def link_position(self, link: str) -> np.ndarray:
        """Where the layer last drew a link's origin [m] (for tests)."""
        if self._last_q is None:
            raise ValueError("not drawn yet")
        return self._robot.frame_poses(self._last_q, [link])[link][:3, 3]

    def set_q(self, q: np.ndarray) -> None:
        """Pose every element for the joint vector q (n,); an unchanged q sends nothing."""
        q = np.asarray(q, dtype=float)
        if self._last_q is not None and np.max(np.abs(self._last_q - q)) < _Q_EPS:
            return
        poses = self._robot.frame_poses(q, self._links)
        Ts_base_link = np.stack([poses[link] for link in self._links])  # (L, 4, 4)
        for b in self._batches.values():
            Ts = Ts_base_link[b["link"]] @ b["T_link_visual"]  # (k, 4, 4)
            b["handle"].batched_positions = Ts[:, :3, 3]
            b["handle"].batched_wxyzs = matrices_to_wxyz(Ts[:, :3, :3])
        self._last_q = q.copy()


def pose_matrix(position, wxyz) -> np.ndarray:
    """(4, 4) transform of a position and a (w, x, y, z) quaternion."""
    T = np.eye(4)
    T[:3, :3] = wxyz_to_matrix(wxyz)
    T[:3, 3] = position
    return T


def matrices_to_wxyz(Rs: np.ndarray) -> np.ndarray:
    """Unit quaternions (k, 4) (w, x, y, z), w >= 0, of rotation matrices (k, 3, 3).

    Shepperd's method, vectorised: each row uses the branch of its largest diagonal term
    (or the trace), so no division is by a small number."""
    m = np.asarray(Rs, dtype=float)
    m00, m01, m02 = m[:, 0, 0], m[:, 0, 1], m[:, 0, 2]
    m10, m11, m12 = m[:, 1, 0], m[:, 1, 1], m[:, 1, 2]
    m20, m21, m22 = m[:, 2, 0], m[:, 2, 1], m[:, 2, 2]
    tr = m00 + m11 + m22
    branch = np.argmax(np.stack([tr, m00, m11, m22], axis=1), axis=1)
    q = np.empty((m.shape[0], 4))
    for b, (diag, cols) in enumerate(
        (
            (1.0 + tr, lambda s: (s / 4, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s)),
            (
                1.0 + m00 - m11 - m22,
                lambda s: ((m21 - m12) / s, s / 4, (m01 + m10) / s, (m02 + m20) / s),
            ),
            (
                1.0 - m00 + m11 - m22,
                lambda s: ((m02 - m20) / s, (m01 + m10) / s, s / 4, (m12 + m21) / s),
            ),
            (
                1.0 - m00 - m11 + m22,
                lambda s: ((m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, s / 4),
            ),
        )
    ):
        rows = branch == b
        if rows.any():
            s = 2.0 * np.sqrt(np.maximum(diag, 1e-300))
            q[rows] = np.stack(cols(s), axis=1)[rows]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return np.where(q[:, :1] < 0.0, -q, q)
