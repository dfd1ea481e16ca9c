"""Adding one tunable to the table reaches the controller, the API, the scene, the recording
and the docs.

The fixture adds one row to `control.tunables.TUNABLES` (nothing else): the controller's
validation takes and refuses it, a real `Controller` applies it on a CONFIG event, the API's
generated `PATCH /config` refuses it out of range (422, before anything is sent) and accepts
it in range, `GET /config` shows it (TestClient and a real uvicorn server), the scene's Tuning
tab shows it with the controller's value and sends an edit of it, a recorded configuration
with it is rebuilt, and the docs' generated table lists it.
"""

from __future__ import annotations

import threading
import time

import httpx
import numpy as np
import pytest
import uvicorn
from fastapi.testclient import TestClient

from cram_teleop.adapters.api import create_app, routes_config
from cram_teleop.adapters.api.http_server import uvicorn_config
from cram_teleop.adapters.recorder import config_from_json
from cram_teleop.adapters.scene import SceneServer
from cram_teleop.control import tunables as table
from cram_teleop.control.config import ControllerConfig, scalar_keys
from cram_teleop.control.controller import Controller, Event, EventKind, MeasuredState, TickInputs
from cram_teleop.control.lease import ControlLease
from cram_teleop.control.tunables import Tunable
from cram_teleop.core.robot import load_robot
from cram_teleop.errors import InvalidInput
from cram_teleop.testing import WELL_CONDITIONED_Q, free_port

ROBOT = load_robot()
TOKEN = "tunable-test-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
GAIN = Tunable(
    "test_gain",
    "1/s",
    "a gain the test adds to the table",
    2.0,
    lo=0.0,
    hi=5.0,
    lo_open=True,
    label="test gain",
    tuning_tab=True,
)


@pytest.fixture
def added(monkeypatch):
    """The table with one more row, and the config routes rebuilt from it (as at import)."""
    monkeypatch.setattr(table, "TUNABLES", (*table.TUNABLES, GAIN))
    monkeypatch.setattr(routes_config, "router", routes_config.build_router())
    return GAIN


class InProcessController:
    """A `ControllerPort` around a real `Controller`: a patch is a CONFIG event of a tick."""

    def __init__(self):
        self.ctrl = Controller(ROBOT, ControllerConfig.from_robot(ROBOT), WELL_CONDITIONED_Q)
        self.t, self.seq = 0.0, 0
        self.configured: list[dict] = []
        self._status = self._tick([])

    def _tick(self, events) -> dict:
        self.t += self.ctrl.config.dt
        self.seq += 1
        measured = MeasuredState(np.asarray(WELL_CONDITIONED_Q), self.seq, self.t)
        _, status = self.ctrl.tick(self.t, TickInputs(measured=measured, events=events))
        return {
            "config_version": status.config_version,
            "rejected": status.rejected,
            "last_rejection": status.last_rejection,
            "enabled": status.enabled,
        }

    def configure(self, patch: dict, source: str) -> None:
        self.configured.append(patch)
        self._status = self._tick([Event(EventKind.CONFIG, config=patch)])

    def get_config(self, timeout: float = 1.0) -> dict | None:
        return self.ctrl.config.to_json()

    @property
    def status(self) -> dict | None:
        return dict(self._status)

    def wait_status(self, predicate, timeout: float) -> dict | None:
        return self.status if predicate(self._status) else None

    def add_status_listener(self, fn) -> None:
        pass

    def report_rejected(self, reason: str, source: str) -> None:
        pass


def app_of(port: InProcessController):
    return create_app(client=port, lease=ControlLease(), token=TOKEN, robot=ROBOT)


def test_the_added_tunable_reaches_the_controllers_validation(added):
    config = ControllerConfig.from_robot(ROBOT)
    assert config.value("test_gain") == 2.0 and config.test_gain == 2.0  # the table's default
    assert "test_gain" in scalar_keys()
    assert config.patched({"test_gain": 5.0}).test_gain == 5.0  # the closed upper bound
    for bad in (5.01, 0.0, -1.0, float("nan")):
        with pytest.raises(InvalidInput) as info:
            config.patched({"test_gain": bad})
        assert str(info.value).startswith("test_gain:")
    with pytest.raises(InvalidInput, match="test_gain"):
        config.patched({"test_gain": "fast"})
    d = config.patched({"test_gain": 0.5}).to_json()
    assert d["test_gain"] == 0.5
    assert ControllerConfig.from_json(ROBOT, d).to_json() == d  # as the web process rebuilds it


def test_without_the_row_the_key_is_unknown():
    with pytest.raises(InvalidInput, match="unknown config field"):
        ControllerConfig.from_robot(ROBOT).patched({"test_gain": 1.0})


def test_a_real_controller_applies_the_added_tunable_on_a_config_event(added):
    port = InProcessController()
    port.configure({"test_gain": 3.0}, "test")
    assert port.status["config_version"] == 1 and port.ctrl.config.test_gain == 3.0
    port.configure({"test_gain": 7.0}, "test")
    assert (
        port.status["rejected"] == 1
        and "test_gain: 7 1/s is out of range" in (port.status["last_rejection"])
    )
    assert port.ctrl.config.test_gain == 3.0  # the refused patch changed nothing


def test_the_api_patch_model_bounds_and_get_config_show_the_added_tunable(added):
    port = InProcessController()
    with TestClient(app_of(port)) as api:
        assert api.get("/api/v1/config", headers=AUTH).json()["test_gain"] == 2.0
        for bad in (5.5, 0.0):
            r = api.patch("/api/v1/config", json={"test_gain": bad}, headers=AUTH)
            assert r.status_code == 422, r.text
            assert r.json()["detail"][0]["loc"] == ["body", "test_gain"]
        assert port.configured == []  # refused by the generated model, nothing sent
        r = api.patch("/api/v1/config", json={"test_gain": 4.0}, headers=AUTH)
        assert r.status_code == 200, r.text
        assert r.json()["test_gain"] == 4.0
        assert api.get("/api/v1/config", headers=AUTH).json()["test_gain"] == 4.0
        schema = api.get("/openapi.json").json()["components"]["schemas"]
        prop = schema["ConfigPatch"]["properties"]["test_gain"]["anyOf"][0]
        assert prop["exclusiveMinimum"] == 0.0 and prop["maximum"] == 5.0


def test_a_real_uvicorn_server_takes_the_added_tunable(added):
    port = InProcessController()
    api_port = free_port()
    server = uvicorn.Server(uvicorn_config(app_of(port), "127.0.0.1", api_port))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + 30.0
        while not server.started:
            if time.monotonic() > deadline or not thread.is_alive():
                raise AssertionError("uvicorn did not start")
            time.sleep(0.05)
        with httpx.Client(base_url=f"http://127.0.0.1:{api_port}/api/v1", headers=AUTH) as http:
            assert http.patch("/config", json={"test_gain": 9.0}).status_code == 422
            r = http.patch("/config", json={"test_gain": 1.5})
            assert r.status_code == 200, r.text
            assert http.get("/config").json()["test_gain"] == 1.5
    finally:
        server.should_exit = True
        thread.join(10.0)


def test_the_docs_generator_lists_the_added_tunable(added):
    rows = [line for line in table.markdown_table().splitlines() if "`test_gain`" in line]
    assert rows == ["| `test_gain` | 1/s | 2 | (0, 5] 1/s | a gain the test adds to the table |"]


def wait_until(pred, timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return bool(pred())


def test_the_scene_tuning_tab_shows_the_added_tunable_and_sends_an_edit(
    added, scene_fake_port, scene_raw_client
):
    port = scene_fake_port
    port.config = ControllerConfig.from_robot(ROBOT).patched({"test_gain": 3.0}).to_json()
    port.push(port.make_status(np.asarray(WELL_CONDITIONED_Q)))
    scene = SceneServer(port, ControlLease(), ROBOT, port=free_port())
    scene.start()
    try:
        raw = scene_raw_client(scene.port)  # the scene runs while someone watches
        assert scene.wait_clients(1, 10)
        raw.owner()
        field = scene._tuning.fields["test_gain"]
        assert wait_until(lambda: field.handle.value == 3.0)  # the controller's, not the default
        raw.gui(field.handle, 4.0)
        assert port.wait_call("configure", lambda c: c[1] == {"test_gain": 4.0})
        raw.gui(field.handle, 9.0)  # out of the table's range: explained, not sent
        rejected = port.wait_call("report_rejected")
        assert rejected is not None and "test_gain" in rejected[1]
        assert not [c for c in port.of("configure") if c[1] == {"test_gain": 9.0}]
    finally:
        scene.stop()


def test_a_recorded_configuration_with_the_added_tunable_is_rebuilt(added):
    d = ControllerConfig.from_robot(ROBOT).patched({"test_gain": 0.25}).to_json()
    assert config_from_json(ROBOT, d).test_gain == 0.25
