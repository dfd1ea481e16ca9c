"""The Tuning tab's widgets, generated from the table of tunables, with each field's conversion.

The tab shows the rows of `cram_teleop.control.tunables` marked `tuning_tab`, in table
order; everything (the label, the unit, the valid range, the default, the widget: a number,
a dropdown of a choice's values, or W as its diagonal) comes from the row. Angles are shown in
degrees. `config_sync.ConfigSync` wires the widgets to the controller without knowing any
field by name.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import viser

from cram_teleop.adapters.scene import panel
from cram_teleop.control.tunables import Tunable, tunable, tunables
from cram_teleop.core.configurations import cram_configurations


def _diagonal_text(diagonal) -> str:
    return "(" + ", ".join(f"{x:g}" for x in diagonal) + ")"


_UNITS = {"rad": ("°", 180.0 / math.pi), "m^2": ("m²", 1.0)}
"""How a unit of the table is shown: (unit, panel value / controller value)."""


@dataclass(frozen=True)
class TuningField:
    """One tunable's widget and its conversions.

    Attributes:
        handle: the viser input.
        to_config: the widget's value -> the value in the controller's units.
        from_config: the controller's configuration (flat) -> the widget's value.
    """

    handle: viser.GuiInputHandle
    to_config: Callable[[object], object]
    from_config: Callable[[dict], object]


@dataclass(frozen=True)
class Shortcut:
    """A button that sets one tunable to a fixed value.

    Attributes:
        button: the viser button.
        key: the tunable's key (as in `ControllerConfig.patched`).
        value: the value in the controller's units.
        shown: the value as the field shows it.
    """

    button: viser.GuiButtonHandle
    key: str
    value: object
    shown: object


@dataclass(frozen=True)
class TuningTab:
    """The Tuning tab's handles.

    Attributes:
        fields: tunable key -> its widget and conversions, in the order shown.
        feedback: tunable key -> the line under its field (refusals, questions, confirmations).
        confirm: tunable key -> its "Apply anyway" button (only keys with a default).
        shortcuts: name -> a button that sets one tunable ("peg_in_hole", "identity").
        show_task: the "show task ellipsoid W" checkbox.
        show_ghost: the "show measured ghost" checkbox.
    """

    fields: dict[str, TuningField]
    feedback: dict[str, viser.GuiHtmlHandle]
    confirm: dict[str, viser.GuiButtonHandle]
    shortcuts: dict[str, Shortcut]
    show_task: viser.GuiCheckboxHandle
    show_ghost: viser.GuiCheckboxHandle


def tuning_tab_keys() -> tuple[str, ...]:
    """The tunables the tab shows, in the order shown (read from the table when called)."""
    return tuple(t.name for t in tunables() if t.tuning_tab)


def _shown_unit(t: Tunable) -> tuple[str, float]:
    return _UNITS.get(t.unit, (t.unit, 1.0))


def _valid(t: Tunable, scale: float) -> str:
    if t.kind == "choice":
        return "one of the listed values"
    if t.kind == "weights":
        return f"three numbers, each 0 to {t.hi:g}"
    if t.lo is None or t.hi is None or t.capped_by is not None:
        return t.range_text()  # an open-ended or start-up-capped range, as the docs write it
    lo, hi = t.lo * scale, t.hi * scale
    return f"more than {lo:g}, at most {hi:g}" if t.lo_open else f"{lo:g} to {hi:g}"


def tuning_settings() -> dict[str, panel.Setting]:
    """The Tuning tab's settings as the operator reads them, with the controller's defaults
    (from the table of tunables)."""
    settings = {}
    for name in tuning_tab_keys():
        t = tunable(name)
        unit, scale = _shown_unit(t)
        default = t.default * scale if t.kind == "number" else None
        label = t.label or t.name
        settings[name] = panel.Setting(label, unit, _valid(t, scale), default, scale=scale)
    return settings


def _w_diagonal(config: dict) -> tuple[float, float, float]:
    W = np.asarray(config["W"], dtype=float)
    return (float(W[0, 0]), float(W[1, 1]), float(W[2, 2]))


def _number_field(gui: viser.GuiApi, t: Tunable, s: panel.Setting):
    """A number input for `t`, shown in the panel's unit, and its conversions."""
    step = 10.0 ** (math.floor(math.log10(s.default)) - 1) if s.default else 0.01
    label = f"{s.label} [{s.unit}]" if s.unit else s.label
    if s.scale == 1.0:
        return gui.add_number(label, s.default, step=step), float, lambda c: float(c[t.name])
    return (
        gui.add_number(label, round(s.default, 3), step=step),
        lambda v: float(v) / s.scale,
        lambda c: round(float(c[t.name]) * s.scale, 3),
    )


def build_tuning_tab(gui: viser.GuiApi, settings: dict[str, panel.Setting]) -> TuningTab:
    """Add the Tuning tab's widgets (inside the tab, which is current); wire nothing.

    Each field's `from_config` reads the controller's configuration flat (the IK parameters
    next to the others, as `GET /config` shows it).

    Args:
        gui: the server's GUI API.
        settings: `tuning_settings()` (a field with a default gets an "Apply anyway" button).
    """
    fields: dict[str, TuningField] = {}
    feedback: dict[str, viser.GuiHtmlHandle] = {}
    confirm: dict[str, viser.GuiButtonHandle] = {}
    for name in settings:
        t, s = tunable(name), settings[name]
        if t.kind == "choice":
            values = tuple(m.value for m in t.choices)
            handle = gui.add_dropdown(s.label, values, initial_value=str(t.default))
            to_config, from_config = str, lambda c, k=name: str(c[k])
        elif t.kind == "weights":
            handle = gui.add_vector3(f"{s.label} (diagonal)", (1.0, 1.0, 1.0), step=0.5)
            to_config, from_config = (lambda v: [float(x) for x in v]), _w_diagonal
        else:
            handle, to_config, from_config = _number_field(gui, t, s)
        fields[name] = TuningField(handle, to_config, from_config)
        # the field's own line: refusals, questions and confirmations appear here
        feedback[name] = gui.add_html("")
        if s.default is not None:
            confirm[name] = gui.add_button("Apply anyway", color="orange", visible=False)
    peg = cram_configurations().weights("peg_in_hole").diagonal  # eq. (19)
    shortcuts = {
        "peg_in_hole": Shortcut(
            gui.add_button(f"W = peg-in-hole {_diagonal_text(peg)}"), "W", list(peg), peg
        ),
        "identity": Shortcut(gui.add_button("W = identity"), "W", [1.0, 1.0, 1.0], (1, 1, 1)),
    }
    return TuningTab(
        fields=fields,
        feedback=feedback,
        confirm=confirm,
        shortcuts=shortcuts,
        show_task=gui.add_checkbox("show task ellipsoid W", True),
        show_ghost=gui.add_checkbox("show measured ghost", True),
    )
