"""The compose topology on the open bus, run as processes: a router (`cram-teleop router`),
the server and the drive in client mode, talking only through the router.

A scripted client moves the arm through the HTTP API and the drive's measured joints follow;
the compose health checks are run against these processes; and, as the control experiment
of the secured bus's tests, a rogue session's commands do reach the drive here.
"""

from __future__ import annotations

import sys
import time

import numpy as np
import pytest
from deploy_helpers import (
    COMPOSE,
    ENV_EXAMPLE,
    ROGUE_SEQ,
    Dockerfile,
    clean_env,
    command_recorder,
    load_compose,
    move_arm,
    put_many,
    read_env_file,
    rogue_command,
    run_check,
    start_topology,
    wait_until,
)

from cram_teleop.adapters.bus import open_session

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def open_bus():
    yield from start_topology("deployopen")


@pytest.fixture(scope="module")
def compose():
    return load_compose(COMPOSE, env=read_env_file(ENV_EXAMPLE))


def test_arm_follows_an_api_target_through_the_router(open_bus):
    final = move_arm_checked(open_bus)
    assert final["drive_connected"]


def move_arm_checked(topology) -> dict:
    final = move_arm(topology)
    q, q_cmd = np.asarray(final["q_measured"]), np.asarray(final["q_command"])
    np.testing.assert_allclose(q, q_cmd, atol=2e-3)
    return final


def _healthcheck_argv(test: list[str], replace: dict[str, str]) -> list[str]:
    """A compose `healthcheck.test` (`CMD ...`) as argv, `python` being this interpreter."""
    assert test[0] == "CMD", f"health checks run without a shell: {test}"
    argv = [replace.get(a, a) for a in test[1:]]
    if argv[0] == "python":
        argv[0] = sys.executable
    return argv


def test_server_health_checks_pass_against_the_running_server(open_bus, compose):
    env = clean_env(CRAM_API_PORT=str(open_bus.api_port))
    test = compose["services"]["server"]["healthcheck"]["test"]
    done = run_check(_healthcheck_argv(test, {}), env)
    assert done.returncode == 0, done.stderr

    dockerfile_check = Dockerfile.read().healthcheck_command()
    done = run_check(
        ["sh", "-c", dockerfile_check.replace("python ", f"{sys.executable} ", 1)], env
    )
    assert done.returncode == 0, done.stderr

    env["CRAM_API_PORT"] = "1"  # nothing there: the check must fail, not pass vacuously
    done = run_check(_healthcheck_argv(test, {}), env)
    assert done.returncode != 0


def test_drive_health_check_sees_the_drive_through_the_router(open_bus, compose):
    test = compose["services"]["drive"]["healthcheck"]["test"]
    argv = _healthcheck_argv(test, {"tcp/router:7447": open_bus.endpoint})
    done = run_check(argv, clean_env(CRAM_ROBOT_ID=open_bus.robot_id))
    assert done.returncode == 0, done.stderr
    done = run_check(argv, clean_env(CRAM_ROBOT_ID="no-such-robot"))
    assert done.returncode == 1, done.stderr


def test_on_the_open_bus_any_client_reaches_the_drive(open_bus):
    """The control experiment for the secured bus: the same rogue puts do get through."""
    rid = open_bus.robot_id
    with (
        open_session("client", [], [open_bus.endpoint]) as witness,
        open_session("client", [], [open_bus.endpoint]) as rogue,
    ):
        commands = command_recorder(witness, rid)
        assert wait_until(lambda: commands.items(), 5.0), "the server's commands never arrived"
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            put_many(
                rogue,
                f"cram/{rid}/joint/command",
                [rogue_command(ROGUE_SEQ + i) for i in range(20)],
            )
            if any(c.seq >= ROGUE_SEQ for c in commands.items()):
                break
        assert any(c.seq >= ROGUE_SEQ for c in commands.items())
