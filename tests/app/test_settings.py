"""Settings: flag > environment > TOML file > default, unknown keys and bad values named."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from cram_teleop.app.settings import (
    CRAM_HOME_Q,
    DEFAULT_ENDPOINT,
    DriveSimSettings,
    ServeSettings,
    ZenohSettings,
    add_zenoh_arguments,
    default_endpoints,
    load_settings,
    settings_from_args,
)
from cram_teleop.core.ik import IKParams
from cram_teleop.errors import InvalidInput


@pytest.fixture(autouse=True)
def clean_env(monkeypatch):
    import os

    for name in list(os.environ):
        if name.startswith("CRAM_"):
            monkeypatch.delenv(name)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser()
    add_zenoh_arguments(p)
    p.add_argument("--rate-hz", type=float, default=argparse.SUPPRESS)
    return p


def test_defaults():
    drive = load_settings(DriveSimSettings)
    assert drive.robot_id == "cram" and drive.zenoh_mode == "peer"
    assert drive.zenoh_listen == [] and drive.zenoh_connect == [DEFAULT_ENDPOINT]
    assert drive.rate_hz == 500 and drive.time_constant_s == 0.02
    assert drive.watchdog_s == 0.1 and drive.lease_ms == 500
    assert len(drive.initial_q) == 12
    server = load_settings(ZenohSettings)
    assert server.zenoh_listen == [DEFAULT_ENDPOINT] and server.zenoh_connect == []


def harmonic_isotropy_at(q) -> float:
    from cram_teleop.core import measures
    from cram_teleop.core.robot import load_robot

    robot = load_robot()
    _, J = robot.kinematics(np.asarray(q, dtype=float))
    return float(measures.harmonic_isotropy(measures.jacobian_block(J, robot.is_revolute)))


def test_the_default_start_pose_is_well_conditioned_and_the_same_for_server_and_drive():
    drive = load_settings(DriveSimSettings)
    server = load_settings(ServeSettings)
    assert drive.initial_q == server.initial_q
    # away from the singular straight pose: above the damping threshold H_0 (0.1 by default)
    assert harmonic_isotropy_at(drive.initial_q) > IKParams().threshold


@pytest.mark.parametrize("cls", [DriveSimSettings, ServeSettings])
def test_the_papers_straight_start_is_a_named_pose(cls):
    s = load_settings(cls, {"initial_q": "straight"})
    assert s.initial_q == [0.65] + [0.0] * 11  # the paper's start: q1 = 0.65 m, angles 0
    # singular: the smallest singular value of the block is rounding, so Δ_H is ~0
    assert harmonic_isotropy_at(s.initial_q) < 1e-12
    assert load_settings(cls, {"initial_q": "home"}).initial_q == list(CRAM_HOME_Q)


def test_the_default_start_is_the_scenes_home_preset():
    from cram_teleop.adapters.scene.server import HOME_Q

    assert tuple(CRAM_HOME_Q) == tuple(HOME_Q)


@pytest.mark.parametrize(
    ("role", "mode", "listen", "connect"),
    [
        ("server", "peer", [DEFAULT_ENDPOINT], []),
        ("drive", "peer", [], [DEFAULT_ENDPOINT]),
        ("server", "client", [], [DEFAULT_ENDPOINT]),
        ("drive", "client", [], [DEFAULT_ENDPOINT]),
    ],
)
def test_default_endpoints(role, mode, listen, connect):
    assert default_endpoints(role, mode) == (listen, connect)


def test_client_mode_changes_the_default_endpoints():
    server = load_settings(ZenohSettings, {"zenoh_mode": "client"})
    assert server.zenoh_listen == [] and server.zenoh_connect == [DEFAULT_ENDPOINT]


def test_precedence_flag_env_file_default(tmp_path, monkeypatch):
    toml = tmp_path / "drive.toml"
    toml.write_text('robot_id = "from_file"\nrate_hz = 100.0\nwatchdog_s = 0.3\nlease_ms = 900\n')
    monkeypatch.setenv("CRAM_RATE_HZ", "200")
    monkeypatch.setenv("CRAM_WATCHDOG_S", "0.2")
    args = parser().parse_args(["--config", str(toml), "--rate-hz", "300"])
    s = settings_from_args(DriveSimSettings, args)
    assert s.rate_hz == 300  # flag over env over file
    assert s.watchdog_s == 0.2  # env over file
    assert s.lease_ms == 900 and s.robot_id == "from_file"  # file over default
    assert s.time_constant_s == 0.02  # default


def test_only_flags_actually_passed_override(tmp_path):
    toml = tmp_path / "s.toml"
    toml.write_text('zenoh_mode = "client"\nrobot_id = "r2"\n')
    args = parser().parse_args(["--config", str(toml)])
    assert not hasattr(args, "zenoh_mode") and not hasattr(args, "robot_id")
    s = settings_from_args(ZenohSettings, args)
    assert s.zenoh_mode == "client" and s.robot_id == "r2"


def test_repeatable_endpoint_flags(monkeypatch):
    monkeypatch.setenv("CRAM_ZENOH_CONNECT", "tcp/10.0.0.1:7447")
    args = parser().parse_args(
        [
            "--zenoh-connect",
            "tcp/10.0.0.2:7447",
            "--zenoh-connect",
            "tcp/10.0.0.3:7447",
            "--zenoh-listen",
            "",
        ]
    )
    s = settings_from_args(DriveSimSettings, args)
    assert s.zenoh_connect == ["tcp/10.0.0.2:7447", "tcp/10.0.0.3:7447"]
    assert s.zenoh_listen == []


@pytest.mark.parametrize(
    ("value", "expected"),
    [
        ("tcp/a:1,tcp/b:2", ["tcp/a:1", "tcp/b:2"]),
        ('["tcp/a:1", "tcp/b:2"]', ["tcp/a:1", "tcp/b:2"]),
        ("", []),
    ],
)
def test_list_from_environment(monkeypatch, value, expected):
    monkeypatch.setenv("CRAM_ZENOH_LISTEN", value)
    assert load_settings(ZenohSettings).zenoh_listen == expected


def test_environment_names(monkeypatch):
    monkeypatch.setenv("CRAM_ROBOT_ID", "cram_7")
    monkeypatch.setenv("CRAM_ZENOH_MODE", "client")
    monkeypatch.setenv("CRAM_INITIAL_Q", "0.5," + ",".join(["0.1"] * 11))
    monkeypatch.setenv("CRAM_SOMETHING_ELSE", "ignored: another process's setting")
    s = load_settings(DriveSimSettings)
    assert s.robot_id == "cram_7" and s.zenoh_mode == "client"
    assert s.initial_q == [0.5] + [0.1] * 11


def test_unknown_toml_key_is_named(tmp_path):
    toml = tmp_path / "bad.toml"
    toml.write_text('robot_id = "ok"\nwatchdog = 0.2\n')
    with pytest.raises(InvalidInput) as info:
        load_settings(DriveSimSettings, {}, toml)
    message = str(info.value)
    assert "unknown setting 'watchdog'" in message and str(toml) in message
    assert "watchdog_s" in message  # lists the known ones


def test_missing_and_malformed_toml(tmp_path):
    with pytest.raises(InvalidInput, match="not found"):
        load_settings(ZenohSettings, {}, tmp_path / "nope.toml")
    broken = tmp_path / "broken.toml"
    broken.write_text("robot_id = \n")
    with pytest.raises(InvalidInput, match="not valid TOML"):
        load_settings(ZenohSettings, {}, broken)


@pytest.mark.parametrize("robot_id", ["", "a/b", "cram*", "a b", "ü", "x#y"])
def test_bad_robot_id(robot_id):
    with pytest.raises(InvalidInput, match="robot_id"):
        load_settings(ZenohSettings, {"robot_id": robot_id})


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"zenoh_mode": "router"}, "zenoh_mode"),
        ({"rate_hz": 0}, "rate_hz"),
        ({"watchdog_s": -1}, "watchdog_s"),
        ({"initial_q": "1,x"}, "initial_q"),
        ({"zenoh_config": "/nonexistent.json5"}, "zenoh_config"),
    ],
)
def test_bad_values_are_named(overrides, field):
    with pytest.raises(InvalidInput, match=field):
        load_settings(DriveSimSettings, overrides)


def test_zenoh_config_file_leaves_unset_endpoints_to_the_file(tmp_path):
    cfg = tmp_path / "zenoh.json5"
    cfg.write_text("{}")
    s = load_settings(ZenohSettings, {"zenoh_config": cfg})
    assert s.zenoh_listen is None and s.zenoh_connect is None


def test_non_field_attributes_are_ignored():
    args = argparse.Namespace(func=print, command="drive-sim", robot_id="abc")
    assert settings_from_args(ZenohSettings, args).robot_id == "abc"


def test_recording_caps_have_flags_defaults_and_must_be_consistent():
    from cram_teleop.app.settings import ControllerSettings, add_controller_arguments

    defaults = load_settings(ControllerSettings)
    assert defaults.record and defaults.record_max_total_mib == 1024
    assert defaults.record_max_file_mib == 100
    p = argparse.ArgumentParser()
    add_controller_arguments(p)
    args = p.parse_args(["--record-max-file-mib", "10", "--record-max-total-mib", "50"])
    s = settings_from_args(ControllerSettings, args)
    assert (s.record_max_file_mib, s.record_max_total_mib) == (10, 50)
    with pytest.raises(InvalidInput, match="record_max_file_mib"):
        load_settings(ControllerSettings, {"record_max_file_mib": 200, "record_max_total_mib": 100})
    with pytest.raises(InvalidInput, match="record_max_total_mib"):
        load_settings(ControllerSettings, {"record_max_total_mib": 0})


def test_the_recorder_runs_in_its_own_process_unless_asked_in_process():
    from cram_teleop.app.settings import ControllerSettings, add_controller_arguments

    assert load_settings(ControllerSettings).record_process
    p = argparse.ArgumentParser()
    add_controller_arguments(p)
    s = settings_from_args(ControllerSettings, p.parse_args(["--record-in-process"]))
    assert not s.record_process and s.record
