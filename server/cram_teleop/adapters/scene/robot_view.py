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
from cram_teleop.core.transforms import matrix_to_wxyz
from cram_teleop.errors import RobotModelError

log = logging.getLogger(__name__)

RGB = tuple[int, int, int]
_DEFAULT_RGB: RGB = (180, 180, 185)
_POSE_EPS = 1e-7  # [m or quaternion units] smaller changes are not sent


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


class RobotLayer:
    """One drawing of the robot (e.g. commanded solid, measured ghost), posed by `set_q`.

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
        self._frames: dict[str, viser.FrameHandle] = {}
        self._shapes: list[tuple[object, RGB]] = []
        self._tint = tint
        self._last: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for link in self._links:
            frame = scene.add_frame(f"{root}/{link}", show_axes=False)
            self._frames[link] = frame
            for i, v in enumerate(visuals[link]):
                name = f"{root}/{link}/v{i}"
                color = tint or v.rgb
                common = dict(
                    color=color,
                    opacity=opacity,
                    position=v.position,
                    wxyz=v.wxyz,
                    cast_shadow=False,
                    receive_shadow=False,
                )
                if v.kind == "box":
                    h = scene.add_box(name, dimensions=v.size, **common)  # type: ignore[arg-type]
                elif v.kind == "cylinder":
                    h = scene.add_cylinder(name, radius=v.size[0], height=v.size[1], **common)  # type: ignore[arg-type]
                else:
                    h = scene.add_icosphere(name, radius=v.size[0], subdivisions=2, **common)  # type: ignore[arg-type]
                self._shapes.append((h, v.rgb))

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
        for handle, rgb in self._shapes:
            handle.color = tint or rgb  # type: ignore[attr-defined]

    def set_q(self, q: np.ndarray) -> None:
        """Pose every link for the joint vector q (n,); unchanged links send nothing."""
        poses = self._robot.frame_poses(q, self._links)
        for link, T in poses.items():
            p = T[:3, 3]
            quat = matrix_to_wxyz(T[:3, :3])
            last = self._last.get(link)
            if (
                last is not None
                and np.max(np.abs(last[0] - p)) < _POSE_EPS
                and np.max(np.abs(last[1] - quat)) < _POSE_EPS
            ):
                continue
            frame = self._frames[link]
            frame.position = p
            frame.wxyz = quat
            self._last[link] = (p.copy(), quat)
