"""`cram-teleop router`: a Zenoh router with our configuration, for machines without Docker.

In client mode (`--zenoh-mode client`) the server's processes and the drive all connect to a
Zenoh router and never to each other. `docker/compose.yaml` runs the official `zenohd` image
for that; this command is the same router from the zenoh library already installed with
cram-teleop (no `zenohd` binary, no container), e.g. on the robot's computer::

    cram-teleop router                                   # tcp/127.0.0.1:7447, open
    cram-teleop router --listen tcp/0.0.0.0:7447         # reachable from the drive's machine
    cram-teleop router --config docker/zenoh/router-secure.json5   # TLS, mTLS and the ACL
    cram-teleop router --config docker/zenoh/router-secure.json5 --check

Configuration, highest precedence first: `--listen ENDPOINT` (repeatable; replaces the file's
`listen.endpoints`), the Zenoh JSON5 file given with `--config` (its `mode` must be
"router" or absent), then `tcp/127.0.0.1:7447`. Multicast scouting is off unless the file
turns it on, as for every cram-teleop process. `--check` validates everything it can without
binding a port (endpoints, the TLS files and that each certificate matches its key, and the
access-control rules, which zenoh itself checks) and exits: 0 when valid, 2 when not.

Runs until SIGINT/SIGTERM, in the process harness (`app.harness`). Wiring and lifetime only.
"""

from __future__ import annotations

import argparse
import json
import logging
import ssl
import threading
from pathlib import Path
from typing import Any, NamedTuple

from cram_teleop.app.harness import run_process
from cram_teleop.app.settings import DEFAULT_ENDPOINT
from cram_teleop.errors import InvalidInput

__all__ = ["RouterPlan", "add_arguments", "plan_router", "run"]

log = logging.getLogger("cram_teleop.router")

_TLS_PROTOCOLS = ("tls", "quic")
_HOST_PORT_PROTOCOLS = ("tcp", "tls", "udp", "quic", "ws")


class RouterPlan(NamedTuple):
    """What `cram-teleop router` would open.

    Attributes:
        config: the `zenoh.Config`, mode "router", endpoints and scouting set.
        listen: the endpoints it listens on.
        tls: whether `transport.link.tls` has a listen certificate.
        mtls: whether it demands client certificates (`enable_mtls`).
        acl: whether access control is enabled.
        acl_default: the ACL's default permission ("deny" or "allow").
        acl_rules: number of ACL rules.
    """

    config: Any
    listen: list[str]
    tls: bool
    mtls: bool
    acl: bool
    acl_default: str
    acl_rules: int

    def describe(self) -> str:
        """One line: endpoints, TLS and ACL."""
        tls = ("mTLS" if self.mtls else "TLS") if self.tls else "no TLS"
        acl = (
            f"ACL on (default {self.acl_default}, {self.acl_rules} rules)"
            if self.acl
            else "ACL off"
        )
        return f"listen {', '.join(self.listen) or '(nothing)'}; {tls}; {acl}"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of `cram-teleop router`."""
    parser.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="endpoint to listen on, repeatable; replaces the file's listen.endpoints "
        f"(default: the file's, else {DEFAULT_ENDPOINT})",
    )
    parser.add_argument(
        "--config",
        "--zenoh-config",
        dest="zenoh_config",
        type=Path,
        metavar="FILE",
        help="Zenoh JSON5 router configuration, e.g. docker/zenoh/router-secure.json5",
    )
    parser.add_argument(
        "--check",
        action="store_true",
        help="validate the configuration (files, certificates, ACL) and exit: 0 valid, 2 not",
    )
    parser.add_argument(
        "--log-level", choices=["DEBUG", "INFO", "WARNING", "ERROR"], default="INFO"
    )


# --- configuration -------------------------------------------------------------------------


def _get(config, key: str) -> Any:
    """A config value as Python (None when unset)."""
    return json.loads(config.get_json(key))


def _check_endpoint(endpoint: str) -> None:
    protocol, sep, rest = endpoint.partition("/")
    address = rest.split("?", 1)[0].split("#", 1)[0]
    if not sep or not protocol or not address:
        raise InvalidInput(f"endpoint {endpoint!r}: expected <protocol>/<address>")
    if protocol in _HOST_PORT_PROTOCOLS:
        host, colon, port = address.rpartition(":")
        if not colon or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
            raise InvalidInput(f"endpoint {endpoint!r}: expected {protocol}/HOST:PORT")


def _tls_file(tls: dict, key: str, where: str) -> Path | None:
    value = tls.get(key)
    if value is None:
        return None
    path = Path(value)
    if not path.is_file():
        raise InvalidInput(f"{where}: transport.link.tls.{key}: file not found: {path}")
    return path


def _check_pair(cert: Path | None, key: Path | None, what: str, where: str) -> None:
    if (cert is None) != (key is None):
        raise InvalidInput(f"{where}: {what} certificate and private key go together")
    if cert is None or key is None:
        return
    try:
        ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER).load_cert_chain(str(cert), str(key))
    except ssl.SSLError as exc:
        raise InvalidInput(
            f"{where}: {what} certificate {cert} and key {key} do not load or match: {exc}"
        ) from None


def _check_tls(tls: dict, where: str, listen: list[str]) -> tuple[bool, bool]:
    """(has a listen certificate, mTLS) after checking every TLS file the config names."""
    ca = _tls_file(tls, "root_ca_certificate", where)
    if ca is not None:
        try:
            ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT).load_verify_locations(str(ca))
        except ssl.SSLError as exc:
            raise InvalidInput(f"{where}: root_ca_certificate {ca}: not a PEM CA: {exc}") from None
    listen_cert = _tls_file(tls, "listen_certificate", where)
    _check_pair(listen_cert, _tls_file(tls, "listen_private_key", where), "listen", where)
    _check_pair(
        _tls_file(tls, "connect_certificate", where),
        _tls_file(tls, "connect_private_key", where),
        "connect",
        where,
    )
    mtls = bool(tls.get("enable_mtls"))
    secure = [e for e in listen if e.split("/", 1)[0] in _TLS_PROTOCOLS]
    if secure and listen_cert is None:
        raise InvalidInput(
            f"{where}: {secure[0]} needs transport.link.tls.listen_certificate and "
            "listen_private_key"
        )
    if mtls and ca is None:
        raise InvalidInput(f"{where}: enable_mtls needs transport.link.tls.root_ca_certificate")
    return listen_cert is not None, mtls


def plan_router(listen: list[str] | None, config_file: Path | None) -> RouterPlan:
    """The router's configuration from the flags, checked as far as possible without opening it.

    Args:
        listen: `--listen` endpoints, or None to keep the file's (else `DEFAULT_ENDPOINT`).
        config_file: a Zenoh JSON5 file, or None.

    Raises:
        InvalidInput: the file is missing or not a Zenoh config, its mode is not "router",
            an endpoint is malformed or of a protocol the file's `transport.link.protocols`
            excludes, a TLS file is missing, a certificate does not match its key, or `tls/`
            is listened on without a certificate.
    """
    import zenoh

    where = str(config_file) if config_file is not None else "router config"
    try:
        if config_file is not None:
            if not Path(config_file).is_file():
                raise InvalidInput(f"zenoh config file not found: {config_file}")
            config = zenoh.Config.from_file(str(config_file))
        else:
            config = zenoh.Config()
        mode = _get(config, "mode")
        if mode not in (None, "router"):
            raise InvalidInput(f"{where}: mode is {mode!r}; a router config has mode 'router'")
        config.insert_json5("mode", '"router"')
        file_listen = _get(config, "listen/endpoints")
        if listen:
            endpoints = list(listen)
        elif config_file is not None and isinstance(file_listen, list) and file_listen:
            endpoints = [str(e) for e in file_listen]
        else:
            endpoints = [DEFAULT_ENDPOINT]
        allowed = _get(config, "transport/link/protocols")
        for endpoint in endpoints:
            _check_endpoint(endpoint)
            if allowed is not None and endpoint.split("/", 1)[0] not in allowed:
                raise InvalidInput(
                    f"{where}: {endpoint}: transport.link.protocols allows only {allowed}"
                )
        config.insert_json5("listen/endpoints", json.dumps(endpoints))
        if _get(config, "scouting/multicast/enabled") is not True:
            config.insert_json5("scouting/multicast/enabled", "false")
    except zenoh.ZError as exc:
        raise InvalidInput(f"{where}: invalid zenoh configuration: {exc}") from None
    tls, mtls = _check_tls(_get(config, "transport/link/tls") or {}, where, endpoints)
    acl = _get(config, "access_control") or {}
    return RouterPlan(
        config=config,
        listen=endpoints,
        tls=tls,
        mtls=mtls,
        acl=bool(acl.get("enabled")),
        acl_default=str(acl.get("default_permission") or "deny"),
        acl_rules=len(acl.get("rules") or []),
    )


def check_with_zenoh(plan: RouterPlan) -> None:
    """Let zenoh validate the rest (the ACL's rule, subject and policy ids) with no port bound.

    Opens the router with no listen and no connect endpoint, and closes it at once.

    Raises:
        InvalidInput: zenoh refuses the configuration.
    """
    import zenoh

    config = zenoh.Config.from_json5(str(plan.config))
    config.insert_json5("listen/endpoints", "[]")
    config.insert_json5("connect/endpoints", "[]")
    try:
        zenoh.open(config).close()
    except zenoh.ZError as exc:
        raise InvalidInput(f"zenoh refuses the configuration: {exc}") from None


# --- running -------------------------------------------------------------------------------


def serve_router(plan: RouterPlan, stop: threading.Event, ready=None) -> int:
    """Open the router of `plan` and keep it until `stop` is set.

    Args:
        plan: from `plan_router`.
        stop: set it to close the router.
        ready: called with the router's Zenoh id once it listens, or None.

    Returns:
        0 after a clean stop, 1 when the router cannot be opened (e.g. a port is taken).
    """
    import zenoh

    try:
        session = zenoh.open(plan.config)
    except zenoh.ZError as exc:
        log.error("cannot open the zenoh router (%s): %s", plan.describe(), exc)
        return 1
    with session:
        zid = str(session.info.zid())
        log.info("zenoh router %s up: %s", zid, plan.describe())
        if ready is not None:
            ready(zid)
        stop.wait()
        log.info("zenoh router %s stopping", zid)
    return 0


def run(args: argparse.Namespace) -> int:
    """`cram-teleop router`: 0 on a clean stop or a valid `--check`, 2 for a bad config."""

    def load() -> RouterPlan:
        plan = plan_router(args.listen, args.zenoh_config)
        if args.check:
            check_with_zenoh(plan)
        return plan

    def body(plan: RouterPlan, stop: threading.Event) -> int:
        if args.check:
            print(f"cram-teleop router: configuration OK: {plan.describe()}", flush=True)
            return 0
        import zenoh

        zenoh.init_log_from_env_or("warn")  # RUST_LOG=info shows connections and ACL decisions
        return serve_router(
            plan,
            stop,
            ready=lambda zid: print(f"zenoh router {zid}: {plan.describe()}", flush=True),
        )

    return run_process("cram-teleop router", load, body, log_level=lambda _: args.log_level)
