"""The CRAM robot description: the paper's DH table as data, and the URDF generated from it.

`robot_description/cram/dh.toml` (Table 1 of the CRAM paper, in mm and rad) is the single
source of truth. :func:`read_dh_table` converts it to SI once; :func:`generate_urdf` writes
the URDF that Pinocchio and the viser scene load. Beside them, `cram/configurations.toml` holds
the robot's named joint configurations and task weights (read by `core.configurations`), and
`cram/collision.toml` the radii of the collision shapes that the URDF's `<collision>` elements
carry (:func:`read_collision_radii`; the distances are computed in `core.collision`).
The URDF chain is::

    frame_1 -joint_1-> link_1 -C_1-> frame_2 -joint_2-> link_2 ... link_12 -C_12-> frame_13

where joint j moves by Rz(q_j) (revolute) or Tz(q_j) (prismatic) about the z axis of the
paper's frame {j}, and C_j = Rz(theta_offset_j) Tz(d_j) Tx(a_j) Rx(alpha_j) is the constant rest
of the standard DH transform A_j. Because Rz and Tz commute, A_j(q_j) = M_j(q_j) C_j exactly, so
frame_13 is the paper's end-effector frame {13} expressed in the base frame {1}.
"""

from __future__ import annotations

import ast
import math
import operator
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from cram_teleop.errors import RobotModelError

JointKind = Literal["prismatic", "revolute"]

_MM = 1e-3  # [m/mm]


def robot_description_dir() -> Path:
    """Directory holding `cram/dh.toml`, `cram/cram.urdf` and `cram/configurations.toml`.

    The repository's top-level `robot_description/` when running from a checkout, else the
    copy installed inside the package (`cram_teleop/robot_description`).
    """
    here = Path(__file__).resolve()
    for candidate in (here.parents[3] / "robot_description", here.parents[1] / "robot_description"):
        if (candidate / "cram" / "dh.toml").is_file():
            return candidate
    raise RobotModelError("robot_description/cram/dh.toml not found next to the package")


def default_dh_path() -> Path:
    """Path of the CRAM DH table."""
    return robot_description_dir() / "cram" / "dh.toml"


def default_urdf_path() -> Path:
    """Path of the generated CRAM URDF."""
    return robot_description_dir() / "cram" / "cram.urdf"


def default_configurations_path() -> Path:
    """Path of CRAM's named configurations and task weights (`core.configurations`)."""
    return robot_description_dir() / "cram" / "configurations.toml"


def default_collision_path() -> Path:
    """Path of CRAM's collision radii (`cram/collision.toml`)."""
    return robot_description_dir() / "cram" / "collision.toml"


@dataclass(frozen=True)
class CollisionRadii:
    """The sizes of the collision shapes that enclose the visual links (SI units).

    Attributes:
        rail: width of the square box around the rail (the prismatic axis, base frame) [m].
        carriage: radius of the cylinder about the rail axis on the carriage (link_1) [m].
        carriage_length: its length along the rail [m].
        links: per joint j = 1..n, the radius of the sphere at joint j's centre (revolute
            joints) and of the cylinder along link j's DH segment [m], shape (n,).
        tip: radius of the sphere at the end-effector frame's origin [m].
    """

    rail: float
    carriage: float
    carriage_length: float
    links: tuple[float, ...]
    tip: float


@dataclass(frozen=True)
class DHLink:
    """One row of a standard DH table, in SI units.

    Attributes:
        joint: "prismatic" (d = d_offset + q) or "revolute" (theta = theta_offset + q).
        d: constant part of d [m].
        theta: constant part of theta [rad].
        a: link length [m].
        alpha: link twist [rad].
        q_min: lower joint limit [m or rad].
        q_max: upper joint limit [m or rad].
    """

    joint: JointKind
    d: float
    theta: float
    a: float
    alpha: float
    q_min: float
    q_max: float


@dataclass(frozen=True)
class DHTable:
    """A serial robot given by a standard DH table plus drive limits (SI units).

    Attributes:
        name: robot name.
        base_frame: name of frame {1}.
        ee_frame: name of the end-effector frame {n+1}.
        links: the DH rows, base to tip.
        v_max: per-joint velocity limit [m/s or rad/s], shape (n,).
        a_max: per-joint acceleration limit [m/s^2 or rad/s^2], shape (n,).
    """

    name: str
    base_frame: str
    ee_frame: str
    links: tuple[DHLink, ...]
    v_max: tuple[float, ...]
    a_max: tuple[float, ...]

    @property
    def n(self) -> int:
        """Number of joints."""
        return len(self.links)


# --- safe arithmetic on "pi" and "q" -------------------------------------------------------

_BINOPS = {
    ast.Add: operator.add,
    ast.Sub: operator.sub,
    ast.Mult: operator.mul,
    ast.Div: operator.truediv,
}
_UNOPS = {ast.UAdd: operator.pos, ast.USub: operator.neg}


def _eval_expr(text: str | float | int, q: float, where: str) -> float:
    """Evaluate a number or an arithmetic expression of `pi` and `q`; nothing else is allowed."""
    if isinstance(text, (int, float)) and not isinstance(text, bool):
        return float(text)
    if not isinstance(text, str):
        raise RobotModelError(f"{where}: expected a number or an expression, got {text!r}")

    def ev(node: ast.AST) -> float:
        if isinstance(node, ast.Expression):
            return ev(node.body)
        if isinstance(node, ast.Constant) and isinstance(node.value, (int, float)):
            return float(node.value)
        if isinstance(node, ast.Name) and node.id == "pi":
            return math.pi
        if isinstance(node, ast.Name) and node.id == "q":
            return q
        if isinstance(node, ast.BinOp) and type(node.op) in _BINOPS:
            return _BINOPS[type(node.op)](ev(node.left), ev(node.right))
        if isinstance(node, ast.UnaryOp) and type(node.op) in _UNOPS:
            return _UNOPS[type(node.op)](ev(node.operand))
        raise RobotModelError(f"{where}: {text!r} is not an expression of numbers, pi and q")

    try:
        tree = ast.parse(text, mode="eval")
    except SyntaxError as exc:
        raise RobotModelError(f"{where}: cannot parse {text!r}") from exc
    return ev(tree)


def _offset_of_variable(text: str | float | int, where: str) -> tuple[float, bool]:
    """Return (value at q = 0, whether the expression contains q with unit slope)."""
    v0 = _eval_expr(text, 0.0, where)
    v1 = _eval_expr(text, 1.0, where)
    slope = v1 - v0
    if slope == 0.0:
        return v0, False
    if not math.isclose(slope, 1.0, abs_tol=1e-12):
        raise RobotModelError(f"{where}: the joint variable must enter as '+ q', got {text!r}")
    return v0, True


def read_dh_table(path: str | Path | None = None) -> DHTable:
    """Read a DH table TOML (paper units: mm, rad) and convert it to SI once.

    Args:
        path: the TOML file; the CRAM table when None.

    Returns:
        The table in metres and radians.

    Raises:
        RobotModelError: a field is missing, malformed, or the joint variable is misplaced.
    """
    path = Path(path) if path is not None else default_dh_path()
    with path.open("rb") as f:
        raw = tomllib.load(f)
    try:
        robot = raw["robot"]
        rows = raw["link"]
        drive = raw["drive"]
    except KeyError as exc:
        raise RobotModelError(f"{path.name}: missing section [{exc.args[0]}]") from exc
    links = []
    v_max, a_max = [], []
    for j, row in enumerate(rows, start=1):
        where = f"{path.name} link {j}"
        kind = row.get("joint")
        if kind not in ("prismatic", "revolute"):
            raise RobotModelError(f"{where}: joint must be 'prismatic' or 'revolute', got {kind!r}")
        d_mm, d_var = _offset_of_variable(row["d_mm"], f"{where} d_mm")
        theta, th_var = _offset_of_variable(row["theta"], f"{where} theta")
        if (kind == "prismatic") != d_var or (kind == "revolute") != th_var:
            raise RobotModelError(
                f"{where}: a {kind} joint needs q in {'d_mm' if kind == 'prismatic' else 'theta'}"
                " and only there"
            )
        lo, hi = (_eval_expr(v, 0.0, f"{where} limit") for v in row["limit"])
        scale = _MM if kind == "prismatic" else 1.0
        if not lo < hi:
            raise RobotModelError(f"{where}: limit must be [lower, upper] with lower < upper")
        links.append(
            DHLink(
                joint=kind,
                d=d_mm * _MM,
                theta=theta,
                a=_eval_expr(row["a_mm"], 0.0, f"{where} a_mm") * _MM,
                alpha=_eval_expr(row["alpha"], 0.0, f"{where} alpha"),
                q_min=lo * scale,
                q_max=hi * scale,
            )
        )
        if kind == "prismatic":
            v_max.append(float(drive["velocity_prismatic_mm_s"]) * _MM)
            a_max.append(float(drive["acceleration_prismatic_mm_s2"]) * _MM)
        else:
            v_max.append(float(drive["velocity_revolute_rad_s"]))
            a_max.append(float(drive["acceleration_revolute_rad_s2"]))
    return DHTable(
        name=str(robot["name"]),
        base_frame=str(robot["base_frame"]),
        ee_frame=str(robot["ee_frame"]),
        links=tuple(links),
        v_max=tuple(v_max),
        a_max=tuple(a_max),
    )


def read_collision_radii(path: str | Path | None = None) -> CollisionRadii:
    """Read the collision radii TOML (mm, as the DH table) and convert it to metres once.

    Args:
        path: the TOML file; CRAM's `cram/collision.toml` when None.

    Returns:
        The radii in metres.

    Raises:
        RobotModelError: a section or field is missing, or a size is not a finite positive number.
    """
    path = Path(path) if path is not None else default_collision_path()
    with path.open("rb") as f:
        raw = tomllib.load(f)

    def size(section: str, key: str, value=None) -> float:
        where = f"{path.name} [{section}] {key}"
        if value is None:
            try:
                value = raw[section][key]
            except KeyError as exc:
                raise RobotModelError(f"{where}: missing") from exc
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise RobotModelError(f"{where}: expected a number of mm, got {value!r}")
        if not (math.isfinite(value) and value > 0):
            raise RobotModelError(f"{where}: must be finite and > 0, got {value!r}")
        return float(value) * _MM

    try:
        links_mm = raw["links"]["radius_mm"]
    except KeyError as exc:
        raise RobotModelError(f"{path.name} [links] radius_mm: missing") from exc
    if not isinstance(links_mm, list) or not links_mm:
        raise RobotModelError(f"{path.name} [links] radius_mm: expected a list, one per joint")
    return CollisionRadii(
        rail=size("rail", "width_mm"),
        carriage=size("carriage", "radius_mm"),
        carriage_length=size("carriage", "length_mm"),
        links=tuple(size("links", f"radius_mm[{j}]", r) for j, r in enumerate(links_mm)),
        tip=size("tip", "radius_mm"),
    )


# --- URDF generation ---------------------------------------------------------------------


def _f(x: float) -> str:
    """Shortest round-trip float text; -0.0 and tiny round-off become 0."""
    if abs(x) < 1e-15:
        x = 0.0
    return repr(float(x))


def _vec(v) -> str:
    return " ".join(_f(x) for x in v)


def _rpy_aligning_z(direction: np.ndarray) -> tuple[float, float, float]:
    """URDF rpy whose rotation maps +z to the unit `direction` (roll = 0)."""
    x, y, z = direction / np.linalg.norm(direction)
    pitch = math.atan2(math.hypot(x, y), z)
    yaw = math.atan2(y, x) if math.hypot(x, y) > 1e-12 else 0.0
    return 0.0, pitch, yaw


def _visual(geometry: str, xyz=(0.0, 0.0, 0.0), rpy=(0.0, 0.0, 0.0), material: str = "grey") -> str:
    return (
        "    <visual>\n"
        f'      <origin xyz="{_vec(xyz)}" rpy="{_vec(rpy)}"/>\n'
        f"      <geometry>{geometry}</geometry>\n"
        f'      <material name="{material}"/>\n'
        "    </visual>\n"
    )


def _collision(geometry: str, xyz=(0.0, 0.0, 0.0), rpy=(0.0, 0.0, 0.0)) -> str:
    return (
        "    <collision>\n"
        f'      <origin xyz="{_vec(xyz)}" rpy="{_vec(rpy)}"/>\n'
        f"      <geometry>{geometry}</geometry>\n"
        "    </collision>\n"
    )


def _constant_part(link: DHLink) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """xyz and rpy of C = Rz(theta) Tz(d) Tx(a) Rx(alpha) (URDF rpy is Rz(y) Ry(p) Rx(r))."""
    xyz = (link.a * math.cos(link.theta), link.a * math.sin(link.theta), link.d)
    return xyz, (link.alpha, 0.0, link.theta)


def generate_urdf(table: DHTable, radii: CollisionRadii | None = None) -> str:
    """URDF text (SI units) for a DH table, with simple visual and collision geometry.

    Visuals: a rail along the prismatic axis and a carriage on it, a cylinder along each link
    with a non-zero length, a universal-joint body (sphere) at each joint, and an
    end-effector tip. Collisions (sizes from `radii`, CRAM's `collision.toml` when None):
    a box around the rail, a cylinder about the carriage, a sphere at each revolute joint's
    centre, a cylinder along each non-zero link segment, a sphere at the tip. Joint limits and
    velocity limits come from the table.

    Raises:
        RobotModelError: `radii` has not one link radius per joint.
    """
    radii = radii if radii is not None else read_collision_radii()
    if len(radii.links) != table.n:
        raise RobotModelError(
            f"collision radii: {len(radii.links)} link radii for a robot of {table.n} joints"
        )
    materials = {
        "rail": "0.35 0.35 0.4 1",
        "carriage": "0.9 0.55 0.1 1",
        "link": "0.75 0.75 0.78 1",
        "ujoint": "0.2 0.4 0.8 1",
        "tip": "0.85 0.15 0.15 1",
    }
    out = [
        '<?xml version="1.0"?>\n',
        "<!-- Generated by cram_teleop.core.description from dh.toml: do not edit. -->\n",
        f'<robot name="{table.name}">\n',
    ]
    for name, rgba in materials.items():
        out.append(f'  <material name="{name}"><color rgba="{rgba}"/></material>\n')

    def link_xml(name: str, visuals: str = "") -> str:
        return f'  <link name="{name}">\n{visuals}  </link>\n'

    n = table.n
    base_visuals = ""
    for link in table.links[:1]:
        if link.joint == "prismatic":
            length = link.q_max - link.q_min + 0.1
            centre = (0.0, 0.0, 0.5 * (link.q_min + link.q_max))
            base_visuals += _visual(
                f'<box size="0.06 0.06 {_f(length)}"/>', centre, material="rail"
            )
            base_visuals += _collision(
                f'<box size="{_f(radii.rail)} {_f(radii.rail)} {_f(length)}"/>', centre
            )
    out.append(link_xml(table.base_frame, base_visuals))

    for j, link in enumerate(table.links, start=1):
        parent = table.base_frame if j == 1 else f"frame_{j}"
        child = f"link_{j}"
        axis_type = link.joint
        visuals = ""
        r_link = radii.links[j - 1]
        if link.joint == "prismatic":
            visuals += _visual('<box size="0.12 0.12 0.08"/>', material="carriage")
            collisions = _collision(
                f'<cylinder radius="{_f(radii.carriage)}" length="{_f(radii.carriage_length)}"/>'
            )
        else:
            visuals += _visual('<sphere radius="0.03"/>', material="ujoint")
            collisions = _collision(f'<sphere radius="{_f(r_link)}"/>')
        xyz, _ = _constant_part(link)
        seg = np.array(xyz)
        if np.linalg.norm(seg) > 1e-9:
            mid = 0.5 * seg
            length = _f(float(np.linalg.norm(seg)))
            visuals += _visual(
                f'<cylinder radius="0.02" length="{length}"/>',
                mid,
                _rpy_aligning_z(seg),
                material="link",
            )
            collisions += _collision(
                f'<cylinder radius="{_f(r_link)}" length="{length}"/>', mid, _rpy_aligning_z(seg)
            )
        visuals += collisions
        out.append(link_xml(child, visuals))
        vmax = table.v_max[j - 1]
        out.append(
            f'  <joint name="joint_{j}" type="{axis_type}">\n'
            f'    <parent link="{parent}"/>\n'
            f'    <child link="{child}"/>\n'
            '    <origin xyz="0 0 0" rpy="0 0 0"/>\n'
            '    <axis xyz="0 0 1"/>\n'
            f'    <limit lower="{_f(link.q_min)}" upper="{_f(link.q_max)}" '
            f'velocity="{_f(vmax)}" effort="10"/>\n'
            "  </joint>\n"
        )
        frame = table.ee_frame if j == n else f"frame_{j + 1}"
        tip = ""
        if j == n:
            tip = _visual(
                '<cylinder radius="0.012" length="0.03"/>', (0, 0, -0.015), material="tip"
            )
            tip += _visual('<sphere radius="0.015"/>', material="tip")
            tip += _collision(f'<sphere radius="{_f(radii.tip)}"/>')
        out.append(link_xml(frame, tip))
        cxyz, crpy = _constant_part(link)
        out.append(
            f'  <joint name="dh_{j}" type="fixed">\n'
            f'    <parent link="{child}"/>\n'
            f'    <child link="{frame}"/>\n'
            f'    <origin xyz="{_vec(cxyz)}" rpy="{_vec(crpy)}"/>\n'
            "  </joint>\n"
        )
    out.append("</robot>\n")
    return "".join(out)


def write_urdf(table: DHTable | None = None, path: str | Path | None = None) -> Path:
    """Generate the URDF for `table` (CRAM by default) and write it to `path`."""
    table = table if table is not None else read_dh_table()
    path = Path(path) if path is not None else default_urdf_path()
    path.write_text(generate_urdf(table), encoding="utf-8")
    return path
