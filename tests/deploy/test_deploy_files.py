"""docker/: the compose files, the Dockerfile, the build context and the Zenoh configs, read
as data (Docker cannot run here) and checked against the real CLI, settings and zenoh.

Every service command is parsed by `cram_teleop.cli.build_parser` and its settings built
with the service's environment, as the container would; published ports are on 127.0.0.1;
health checks name a path the API serves; the router image is the installed zenoh version.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import os
import re
import subprocess
from pathlib import Path

import pytest
import zenoh
from deploy_helpers import (
    COMPOSE,
    COMPOSE_SECURE,
    DOCKER,
    ENV_EXAMPLE,
    REPO,
    ZENOH_DIR,
    Dockerfile,
    MissingVariable,
    app_services,
    bind_mounts,
    clean_env,
    cram_argv,
    dockerignore_includes,
    load_compose,
    parse_port,
    read_env_file,
)

from cram_teleop.adapters.bus import build_config
from cram_teleop.app.settings import (
    ControllerSettings,
    DriveSimSettings,
    ServeSettings,
    load_settings,
    settings_from_args,
)
from cram_teleop.cli import SUBCOMMANDS, build_parser
from cram_teleop.errors import InvalidInput

SETTINGS = {"serve": ServeSettings, "drive-sim": DriveSimSettings, "controller": ControllerSettings}
VARIANTS = {"open": (COMPOSE,), "secure": (COMPOSE, COMPOSE_SECURE)}
HEALTH_PATH = "/api/v1/health"


def example_env() -> dict[str, str]:
    return read_env_file(ENV_EXAMPLE)


@pytest.fixture(params=sorted(VARIANTS))
def model(request) -> dict:
    return load_compose(*VARIANTS[request.param], env=example_env())


def parse_cli(argv: list[str]) -> argparse.Namespace:
    """argv through the real parser (argparse's message is in the captured stderr)."""
    assert argv and argv[0] in SUBCOMMANDS, f"not a cram-teleop subcommand: {argv}"
    try:
        return build_parser(argv[0]).parse_args(argv)
    except SystemExit as exc:
        raise AssertionError(f"cram-teleop rejects {argv} (exit {exc.code})") from None


def container_settings(service: dict, monkeypatch):
    """The settings the service's command and environment give inside its container.

    Container paths of bind mounts (e.g. /etc/cram/zenoh/server.json5) are replaced by the
    files they mount from the repository, so that file checks run on the shipped files.
    """
    mounts = bind_mounts(service)
    argv = [str(mounts.get(a, a)) for a in service["command"]]
    args = parse_cli(argv)
    for name in list(os.environ):
        if name.startswith("CRAM_"):
            monkeypatch.delenv(name)
    for key, value in (service.get("environment") or {}).items():
        monkeypatch.setenv(key, str(mounts.get(str(value), value)))
    return argv[0], settings_from_args(SETTINGS[argv[0]], args)


# --- compose -------------------------------------------------------------------------------


def test_router_image_is_the_installed_zenoh_version(model):
    version = importlib.metadata.version("eclipse-zenoh")
    assert model["services"]["router"]["image"] == f"eclipse/zenoh:{version}"


def test_every_app_command_is_accepted_by_the_cli_and_the_settings(model, monkeypatch):
    services = app_services(model)
    assert {"server", "drive"} <= set(services)
    for name, service in services.items():
        sub, settings = container_settings(service, monkeypatch)
        assert settings.zenoh_mode == "client", f"{name} must use the router"
        assert not settings.zenoh_listen, f"{name} listens on nothing in client mode"
        assert [e.split("/", 1)[1] for e in settings.zenoh_connect] == ["router:7447"]
        build_config(
            settings.zenoh_mode,
            settings.zenoh_listen,
            settings.zenoh_connect,
            settings.zenoh_config,
        )
        if sub == "serve":
            assert settings.host == "0.0.0.0" and not settings.headless
            assert settings.data_dir == Path("/data"), "recordings go to the named volume"
            assert settings.token == example_env()["CRAM_TOKEN"]
        assert settings.robot_id == example_env()["CRAM_ROBOT_ID"]


def test_secure_variant_uses_tls_and_the_role_configs(monkeypatch):
    model = load_compose(COMPOSE, COMPOSE_SECURE, env=example_env())
    services = app_services(model)
    for name, config in (("server", "server-secure.json5"), ("drive", "drive-secure.json5")):
        _, settings = container_settings(services[name], monkeypatch)
        assert settings.zenoh_connect == ["tls/router:7447"]
        assert settings.zenoh_config == ZENOH_DIR / config
        mounted = {p.name for p in bind_mounts(services[name]).values()}
        assert mounted == {config, "ca.pem", f"{name}.pem", f"{name}-key.pem"}
    router_mounts = bind_mounts(model["services"]["router"])
    assert router_mounts["/etc/zenoh/router.json5"] == ZENOH_DIR / "router-secure.json5"
    assert not any(
        "ca-key" in str(p) for s in model["services"].values() for p in bind_mounts(s).values()
    )


def test_the_server_needs_an_explicit_token(monkeypatch):
    env = {k: v for k, v in example_env().items() if k != "CRAM_TOKEN"}
    with pytest.raises(MissingVariable, match="CRAM_TOKEN"):
        load_compose(COMPOSE, env=env)
    monkeypatch.delenv("CRAM_TOKEN", raising=False)
    with pytest.raises(InvalidInput, match="token"):  # what the settings would say anyway
        load_settings(ServeSettings, {"host": "0.0.0.0"})


@pytest.mark.parametrize("env_source", ["example", "defaults"])
def test_published_ports_are_on_loopback(env_source):
    env = example_env() if env_source == "example" else {"CRAM_TOKEN": "x" * 16}
    model = load_compose(COMPOSE, env=env)
    published = []
    for name, service in model["services"].items():
        for spec in service.get("ports", []):
            host_ip, host_port, container_port = parse_port(str(spec))
            assert host_ip == "127.0.0.1", f"{name} publishes {spec} beyond this machine"
            published.append((name, int(host_port), int(container_port)))
    api, viser = int(env.get("API_PORT", 8000)), int(env.get("VISER_PORT", 8080))
    assert ("server", api, api) in published and ("server", viser, viser) in published
    assert ("router", int(env.get("ZENOH_PORT", 7447)), 7447) in published


def test_services_have_health_checks_restart_policies_and_ordered_start(model):
    for name, service in model["services"].items():
        assert service.get("restart") in ("unless-stopped", "always", "on-failure"), name
        test = service.get("healthcheck", {}).get("test")
        assert test and test[0] in ("CMD", "CMD-SHELL"), f"{name} has no health check"
    for name, service in app_services(model).items():
        assert service["depends_on"] == {"router": {"condition": "service_healthy"}}, name
        assert service.get("init") is True, f"{name}: serve starts children; use an init"
    server = model["services"]["server"]
    assert "cram-data:/data" in server["volumes"] and "cram-data" in model["volumes"]
    drive_check = " ".join(model["services"]["drive"]["healthcheck"]["test"])
    assert "alive/drive" in drive_check


def test_server_health_checks_name_a_path_the_api_serves(model):
    server_check = " ".join(model["services"]["server"]["healthcheck"]["test"])
    assert HEALTH_PATH in server_check
    assert HEALTH_PATH in Dockerfile.read().healthcheck_command()
    # served with GET by the real app (and without a token: test_deploy_topology runs
    # these checks against a real server)
    assert "get" in api_app().openapi()["paths"][HEALTH_PATH]


def api_app():
    """The real FastAPI app (`create_app`), with a stand-in for the controller.

    Imported directly: the API is part of this project, so a broken import must fail the
    health-check test, not skip it.
    """
    from cram_teleop.adapters import api
    from cram_teleop.control.lease import ControlLease
    from cram_teleop.core.robot import load_robot

    class NoController:
        status = None

        def add_status_listener(self, fn) -> None:
            pass

    return api.create_app(
        client=NoController(), lease=ControlLease(3.0), token="t" * 16, robot=load_robot()
    )


# --- Dockerfile and build context ----------------------------------------------------------


def test_dockerfile_builds_the_app_as_a_non_root_user():
    df = Dockerfile.read()
    assert df.all("FROM") == ["python:3.11-slim"]
    user = df.last("USER")
    assert user and user.split(":")[0] not in ("root", "0")
    assert "pip install ." in " ".join(df.all("RUN"))
    assert json.loads(df.last("ENTRYPOINT")) == ["cram-teleop"]
    default = json.loads(df.last("CMD"))
    parse_cli(default)  # the default command is a real invocation too
    assert {"8000", "8080"} <= set(" ".join(df.all("EXPOSE")).split())
    for src in df.all("COPY"):
        assert src.split()[0] == ".", "the context is filtered by .dockerignore, not by COPY"


def compiled_modules() -> list[str]:
    """The core modules with numba kernels cached on disk (`@njit(..., cache=True)`, or
    the options `_kernels._JIT`, which hold `cache=True`, as `@njit(..., **_JIT)`)."""
    core = REPO / "server" / "cram_teleop" / "core"
    sources = {p.stem: p.read_text(encoding="utf-8") for p in core.glob("*.py")}
    assert '"cache": True' in sources["_kernels"]  # what `**_JIT` means
    return sorted(
        name
        for name, text in sources.items()
        if "@njit(" in text and ("cache=True" in text or "**_JIT)" in text)
    )


def test_make_compiles_every_cached_kernel_module_before_the_tests():
    recipe = (REPO / "Makefile").read_text(encoding="utf-8")
    kernels = recipe[recipe.index("$(KERNELS):") :].split("\n\n")[0]
    assert compiled_modules(), "no compiled module found: the search is wrong"
    for module in compiled_modules():
        assert f"cram_teleop.core.{module}" in kernels, module


def test_dockerfile_compiles_the_kernels_into_a_cache_the_runtime_user_owns():
    df = Dockerfile.read()
    env = " ".join(df.all("ENV"))
    match = re.search(r"NUMBA_CACHE_DIR=(\S+)", env)
    assert match, "numba needs a writable cache directory in the image"
    cache = match.group(1)
    run = " ".join(df.all("RUN"))
    for module in compiled_modules():  # compiled at build time, every one of them
        assert f"cram_teleop.core.{module}" in run, module
    user = df.last("USER").split(":")[0]
    assert re.search(rf"chown -R {user}(:\S+)? {re.escape(cache)}", run)


@pytest.mark.parametrize(
    "path",
    [
        "pyproject.toml",
        "server/cram_teleop/cli.py",
        "server/cram_teleop/app/router.py",
        "robot_description/cram/cram.urdf",
        "robot_description/cram/dh.toml",
        "web_assets/index.html",
    ],
)
def test_build_context_has_what_pip_install_needs(path):
    patterns = (REPO / ".dockerignore").read_text(encoding="utf-8").splitlines()
    assert dockerignore_includes(path, patterns)


@pytest.mark.parametrize(
    "path",
    [
        ".venv/bin/python",
        ".git/HEAD",
        "tests/deploy/conftest.py",
        "docker/zenoh/certs/ca-key.pem",
        "docker/zenoh/certs/server-key.pem",
        "docker/.env",
        "server/cram_teleop/stray-key.pem",
        "server/cram_teleop/__pycache__/cli.cpython-311.pyc",
    ],
)
def test_build_context_leaves_out_keys_secrets_and_caches(path):
    patterns = (REPO / ".dockerignore").read_text(encoding="utf-8").splitlines()
    assert not dockerignore_includes(path, patterns)


def test_env_example_names_what_compose_uses():
    text = COMPOSE.read_text(encoding="utf-8") + COMPOSE_SECURE.read_text(encoding="utf-8")
    used = set(re.findall(r"\$\{([A-Z_][A-Z0-9_]*)", text))
    assert used <= set(example_env()), f"not in .env.example: {used - set(example_env())}"
    assert len(example_env()["CRAM_TOKEN"]) >= 8


# --- Zenoh configs -------------------------------------------------------------------------


@pytest.mark.parametrize("path", sorted(ZENOH_DIR.glob("*.json5")), ids=lambda p: p.name)
def test_zenoh_configs_parse_and_keep_multicast_off(path: Path):
    config = zenoh.Config.from_file(str(path))
    mode = json.loads(config.get_json("mode"))
    assert mode == ("router" if path.name.startswith("router") else "client")
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False


def router_check(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        cram_argv("router", "--check", *args),
        env=clean_env(),
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_router_check_accepts_both_router_configs(secure_configs):
    done = router_check("--config", str(ZENOH_DIR / "router-open.json5"))
    assert done.returncode == 0, done.stderr
    assert "ACL off" in done.stdout
    done = router_check("--config", str(secure_configs["router"]))
    assert done.returncode == 0, done.stderr
    assert "mTLS" in done.stdout and "ACL on (default deny" in done.stdout


def test_router_check_names_missing_certificates(tmp_path):
    """The shipped router-secure.json5, pointed at a certificate folder that does not exist."""
    missing = tmp_path / "no-certs"
    text = (ZENOH_DIR / "router-secure.json5").read_text().replace("/etc/cram/certs", str(missing))
    config = tmp_path / "router-secure.json5"
    config.write_text(text)
    done = router_check("--config", str(config))
    assert done.returncode == 2
    assert str(missing) in done.stderr and "not found" in done.stderr


def acl_allows(acl: dict, subject_cn: str, message: str, flow: str, key: str) -> bool:
    """Whether the ACL allows `message` in `flow` on concrete `key` for a client whose
    certificate has CN `subject_cn` (rule key expressions with `*` and `**` only)."""

    def matches(key_expr: str) -> bool:
        rx = re.escape(key_expr).replace(r"\*\*", ".*").replace(r"\*", "[^/]+")
        return re.fullmatch(rx, key) is not None

    subjects = {
        s["id"] for s in acl["subjects"] if subject_cn in s.get("cert_common_names", [subject_cn])
    }
    rules = {r["id"]: r for r in acl["rules"]}
    decision = acl["default_permission"] == "allow"
    for policy in acl["policies"]:
        if not subjects & set(policy["subjects"]):
            continue
        for rule in (rules[r] for r in policy["rules"]):
            if (
                message in rule["messages"]
                and flow in rule.get("flows", ["ingress", "egress"])
                and any(matches(k) for k in rule["key_exprs"])
            ):
                if rule["permission"] == "deny":
                    return False
                decision = True
    return decision


def test_secure_acl_gives_each_key_to_one_role(certs, secure_configs):
    config = zenoh.Config.from_file(str(secure_configs["router"]))
    acl = json.loads(config.get_json("access_control"))
    assert acl["enabled"] and acl["default_permission"] == "deny"
    cns = {cert_cn(certs / f"{role}.pem") for role in ("server", "drive")}
    assert cns == {"cram-server", "cram-drive"}
    assert {cn for s in acl["subjects"] for cn in s["cert_common_names"]} == cns

    def who(message: str, flow: str, key: str) -> set[str]:
        everyone = ("cram-server", "cram-drive", "intruder")
        return {cn for cn in everyone if acl_allows(acl, cn, message, flow, key)}

    for rid in ("cram", "cram2"):
        assert who("put", "ingress", f"cram/{rid}/joint/command") == {"cram-server"}
        assert who("put", "egress", f"cram/{rid}/joint/command") == {"cram-drive"}
        assert who("put", "ingress", f"cram/{rid}/joint/state") == {"cram-drive"}
        assert who("put", "egress", f"cram/{rid}/joint/state") == {"cram-server"}
        for ctrl in ("target", "twist", "joints", "event", "status"):
            assert who("put", "ingress", f"cram/{rid}/ctrl/{ctrl}") == {"cram-server"}
        assert who("query", "ingress", f"cram/{rid}/ctrl/config") == {"cram-server"}
        assert who("liveliness_token", "ingress", f"cram/{rid}/alive/server") == {"cram-server"}
        assert who("liveliness_token", "ingress", f"cram/{rid}/alive/drive") == {"cram-drive"}
    assert who("put", "ingress", "other/key") == set()


def cert_cn(path: Path) -> str:
    out = subprocess.run(
        ["openssl", "x509", "-in", str(path), "-noout", "-subject", "-nameopt", "multiline"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    return next(line.split("=", 1)[1].strip() for line in out.splitlines() if "commonName" in line)


def test_make_certs_makes_a_ca_and_verifiable_certificates(certs):
    leaves = [certs / f"{name}.pem" for name in ("router", "server", "drive", "intruder")]
    done = subprocess.run(
        ["openssl", "verify", "-CAfile", str(certs / "ca.pem"), *map(str, leaves)],
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    san = subprocess.run(
        ["openssl", "x509", "-in", str(certs / "router.pem"), "-noout", "-ext", "subjectAltName"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    for name in ("DNS:router", "DNS:localhost", "IP Address:127.0.0.1"):
        assert name in san
    for key in certs.glob("*-key.pem"):
        assert key.stat().st_mode & 0o077 == 0, f"{key.name} is readable by others"
    other = subprocess.run(
        ["openssl", "verify", "-CAfile", str(certs / "ca.pem"), str(certs / "other-ca/server.pem")],
        capture_output=True,
        text=True,
    )
    assert other.returncode != 0, "another CA's certificate must not verify"


def test_make_certs_keeps_an_existing_ca(certs, tmp_path):
    out = tmp_path / "again"
    script = str(ZENOH_DIR / "make-certs.sh")
    subprocess.run([script, str(out)], env=clean_env(), check=True, timeout=60, capture_output=True)
    ca = (out / "ca.pem").read_bytes()
    subprocess.run(
        [script, str(out), "operator"], env=clean_env(), check=True, timeout=60, capture_output=True
    )
    assert (out / "ca.pem").read_bytes() == ca
    assert cert_cn(out / "operator.pem") == "operator"


def test_docker_dir_has_the_documented_files():
    for name in ("Dockerfile", "compose.yaml", ".env.example"):
        assert (DOCKER / name).is_file()
    for name in ("router-open.json5", "router-secure.json5", "server-secure.json5"):
        assert (ZENOH_DIR / name).is_file()
    assert (ZENOH_DIR / "make-certs.sh").stat().st_mode & 0o111, "make-certs.sh not executable"
