"""Fixtures of the deployment tests: certificates made by make-certs.sh, the secured configs
pointing at them, and the compose topology (router, server, drive) as three processes."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest
from deploy_helpers import (
    CERTS_IN_CONTAINER,
    ZENOH_DIR,
    clean_env,
)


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
