"""The HTTP/WebSocket API in-process (TestClient), against a fake of the controller bus.

`FakeController` implements `ControllerPort`: its statuses are real `Status.to_json()` output
of a `Controller` tick, and it records every call, so a test can assert both the answer and
what was (or was not) sent to the controller. The end-to-end tests against a real
`cram-teleop serve` are in `test_api_e2e.py`.
"""

from __future__ import annotations

import copy
import json
import math
import threading
import time

import numpy as np
import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, settings
from schemathesis import GenerationMode
from schemathesis import checks as st_checks
from starlette.testclient import WebSocketDenialResponse

from cram_teleop.adapters.api import create_app
from cram_teleop.adapters.api.security import OriginPolicy, websocket_credentials
from cram_teleop.adapters.api.stream import HEARTBEAT_TIMEOUT_S
from cram_teleop.control.config import ControllerConfig
from cram_teleop.control.controller import Controller, MeasuredState, TickInputs
from cram_teleop.control.lease import ControlLease
from cram_teleop.core.robot import load_robot

TOKEN = "unit-test-token-123"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
Q0 = np.array([0.65, 0.3, -0.3, 0.3, -0.3, 0.3, -0.3, 0.3, -0.3, 0.3, -0.3, 0.3])
ORIGIN = "http://127.0.0.1:18000"


def _safe(obj):
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _safe(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_safe(v) for v in obj]
    return obj


class FakeController:
    """An in-memory `ControllerPort`: real status dicts, recorded calls, instant effects.

    Args:
        robot: the robot whose controller produced the statuses.
        reach: targets are reported CONVERGED at once (else TRACKING with a 1 m error).
    """

    def __init__(self, robot, reach: bool = True):
        self.config = ControllerConfig.from_robot(robot)
        controller = Controller(robot, self.config, Q0)
        t, seq, status = 0.0, 0, None
        while status is None or not status.enabled:  # the drive settles, then it enables
            t, seq = t + self.config.dt, seq + 1
            measured = MeasuredState(Q0, seq, t)
            _, status = controller.tick(t, TickInputs(measured=measured, drive_alive=True))
        d = _safe(status.to_json())
        d["loop"] = {"rate_hz": 500.0, "period_error_p99_s": 1e-5, "overruns": 0}
        d["loop"]["rate_setpoint_hz"] = 500.0
        self._status: dict | None = d
        self.reach = reach
        self.answers_config = True
        self.environment = None  # the environment in force (a LoadedEnvironment)
        self.refuse_environment = ""  # a reason: the controller refuses the next environment
        self.calls: list[tuple[str, object, str]] = []
        self._cond = threading.Condition()
        self._listeners = []

    # --- helpers for tests ------------------------------------------------------------------

    def publish(self, **changes) -> None:
        with self._cond:
            if self._status is not None:
                self._status = {**self._status, **changes, "tick": self._status["tick"] + 1}
            self._cond.notify_all()
            status = self._status
        for fn in self._listeners:
            fn(status)

    def drop_status(self) -> None:
        with self._cond:
            self._status = None

    def sent(self, kind: str) -> list:
        return [payload for name, payload, _ in self.calls if name == kind]

    # --- ControllerPort ---------------------------------------------------------------------

    def send_target(self, pose: dict, source: str) -> None:
        self.calls.append(("target", copy.deepcopy(pose), source))
        err = 0.0 if self.reach else 1.0
        self.publish(
            target=pose,
            mode="TARGET",
            code="CONVERGED" if self.reach else "TRACKING",
            activity="CONVERGED" if self.reach else "TRACKING",
            error_position=err,
            error_rotation=0.0,
            source=source,
        )

    def send_twist(self, twist: dict, source: str) -> None:
        self.calls.append(("twist", copy.deepcopy(twist), source))

    def send_joint_jog(self, jog: dict, source: str) -> None:
        self.calls.append(("joints", copy.deepcopy(jog), source))

    def stop(self, source: str) -> None:
        self.calls.append(("stop", None, source))
        self.publish(
            stop_latched=True,
            enabled=False,
            code="ESTOP",
            activity="STOPPED",
            mode="STOPPED",
            target=None,
        )

    def enable(self, source: str) -> None:
        self.calls.append(("enable", None, source))
        self.publish(stop_latched=False, enabled=True, code="IDLE", activity="HOLDING", mode="HOLD")

    def configure(self, patch: dict, source: str) -> None:
        self.calls.append(("configure", copy.deepcopy(patch), source))
        self.config = self.config.patched(patch)
        self.publish(config_version=self._status["config_version"] + 1)

    def report_rejected(self, reason: str, source: str) -> None:
        self.calls.append(("rejected", reason, source))

    def send_environment(self, loaded, urdf, source: str) -> None:
        self.calls.append(("environment", urdf, source))
        if self.refuse_environment:
            reason = f"environment refused: {self.refuse_environment}"
            self.publish(rejected=self._status["rejected"] + 1, last_rejection=reason)
            return
        self.environment = loaded
        self.publish(
            environment=None if loaded is None else loaded.environment.name,
            environment_version=self._status["environment_version"] + 1,
        )

    def get_config(self, timeout: float = 1.0) -> dict | None:
        return self.config.to_json() if self.answers_config else None

    @property
    def status(self) -> dict | None:
        with self._cond:
            return None if self._status is None else copy.deepcopy(self._status)

    def wait_status(self, predicate, timeout: float) -> dict | None:
        with self._cond:
            ok = self._cond.wait_for(
                lambda: self._status is not None and predicate(self._status), timeout
            )
            return copy.deepcopy(self._status) if ok else None

    def add_status_listener(self, fn) -> None:
        self._listeners.append(fn)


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
def app(fake, lease, robot, tmp_path):
    (tmp_path / "index.html").write_text("<!doctype html><title>console</title>")
    (tmp_path / "console.js").write_text("// js")
    application = create_app(
        client=fake,
        lease=lease,
        token=TOKEN,
        robot=robot,
        allowed_origins=["https://ops.example:8443"],
        viser_url="http://127.0.0.1:18080",
        web_assets=tmp_path,
        host="127.0.0.1",
        api_port=18000,
    )
    fake.publish()  # the status clock sees a fresh status
    return application


@pytest.fixture
def api(app):
    with TestClient(app, base_url="http://127.0.0.1:18000") as client:
        yield client


def put_raw(api, body: bytes | str, path: str = "/api/v1/target", headers=None):
    return api.put(
        path, content=body, headers={**AUTH, "Content-Type": "application/json", **(headers or {})}
    )


def home_pose(fake) -> dict:
    return copy.deepcopy(fake.status["ee"])


# --- health, auth ------------------------------------------------------------------------------


def test_health_needs_no_token_and_reports_the_controller(api):
    r = api.get("/api/v1/health")
    assert r.status_code == 200
    body = r.json()
    assert body["status"] == "ok"
    assert body["controller"] is True
    assert body["drive_connected"] is True


def test_health_reports_a_silent_controller(fake, lease, robot):
    now = [100.0]
    app = create_app(client=fake, lease=lease, token=TOKEN, robot=robot, clock=lambda: now[0])
    with TestClient(app) as client:
        assert client.get("/api/v1/health").json()["controller"] is False  # nothing yet
        fake.publish()
        assert client.get("/api/v1/health").json()["controller"] is True
        now[0] += 0.6  # no status for 0.6 s
        body = client.get("/api/v1/health").json()
        assert client.get("/api/v1/health").status_code == 200
    assert body["controller"] is False and body["drive_connected"] is False
    assert body["status"] == "ok"


@pytest.mark.parametrize("path", ["/api/v1/state", "/api/v1/config", "/api/v1/lease"])
def test_missing_token_is_401_with_bearer_challenge(api, path):
    r = api.get(path)
    assert r.status_code == 401
    assert r.headers["www-authenticate"].startswith("Bearer")
    assert "bearer token" in r.json()["detail"]


def test_wrong_token_is_401(api, fake):
    r = api.post("/api/v1/stop", headers={"Authorization": "Bearer wrong-token-xyz"})
    assert r.status_code == 401
    assert r.headers["www-authenticate"].startswith("Bearer")
    assert r.json()["detail"] == "invalid bearer token"
    assert fake.calls == []


def test_basic_auth_scheme_is_401(api):
    r = api.get("/api/v1/state", headers={"Authorization": f"Basic {TOKEN}"})
    assert r.status_code == 401


# --- state ------------------------------------------------------------------------------------


def test_state_has_joints_pose_measures_and_status(api):
    r = api.get("/api/v1/state", headers=AUTH)
    assert r.status_code == 200
    s = r.json()
    assert len(s["q_command"]) == 12 and len(s["q_measured"]) == 12
    assert len(s["ee"]["position"]) == 3 and len(s["ee"]["wxyz"]) == 4
    assert set(s["measures"]) == {
        "yoshikawa",
        "lci",
        "isotropy",
        "hmmi",
        "harmonic_isotropy",
        "whim",
    }
    assert "lambda" in s and s["code"] == "IDLE" and s["mode"] == "HOLD"
    assert s["drive_connected"] is True and s["loop"]["rate_hz"] == 500.0
    assert isinstance(s["tick"], int) and s["fresh"] is True


def test_state_without_status_is_503_with_a_message(api, fake):
    fake.drop_status()
    r = api.get("/api/v1/state", headers=AUTH)
    assert r.status_code == 503
    assert "no status from the controller" in r.json()["detail"]


def test_info_lists_joints_and_the_scene(api):
    r = api.get("/api/v1/info", headers=AUTH)
    assert r.status_code == 200
    assert r.json()["n_joints"] == 12 and r.json()["viser_url"] == "http://127.0.0.1:18080"


# --- validation: non-finite numbers, extra fields, sizes, JSON --------------------------------


@pytest.mark.parametrize("bad", ["NaN", "Infinity", "-Infinity", "1e400"])
def test_non_finite_position_is_422_naming_the_field(api, fake, bad):
    r = put_raw(api, f'{{"position": [{bad}, 0.6, 1.0], "wxyz": [1, 0, 0, 0]}}')
    assert r.status_code == 422, r.text
    body = r.json()
    assert body["detail"][0]["loc"] == ["body", "position", 0]
    assert body["message"].startswith("position.0:")
    assert fake.sent("target") == []


@pytest.mark.parametrize("bad", ["NaN", "Infinity", "1e400"])
def test_non_finite_twist_is_422_naming_the_field(api, fake, bad):
    r = api.post(
        "/api/v1/jog/twist",
        content=f'{{"linear": [0, 0, 0], "angular": [0, {bad}, 0]}}',
        headers={**AUTH, "Content-Type": "application/json"},
    )
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["body", "angular", 1]
    assert fake.sent("twist") == []


@pytest.mark.parametrize("bad", ["NaN", "Infinity", "1e400"])
def test_non_finite_config_is_422_naming_the_field(api, fake, bad):
    r = api.patch(
        "/api/v1/config",
        content=f'{{"lambda_max": {bad}}}',
        headers={**AUTH, "Content-Type": "application/json"},
    )
    assert r.status_code == 422
    assert "lambda_max" in r.json()["detail"][0]["loc"]
    assert fake.sent("configure") == []


@pytest.mark.parametrize("bad", ["nan", "inf", "1e400"])
def test_non_finite_timeout_query_is_422(api, fake, bad):
    pose = home_pose(fake)
    r = api.put(f"/api/v1/target?wait=true&timeout={bad}", json=pose, headers=AUTH)
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["query", "timeout"]
    assert fake.sent("target") == []


def test_extra_field_is_422_naming_it(api, fake):
    pose = {**home_pose(fake), "speed": 3}
    r = api.put("/api/v1/target", json=pose, headers=AUTH)
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["body", "speed"]
    assert "speed" in r.json()["message"]


def test_string_number_is_422_not_coerced(api, fake):
    r = api.post("/api/v1/jog/twist", json={"linear": ["0.1", 0, 0]}, headers=AUTH)
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["body", "linear", 0]


def test_oversized_body_is_413(api, fake):
    body = '{"position": [0, 0, 0], "wxyz": [1, 0, 0, 0], "pad": "' + "x" * 70_000 + '"}'
    r = put_raw(api, body)
    assert r.status_code == 413
    assert "65536" in r.json()["detail"]
    assert fake.sent("target") == []


def test_oversized_streamed_body_without_length_is_413(api, fake):
    def chunks():
        yield b'{"position": [0, 0, 0], "wxyz": [1, 0, 0, 0], "pad": "'
        for _ in range(20):
            yield b"x" * 4096
        yield b'"}'

    r = api.put(
        "/api/v1/target", content=chunks(), headers={**AUTH, "Content-Type": "application/json"}
    )
    assert r.status_code == 413
    assert fake.sent("target") == []


def test_non_utf8_json_body_is_422(api, fake):
    r = put_raw(api, b'{"position": [0, 0, 0], "wxyz": [1, 0, 0, 0], "x": "\xff"}')
    assert r.status_code == 422
    assert r.json()["message"] == "body: malformed JSON: not UTF-8 text (byte 52)"
    assert fake.sent("target") == []


def test_malformed_json_is_422_with_a_message(api, fake):
    r = put_raw(api, '{"position": [0, 0')
    assert r.status_code == 422
    assert r.json()["message"].startswith("body")
    assert "malformed JSON" in r.json()["message"]


def test_near_unit_quaternion_is_normalised(api, fake):
    pose = home_pose(fake)
    pose["wxyz"] = [v * 1.0008 for v in pose["wxyz"]]
    r = api.put("/api/v1/target", json=pose, headers=AUTH)
    assert r.status_code == 202
    sent = fake.sent("target")[0]["wxyz"]
    assert math.isclose(math.sqrt(sum(v * v for v in sent)), 1.0, abs_tol=1e-12)


def test_non_unit_quaternion_is_422_naming_wxyz(api, fake):
    pose = home_pose(fake)
    pose["wxyz"] = [v * 1.01 for v in pose["wxyz"]]
    r = api.put("/api/v1/target", json=pose, headers=AUTH)
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["body", "wxyz"]
    assert "norm" in r.json()["message"]


# --- targets ------------------------------------------------------------------------------------


def test_target_without_wait_is_202_and_sent(api, fake):
    pose = home_pose(fake)
    r = api.put("/api/v1/target", json=pose, headers=AUTH)
    assert r.status_code == 202
    assert r.json()["reached"] is None and r.json()["reason"] == "not_waited"
    (sent,) = fake.sent("target")
    assert sent["position"] == pose["position"]
    assert sent["wxyz"] == pytest.approx(pose["wxyz"], abs=1e-12)


def test_target_wait_returns_reached(api, fake):
    r = api.put("/api/v1/target?wait=true&timeout=2", json=home_pose(fake), headers=AUTH)
    assert r.status_code == 200
    assert r.json()["reached"] is True and r.json()["reason"] == "converged"
    assert r.json()["error_position"] == 0.0


def test_unreachable_target_is_accepted_and_reported_at_timeout(api, fake):
    fake.reach = False
    t0 = time.monotonic()
    r = api.put(
        "/api/v1/target?wait=true&timeout=0.3",
        json={"position": [0.0, 0.0, 9.0], "wxyz": [1, 0, 0, 0]},
        headers=AUTH,
    )
    assert r.status_code == 200
    assert r.json()["reached"] is False and r.json()["reason"] == "timeout"
    assert r.json()["error_position"] == 1.0
    assert 0.3 <= time.monotonic() - t0 < 2.0


def test_target_timeout_above_30_s_is_422(api, fake):
    r = api.put("/api/v1/target?wait=true&timeout=31", json=home_pose(fake), headers=AUTH)
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["query", "timeout"]


def test_target_while_stopped_is_409_saying_enable(api, fake):
    fake.stop("someone")
    r = api.put("/api/v1/target", json=home_pose(fake), headers=AUTH)
    assert r.status_code == 409
    assert "enable" in r.json()["detail"]
    assert fake.sent("target") == []


# --- jogs -------------------------------------------------------------------------------------


def test_twist_jog_is_sent_with_its_duration(api, fake):
    r = api.post(
        "/api/v1/jog/twist",
        json={"linear": [0.01, 0, 0], "angular": [0, 0, 0.1], "frame": "tool", "duration": 0.5},
        headers=AUTH,
    )
    assert r.status_code == 202
    assert fake.sent("twist") == [
        {"linear": [0.01, 0, 0], "angular": [0, 0, 0.1], "frame": "tool", "duration": 0.5}
    ]


@pytest.mark.parametrize("duration", [0, -0.1, 1.5])
def test_jog_duration_outside_0_1_s_is_422(api, fake, duration):
    r = api.post(
        "/api/v1/jog/twist", json={"linear": [0.01, 0, 0], "duration": duration}, headers=AUTH
    )
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["body", "duration"]


def test_joint_jog_needs_one_value_per_joint(api, fake):
    r = api.post("/api/v1/jog/joints", json={"velocity": [0.1, 0.0]}, headers=AUTH)
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["body", "velocity"]
    assert "12" in r.json()["message"]
    assert fake.sent("joints") == []


def test_joint_jog_by_index_is_sent(api, fake):
    r = api.post("/api/v1/jog/joints", json={"velocity": {"3": 0.2}, "duration": 0.2}, headers=AUTH)
    assert r.status_code == 202
    assert fake.sent("joints") == [{"velocity": {"3": 0.2}, "duration": 0.2}]


def test_joint_jog_index_out_of_range_is_422(api, fake):
    r = api.post("/api/v1/jog/joints", json={"velocity": {"12": 0.2}}, headers=AUTH)
    assert r.status_code == 422
    assert "out of range" in r.json()["message"]


@pytest.mark.parametrize(
    ("velocity", "says"),
    [
        ({"-1": 0.2}, "joint index '-1'"),
        ({"x": 0.2}, "joint index 'x'"),
        (0.2, "a list of velocities, one per joint, or an object"),
        ("fast", "a list of velocities, one per joint, or an object"),
    ],
)
def test_a_malformed_joint_jog_says_what_is_wrong_with_the_form_given(api, fake, velocity, says):
    """One error about the form the client sent, not both forms' errors (a plain union's)."""
    r = api.post("/api/v1/jog/joints", json={"velocity": velocity}, headers=AUTH)
    assert r.status_code == 422
    detail = r.json()["detail"]
    assert len(detail) == 1, detail
    assert says in r.json()["message"]
    assert fake.sent("joints") == []


# --- stop, enable, lease ------------------------------------------------------------------------


def test_lease_conflict_is_409_naming_the_holder(api, fake):
    r = api.post("/api/v1/lease", headers={**AUTH, "X-Client-Id": "alice"})
    assert r.status_code == 200 and r.json()["holder"] == "alice" and r.json()["yours"] is True
    r = api.put("/api/v1/target", json=home_pose(fake), headers={**AUTH, "X-Client-Id": "bob"})
    assert r.status_code == 409
    assert r.json()["holder"] == "alice"
    assert "alice" in r.json()["detail"]
    assert fake.sent("target") == []
    r = api.post("/api/v1/lease", headers={**AUTH, "X-Client-Id": "bob"})
    assert r.status_code == 409 and r.json()["holder"] == "alice"


def test_stop_without_the_lease_latches_estop(api, fake):
    api.post("/api/v1/lease", headers={**AUTH, "X-Client-Id": "alice"})
    r = api.post("/api/v1/stop", headers={**AUTH, "X-Client-Id": "bob"})
    assert r.status_code == 200
    assert r.json()["code"] == "ESTOP" and r.json()["stop_latched"] is True
    assert fake.sent("stop") == [None]


def test_enable_needs_the_lease(api, fake):
    fake.stop("x")
    api.post("/api/v1/lease", headers={**AUTH, "X-Client-Id": "alice"})
    r = api.post("/api/v1/enable", headers={**AUTH, "X-Client-Id": "bob"})
    assert r.status_code == 409 and r.json()["holder"] == "alice"
    r = api.post("/api/v1/enable", headers={**AUTH, "X-Client-Id": "alice"})
    assert r.status_code == 200 and r.json()["enabled"] is True


def test_implicit_lease_is_taken_and_expires(api, fake, lease):
    r = api.put("/api/v1/target", json=home_pose(fake), headers={**AUTH, "X-Client-Id": "carol"})
    assert r.status_code == 202
    info = lease.info(time.monotonic())
    assert info.holder == "carol" and info.expires_at is not None
    assert lease.info(time.monotonic() + 3.5) is None


def test_release_lease_frees_it_for_others(api, fake):
    api.post("/api/v1/lease", headers={**AUTH, "X-Client-Id": "alice"})
    r = api.delete("/api/v1/lease", headers={**AUTH, "X-Client-Id": "alice"})
    assert r.json()["released"] is True and r.json()["holder"] is None
    r = api.put("/api/v1/target", json=home_pose(fake), headers={**AUTH, "X-Client-Id": "bob"})
    assert r.status_code == 202


def test_bad_client_id_header_is_422(api):
    r = api.post("/api/v1/lease", headers={**AUTH, "X-Client-Id": "no spaces allowed"})
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["header", "X-Client-Id"]


# --- configuration ------------------------------------------------------------------------------


def test_get_config_is_flat(api):
    r = api.get("/api/v1/config", headers=AUTH)
    assert r.status_code == 200
    c = r.json()
    assert c["rate_hz"] == 500.0 and "lambda_max" in c and len(c["W"]) == 3


def test_patch_config_applies_and_returns_the_new_config(api, fake):
    r = api.patch(
        "/api/v1/config", json={"lambda_max": 0.03, "damping": "whim", "W": [1, 2, 3]}, headers=AUTH
    )
    assert r.status_code == 200, r.text
    assert r.json()["lambda_max"] == 0.03 and r.json()["damping"] == "whim"
    assert r.json()["W"] == [[1, 0, 0], [0, 2, 0], [0, 0, 3]]
    assert fake.sent("configure") == [{"lambda_max": 0.03, "damping": "whim", "W": [1, 2, 3]}]


@pytest.mark.parametrize(
    ("patch", "field"),
    [
        ({"threshold": 2.0}, "threshold"),
        ({"rate_hz": 10}, "rate_hz"),
        ({"damping": "magic"}, "damping"),
        ({"v_max": [0.2] * 11}, "v_max"),
        ({"v_max": [5.0] * 12}, "v_max"),
        ({"W": [[1, 2, 0], [0, 1, 0], [0, 0, 1]]}, "W"),
        ({"typo_field": 1}, "typo_field"),
    ],
)
def test_invalid_config_patch_is_422_naming_the_field_and_not_sent(api, fake, patch, field):
    r = api.patch("/api/v1/config", json=patch, headers=AUTH)
    assert r.status_code == 422, r.text
    assert field in r.json()["detail"][0]["loc"]
    assert fake.sent("configure") == []


def test_config_without_controller_answer_is_503(api, fake):
    fake.answers_config = False
    r = api.get("/api/v1/config", headers=AUTH)
    assert r.status_code == 503
    assert "did not answer" in r.json()["detail"]


# --- WebSocket --------------------------------------------------------------------------------


def ws_url(**query) -> str:
    query = {"token": TOKEN, "rate": 50, **query}
    return "/api/v1/stream?" + "&".join(f"{k}={v}" for k, v in query.items() if v is not None)


def test_websocket_with_foreign_origin_is_refused(api, fake):
    with (
        pytest.raises(WebSocketDenialResponse) as info,
        api.websocket_connect(ws_url(), headers={"Origin": "http://evil.example"}),
    ):
        pass
    assert info.value.status_code == 403
    assert "not allowed" in info.value.json()["detail"]


def test_websocket_without_token_is_refused(api):
    with (
        pytest.raises(WebSocketDenialResponse) as info,
        api.websocket_connect(ws_url(token=None), headers={"Origin": ORIGIN}),
    ):
        pass
    assert info.value.status_code == 401


@pytest.mark.parametrize("rate", ["0", "101", "nan", "fast"])
def test_websocket_rate_out_of_range_is_refused(api, rate):
    with pytest.raises(WebSocketDenialResponse) as info, api.websocket_connect(ws_url(rate=rate)):
        pass
    assert info.value.status_code == 422
    assert "rate" in info.value.json()["detail"]


def test_websocket_accepts_the_bearer_subprotocol_and_streams_state(api, fake):
    with api.websocket_connect(
        "/api/v1/stream?rate=50",
        subprotocols=["cram.v1", f"bearer.{TOKEN}"],
        headers={"Origin": ORIGIN},
    ) as ws:
        assert ws.accepted_subprotocol == "cram.v1"
        hello = ws.receive_json()
        assert hello["type"] == "hello" and hello["heartbeat_timeout_s"] == HEARTBEAT_TIMEOUT_S
        state = ws.receive_json()
        assert state["type"] == "state" and state["state"]["code"] == "IDLE"


def test_websocket_twist_is_forwarded_with_a_short_duration(api, fake):
    with api.websocket_connect(ws_url(client_id="pad1"), headers={"Origin": ORIGIN}) as ws:
        ws.receive_json()
        ws.send_json({"type": "twist", "linear": [0.02, 0, 0], "angular": [0, 0, 0]})
        deadline = time.monotonic() + 2.0
        while not fake.sent("twist") and time.monotonic() < deadline:
            time.sleep(0.01)
    first = fake.sent("twist")[0]
    assert first["linear"] == [0.02, 0, 0] and first["duration"] <= 0.2
    assert fake.calls[0][2] == "pad1"


def test_websocket_heartbeat_silence_stops_the_jog(api, fake):
    with api.websocket_connect(ws_url(), headers={"Origin": ORIGIN}) as ws:
        ws.receive_json()
        ws.send_json({"type": "twist", "linear": [0.02, 0, 0]})
        for _ in range(5):  # 250 ms of heartbeats: the server keeps refreshing the jog
            time.sleep(0.05)
            ws.send_json({"type": "heartbeat"})
        refreshed = len(fake.sent("twist"))
        t_silent = time.monotonic()
        deadline = t_silent + 1.0
        while time.monotonic() < deadline:
            zeros = [t for t in fake.sent("twist") if not any(t["linear"])]
            if zeros:
                break
            time.sleep(0.01)
        stopped_after = time.monotonic() - t_silent
        n_after_stop = len(fake.sent("twist"))
        time.sleep(0.2)
        assert len(fake.sent("twist")) == n_after_stop  # nothing re-sent after the stop
    assert refreshed >= 3  # first send plus refreshes
    assert zeros and zeros[0]["duration"] <= 0.1
    # never before 200 ms of silence; soon after (the slack is for a loaded test machine)
    assert HEARTBEAT_TIMEOUT_S <= stopped_after + 0.02 < 0.6


def test_websocket_nan_message_is_an_error_naming_the_field(api, fake):
    with api.websocket_connect(ws_url(), headers={"Origin": ORIGIN}) as ws:
        ws.receive_json()
        ws.send_text('{"type": "twist", "linear": [NaN, 0, 0]}')
        ws.send_text('{"type": "twist", "linear": [1e400, 0, 0]}')
        ws.send_text('{"type": "twist", "linear": [0, 0, 0], "extra": 1}')
        errors = []
        while len(errors) < 3:
            msg = ws.receive_json()
            if msg["type"] == "error":
                errors.append(msg)
    assert errors[0]["status"] == 422 and "NaN" in errors[0]["detail"]
    assert "twist.linear.0" in errors[1]["detail"]
    assert "extra" in errors[2]["detail"]
    assert fake.sent("twist") == []


def test_websocket_jog_without_lease_is_an_error_naming_the_holder(api, fake):
    api.post("/api/v1/lease", headers={**AUTH, "X-Client-Id": "alice"})
    with api.websocket_connect(ws_url(client_id="bob"), headers={"Origin": ORIGIN}) as ws:
        ws.receive_json()
        ws.send_json({"type": "twist", "linear": [0.02, 0, 0]})
        msg = ws.receive_json()
        while msg["type"] != "error":
            msg = ws.receive_json()
    assert msg["status"] == 409 and msg["holder"] == "alice"
    assert fake.sent("twist") == []


def test_websocket_disconnect_releases_a_held_jog(api, fake):
    with api.websocket_connect(ws_url(), headers={"Origin": ORIGIN}) as ws:
        ws.receive_json()
        ws.send_json({"type": "twist", "linear": [0.02, 0, 0]})
        time.sleep(0.05)
    deadline = time.monotonic() + 1.0
    while time.monotonic() < deadline and not any(not any(t["linear"]) for t in fake.sent("twist")):
        time.sleep(0.01)
    assert not any(fake.sent("twist")[-1]["linear"])


# --- security helpers ---------------------------------------------------------------------------


def test_origin_policy_allows_own_viser_and_extra_origins():
    policy = OriginPolicy("127.0.0.1", 8000, "http://127.0.0.1:8080", ["https://ops.example"])
    assert policy.allows("http://127.0.0.1:8000")
    assert policy.allows("http://localhost:8000")
    assert policy.allows("http://localhost:8080")
    assert policy.allows("https://ops.example:443")
    assert policy.allows(None)  # not a browser: the token decides
    assert not policy.allows("http://127.0.0.1:9999")
    assert not policy.allows("http://evil.example")
    assert not policy.allows("null")


def test_origin_policy_on_a_wildcard_host_allows_the_same_host_only():
    policy = OriginPolicy("0.0.0.0", 8000, None)
    assert policy.allows("http://robot.lan:8000", "robot.lan:8000")
    assert not policy.allows("http://evil.example:8000", "robot.lan:8000")


def test_websocket_credentials_from_subprotocol_query_or_header():
    assert websocket_credentials(None, ["cram.v1", "bearer.abc"], None) == ("abc", "cram.v1")
    assert websocket_credentials(None, ["bearer.abc"], None) == ("abc", "bearer.abc")
    assert websocket_credentials("q", [], None) == ("q", None)
    assert websocket_credentials(None, [], "Bearer h") == ("h", None)


# --- console, OpenAPI -------------------------------------------------------------------------


def test_console_page_is_served_without_token_with_a_strict_csp(api):
    r = api.get("/")
    assert r.status_code == 200 and "console" in r.text
    csp = r.headers["content-security-policy"]
    assert "default-src 'self'" in csp and "frame-src 'self' http://127.0.0.1:18080" in csp
    assert r.headers["referrer-policy"] == "no-referrer"
    assert r.headers["origin-agent-cluster"] == "?1"  # its own renderer, apart from the scene
    assert api.get("/assets/console.js").status_code == 200


def test_openapi_documents_every_endpoint_under_api_v1(api):
    r = api.get("/openapi.json")
    assert r.status_code == 200
    paths = set(r.json()["paths"])
    for path in ("/health", "/state", "/target", "/jog/twist", "/jog/joints", "/stop", "/enable"):
        assert f"/api/v1{path}" in paths
    assert {"/api/v1/config", "/api/v1/lease", "/api/v1/info"} <= paths
    assert api.get("/docs").status_code == 200


def test_create_app_refuses_an_empty_token(fake, lease, robot):
    with pytest.raises(ValueError, match="empty token"):
        create_app(client=fake, lease=lease, token="", robot=robot)


# --- schemathesis -----------------------------------------------------------------------------


def _schema_app():
    robot = load_robot()
    fake = FakeController(robot)
    app = create_app(client=fake, lease=ControlLease(), token=TOKEN, robot=robot, api_port=18000)
    fake.publish()
    return app


schema = schemathesis.openapi.from_asgi("/openapi.json", _schema_app())
schema.config.generation.update(
    modes=[GenerationMode.POSITIVE, GenerationMode.NEGATIVE], max_examples=20
)
# Not checked: positive_data_acceptance. Some valid-by-schema inputs are refused on purpose:
# a quaternion off unit norm, a joint jog of the wrong length, a call while the lease is held
# or the controller stopped. Everything else runs, negative_data_rejection included.
CHECKS = [
    st_checks.not_a_server_error,
    st_checks.status_code_conformance,
    st_checks.content_type_conformance,
    st_checks.response_schema_conformance,
    st_checks.negative_data_rejection,
    st_checks.ignored_auth,
]


@schema.parametrize()
@settings(
    max_examples=20,
    deadline=None,
    suppress_health_check=list(HealthCheck),
    derandomize=True,
    database=None,
)
def test_openapi_fuzz_has_no_server_errors_and_rejects_invalid_data(case):
    case.call_and_validate(headers={**AUTH, **(case.headers or {})}, checks=CHECKS)


def test_json_safe_error_never_echoes_nan(api):
    r = put_raw(api, '{"position": [NaN, NaN, NaN], "wxyz": [NaN, 0, 0, 0]}')
    assert r.status_code == 422
    json.loads(r.text)  # strict JSON
    assert "NaN" not in r.text and "nan" not in r.text.lower().replace("finite", "")
