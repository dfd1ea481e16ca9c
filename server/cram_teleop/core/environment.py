"""Environments of fixed geometry for the confined space, and their data files.

An *environment* is a URDF of fixed links in the robot's base frame {1} (its root link is
{1}): each link's `<collision>` elements (box, cylinder, sphere; meshes STL/OBJ/DAE by file
path) are obstacles, and a link without geometry whose name starts with `inspection` is an
inspection point (a place the tip is meant to reach). Shipped environments are generated from
a small TOML data file (:func:`read_environment_spec`, :func:`generate_environment_urdf`), as
the robot's URDF is generated from its DH table. `core.collision` measures the arm's
clearance to one.

Units: metres; poses in the base frame {1}.
"""

from __future__ import annotations

import math
import tomllib
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, NamedTuple

import numpy as np
import pinocchio as pin

from cram_teleop.core import description
from cram_teleop.core.transforms import matrix_to_wxyz
from cram_teleop.errors import InvalidInput

__all__ = [
    "Environment",
    "EnvironmentSpec",
    "LoadedEnvironment",
    "Obstacle",
    "StartInCollision",
    "default_environments_dir",
    "environment_json",
    "generate_environment_urdf",
    "load_environment",
    "parse_environment",
    "read_environment_spec",
    "write_environment_urdf",
]

ShapeKind = Literal["box", "cylinder", "sphere", "mesh"]

_MM = 1e-3  # [m/mm]
_MESH_SUFFIXES = (".stl", ".obj", ".dae")
INSPECTION_PREFIX = "inspection"
"""An environment link without geometry whose name starts with this is an inspection point."""
EXTENT_M = 100.0
"""[m] the largest size and coordinate an environment URDF may give (each origin's xyz, each
shape's size, each obstacle's and inspection point's position in {1}): the robot reaches a
few metres; 1e308 m is finite yet overflows the geometry's arithmetic to inf and NaN."""
MAX_SHAPES = 256
"""The most `<collision>` elements an environment may have (the wing bay has 11): loading
takes time superlinear in their number (4000 spheres, 270 kB of URDF: minutes)."""
MAX_LINKS = 1024
"""The most links an environment may have (obstacles, inspection points, the root)."""


class StartInCollision(InvalidInput):
    """A start configuration whose clearance is below the allowed minimum."""


def default_environments_dir() -> Path:
    """Directory of the shipped environments (`robot_description/environments`)."""
    return description.robot_description_dir() / "environments"


# --- environment data file -> URDF ------------------------------------------------------


@dataclass(frozen=True)
class Obstacle:
    """One fixed primitive of an environment.

    Attributes:
        name: unique name (the URDF link's name).
        kind: "box", "cylinder", "sphere" or "mesh".
        size: box (x, y, z) edge lengths, cylinder (radius, length), sphere (radius,) [m];
            mesh (scale_x, scale_y, scale_z).
        T_base_obstacle: pose of the shape's frame in the base frame {1}, (4, 4), read-only.
            A cylinder's axis is its frame's z axis.
        mesh_path: the mesh file for kind "mesh", else None.
        mesh_vertices: kind "mesh": the triangles' corners in the shape's frame, scale
            applied (the mesh the checker measures, as Pinocchio loaded it) [m], (n, 3),
            read-only; else None.
        mesh_faces: kind "mesh": each triangle's corners (rows of `mesh_vertices`), (m, 3),
            read-only; else None.
    """

    name: str
    kind: ShapeKind
    size: tuple[float, ...]
    T_base_obstacle: np.ndarray
    mesh_path: str | None = None
    mesh_vertices: np.ndarray | None = field(default=None, repr=False, compare=False)
    mesh_faces: np.ndarray | None = field(default=None, repr=False, compare=False)


@dataclass(frozen=True)
class EnvironmentSpec:
    """An environment as written in its data file (SI units, frame {1}).

    Attributes:
        name: environment name (the URDF's robot name).
        description: one line for people.
        obstacles: the primitives (box, cylinder, sphere).
        inspection_points: name -> position in the base frame [m], (3,).
    """

    name: str
    description: str
    obstacles: tuple[Obstacle, ...]
    inspection_points: dict[str, tuple[float, float, float]]


def _rpy_matrix(rpy) -> np.ndarray:
    return pin.rpy.rpyToMatrix(*map(float, rpy))


def _pose(xyz, rpy) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = _rpy_matrix(rpy)
    T[:3, 3] = np.asarray(xyz, dtype=float)
    T.setflags(write=False)
    return T


def _numbers(value, count: int, where: str, positive: bool = False) -> tuple[float, ...]:
    if (
        not isinstance(value, list)
        or len(value) != count
        or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in value)
    ):
        raise InvalidInput(f"{where}: expected {count} numbers, got {value!r}")
    out = tuple(float(v) for v in value)
    if not all(math.isfinite(v) for v in out):
        raise InvalidInput(f"{where}: must be finite, got {value!r}")
    if positive and not all(v > 0 for v in out):
        raise InvalidInput(f"{where}: must be > 0, got {value!r}")
    return out


def read_environment_spec(path: str | Path) -> EnvironmentSpec:
    """Read an environment data file (TOML, millimetres and radians, frame {1}).

    The format: `[environment]` with `name` and `description`; `[[box]]` (`size_mm`: 3
    edges), `[[cylinder]]` (`radius_mm`, `length_mm`, axis along the shape's z) and
    `[[sphere]]` (`radius_mm`), each with `name`, `xyz_mm` (the centre) and optional `rpy`
    [rad]; `[[inspection_point]]` with `name` and `xyz_mm`.

    Raises:
        InvalidInput: a section or field is missing or malformed, a size is not finite and
            positive, or a name is used twice.
    """
    path = Path(path)
    try:
        with path.open("rb") as f:
            raw = tomllib.load(f)
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise InvalidInput(f"{path.name}: cannot read: {exc}") from exc
    head = raw.get("environment")
    if not isinstance(head, dict) or not isinstance(head.get("name"), str):
        raise InvalidInput(f"{path.name}: needs [environment] with a name")
    obstacles: list[Obstacle] = []
    names: set[str] = set()

    def claim(name, where: str) -> str:
        if not isinstance(name, str) or not name:
            raise InvalidInput(f"{where}: needs a name")
        if name in names:
            raise InvalidInput(f"{where}: the name {name!r} is used twice")
        names.add(name)
        return name

    for kind in ("box", "cylinder", "sphere"):
        for i, row in enumerate(raw.get(kind, [])):
            where = f"{path.name} [[{kind}]] {i + 1}"
            name = claim(row.get("name"), where)
            where = f"{path.name} {kind} {name!r}"
            if kind == "box":
                size = _numbers(row.get("size_mm"), 3, f"{where} size_mm", positive=True)
            elif kind == "cylinder":
                size = _numbers(
                    [row.get("radius_mm"), row.get("length_mm")],
                    2,
                    f"{where} radius_mm, length_mm",
                    positive=True,
                )
            else:
                size = _numbers([row.get("radius_mm")], 1, f"{where} radius_mm", positive=True)
            xyz = _numbers(row.get("xyz_mm"), 3, f"{where} xyz_mm")
            rpy = _numbers(row.get("rpy", [0.0, 0.0, 0.0]), 3, f"{where} rpy")
            obstacles.append(
                Obstacle(
                    name=name,
                    kind=kind,
                    size=tuple(s * _MM for s in size),
                    T_base_obstacle=_pose([x * _MM for x in xyz], rpy),
                )
            )
    points = {}
    for i, row in enumerate(raw.get("inspection_point", [])):
        name = claim(row.get("name"), f"{path.name} [[inspection_point]] {i + 1}")
        if not name.startswith(INSPECTION_PREFIX):
            raise InvalidInput(
                f"{path.name} inspection point {name!r}: the name must start with "
                f"{INSPECTION_PREFIX!r}"
            )
        xyz = _numbers(row.get("xyz_mm"), 3, f"{path.name} inspection point {name!r} xyz_mm")
        points[name] = tuple(x * _MM for x in xyz)
    if not obstacles:
        raise InvalidInput(f"{path.name}: no box, cylinder or sphere")
    return EnvironmentSpec(
        name=head["name"],
        description=str(head.get("description", "")),
        obstacles=tuple(obstacles),
        inspection_points=points,
    )


def _geometry_xml(ob: Obstacle) -> str:
    f = description._f
    if ob.kind == "box":
        return f'<box size="{" ".join(f(s) for s in ob.size)}"/>'
    if ob.kind == "cylinder":
        return f'<cylinder radius="{f(ob.size[0])}" length="{f(ob.size[1])}"/>'
    return f'<sphere radius="{f(ob.size[0])}"/>'


def generate_environment_urdf(spec: EnvironmentSpec) -> str:
    """URDF text of an environment: a root link (the base frame {1}) and one fixed link per
    obstacle (a `<visual>` and a `<collision>` of the same shape) and per inspection point
    (no geometry), each placed by its fixed joint.
    """
    vec = description._vec
    root = f"{spec.name}_base"
    out = [
        '<?xml version="1.0"?>\n',
        "<!-- Generated by cram_teleop.core.collision from its data file: do not edit. -->\n",
        f"<!-- {spec.description} -->\n" if spec.description else "",
        f'<robot name="{spec.name}">\n',
        '  <material name="obstacle"><color rgba="0.55 0.6 0.7 0.35"/></material>\n',
        f'  <link name="{root}"/>\n',
    ]

    def fixed(child: str, T: np.ndarray) -> str:
        rpy = pin.rpy.matrixToRpy(T[:3, :3])
        return (
            f'  <joint name="{child}_joint" type="fixed">\n'
            f'    <parent link="{root}"/>\n'
            f'    <child link="{child}"/>\n'
            f'    <origin xyz="{vec(T[:3, 3])}" rpy="{vec(rpy)}"/>\n'
            "  </joint>\n"
        )

    for ob in spec.obstacles:
        geom = _geometry_xml(ob)
        out.append(
            f'  <link name="{ob.name}">\n'
            f'    <visual><geometry>{geom}</geometry><material name="obstacle"/></visual>\n'
            f"    <collision><geometry>{geom}</geometry></collision>\n"
            "  </link>\n"
        )
        out.append(fixed(ob.name, ob.T_base_obstacle))
    for name, xyz in spec.inspection_points.items():
        out.append(f'  <link name="{name}"/>\n')
        out.append(fixed(name, _pose(xyz, (0.0, 0.0, 0.0))))
    out.append("</robot>\n")
    return "".join(out)


def write_environment_urdf(spec_path: str | Path, urdf_path: str | Path | None = None) -> Path:
    """Generate the URDF of an environment data file; beside it (same stem) when no path."""
    spec_path = Path(spec_path)
    urdf_path = Path(urdf_path) if urdf_path is not None else spec_path.with_suffix(".urdf")
    urdf_path.write_text(
        generate_environment_urdf(read_environment_spec(spec_path)), encoding="utf-8"
    )
    return urdf_path


# --- loading an environment URDF --------------------------------------------------------


@dataclass(frozen=True)
class Environment:
    """A loaded, validated environment.

    Attributes:
        name: the URDF's robot name.
        obstacles: the obstacles, in the URDF's order.
        inspection_points: name -> position in the base frame [m], (3,), read-only.
        geometry: Pinocchio's collision `GeometryModel` of the environment (every object on
            the universe joint, placements in the base frame); not to be modified.
        urdf: the URDF text it was parsed from (`parse_environment` of it gives it again; a
            session recording keeps it).
    """

    name: str
    obstacles: tuple[Obstacle, ...]
    inspection_points: dict[str, np.ndarray]
    geometry: pin.GeometryModel
    urdf: str | None = None


class LoadedEnvironment(NamedTuple):
    """An environment in force, and where it came from.

    Attributes:
        environment: the environment.
        source: its file's name, or "api" (given through `PUT /api/v1/environment`).
    """

    environment: Environment
    source: str


def environment_json(loaded: LoadedEnvironment | None) -> dict:
    """The JSON description of an environment (`GET /api/v1/environment`, the scene).

    ``{"name", "source", "obstacles": [{"name", "type", "size", "pose": {"position",
    "wxyz"}}], "inspection_points": [{"name", "position"}]}``; without one, ``{"name": None,
    "source": None, "obstacles": [], "inspection_points": []}``. Sizes as `Obstacle.size`
    [m]; poses in the base frame {1} (a cylinder's axis is its frame's z axis).
    """
    if loaded is None:
        return {"name": None, "source": None, "obstacles": [], "inspection_points": []}
    env = loaded.environment
    obstacles = [
        {
            "name": ob.name,
            "type": ob.kind,
            "size": [float(v) for v in ob.size],
            "pose": {
                "position": [float(v) for v in ob.T_base_obstacle[:3, 3]],
                "wxyz": [float(v) for v in matrix_to_wxyz(ob.T_base_obstacle[:3, :3])],
            },
        }
        for ob in env.obstacles
    ]
    points = [
        {"name": name, "position": [float(v) for v in p]}
        for name, p in env.inspection_points.items()
    ]
    return {
        "name": env.name,
        "source": loaded.source,
        "obstacles": obstacles,
        "inspection_points": points,
    }


def _floats(
    text: str | None, count: int, where: str, default: str | None = None, bound: float = math.inf
) -> list[float]:
    """`count` finite numbers of at most `bound` in magnitude, from a URDF attribute."""
    text = default if text is None else text
    if text is None:
        raise InvalidInput(f"{where}: missing")
    try:
        values = [float(v) for v in text.split()]
    except ValueError as exc:
        raise InvalidInput(f"{where}: expected {count} numbers, got {text!r}") from exc
    if len(values) != count:
        raise InvalidInput(f"{where}: expected {count} numbers, got {text!r}")
    if not all(math.isfinite(v) for v in values):
        raise InvalidInput(f"{where}: must be finite, got {text!r}")
    if not all(abs(v) <= bound for v in values):
        raise InvalidInput(f"{where}: must be at most {bound:g} m in magnitude, got {text!r}")
    return values


def _check_extent(p_base: np.ndarray, where: str) -> None:
    """A position in {1} [m] within `EXTENT_M` (chained origins add up)."""
    if not np.all(np.abs(p_base) <= EXTENT_M):  # NaN fails too
        raise InvalidInput(
            f"{where}: placed at {np.round(p_base, 3).tolist()} m in the base frame; every "
            f"coordinate must be at most {EXTENT_M:g} m in magnitude"
        )


def _check_shape(geometry: ET.Element, where: str, base_dir: Path | None, allow_meshes: bool):
    """Validate one `<geometry>`; returns (kind, size, mesh path or None)."""
    shapes = list(geometry)
    if len(shapes) != 1:
        raise InvalidInput(f"{where}: <geometry> must hold exactly one shape")
    shape = shapes[0]
    kind = shape.tag

    def positive(attr: str, count: int = 1) -> list[float]:
        values = _floats(shape.get(attr), count, f"{where} {kind} {attr}", bound=EXTENT_M)
        if not all(v > 0 for v in values):
            raise InvalidInput(f"{where} {kind} {attr}: must be > 0, got {shape.get(attr)!r}")
        return values

    if kind == "box":
        return kind, tuple(positive("size", 3)), None
    if kind == "cylinder":
        return kind, (positive("radius")[0], positive("length")[0]), None
    if kind == "sphere":
        return kind, (positive("radius")[0],), None
    if kind == "mesh":
        if not allow_meshes:
            raise InvalidInput(f"{where}: meshes are not accepted here (primitives only)")
        filename = shape.get("filename")
        if not filename:
            raise InvalidInput(f"{where}: <mesh> needs a filename")
        if "://" in filename:
            raise InvalidInput(f"{where}: mesh {filename!r}: only plain file paths are accepted")
        if Path(filename).suffix.lower() not in _MESH_SUFFIXES:
            raise InvalidInput(f"{where}: mesh {filename!r}: expected an STL, OBJ or DAE file")
        path = Path(filename)
        if not path.is_absolute():
            if base_dir is None:
                raise InvalidInput(f"{where}: mesh {filename!r}: a relative path needs a file")
            path = base_dir / path
        if not path.is_file():
            raise InvalidInput(f"{where}: mesh file not found: {filename}")
        scale = _floats(shape.get("scale"), 3, f"{where} mesh scale", default="1 1 1")
        if not all(v > 0 for v in scale):
            raise InvalidInput(f"{where}: mesh scale must be > 0")
        return kind, tuple(scale), str(path)
    raise InvalidInput(f"{where}: unknown shape <{kind}>; expected box, cylinder, sphere or mesh")


def parse_environment(
    urdf_text: str,
    *,
    source: str = "environment URDF",
    base_dir: str | Path | None = None,
    allow_meshes: bool = True,
) -> Environment:
    """Validate and load an environment from URDF text.

    Args:
        urdf_text: the URDF.
        source: what to call it in error messages (a file name).
        base_dir: directory that relative mesh paths are resolved against (None: none allowed).
        allow_meshes: False accepts primitives only.

    Returns:
        The environment.

    Raises:
        InvalidInput: the text is not well-formed XML or not a URDF, it has more than
            `MAX_LINKS` links or `MAX_SHAPES` collision elements, a joint is not fixed, a
            shape is unknown or has a non-finite or non-positive size, a size or position
            exceeds `EXTENT_M`, a mesh file is missing, two obstacles share a name, or
            Pinocchio rejects it.
    """
    base = Path(base_dir) if base_dir is not None else None
    try:
        root = ET.fromstring(urdf_text)
    except ET.ParseError as exc:
        raise InvalidInput(f"{source}: malformed XML: {exc}") from exc
    if root.tag != "robot" or not root.get("name"):
        raise InvalidInput(f"{source}: the root element must be <robot name=...>")
    n_links, n_shapes = len(root.findall("link")), len(root.findall("link/collision"))
    if n_links > MAX_LINKS or n_shapes > MAX_SHAPES:
        raise InvalidInput(
            f"{source}: {n_links} links and {n_shapes} <collision> elements; at most "
            f"{MAX_LINKS} links and {MAX_SHAPES} collision elements"
        )
    for joint in root.findall("joint"):
        if joint.get("type") != "fixed":
            raise InvalidInput(
                f"{source}: joint {joint.get('name')!r} is {joint.get('type')!r}; an "
                'environment is fixed (every joint must be type="fixed")'
            )
        origin = joint.find("origin")
        if origin is not None:
            where = f"{source} joint {joint.get('name')!r} origin"
            _floats(origin.get("xyz"), 3, f"{where} xyz", default="0 0 0", bound=EXTENT_M)
            _floats(origin.get("rpy"), 3, f"{where} rpy", default="0 0 0")
    shapes: list[tuple[str, str, tuple[float, ...], str | None]] = []  # link, kind, size, mesh
    for link in root.findall("link"):
        for i, col in enumerate(link.findall("collision")):
            where = f"{source} link {link.get('name')!r} collision {i}"
            origin = col.find("origin")
            if origin is not None:
                _floats(
                    origin.get("xyz"), 3, f"{where} origin xyz", default="0 0 0", bound=EXTENT_M
                )
                _floats(origin.get("rpy"), 3, f"{where} origin rpy", default="0 0 0")
            geometry = col.find("geometry")
            if geometry is None:
                raise InvalidInput(f"{where}: no <geometry>")
            shapes.append(
                (str(link.get("name")), *_check_shape(geometry, where, base, allow_meshes))
            )
    if not shapes:
        raise InvalidInput(f"{source}: no <collision> geometry")
    try:
        model = pin.buildModelFromXML(urdf_text)
        package_dirs = [str(base)] if base is not None else []
        geom = pin.buildGeomFromUrdfString(
            model, urdf_text, pin.COLLISION, package_dirs=package_dirs
        )
    except (RuntimeError, ValueError) as exc:
        raise InvalidInput(f"{source}: Pinocchio cannot load it: {exc}") from exc
    if geom.ngeoms != len(shapes):  # urdfdom drops an element it cannot parse, with a print
        raise InvalidInput(
            f"{source}: {len(shapes)} collision elements but {geom.ngeoms} were loaded; "
            "one is malformed"
        )
    by_link: dict[str, list[tuple[str, tuple[float, ...], str | None]]] = {}
    for link_name, kind, size, mesh in shapes:
        by_link.setdefault(link_name, []).append((kind, size, mesh))
    used: dict[str, int] = {}
    obstacles = []
    env_geom = pin.GeometryModel()
    for obj in geom.geometryObjects:  # Pinocchio's order: the tree's, link by link
        link_name = model.frames[obj.parentFrame].name
        i = used.get(link_name, 0)
        used[link_name] = i + 1
        if link_name not in by_link or i >= len(by_link[link_name]) or obj.parentJoint != 0:
            raise InvalidInput(f"{source}: geometry {obj.name!r} does not match its URDF link")
        kind, size, mesh = by_link[link_name][i]
        name = link_name if len(by_link[link_name]) == 1 else f"{link_name}_{i}"
        placement = obj.placement  # already relative to the universe joint
        _check_extent(placement.translation, f"{source} obstacle {name!r}")
        T = placement.homogeneous.copy()
        T.setflags(write=False)
        triangles = _triangles(obj.geometry) if kind == "mesh" else (None, None)
        obstacles.append(Obstacle(name, kind, size, T, mesh, *triangles))
        env_geom.addGeometryObject(pin.GeometryObject(name, 0, 0, placement, obj.geometry))
    geom_links = {s[0] for s in shapes}
    points = {}
    for fr in model.frames:
        if fr.type == pin.FrameType.BODY and fr.name.startswith(INSPECTION_PREFIX):
            if fr.name in geom_links:
                raise InvalidInput(f"{source}: inspection point {fr.name!r} has geometry")
            p = np.array(fr.placement.translation, dtype=float)
            _check_extent(p, f"{source} inspection point {fr.name!r}")
            p.setflags(write=False)
            points[fr.name] = p
    return Environment(
        name=str(root.get("name")),
        obstacles=tuple(obstacles),
        inspection_points=points,
        geometry=env_geom,
        urdf=urdf_text,
    )


def _triangles(bvh) -> tuple[np.ndarray, np.ndarray]:
    """A loaded mesh's (vertices [m] (n, 3), faces (m, 3)), read-only: coal's BVH model of
    it (scale applied by the loader), one Python call per triangle (coal gives no array)."""
    vertices = np.array(bvh.vertices(), dtype=float).reshape(-1, 3)
    faces = np.array(
        [[t[0], t[1], t[2]] for t in map(bvh.tri_indices, range(bvh.num_tris))], dtype=np.int32
    ).reshape(-1, 3)
    vertices.setflags(write=False)
    faces.setflags(write=False)
    return vertices, faces


def load_environment(path: str | Path, *, allow_meshes: bool = True) -> Environment:
    """Validate and load an environment URDF file (relative mesh paths: from its directory).

    Raises:
        InvalidInput: the file cannot be read, or as :func:`parse_environment`; the message
            names the file.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InvalidInput(f"environment {path}: cannot read: {exc}") from exc
    return parse_environment(
        text, source=f"environment {path.name}", base_dir=path.parent, allow_meshes=allow_meshes
    )


# --- the broad phase ------------------------------------------------------------------
