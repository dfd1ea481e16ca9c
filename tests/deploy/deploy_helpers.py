"""Helpers of the deployment tests: the compose files as data, and bounded subprocesses.

Docker cannot run here, so the compose files are read the way `docker compose config` would
(variable interpolation with the `.env` file, YAML merge keys, override files) and their
commands are checked with the real argparse and settings; the topology they describe is run
as plain processes on 127.0.0.1.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import yaml

REPO = Path(__file__).resolve().parents[2]
DOCKER = REPO / "docker"
ZENOH_DIR = DOCKER / "zenoh"
COMPOSE = DOCKER / "compose.yaml"
COMPOSE_SECURE = ZENOH_DIR / "compose.secure.yaml"
ENV_EXAMPLE = DOCKER / ".env.example"
CERTS_IN_CONTAINER = "/etc/cram/certs"


# --- compose files -------------------------------------------------------------------------


def read_env_file(path: Path) -> dict[str, str]:
    """`KEY=VALUE` lines of a compose `.env` file (comments and blank lines skipped)."""
    values = {}
    for line in path.read_text(encoding="utf-8").splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        key, sep, value = line.partition("=")
        if not sep:
            raise ValueError(f"{path}: not KEY=VALUE: {line!r}")
        values[key.strip()] = value.strip().strip("'\"")
    return values


class MissingVariable(Exception):
    """A `${VAR:?message}` whose variable is unset or empty."""


_VAR = re.compile(r"\$\$|\$\{([A-Za-z_][A-Za-z0-9_]*)(?:(:?[-?])([^}]*))?\}|\$([A-Za-z_]\w*)")


def interpolate(value: Any, env: Mapping[str, str]) -> Any:
    """Compose's `${VAR}`, `${VAR:-default}`, `${VAR-default}`, `${VAR:?err}`, `$$`."""
    if isinstance(value, dict):
        return {k: interpolate(v, env) for k, v in value.items()}
    if isinstance(value, list):
        return [interpolate(v, env) for v in value]
    if not isinstance(value, str):
        return value

    def substitute(m: re.Match) -> str:
        if m.group(0) == "$$":
            return "$"
        name = m.group(1) or m.group(4)
        op, arg = m.group(2), m.group(3) or ""
        current = env.get(name)
        unset = current is None or (op is not None and op.startswith(":") and current == "")
        if op in (":-", "-"):
            return arg if unset else current
        if op in (":?", "?"):
            if unset:
                raise MissingVariable(f"{name}: {arg}")
            return current
        return current or ""

    return _VAR.sub(substitute, value)


def _merge(base: Any, override: Any, key: str | None = None) -> Any:
    """Compose's merge of an override file: mappings merge, `command`, `entrypoint` and
    `healthcheck.test` are replaced, `volumes` and `ports` are merged by target."""
    if isinstance(base, dict) and isinstance(override, dict):
        out = dict(base)
        for k, v in override.items():
            out[k] = _merge(base[k], v, k) if k in base else v
        return out
    if key in ("volumes",) and isinstance(base, list) and isinstance(override, list):
        by_target = {volume_target(v): v for v in base}
        by_target.update({volume_target(v): v for v in override})
        return list(by_target.values())
    if key in ("ports",) and isinstance(base, list) and isinstance(override, list):
        return base + [p for p in override if p not in base]
    return override


def volume_target(spec: str) -> str:
    """The container path of a short-syntax volume `SOURCE:TARGET[:MODE]`."""
    parts = spec.split(":")
    return parts[1] if len(parts) > 1 else parts[0]


def load_compose(*files: Path, env: Mapping[str, str]) -> dict:
    """The compose model of `files` (merged in order), interpolated with `env`."""
    model: dict = {}
    for path in files:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
        model = _merge(model, data) if model else data
    return interpolate(model, env)


def app_services(model: dict) -> dict[str, dict]:
    """Services that run the cram-teleop image (built from docker/Dockerfile)."""
    return {
        name: s
        for name, s in model["services"].items()
        if str(s.get("image", "")).startswith("cram-teleop")
    }


def bind_mounts(service: dict) -> dict[str, Path]:
    """Container path -> host path of a service's bind mounts (relative to docker/)."""
    mounts = {}
    for spec in service.get("volumes", []):
        source, target = spec.split(":")[:2]
        if source.startswith((".", "/")):
            mounts[target] = (DOCKER / source).resolve()
    return mounts


def parse_port(spec: str) -> tuple[str | None, str, str]:
    """(host ip or None, host port, container port) of a short-syntax port."""
    parts = spec.rsplit(":", 2)
    if len(parts) == 3:
        return parts[0], parts[1], parts[2]
    if len(parts) == 2:
        return None, parts[0], parts[1]
    return None, "", parts[0]


# --- processes -----------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def clean_env(**extra: str) -> dict[str, str]:
    """This environment without CRAM_* variables, unbuffered, single-threaded BLAS."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("CRAM_")}
    env.update(PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    env.update(extra)
    return env


def cram_argv(*args: str) -> list[str]:
    """A real `cram-teleop` invocation: the installed script next to this interpreter."""
    script = Path(sys.executable).with_name("cram-teleop")
    if script.is_file():
        return [str(script), *args]
    return [sys.executable, "-m", "cram_teleop.cli", *args]


def wait_until(predicate: Callable[[], Any], timeout: float, period: float = 0.05) -> Any:
    """The first truthy value of `predicate()` within `timeout` [s], else the last value."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value or time.monotonic() > deadline:
            return value
        time.sleep(period)


class Proc:
    """A subprocess in its own process group, its output in a temp file; `stop` always ends it.

    Args:
        name: for messages.
        argv: the command.
        env: its environment (default: `clean_env()`).
    """

    def __init__(self, name: str, argv: list[str], env: dict[str, str] | None = None):
        self.name = name
        self.argv = argv
        self.log = tempfile.NamedTemporaryFile(  # noqa: SIM115
            "w+", prefix=f"cram-{name}-", suffix=".log", delete=False
        )
        # its own working directory: the controller records the session to ./data
        self.workdir = Path(tempfile.mkdtemp(prefix=f"cram-{name}-"))
        self.proc = subprocess.Popen(
            argv,
            stdout=self.log,
            stderr=subprocess.STDOUT,
            env=env if env is not None else clean_env(),
            cwd=self.workdir,
            start_new_session=True,  # serve's own children share its group: stop them too
        )

    def output(self) -> str:
        return Path(self.log.name).read_text(encoding="utf-8", errors="replace")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def wait_for(self, text: str, timeout: float) -> None:
        """Until `text` appears in the output; raises if the process exits or time runs out."""
        ok = wait_until(lambda: text in self.output() or not self.alive(), timeout)
        if not ok or text not in self.output():
            raise AssertionError(
                f"{self.name}: no {text!r} within {timeout} s (exit code {self.proc.poll()})\n"
                + self.tail()
            )

    def tail(self, n: int = 40) -> str:
        return "\n".join(self.output().splitlines()[-n:])

    def stop(self, timeout: float = 8.0) -> int | None:
        """SIGTERM, then SIGKILL of its process group after `timeout` [s]."""
        pid = self.proc.pid
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                pass
        try:  # leftovers of the group (serve's controller), by the group id we created
            os.killpg(pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=5)
        self.log.close()
        shutil.rmtree(self.workdir, ignore_errors=True)
        return self.proc.returncode


def run_check(argv: list[str], env: dict[str, str] | None = None, timeout: float = 20.0):
    """Run a short command (a health check); returns the CompletedProcess."""
    return subprocess.run(
        argv,
        env=env if env is not None else clean_env(),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


# --- on the bus ----------------------------------------------------------------------------

N_JOINTS = 12
ROGUE_SEQ = 0xF000_0000
"""Rogue messages carry seq from here up: the real senders never get that far in a test."""


class Recorder:
    """Decoded messages of one key, collected from Zenoh's threads."""

    def __init__(self, session, key: str, decode: Callable[[bytes], Any]):
        import threading

        self._lock = threading.Lock()
        self._items: list = []
        self.key = key
        self._decode = decode
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample) -> None:
        try:
            item = self._decode(sample.payload.to_bytes())
        except Exception:  # a malformed payload is recorded as such, never hidden
            item = ("undecodable", sample.payload.to_bytes())
        with self._lock:
            self._items.append(item)

    def items(self) -> list:
        with self._lock:
            return list(self._items)


def command_recorder(session, robot_id: str) -> Recorder:
    from cram_teleop.adapters import wire

    key = f"cram/{robot_id}/joint/command"
    return Recorder(session, key, lambda b: wire.decode_command(b, N_JOINTS))


def state_recorder(session, robot_id: str) -> Recorder:
    from cram_teleop.adapters import wire

    key = f"cram/{robot_id}/joint/state"
    return Recorder(session, key, lambda b: wire.decode_state(b, N_JOINTS))


def rogue_command(seq: int) -> bytes:
    """A well-formed, enabled command inside the joint limits: a drive would apply it."""
    import numpy as np

    from cram_teleop.adapters import wire

    q = np.array([0.70] + [0.05] * (N_JOINTS - 1))
    return wire.encode_command(seq, wire.Flags.ENABLED, time.time_ns(), q, np.zeros(N_JOINTS))


def rogue_state(seq: int) -> bytes:
    import numpy as np

    from cram_teleop.adapters import wire

    q = np.array([0.70] + [0.05] * (N_JOINTS - 1))
    zero = np.zeros(N_JOINTS)
    return wire.encode_state(seq, wire.Flags.ENABLED, time.time_ns(), q, zero, seq)


def put_many(session, key: str, payloads: list[bytes], period_s: float = 0.002) -> None:
    """Put each payload on `key` with a publisher declared once (as a real sender would)."""
    publisher = session.declare_publisher(key)
    try:
        for payload in payloads:
            publisher.put(payload)
            time.sleep(period_s)
    finally:
        publisher.undeclare()


# --- through the API -----------------------------------------------------------------------


def move_arm(topology, offset_m=(0.03, 0.0, -0.03), timeout: float = 45.0) -> dict:
    """PUT a target `offset_m` [m] away from the current end-effector position, then poll
    GET /state until the drive's measured joints got there. Returns the final state.

    Like any scripted client, it POSTs /enable first when the controller is not enabled (a
    drive loss, e.g. a lease missed on a loaded machine, disables it until then), and sends
    the target again after such a loss.
    """
    import numpy as np

    def state():
        r = topology.get("/api/v1/state")
        return r.json() if r.status_code == 200 and r.json().get("q_measured") else None

    s0 = wait_until(state, 10.0)
    assert s0, f"GET /api/v1/state never answered with measured joints\n{topology.logs()}"
    q0 = np.asarray(s0["q_measured"])
    position = [p + d for p, d in zip(s0["ee"]["position"], offset_m, strict=True)]
    target = {"position": position, "wxyz": s0["ee"]["wxyz"]}

    def arrived(s) -> bool:
        """The commanded pose is on the target and the measured joints are the commanded
        ones, moved from where they started. (Not the status's own target error: a drive
        loss, which a loaded machine can cause, clears the target but not the arm's pose.)"""
        if not s:
            return False
        q, q_cmd = np.asarray(s["q_measured"]), np.asarray(s["q_command"])
        error_m = np.linalg.norm(np.subtract(s["ee"]["position"], position))
        moved = np.max(np.abs(q - q0)) > 1e-3
        followed = np.max(np.abs(q - q_cmd)) < 2e-3
        return error_m < 3e-3 and moved and followed

    deadline = time.monotonic() + timeout
    answers = []
    while time.monotonic() < deadline:
        s = state()
        if s is not None and not s.get("enabled"):
            answers.append(topology.post("/api/v1/enable").status_code)
            time.sleep(0.2)
            continue
        r = topology.put("/api/v1/target", target)
        answers.append(r.status_code)
        if r.status_code not in (200, 202):
            time.sleep(0.2)
            continue
        final = wait_until(
            lambda: (s := state()) and (arrived(s) or not s.get("enabled")) and s,
            max(0.0, deadline - time.monotonic()),
            period=0.1,
        )
        if final and arrived(final):
            return final
    raise AssertionError(
        f"the arm did not reach the target (HTTP answers {answers})\n"
        f"last state: {state()}\n{topology.logs()}"
    )


# --- the Dockerfile and its build context --------------------------------------------------


class Dockerfile:
    """The instructions of docker/Dockerfile: (KEYWORD, arguments), continuations joined."""

    def __init__(self, instructions: list[tuple[str, str]]):
        self.instructions = instructions

    @classmethod
    def read(cls, path: Path = DOCKER / "Dockerfile") -> Dockerfile:
        logical, current = [], ""
        for raw in path.read_text(encoding="utf-8").splitlines():
            line = raw.strip()
            if not line or line.startswith("#"):  # comments, also inside a continuation
                continue
            if line.endswith("\\"):
                current += line[:-1] + " "
                continue
            logical.append(current + line)
            current = ""
        instructions = []
        for line in logical:
            keyword, _, args = line.partition(" ")
            instructions.append((keyword.upper(), args.strip()))
        return cls(instructions)

    def all(self, keyword: str) -> list[str]:
        return [args for k, args in self.instructions if k == keyword]

    def last(self, keyword: str) -> str | None:
        found = self.all(keyword)
        return found[-1] if found else None

    def healthcheck_command(self) -> str:
        """The shell command of `HEALTHCHECK [OPTIONS] CMD command`."""
        args = self.last("HEALTHCHECK")
        if args is None or " CMD " not in f" {args} ":
            raise AssertionError("the Dockerfile has no HEALTHCHECK ... CMD")
        return args.split("CMD", 1)[1].strip()


def dockerignore_includes(path: str, patterns: list[str]) -> bool:
    """Whether `path` (relative, '/'-separated) is in the build context under `patterns`
    (the .dockerignore rules: the last matching pattern wins, `!` re-includes, a match on a
    parent directory counts, `**` spans directories)."""

    def regex(pattern: str) -> re.Pattern:
        out, i = "", 0
        while i < len(pattern):
            if pattern.startswith("**/", i):
                out, i = out + "(?:.*/)?", i + 3
            elif pattern.startswith("**", i):
                out, i = out + ".*", i + 2
            elif pattern[i] == "*":
                out, i = out + "[^/]*", i + 1
            elif pattern[i] == "?":
                out, i = out + "[^/]", i + 1
            else:
                out, i = out + re.escape(pattern[i]), i + 1
        return re.compile(out)

    parts = path.split("/")
    prefixes = ["/".join(parts[: k + 1]) for k in range(len(parts))]
    included = True
    for raw in patterns:
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        negate = line.startswith("!")
        rx = regex((line[1:] if negate else line).strip("/"))
        if any(rx.fullmatch(p) for p in prefixes):
            included = negate
    return included


TOKEN = "deploy-test-token-0123456789"
START_TIMEOUT_S = 90.0  # a loaded 2-core CI machine needs > 30 s to import it all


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
