"""The viser scene: the robot in 3D, the pose-target gizmo, and the operator panel.

`SceneServer` owns the lifetime (the viser server, the outbox and scene threads) and wires
four collaborators, each in its own module:

* `inputs.Inputs`: the gizmos and the Control tab's buttons, the control lease, and the
  `inputs.Outbox` through which every call to the controller goes;
* `config_sync.ConfigSync`: the Tuning tab (built by `tuning.build_tuning_tab`) kept in step
  with the controller's configuration;
* `scene_view.SceneView`: the robot, the ghost, the ellipsoids and the gauges;
* `charts.Charts`: the Charts tab.

Threads, and what each may do (callbacks only validate and hand over):

* viser's event loop runs the gizmo callbacks (async, so a drag's updates stay in order) and
  the connect/disconnect callbacks; viser's thread pool runs the button and input callbacks.
  They validate, check the control lease and put port calls into the outbox. They never
  touch the scene.
* the outbox thread makes the `ControllerPort` calls in order (a bus call that blocks never
  stalls viser), newest target winning when several are queued.
* the scene thread, at about 30 Hz (a `control.rate.FixedRate` without catch-up: a late
  frame re-phases, frames are never burst), reads the newest status through its typed view
  (`control.status_view`, built once per status) and pushes every scene and GUI update
  batched in `server.atomic()`.
* the status listener (a Zenoh thread) only stores the newest status.

The lease policy and the handling of bad input are described in `inputs`.
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import viser

from cram_teleop.adapters.scene.charts import Charts
from cram_teleop.adapters.scene.config_sync import ConfigSync
from cram_teleop.adapters.scene.handles import HandleWriter
from cram_teleop.adapters.scene.inputs import Inputs, Outbox, Wiring
from cram_teleop.adapters.scene.robot_view import read_visuals
from cram_teleop.adapters.scene.scene_view import SceneView
from cram_teleop.adapters.scene.space_view import SpaceView
from cram_teleop.adapters.scene.tuning import TuningTab, tuning_settings
from cram_teleop.control.lease import ControlLease
from cram_teleop.control.ports import ControllerPort
from cram_teleop.control.rate import FixedRate
from cram_teleop.control.status_view import StatusView, status_view
from cram_teleop.core import description
from cram_teleop.core.configurations import cram_configurations
from cram_teleop.core.robot import Robot
from cram_teleop.core.transforms import matrix_to_wxyz
from cram_teleop.errors import CramError

log = logging.getLogger(__name__)

SCENE_RATE_HZ = 30.0

_CONFIGURATION_NAMES = {"STRAIGHT_Q": "straight", "HOME_Q": "home"}


def __getattr__(name: str):
    """`STRAIGHT_Q`, `HOME_Q` and `PRESETS`, read from the robot's configurations file
    (`core.configurations`) on first use, not at import."""
    if name in _CONFIGURATION_NAMES:
        return cram_configurations().q(_CONFIGURATION_NAMES[name])
    if name == "PRESETS":
        return cram_configurations().presets()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


class SceneError(CramError):
    """The 3D scene cannot start or was used wrongly."""


class ScenePortBusy(SceneError):
    """The configured viser port is taken (viser would silently have used the next one)."""


class _NoShareViserServer(viser.ViserServer):
    """A ViserServer whose share-URL tunnel (a public relay) can never be opened.

    The share button is hidden, but any websocket client can still send `ShareUrlRequest`;
    viser's handler calls `request_share_url`, which this override refuses.
    """

    def request_share_url(self, verbose: bool = True) -> str | None:
        log.warning("refused a share-URL request: the viser tunnel is disabled")
        return None


def check_port_free(host: str, port: int) -> None:
    """Raise `ScenePortBusy` if (host, port) cannot be bound now (port 0: any, always fine)."""
    if port == 0:
        return
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as exc:
            raise ScenePortBusy(
                f"the viser port {port} on {host} is not available ({exc.strerror}); "
                "stop what uses it or choose another with --viser-port"
            ) from None


class SceneServer:
    """The browser scene and panel for one robot, fed by a `ControllerPort`.

    Args:
        client: the controller port (send inputs, read status).
        lease: the control lease shared with the HTTP API.
        robot: the robot model (the scene uses its own copies).
        host: interface to bind; 127.0.0.1 unless the robot is meant to be reachable.
        port: TCP port; start() fails with `ScenePortBusy` if it is taken. 0: any free port.
        urdf_path: URDF whose visuals are drawn (default: CRAM's).
        rate_hz: scene and GUI update rate [Hz].
        clock: monotonic clock [s] (lease timing, throttles).
    """

    def __init__(
        self,
        client: ControllerPort,
        lease: ControlLease,
        robot: Robot,
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        urdf_path: str | Path | None = None,
        rate_hz: float = SCENE_RATE_HZ,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not 1.0 <= rate_hz <= 120.0:
            raise SceneError(f"rate_hz must be in [1, 120], got {rate_hz}")
        self._ctrl = client
        self._robot = robot.copy()  # the scene thread's
        self._host = host
        self._requested_port = port
        self._urdf_path = Path(urdf_path) if urdf_path else description.default_urdf_path()
        self._period = 1.0 / rate_hz
        self._clock = clock
        self._status: dict | None = None  # the newest status stored (the listener's)
        self._viewed: tuple[object, StatusView | None] = (None, None)  # (a status, its view)
        self._measures = None  # the newest non-None `measures` of a status the frames read
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._server: viser.ViserServer | None = None
        self._closed = False
        self.frames = 0
        """Scene frames pushed so far (for tests and the benchmark)."""
        n = robot.n
        named = cram_configurations()
        straight = named.q("straight")
        if n != len(straight):  # another robot (--urdf): no CRAM presets
            self._presets: dict[str, dict] = {}
            self._home: dict | None = None
        else:
            self._presets = {name: self._pose_of(q) for name, q in named.presets().items()}
            self._home = self._pose_of(named.q("home"))
        q_rest = straight if n == len(straight) else np.zeros(n)

        self._outbox = Outbox()
        writer = HandleWriter()
        wiring = Wiring(client, self._outbox, writer, clock, self._latest_view)
        self._inputs = Inputs(
            wiring,
            lease,
            connected_ids=self._connected_ids,
            presets=self._presets,
            home=self._home,
            default_pose=self._pose_of(q_rest),  # the gizmos' pose before the first status
        )
        self._config = ConfigSync(
            wiring, self._robot, tuning_settings(), allowed=self._inputs.allowed
        )
        self._tuning: TuningTab | None = None  # the Tuning tab's handles, once started
        self._view = SceneView(self._robot, writer)
        self._space = SpaceView(writer)
        self._charts = Charts(self._robot)
        self.gizmo_events = self._inputs.gizmo_events
        """Gizmo events (drag start, updates, end) received, per viser client id."""
        self.ignored_updates = self._inputs.ignored_updates
        """Gizmo updates ignored because another client held the lease, per client id."""

    def _pose_of(self, q) -> dict:
        """The pose target of a joint configuration (FK), as the port's pose dict."""
        q = self._robot.check_q(np.clip(q, self._robot.limits.q_min, self._robot.limits.q_max))
        T = self._robot.fk(q)
        return {"position": T[:3, 3].tolist(), "wxyz": matrix_to_wxyz(T[:3, :3]).tolist()}

    def _connected_ids(self):
        server = self._server
        return server.get_clients() if server is not None else {}

    # --- lifetime -----------------------------------------------------------------------------

    @property
    def server(self) -> viser.ViserServer:
        if self._server is None:
            raise SceneError("the scene is not started")
        return self._server

    @property
    def port(self) -> int:
        """The port actually bound."""
        return self.server.get_port()

    @property
    def url(self) -> str:
        return f"http://{self._host}:{self.port}"

    def start(self) -> None:
        """Bind, build the scene and panel, start the outbox and scene threads.

        Raises:
            ScenePortBusy: the configured port is taken (checked before and after binding).
        """
        if self._server is not None:
            raise SceneError("the scene is already started")
        visuals = read_visuals(self._urdf_path)
        check_port_free(self._host, self._requested_port)
        server = _NoShareViserServer(
            host=self._host, port=self._requested_port, label="CRAM Teleop", verbose=False
        )
        if self._requested_port != 0 and server.get_port() != self._requested_port:
            got = server.get_port()
            server.stop()
            raise ScenePortBusy(
                f"the viser port {self._requested_port} on {self._host} was taken while "
                f"starting (viser fell back to {got}); choose another with --viser-port"
            )
        self._server = server
        try:
            self._view.build(server, visuals)
            self._space.build(server.scene)
            self._build_gui(server)
            server.on_client_connect(self._inputs.on_connect)
            server.on_client_disconnect(self._inputs.on_disconnect)
            self._ctrl.add_status_listener(self._on_status)
            current = self._ctrl.status
            if current is not None and self._status is None:
                self._on_status(current)
            self._outbox.start()
            self._config.request()
            self._thread = threading.Thread(target=self._run, name="cram-scene", daemon=True)
            self._thread.start()
        except BaseException:
            self.stop()
            raise
        log.info("3D scene at %s", self.url)

    def stop(self) -> None:
        """Stop the scene thread, the outbox and the viser server (idempotent)."""
        self._closed = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join(3.0)
            self._thread = None
        self._outbox.stop()
        if self._server is not None:
            self._server.stop()
            self._server = None

    def __enter__(self) -> SceneServer:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def _build_gui(self, server: viser.ViserServer) -> None:
        """The panel's tabs, each filled by the collaborator that owns it."""
        gui = server.gui
        gui.configure_theme(control_width="large", show_share_button=False, show_logo=False)
        gui.main_panel.dock_right()  # beside the 3D view, not over it
        tabs = gui.add_tab_group()
        tab_control = tabs.add_tab("Control", viser.Icon.STEERING_WHEEL)
        with tab_control:
            self._inputs.build_controls(gui, tab_control)
            self._view.add_gauges(gui)
            self._space.add_gauge(gui)
        with tabs.add_tab("Joints", viser.Icon.ADJUSTMENTS):
            self._view.add_joint_limits(gui)
        with tabs.add_tab("Charts", viser.Icon.CHART_LINE):
            self._charts.build(gui)
        with tabs.add_tab("Tuning", viser.Icon.SETTINGS):
            self._tuning = self._config.build(gui)

    # --- what tests and the app may read ---------------------------------------------------

    def client_ids(self) -> list[int]:
        """Ids of the browsers that have a gizmo (fully connected)."""
        return self._inputs.client_ids()

    def wait_clients(self, count: int, timeout: float) -> bool:
        """Block until at least `count` browsers are fully connected."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if len(self.client_ids()) >= count:
                return True
            time.sleep(0.02)
        return len(self.client_ids()) >= count

    def gizmo_pose(self, client_id: int) -> tuple[np.ndarray, np.ndarray]:
        """(position [m], wxyz) of one browser's gizmo as the server knows it."""
        return self._inputs.gizmo_pose(client_id)

    # --- status (Zenoh thread) ------------------------------------------------------------

    def _on_status(self, status: dict) -> None:
        """Store the newest status only (runs in a bus thread; the frames view it)."""
        if self._closed:
            return
        self._status = status

    def _view_of(self, status: dict | None) -> StatusView | None:
        """The typed view of a status, built once per status (the last one is kept)."""
        if status is None:
            return None
        seen, view = self._viewed
        if seen is not status:
            view = status_view(status)
            self._viewed = (status, view)  # one assignment: safe from any thread
        return view

    def _latest_view(self) -> StatusView | None:
        """The view of the newest status stored (None before the first)."""
        return self._view_of(self._status)

    # --- the scene thread -------------------------------------------------------------------

    def _run(self) -> None:
        # no catch-up: a frame draws the newest status, so a late one re-phases the schedule
        # (frames are skipped, never burst)
        FixedRate(self._period, clock=self._clock, catch_up_s=0.0).run(self._tick, self._stop)

    def _tick(self, now: float) -> None:
        try:
            self._frame(now)
        except Exception:
            log.exception("scene frame failed")

    def _frame(self, now: float) -> None:
        server = self._server
        if server is None:
            return
        self._inputs.admit()
        live = self._ctrl.status  # marked CONTROLLER_LOST by the port while the controller is gone
        st = self._view_of(live if live is not None else self._status)
        if st is not None and st.measures is not None:
            self._measures = st.measures
        self._config.poll(st, now)
        watched = self._inputs.watched()
        if st is not None:
            threshold = self._config.ik_config()["threshold"]
            distances = self._config.distances()
            self._charts.sample(st, self._measures, threshold, now, distances)
        if not watched:
            return  # nobody looks: no scene work (a browser that connects gets the next frame)
        with server.atomic():
            if st is not None:
                self._draw(st, now)
            self._inputs.sync_gizmos(st, now)
            self._inputs.update_lease_text(now)
            self._config.apply_to_gui()
            self._config.show_feedback(now)
        self.frames += 1

    def _draw(self, st: StatusView, now: float) -> None:
        tuning = self._tuning
        self._view.draw(
            st,
            self._measures,
            self._config.ik_config(),
            now,
            show_ghost=bool(tuning.show_ghost.value),
            show_task=bool(tuning.show_task.value),
        )
        d_i, d_s = self._config.distances()
        self._space.draw(st, self._ctrl.environment, d_i, d_s)
        self._charts.push(now)

    @property
    def space(self) -> SpaceView:
        """The environment's handles, the closest pair's line and the gauge (for tests)."""
        return self._space

    @property
    def charts(self) -> Charts:
        """The Charts tab's charts and histories (for tests)."""
        return self._charts
