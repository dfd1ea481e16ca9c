"""Starting with an environment: `--environment FILE` and `CRAM_ENVIRONMENT` reach the
controller (also through `serve`); a bad file or a start in collision exits with 2 and a
message naming the file and the problem, in a real process."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cram_teleop.app.controller_proc import build_controller
from cram_teleop.app.settings import (
    ControllerSettings,
    ServeSettings,
    controller_values,
    load_settings,
    named_poses,
)
from cram_teleop.core import description
from cram_teleop.core.robot import load_robot
from cram_teleop.errors import InvalidInput

BAY = description.robot_description_dir() / "environments" / "wing_bay.urdf"


def _env_urdf(body: str) -> str:
    return (
        f'<?xml version="1.0"?>\n<robot name="test_env">\n  <link name="root"/>\n{body}</robot>\n'
    )


def _obstacle(shape: str, xyz: str = "0 0 3") -> str:
    return (
        f'  <link name="thing"><collision><geometry>{shape}</geometry></collision></link>\n'
        '  <joint name="thing_j" type="fixed"><parent link="root"/><child link="thing"/>'
        f'<origin xyz="{xyz}"/></joint>\n'
    )


def _at_home_tip() -> str:
    """A sphere of 5 cm around CRAM's tip at its default start (home): in collision."""
    p = load_robot().fk(np.array(named_poses()["home"]))[:3, 3]
    return _env_urdf(_obstacle('<sphere radius="0.05"/>', " ".join(f"{v:.6f}" for v in p)))


BAD = {
    "malformed": ('<robot name="x"><link name="root"/><link', "malformed"),
    "missing_mesh": (_env_urdf(_obstacle('<mesh filename="nowhere.stl"/>')), "nowhere.stl"),
    "non_finite": (_env_urdf(_obstacle('<box size="nan 1 1"/>')), "finite"),
    "in_collision": (_at_home_tip(), "in collision"),
}


def _run(args: list[str], env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "cram_teleop.cli", *args],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, **(env or {})},
    )


@pytest.mark.parametrize("case", sorted(BAD))
def test_the_controller_exits_2_naming_the_file_and_the_problem(tmp_path, case):
    text, problem = BAD[case]
    path = tmp_path / f"{case}.urdf"
    path.write_text(text, encoding="utf-8")
    r = _run(["controller", "--environment", str(path), "--no-record", "--no-realtime"])
    assert r.returncode == 2, r.stderr
    assert str(path) in r.stderr and problem in r.stderr, r.stderr


def test_cram_environment_is_the_setting_of_the_controller_process(tmp_path):
    path = tmp_path / "in_collision.urdf"
    path.write_text(BAD["in_collision"][0], encoding="utf-8")
    r = _run(["controller", "--no-record", "--no-realtime"], {"CRAM_ENVIRONMENT": str(path)})
    assert r.returncode == 2 and str(path) in r.stderr and "in collision" in r.stderr


@pytest.mark.parametrize("case", ["malformed", "in_collision"])
def test_serve_exits_2_before_starting_anything(tmp_path, case):
    text, problem = BAD[case]
    path = tmp_path / f"{case}.urdf"
    path.write_text(text, encoding="utf-8")
    r = _run(["serve", "--environment", str(path), "--headless", "--no-record"])
    assert r.returncode == 2
    out = r.stdout + r.stderr
    assert str(path) in out and problem in out, out


def test_serve_passes_the_environment_to_the_controller_child(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # a relative path is made absolute for the child
    settings = load_settings(ServeSettings, {"environment": Path("bay.urdf")})
    values = controller_values(settings)
    assert values["environment"] == tmp_path / "bay.urdf"
    from cram_teleop.app.supervisor import child_env

    assert child_env(values)["CRAM_ENVIRONMENT"] == str(tmp_path / "bay.urdf")


def test_without_an_environment_there_is_no_clearance():
    ctrl = build_controller(load_settings(ControllerSettings, {"record": False}))
    assert ctrl.clearance is None


def test_the_wing_bay_loads_and_the_status_carries_the_clearance():
    settings = load_settings(ControllerSettings, {"environment": BAY, "record": False})
    c = build_controller(settings).clearance
    assert c is not None and c.min_m > 0.005


def test_a_bad_environment_is_an_invalid_input_naming_it(tmp_path):
    path = tmp_path / "bad.urdf"
    path.write_text(BAD["non_finite"][0], encoding="utf-8")
    settings = load_settings(ControllerSettings, {"environment": path, "record": False})
    with pytest.raises(InvalidInput, match="bad.urdf"):
        build_controller(settings)
