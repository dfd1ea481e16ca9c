"""The Tuning tab's widgets <-> the controller's configuration.

A change typed in a field (viser's thread pool) is checked as the controller will check it,
then sent as one `configure` patch through the outbox, or asked about first when it is far
from its default. The scene thread re-reads the controller's configuration when its
`config_version` changes (and `CONFIG_RECHECK_S` after any change), puts it into the fields,
and says at each field whether its change was applied or refused.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable

import numpy as np
import viser

from cram_teleop.adapters.scene import panel
from cram_teleop.adapters.scene.inputs import Wiring
from cram_teleop.adapters.scene.tuning import TuningTab, build_tuning_tab
from cram_teleop.control.config import ControllerConfig
from cram_teleop.control.status_view import StatusView
from cram_teleop.control.tunables import tunable
from cram_teleop.core.ik import IKParams
from cram_teleop.core.robot import Robot
from cram_teleop.errors import InvalidInput

log = logging.getLogger(__name__)

CONFIG_RECHECK_S = 0.5  # after a config change, re-read the controller's config this late
CONFIG_APPLY_S = 2.0  # a change not seen in the controller's config this late was refused


class ConfigSync:
    """The controller's configuration as fetched, and the Tuning tab kept in step with it.

    Args:
        wiring: the controller port (`get_config`, `configure`, `report_rejected`), the
            outbox (fetches and patches go through it), the handle writer (the feedback
            lines), the clock and the newest status (its `last_rejection` explains a refusal).
        robot: the robot model a patch is judged with (as the controller judges it).
        settings: the Tuning tab's settings (`tuning.tuning_settings()`).
        allowed: (client id, what) -> the client's source if it may act, else None.
    """

    def __init__(
        self,
        wiring: Wiring,
        robot: Robot,
        settings: dict[str, panel.Setting],
        *,
        allowed: Callable[[int | None, str], str | None],
    ) -> None:
        self._ctrl, self._outbox, self._writer = wiring.ctrl, wiring.outbox, wiring.writer
        self._clock, self._latest_status = wiring.clock, wiring.latest_status
        self._robot = robot
        self._settings = settings
        self._allowed = allowed
        self._lock = threading.Lock()
        self._tab: TuningTab | None = None
        # what was fetched, and which fetch the panel and the parsed IK settings show
        self._config: dict | None = None
        self._config_version_seen: int | None = None
        self._config_gen = 0
        self._ik_cache: tuple[int, dict] | None = None
        self._config_gen_applied = -1
        self._config_recheck_at = math.inf
        self._fetching_config = False
        # per-field feedback. Guarded by _lock.
        self._feedback: dict[str, tuple[str, float]] = {}  # key -> (html, shown until [s])
        self._pending: dict | None = None  # a suspicious change waiting for "Apply anyway"
        self._awaiting: dict[str, tuple] = {}  # key -> (value, refused after [s], as shown)

    @property
    def tab(self) -> TuningTab | None:
        """The Tuning tab's handles (None before `build`)."""
        return self._tab

    def build(self, gui: viser.GuiApi) -> TuningTab:
        """Add the Tuning tab's widgets (inside the tab, which is current) and wire them."""
        tab = build_tuning_tab(gui, self._settings)
        for key, f in tab.fields.items():
            self._wire_field(f.handle, key, f.to_config)
        for key, button in tab.confirm.items():
            button.on_click(lambda e, k=key: self._confirm_pending(e.client_id, k))
        for s in tab.shortcuts.values():
            s.button.on_click(lambda e, s=s: self._configure(e.client_id, s.key, s.value, s.shown))
        self._tab = tab
        return tab

    def _wire_field(self, handle, key: str, convert: Callable) -> None:
        @handle.on_update
        def _(event) -> None:
            if event.client_id is None:
                return  # our own assignment (syncing the panel to the controller)
            self._configure(event.client_id, key, convert(handle.value), handle.value)

    # --- the configuration fetched ------------------------------------------------------------

    def request(self) -> None:
        """Fetch the controller's configuration (through the outbox; one fetch at a time)."""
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

    def poll(self, st: StatusView | None, now: float) -> None:
        """Scene thread: fetch again when the status's `config_version` moved or a re-check
        is due."""
        if st is not None:
            version = st.config_version
            if version != self._config_version_seen:
                self._config_version_seen = version
                self.request()
        if now >= self._config_recheck_at:
            self._config_recheck_at = math.inf
            self.request()

    def ik_config(self) -> dict:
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

    def distances(self) -> tuple[float, float]:
        """(d_i, d_s) [m] of the configuration fetched (the table's defaults before it)."""
        flat = _flat(self._config)
        return tuple(
            float(flat.get(k, tunable(k).default))
            for k in ("influence_distance_m", "security_distance_m")
        )

    # --- changes from the Tuning tab (pool thread) -------------------------------------------

    def _configure(self, cid: int | None, key: str, value, shown=None) -> None:
        """A setting from the Tuning tab (pool thread): checked, then sent or asked about.

        `value` is in the controller's units, `shown` as the field shows it (degrees for the
        dead zone). A value the controller would refuse is explained at the field and not
        sent; one far from its default (`panel.is_suspicious`) waits for "Apply anyway".
        """
        shown = value if shown is None else shown
        setting = self._settings[key]
        source = self._allowed(cid, f"setting {key}")
        with self._lock:
            self._pending = None  # any other change cancels a question
        self._config_recheck_at = self._clock() + CONFIG_RECHECK_S  # re-sync the panel either way
        if source is None:
            return
        values = value if isinstance(value, list) else [value]
        if any(isinstance(v, float) and not math.isfinite(v) for v in values):
            reason = f"config {key} from {source} refused: not a finite number"
            self._refuse(key, setting, shown, "must be a finite number")
            self._outbox.put("rejected", lambda: self._ctrl.report_rejected(reason, source))
            return
        patch = {key: value}
        try:
            self._check_config(patch)
        except InvalidInput as exc:
            reason = f"config {key} from {source} refused: {exc}"
            self._refuse(key, setting, shown, str(exc))
            self._outbox.put("rejected", lambda: self._ctrl.report_rejected(reason, source))
            return
        if panel.is_suspicious(setting, shown):
            with self._lock:
                self._pending = {"key": key, "patch": patch, "shown": shown}
                self._feedback[key] = (panel.confirm_html(setting, shown), math.inf)
            self._config_recheck_at = math.inf  # keep the typed value in the field meanwhile
            return
        self._send_config(key, patch, shown, source)

    def _send_config(self, key: str, patch: dict, shown, source: str) -> None:
        with self._lock:
            self._feedback.pop(key, None)
            self._awaiting[key] = (patch[key], self._clock() + CONFIG_APPLY_S, shown)
        self._outbox.put("configure", lambda: self._ctrl.configure(patch, source))

    def _confirm_pending(self, cid: int | None, key: str) -> None:
        """ "Apply anyway" pressed: send the suspicious change waiting at `key`."""
        source = self._allowed(cid, f"setting {key}")
        with self._lock:
            pending, self._pending = self._pending, None
        if source is None or pending is None or pending["key"] != key:
            return
        self._config_recheck_at = self._clock() + CONFIG_RECHECK_S
        self._send_config(key, pending["patch"], pending["shown"], source)

    def _refuse(self, key: str, setting: panel.Setting, shown, reason: str) -> None:
        with self._lock:
            self._awaiting.pop(key, None)
            self._feedback[key] = (
                panel.refused_html(setting, shown, reason),
                self._clock() + panel.FEEDBACK_SHOW_S,
            )

    def _check_config(self, patch: dict) -> None:
        """Judge `patch` as the controller will: applied to its last configuration.

        Raises:
            InvalidInput: the patched configuration is invalid (the message names the field).
        """
        current = self._config
        if current is None:
            return  # not fetched yet: the controller judges alone
        try:  # rebuilt with the caps fixed at the controller's start-up
            full = ControllerConfig.from_json(self._robot, current)
        except (InvalidInput, KeyError, TypeError):
            return  # a controller with another robot: it judges alone
        full.patched(patch)

    # --- the scene thread ---------------------------------------------------------------------

    def apply_to_gui(self) -> None:
        """Scene thread: put a newly fetched configuration into the fields."""
        tab = self._tab
        if tab is None or self._config_gen == self._config_gen_applied or self._config is None:
            return
        self._config_gen_applied = self._config_gen
        flat = _flat(self._config)
        try:  # all fields or none: a malformed configuration changes no field
            values = {key: f.from_config(flat) for key, f in tab.fields.items()}
        except (KeyError, TypeError, ValueError, IndexError):
            log.warning("scene: unexpected controller config: %r", self._config)
            return
        for key, value in values.items():
            tab.fields[key].handle.value = value

    def _settle_awaited(self, now: float) -> None:
        """Scene thread: confirm changes the controller's config shows; refuse stale ones."""
        flat = _flat(self._config)
        with self._lock:
            awaiting = list(self._awaiting.items())
        for key, (value, refused_after, shown) in awaiting:
            have = flat.get(key)
            if key == "W" and have is not None:
                have = list(np.diag(np.asarray(have, dtype=float)))
            same = False
            try:
                same = have is not None and np.allclose(
                    np.asarray(have, dtype=float), np.asarray(value, dtype=float), rtol=1e-9
                )
            except (TypeError, ValueError):
                same = have == value
            if same:
                with self._lock:
                    self._awaiting.pop(key, None)
                    self._feedback[key] = (
                        panel.accepted_html(self._settings[key], shown),
                        now + panel.FEEDBACK_SHOW_S,
                    )
            elif now > refused_after:
                st = self._latest_status()
                why = st.last_rejection if st is not None else None
                self._refuse(key, self._settings[key], shown, str(why or "refused"))

    def show_feedback(self, now: float) -> None:
        """Scene thread: each field's line and its "Apply anyway" button."""
        tab = self._tab
        if tab is None:
            return
        self._settle_awaited(now)
        with self._lock:
            feedback = dict(self._feedback)
            pending_key = self._pending["key"] if self._pending else None
        for key, handle in tab.feedback.items():
            text, until = feedback.get(key, ("", -math.inf))
            if key == pending_key or now <= until:
                self._writer.set(handle, "content", text)
            else:
                self._writer.set(handle, "content", "")
        for key, button in tab.confirm.items():
            self._writer.set(button, "visible", key == pending_key)


def _flat(config: dict | None) -> dict:
    """The controller's configuration (`ControllerConfig.to_json`) with the IK parameters
    next to the others, as the Tuning tab's fields read it."""
    config = config or {}
    return {**{k: v for k, v in config.items() if k != "ik"}, **(config.get("ik") or {})}
