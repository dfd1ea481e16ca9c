"""pytest plugin: a real CRAM Teleop server for tests (`cram_server` fixture).

Runs `cram-teleop serve --headless --with-drive-sim` as a subprocess on free loopback ports,
waits until `/api/v1/health` reports the controller and the drive, enables the controller,
and stops the whole process group at the end of the session. Register it with the entry
point `[project.entry-points.pytest11] cram_teleop = "cram_teleop.testing"` or with
`pytest_plugins = ["cram_teleop.testing"]` in a root conftest. Then::

    def test_moves(cram_server):
        state = cram_server.client.state()
        cram_server.client.move_to({"position": [...], "wxyz": [...]}, timeout=5)

`cram_server` is session-scoped (one server, a few seconds to start); `cram_client` gives
its `Client` after `reset()` (enabled, home pose, lease released). Override the
`cram_server_options` fixture to pass other `CramServer` arguments.

`CramServer` can also be used on its own (`with CramServer() as server: ...`).
"""

from __future__ import annotations

import os
import secrets
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

import httpx
import pytest

from cram_teleop.app.supervisor import die_with_parent
from cram_teleop.client import ApiError, Client
from cram_teleop.errors import CramError

WELL_CONDITIONED_Q = (0.65, 0.3, -0.3, 0.3, -0.3, 0.3, -0.3, 0.3, -0.3, 0.3, -0.3, 0.3)
"""A bent start pose [m, rad x 11], away from the straight (singular) one: targets near it
converge in a fraction of a second."""

CI_CONFIG = {"drive_timeout_s": 0.5}
"""Controller settings applied at start-up: a shared, loaded CI machine can stall the drive
simulator's state stream for longer than the 80 ms default drive timeout, which would latch
DRIVE_LOST in the middle of an unrelated test. Pass `config={}` to keep the defaults."""

__all__ = ["CI_CONFIG", "WELL_CONDITIONED_Q", "CramServer", "ServerFailed", "free_port"]


CHROMIUM = "/usr/bin/chromium"
"""Debian's Chromium (installed by `make test`); Playwright's own download does not work here."""

CHROMIUM_ARGS = (
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
)
"""Flags for headless Chromium on a closed network (no background connections, no GPU)."""


def launch_chromium(playwright, **kwargs):
    """`playwright.chromium.launch` on Debian's Chromium with `CHROMIUM_ARGS`."""
    return playwright.chromium.launch(
        executable_path=CHROMIUM, args=list(CHROMIUM_ARGS), headless=True, **kwargs
    )


def spawn_cram(*args: str, env: dict[str, str] | None = None) -> subprocess.Popen:
    """Start `cram-teleop <args>` with this interpreter, output discarded."""
    return subprocess.Popen(
        [sys.executable, "-m", "cram_teleop.cli", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=env,
    )


class ServerFailed(CramError):
    """The server did not start (or not in time); the message ends with its log."""


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _clean_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("CRAM_")}
    env["PYTHONUNBUFFERED"] = "1"
    env.setdefault("OMP_NUM_THREADS", "1")
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    return env


class CramServer:
    """A `cram-teleop serve --headless --with-drive-sim` subprocess on 127.0.0.1.

    Args:
        token: the API token (random if None).
        initial_q: start pose of the controller and the simulated drive [m, rad].
        extra_args: more `serve` flags.
        startup_timeout: how long to wait for the API, the controller and the drive [s].
        enable: enable the controller once the drive is connected.
        config: a configuration patch applied once ready (default `CI_CONFIG`).
        record: record the session (`serve` records by default; a test server does not,
            whatever the environment says, unless asked).
        data_dir: where a recording goes when `record` is set (default: a new temporary
            folder, never the working directory).
        headless: no viser scene (`--headless`); False serves the scene on a free port
            (its URL is in `GET /api/v1/info`).
        realtime: let the controller and the drive ask for SCHED_FIFO, as deployed. Off by
            default: a test server lives through many tests, and its two real-time 500 Hz
            processes took about one of the 2 cores between them while jogging (62 % and
            50 % of a core), ahead of everything else. The console-and-scene browser tests
            turn it on: at normal priority beside Chromium's software rendering the loop
            fell to 350-440 Hz (a held jog then ran short).

    Attributes:
        url: `http://127.0.0.1:<port>`.
        zenoh_endpoint: the Zenoh endpoint `serve` listens on (`tcp/127.0.0.1:<port>`).
        token: the bearer token.
        client: a `Client` for `url` (client id "api").
        home: the end-effector pose after start-up, `{"position", "wxyz"}`.
        log_path: the server's combined stdout/stderr.
        data_dir: the recordings' folder when `record` is set, else None.
    """

    def __init__(
        self,
        *,
        token: str | None = None,
        initial_q: Sequence[float] | None = WELL_CONDITIONED_Q,
        extra_args: Sequence[str] = (),
        startup_timeout: float = 60.0,
        enable: bool = True,
        config: dict | None = None,
        record: bool = False,
        data_dir: str | Path | None = None,
        headless: bool = True,
        realtime: bool = False,
    ) -> None:
        self.token = token or secrets.token_urlsafe(16)
        self.initial_q = None if initial_q is None else tuple(float(v) for v in initial_q)
        self.extra_args = list(extra_args)
        self.startup_timeout = startup_timeout
        self.enable_on_start = enable
        self.config = dict(CI_CONFIG if config is None else config)
        self.record = bool(record)
        self.data_dir: Path | None = None
        if self.record:
            self.data_dir = (
                Path(data_dir) if data_dir else Path(tempfile.mkdtemp(prefix="cram-serve-data-"))
            )
        self.headless = headless
        self.realtime = realtime
        self.api_port = 0
        self.url = ""
        self.zenoh_endpoint = ""
        self.robot_id = f"test{os.getpid()}x{secrets.token_hex(3)}"
        self.proc: subprocess.Popen | None = None
        self.client: Client | None = None
        self.home: dict | None = None
        log = tempfile.NamedTemporaryFile(  # noqa: SIM115 (closed in stop)
            "w+b", prefix="cram-serve-", suffix=".log", delete=False
        )
        self._log_file = log
        self.log_path = Path(log.name)

    # --- lifetime -------------------------------------------------------------------------

    def _argv(self, zenoh_port: int) -> list[str]:
        argv = [
            sys.executable,
            "-m",
            "cram_teleop.cli",
            "serve",
            *(["--headless"] if self.headless else ["--viser-port", str(free_port())]),
            "--with-drive-sim",
            "--host",
            "127.0.0.1",
            "--api-port",
            str(self.api_port),
            "--zenoh-listen",
            f"tcp/127.0.0.1:{zenoh_port}",
            "--robot-id",
            self.robot_id,
            f"--token={self.token}",  # one word: a token_urlsafe may begin with "-"
            "--log-level",
            "WARNING",
        ]
        if not self.realtime:
            argv += ["--no-realtime"]
        if self.initial_q is not None:
            argv += ["--initial-q", ",".join(repr(v) for v in self.initial_q)]
        # explicit: the environment (CRAM_* is not passed on) must not decide where files go
        if self.data_dir is not None:
            argv += ["--data-dir", str(self.data_dir)]
        else:
            argv += ["--no-record"]
        return argv + self.extra_args

    def start(self) -> CramServer:
        """Start the server and wait until it is ready (raises ServerFailed)."""
        for attempt in range(3):  # a free port can be taken between the probe and the bind
            self.api_port = free_port()
            self.url = f"http://127.0.0.1:{self.api_port}"
            zenoh_port = free_port()
            self.zenoh_endpoint = f"tcp/127.0.0.1:{zenoh_port}"
            self.proc = subprocess.Popen(
                self._argv(zenoh_port),
                stdout=self._log_file,
                stderr=subprocess.STDOUT,
                env=_clean_env(),
                start_new_session=True,  # its own process group: stop() ends the children too
                preexec_fn=die_with_parent if sys.platform == "linux" else None,
            )
            try:
                self._wait_ready()
                return self
            except ServerFailed:
                in_use = "address already in use" in self.log().lower()
                self._terminate()
                if not in_use or attempt == 2:
                    raise
        return self

    def _wait_ready(self) -> None:
        deadline = time.monotonic() + self.startup_timeout
        health: dict = {}
        with httpx.Client(base_url=self.url, timeout=1.0) as http:
            while time.monotonic() < deadline:
                if self.proc is not None and self.proc.poll() is not None:
                    raise ServerFailed(
                        f"serve exited with code {self.proc.returncode}:\n{self.log()}"
                    )
                try:
                    health = http.get("/api/v1/health").json()
                except (httpx.TransportError, ValueError):
                    health = {}
                if health.get("controller") and health.get("drive_connected"):
                    break
                time.sleep(0.1)
            else:
                raise ServerFailed(
                    f"not ready within {self.startup_timeout:g} s (health {health}):\n{self.log()}"
                )
        self.client = Client(self.url, self.token)
        if self.config:
            self.client.configure(**self.config)
            self.client.release_lease()
        if self.enable_on_start:
            self._enable(deadline)
        self.home = dict(self.client.state()["ee"])

    def _require_client(self) -> Client:
        if self.client is None:
            raise ServerFailed("the server is not running")
        return self.client

    def _enable(self, deadline: float) -> None:
        """Enable, retrying while the drive settles (a start-up drive loss latches)."""
        client = self._require_client()
        last: Exception | None = None
        while time.monotonic() < deadline:
            try:
                if client.enable().get("enabled"):
                    return
            except ApiError as exc:
                last = exc
            time.sleep(0.1)
        raise ServerFailed(f"could not enable the controller ({last}):\n{self.log()}")

    def _wait_lease_free(self, deadline: float) -> None:
        """Wait while another client (a test's browser page...) holds the lease."""
        client = self._require_client()
        holder = None
        while time.monotonic() < deadline:
            holder = client.lease()["holder"]
            if holder in (None, client.client_id):
                return
            time.sleep(0.05)
        raise ServerFailed(f"the lease is still held by {holder!r}")

    def _terminate(self, timeout: float = 10.0) -> None:
        proc, self.proc = self.proc, None
        if proc is None:
            return
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)  # serve stops its children in reverse order
            try:
                proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)
        try:
            os.killpg(proc.pid, signal.SIGKILL)  # anything of its group still running
        except (ProcessLookupError, PermissionError):
            pass

    def stop(self) -> None:
        """Stop the server and its controller and drive processes."""
        if self.client is not None:
            self.client.close()
            self.client = None
        self._terminate()
        self._log_file.close()

    def __enter__(self) -> CramServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --- helpers --------------------------------------------------------------------------

    def log(self) -> str:
        """The server's output so far."""
        self._log_file.flush()
        return self.log_path.read_text(errors="replace")

    def reset(self, timeout: float = 10.0) -> Client:
        """Enable, release the default client's lease and go back to the start pose.

        Returns:
            `client`.

        Raises:
            ServerFailed: it did not get back within `timeout` [s].
        """
        client = self._require_client()
        deadline = time.monotonic() + timeout
        client.release_lease()
        self._wait_lease_free(deadline)
        self._enable(deadline)
        if self.home is not None:
            left = min(30.0, max(0.5, deadline - time.monotonic()))
            result = client.move_to(self.home, timeout=left)
            if not result["reached"]:
                raise ServerFailed(f"could not return to the start pose: {result}")
        client.release_lease()  # moving home took an expiring one
        return client


# --- sharing one server between fixture registrations -----------------------------------------

_lock = threading.Lock()
_shared: dict[tuple, list] = {}  # options key -> [server, users]


def _acquire(options: dict) -> CramServer:
    key = tuple(sorted((k, repr(v)) for k, v in options.items()))
    with _lock:
        entry = _shared.get(key)
        if entry is None:
            entry = _shared[key] = [CramServer(**options).start(), 0]
        entry[1] += 1
        return entry[0]


def _release(server: CramServer) -> None:
    with _lock:
        for key, entry in list(_shared.items()):
            if entry[0] is server:
                entry[1] -= 1
                if entry[1] == 0:
                    del _shared[key]
                    server.stop()


@pytest.fixture(scope="session")
def cram_server_options() -> dict:
    """`CramServer` keyword arguments for `cram_server` (override to change them)."""
    return {}


@pytest.fixture(scope="module")
def cram_server(cram_server_options: dict) -> Iterator[CramServer]:
    """A running `cram-teleop serve --headless --with-drive-sim`, shared by a module's tests.

    Has `.url`, `.token` and `.client` (a `cram_teleop.client.Client`). Tests share it: call
    `cram_server.reset()` (or use `cram_client`) to start from the enabled start pose. It
    stops when the module's last test ends: its 500 Hz controller and drive take about a
    third of a core even at rest, which a browser test in a later module would otherwise
    compete with.
    """
    server = _acquire(cram_server_options)
    try:
        yield server
    finally:
        _release(server)


@pytest.fixture
def cram_client(cram_server: CramServer) -> Client:
    """The server's client, after `reset()`: enabled, at the start pose, lease released."""
    return cram_server.reset()
