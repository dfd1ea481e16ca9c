"""The viser scene: the robot in 3D, the pose-target gizmo, and the operator panel.

Threads, and what each may do (STYLE.md: callbacks only validate and hand over):

* viser's event loop runs the gizmo callbacks (async, so a drag's updates stay in order) and
  the connect/disconnect callbacks; viser's thread pool runs the button and input callbacks.
  They validate, check the control lease and put port calls into the outbox. They never
  touch the scene.
* the outbox thread makes the `ControllerPort` calls in order (a bus call that blocks never
  stalls viser), newest target winning when several are queued.
* the scene thread, at about 30 Hz, reads the newest status and pushes every scene and GUI
  update batched in `server.atomic()`.
* the status listener (a Zenoh thread) only stores the newest status.

Control lease (shared with the HTTP API): a drag start or "Take control" acquires it; a
gizmo update or a button press from another client is ignored (logged with its client id)
and that client's gizmo snaps back to the target; it lapses `lease.idle_timeout_s` after the
drag ends, on "Release", or at once on disconnect. A disconnect while dragging is a released
dead-man switch: the current commanded pose becomes the target, so the arm decelerates
within its limits and holds (no latched stop to clear). STOP never needs the lease.

Bad input: a gizmo pose with a non-finite position or a quaternion that is not unit (a raw
websocket client can send one) is refused here, reported with `report_rejected` (the
status shows INVALID_INPUT) and sends no command.
"""

from __future__ import annotations

import logging
import math
import socket
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import viser

from cram_teleop.adapters.scene import panel
from cram_teleop.adapters.scene.robot_view import RobotLayer, read_visuals
from cram_teleop.control.lease import ControlLease, LeaseHeld
from cram_teleop.control.ports import ControllerPort
from cram_teleop.core import description, measures
from cram_teleop.core.ellipsoid import task_ellipsoid, velocity_ellipsoid
from cram_teleop.core.ik import DampingMeasure, IKParams
from cram_teleop.core.inputs import parse_pose
from cram_teleop.core.robot import Robot
from cram_teleop.core.transforms import matrix_to_wxyz
from cram_teleop.errors import CramError, InvalidInput

log = logging.getLogger(__name__)

SOURCE_PREFIX = "viser:"
SCENE_RATE_HZ = 30.0
CHART_SAMPLE_HZ = 10.0
CHART_PUSH_HZ = 5.0
CHART_WINDOW_S = 20.0
ELLIPSOID_DISPLAY_S = 0.1
"""Drawn radius [m] = radius [m/rad] x this: the EE speed for a joint speed norm of 0.1 rad/s."""
ELLIPSOID_MIN_RADIUS_M = 1e-3  # a singular (flat) ellipsoid is drawn this thin
SHORT_AXIS_MIN_HALF_LENGTH_M = 0.12
GIZMO_SCALE_M = 0.25
DRAG_SETTLE_S = 0.3  # after a drag ends, leave the holder's gizmo alone this long
REJECT_REPORT_MIN_INTERVAL_S = 0.05  # per client: at most 20 rejection reports per second
CONFIG_RECHECK_S = 0.5  # after a config change, re-read the controller's config this late
GHOST_RGB = (120, 170, 255)
GHOST_LOST_RGB = (255, 90, 90)
GHOST_OPACITY = 0.3
VELOCITY_ELLIPSOID_RGB = (20, 170, 160)
TASK_ELLIPSOID_RGB = (150, 80, 220)
PEG_IN_HOLE_W = (1.0, 1.0, 10.0)  # eq. (19)

STRAIGHT_Q = (0.65,) + (0.0,) * 11
"""The paper's straight start: q1 = 0.65 m, every angle 0 -- a singular configuration."""
HOME_Q = (0.65, 0.0, 0.4, 0.0, 0.4, 0.0, 0.4, 0.0, 0.4, 0.0, 0.3, 0.0)
PRESETS: dict[str, tuple[float, ...]] = {
    "Straight (singular)": STRAIGHT_Q,
    "Reach": (0.9, 0.0, 0.8, 0.0, 0.5, 0.0, 0.3, 0.0, 0.2, 0.0, 0.1, 0.0),
    "Side": (0.65, 0.4, 0.4, 0.4, 0.4, 0.3, 0.3, 0.3, 0.3, 0.2, 0.2, 0.2),
}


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


def source_of(client_id: int | None) -> str:
    """The source / lease-holder name of a viser client."""
    return f"{SOURCE_PREFIX}{client_id}"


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


class _Outbox:
    """Port calls made in order by one thread; consecutive targets coalesce (newest wins)."""

    def __init__(self) -> None:
        self._items: deque[tuple[str, Callable[[], None]]] = deque()
        self._cond = threading.Condition()
        self._stopping = False
        self._thread: threading.Thread | None = None

    def put(self, kind: str, fn: Callable[[], None], *, first: bool = False) -> None:
        with self._cond:
            if first:
                self._items.appendleft((kind, fn))
            elif kind == "target" and self._items and self._items[-1][0] == "target":
                self._items[-1] = (kind, fn)
            else:
                self._items.append((kind, fn))
            self._cond.notify()

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="cram-scene-outbox", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 3.0) -> None:
        with self._cond:
            self._stopping = True
            self._cond.notify()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._items and not self._stopping:
                    self._cond.wait()
                if not self._items:
                    return  # stopping and drained
                kind, fn = self._items.popleft()
            try:
                fn()
            except Exception:
                log.exception("scene: %s call to the controller failed", kind)


@dataclass
class _ClientView:
    """Per-browser state. Guarded by `SceneServer._lock`."""

    client: viser.ClientHandle
    gizmo: viser.TransformControlsHandle
    dragging: bool = False  # holds the lease and is dragging
    refused_drag: bool = False  # dragging without the lease: updates ignored
    explicit: bool = False  # took control with the button (a drag end does not release it)
    settle_until: float = 0.0
    ignored: int = 0
    last_reject_report: float = -math.inf
    own_gui: list = field(default_factory=list)  # its client-scoped GUI elements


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
        self._lease = lease
        self._robot = robot.copy()  # the scene thread's
        self._host = host
        self._requested_port = port
        self._urdf_path = Path(urdf_path) if urdf_path else description.default_urdf_path()
        self._period = 1.0 / rate_hz
        self._clock = clock
        self._lock = threading.Lock()
        self._views: dict[int, _ClientView] = {}
        self._pending_connects: list[viser.ClientHandle] = []
        self._notices: list[tuple[int, str, str]] = []
        self._status: dict | None = None
        self._measures: dict | None = None
        self._config: dict | None = None
        self._config_version_seen: int | None = None
        self._config_gen = 0
        self._ik_cache: tuple[int, dict] | None = None
        self._config_gen_applied = -1
        self._config_recheck_at = math.inf
        self._fetching_config = False
        self._outbox = _Outbox()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._server: viser.ViserServer | None = None
        self._closed = False
        self._cache: dict[tuple[int, str], object] = {}
        self.frames = 0
        """Scene frames pushed so far (for tests and the benchmark)."""
        self.gizmo_events: Counter[int] = Counter()
        """Gizmo events (drag start, updates, end) received, per viser client id."""
        self.ignored_updates: Counter[int] = Counter()
        """Gizmo updates ignored because another client held the lease, per client id."""
        n = robot.n
        if n != len(STRAIGHT_Q):
            self._presets: dict[str, dict] = {}
            self._home: dict | None = None
        else:
            self._presets = {name: self._pose_of(q) for name, q in PRESETS.items()}
            self._home = self._pose_of(HOME_Q)
        q_rest = STRAIGHT_Q if n == len(STRAIGHT_Q) else np.zeros(n)
        self._default_pose = self._pose_of(q_rest)  # gizmo pose before the first status
        self._scales = self._unbounded_scales()
        samples = int(CHART_WINDOW_S * CHART_SAMPLE_HZ)
        self._hist_measures = panel.History(samples, 5)
        self._hist_pose = panel.History(samples, 6)
        self._hist_joints = panel.History(samples, n)
        self._next_sample = -math.inf
        self._next_push = -math.inf

    # --- construction helpers -------------------------------------------------------------

    def _pose_of(self, q) -> dict:
        """The pose target of a joint configuration (FK), as the port's pose dict."""
        q = self._robot.check_q(np.clip(q, self._robot.limits.q_min, self._robot.limits.q_max))
        T = self._robot.fk(q)
        return {"position": T[:3, 3].tolist(), "wxyz": matrix_to_wxyz(T[:3, :3]).tolist()}

    def _unbounded_scales(self) -> tuple[float, float]:
        """95th percentiles of HMMI and μ over random configurations: their bars' full scale."""
        rng = np.random.default_rng(0)
        hm, mu = [], []
        for q in self._robot.random_q(rng, 200):
            _, J = self._robot.kinematics(q)
            block = measures.jacobian_block(J, self._robot.is_revolute)
            m = measures.all_measures(block)
            hm.append(m.hmmi)
            mu.append(m.yoshikawa)
        return max(float(np.percentile(hm, 95)), 1e-6), max(float(np.percentile(mu, 95)), 1e-9)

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
            self._build_scene(server, visuals)
            self._build_gui(server)
            server.on_client_connect(self._on_connect)
            server.on_client_disconnect(self._on_disconnect)
            self._ctrl.add_status_listener(self._on_status)
            current = self._ctrl.status
            if current is not None and self._status is None:
                self._on_status(current)
            self._outbox.start()
            self._request_config()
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

    # --- what tests and the app may read ---------------------------------------------------

    def client_ids(self) -> list[int]:
        """Ids of the browsers that have a gizmo (fully connected)."""
        with self._lock:
            return sorted(self._views)

    def wait_clients(self, count: int, timeout: float) -> bool:
        """Block until at least `count` browsers are fully connected."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if len(self.client_ids()) >= count:
                return True
            time.sleep(0.02)
        return len(self.client_ids()) >= count

    def gizmo_pose(self, client_id: int) -> tuple[np.ndarray, np.ndarray]:
        """(position, wxyz) of one browser's gizmo as the server knows it."""
        with self._lock:
            g = self._views[client_id].gizmo
        return np.array(g.position), np.array(g.wxyz)

    # --- scene construction ----------------------------------------------------------------

    def _build_scene(self, server: viser.ViserServer, visuals) -> None:
        scene = server.scene
        scene.set_up_direction("+z")
        # No shadow maps and no HDRI environment: with software WebGL (headless Chromium, a
        # machine without a GPU) prefiltering the environment blocks the page for seconds and
        # shadow maps cost most of each frame; the default lights alone read well.
        scene.configure_environment_map(None)
        scene.configure_default_lights(cast_shadow=False)
        scene.add_light_hemisphere(
            "/lights/sky", sky_color=(255, 255, 255), ground_color=(120, 120, 130), intensity=1.2
        )
        scene.add_light_directional("/lights/key", intensity=1.0, position=(-1.0, -2.0, 3.0))
        scene.world_axes.visible = False
        server.initial_camera.position = (-0.8, -2.4, 1.7)
        server.initial_camera.look_at = (-0.35, 0.2, 1.0)
        scene.add_grid("/grid", width=3.0, height=3.0, cell_size=0.1, section_size=0.5)
        scene.add_frame("/base", axes_length=0.2, axes_radius=0.008)
        self._ee_frame = scene.add_frame("/ee", axes_length=0.1, axes_radius=0.005)
        self._command_layer = RobotLayer(scene, self._robot, visuals, "/robot/command")
        self._ghost_layer = RobotLayer(
            scene,
            self._robot,
            visuals,
            "/robot/measured",
            opacity=GHOST_OPACITY,
            tint=GHOST_RGB,
        )
        self._ghost_layer.set_visible(False)
        self._ell_frame = scene.add_frame("/ellipsoid", show_axes=False)
        self._ell_velocity = scene.add_icosphere(
            "/ellipsoid/velocity",
            radius=1.0,
            color=VELOCITY_ELLIPSOID_RGB,
            opacity=0.35,
            subdivisions=3,
            cast_shadow=False,
            receive_shadow=False,
            scale=(0.05, 0.05, 0.05),
        )
        # the short axis is column 0 of the ellipsoid frame: a rod along the local x axis
        self._ell_short = scene.add_cylinder(
            "/ellipsoid/short_axis",
            radius=0.006,
            height=2 * SHORT_AXIS_MIN_HALF_LENGTH_M,
            color=(240, 140, 0),
            wxyz=(math.sqrt(0.5), 0.0, math.sqrt(0.5), 0.0),  # local z -> x
            cast_shadow=False,
            visible=False,
        )
        self._task_frame = scene.add_frame("/task_ellipsoid", show_axes=False, visible=False)
        self._task_ell = scene.add_icosphere(
            "/task_ellipsoid/W",
            radius=1.0,
            color=TASK_ELLIPSOID_RGB,
            wireframe=True,
            subdivisions=2,
            cast_shadow=False,
            receive_shadow=False,
            scale=(0.05, 0.05, 0.05),
        )

    def _build_gui(self, server: viser.ViserServer) -> None:
        gui = server.gui
        gui.configure_theme(control_width="large", show_share_button=False, show_logo=False)
        tabs = gui.add_tab_group()
        self._tab_control = tabs.add_tab("Control", viser.Icon.STEERING_WHEEL)
        with self._tab_control:
            self._lease_md = gui.add_markdown("**Control lease:** free")
            self._stop_button = stop = gui.add_button(
                "STOP", color="red", icon=viser.Icon.HAND_STOP
            )
            self._enable_button = enable = gui.add_button(
                "Enable / re-enable", color="green", icon=viser.Icon.PLAYER_PLAY
            )
            self._take_button = take = gui.add_button("Take control", icon=viser.Icon.LOCK)
            self._release_button = release = gui.add_button(
                "Release control", icon=viser.Icon.LOCK_OPEN
            )
            self._here_button = here = gui.add_button(
                "Target = current pose", icon=viser.Icon.TARGET
            )
            self._home_button = home = gui.add_button("Home", icon=viser.Icon.HOME)
            self._presets_group = presets = gui.add_button_group("Presets", options=tuple(PRESETS))
            self._gauges = gui.add_html("<i>waiting for the controller…</i>")
        with tabs.add_tab("Joints", viser.Icon.ADJUSTMENTS):
            self._limits_html = gui.add_html("")
        with tabs.add_tab("Charts", viser.Icon.CHART_LINE):
            self._charts = self._build_charts(gui)
        with tabs.add_tab("Tuning", viser.Icon.SETTINGS):
            ik = IKParams()
            self._in_lambda = gui.add_number("λ_max [m²]", ik.lambda_max, min=0.0, step=0.001)
            self._in_threshold = gui.add_number(
                "H₀ threshold", ik.threshold, min=0.001, max=1.0, step=0.01
            )
            self._in_alpha = gui.add_number("α null-space gain [1/s]", 0.5, min=0.0, step=0.05)
            self._in_dead_zone = gui.add_number(
                "null-space dead zone [°]",
                round(math.degrees(ik.dead_zone), 3),
                min=0.0,
                max=90.0,
                step=1.0,
            )
            self._in_damping = gui.add_dropdown(
                "damping measure",
                tuple(m.value for m in DampingMeasure),
                initial_value=ik.damping.value,
            )
            self._in_W = gui.add_vector3(
                "W diagonal", (1.0, 1.0, 1.0), min=(0.0, 0.0, 0.0), step=0.5
            )
            self._peg_button = peg = gui.add_button("W = peg-in-hole (1, 1, 10)")
            self._identity_button = iso = gui.add_button("W = identity")
            self._show_task = gui.add_checkbox("show task ellipsoid W", True)
            self._show_ghost = gui.add_checkbox("show measured ghost", True)

        stop.on_click(lambda e: self._press_stop(e.client_id))
        enable.on_click(lambda e: self._press(e.client_id, "enable", self._send_enable))
        take.on_click(lambda e: self._take_control(e.client_id))
        release.on_click(lambda e: self._release_control(e.client_id))
        here.on_click(
            lambda e: self._press(e.client_id, "target = current pose", self._send_current)
        )
        if self._home is not None:
            home.on_click(
                lambda e: self._press(e.client_id, "home", lambda s: self._send_pose(self._home, s))
            )

        @presets.on_click
        def _(event) -> None:
            pose = self._presets.get(event.target.value)
            if pose is not None:
                self._press(
                    event.client_id,
                    f"preset {event.target.value}",
                    lambda s: self._send_pose(pose, s),
                )

        def config_input(handle, key: str, convert: Callable) -> None:
            @handle.on_update
            def _(event) -> None:
                if event.client_id is None:
                    return  # our own assignment (syncing the panel to the controller)
                self._configure(event.client_id, key, convert(handle.value))

        config_input(self._in_lambda, "lambda_max", float)
        config_input(self._in_threshold, "threshold", float)
        config_input(self._in_alpha, "alpha", float)
        config_input(self._in_dead_zone, "dead_zone", lambda v: math.radians(float(v)))
        config_input(self._in_damping, "damping", str)
        config_input(self._in_W, "W", lambda v: [float(x) for x in v])
        peg.on_click(lambda e: self._configure(e.client_id, "W", list(PEG_IN_HOLE_W)))
        iso.on_click(lambda e: self._configure(e.client_id, "W", [1.0, 1.0, 1.0]))

    def _build_charts(self, gui) -> tuple:
        x_series = {"label": "t [s]"}
        x_scale = {"time": False}

        def line(label: str, stroke: str, dash: tuple | None = None, scale: str = "y") -> dict:
            s = {"label": label, "stroke": stroke, "width": 1.5, "scale": scale}
            if dash:
                s["dash"] = dash
            return s

        empty = lambda k: tuple(np.zeros(0) for _ in range(k))  # noqa: E731
        measures_chart = gui.add_uplot(
            data=empty(6),
            series=(
                x_series,
                line("Δ_H", "#e03131"),
                line("Δ_W", "#7048e8"),
                line("LCI", "#1971c2"),
                line("Δ", "#2f9e44"),
                line("H₀", "#868e96", (4, 4)),
            ),
            scales={"x": x_scale, "y": {"auto": False, "range": (0.0, 1.0)}},
            title="Manipulability measures (Fig. 7)",
            aspect=1.6,
        )
        colors = ("#e03131", "#2f9e44", "#1971c2")
        pose_chart = gui.add_uplot(
            data=empty(7),
            series=(
                x_series,
                *(line(f"{a} desired", c, (4, 4)) for a, c in zip("xyz", colors, strict=True)),
                *(line(f"{a} actual", c) for a, c in zip("xyz", colors, strict=True)),
            ),
            scales={"x": x_scale, "y": {"auto": True}},
            title="End effector: desired vs actual [m] (Fig. 6 top)",
            aspect=1.6,
        )
        palette = (
            "#212529",
            "#e03131",
            "#c2255c",
            "#9c36b5",
            "#6741d9",
            "#3b5bdb",
            "#1971c2",
            "#0c8599",
            "#099268",
            "#2f9e44",
            "#66a80f",
            "#f08c00",
        )
        n = self._robot.n
        joint_series = []
        for j in range(n):
            unit_scale = "deg" if self._robot.is_revolute[j] else "mm"
            unit = "°" if unit_scale == "deg" else "mm"
            joint_series.append(
                line(f"q{j + 1} [{unit}]", palette[j % len(palette)], scale=unit_scale)
            )
        joints_chart = gui.add_uplot(
            data=empty(n + 1),
            series=(x_series, *joint_series),
            scales={"x": x_scale, "deg": {"auto": True}, "mm": {"auto": True}},
            axes=({}, {"scale": "deg", "label": "°"}, {"scale": "mm", "side": 1, "label": "mm"}),
            title="Joints (Fig. 6 bottom)",
            aspect=1.3,
        )
        return measures_chart, pose_chart, joints_chart

    # --- inputs: connect / disconnect ----------------------------------------------------

    def _on_connect(self, client: viser.ClientHandle) -> None:
        # pool thread: the scene thread builds the client's gizmo at its next frame
        with self._lock:
            self._pending_connects.append(client)

    async def _on_disconnect(self, client: viser.ClientHandle) -> None:
        cid = client.client_id
        source = source_of(cid)
        with self._lock:
            view = self._views.pop(cid, None)
            self._pending_connects = [c for c in self._pending_connects if c.client_id != cid]
            was_dragging = view is not None and view.dragging
        if was_dragging:
            self._hold_position(source, "disconnected while dragging")
        if self._lease.release(source, self._clock()):
            log.info("scene: %s disconnected: control lease released", source)

    def _create_view(self, client: viser.ClientHandle) -> None:
        """Scene thread: the client's own gizmo (and its 'you are' line)."""
        position, wxyz = self._desired_gizmo_pose(self._status)
        gizmo = client.scene.add_transform_controls(
            "/target",
            scale=GIZMO_SCALE_M,
            position=position,
            wxyz=wxyz,
            depth_test=False,
        )
        cid = client.client_id
        gizmo.on_update(self._gizmo_callback(cid))
        with self._tab_control:
            you = client.gui.add_markdown(f"You are `{source_of(cid)}`.", order=-1.0)
        with self._lock:
            self._views[cid] = _ClientView(client, gizmo, own_gui=[you])
        if cid not in self.server.get_clients():  # gone while we built it
            with self._lock:
                self._views.pop(cid, None)
            return
        log.info("scene: %s connected", source_of(cid))

    # --- inputs: the gizmo ----------------------------------------------------------------

    def _gizmo_callback(self, cid: int):
        async def on_gizmo(event: viser.TransformControlsEvent) -> None:
            # event loop: no await inside, so a drag's phases and updates stay in order
            self._on_gizmo(cid, event.phase, event.target.position, event.target.wxyz)

        return on_gizmo

    def _on_gizmo(self, cid: int, phase: str, position, wxyz) -> None:
        now = self._clock()
        source = source_of(cid)
        self.gizmo_events[cid] += 1
        with self._lock:
            view = self._views.get(cid)
        if view is None:
            return
        if phase == "start":
            try:
                self._lease.acquire(source, now)
            except LeaseHeld as exc:
                with self._lock:
                    view.refused_drag, view.ignored = True, 0
                log.warning(
                    "scene: drag from %s ignored: the lease is held by %s", source, exc.holder
                )
                self._notify(cid, "Not in control", f"{exc.holder} holds the control lease")
            else:
                with self._lock:
                    view.dragging, view.refused_drag = True, False
            return
        if phase == "end":
            connected = self._server is not None and cid in self._server.get_clients()
            self._end_drag(view, source, now, disconnected=not connected)
            return
        try:
            pose = parse_pose(position, wxyz)
        except InvalidInput as exc:
            reason = f"gizmo pose from {source} refused: {exc}"
            log.warning("scene: %s", reason)
            with self._lock:
                report = now - view.last_reject_report >= REJECT_REPORT_MIN_INTERVAL_S
                if report:
                    view.last_reject_report = now
            if report:
                self._outbox.put("rejected", lambda: self._ctrl.report_rejected(reason, source))
            return
        try:
            self._lease.check(source, now)
        except LeaseHeld as exc:
            self.ignored_updates[cid] += 1
            with self._lock:
                view.ignored += 1
                first = view.ignored == 1
            if first:
                log.warning(
                    "scene: gizmo update from %s ignored: the lease is held by %s",
                    source,
                    exc.holder,
                )
            return  # the scene thread snaps this client's gizmo back to the target
        target = pose.to_json()  # a fresh copy: nothing shared with viser's handle state
        self._outbox.put("target", lambda: self._ctrl.send_target(target, source))

    def _end_drag(self, view: _ClientView, source: str, now: float, *, disconnected: bool) -> None:
        with self._lock:
            was_dragging = view.dragging
            view.dragging = False
            view.settle_until = now + DRAG_SETTLE_S
            ignored, view.ignored = view.ignored, 0
            refused, view.refused_drag = view.refused_drag, False
            explicit = view.explicit
        if refused and ignored:
            log.warning("scene: %d gizmo updates from %s were ignored (no lease)", ignored, source)
        if not was_dragging:
            return
        if disconnected:
            self._hold_position(source, "disconnected while dragging")
            self._lease.release(source, now)
        elif not explicit:
            self._lease.expire_soon(source, now)

    def _hold_position(self, source: str, why: str) -> None:
        """Hold-to-run released: the current commanded pose becomes the target."""
        st = self._status
        if st is None or not isinstance(st.get("ee"), dict):
            return
        pose = {"position": list(st["ee"]["position"]), "wxyz": list(st["ee"]["wxyz"])}
        log.warning("scene: %s %s: holding the current pose", source, why)
        self._outbox.put("target", lambda: self._ctrl.send_target(pose, source))

    # --- inputs: buttons and settings ------------------------------------------------------

    def _notify(self, cid: int | None, title: str, body: str) -> None:
        if cid is None:
            return
        with self._lock:
            self._notices.append((cid, title, body))

    def _allowed(self, cid: int | None, what: str) -> str | None:
        """The client's source if it may act (holds the lease or nobody does), else None."""
        if cid is None:
            return None
        source = source_of(cid)
        try:
            self._lease.check(source, self._clock())
        except LeaseHeld as exc:
            log.warning(
                "scene: %s from %s ignored: the lease is held by %s", what, source, exc.holder
            )
            self._notify(
                cid, "Not in control", f"{what} ignored: {exc.holder} holds the control lease"
            )
            return None
        return source

    def _press_stop(self, cid: int | None) -> None:
        source = source_of(cid)
        log.warning("scene: STOP pressed by %s", source)
        self._outbox.put("stop", lambda: self._ctrl.stop(source), first=True)

    def _press(self, cid: int | None, what: str, action: Callable[[str], None]) -> None:
        source = self._allowed(cid, what)
        if source is not None:
            action(source)

    def _send_enable(self, source: str) -> None:
        self._outbox.put("enable", lambda: self._ctrl.enable(source))

    def _send_pose(self, pose: dict, source: str) -> None:
        target = {"position": list(pose["position"]), "wxyz": list(pose["wxyz"])}
        self._outbox.put("target", lambda: self._ctrl.send_target(target, source))

    def _send_current(self, source: str) -> None:
        st = self._status
        if st is not None and isinstance(st.get("ee"), dict):
            self._send_pose(st["ee"], source)

    def _take_control(self, cid: int | None) -> None:
        if cid is None:
            return
        source = source_of(cid)
        try:
            self._lease.acquire(source, self._clock())
        except LeaseHeld as exc:
            log.warning("scene: take control by %s refused: held by %s", source, exc.holder)
            self._notify(cid, "Not in control", f"{exc.holder} holds the control lease")
            return
        with self._lock:
            view = self._views.get(cid)
            if view is not None:
                view.explicit = True
        log.info("scene: %s took control", source)

    def _release_control(self, cid: int | None) -> None:
        if cid is None:
            return
        source = source_of(cid)
        with self._lock:
            view = self._views.get(cid)
            if view is not None:
                view.explicit = False
        if self._lease.release(source, self._clock()):
            log.info("scene: %s released control", source)

    def _configure(self, cid: int | None, key: str, value) -> None:
        source = self._allowed(cid, f"setting {key}")
        self._config_recheck_at = self._clock() + CONFIG_RECHECK_S  # re-sync the panel either way
        if source is None:
            return
        values = value if isinstance(value, list) else [value]
        if any(isinstance(v, float) and not math.isfinite(v) for v in values):
            reason = f"config {key} from {source} refused: not a finite number"
            self._outbox.put("rejected", lambda: self._ctrl.report_rejected(reason, source))
            return
        patch = {key: value}
        self._outbox.put("configure", lambda: self._ctrl.configure(patch, source))

    def _request_config(self) -> None:
        with self._lock:
            if self._fetching_config:
                return
            self._fetching_config = True

        def fetch() -> None:
            try:
                cfg = self._ctrl.get_config(1.0)
            finally:
                with self._lock:
                    self._fetching_config = False
            if cfg is not None:
                self._config = cfg
                self._config_gen += 1

        self._outbox.put("get_config", fetch)

    # --- status (Zenoh thread) ------------------------------------------------------------

    def _on_status(self, status: dict) -> None:
        """Store the newest status only (runs in a bus thread)."""
        if self._closed:
            return
        self._status = status
        m = status.get("measures")
        if m is not None:
            self._measures = m

    # --- the scene thread -------------------------------------------------------------------

    def _run(self) -> None:
        next_t = self._clock()
        while not self._stop.wait(max(0.0, next_t - self._clock())):
            try:
                self._frame(self._clock())
            except Exception:
                log.exception("scene frame failed")
            next_t += self._period
            now = self._clock()
            if next_t < now - self._period:
                next_t = now  # fell behind: skip frames rather than burst

    def _set(self, handle, attr: str, value, eps: float = 1e-6) -> None:
        """Assign a handle attribute only when it changed (numbers compared within eps)."""
        key = (id(handle), attr)
        last = self._cache.get(key)
        if last is not None:
            if isinstance(value, (tuple, list, np.ndarray)) and isinstance(
                last, (tuple, list, np.ndarray)
            ):
                a, b = np.asarray(value, dtype=float), np.asarray(last, dtype=float)
                if a.shape == b.shape and np.all(np.abs(a - b) <= eps):
                    return
            elif last == value:
                return
        setattr(handle, attr, value)
        self._cache[key] = value

    def _frame(self, now: float) -> None:
        server = self._server
        if server is None:
            return
        with self._lock:
            connects, self._pending_connects = self._pending_connects, []
            notices, self._notices = self._notices, []
        for client in connects:
            self._create_view(client)
        for cid, title, body in notices:
            with self._lock:
                view = self._views.get(cid)
            if view is not None:
                view.client.add_notification(title, body, auto_close_seconds=4.0, color="orange")
        st = self._status
        if st is not None:
            version = st.get("config_version")
            if version != self._config_version_seen:
                self._config_version_seen = version
                self._request_config()
        if now >= self._config_recheck_at:
            self._config_recheck_at = math.inf
            self._request_config()
        with self._lock:
            watched = bool(self._views)
        if st is not None:
            self._sample_charts(st, now)
        if not watched:
            return  # nobody looks: no scene work (a browser that connects gets the next frame)
        with server.atomic():
            if st is not None:
                self._draw(st, now)
            self._sync_gizmos(st, now)
            self._update_lease_text(now)
            self._apply_config_to_gui()
        self.frames += 1

    def _draw(self, st: dict, now: float) -> None:
        q = np.asarray(st["q_command"], dtype=float)
        self._command_layer.set_q(q)
        qm = st.get("q_measured")
        show_ghost = qm is not None and bool(self._show_ghost.value)
        self._ghost_layer.set_visible(show_ghost)
        if show_ghost:
            self._ghost_layer.set_tint(GHOST_RGB if st.get("drive_connected") else GHOST_LOST_RGB)
            self._ghost_layer.set_q(np.asarray(qm, dtype=float))
        T, J = self._robot.kinematics(q)
        self._set(self._ee_frame, "position", tuple(T[:3, 3]))
        self._set(self._ee_frame, "wxyz", tuple(matrix_to_wxyz(T[:3, :3])))
        self._draw_ellipsoids(T, J)
        cfg = self._ik_config()
        scales = panel.GaugeScales(
            hmmi=self._scales[0],
            yoshikawa=self._scales[1],
            lambda_max=cfg["lambda_max"],
            threshold=cfg["threshold"],
            damping=cfg["damping"],
        )
        self._set(self._gauges, "content", panel.gauges_html(st, self._measures, scales))
        lim = self._robot.limits
        self._set(
            self._limits_html,
            "content",
            panel.joint_limits_html(q, lim.q_min, lim.q_max, self._robot.is_revolute),
        )
        self._push_charts(now)

    def _ik_config(self) -> dict:
        """The IK settings the panel uses (threshold, λ_max, damping, W), parsed once per
        configuration fetched."""
        if self._ik_cache is not None and self._ik_cache[0] == self._config_gen:
            return self._ik_cache[1]
        ik = (self._config or {}).get("ik") or {}
        default = IKParams()
        parsed = {
            "lambda_max": float(ik.get("lambda_max", default.lambda_max)),
            "threshold": float(ik.get("threshold", default.threshold)),
            "damping": str(ik.get("damping", default.damping.value)),
            "W": np.asarray(ik.get("W", default.W), dtype=float),
        }
        self._ik_cache = (self._config_gen, parsed)
        return parsed

    def _draw_ellipsoids(self, T: np.ndarray, J: np.ndarray) -> None:
        block = measures.jacobian_block(J, self._robot.is_revolute)
        e = velocity_ellipsoid(block)
        p = tuple(T[:3, 3])
        self._set(self._ell_frame, "position", p)
        self._set(self._ell_frame, "wxyz", tuple(matrix_to_wxyz(e.axes)), eps=1e-4)
        radii = np.maximum(e.radii * ELLIPSOID_DISPLAY_S, ELLIPSOID_MIN_RADIUS_M)
        self._set(self._ell_velocity, "scale", tuple(float(r) for r in radii), eps=1e-4)
        cfg = self._ik_config()
        h0 = cfg["threshold"]
        dH = float(measures.harmonic_isotropy(block))
        near = dH <= panel.NEAR_THRESHOLD_FACTOR * h0
        self._set(self._ell_short, "visible", near)
        if near:
            self._set(self._ell_short, "color", (224, 49, 49) if dH <= h0 else (240, 140, 0))
            half = max(float(radii[0]), SHORT_AXIS_MIN_HALF_LENGTH_M)
            self._set(self._ell_short, "height", 2.0 * half, eps=1e-4)
        show_task = bool(self._show_task.value)
        self._set(self._task_frame, "visible", show_task)
        if show_task:
            try:
                t = task_ellipsoid(cfg["W"], trace=float(np.trace(block @ block.T)))
            except ValueError:
                return
            self._set(self._task_frame, "position", p)
            self._set(self._task_frame, "wxyz", tuple(matrix_to_wxyz(t.axes)), eps=1e-4)
            r = np.maximum(t.radii * ELLIPSOID_DISPLAY_S, ELLIPSOID_MIN_RADIUS_M)
            self._set(self._task_ell, "scale", tuple(float(x) for x in r), eps=1e-4)

    def _sample_charts(self, st: dict, now: float) -> None:
        """Record one chart sample every 1 / CHART_SAMPLE_HZ (also while nobody watches)."""
        if now < self._next_sample:
            return
        self._next_sample = max(self._next_sample + 1.0 / CHART_SAMPLE_HZ, now - 1.0)
        q = np.asarray(st["q_command"], dtype=float)
        m = self._measures or {}
        f = panel.finite_or
        h0 = self._ik_config()["threshold"]
        self._hist_measures.append(
            now, [f(m.get(k), 0.0) for k in ("harmonic_isotropy", "whim", "lci", "isotropy")] + [h0]
        )
        ee = st["ee"]["position"]
        target = st.get("target")
        desired = target["position"] if isinstance(target, dict) else ee
        self._hist_pose.append(now, [*map(float, desired), *map(float, ee)])
        self._hist_joints.append(now, np.where(self._robot.is_revolute, np.degrees(q), q * 1e3))

    def _push_charts(self, now: float) -> None:
        if now >= self._next_push:
            self._next_push = now + 1.0 / CHART_PUSH_HZ
            for chart, hist in zip(
                self._charts, (self._hist_measures, self._hist_pose, self._hist_joints), strict=True
            ):
                chart.data = hist.read(now)

    def _desired_gizmo_pose(self, st: dict | None) -> tuple[tuple, tuple]:
        """Where every gizmo not being dragged sits: the target, else the commanded pose."""
        if st is not None:
            target = st.get("target")
            pose = target if isinstance(target, dict) else st.get("ee")
            if isinstance(pose, dict):
                return tuple(map(float, pose["position"])), tuple(map(float, pose["wxyz"]))
        pose = self._default_pose
        return tuple(pose["position"]), tuple(pose["wxyz"])

    def _sync_gizmos(self, st: dict | None, now: float) -> None:
        position, wxyz = self._desired_gizmo_pose(st)
        want = np.array([*position, *wxyz])
        with self._lock:
            views = [v for v in self._views.values() if not v.dragging and now >= v.settle_until]
        for view in views:
            g = view.gizmo
            have = np.array([*g.position, *g.wxyz], dtype=float)
            if np.all(np.isfinite(have)) and np.max(np.abs(have - want)) < 1e-6:
                continue
            g.position = position
            g.wxyz = wxyz

    def _update_lease_text(self, now: float) -> None:
        info = self._lease.info(now)
        if info is None:
            text = "**Control lease:** free — drag the gizmo or press *Take control*."
        elif info.expires_at is None:
            text = f"**Control lease:** held by `{info.holder}`."
        else:
            left = max(0.0, info.expires_at - now)
            text = f"**Control lease:** held by `{info.holder}` (lapses in {math.ceil(left)} s)."
        self._set(self._lease_md, "content", text)

    def _apply_config_to_gui(self) -> None:
        if self._config_gen == self._config_gen_applied or self._config is None:
            return
        self._config_gen_applied = self._config_gen
        ik = self._config.get("ik") or {}
        try:
            W = np.asarray(ik["W"], dtype=float)
            self._in_lambda.value = float(ik["lambda_max"])
            self._in_threshold.value = float(ik["threshold"])
            self._in_alpha.value = float(ik["alpha"])
            self._in_dead_zone.value = round(math.degrees(float(ik["dead_zone"])), 3)
            self._in_damping.value = str(ik["damping"])
            self._in_W.value = (float(W[0, 0]), float(W[1, 1]), float(W[2, 2]))
        except (KeyError, TypeError, ValueError, IndexError):
            log.warning("scene: unexpected controller config: %r", self._config)
