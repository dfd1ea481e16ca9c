"""`/api/v1/environment` end to end: a real `cram-teleop serve --environment wing_bay.urdf`
(controller and simulated drive as subprocesses, Zenoh between them), raw httpx.

The controller builds each new environment's pairs in its bus worker and swaps them in at a
tick boundary; a PUT answers once its status reports it, so `/state` shows it at once.
"""

from __future__ import annotations

import threading

import httpx
import pytest

from cram_teleop.core import description
from cram_teleop.testing import CramServer

pytestmark = pytest.mark.slow

BAY = description.robot_description_dir() / "environments" / "wing_bay.urdf"
FAR_BOX = (
    '<?xml version="1.0"?>\n<robot name="far_box">\n  <link name="root"/>\n'
    '  <link name="thing"><collision><geometry><box size="0.1 0.2 0.3"/></geometry>'
    "</collision></link>\n"
    '  <joint name="thing_j" type="fixed"><parent link="root"/><child link="thing"/>'
    '<origin xyz="0 0 3"/></joint>\n</robot>\n'
)
XML = {"Content-Type": "application/xml"}
D_S = 0.005  # the security distance d_s (the configuration's default)
WALL_AFT_X_M = -0.46  # wing_bay.toml: the aft end wall's centre plane, 20 mm thick
WALL_HALF_M = 0.01
TIP_RADIUS_M = 0.02  # collision.toml [tip]


@pytest.fixture(scope="module")
def bay_server():
    # the default start pose (home) is clear of the bay (tests/app/test_environment_start.py)
    server = CramServer(initial_q=None, extra_args=["--environment", str(BAY)])
    server.start()
    yield server
    server.stop()


@pytest.fixture(scope="module")
def http(bay_server):
    with httpx.Client(
        base_url=bay_server.url + "/api/v1",
        headers={"Authorization": f"Bearer {bay_server.token}"},
        timeout=15.0,
    ) as client:
        yield client


def environment(http) -> dict:
    r = http.get("/environment")
    assert r.status_code == 200, r.text
    return r.json()


def state(http) -> dict:
    r = http.get("/state")
    assert r.status_code == 200, r.text
    return r.json()


def test_the_start_up_file_is_in_force(http):
    got = environment(http)
    assert got["name"] == "wing_bay" and got["source"] == "wing_bay.urdf"
    assert {o["type"] for o in got["obstacles"]} == {"box"}
    assert state(http)["environment"] == "wing_bay"
    assert state(http)["clearance"] is not None


def test_a_target_inside_a_wall_is_blocked_and_the_clearance_stays_above_d_s(http, bay_server):
    """From the start pose (the tip outside the bay, beyond its aft end wall), a target in
    the middle of that wall: the arm runs into the wall, the damper holds it back, the
    error stops shrinking, and the wait answers `blocked`. Meanwhile /state is sampled from
    a second connection every ~20 ms (a sample of the published commands: the guard in
    control.space refuses every command below d_s, so no sample can be)."""
    home = bay_server.home
    _, y, _ = home["position"]
    target = {"position": [WALL_AFT_X_M, y, 1.50], "wxyz": home["wxyz"]}
    clearances: list[float] = []
    done = threading.Event()

    def sample() -> None:
        with httpx.Client(
            base_url=bay_server.url + "/api/v1",
            headers={"Authorization": f"Bearer {bay_server.token}"},
            timeout=15.0,
        ) as other:
            while not done.is_set():
                clearances.append(other.get("/state").json()["clearance"]["min_m"])
                done.wait(0.02)

    sampler = threading.Thread(target=sample)
    sampler.start()
    try:
        # a stall is given up after stall_time_s = 0.5 s without progress; the way to the
        # wall is < 0.6 m at <= 0.25 m/s: 30 s (the API's longest wait) is far beyond both
        r = http.put("/target", params={"wait": "true", "timeout": 30}, json=target)
    finally:
        done.set()
        sampler.join()
    assert r.status_code == 200, r.text
    result = r.json()
    assert result["reached"] is False and result["reason"] == "blocked", result
    # the tip's sphere stays d_s off the wall's faces, so its centre stays this far from
    # the target in the wall's centre plane (1e-6 m: the clearance's GJK tolerance)
    assert result["error_position"] >= WALL_HALF_M + TIP_RADIUS_M + D_S - 1e-6
    assert state(http)["clearance"]["min_m"] >= D_S
    assert len(clearances) > 1 and min(clearances) >= D_S, min(clearances)
    # back to the start pose for the tests below (they need the arm enabled)
    r = http.put("/target", params={"wait": "true", "timeout": 30}, json=home)
    assert r.json()["reason"] == "converged", r.text


def test_a_put_while_enabled_is_409_and_the_bay_stays(http):
    assert state(http)["enabled"]
    r = http.put("/environment", content=FAR_BOX, headers=XML)
    assert r.status_code == 409 and "stop" in r.json()["detail"]
    assert environment(http)["name"] == "wing_bay"


def test_bad_environments_are_4xx_with_a_message_and_the_bay_stays(http):
    assert http.post("/stop").status_code == 200
    cases = {
        "malformed": ('<robot name="x"><link', 422, "malformed XML"),
        "mesh": (
            FAR_BOX.replace('<box size="0.1 0.2 0.3"/>', '<mesh filename="a.stl"/>'),
            422,
            "primitives only",
        ),
        "nan": (FAR_BOX.replace("0.1 0.2 0.3", "nan 0.2 0.3"), 422, "finite"),
        "too_large": (FAR_BOX + "<!--" + "x" * (1024 * 1024) + "-->", 413, "exceeds"),
    }
    version = state(http)["environment_version"]
    for name, (text, status, says) in cases.items():
        r = http.put("/environment", content=text, headers=XML)
        assert r.status_code == status, (name, r.text)
        assert says in r.text, name
    assert environment(http)["name"] == "wing_bay"
    assert state(http)["environment_version"] == version  # nothing reached the controller


def test_a_put_without_the_lease_is_409_naming_the_holder(http, bay_server):
    assert http.post("/stop").status_code == 200
    http.delete("/lease")  # the expiring lease an earlier call of "api" took
    r = http.post("/lease", headers={"X-Client-Id": "alice"})
    assert r.status_code == 200, r.text
    try:
        r = http.put("/environment", content=FAR_BOX, headers=XML)
        assert r.status_code == 409 and r.json()["holder"] == "alice"
    finally:
        http.delete("/lease", headers={"X-Client-Id": "alice"})
    assert environment(http)["name"] == "wing_bay"


def test_a_valid_put_while_stopped_reaches_the_controller_then_delete_removes_it(http):
    assert http.post("/stop").status_code == 200
    version = state(http)["environment_version"]
    r = http.put("/environment", content=FAR_BOX, headers=XML)
    assert r.status_code == 200, r.text
    assert r.json()["name"] == "far_box" and r.json()["source"] == "api"
    assert environment(http)["name"] == "far_box"
    s = state(http)  # the PUT answered once the controller's status reported it
    assert s["environment"] == "far_box" and s["environment_version"] == version + 1
    assert s["clearance"] is not None
    r = http.delete("/environment")
    assert r.status_code == 200, r.text
    assert environment(http)["obstacles"] == []
    s = state(http)
    assert s["environment"] is None and s["clearance"] is None
    assert s["environment_version"] == version + 2


def test_the_python_client_replaces_and_removes_it(bay_server):
    cram = bay_server.client
    cram.stop()
    assert cram.set_environment(FAR_BOX)["name"] == "far_box"
    assert cram.environment()["obstacles"][0]["size"] == [0.1, 0.2, 0.3]
    assert cram.remove_environment()["name"] is None
    assert cram.environment()["name"] is None
