"""Fixtures of the viser scene tests (every name starts with `scene_`).

* `scene_fake_port`: an in-memory ControllerPort that records calls and lets a test push
  statuses (no Zenoh, no controller).
* `scene_raw_client`: a factory of raw websocket clients speaking viser's wire format
  (msgpack client -> server; zstd-compressed msgpack server -> client), to send what a
  browser would never send.
* `scene_rig`: the real controller and simulated drive as subprocesses on a free Zenoh
  endpoint, with a session and a `ControllerClient`; killed in teardown.
"""

from __future__ import annotations

import os
import signal
import subprocess
import threading
import time
from collections.abc import Callable
from types import SimpleNamespace

import msgspec
import numpy as np
import pytest
import viser
import viser._messages as vmsg
import zstandard
from websockets.sync.client import connect

from cram_teleop.core.robot import load_robot
from cram_teleop.core.transforms import matrix_to_wxyz
from cram_teleop.testing import CI_CONFIG, free_port, spawn_cram

# --- a fake controller port ------------------------------------------------------------------


class FakePort:
    """ControllerPort in memory: calls are recorded as (name, args..., source)."""

    def __init__(self) -> None:
        self.robot = load_robot()
        self.calls: list[tuple] = []
        self._lock = threading.Lock()
        self._status: dict | None = None
        self._listeners: list[Callable[[dict], None]] = []
        self.environment = None  # the environment in force (a LoadedEnvironment)
        self.config = {
            "rate_hz": 500.0,
            "null_space_rate": 0.5,
            "influence_distance_m": 0.05,
            "security_distance_m": 0.005,
            "damper_gain": 0.25,
            "ik": {
                "lambda_max": 0.02,
                "threshold": 0.1,
                "damping": "harmonic_isotropy",
                "constant_lambda": 0.01,
                "null_space": "paper",
                "dead_zone": 0.7853981633974483,
                "W": np.eye(3).tolist(),
            },
        }

    def _record(self, *call) -> None:
        with self._lock:
            self.calls.append(call)

    def of(self, name: str) -> list[tuple]:
        with self._lock:
            return [c for c in self.calls if c[0] == name]

    def wait_call(self, name: str, pred=lambda c: True, timeout: float = 3.0) -> tuple | None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            hits = [c for c in self.of(name) if pred(c)]
            if hits:
                return hits[-1]
            time.sleep(0.01)
        return None

    def send_target(self, pose: dict, source: str) -> None:
        self._record("send_target", pose, source)

    def send_twist(self, twist: dict, source: str) -> None:
        self._record("send_twist", twist, source)

    def send_joint_jog(self, jog: dict, source: str) -> None:
        self._record("send_joint_jog", jog, source)

    def stop(self, source: str) -> None:
        self._record("stop", source)

    def enable(self, source: str) -> None:
        self._record("enable", source)

    def configure(self, patch: dict, source: str) -> None:
        self._record("configure", patch, source)

    def report_rejected(self, reason: str, source: str) -> None:
        self._record("report_rejected", reason, source)

    def get_config(self, timeout: float = 1.0) -> dict | None:
        return self.config

    def send_environment(self, loaded, urdf, source: str) -> None:
        self._record("send_environment", urdf, source)
        self.environment = loaded

    @property
    def status(self) -> dict | None:
        return self._status

    def wait_status(self, predicate, timeout: float) -> dict | None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            st = self._status
            if st is not None and predicate(st):
                return st
            time.sleep(0.01)
        return None

    def add_status_listener(self, fn: Callable[[dict], None]) -> None:
        self._listeners.append(fn)

    def make_status(self, q, q_measured=None, **changes) -> dict:
        """A status dict like the controller's for joint vector q."""
        q = np.asarray(q, dtype=float)
        T = self.robot.fk(q)
        st = {
            "tick": 1,
            "time": time.monotonic(),
            "code": "IDLE",
            "activity": "HOLDING",
            "conditions": [],
            "mode": "HOLD",
            "source": "",
            "q_command": q.tolist(),
            "q_measured": (q if q_measured is None else np.asarray(q_measured)).tolist(),
            "ee": {"position": T[:3, 3].tolist(), "wxyz": matrix_to_wxyz(T[:3, :3]).tolist()},
            "target": None,
            "measures": {
                "yoshikawa": 0.2,
                "lci": 0.3,
                "isotropy": 0.5,
                "hmmi": 0.2,
                "harmonic_isotropy": 0.19,
                "whim": 0.21,
            },
            "lambda": 0.0,
            "error_position": None,
            "error_rotation": None,
            "drive_connected": True,
            "enabled": True,
            "stop_latched": False,
            "rejected": 0,
            "last_rejection": "",
            "config_version": 0,
            "loop": {
                "rate_hz": 500.0,
                "period_error_p99_s": 1e-4,
                "overruns": 0,
                "rate_setpoint_hz": 500.0,
            },
        }
        st.update(changes)
        return st

    def push(self, status: dict) -> None:
        self._status = status
        for fn in list(self._listeners):
            fn(status)


@pytest.fixture
def scene_fake_port() -> FakePort:
    return FakePort()


# --- a raw websocket client ----------------------------------------------------------------------


class RawClient:
    """A websocket client that speaks viser's protocol without a browser.

    It announces a camera (viser registers a client on its first camera message), records
    every message it receives, and can send any client -> server message.
    """

    def __init__(self, port: int):
        self.ws = connect(
            f"ws://127.0.0.1:{port}",
            subprotocols=[f"viser-v{viser.__version__}"],
            max_size=None,
            open_timeout=10,
        )
        self.received: list[dict] = []
        self._lock = threading.Lock()
        self._zstd = zstandard.ZstdDecompressor()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self.send(
            vmsg.ViewerCameraMessage(
                wxyz=(1.0, 0.0, 0.0, 0.0),
                position=(0.0, -3.0, 1.0),
                fov=1.0,
                near=0.01,
                far=100.0,
                image_height=480,
                image_width=640,
                look_at=(0.0, 0.0, 1.0),
                up_direction=(0.0, 0.0, 1.0),
            )
        )

    def _read(self) -> None:
        try:
            for frame in self.ws:
                if not isinstance(frame, bytes):
                    continue
                n_inner = int.from_bytes(frame[0:8], "little")
                n_comp = int.from_bytes(frame[8:16], "little")
                inner = self._zstd.decompress(frame[16 : 16 + n_comp], max_output_size=n_inner)
                batch = msgspec.msgpack.decode(inner)
                with self._lock:
                    self.received.extend(batch.get("messages", ()))
        except Exception:
            pass  # closed

    def messages(self, type_name: str) -> list[dict]:
        with self._lock:
            return [m for m in self.received if m.get("type") == type_name]

    def wait_message(self, type_name: str, pred=lambda m: True, timeout: float = 10.0) -> dict:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            hits = [m for m in self.messages(type_name) if pred(m)]
            if hits:
                return hits[-1]
            time.sleep(0.01)
        raise AssertionError(f"no {type_name} message received")

    def send(self, message: vmsg.Message) -> None:
        self.ws.send(msgspec.msgpack.encode(message.as_serializable_dict()))

    def owner(self) -> str:
        """This client's scope id, read from the gizmo the server created for it."""
        m = self.wait_message("TransformControlsMessage", lambda m: m.get("name") == "/target")
        return m["owner"]

    def gizmo(self, phase: str, position=(0.0, 0.0, 1.0), wxyz=(1.0, 0.0, 0.0, 0.0)) -> None:
        """Send a drag start / update / end of this client's gizmo."""
        owner = self.owner()
        if phase == "start":
            self.send(vmsg.TransformControlsDragStartMessage(name="/target", owner=owner))
        elif phase == "end":
            self.send(vmsg.TransformControlsDragEndMessage(name="/target", owner=owner))
        else:
            self.send(
                vmsg.TransformControlsUpdateMessage(
                    name="/target",
                    wxyz=tuple(float(x) for x in wxyz),
                    position=tuple(float(x) for x in position),
                    owner=owner,
                )
            )

    def gui(self, handle, value) -> None:
        """Set a GUI input (or click a button: value True) as a browser would."""
        self.send(vmsg.GuiUpdateMessage(handle._impl.uuid, {"value": value}))

    def close(self) -> None:
        try:
            self.ws.close()
        finally:
            self._reader.join(2.0)


@pytest.fixture
def scene_raw_client():
    """`make(port) -> RawClient`; every client made is closed at teardown."""
    made: list[RawClient] = []

    def make(port: int) -> RawClient:
        c = RawClient(port)
        made.append(c)
        return c

    yield make
    for c in made:
        c.close()


# --- the real controller and drive ---------------------------------------------------------------


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is not None:
        return
    try:
        os.kill(proc.pid, signal.SIGCONT)
    except ProcessLookupError:
        return
    proc.terminate()
    try:
        proc.wait(5)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)


def scene_enable(client, timeout: float = 10.0) -> dict:
    """Enable the controller (clears a stop or a drive loss) and wait until it is."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        st = client.status
        if st is not None and st["enabled"] and st["drive_connected"]:
            return st
        client.enable("test")
        st = client.wait_status(lambda s: s["enabled"] and s["drive_connected"], 1.0)
        if st is not None:
            return st
    raise AssertionError(f"the controller did not enable: {client.status}")


@pytest.fixture(scope="module")
def scene_rig():
    """Controller + drive-sim subprocesses, a Zenoh session and a ControllerClient.

    The drive timeout is raised to 0.5 s: on a loaded 2-core test machine (headless
    Chromium renders WebGL in software) the drive's 500 Hz state stream can stall past the
    default 80 ms, which would latch DRIVE_LOST mid-test.
    """
    from cram_teleop.adapters.bus import open_session
    from cram_teleop.adapters.ctrl_bus import ControllerClient

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    controller = spawn_cram("controller", "--zenoh-listen", endpoint, "--no-realtime")
    drive = spawn_cram("drive-sim", "--zenoh-connect", endpoint)
    session = client = None
    try:
        session = open_session("peer", [], [endpoint])
        client = ControllerClient(session, "cram")
        if client.wait_status(lambda s: s["drive_connected"], 40) is None:
            raise RuntimeError("the controller or the drive did not come up")
        client.configure(dict(CI_CONFIG), "test")
        if client.wait_status(lambda s: s["config_version"] >= 1, 5) is None:
            raise RuntimeError("the controller did not take the test configuration")
        scene_enable(client, 20)
        yield SimpleNamespace(
            client=client,
            session=session,
            endpoint=endpoint,
            enable=lambda: scene_enable(client),
        )
    finally:
        if client is not None:
            client.close()
        if session is not None:
            session.close()
        _stop(drive)
        _stop(controller)
