"""`GET`, `PUT` and `DELETE /api/v1/environment` in-process (TestClient), against the fake
controller bus of `test_api.py`; the same against a real `serve` is in
`test_api_environment_e2e.py`."""

from __future__ import annotations

import numpy as np
import pytest
from fastapi.testclient import TestClient
from test_api import AUTH, TOKEN, FakeController

from cram_teleop.adapters.api import create_app
from cram_teleop.adapters.api.routes_environment import MAX_URDF_BYTES
from cram_teleop.control.lease import ControlLease
from cram_teleop.core import description
from cram_teleop.core.environment import (
    LoadedEnvironment,
    load_environment,
    read_environment_spec,
)
from cram_teleop.core.robot import load_robot

ENVIRONMENTS = description.robot_description_dir() / "environments"
BAY_URDF = ENVIRONMENTS / "wing_bay.urdf"
BAY_TOML = ENVIRONMENTS / "wing_bay.toml"
XML = {**AUTH, "Content-Type": "application/xml"}


def env_urdf(body: str, name: str = "test_env") -> str:
    return f'<?xml version="1.0"?>\n<robot name="{name}">\n  <link name="root"/>\n{body}</robot>\n'


def obstacle(shape: str, xyz: str = "0 0 3", name: str = "thing") -> str:
    return (
        f'  <link name="{name}"><collision><geometry>{shape}</geometry></collision></link>\n'
        f'  <joint name="{name}_j" type="fixed"><parent link="root"/><child link="{name}"/>'
        f'<origin xyz="{xyz}"/></joint>\n'
    )


FAR_BOX = env_urdf(obstacle('<box size="0.1 0.2 0.3"/>', "0 0 3"))  # 3 m up: far from any pose


@pytest.fixture(scope="module")
def robot():
    return load_robot()


@pytest.fixture
def fake(robot):
    return FakeController(robot)


@pytest.fixture
def lease():
    return ControlLease(idle_timeout_s=3.0)


@pytest.fixture
def api(fake, lease, robot):
    app = create_app(client=fake, lease=lease, token=TOKEN, robot=robot, api_port=18000)
    fake.publish()
    with TestClient(app, base_url="http://127.0.0.1:18000") as client:
        yield client


@pytest.fixture
def bay(fake):
    """The wing bay in force, as `serve --environment wing_bay.urdf` starts."""
    fake.environment = LoadedEnvironment(load_environment(BAY_URDF), BAY_URDF.name)
    fake.publish(environment="wing_bay")
    return fake.environment


@pytest.fixture
def stopped(api, fake):
    assert api.post("/api/v1/stop", headers=AUTH).status_code == 200
    fake.calls.clear()
    return fake


def sent_environments(fake) -> list:
    return fake.sent("environment")


def test_get_without_an_environment_says_none(api):
    r = api.get("/api/v1/environment", headers=AUTH)
    assert r.status_code == 200
    assert r.json() == {"name": None, "source": None, "obstacles": [], "inspection_points": []}


def test_get_needs_the_token(api):
    assert api.get("/api/v1/environment").status_code == 401


def test_get_with_the_wing_bay_lists_the_data_files_obstacles(api, bay):
    r = api.get("/api/v1/environment", headers=AUTH)
    assert r.status_code == 200
    body = r.json()
    assert body["name"] == "wing_bay" and body["source"] == "wing_bay.urdf"
    spec = read_environment_spec(BAY_TOML)  # the source the URDF is generated from
    by_name = {o["name"]: o for o in body["obstacles"]}
    assert set(by_name) == {o.name for o in spec.obstacles}
    for ob in spec.obstacles:
        got = by_name[ob.name]
        assert got["type"] == ob.kind
        # the URDF writes metres with 6 decimals: within 5e-7 m of the data file's values
        np.testing.assert_allclose(got["size"], ob.size, atol=5e-7)
        np.testing.assert_allclose(got["pose"]["position"], ob.T_base_obstacle[:3, 3], atol=5e-7)
        assert len(got["pose"]["wxyz"]) == 4
    assert {p["name"] for p in body["inspection_points"]} == set(spec.inspection_points)


def test_put_a_valid_environment_while_stopped_puts_it_in_force(api, stopped, bay):
    r = api.put("/api/v1/environment", content=FAR_BOX, headers=XML)
    assert r.status_code == 200, r.text
    assert r.json()["name"] == "test_env" and r.json()["source"] == "api"
    assert sent_environments(stopped) == [FAR_BOX]
    got = api.get("/api/v1/environment", headers=AUTH).json()
    assert got["name"] == "test_env"
    assert got["obstacles"] == [
        {
            "name": "thing",
            "type": "box",
            "size": [0.1, 0.2, 0.3],
            "pose": {"position": [0.0, 0.0, 3.0], "wxyz": [1.0, 0.0, 0.0, 0.0]},
        }
    ]
    state = api.get("/api/v1/state", headers=AUTH).json()
    assert state["environment"] == "test_env" and state["environment_version"] == 1


def test_put_as_text_plain_is_accepted(api, stopped):
    r = api.put(
        "/api/v1/environment", content=FAR_BOX, headers={**AUTH, "Content-Type": "text/plain"}
    )
    assert r.status_code == 200, r.text


def test_put_json_is_415_naming_the_media_types(api, stopped):
    r = api.put("/api/v1/environment", json={"urdf": FAR_BOX}, headers=AUTH)
    assert r.status_code == 415
    assert "application/xml" in r.json()["detail"]
    assert sent_environments(stopped) == []


BAD = {
    "malformed_xml": ('<robot name="x"><link name="root"/><link', "malformed XML"),
    "mesh": (env_urdf(obstacle('<mesh filename="wall.stl"/>')), "primitives only"),
    "nan_size": (env_urdf(obstacle('<box size="nan 1 1"/>')), "finite"),
    "negative_radius": (env_urdf(obstacle('<sphere radius="-0.1"/>')), "> 0"),
    "moving_joint": (
        FAR_BOX.replace('type="fixed"', 'type="revolute"'),
        "fixed",
    ),
    "robot_link_name": (
        env_urdf(obstacle('<box size="0.1 0.1 0.1"/>', name="link_3")),
        "name of a robot link",
    ),
    # finite, but its geometry overflows to inf and NaN (was a 500)
    "origin_1e308": (FAR_BOX.replace('xyz="0 0 3"', 'xyz="1e308 0 3"'), "at most 100 m"),
    "size_1e308": (env_urdf(obstacle('<box size="1e308 1 1"/>')), "at most 100 m"),
    # two origins of 60 m each, chained: 120 m from the base
    "chained_origins": (
        env_urdf(
            obstacle('<sphere radius="0.1"/>', "60 0 0", name="a")
            + obstacle('<sphere radius="0.1"/>', "60 0 0", name="b").replace(
                '<parent link="root"/>', '<parent link="a"/>'
            )
        ),
        "at most 100 m",
    ),
    # 257 spheres (17 kB): loading them took minutes with a few thousand
    "too_many_shapes": (
        env_urdf(
            '  <link name="thing">'
            + '<collision><geometry><sphere radius="0.01"/></geometry></collision>' * 257
            + '</link>\n  <joint name="j" type="fixed"><parent link="root"/>'
            '<child link="thing"/><origin xyz="0 0 3"/></joint>\n'
        ),
        "at most 1024 links and 256 collision elements",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_a_bad_environment_is_422_naming_the_problem_and_the_old_one_stays(api, stopped, bay, case):
    text, says = BAD[case]
    r = api.put("/api/v1/environment", content=text, headers=XML)
    assert r.status_code == 422, r.text
    assert says in r.json()["message"]
    assert sent_environments(stopped) == []
    assert api.get("/api/v1/environment", headers=AUTH).json()["name"] == "wing_bay"


def test_a_put_without_the_token_or_in_another_encoding_is_refused_and_nothing_is_sent(
    api, stopped, bay
):
    r = api.put("/api/v1/environment", content=FAR_BOX, headers={"Content-Type": "application/xml"})
    assert r.status_code == 401
    r = api.put("/api/v1/environment", content=FAR_BOX.encode("utf-16"), headers=XML)
    assert r.status_code == 422 and "not UTF-8" in r.json()["message"]
    assert sent_environments(stopped) == []
    assert api.get("/api/v1/environment", headers=AUTH).json()["name"] == "wing_bay"


def test_a_body_over_1_mib_is_413_and_nothing_is_sent(api, stopped, bay):
    padding = "<!--" + "x" * MAX_URDF_BYTES + "-->"
    r = api.put("/api/v1/environment", content=FAR_BOX + padding, headers=XML)
    assert r.status_code == 413
    assert sent_environments(stopped) == []
    assert api.get("/api/v1/environment", headers=AUTH).json()["name"] == "wing_bay"


def test_a_body_over_the_64_kib_of_other_endpoints_but_under_1_mib_is_read(api, stopped):
    text = FAR_BOX + "<!--" + "x" * (200 * 1024) + "-->"
    r = api.put("/api/v1/environment", content=text, headers=XML)
    assert r.status_code == 200, r.text


def test_put_without_the_lease_is_409_naming_the_holder(api, stopped, lease, bay):
    lease.acquire("alice", 0.0)
    r = api.put("/api/v1/environment", content=FAR_BOX, headers=XML)
    assert r.status_code == 409
    assert r.json()["holder"] == "alice"
    assert sent_environments(stopped) == []
    assert api.get("/api/v1/environment", headers=AUTH).json()["name"] == "wing_bay"


def test_put_while_enabled_is_409_saying_stop_first(api, fake, bay):
    assert fake.status["enabled"]
    r = api.put("/api/v1/environment", content=FAR_BOX, headers=XML)
    assert r.status_code == 409
    assert "stop" in r.json()["detail"]
    assert sent_environments(fake) == []
    assert api.get("/api/v1/environment", headers=AUTH).json()["name"] == "wing_bay"


def test_an_environment_in_collision_with_the_current_configuration_is_422(
    api, stopped, robot, bay
):
    q = np.asarray(stopped.status["q_command"])
    tip = robot.fk(q)[:3, 3]
    text = env_urdf(obstacle('<sphere radius="0.05"/>', " ".join(f"{v:.6f}" for v in tip)))
    r = api.put("/api/v1/environment", content=text, headers=XML)
    assert r.status_code == 422, r.text
    assert "current configuration" in r.json()["message"]
    assert sent_environments(stopped) == []
    assert api.get("/api/v1/environment", headers=AUTH).json()["name"] == "wing_bay"


def test_the_controller_refusing_it_is_422_with_its_reason_and_the_old_one_stays(api, stopped, bay):
    stopped.refuse_environment = "the arm is enabled: stop it first"
    r = api.put("/api/v1/environment", content=FAR_BOX, headers=XML)
    assert r.status_code == 422
    assert "the arm is enabled" in r.json()["message"]
    assert api.get("/api/v1/environment", headers=AUTH).json()["name"] == "wing_bay"


def test_delete_removes_it(api, stopped, bay):
    r = api.delete("/api/v1/environment", headers=AUTH)
    assert r.status_code == 200, r.text
    assert r.json()["name"] is None
    assert sent_environments(stopped) == [None]
    assert api.get("/api/v1/environment", headers=AUTH).json()["obstacles"] == []
    assert api.get("/api/v1/state", headers=AUTH).json()["environment"] is None


def test_the_openapi_schema_documents_the_xml_body(api):
    paths = api.get("/openapi.json").json()["paths"]
    body = paths["/api/v1/environment"]["put"]["requestBody"]["content"]
    assert {"application/xml", "text/plain"} <= set(body)
