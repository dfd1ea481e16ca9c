"""The collision model, environments and the clearance: closed forms, finite differences,
bad input, and the shipped wing bay."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from tiny_robots import SLIDER

from cram_teleop.core import collision, description
from cram_teleop.core.collision import CollisionChecker, StartInCollision
from cram_teleop.core.configurations import cram_configurations
from cram_teleop.core.robot import load_robot
from cram_teleop.errors import InvalidInput

HOME = np.array(cram_configurations().q("home"))
BAY_TOML = description.robot_description_dir() / "environments" / "wing_bay.toml"
BAY_URDF = BAY_TOML.with_suffix(".urdf")


# --- the robot's collision model encloses its visuals -----------------------------------


def _surface_points(geom, rng: np.random.Generator, count: int = 400) -> np.ndarray:
    """Points on the surface of a box / sphere / cylinder, in its own frame (independent of
    coal's distance code): corners, edges and random surface samples."""
    if isinstance(geom, pin.coal.Box):
        h = np.array(geom.halfSide)
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        pts = rng.uniform(-1, 1, size=(count, 3))
        axis = rng.integers(0, 3, size=count)
        pts[np.arange(count), axis] = rng.choice([-1.0, 1.0], size=count)
        return np.vstack([corners, pts]) * h
    if isinstance(geom, pin.coal.Sphere):
        v = rng.normal(size=(count, 3))
        return geom.radius * v / np.linalg.norm(v, axis=1, keepdims=True)
    if isinstance(geom, pin.coal.Cylinder):
        phi = rng.uniform(0, 2 * np.pi, size=count)
        z = rng.uniform(-geom.halfLength, geom.halfLength, size=count)
        rim = np.stack([np.cos(phi), np.sin(phi)], axis=1) * geom.radius
        side = np.column_stack([rim, z])
        caps = np.column_stack([rim, np.where(z > 0, geom.halfLength, -geom.halfLength)])
        return np.vstack([side, caps])
    raise AssertionError(f"unexpected visual shape {type(geom).__name__}")


def _inside(geom, p: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """Whether points p (k, 3), in the shape's frame, are inside it (closed, within tol)."""
    if isinstance(geom, pin.coal.Box):
        return np.all(np.abs(p) <= np.array(geom.halfSide) + tol, axis=1)
    if isinstance(geom, pin.coal.Sphere):
        return np.linalg.norm(p, axis=1) <= geom.radius + tol
    if isinstance(geom, pin.coal.Cylinder):
        return (np.abs(p[:, 2]) <= geom.halfLength + tol) & (
            np.hypot(p[:, 0], p[:, 1]) <= geom.radius + tol
        )
    raise AssertionError(f"unexpected collision shape {type(geom).__name__}")


def _uncovered(urdf_path: Path) -> list[str]:
    """Visual shapes with a surface point outside every collision shape of the same body."""
    model = pin.buildModelFromUrdf(str(urdf_path))
    visual = pin.buildGeomFromUrdf(model, str(urdf_path), pin.VISUAL)
    coll = pin.buildGeomFromUrdf(model, str(urdf_path), pin.COLLISION)
    rng = np.random.default_rng(7)
    bad = []
    for vis in visual.geometryObjects:
        local = _surface_points(vis.geometry, rng)
        in_joint = (vis.placement.rotation @ local.T).T + vis.placement.translation
        covered = np.zeros(len(local), dtype=bool)
        for col in coll.geometryObjects:
            if col.parentJoint != vis.parentJoint:
                continue
            M = col.placement
            in_col = (M.rotation.T @ (in_joint - M.translation).T).T
            covered |= _inside(col.geometry, in_col)
        if not covered.all():
            bad.append(f"{vis.name}: {np.count_nonzero(~covered)} points outside")
    return bad


def test_collision_geometry_encloses_every_visual_shape():
    assert _uncovered(description.default_urdf_path()) == []


def test_the_enclosure_check_fails_on_too_small_radii(tmp_path):
    table = description.read_dh_table()
    radii = description.read_collision_radii()
    small = description.CollisionRadii(
        rail=radii.rail,
        carriage=radii.carriage,
        carriage_length=radii.carriage_length,
        links=tuple([radii.links[0]] + [0.025] * (table.n - 1)),  # < the 30 mm joint spheres
        tip=radii.tip,
    )
    path = tmp_path / "small.urdf"
    path.write_text(description.generate_urdf(table, small), encoding="utf-8")
    bad = _uncovered(path)
    assert bad and all(name.startswith("link_") for name in bad)


def test_collision_radii_are_read_in_metres():
    radii = description.read_collision_radii()
    raw = tomllib.loads(description.default_collision_path().read_text(encoding="utf-8"))
    assert radii.links == pytest.approx([r * 1e-3 for r in raw["links"]["radius_mm"]])
    assert radii.rail == pytest.approx(raw["rail"]["width_mm"] * 1e-3)


@pytest.mark.parametrize("bad", ["0", "-5", "nan", "inf", '"big"'])
def test_collision_radii_reject_non_positive_or_non_finite(tmp_path, bad):
    text = description.default_collision_path().read_text(encoding="utf-8")
    path = tmp_path / "collision.toml"
    path.write_text(text.replace("radius_mm = 20", f"radius_mm = {bad}"), encoding="utf-8")
    with pytest.raises(description.RobotModelError, match=r"\[tip\] radius_mm"):
        description.read_collision_radii(path)


# --- the shipped environment --------------------------------------------------------------


def test_committed_wing_bay_matches_generator():
    generated = collision.generate_environment_urdf(collision.read_environment_spec(BAY_TOML))
    assert BAY_URDF.read_text(encoding="utf-8") == generated, "run `make urdf` to regenerate"


@pytest.fixture(scope="module")
def cram():
    return load_robot()


@pytest.fixture(scope="module")
def bay_checker(cram):
    return CollisionChecker(cram, collision.load_environment(BAY_URDF))


def test_home_is_collision_free_in_the_bay(bay_checker):
    c = bay_checker.check_start(HOME)
    assert c.min_m > 0.0


def test_every_inspection_point_is_reachable_without_contact(cram, bay_checker):
    spec = tomllib.loads(BAY_TOML.read_text(encoding="utf-8"))
    env = bay_checker.environment
    assert set(env.inspection_points) == {p["name"] for p in spec["inspection_point"]}
    for point in spec["inspection_point"]:
        q = np.array(point["witness_q"])
        assert np.all(q >= cram.limits.q_min) and np.all(q <= cram.limits.q_max)
        # the witness is written to 0.1 mrad: the tip moves by < 1.2 m x 12 x 5e-5 rad
        tip = cram.fk(q)[:3, 3]
        assert np.linalg.norm(tip - env.inspection_points[point["name"]]) < 1e-3
        assert bay_checker.clearance(q).min_m > 0.02, point["name"]


def test_straight_up_into_the_ceiling_reports_the_ceiling(bay_checker):
    q = np.zeros(12)
    q[0] = 1.3  # tip at 1.3 + 1.069 m, the ceiling's underside at 1.95 m
    c = bay_checker.clearance(q)
    assert c.min_m < 0.0
    assert c.pair[1] == "ceiling"
    # the deepest point of the ceiling pair: 0.069 + 0.02 (tip sphere) past 1.95 m at most
    assert c.min_m >= -(1.3 + 1.069 + 0.02 - 1.95) - 1e-6


def test_home_raised_into_the_floor_reports_the_floor_and_the_wall(bay_checker):
    q = HOME.copy()
    q[0] = 1.0  # the arm bends towards -x: it crosses the floor aft of the port, then x = -0.45 m
    c = bay_checker.clearance(q)
    assert c.min_m < 0.0
    hit = {d.other for d in bay_checker.distances(q, 0.0)}
    assert {"floor_aft", "wall_aft"} <= hit
    assert c.pair[1] in hit
    with pytest.raises(StartInCollision, match=c.pair[1]):
        bay_checker.check_start(q)


def test_broad_phase_gives_the_unfiltered_minimum(cram, bay_checker):
    rng = np.random.default_rng(11)
    for q in cram.random_q(rng, 60):
        all_d = bay_checker.distances_unfiltered(q)
        c = bay_checker.clearance(q)
        # GJK/EPA stop at a tolerance of about 1e-6 m: the two paths need not agree further
        assert c.min_m == pytest.approx(all_d.min(), abs=1e-5)
        near = bay_checker.distances(q, 0.05)
        expect = {bay_checker.pair_names[k] for k in np.flatnonzero(all_d < 0.05 - 1e-5)}
        got = {(d.link, d.other) for d in near}
        assert expect <= got


def test_self_pairs_skip_adjacent_bodies_only(cram):
    checker = CollisionChecker(cram, None)
    names = set(checker.pair_names)
    # consecutive bodies and bodies joined by zero-length links (the universal joints) touch
    assert ("link_3", "link_4") not in names and ("link_1", "link_3") not in names
    assert ("link_10", "link_12") not in names
    # bodies one segment apart can meet: checked
    assert ("link_3", "link_6") in names and ("frame_1", "link_5") in names
    # the rail and the first joint's sphere (the carriage carries it along the rail at a
    # constant 105 - 30 - 32 = 43 mm) is invariant: dropped
    assert ("frame_1", "link_2") not in names
    assert checker.clearance(HOME).min_m > 0.0


# --- closed forms on tiny robots ---------------------------------------------------------


ARM = """<?xml version="1.0"?>
<robot name="arm">
  <link name="base"/>
  <joint name="j1" type="revolute">
    <parent link="base"/><child link="l1"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" velocity="1" effort="1"/>
  </joint>
  <link name="l1"/>
  <joint name="j2" type="revolute">
    <parent link="l1"/><child link="l2"/><origin xyz="0.3 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" velocity="1" effort="1"/>
  </joint>
  <link name="l2">
    <collision><origin xyz="0.2 0 0"/><geometry><sphere radius="0.04"/></geometry></collision>
  </link>
  <joint name="ee" type="fixed"><parent link="l2"/><child link="tip"/>
    <origin xyz="0.2 0 0"/></joint>
  <link name="tip"/>
</robot>
"""


def _env(body: str, name: str = "env") -> str:
    return f'<?xml version="1.0"?>\n<robot name="{name}">\n  <link name="root"/>\n{body}</robot>\n'


def _fixed(link: str, shape: str, xyz: str = "0 0 0", rpy: str = "0 0 0") -> str:
    return (
        f'  <link name="{link}"><collision><geometry>{shape}</geometry></collision></link>\n'
        f'  <joint name="{link}_j" type="fixed"><parent link="root"/><child link="{link}"/>'
        f'<origin xyz="{xyz}" rpy="{rpy}"/></joint>\n'
    )


def _checker(tmp_path, robot_urdf: str, ee: str, env_urdf: str) -> CollisionChecker:
    path = tmp_path / "robot.urdf"
    path.write_text(robot_urdf, encoding="utf-8")
    robot = load_robot(path, ee)
    return CollisionChecker(robot, collision.parse_environment(env_urdf), urdf_path=path)


def test_sphere_against_a_box_wall_is_the_gap_minus_the_radius(tmp_path):
    wall = _fixed("wall", '<box size="0.1 2 2"/>', xyz="0.6 0 0")  # face at x = 0.55
    checker = _checker(tmp_path, SLIDER, "ball", _env(wall))
    for x in (-0.5, 0.0, 0.3, 0.49, 0.52):
        (d,) = checker.distances(np.array([x, 0.0]), gradients=True)
        assert d.distance_m == pytest.approx(0.55 - x - 0.05, abs=1e-9)
        assert (d.link, d.other, d.kind) == ("ball", "wall", "environment")
        centre = np.array([x, 0.1, 0.0])
        assert np.linalg.norm(d.p_link_base - centre) == pytest.approx(0.05, abs=1e-9)
        assert d.p_other_base[0] == pytest.approx(0.55, abs=1e-9)  # on the wall's face
        assert d.gradient == pytest.approx([-1.0, 0.0], abs=1e-9)  # d(distance)/dq
        c = checker.clearance(np.array([x, 0.0]))
        assert c.min_m == pytest.approx(d.distance_m, abs=1e-12)
        assert c.pair == ("ball", "wall")
        assert c.points_base == pytest.approx(np.array([d.p_link_base, d.p_other_base]))


def _write_unit_cube_obj(path: Path) -> None:
    """The cube [-0.5, 0.5]^3 as 12 triangles (an OBJ file)."""
    corners = [(x, y, z) for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)]
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    rows = [f"v {x} {y} {z}" for x, y, z in corners]
    for a, b, c, d in quads:
        rows += [f"f {a + 1} {b + 1} {c + 1}", f"f {a + 1} {c + 1} {d + 1}"]
    path.write_text("\n".join(rows) + "\n", encoding="utf-8")


def test_sphere_against_a_scaled_turned_mesh_wall_is_the_gap_minus_the_radius(tmp_path):
    _write_unit_cube_obj(tmp_path / "cube.obj")
    # Scaled to 2 x 0.1 x 2 m, then turned a quarter about z: 0.1 m along x, face at x = 0.55.
    wall = _fixed(
        "wall",
        '<mesh filename="cube.obj" scale="2 0.1 2"/>',
        xyz="0.6 0 0",
        rpy=f"0 0 {math.pi / 2}",
    )
    (tmp_path / "env.urdf").write_text(_env(wall), encoding="utf-8")
    robot_path = tmp_path / "robot.urdf"
    robot_path.write_text(SLIDER, encoding="utf-8")
    env = collision.load_environment(tmp_path / "env.urdf")
    checker = CollisionChecker(load_robot(robot_path, "ball"), env, urdf_path=robot_path)
    for x in (-0.5, 0.0, 0.3, 0.49):
        c = checker.clearance(np.array([x, 0.0]))
        # coal's sphere-triangle distance is exact up to its GJK tolerance (1e-6 by default)
        assert c.min_m == pytest.approx(0.55 - x - 0.05, abs=1e-6)
        assert c.pair == ("ball", "wall")
        assert c.points_base[1][0] == pytest.approx(0.55, abs=1e-6)  # on the wall's face


def test_penetration_is_negative_by_the_depth(tmp_path):
    wall = _fixed("wall", '<box size="0.1 2 2"/>', xyz="0.6 0 0")
    checker = _checker(tmp_path, SLIDER, "ball", _env(wall))
    c = checker.clearance(np.array([0.53, 0.0]))  # 30 mm into the wall
    assert c.min_m == pytest.approx(-0.03, abs=1e-6)
    with pytest.raises(StartInCollision, match="ball and wall"):
        checker.check_start(np.array([0.53, 0.0]))


def test_sphere_against_a_sphere_and_a_cylinder(tmp_path):
    ball = _fixed("ball_obstacle", '<sphere radius="0.1"/>', xyz="0 0.7 0")
    post = _fixed("post", '<cylinder radius="0.05" length="1"/>', xyz="-0.6 0 0")  # along z
    checker = _checker(tmp_path, ARM, "tip", _env(ball + post))
    for q in ([0.3, 0.4], [1.2, 0.2], [2.5, -0.7]):
        q = np.array(q)
        centre = np.array(
            [
                0.3 * math.cos(q[0]) + 0.2 * math.cos(q[0] + q[1]),
                0.3 * math.sin(q[0]) + 0.2 * math.sin(q[0] + q[1]),
                0.0,
            ]
        )
        by_name = {d.other: d for d in checker.distances(q)}
        ball_d = np.linalg.norm(centre - [0, 0.7, 0]) - 0.04 - 0.1
        post_d = math.hypot(centre[0] + 0.6, centre[1]) - 0.04 - 0.05
        assert by_name["ball_obstacle"].distance_m == pytest.approx(ball_d, abs=1e-6)
        assert by_name["post"].distance_m == pytest.approx(post_d, abs=1e-6)
        assert checker.clearance(q).min_m == pytest.approx(min(ball_d, post_d), abs=1e-6)


def test_distance_gradient_matches_finite_differences(tmp_path):
    wall = _fixed("wall", '<box size="2 0.1 1"/>', xyz="0 0.75 0", rpy="0 0 0.3")
    checker = _checker(tmp_path, ARM, "tip", _env(wall))
    h = 1e-6
    for q in ([0.6, 0.5], [1.0, -0.4], [0.2, 1.1]):
        q = np.array(q)
        (d,) = checker.distances(q, gradients=True)
        fd = np.empty(2)
        for i in range(2):
            e = np.zeros(2)
            e[i] = h
            fd[i] = (
                checker.distances(q + e)[0].distance_m - checker.distances(q - e)[0].distance_m
            ) / (2 * h)
        # sphere-box distances are exact; central differences are good to ~h^2 + 1e-16 / h
        assert d.gradient == pytest.approx(fd, abs=1e-7)
        assert np.linalg.norm(d.gradient) > 0.1


def test_cram_distance_gradients_match_finite_differences(cram, bay_checker):
    q = np.array(
        tomllib.loads(BAY_TOML.read_text(encoding="utf-8"))["inspection_point"][0]["witness_q"]
    )
    h = 1e-6
    # sphere-only bodies (the joint spheres, the tip): sphere-box distances are smooth; a
    # cylinder's flat cap against a face is not differentiable where they are parallel
    spheres = {"frame_13"} | {f"link_{j}" for j in (2, 4, 6, 8, 10, 11)}
    near = [
        d
        for d in bay_checker.distances(q, 0.3, gradients=True)
        if d.kind == "environment" and d.link in spheres
    ]
    assert len(near) >= 3
    for d in near[:4]:
        key = (d.link, d.other)
        fd = np.empty(12)
        for i in range(12):
            e = np.zeros(12)
            e[i] = h
            plus = {(x.link, x.other): x.distance_m for x in bay_checker.distances(q + e)}
            minus = {(x.link, x.other): x.distance_m for x in bay_checker.distances(q - e)}
            fd[i] = (plus[key] - minus[key]) / (2 * h)
        # sphere-box distances are exact: central differences are good to ~h^2 + 1e-16 / h
        assert d.gradient == pytest.approx(fd, abs=1e-7)


# --- bad input ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("<robot name='x'><link name='a'>", "malformed XML"),
        (_env(_fixed("w", '<box size="1 nan 1"/>')), "must be finite"),
        (_env(_fixed("w", '<box size="1 0 1"/>')), "must be > 0"),
        (_env(_fixed("w", '<sphere radius="-0.1"/>')), "must be > 0"),
        (_env(_fixed("w", '<cylinder radius="0.1"/>')), "length: missing"),
        (_env(_fixed("w", '<capsule radius="0.1" length="1"/>')), "unknown shape <capsule>"),
        (_env(_fixed("w", '<mesh filename="no_such.stl"/>')), "relative path needs a file"),
        (_env(_fixed("w", '<mesh filename="/no/such/bay.stl"/>')), "mesh file not found"),
        (_env(_fixed("w", '<box size="1 1 1"/>', xyz="0 inf 0")), "origin xyz: must be finite"),
        (_env(""), "no <collision> geometry"),
        ("<sdf/>", "root element must be <robot"),
    ],
)
def test_bad_environments_are_rejected_with_the_reason(text, match):
    with pytest.raises(InvalidInput, match=match):
        collision.parse_environment(text)


def test_a_moving_joint_in_an_environment_is_rejected():
    text = _env(_fixed("w", '<box size="1 1 1"/>').replace('type="fixed"', 'type="revolute"'))
    with pytest.raises(InvalidInput, match="every joint must be"):
        collision.parse_environment(text)


def test_meshes_can_be_refused_and_missing_files_are_named(tmp_path):
    text = _env(_fixed("w", '<mesh filename="part.stl"/>'))
    with pytest.raises(InvalidInput, match="primitives only"):
        collision.parse_environment(text, allow_meshes=False)
    path = tmp_path / "env.urdf"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(InvalidInput, match=r"env.urdf.*mesh file not found: part.stl"):
        collision.load_environment(path)


def test_an_obstacle_through_the_rail_is_rejected(cram):
    env = collision.parse_environment(_env(_fixed("post", '<box size="0.2 0.2 0.2"/>')))
    with pytest.raises(InvalidInput, match="post.*overlaps the robot's fixed 'frame_1'"):
        CollisionChecker(cram, env)


def test_an_obstacle_named_as_a_robot_link_is_rejected(cram):
    env = collision.parse_environment(_env(_fixed("link_3", '<box size="0.1 0.1 0.1"/>', "2 2 2")))
    with pytest.raises(InvalidInput, match="name of a robot link"):
        CollisionChecker(cram, env)


@pytest.mark.parametrize(
    ("old", "new", "match"),
    [
        ("size_mm = [12, 400, 550]", "size_mm = [12, -400, 550]", "rib_aft.*must be > 0"),
        ("size_mm = [12, 400, 550]", "size_mm = [12, nan, 550]", "rib_aft.*must be finite"),
        ('name = "rib_fore"', 'name = "rib_aft"', "used twice"),
    ],
)
def test_bad_environment_data_files_are_rejected(tmp_path, old, new, match):
    path = tmp_path / "bay.toml"
    path.write_text(BAY_TOML.read_text(encoding="utf-8").replace(old, new, 1), encoding="utf-8")
    with pytest.raises(InvalidInput, match=match):
        collision.read_environment_spec(path)
