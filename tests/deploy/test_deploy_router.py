"""`cram-teleop router`: where its configuration comes from, what `--check` refuses, and its
lifetime as a process (up until SIGTERM, a clean exit; a taken port, exit code 1)."""

from __future__ import annotations

import json
import signal
from pathlib import Path

import pytest
import zenoh
from deploy_helpers import ZENOH_DIR, Proc, cram_argv, free_port

from cram_teleop.app.router import check_with_zenoh, plan_router
from cram_teleop.app.settings import DEFAULT_ENDPOINT
from cram_teleop.cli import build_parser
from cram_teleop.errors import InvalidInput


def write(tmp_path: Path, text: str, name: str = "router.json5") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def test_the_cli_has_the_router_subcommand():
    args = build_parser("router").parse_args(["router", "--listen", "tcp/127.0.0.1:1", "--check"])
    assert args.command == "router" and args.listen == ["tcp/127.0.0.1:1"] and args.check


def test_listen_comes_from_the_flags_then_the_file_then_the_default(tmp_path):
    assert plan_router(None, None).listen == [DEFAULT_ENDPOINT]
    path = write(tmp_path, '{ mode: "router", listen: { endpoints: ["tcp/127.0.0.1:9001"] } }')
    assert plan_router(None, path).listen == ["tcp/127.0.0.1:9001"]
    flags = ["tcp/127.0.0.1:9002", "tcp/127.0.0.1:9003"]
    plan = plan_router(flags, path)
    assert plan.listen == flags
    assert json.loads(plan.config.get_json("listen/endpoints")) == flags
    assert json.loads(plan.config.get_json("mode")) == "router"


def test_multicast_scouting_stays_off_unless_the_file_turns_it_on(tmp_path):
    plan = plan_router(None, None)
    assert json.loads(plan.config.get_json("scouting/multicast/enabled")) is False
    path = write(tmp_path, "{ scouting: { multicast: { enabled: true } } }")
    assert json.loads(plan_router(None, path).config.get_json("scouting/multicast/enabled"))


@pytest.mark.parametrize(
    ("text", "listen", "message"),
    [
        ('{ mode: "client" }', None, "mode"),
        ("{}", ["tcp/127.0.0.1"], "HOST:PORT"),
        ("{}", ["nonsense"], "protocol"),
        ("{}", ["tls/127.0.0.1:7447"], "listen_certificate"),
        ("{ transport: { link: { tls: { root_ca_certificate: '/nope/ca.pem' } } } }", None, "nope"),
        ("{ transport: { link: { tls: { enable_mtls: true } } } }", None, "root_ca"),
        ("{ not json5", None, "invalid zenoh configuration"),
        ('{ transport: { link: { protocols: ["tls"] } } }', ["tcp/127.0.0.1:1"], "allows only"),
    ],
)
def test_bad_configurations_are_refused_with_a_reason(tmp_path, text, listen, message):
    with pytest.raises(InvalidInput, match=message):
        plan_router(listen, write(tmp_path, text))


def test_a_certificate_that_does_not_match_its_key_is_refused(certs, tmp_path):
    text = (ZENOH_DIR / "router-secure.json5").read_text(encoding="utf-8")
    text = text.replace("/etc/cram/certs/router-key.pem", f"{certs}/drive-key.pem")
    text = text.replace("/etc/cram/certs", str(certs))
    with pytest.raises(InvalidInput, match="do not load or match"):
        plan_router(["tls/127.0.0.1:7447"], write(tmp_path, text))


def test_zenoh_checks_the_acl_without_binding_a_port(tmp_path):
    acl = {
        "enabled": True,
        "default_permission": "deny",
        "rules": [
            {"id": "r", "messages": ["put"], "permission": "allow", "key_exprs": ["cram/**"]}
        ],
        "subjects": [{"id": "s", "cert_common_names": ["cram-server"]}],
        "policies": [{"rules": ["no-such-rule"], "subjects": ["s"]}],
    }
    path = write(tmp_path, json.dumps({"access_control": acl}))
    plan = plan_router([f"tcp/127.0.0.1:{free_port()}"], path)
    with pytest.raises(InvalidInput, match="no-such-rule"):
        check_with_zenoh(plan)


def test_the_router_serves_until_sigterm_and_a_taken_port_is_exit_code_1():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    first = Proc("router", cram_argv("router", "--listen", endpoint))
    try:
        first.wait_for("zenoh router", timeout=30.0)
        with zenoh.open(client_config(endpoint)) as session:  # it routes
            assert session.info.routers_zid()
        second = Proc("router-2", cram_argv("router", "--listen", endpoint))
        assert second.proc.wait(timeout=30) == 1, second.output()
        assert "cannot open" in second.output()
        second.stop()
        first.proc.send_signal(signal.SIGTERM)
        assert first.proc.wait(timeout=10) == 0, first.output()
    finally:
        first.stop()


def client_config(endpoint: str) -> zenoh.Config:
    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    return config
