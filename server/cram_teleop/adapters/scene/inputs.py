"""The scene's inputs: the gizmo and the Control tab's buttons, the lease policy, the outbox.

Callbacks run in viser's threads (the gizmo's in its event loop, the buttons' in its thread
pool). They validate, check the control lease and put port calls into the `Outbox`; they never
touch the scene. The scene thread builds each browser's gizmo (`Inputs.admit`) and moves the
gizmos that are not being dragged (`Inputs.sync_gizmos`).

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
import threading
from collections import Counter, deque
from collections.abc import Callable, Collection
from dataclasses import dataclass, field

import numpy as np
import viser

from cram_teleop.adapters.scene.handles import HandleWriter
from cram_teleop.control.lease import ControlLease, LeaseHeld
from cram_teleop.control.ports import ControllerPort
from cram_teleop.control.status_view import StatusView
from cram_teleop.core.inputs import parse_pose
from cram_teleop.errors import InvalidInput

log = logging.getLogger(__name__)

SOURCE_PREFIX = "viser:"
GIZMO_SCALE_M = 0.25
DRAG_SETTLE_S = 0.3  # after a drag ends, leave the holder's gizmo alone this long
REJECT_REPORT_MIN_INTERVAL_S = 0.05  # per client: at most 20 rejection reports per second


def source_of(client_id: int | None) -> str:
    """The source / lease-holder name of a viser client."""
    return f"{SOURCE_PREFIX}{client_id}"


class Outbox:
    """Port calls made in order by one thread; consecutive targets coalesce (newest wins)."""

    def __init__(self) -> None:
        self._items: deque[tuple[str, Callable[[], None]]] = deque()
        self._cond = threading.Condition()
        self._stopping = False
        self._thread: threading.Thread | None = None

    def put(self, kind: str, fn: Callable[[], None], *, first: bool = False) -> None:
        """Queue one port call.

        Args:
            kind: what the call is ("target", "stop", "configure", ...); named in its log.
            fn: the call.
            first: run it before everything queued (STOP).
        """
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
        """Make the calls still queued, then end the thread (waits at most `timeout` [s])."""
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


@dataclass(frozen=True)
class Wiring:
    """What the scene's parts (`Inputs`, `config_sync.ConfigSync`) are all wired to, built
    once by `SceneServer`.

    Attributes:
        ctrl: the controller port (its calls go through `outbox`).
        outbox: the queue of port calls.
        writer: the scene thread's handle writer.
        clock: monotonic clock [s].
        latest_status: the newest status stored, as its view (None before the first).
    """

    ctrl: ControllerPort
    outbox: Outbox
    writer: HandleWriter
    clock: Callable[[], float]
    latest_status: Callable[[], StatusView | None]


@dataclass
class _ClientView:
    """Per-browser state. Guarded by `Inputs._lock`."""

    client: viser.ClientHandle
    gizmo: viser.TransformControlsHandle
    dragging: bool = False  # holds the lease and is dragging
    refused_drag: bool = False  # dragging without the lease: updates ignored
    explicit: bool = False  # took control with the button (a drag end does not release it)
    settle_until: float = 0.0
    ignored: int = 0
    last_reject_report: float = -math.inf
    own_gui: list = field(default_factory=list)  # its client-scoped GUI elements


class Inputs:
    """The browsers' gizmos and buttons: checked, under the lease, queued to the controller.

    Args:
        wiring: the controller port, outbox, handle writer (the lease line), clock (lease
            timing, throttles) and newest status.
        lease: the control lease shared with the HTTP API.
        connected_ids: the ids of the browsers viser has now.
        presets: preset name -> pose target ({"position", "wxyz"}), for the presets buttons.
        home: the Home pose target, or None (the Home button then does nothing).
        default_pose: where the gizmos sit before the first status.
    """

    def __init__(
        self,
        wiring: Wiring,
        lease: ControlLease,
        *,
        connected_ids: Callable[[], Collection[int]],
        presets: dict[str, dict],
        home: dict | None,
        default_pose: dict,
    ) -> None:
        self._ctrl, self._outbox, self._writer = wiring.ctrl, wiring.outbox, wiring.writer
        self._clock, self._latest_status = wiring.clock, wiring.latest_status
        self._lease = lease
        self._connected_ids = connected_ids
        self._presets = presets
        self._home = home
        self._default_pose = default_pose
        self._lock = threading.Lock()
        self._views: dict[int, _ClientView] = {}
        self._pending_connects: list[viser.ClientHandle] = []
        self._notices: list[tuple[int, str, str]] = []
        self._tab: viser.GuiTabHandle | None = None
        self.gizmo_events: Counter[int] = Counter()
        """Gizmo events (drag start, updates, end) received, per viser client id."""
        self.ignored_updates: Counter[int] = Counter()
        """Gizmo updates ignored because another client held the lease, per client id."""

    # --- the Control tab --------------------------------------------------------------------

    def build_controls(self, gui: viser.GuiApi, tab: viser.GuiTabHandle) -> None:
        """Add the lease line and the buttons (inside `tab`, which is current) and wire them."""
        self._tab = tab
        self.lease_md = gui.add_markdown("**Control:** free")
        self.stop_button = gui.add_button("STOP", color="red", icon=viser.Icon.HAND_STOP)
        self.enable_button = gui.add_button("Enable", color="green", icon=viser.Icon.PLAYER_PLAY)
        self.take_button = gui.add_button("Take control", icon=viser.Icon.LOCK)
        self.release_button = gui.add_button("Release control", icon=viser.Icon.LOCK_OPEN)
        self.here_button = gui.add_button("Target = current pose", icon=viser.Icon.TARGET)
        self.home_button = gui.add_button("Home", icon=viser.Icon.HOME)
        self.presets_group = gui.add_button_group("Presets", options=tuple(self._presets))

        self.stop_button.on_click(lambda e: self._press_stop(e.client_id))
        self.enable_button.on_click(lambda e: self.press(e.client_id, "enable", self._send_enable))
        self.take_button.on_click(lambda e: self._take_control(e.client_id))
        self.release_button.on_click(lambda e: self._release_control(e.client_id))
        self.here_button.on_click(
            lambda e: self.press(e.client_id, "target = current pose", self._send_current)
        )
        home = self._home
        if home is not None:
            self.home_button.on_click(
                lambda e: self.press(e.client_id, "home", lambda s: self._send_pose(home, s))
            )

        @self.presets_group.on_click
        def _(event) -> None:
            pose = self._presets.get(event.target.value)
            if pose is not None:
                self.press(
                    event.client_id,
                    f"preset {event.target.value}",
                    lambda s: self._send_pose(pose, s),
                )

    # --- browsers: connect / disconnect -----------------------------------------------------

    def client_ids(self) -> list[int]:
        """Ids of the browsers that have a gizmo (fully connected)."""
        with self._lock:
            return sorted(self._views)

    def watched(self) -> bool:
        """Whether any browser has a gizmo."""
        with self._lock:
            return bool(self._views)

    def gizmo_pose(self, client_id: int) -> tuple[np.ndarray, np.ndarray]:
        """(position [m], wxyz) of one browser's gizmo as the server knows it."""
        with self._lock:
            g = self._views[client_id].gizmo
        return np.array(g.position), np.array(g.wxyz)

    def on_connect(self, client: viser.ClientHandle) -> None:
        # pool thread: the scene thread builds the client's gizmo at its next frame
        with self._lock:
            self._pending_connects.append(client)

    async def on_disconnect(self, client: viser.ClientHandle) -> None:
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

    def admit(self) -> None:
        """Scene thread: build the gizmos of new browsers, show the notices queued."""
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

    def _create_view(self, client: viser.ClientHandle) -> None:
        """Scene thread: the client's own gizmo (and its 'you are' line)."""
        position, wxyz = self._desired_gizmo_pose(self._latest_status())
        gizmo = client.scene.add_transform_controls(
            "/target",
            scale=GIZMO_SCALE_M,
            position=position,
            wxyz=wxyz,
            depth_test=False,
        )
        cid = client.client_id
        gizmo.on_update(self._gizmo_callback(cid))
        with self._tab:
            you = client.gui.add_markdown(f"You are `{source_of(cid)}`.", order=-1.0)
        with self._lock:
            self._views[cid] = _ClientView(client, gizmo, own_gui=[you])
        if cid not in self._connected_ids():  # gone while we built it
            with self._lock:
                self._views.pop(cid, None)
            return
        log.info("scene: %s connected", source_of(cid))

    # --- the gizmo ----------------------------------------------------------------------------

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
            connected = cid in self._connected_ids()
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
        pose = _commanded_pose(self._latest_status())
        if pose is None:
            return
        log.warning("scene: %s %s: holding the current pose", source, why)
        self._outbox.put("target", lambda: self._ctrl.send_target(pose, source))

    # --- buttons and the lease ----------------------------------------------------------------

    def _notify(self, cid: int | None, title: str, body: str) -> None:
        if cid is None:
            return
        with self._lock:
            self._notices.append((cid, title, body))

    def allowed(self, cid: int | None, what: str) -> str | None:
        """The client's source if it may act (holds the lease or nobody does), else None.

        A client refused is told so in a notification (and the refusal is logged).
        """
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

    def press(self, cid: int | None, what: str, action: Callable[[str], None]) -> None:
        """Run `action(source)` if the client may act (see `allowed`)."""
        source = self.allowed(cid, what)
        if source is not None:
            action(source)

    def _send_enable(self, source: str) -> None:
        self._outbox.put("enable", lambda: self._ctrl.enable(source))

    def _send_pose(self, pose: dict, source: str) -> None:
        target = {"position": list(pose["position"]), "wxyz": list(pose["wxyz"])}
        self._outbox.put("target", lambda: self._ctrl.send_target(target, source))

    def _send_current(self, source: str) -> None:
        pose = _commanded_pose(self._latest_status())
        if pose is not None:
            self._send_pose(pose, source)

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

    # --- the scene thread ---------------------------------------------------------------------

    def _desired_gizmo_pose(self, st: StatusView | None) -> tuple[tuple, tuple]:
        """Where every gizmo not being dragged sits: the target, else the commanded pose."""
        if st is not None:
            pose = st.target if st.target is not None else st.ee
            if pose is not None and pose.position is not None and pose.wxyz is not None:
                return tuple(map(float, pose.position)), tuple(map(float, pose.wxyz))
        pose = self._default_pose
        return tuple(pose["position"]), tuple(pose["wxyz"])

    def sync_gizmos(self, st: StatusView | None, now: float) -> None:
        """Scene thread: put every gizmo not being dragged (nor settling) on the target."""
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

    def update_lease_text(self, now: float) -> None:
        """Scene thread: the Control tab's line saying who holds the lease."""
        info = self._lease.info(now)
        if info is None:
            text = "**Control:** free — drag the gizmo or press *Take control*."
        elif info.expires_at is None:
            text = f"**Control:** held by `{info.holder}`."
        else:
            left = max(0.0, info.expires_at - now)
            text = f"**Control:** held by `{info.holder}` (lapses in {math.ceil(left)} s)."
        self._writer.set(self.lease_md, "content", text)


def _commanded_pose(st: StatusView | None) -> dict | None:
    """The status's commanded end-effector pose as the port's pose dict, or None (no
    status, or one without it)."""
    ee = st.ee if st is not None else None
    if ee is None or ee.position is None or ee.wxyz is None:
        return None
    return {"position": list(ee.position), "wxyz": list(ee.wxyz)}
