"""Fixtures of the deployment tests: certificates made by make-certs.sh, the secured configs
pointing at them, and the compose topology (router, server, drive) as three processes."""

from __future__ import annotations

import shutil
import subprocess
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest
from deploy_helpers import (
    CERTS_IN_CONTAINER,
    ZENOH_DIR,
    Proc,
    clean_env,
    cram_argv,
    free_port,
    wait_until,
)

TOKEN = "deploy-test-token-0123456789"
START_TIMEOUT_S = 90.0  # a loaded 2-core CI machine needs > 30 s to import it all


@pytest.fixture(scope="session")
def certs(tmp_path_factory) -> Path:
    """The CA and the router/server/drive certificates, plus `intruder` (signed by the same
    CA, a CN the ACL does not know) and, in `other-ca/`, a `cram-server` certificate signed
    by another CA (an impostor)."""
    if shutil.which("openssl") is None:  # Debian ships it; make-certs.sh needs it
        pytest.fail("openssl is required by docker/zenoh/make-certs.sh and is not installed")
    out = tmp_path_factory.mktemp("certs")
    env = clean_env(CRAM_ROUTER_HOSTS="router,localhost,127.0.0.1")
    script = str(ZENOH_DIR / "make-certs.sh")
    subprocess.run([script, str(out), "intruder"], env=env, check=True, timeout=60)
    subprocess.run([script, str(out / "other-ca")], env=env, check=True, timeout=60)
    return out


def secure_config(name: str, certs_dir: Path, out_dir: Path) -> Path:
    """docker/zenoh/NAME with the certificate paths moved from /etc/cram/certs to `certs_dir`."""
    text = (ZENOH_DIR / name).read_text(encoding="utf-8")
    if CERTS_IN_CONTAINER not in text:
        raise AssertionError(f"{name} does not use {CERTS_IN_CONTAINER}")
    path = out_dir / name
    path.write_text(text.replace(CERTS_IN_CONTAINER, str(certs_dir)), encoding="utf-8")
    return path


@pytest.fixture(scope="session")
def secure_configs(certs, tmp_path_factory) -> dict[str, Path]:
    """router/server/drive secured configs, as shipped but for the certificate directory."""
    out = tmp_path_factory.mktemp("zenoh")
    return {
        role: secure_config(f"{role}-secure.json5", certs, out)
        for role in ("router", "server", "drive")
    }


@dataclass
class Topology:
    """The compose topology as processes: everything meets only through the router."""

    endpoint: str  # what clients connect to, e.g. tcp/127.0.0.1:PORT
    api: str  # http://127.0.0.1:PORT
    api_port: int
    token: str
    robot_id: str
    router: Proc
    server: Proc
    drive: Proc
    server_config: Path | None
    drive_config: Path | None

    def get(self, path: str, **kw) -> httpx.Response:
        return httpx.get(f"{self.api}{path}", headers=self.auth(), timeout=5.0, **kw)

    def put(self, path: str, body: dict) -> httpx.Response:
        return httpx.put(f"{self.api}{path}", json=body, headers=self.auth(), timeout=5.0)

    def post(self, path: str) -> httpx.Response:
        return httpx.post(f"{self.api}{path}", headers=self.auth(), timeout=5.0)

    def auth(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}", "X-Client-Id": "deploy-test"}

    def logs(self) -> str:
        return "\n".join(
            f"--- {p.name}\n{p.tail()}" for p in (self.router, self.server, self.drive)
        )


def _health(api: str) -> dict | None:
    try:
        r = httpx.get(f"{api}/api/v1/health", timeout=1.0)
    except httpx.HTTPError:
        return None
    return r.json() if r.status_code == 200 else None


def start_topology(
    robot_id: str,
    scheme: str = "tcp",
    router_config: Path | None = None,
    server_config: Path | None = None,
    drive_config: Path | None = None,
) -> Iterator[Topology]:
    """Start router, server (headless) and drive; yield once the API sees the drive."""
    port, api_port = free_port(), free_port()
    endpoint = f"{scheme}/127.0.0.1:{port}"
    procs: list[Proc] = []
    try:
        router_args = ["router", "--listen", endpoint]
        if router_config is not None:
            router_args += ["--config", str(router_config)]
        router = Proc("router", cram_argv(*router_args))
        procs.append(router)
        router.wait_for("zenoh router", timeout=20.0)

        client = ["--zenoh-mode", "client", "--zenoh-connect", endpoint, "--robot-id", robot_id]
        server_args = ["serve", "--headless", *client, "--api-port", str(api_port)]
        server_args += ["--token", TOKEN]
        if server_config is not None:
            server_args += ["--zenoh-config", str(server_config)]
        server = Proc("server", cram_argv(*server_args))
        procs.append(server)
        drive_args = ["drive-sim", *client]
        if drive_config is not None:
            drive_args += ["--zenoh-config", str(drive_config)]
        drive = Proc("drive", cram_argv(*drive_args))
        procs.append(drive)

        api = f"http://127.0.0.1:{api_port}"
        ready = wait_until(
            lambda: (
                not server.alive()
                or not drive.alive()
                or ((h := _health(api)) is not None and h.get("drive_connected"))
            ),
            START_TIMEOUT_S,
            period=0.1,
        )
        topology = Topology(
            endpoint, api, api_port, TOKEN, robot_id, router, server, drive,
            server_config, drive_config,
        )  # fmt: skip
        if not ready or not server.alive() or not drive.alive():
            raise AssertionError(f"the topology did not come up\n{topology.logs()}")
        yield topology
    finally:
        for proc in reversed(procs):
            proc.stop()
