"""Bad configuration patches against real processes: refused whole, nothing latched, caps hold.

Two ways in: straight onto the bus to a `cram-teleop controller` subprocess (the way the
scene sends patches, with no API check in front), and through `PATCH /config` of a real
`serve`. After the patches, a joint jog at the drive's top speed runs and every command the
controller publishes is checked: joint limits, velocity limits, and the true end-effector
displacement FK(q_k) - FK(q_j) <= (k - j) x cap x dt between received commands j < k.
"""

from __future__ import annotations

import itertools
import socket
import threading
import time

import httpx
import numpy as np
import pytest

from cram_teleop.adapters.bus import JointBus, open_session
from cram_teleop.adapters.ctrl_bus import ControllerClient
from cram_teleop.control.config import scalar_keys
from cram_teleop.core.robot import load_robot
from cram_teleop.testing import CI_CONFIG, WELL_CONDITIONED_Q, CramServer, free_port
from cram_teleop.testing import spawn_cram as spawn

pytestmark = pytest.mark.slow

ROBOT = load_robot()
LIM = ROBOT.limits
N = ROBOT.n
SIGNS = np.array([1, -1, 1, 1, -1, 1, -1, -1, 1, 1, -1, 1], dtype=float)
Q0 = ",".join(repr(v) for v in WELL_CONDITIONED_Q)
FLOAT_SLACK_M = 1e-12  # float64 on the wire: rounding only, far below cap x dt = 5e-4 m
FIELDS = scalar_keys()  # every numeric key a patch may set


def wait_listening(port: int, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1.0).close()
            return
        except OSError:
            time.sleep(0.1)
    raise AssertionError(f"nothing listens on 127.0.0.1:{port} after {timeout} s")


class Rig:
    """A controller subprocess and a drive simulator, seen through the test's own session."""

    def __init__(self, *controller_args: str):
        port = free_port()
        endpoint = f"tcp/127.0.0.1:{port}"
        self.robot_id = "cfg" + str(free_port())
        common = ("--zenoh-listen", endpoint, "--robot-id", self.robot_id)
        self.controller = spawn(
            "controller", *common, "--no-record", "--initial-q", Q0, *controller_args
        )
        wait_listening(port, 60.0)  # a session opened before its peer listens may not retry
        self.session = open_session("peer", [], [endpoint])
        self.client = ControllerClient(self.session, self.robot_id)
        self.bus = JointBus(self.session, self.robot_id, N)
        self.lock = threading.Lock()
        self.commands = []
        self.bus.on_command(self._on_command)
        self.drive = spawn(
            "drive-sim", "--zenoh-connect", endpoint, "--robot-id", self.robot_id, "--initial-q", Q0
        )

    def _on_command(self, cmd) -> None:
        with self.lock:
            self.commands.append(cmd)

    def ready(self) -> None:
        st = self.client.wait_status(lambda s: s["drive_connected"], 30)
        assert st is not None, "controller and drive did not connect"
        self.patch(CI_CONFIG, expect_applied=True)  # a loaded machine stalls the drive
        self.client.enable("test")
        assert self.client.wait_status(lambda s: s["enabled"], 10), "did not enable"

    def patch(self, patch: dict, expect_applied: bool | None = None) -> dict:
        """Send `patch` on the bus; the status once the controller applied or refused it."""
        before = self.client.status
        v0, r0 = before["config_version"], before["rejected"]
        self.client.configure(patch, "test")
        st = self.client.wait_status(lambda s: s["config_version"] > v0 or s["rejected"] > r0, 5.0)
        assert st is not None, f"no answer to {patch}"
        if expect_applied is not None:
            assert (st["config_version"] > v0) is expect_applied, (patch, st["last_rejection"])
        return st

    def close(self) -> None:
        for proc in (self.drive, self.controller):
            proc.terminate()
            try:
                proc.wait(5)
            except Exception:
                proc.kill()
                proc.wait(5)
        self.bus.close()
        self.client.close()
        self.session.close()


@pytest.fixture
def rig(request):
    r = Rig(*getattr(request, "param", ()))
    try:
        r.ready()
        yield r
    finally:
        r.close()


def jog_at_top_speed(rig: Rig, seconds: float) -> list:
    v = (SIGNS * LIM.v_max).tolist()
    with rig.lock:
        start = len(rig.commands)
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        rig.client.send_joint_jog({"velocity": v, "duration": 0.1}, "test")
        time.sleep(0.02)
    time.sleep(0.3)  # the jog expires and the arm brakes: those commands count too
    with rig.lock:
        return rig.commands[start:]


def check_published(commands: list, cap: float, dt: float) -> float:
    """Assert the limits on every received command; returns the top EE speed [m/s]."""
    assert len(commands) > 100, "too few commands received"
    top = 0.0
    for prev, cmd in itertools.pairwise(commands):
        k = (cmd.seq - prev.seq) % 2**32  # ticks between the two (a dropped one in between)
        if k == 0:
            continue
        assert np.all(np.isfinite(cmd.position))
        assert np.all(cmd.position >= LIM.q_min) and np.all(cmd.position <= LIM.q_max)
        assert np.all(np.abs(cmd.position - prev.position) <= k * LIM.v_max * dt * (1 + 1e-9))
        moved = np.linalg.norm(ROBOT.fk(cmd.position)[:3, 3] - ROBOT.fk(prev.position)[:3, 3])
        assert moved <= k * cap * dt + FLOAT_SLACK_M, f"EE at {moved / (k * dt):.3f} m/s"
        top = max(top, moved / (k * dt))
    return top


def test_bad_patches_on_the_bus_are_refused_whole_and_latch_nothing(rig):
    config0 = rig.client.get_config(5.0)
    st = rig.patch({"margin_revolute": 2.0}, expect_applied=False)
    assert (
        st["last_rejection"].startswith("config: margin_revolute")
        and "no range" in st["last_rejection"]
    )
    st = rig.patch({"ee_speed_max": 5.0}, expect_applied=False)
    assert "ee_speed_max" in st["last_rejection"] and "0.25" in st["last_rejection"]
    rig.patch({"ee_speed_cap": 5.0}, expect_applied=False)
    for field in FIELDS:  # the sweep
        rig.patch({field: 1e308}, expect_applied=False)
    rig.patch(dict.fromkeys(FIELDS, 1e308), expect_applied=False)
    st = rig.client.status
    assert st["enabled"] and not st["stop_latched"], "a refused patch latched a stop"
    assert rig.client.get_config(5.0) == config0, "a refused patch changed the configuration"
    # a good patch is still applied afterwards (the controller is not stuck)
    rig.patch({"lambda_max": 0.03}, expect_applied=True)
    assert rig.client.get_config(5.0)["ik"]["lambda_max"] == 0.03
    top = check_published(jog_at_top_speed(rig, 1.5), 0.25, 1.0 / config0["rate_hz"])
    assert top > 0.8 * 0.25, f"the jog should run at the cap, ran at {top:.3f} m/s"


@pytest.mark.parametrize("rig", [("--ee-speed-cap", "0.5")], indirect=True)
def test_a_cap_raised_at_start_up_is_the_bound(rig):
    config = rig.client.get_config(5.0)
    assert config["ee_speed_cap"] == 0.5 and config["ee_speed_max"] == 0.25
    rig.patch({"ee_speed_max": 0.6}, expect_applied=False)
    rig.patch({"ee_speed_max": 0.5}, expect_applied=True)
    top = check_published(jog_at_top_speed(rig, 1.5), 0.5, 1.0 / config["rate_hz"])
    assert top > 0.8 * 0.5


@pytest.fixture(scope="module")
def capped_server():
    args = ["--ee-speed-cap", "0.5", "--security-distance-floor", "0.003", "--no-record"]
    with CramServer(extra_args=args) as server:
        yield server


@pytest.fixture
def http(capped_server):
    capped_server.reset()
    with httpx.Client(
        base_url=capped_server.url + "/api/v1",
        headers={"Authorization": f"Bearer {capped_server.token}"},
        timeout=15.0,
    ) as client:
        yield client


def test_patch_config_refuses_a_margin_without_range_with_422_and_changes_nothing(http):
    before = http.get("/config").json()
    r = http.patch("/config", json={"margin_revolute": 2.0})
    assert r.status_code == 422, r.text  # not a 504 after a failed tick
    assert r.json()["detail"][0]["loc"] == ["body", "margin_revolute"]
    assert "no range" in r.json()["message"] and "valid: [0," in r.json()["message"]
    assert http.get("/config").json() == before
    state = http.get("/state").json()
    assert state["enabled"] and not state["stop_latched"]
    assert http.patch("/config", json={"lambda_max": 0.03}).status_code == 200  # not stuck
    http.patch("/config", json={"lambda_max": before["lambda_max"]})


def test_patch_config_holds_the_start_up_cap(http):
    config = http.get("/config").json()
    assert config["ee_speed_cap"] == 0.5  # --ee-speed-cap of serve reached the controller
    r = http.patch("/config", json={"ee_speed_max": 5})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "ee_speed_max"]
    assert "0.5 m/s" in r.json()["message"] and "--ee-speed-cap" in r.json()["message"]
    assert http.patch("/config", json={"ee_speed_cap": 5}).status_code == 422
    assert http.get("/config").json()["ee_speed_max"] == config["ee_speed_max"]
    r = http.patch("/config", json={"ee_speed_max": 0.5})
    assert r.status_code == 200 and r.json()["ee_speed_max"] == 0.5
    http.patch("/config", json={"ee_speed_max": config["ee_speed_max"]})


def test_patch_config_holds_the_start_up_floor_of_the_security_distance(http):
    config = http.get("/config").json()
    assert config["security_distance_floor_m"] == 0.003  # the flag reached the controller
    for d_s in (0.0, 0.0029):  # 0: a guard that lets links touch
        r = http.patch("/config", json={"security_distance_m": d_s})
        assert r.status_code == 422, r.text
        assert r.json()["detail"][0]["loc"] == ["body", "security_distance_m"]
        assert "--security-distance-floor" in r.json()["message"]
    assert http.patch("/config", json={"security_distance_floor_m": 0.0}).status_code == 422
    assert http.get("/config").json() == config  # nothing changed
    r = http.patch("/config", json={"security_distance_m": 0.003})
    assert r.status_code == 200 and r.json()["security_distance_m"] == 0.003
    http.patch("/config", json={"security_distance_m": config["security_distance_m"]})
