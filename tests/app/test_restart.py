"""A crashed controller, black-box: `serve --with-drive-sim` as a subprocess, its controller
child SIGKILLed, the API and a WebSocket client over real sockets.

While the controller is gone: POST /stop succeeds (it is what the controller starts in),
targets and jogs are 503, the state says CONTROLLER_LOST. The supervisor's restart comes up
stopped; a jog a WebSocket client held before the crash never moves the arm again; the
transitions are in the logs and in the restarted controller's session file.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from websockets.sync.client import connect

from cram_teleop.adapters.recorder import read_recording
from cram_teleop.testing import CramServer

pytestmark = pytest.mark.slow

GAP_TIMEOUT_S = 5.0  # the web side notices a silent controller after 0.5 s
RESTART_TIMEOUT_S = 60.0  # a new controller process imports, loads the robot and connects


def children(pid: int) -> list[int]:
    out: list[int] = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        text = (task / "children").read_text().split()
        out += [int(c) for c in text]
    return out


def controller_pid(serve_pid: int) -> int:
    for pid in children(serve_pid):
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        if b"controller" in argv:
            return pid
    raise AssertionError("serve has no controller child")


def wait_state(http: httpx.Client, pred, timeout: float, what: str) -> dict:
    deadline = time.monotonic() + timeout
    last = None
    while time.monotonic() < deadline:
        r = http.get("/state")
        if r.status_code == 200:
            last = r.json()
            if pred(last):
                return last
        time.sleep(0.02)
    raise AssertionError(f"{what}: not within {timeout:g} s (last state {last})")


class HeldJog:
    """A WebSocket client that sends one joint jog and then only heartbeats (it holds the
    jog, as the console does while a key is down), and records what the server says."""

    def __init__(self, uri: str, velocity: dict[str, float]):
        self.ws = connect(uri, open_timeout=10, max_queue=None)
        assert json.loads(self.ws.recv(timeout=10))["type"] == "hello"
        self.messages: list[dict] = []
        self._stop = threading.Event()
        self.ws.send(json.dumps({"type": "joints", "velocity": velocity}))
        self._threads = [
            threading.Thread(target=self._beat, daemon=True),
            threading.Thread(target=self._read, daemon=True),
        ]
        for t in self._threads:
            t.start()

    def _beat(self) -> None:
        while not self._stop.wait(0.04):
            self.ws.send(json.dumps({"type": "heartbeat"}))

    def _read(self) -> None:
        while not self._stop.is_set():
            try:
                msg = json.loads(self.ws.recv(timeout=0.5))
            except TimeoutError:
                continue
            except Exception:
                return
            if msg.get("type") != "state":
                self.messages.append(msg)

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(2)
        self.ws.close()


def q_over(http: httpx.Client, seconds: float) -> np.ndarray:
    """Commanded and measured joints sampled for `seconds`, shape (k, 2n)."""
    rows = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        s = http.get("/state").json()
        rows.append(np.r_[s["q_command"], s["q_measured"]])
        time.sleep(0.02)
    return np.array(rows)


def test_killed_controller_restarts_stopped_and_a_held_jog_never_moves_the_arm(tmp_path):
    data = tmp_path / "data"
    server = CramServer(record=True, data_dir=data, extra_args=["--log-level", "INFO"])
    with server:
        headers = {"Authorization": f"Bearer {server.token}"}
        http = httpx.Client(base_url=server.url + "/api/v1", headers=headers, timeout=15.0)
        uri = (
            f"ws://127.0.0.1:{server.api_port}/api/v1/stream?rate=50&client_id=api"
            f"&token={server.token}"
        )
        jog = HeldJog(uri, {"1": 0.2})
        try:
            q0 = np.array(http.get("/state").json()["q_command"])
            wait_state(
                http,
                lambda s: abs(s["q_command"][1] - q0[1]) > 0.01,
                10,
                "the held jog moves joint 1",
            )
            os.kill(controller_pid(server.proc.pid), signal.SIGKILL)

            gone = wait_state(
                http, lambda s: s["controller_connected"] is False, GAP_TIMEOUT_S, "gone"
            )
            assert gone["code"] == "CONTROLLER_LOST" and gone["enabled"] is False
            r = http.post("/stop")
            assert r.status_code == 200, r.text
            assert r.json()["controller_connected"] is False and r.json()["stop_latched"]
            target = http.put("/target", json=server.home)
            assert target.status_code == 503, target.text
            assert "controller is gone" in target.json()["detail"]
            joints = http.post("/jog/joints", json={"velocity": {"1": 0.1}, "duration": 0.1})
            assert joints.status_code == 503, joints.text
            assert http.post("/enable").status_code == 503

            back = wait_state(
                http,
                # a restarted controller's first statuses may come before its first drive
                # state (q_measured null): wait for both
                lambda s: s["controller_connected"] and s["q_measured"] is not None,
                RESTART_TIMEOUT_S,
                "restarted",
            )
            assert back["stop_latched"] and not back["enabled"] and back["code"] == "ESTOP"
            # the WebSocket client still holds its jog and beats: nothing moves
            still = q_over(http, 1.0)
            assert np.ptp(still, axis=0).max() < 1e-9, "the arm moved while stopped"
            assert any(m.get("status") == 503 for m in jog.messages), jog.messages
            r = http.post("/enable")
            assert r.status_code == 200 and r.json()["enabled"], r.text
            after = q_over(http, 0.5)
            assert np.ptp(after, axis=0).max() < 1e-9, "the old jog moved the arm after enable"
        finally:
            jog.close()
            http.close()
        log = server.log()
    assert "restarted controller" in log
    assert "safety: controller_start at tick 0: restarted after the previous" in log
    assert "safety: enable" in log and "(by api): explicit enable" in log
    files = sorted(data.glob("session-*.mcap"), key=lambda p: p.stat().st_mtime)
    assert len(files) == 2, files
    events = read_recording(files[-1]).events
    kinds = [e["kind"] for e in events]
    assert kinds[0] == "controller_start" and "restarted" in events[0]["reason"]
    assert "enable" in kinds and "stop" not in kinds  # it never left the stop it started in
    assert read_recording(files[-1]).session["start_stopped"] is True
    assert read_recording(files[0]).session["start_stopped"] is False
