"""The web side's copy of the environment in force (`ControllerClient.environment`): a sent
environment becomes it only once a controller status reports the swap, and a restarted
controller (its `environment_version` back at 0) brings back the start-up one.

One real Zenoh session (nothing listens: the client's puts go nowhere); statuses are handed
to the client's subscriber callback as the bus would."""

from __future__ import annotations

import json
import socket
from types import SimpleNamespace

import pytest

from cram_teleop.adapters.bus import open_session
from cram_teleop.adapters.ctrl_bus import ControllerClient
from cram_teleop.core import description
from cram_teleop.core.environment import LoadedEnvironment, load_environment, parse_environment

BAY = description.robot_description_dir() / "environments" / "wing_bay.urdf"
BALL = (
    '<?xml version="1.0"?>\n<robot name="ball">\n  <link name="root"/>\n'
    '  <link name="ball"><collision><geometry><sphere radius="0.1"/></geometry></collision>'
    '</link>\n  <joint name="ball_j" type="fixed"><parent link="root"/><child link="ball"/>'
    '<origin xyz="0 0 3"/></joint>\n</robot>\n'
)


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def sample(status: dict):
    return SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: json.dumps(status).encode()))


@pytest.fixture
def client():
    with open_session("peer", [free_endpoint()], []) as session:
        c = ControllerClient(session, "envtest")
        yield c
        c.close()


def test_a_sent_environment_is_in_force_only_once_a_status_reports_it(client):
    bay = LoadedEnvironment(load_environment(BAY), BAY.name)
    client.set_environment(bay)
    client._on_status(sample({"environment": "wing_bay", "environment_version": 0}))
    ball = LoadedEnvironment(parse_environment(BALL), "api")
    client.send_environment(ball, BALL, "test")
    assert client.environment is bay  # sent, not yet reported
    client._on_status(sample({"environment": "wing_bay", "environment_version": 0}))
    assert client.environment is bay
    client._on_status(sample({"environment": "ball", "environment_version": 1}))
    assert client.environment is ball


def test_a_restarted_controller_brings_back_the_start_up_environment(client):
    bay = LoadedEnvironment(load_environment(BAY), BAY.name)
    client.set_environment(bay)
    client._on_status(sample({"environment": "wing_bay", "environment_version": 0}))
    client.send_environment(None, None, "test")  # remove it
    client._on_status(sample({"environment": None, "environment_version": 1}))
    assert client.environment is None
    client._on_status(sample({"environment": "wing_bay", "environment_version": 0}))
    assert client.environment is bay
