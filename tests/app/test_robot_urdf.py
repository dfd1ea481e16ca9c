"""`drive-sim --urdf` and `serve --urdf`: the robot of a URDF reaches the drive as well as the
controller (real subprocesses on 127.0.0.1, a two-joint URDF).

The URDF's limits are narrower than CRAM's, so a drive that silently simulated CRAM would
show it: a wrong joint count on the wire, and a command the URDF forbids accepted.
"""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest
from test_drive_sim import ROOT, Drive, clean_env, free_endpoint, wait_until

from cram_teleop.adapters.bus import JointBus, open_session
from cram_teleop.adapters.wire import Flags, JointState
from cram_teleop.testing import CramServer

SLIDE_ARM_URDF = """<?xml version="1.0"?>
<robot name="slide_arm">
  <link name="base"/><link name="carriage"/><link name="tool"/>
  <joint name="slide" type="prismatic">
    <parent link="base"/><child link="carriage"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-0.2" upper="0.2" velocity="0.5" effort="1"/>
  </joint>
  <joint name="wrist" type="revolute">
    <parent link="carriage"/><child link="tool"/>
    <origin xyz="0 0 0.3" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-0.5" upper="0.5" velocity="1" effort="1"/>
  </joint>
</robot>
"""
N = 2
Q0 = (0.05, 0.1)
INSIDE = np.array([0.1, 0.3])
BEYOND = np.array([0.1, 0.8])  # the wrist's limit is 0.5 rad here (CRAM's revolute: pi/2)


@pytest.fixture
def urdf(tmp_path):
    path = tmp_path / "slide_arm.urdf"
    path.write_text(SLIDE_ARM_URDF)
    return path


def test_drive_sim_simulates_the_robot_of_its_urdf(urdf):
    endpoint = free_endpoint()
    states: list[JointState] = []
    with open_session("peer", [endpoint], []) as session, JointBus(session, "urdf", N) as bus:
        bus.on_state(states.append)
        drive = Drive(
            endpoint, "urdf", "--urdf", str(urdf), "--ee-frame", "tool",
            "--initial-q", ",".join(map(str, Q0)),
        )  # fmt: skip
        try:
            if not wait_until(lambda: bool(states), timeout=20):
                pytest.fail(f"no {N}-joint state from the drive; its log:\n{drive.log()}")
            np.testing.assert_allclose(states[-1].position, Q0, atol=1e-9)

            def send(q, seconds):
                end = time.monotonic() + seconds
                while time.monotonic() < end:
                    bus.publish_command(q, np.zeros(N), Flags.ENABLED)
                    time.sleep(0.005)

            send(INSIDE, 0.5)
            assert wait_until(
                lambda: np.abs(states[-1].position - INSIDE).max() < 1e-3, timeout=5
            ), f"the drive did not follow: {states[-1].position}"
            send(BEYOND, 0.3)  # inside CRAM's limits, beyond the URDF's
            latest = states[-1]
            assert latest.flags & Flags.COMMAND_REJECTED, drive.log()
            assert np.all(np.abs(latest.position) <= [0.2, 0.5])
        finally:
            drive.stop()
    assert bus.dropped == 0  # every state had the URDF's two joints


def test_drive_sim_with_an_initial_q_that_does_not_fit_the_urdf_exits_with_2(urdf):
    proc = subprocess.run(
        [sys.executable, "-m", "cram_teleop.app.drive_sim", "--urdf", str(urdf),
         "--ee-frame", "tool", "--zenoh-connect", free_endpoint()],
        capture_output=True, text=True, timeout=60, env=clean_env(), cwd=ROOT,
    )  # fmt: skip
    # the default start pose is CRAM's (12 joints): a drive that ignored --urdf would run
    assert proc.returncode == 2, proc.stderr
    assert "initial" in proc.stderr.lower() or "12" in proc.stderr, proc.stderr


def test_serve_passes_its_urdf_to_the_drive_as_well_as_the_controller(urdf):
    """Ready means the controller (two joints) sees the drive: a CRAM drive (twelve joints,
    and refusing the two-value start pose) never connects."""
    server = CramServer(
        initial_q=Q0,
        extra_args=["--urdf", str(urdf), "--ee-frame", "tool"],
        startup_timeout=60.0,
    )
    with server:
        state = server.client.state()
        assert len(state["q_command"]) == N
        assert state["drive_connected"]
        np.testing.assert_allclose(state["q_measured"], Q0, atol=1e-6)
