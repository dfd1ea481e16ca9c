"""The API end to end: a real `cram-teleop serve --headless --with-drive-sim` on loopback.

The server (controller and simulated drive as subprocesses, Zenoh between them) comes from
the `cram_server` fixture of the `cram_teleop.testing` pytest plugin (entry point);
requests go over real sockets with raw httpx and `websockets`, so nothing of the app is
bypassed.
"""

from __future__ import annotations

import json
import threading
import time

import httpx
import numpy as np
import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

pytestmark = pytest.mark.slow


@pytest.fixture
def server(cram_server):
    """The shared server, enabled, at its start pose, lease free."""
    cram_server.reset()
    return cram_server


@pytest.fixture
def http(server):
    with httpx.Client(
        base_url=server.url + "/api/v1",
        headers={"Authorization": f"Bearer {server.token}"},
        timeout=15.0,
    ) as client:
        yield client


def state(http) -> dict:
    r = http.get("/state")
    assert r.status_code == 200, r.text
    return r.json()


def ws_uri(server, **query) -> str:
    q = "&".join(f"{k}={v}" for k, v in {"rate": 50, **query}.items())
    return f"ws://127.0.0.1:{server.api_port}/api/v1/stream?{q}"


def test_health_is_public_and_sees_controller_and_drive(server):
    r = httpx.get(server.url + "/api/v1/health", timeout=5)
    assert r.status_code == 200
    assert r.json()["controller"] is True and r.json()["drive_connected"] is True


def test_missing_and_wrong_token_are_401(server):
    missing = httpx.get(server.url + "/api/v1/state", timeout=5)
    wrong = httpx.post(
        server.url + "/api/v1/stop", headers={"Authorization": "Bearer nope-nope"}, timeout=5
    )
    assert missing.status_code == 401 and wrong.status_code == 401
    assert missing.headers["www-authenticate"].startswith("Bearer")
    assert wrong.headers["www-authenticate"].startswith("Bearer")


@pytest.mark.parametrize("bad", ["NaN", "Infinity", "1e400"])
def test_non_finite_target_is_422_naming_the_field(http, bad):
    body = f'{{"position": [0.6, {bad}, 1.0], "wxyz": [1, 0, 0, 0]}}'
    r = http.put("/target", content=body, headers={"Content-Type": "application/json"})
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["body", "position", 1]
    assert "position.1" in r.json()["message"]


def test_extra_field_is_422(http, server):
    r = http.put("/target", json={**server.home, "frame": "base"})
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["body", "frame"]


def test_oversized_bodies_are_413_by_length_and_by_stream(http):
    big = b'{"pad": "' + b"x" * 70_000 + b'"}'
    r = http.patch("/config", content=big, headers={"Content-Type": "application/json"})
    assert r.status_code == 413

    def chunks():
        yield b'{"pad": "'
        for _ in range(20):
            yield b"x" * 4096
        yield b'"}'

    r = http.patch("/config", content=chunks(), headers={"Content-Type": "application/json"})
    assert r.status_code == 413
    assert "65536" in r.json()["detail"]


def test_websocket_with_foreign_origin_is_refused(server):
    with pytest.raises(InvalidStatus) as info:
        connect(
            ws_uri(server, token=server.token), origin="http://evil.example", open_timeout=5
        ).close()
    assert info.value.response.status_code == 403
    own = f"http://127.0.0.1:{server.api_port}"
    with connect(ws_uri(server, token=server.token), origin=own, open_timeout=5) as ws:
        assert json.loads(ws.recv(timeout=5))["type"] == "hello"


def test_websocket_without_token_is_refused(server):
    with pytest.raises(InvalidStatus) as info:
        connect(ws_uri(server), open_timeout=5).close()
    assert info.value.response.status_code == 401


def test_lease_conflict_is_409_naming_the_holder_and_stop_needs_no_lease(http, server):
    alice = {"X-Client-Id": "alice"}
    bob = {"X-Client-Id": "bob"}
    assert http.post("/lease", headers=alice).status_code == 200
    try:
        r = http.put("/target", json=server.home, headers=bob)
        assert r.status_code == 409
        assert r.json()["holder"] == "alice" and "alice" in r.json()["detail"]
        r = http.post("/stop", headers=bob)
        assert r.status_code == 200 and r.json()["code"] == "ESTOP"
        assert state(http)["code"] == "ESTOP"
        assert http.post("/enable", headers=bob).status_code == 409
        assert http.post("/enable", headers=alice).json()["enabled"] is True
    finally:
        http.delete("/lease", headers=alice)


def test_wait_true_reaches_a_nearby_target_with_small_errors(http, server):
    p = np.array(server.home["position"]) + np.array([0.02, -0.01, 0.01])
    target = {"position": p.tolist(), "wxyz": server.home["wxyz"]}
    r = http.put("/target", params={"wait": "true", "timeout": 5}, json=target)
    assert r.status_code == 200, r.text
    result = r.json()
    assert result["reached"] is True and result["reason"] == "converged"
    assert result["error_position"] <= 5e-4 and result["error_rotation"] <= 0.01
    ee = np.array(state(http)["ee"]["position"])
    assert np.linalg.norm(ee - p) <= 1e-3


def test_unreachable_target_is_accepted_and_a_short_wait_times_out(http, server):
    stall_time = http.get("/config").json()["stall_time_s"]
    timeout = 0.5 * stall_time  # shorter than a stall can be detected: a plain timeout
    target = {"position": [0.6, 0.6, 5.0], "wxyz": server.home["wxyz"]}  # 5 m up: out of reach
    t0 = time.monotonic()
    r = http.put("/target", params={"wait": "true", "timeout": timeout}, json=target)
    assert r.status_code == 200
    result = r.json()
    assert result["reached"] is False and result["reason"] == "timeout"
    assert result["error_position"] > 1.0
    assert timeout <= time.monotonic() - t0


class StateSampler:
    """Polls GET /state in a thread (its own connection) and keeps every distinct status."""

    def __init__(self, server) -> None:
        self._client = httpx.Client(
            base_url=server.url + "/api/v1",
            headers={"Authorization": f"Bearer {server.token}"},
            timeout=5.0,
        )
        self.states: list[dict] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            s = self._client.get("/state").json()
            if not self.states or s["tick"] != self.states[-1]["tick"]:
                self.states.append(s)
            time.sleep(0.005)

    def __enter__(self) -> StateSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(10)
        self._client.close()


def sample_states(http, seconds: float) -> list[dict]:
    """Distinct statuses seen by polling /state for `seconds`."""
    out: list[dict] = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        s = state(http)
        if not out or s["tick"] != out[-1]["tick"]:
            out.append(s)
        time.sleep(0.005)
    return out


@pytest.mark.parametrize("distance_m", [0.03, 0.05])
def test_wait_true_answers_reached_only_when_settled(http, server, distance_m):
    """After `reached: true` the error stays within the configured tolerance (0.5 s)."""
    config = http.get("/config").json()
    tol_p, tol_r = config["converged_position_m"], config["converged_rotation_rad"]
    p = np.array(server.home["position"]) + np.array([distance_m, 0.0, 0.0])
    target = {"position": p.tolist(), "wxyz": server.home["wxyz"]}
    r = http.put("/target", params={"wait": "true", "timeout": 10}, json=target)
    assert r.status_code == 200, r.text
    result = r.json()
    assert result["reached"] is True and result["reason"] == "converged", result
    after = sample_states(http, 0.5)
    assert len(after) >= 5, "too few statuses sampled"
    for s in after:
        assert s["target"] is not None and np.allclose(s["target"]["position"], p, atol=1e-9)
        assert s["error_position"] <= tol_p, f"{s['error_position'] * 1e3:.3f} mm after reached"
        assert s["error_rotation"] <= tol_r
        assert s["activity"] == "CONVERGED" and s["code"] == "CONVERGED"


def test_unreachable_target_answers_unreachable_after_the_stall_and_rests(http, server):
    target = {"position": [0.6, 0.6, 5.0], "wxyz": server.home["wxyz"]}  # 5 m up: out of reach
    with StateSampler(server) as sampler:
        r = http.put("/target", params={"wait": "true", "timeout": 20}, json=target)
        answered = len(sampler.states)
        time.sleep(1.0)  # the command after the answer
    assert r.status_code == 200, r.text
    result = r.json()
    assert result["reached"] is False and result["reason"] == "unreachable", result
    assert result["code"] == "UNREACHABLE" and result["error_position"] > 1.0
    ours = [s for s in sampler.states if s["target"] and s["target"]["position"][2] == 5.0]
    t = np.array([s["time"] for s in ours])  # the controller's clock
    err = np.array([s["error_position"] for s in ours])
    # the stall: from when on the error never again shrinks by 1 mm
    later_min = np.minimum.accumulate(err[::-1])[::-1]
    t_stall = t[int(np.argmax(later_min >= err - 1e-3))]
    t_given_up = next(s["time"] for s in ours if s["activity"] == "UNREACHABLE")
    assert t_given_up - t_stall <= 2.0, f"unreachable {t_given_up - t_stall:.2f} s after the stall"
    # From the status the answer was given on: the first UNREACHABLE one. (A GET the sampler
    # sent before the answer can come back after it on a busy machine, so the samples taken
    # after the answer returned may begin with a status from before it, still braking.)
    given_up_tick = next(s["tick"] for s in ours if s["activity"] == "UNREACHABLE")
    rest = [s for s in sampler.states if s["tick"] >= given_up_tick]
    assert len(sampler.states) - answered >= 5, "too few statuses sampled after the answer"
    q = np.array([s["q_command"] for s in rest])
    assert np.ptp(q, axis=0).max() <= 1e-5
    assert all(s["activity"] == "UNREACHABLE" for s in rest)


def test_stream_twist_moves_and_heartbeat_silence_stops_motion(http, server):
    q0 = np.array(state(http)["q_command"])
    uri = ws_uri(server, token=server.token, client_id="streamer")
    with connect(uri, open_timeout=5, max_queue=None) as ws:  # unread states never block
        assert json.loads(ws.recv(timeout=5))["type"] == "hello"
        ws.send(json.dumps({"type": "twist", "linear": [0.0, 0.0, -0.05], "angular": [0, 0, 0]}))
        for _ in range(8):  # 0.4 s of heartbeats: the server keeps the jog going
            time.sleep(0.05)
            ws.send(json.dumps({"type": "heartbeat"}))
        # read after the send: a stall of this process in between makes it later, which only
        # shortens the delay judged below
        last_heartbeat = time.monotonic()
        moving = np.array(state(http)["q_command"])
        # The stream's states (50 Hz, none dropped: max_queue=None) until 1 s of the
        # controller's clock after the last heartbeat. The stop is judged on the statuses'
        # own `time` (the controller's monotonic clock, the same system clock as this
        # process's), not on when this process polled: a stall of this test no longer
        # counts as the arm still moving.
        streamed, halted = [], []
        deadline = time.monotonic() + 10.0
        while not (halted and streamed and streamed[-1]["time"] >= last_heartbeat + 1.0):
            assert time.monotonic() < deadline, "the stream stopped"
            msg = json.loads(ws.recv(timeout=2))
            if msg["type"] == "state":
                streamed.append(msg["state"])
            elif msg["type"] == "halted":
                halted.append(msg)
    assert np.abs(moving - q0).max() > 1e-3  # it moved while heartbeats came
    qs = np.array([s["q_command"] for s in streamed])
    still = np.abs(qs - qs[-1]).max(axis=1) < 1e-6
    assert still[-1] and not still.all(), "the stream must show the arm moving, then still"
    first_still = len(still) - int(np.argmin(still[::-1]))  # first of the still run at the end
    stopped_after = streamed[first_still]["time"] - last_heartbeat
    # the watchdog fires at 0.25 s; the rest is deceleration (and the 20 ms stream period)
    assert stopped_after < 0.6, f"still {stopped_after:.3f} s after the last heartbeat"
    assert "heartbeat" in halted[0]["reason"]


def test_config_patch_waits_for_the_new_version_and_validates(http):
    before = state(http)["config_version"]
    old = http.get("/config").json()["lambda_max"]
    try:
        r = http.patch("/config", json={"lambda_max": 0.031})
        assert r.status_code == 200 and r.json()["lambda_max"] == 0.031
        assert state(http)["config_version"] > before
        r = http.patch("/config", json={"v_max": [9.0] * 12})
        assert r.status_code == 422 and "v_max" in r.json()["detail"][0]["loc"]
    finally:
        http.patch("/config", json={"lambda_max": old})


def test_malformed_json_is_422_with_a_message(http):
    r = http.put("/target", content=b'{"position": [', headers={"Content-Type": "application/json"})
    assert r.status_code == 422
    assert "malformed JSON" in r.json()["message"]
