"""What `serve` passes on to its controller process is every `ControllerSettings` field."""

from __future__ import annotations

import os

from pydantic import Field

from cram_teleop.app import settings as settings_module
from cram_teleop.app.settings import (
    ControllerSettings,
    ServeSettings,
    controller_values,
    load_settings,
)
from cram_teleop.app.supervisor import child_env


def _loaded_from(env: dict[str, str], cls, monkeypatch):
    for key in [k for k in env if k.startswith("CRAM_")]:
        monkeypatch.setenv(key, env[key])
    return load_settings(cls)


def test_every_controller_setting_reaches_the_controller_through_its_environment(monkeypatch):
    for key in [k for k in os.environ if k.startswith("CRAM_")]:
        monkeypatch.delenv(key)
    serve = ServeSettings(
        rate_hz=250.0,
        status_rate_hz=40.0,
        realtime=False,
        enable_on_connect=False,
        ee_speed_cap=0.1,
        ee_angular_speed_cap=0.5,
        initial_q="straight",
        record=False,
        record_process=False,
        record_max_file_mib=10.0,
        record_max_total_mib=20.0,
        log_level="DEBUG",
        robot_id="cram7",
        api_port=9001,
    )
    values = controller_values(serve)
    assert set(values) == set(ControllerSettings.model_fields)  # no web setting leaks
    child = _loaded_from(child_env(values), ControllerSettings, monkeypatch)
    assert child.model_dump() == {k: getattr(serve, k) for k in ControllerSettings.model_fields}


def test_a_new_controller_setting_reaches_it_without_a_list(monkeypatch):
    class WithGain(settings_module.ControllerSettings):
        test_gain: float = Field(1.0, description="a setting the test adds")

    monkeypatch.setattr(settings_module, "ControllerSettings", WithGain)
    values = settings_module.controller_values(WithGain(test_gain=3.0))
    assert values["test_gain"] == 3.0
