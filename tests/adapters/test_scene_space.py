"""The confined space in the viser scene, in-process against the fake port: the environment's
geometry, the closest pair's line and its colour, the clearance gauge, the badge's hint."""

from __future__ import annotations

import time

import numpy as np
import pytest

from cram_teleop.adapters.scene import HOME_Q, SceneServer, panel
from cram_teleop.adapters.scene.space_view import (
    AT_SECURITY_RGB,
    FAR_RGB,
    NEAR_RGB,
    OBSTACLE_OPACITY,
    OBSTACLE_RGB,
    clearance_rgb,
)
from cram_teleop.control.lease import ControlLease
from cram_teleop.control.status import StatusCode
from cram_teleop.core import description
from cram_teleop.core.environment import LoadedEnvironment, load_environment, parse_environment
from cram_teleop.core.robot import load_robot
from cram_teleop.testing import free_port

BAY = description.robot_description_dir() / "environments" / "wing_bay.urdf"
D_I, D_S = 0.05, 0.005  # the fake port's configuration (tests/adapters/conftest.py)
POINTS = [[0.1, 0.2, 1.3], [0.1, 0.2, 1.35]]
BALL = (
    '<?xml version="1.0"?>\n<robot name="ball">\n  <link name="root"/>\n'
    '  <link name="ball"><collision><geometry><sphere radius="0.1"/></geometry></collision>'
    '</link>\n  <joint name="ball_j" type="fixed"><parent link="root"/><child link="ball"/>'
    '<origin xyz="0 0 3"/></joint>\n</robot>\n'
)


def wait_until(pred, timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return bool(pred())


def clearance(min_m: float) -> dict:
    return {"min_m": min_m, "pair": ["link_9", "ceiling"], "points": POINTS}


@pytest.fixture
def port(scene_fake_port):
    scene_fake_port.environment = LoadedEnvironment(load_environment(BAY), BAY.name)
    return scene_fake_port


@pytest.fixture
def scene(port, scene_raw_client):
    port.push(port.make_status(HOME_Q, environment="wing_bay", clearance=clearance(0.1)))
    s = SceneServer(port, ControlLease(idle_timeout_s=0.5), load_robot(), port=free_port())
    s.start()
    scene_raw_client(s.port).owner()  # frames are drawn while someone watches
    assert s.wait_clients(1, 10)
    yield s
    s.stop()


def test_every_obstacle_of_the_environment_has_a_handle(scene, port):
    names = {ob.name for ob in port.environment.environment.obstacles}
    assert wait_until(lambda: set(scene.space.obstacles) == names)
    ceiling = next(o for o in port.environment.environment.obstacles if o.name == "ceiling")
    h = scene.space.obstacles["ceiling"]
    np.testing.assert_allclose(h.dimensions, ceiling.size)
    np.testing.assert_allclose(h.position, ceiling.T_base_obstacle[:3, 3])
    assert 0.0 < h.opacity < 1.0  # translucent


# A tetrahedron (file units), its faces wound outward, for the mesh obstacle.
TET_V = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
TET_F = [(0, 2, 1), (0, 1, 3), (0, 3, 2), (1, 2, 3)]
SCALE = (0.1, 0.2, 0.3)
JOINT_XYZ, JOINT_RPY = (0.4, -0.2, 1.1), (0.0, 0.0, 0.6)  # the link's fixed joint
COL_XYZ, COL_RPY = (0.05, 0.02, -0.1), (0.3, -0.4, 0.2)  # the <collision> origin


def _write_mesh(path, fmt: str) -> None:
    if fmt == "obj":
        rows = [f"v {x} {y} {z}" for x, y, z in TET_V] + [
            f"f {a + 1} {b + 1} {c + 1}" for a, b, c in TET_F
        ]
    else:  # ASCII STL: each facet lists its corners
        rows = ["solid tet"]
        for face in TET_F:
            rows += ["facet normal 0 0 0", "outer loop"]
            rows += [f"vertex {x} {y} {z}" for x, y, z in TET_V[list(face)]]
            rows += ["endloop", "endfacet"]
        rows.append("endsolid tet")
    path.write_text("\n".join(rows) + "\n", encoding="utf-8")


def _rotation(rpy) -> np.ndarray:
    """URDF's rpy: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = rpy
    rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    return rz @ ry @ rx


def _quat_matrix(wxyz) -> np.ndarray:
    w, x, y, z = np.asarray(wxyz, dtype=float) / np.linalg.norm(wxyz)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


@pytest.mark.parametrize("fmt", ["obj", "stl"])
def test_a_mesh_of_the_start_up_file_is_drawn_scaled_at_its_urdf_pose(scene, port, tmp_path, fmt):
    _write_mesh(tmp_path / f"tet.{fmt}", fmt)
    v3 = " ".join
    (tmp_path / "env.urdf").write_text(
        '<?xml version="1.0"?>\n<robot name="tet_env">\n  <link name="root"/>\n'
        '  <link name="tet"><collision>'
        f'<origin xyz="{v3(map(str, COL_XYZ))}" rpy="{v3(map(str, COL_RPY))}"/>'
        f'<geometry><mesh filename="tet.{fmt}" scale="{v3(map(str, SCALE))}"/></geometry>'
        "</collision></link>\n"
        '  <joint name="tet_j" type="fixed"><parent link="root"/><child link="tet"/>'
        f'<origin xyz="{v3(map(str, JOINT_XYZ))}" rpy="{v3(map(str, JOINT_RPY))}"/></joint>\n'
        "</robot>\n",
        encoding="utf-8",
    )
    port.environment = LoadedEnvironment(load_environment(tmp_path / "env.urdf"), "env.urdf")
    port.push(port.make_status(HOME_Q, environment="tet_env", clearance=clearance(0.2)))
    assert wait_until(lambda: set(scene.space.obstacles) == {"tet"})
    h = scene.space.obstacles["tet"]
    # The closed form: base <- joint origin <- collision origin <- scale <- file vertex.
    R_joint, R_col = _rotation(JOINT_RPY), _rotation(COL_RPY)
    p_base = np.asarray(JOINT_XYZ) + R_joint @ np.asarray(COL_XYZ)
    expected = (R_joint @ R_col @ (TET_V * SCALE).T).T + p_base
    drawn = (_quat_matrix(h.wxyz) @ np.asarray(h.vertices, dtype=float).T).T + h.position
    # float32 vertices and pose of metre-sized values: rounding below 1e-6 m.
    gaps = np.linalg.norm(drawn[:, None, :] - expected[None, :, :], axis=2)  # (drawn, file)
    nearest = gaps.argmin(axis=1)
    assert np.all(gaps.min(axis=1) < 1e-6)  # every drawn corner is a file corner, placed
    assert set(nearest) == set(range(len(TET_V)))  # and every file corner is drawn
    faces = {frozenset(nearest[list(f)]) for f in np.asarray(h.faces)}
    assert faces == {frozenset(f) for f in TET_F}
    assert h.color == OBSTACLE_RGB and h.opacity == OBSTACLE_OPACITY  # as the primitives
    assert "not drawn" not in scene.space.gauge.content


def test_a_new_environment_is_drawn_in_place_of_the_old(scene, port):
    assert wait_until(lambda: "ceiling" in scene.space.obstacles)
    port.environment = LoadedEnvironment(parse_environment(BALL), "api")
    port.push(port.make_status(HOME_Q, environment="ball", clearance=clearance(0.2)))
    assert wait_until(lambda: set(scene.space.obstacles) == {"ball"})
    port.environment = None
    port.push(port.make_status(HOME_Q, clearance=None))
    assert wait_until(lambda: scene.space.obstacles == {})
    assert wait_until(lambda: not scene.space.pair_line.visible)


@pytest.mark.parametrize(
    ("min_m", "rgb"),
    [(0.1, FAR_RGB), (0.03, NEAR_RGB), (0.004, AT_SECURITY_RGB)],
)
def test_the_pair_line_joins_the_closest_points_coloured_by_the_clearance(scene, port, min_m, rgb):
    port.push(port.make_status(HOME_Q, environment="wing_bay", clearance=clearance(min_m)))

    def drawn() -> bool:
        line = scene.space.pair_line
        return bool(line.visible) and tuple(np.asarray(line.colors)[0, 0]) == rgb

    assert wait_until(drawn)
    np.testing.assert_allclose(
        np.asarray(scene.space.pair_line.points).reshape(2, 3), POINTS, atol=1e-6
    )  # float32: within 1e-6 m of metres-sized coordinates
    assert f"{min_m * 1e3:.1f} mm" in scene.space.gauge.content


def test_the_colour_thresholds_are_d_i_and_d_s():
    assert clearance_rgb(D_I + 1e-9, D_I, D_S) == FAR_RGB
    assert clearance_rgb(D_I, D_I, D_S) == NEAR_RGB
    assert clearance_rgb(D_S + 1e-9, D_I, D_S) == NEAR_RGB
    assert clearance_rgb(D_S, D_I, D_S) == AT_SECURITY_RGB


def test_the_gauge_says_when_there_is_no_environment(scene, port):
    port.environment = None
    port.push(port.make_status(HOME_Q, clearance=None))
    assert wait_until(lambda: "no environment loaded" in scene.space.gauge.content)


def _clearance_trace(scene) -> tuple[np.ndarray, ...]:
    return scene.charts.clearance_series(time.monotonic())


def test_the_clearance_chart_traces_the_status_clearance_in_mm_with_d_s_and_d_i(scene, port):
    port.push(port.make_status(HOME_Q, environment="wing_bay", clearance=clearance(0.0123)))

    def sampled() -> bool:
        mm = _clearance_trace(scene)[1]
        return mm.size > 0 and bool(np.isclose(mm[-1], 12.3))

    assert wait_until(sampled)  # samples at 10 Hz: within 5 s many times over
    t, _, d_s, d_i = _clearance_trace(scene)
    assert np.all(t <= 0.0)  # seconds before now, as the other charts
    np.testing.assert_allclose([d_s[-1], d_i[-1]], [D_S * 1e3, D_I * 1e3])


def test_the_clearance_chart_is_empty_without_an_environment(scene, port):
    assert wait_until(lambda: _clearance_trace(scene)[1].size > 0)  # the bay: sampled
    port.environment = None
    port.push(port.make_status(HOME_Q, clearance=None))
    assert wait_until(lambda: all(a.size == 0 for a in _clearance_trace(scene)))


@pytest.mark.parametrize(
    ("code", "says"),
    [(StatusCode.NEAR_COLLISION, "slowed"), (StatusCode.COLLISION_STOP, "held")],
)
def test_the_badge_hint_names_the_pair(scene_fake_port, code, says):
    st = scene_fake_port.make_status(HOME_Q, code=code.value, clearance=clearance(0.012))
    scales = panel.GaugeScales(
        hmmi=1.0, yoshikawa=1.0, lambda_max=0.02, threshold=0.1, damping="whim"
    )
    text = panel.gauges_html(st, st["measures"], scales)
    assert says in text and "link_9 – ceiling at 12.0 mm" in text


def test_the_damper_tunables_are_in_the_tuning_tab(scene):
    keys = set(scene._tuning.fields)
    assert {"influence_distance_m", "security_distance_m", "damper_gain"} <= keys
