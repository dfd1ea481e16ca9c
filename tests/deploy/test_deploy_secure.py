"""The compose topology on the secured bus: TLS with client certificates (mTLS) and the
router's access control (docker/zenoh/router-secure.json5), with the certificates made by
docker/zenoh/make-certs.sh at test time.

The arm still follows the API; clients without a certificate, or with one from another CA,
cannot connect; and a rogue that can connect (a CA-signed certificate with an unknown name,
or the drive's own identity) puts commands that never reach the drive, watched by a witness
session holding the drive's identity, and by the drive's own `last_command_seq`.
"""

from __future__ import annotations

import sys
import time

import pytest
from deploy_helpers import (
    COMPOSE,
    COMPOSE_SECURE,
    ENV_EXAMPLE,
    ROGUE_SEQ,
    Recorder,
    clean_env,
    command_recorder,
    load_compose,
    move_arm,
    put_many,
    read_env_file,
    rogue_command,
    rogue_state,
    run_check,
    start_topology,
    state_recorder,
    wait_until,
)

from cram_teleop.adapters.bus import BusError, open_session

pytestmark = pytest.mark.slow

ROGUE_SOURCE = "rogue"


@pytest.fixture(scope="module")
def secure_bus(secure_configs):
    yield from start_topology(
        "deploysecure",
        scheme="tls",
        router_config=secure_configs["router"],
        server_config=secure_configs["server"],
        drive_config=secure_configs["drive"],
    )


def client_config(secure_configs, certs, tmp_path, name: str, cert_dir=None):
    """The drive's client config with another certificate (`name`.pem from `cert_dir`)."""
    text = secure_configs["drive"].read_text(encoding="utf-8")
    text = text.replace(f"{certs}/drive.pem", f"{cert_dir or certs}/{name}.pem")
    text = text.replace(f"{certs}/drive-key.pem", f"{cert_dir or certs}/{name}-key.pem")
    path = tmp_path / f"{name}.json5"
    path.write_text(text, encoding="utf-8")
    return path


def test_arm_follows_an_api_target_over_mtls(secure_bus):
    final = move_arm(secure_bus)
    assert final["drive_connected"]


def test_drive_health_check_works_with_the_drive_identity(secure_bus, secure_configs):
    model = load_compose(COMPOSE, COMPOSE_SECURE, env=read_env_file(ENV_EXAMPLE))
    test = model["services"]["drive"]["healthcheck"]["test"]
    replace = {
        "tls/router:7447": secure_bus.endpoint,
        "/etc/cram/zenoh/drive.json5": str(secure_configs["drive"]),
    }
    argv = [replace.get(a, a) for a in test[1:]]
    argv[0] = sys.executable if argv[0] == "python" else argv[0]
    done = run_check(argv, clean_env(CRAM_ROBOT_ID=secure_bus.robot_id))
    assert done.returncode == 0, done.stderr


def test_a_client_without_a_certificate_cannot_connect(secure_bus, secure_configs, tmp_path):
    text = secure_configs["drive"].read_text(encoding="utf-8")
    no_cert = "\n".join(
        line
        for line in text.splitlines()
        if not any(k in line for k in ("enable_mtls", "connect_certificate", "connect_private"))
    )
    path = tmp_path / "no-cert.json5"
    path.write_text(no_cert, encoding="utf-8")
    with pytest.raises(BusError):
        open_session("client", [], [secure_bus.endpoint], path).close()
    with pytest.raises(BusError):  # nor in plain TCP: the router speaks only TLS
        open_session("client", [], [secure_bus.endpoint.replace("tls/", "tcp/")]).close()


def test_a_certificate_from_another_ca_is_refused(secure_bus, secure_configs, certs, tmp_path):
    """An impostor's certificate says CN cram-server, but another CA signed it."""
    path = client_config(secure_configs, certs, tmp_path, "server", certs / "other-ca")
    with pytest.raises(BusError):
        open_session("client", [], [secure_bus.endpoint], path).close()


def test_rogue_commands_never_reach_the_drive(secure_bus, secure_configs, certs, tmp_path):
    rid, ep = secure_bus.robot_id, secure_bus.endpoint
    intruder_config = client_config(secure_configs, certs, tmp_path, "intruder")
    commands_key = f"cram/{rid}/joint/command"
    with (
        open_session("client", [], [ep], secure_configs["drive"]) as drive_witness,
        open_session("client", [], [ep], secure_configs["server"]) as server_witness,
        open_session("client", [], [ep], intruder_config) as intruder,
        open_session("client", [], [ep], secure_configs["drive"]) as drive_identity,
    ):
        commands = command_recorder(drive_witness, rid)
        states = state_recorder(server_witness, rid)
        targets = Recorder(server_witness, f"cram/{rid}/ctrl/target", lambda b: b.decode())
        # the witnesses hear the real server and drive through the router
        assert wait_until(lambda: commands.items() and states.items(), 10.0), (
            f"no traffic seen by the witnesses\n{secure_bus.logs()}"
        )

        rogue_target = (
            f'{{"position": [0.1, 0.2, 1.2], "wxyz": [1, 0, 0, 0], "source": "{ROGUE_SOURCE}"}}'
        )
        deadline = time.monotonic() + 1.5
        i = 0
        while time.monotonic() < deadline:
            batch = [rogue_command(ROGUE_SEQ + i + k) for k in range(20)]
            put_many(intruder, commands_key, batch)
            put_many(drive_identity, commands_key, batch)
            put_many(intruder, f"cram/{rid}/joint/state", [rogue_state(ROGUE_SEQ + i)])
            for session in (intruder, drive_identity):
                session.put(f"cram/{rid}/ctrl/target", rogue_target)
                session.put(f"cram/{rid}/ctrl/event", '{"type": "stop", "source": "rogue"}')
            i += 20
        time.sleep(0.5)  # anything let through would have arrived by now

        seen = commands.items()
        assert len(seen) > 50, "the real server's commands should keep arriving"
        assert not [c for c in seen if c.seq >= ROGUE_SEQ], "a rogue command reached the drive"
        seen_states = states.items()
        assert not [s for s in seen_states if s.seq >= ROGUE_SEQ], "a forged state got through"
        assert all(s.last_command_seq < ROGUE_SEQ for s in seen_states), (
            "the drive applied a rogue command"
        )
        assert not [t for t in targets.items() if ROGUE_SOURCE in t], "a rogue target got through"

    s = secure_bus.get("/api/v1/state").json()
    assert not s["stop_latched"], "a rogue stop event reached the controller"
    assert ROGUE_SOURCE not in (s.get("source") or "")
