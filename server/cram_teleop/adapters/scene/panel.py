"""What the GUI panel shows, as pure functions of a status: gauges, joint-limit bars, chart data.

No viser calls here: `scene_view`, `charts` and `config_sync` put the strings and arrays into
viser handles. The HTML is inline-styled (no scripts), built only from numbers and fixed
labels. A status is read through its typed view (`cram_teleop.control.status_view`); a
status dict given instead is viewed first.
"""

from __future__ import annotations

import html
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import Enum
from typing import Any

import numpy as np

from cram_teleop.control.controller import StatusCode
from cram_teleop.control.ports import CONTROLLER_LOST
from cram_teleop.control.status_view import MEASURES, StatusView, object_view, status_view
from cram_teleop.core.ik import DampingMeasure

# status code -> badge colour (CONTROLLER_LOST is the web side's: the port sets it)
CODE_COLORS: dict[StatusCode | str, str] = {
    StatusCode.ESTOP: "#e03131",
    StatusCode.DRIVE_LOST: "#e03131",
    StatusCode.DRIVE_FAULT: "#e03131",
    CONTROLLER_LOST: "#e03131",
    StatusCode.INVALID_INPUT: "#f08c00",
    StatusCode.COLLISION_STOP: "#e03131",
    StatusCode.NEAR_COLLISION: "#f08c00",
    StatusCode.HALTED_STALE_INPUT: "#f08c00",
    StatusCode.JOINT_LIMIT: "#f08c00",
    StatusCode.NEAR_SINGULAR: "#f08c00",
    StatusCode.TRACKING: "#1971c2",
    StatusCode.CONVERGED: "#2f9e44",
    StatusCode.UNREACHABLE: "#f08c00",
    StatusCode.IDLE: "#868e96",
}
NORMALISED_MEASURES: tuple[tuple[DampingMeasure, str], ...] = (
    (DampingMeasure.HARMONIC, "Δ<sub>H</sub> harmonic isotropy"),
    (DampingMeasure.WHIM, "Δ<sub>W</sub> WHIM"),
    (DampingMeasure.LCI, "LCI"),
    (DampingMeasure.ISOTROPY, "Δ isotropy"),
)
"""The measures on [0, 1] that can drive the damping, with their gauge labels; a status's
`measures` names each by the damping measure's value."""
GOOD, WARN, BAD, NEUTRAL = "#2f9e44", "#f08c00", "#e03131", "#1971c2"
NEAR_THRESHOLD_FACTOR = 1.5
"""A measure below this x H_0 counts as near its threshold (orange); below H_0: red."""
LIMIT_WARN_FRACTION = 0.15  # joint margin below this fraction of half the range: orange
LIMIT_BAD_FRACTION = 0.05  # ... below this: red
ERROR_FULL_SCALE_M = 0.05  # position error bar full at 50 mm
ERROR_FULL_SCALE_RAD = math.radians(10.0)  # orientation error bar full at 10 deg


def _num(value) -> float:
    """A status number, or NaN for None / non-numbers."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return math.nan
    return float(value)


def _bar(label: str, text: str, fraction: float, color: str) -> str:
    f = 0.0 if not math.isfinite(fraction) else min(1.0, max(0.0, fraction))
    return (
        '<div style="margin:3px 0">'
        '<div style="display:flex;justify-content:space-between;font-size:12px">'
        f'<span>{label}</span><span style="font-family:monospace">{html.escape(text)}</span>'
        "</div>"
        '<div style="background:#e9ecef;height:6px;border-radius:3px">'
        f'<div style="width:{100 * f:.1f}%;height:6px;border-radius:3px;background:{color}">'
        "</div></div></div>"
    )


def status_code(status: StatusView | Mapping) -> StatusCode | str:
    """The status's code as a `StatusCode`; a code this version does not know stays the
    string that came ("?" when there is none)."""
    code = status_view(status).code
    return "?" if code is None else code


def _text(value: Any, missing: str = "?") -> str:
    """A status value as shown: an Enum by its value, None as `missing`."""
    if value is None:
        return missing
    return str(value.value) if isinstance(value, Enum) else str(value)


def _fmt(value: float, digits: int = 3) -> str:
    return "—" if not math.isfinite(value) else f"{value:.{digits}f}"


def measure_color(value: float, threshold: float) -> str:
    """Colour of a normalised measure against the damping threshold H_0."""
    if not math.isfinite(value):
        return NEUTRAL
    if value <= threshold:
        return BAD
    if value <= NEAR_THRESHOLD_FACTOR * threshold:
        return WARN
    return GOOD


@dataclass(frozen=True)
class GaugeScales:
    """Full-scale values of the unbounded gauges.

    Attributes:
        hmmi: HMMI at which its bar is full [m/rad].
        yoshikawa: μ at which its bar is full [(m/rad)^3].
        lambda_max: λ at which the λ bar is full [m²] (the configured λ_max).
        threshold: H_0, the damping threshold of the normalised measures.
        damping: the configured damping measure (its gauge is marked).
    """

    hmmi: float
    yoshikawa: float
    lambda_max: float
    threshold: float
    damping: str


def collision_hint(code: StatusCode, clearance) -> str:
    """The badge's hint for NEAR_COLLISION / COLLISION_STOP, naming the nearest pair."""
    what = (
        "held: the step would pass the security distance"
        if code is StatusCode.COLLISION_STOP
        else "slowed by the velocity damper"
    )
    if clearance is None or not clearance.pair:
        return what
    mm = _num(clearance.min_m) * 1e3
    return f"{what}: {' – '.join(clearance.pair)} at {_fmt(mm, 1)} mm"


def gauges_html(
    status: StatusView | Mapping,
    measures: Any | None,
    scales: GaugeScales,
    *,
    show_rejection: bool = True,
) -> str:
    """The gauge block: status code, drive, measures, λ, errors, loop rate.

    Args:
        status: the controller's status (its view, or the dict).
        measures: the newest non-None `measures` of a status (its view, or the dict; None
            before the first one).
        scales: full scales and the threshold.
        show_rejection: show the last rejected input (False once it is old news).
    """
    st = status_view(status)
    code = status_code(st)
    shown = _text(code)
    color = CODE_COLORS.get(code, "#868e96")
    connected = bool(st.drive_connected)
    drive = (
        f'<span style="color:{GOOD}">● drive connected</span>'
        if connected
        else f'<span style="color:{BAD};font-weight:bold">● drive LOST</span>'
    )
    hint = ""
    if code is StatusCode.ESTOP:
        hint = "stop latched: press Enable to clear it (starts no motion)"
    elif code is StatusCode.DRIVE_LOST and connected:
        hint = "the drive is back: press Enable to resume (starts no motion)"
    elif code == CONTROLLER_LOST:
        hint = "no status from the controller: it comes back stopped; then press Enable"
    elif code in (StatusCode.NEAR_COLLISION, StatusCode.COLLISION_STOP):
        hint = collision_hint(code, st.clearance)
    parts = [
        '<div style="font-family:sans-serif">',
        '<div style="display:flex;justify-content:space-between;align-items:center">'
        f'<span style="background:{color};color:white;padding:2px 8px;border-radius:4px;'
        f'font-weight:bold" data-testid="status-code">{html.escape(shown)}</span>{drive}</div>',
        '<div style="font-size:12px;margin-top:2px">'
        f"mode {html.escape(_text(st.mode))}"
        f" · source {html.escape(_text(st.source or None, '—'))}</div>",
        '<div style="font-size:12px" data-testid="status-activity">'
        f"{html.escape(_text(st.activity).lower())}"
        f"{html.escape(''.join(' · ' + _text(c) for c in st.conditions or ()))}</div>",
    ]
    if hint:
        parts.append(
            f'<div style="font-size:12px;color:{BAD}" data-testid="status-hint">'
            f"{html.escape(hint)}</div>"
        )
    m = measures_view(measures)
    h0 = scales.threshold
    for measure, label in NORMALISED_MEASURES:
        v = normalised_measure(m, measure)
        mark = " ◀ damping" if measure == scales.damping else ""
        parts.append(_bar(label + mark, _fmt(v), v, measure_color(v, h0)))
    v = _num(m.hmmi)
    parts.append(_bar("HMMI [m/rad]", _fmt(v), v / scales.hmmi, NEUTRAL))
    v = _num(m.yoshikawa)
    parts.append(_bar("μ Yoshikawa [(m/rad)³]", _fmt(v), v / scales.yoshikawa, NEUTRAL))
    lam = _num(st.lam)
    lam_frac = lam / scales.lambda_max if scales.lambda_max > 0 else 0.0
    parts.append(_bar("λ damping [m²]", _fmt(lam, 5), lam_frac, WARN if lam > 0 else GOOD))
    ep = _num(st.error_position)
    er = _num(st.error_rotation)
    parts.append(
        _bar(
            "position error [mm]",
            _fmt(ep * 1e3, 2),
            ep / ERROR_FULL_SCALE_M,
            NEUTRAL,
        )
    )
    parts.append(
        _bar("orientation error [°]", _fmt(math.degrees(er), 2), er / ERROR_FULL_SCALE_RAD, NEUTRAL)
    )
    loop = st.loop
    rate = _num(loop and loop.rate_hz)
    setpoint = _num(loop and loop.rate_setpoint_hz)
    p99 = _num(loop and loop.period_error_p99_s)
    rate_ok = math.isfinite(rate) and math.isfinite(setpoint) and rate >= 0.98 * setpoint
    parts.append(
        _bar(
            "loop rate [Hz]",
            f"{_fmt(rate, 1)} / {_fmt(setpoint, 0)} (p99 err {_fmt(p99 * 1e3, 3)} ms)",
            rate / setpoint if setpoint > 0 else 0.0,
            GOOD if rate_ok else WARN,
        )
    )
    rejected = int(finite_or(st.rejected, 0.0))
    last = _text(st.last_rejection, "")
    if rejected and show_rejection:
        parts.append(
            f'<div style="font-size:12px;color:{WARN}">rejected inputs: {rejected}; last: '
            f"{html.escape(last)}</div>"
        )
    parts.append("</div>")
    return "".join(parts)


def joint_limits_html(
    q: Sequence[float],
    q_min: np.ndarray,
    q_max: np.ndarray,
    is_revolute: np.ndarray,
    names: Sequence[str] | None = None,
) -> str:
    """One bar per joint: value and margin to the nearer limit (mm or °), coloured near it.

    The bar is the margin as a fraction of half the range (full: mid-range; empty: at a limit).
    """
    q = np.asarray(q, dtype=float)
    rows = ['<div style="font-family:sans-serif">']
    for j in range(q.shape[0]):
        lo, hi = float(q_min[j]), float(q_max[j])
        margin = min(q[j] - lo, hi - q[j])
        half = 0.5 * (hi - lo)
        frac = margin / half if half > 0 else 0.0
        color = BAD if frac < LIMIT_BAD_FRACTION else WARN if frac < LIMIT_WARN_FRACTION else GOOD
        if is_revolute[j]:
            text = f"{math.degrees(q[j]):+7.1f}° (margin {math.degrees(margin):5.1f}°)"
        else:
            text = f"{q[j] * 1e3:7.1f} mm (margin {margin * 1e3:6.1f} mm)"
        label = names[j] if names is not None else f"q{j + 1}"
        rows.append(_bar(html.escape(label), text, frac, color))
    rows.append("</div>")
    return "".join(rows)


class History:
    """A fixed-length ring of samples (time + k values), oldest first when read.

    Args:
        capacity: samples kept (e.g. 20 s x 10 Hz = 200).
        width: values per sample.
    """

    def __init__(self, capacity: int, width: int):
        self._t = np.zeros(capacity)
        self._v = np.zeros((capacity, width))
        self._n = 0
        self._i = 0
        self.capacity = capacity

    def append(self, t: float, values: Sequence[float]) -> None:
        self._t[self._i] = t
        self._v[self._i] = values
        self._i = (self._i + 1) % self.capacity
        self._n = min(self._n + 1, self.capacity)

    def __len__(self) -> int:
        return self._n

    def read(self, now: float) -> tuple[np.ndarray, ...]:
        """(t - now [s] (<= 0), column 0, column 1, ...), oldest first."""
        if self._n < self.capacity:
            idx = np.arange(self._n)
        else:
            idx = (np.arange(self.capacity) + self._i) % self.capacity
        t = self._t[idx] - now
        v = self._v[idx]
        return (t, *(v[:, k].copy() for k in range(v.shape[1])))


_NO_MEASURES = object_view(MEASURES, {})


def measures_view(measures: Any | None) -> Any:
    """The view of a status's `measures` (a dict is viewed; None: every measure None)."""
    return _NO_MEASURES if measures is None else object_view(MEASURES, measures)


def normalised_measure(m: Any, measure: DampingMeasure) -> float:
    """The value of one `NORMALISED_MEASURES` entry in a measures view (NaN when absent)."""
    return _num(getattr(m, measure.value, None))


def finite_or(value, fallback: float) -> float:
    v = _num(value)
    return v if math.isfinite(v) else fallback


# --- settings feedback (the Tuning tab) ---------------------------------------------------------

SUSPICIOUS_FACTOR = 10.0
"""A setting more than this many times its default (or below default / this) asks to confirm."""
FEEDBACK_SHOW_S = 8.0
"""An accepted change's confirmation, and a refusal, stay this long at the field [s]."""


@dataclass(frozen=True)
class Setting:
    """One tunable as the operator reads it.

    Attributes:
        label: the field's name in the operator's words.
        unit: its unit as shown ("" when none).
        valid: the valid range, in words (the controller's validation is authoritative).
        default: the default value in the panel's unit, or None (no suspicion check).
        scale: panel value = controller value x scale (e.g. degrees for radians).
    """

    label: str
    unit: str
    valid: str
    default: float | None
    scale: float = 1.0


def _shown(value, setting: Setting) -> str:
    if isinstance(value, (list, tuple)):
        return "(" + ", ".join(f"{float(v):g}" for v in value) + ")"
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        v = float(value) * setting.scale
        return f"{v:g}" + (f" {setting.unit}" if setting.unit else "")
    return str(value)


def _note(color: str, text: str) -> str:
    return (
        f'<div style="font-family:sans-serif;font-size:12px;color:{color};margin:-4px 0 6px">'
        f"{html.escape(text)}</div>"
    )


def refused_html(setting: Setting, value, reason: str) -> str:
    """The refusal of `value`, at its field: what, why, and the valid range."""
    # the controller's reason names internal fields ("IKParams.lambda_max must be ..."):
    # keep only what follows the name
    why = reason.split(" must ", 1)
    why_text = ("must " + why[1]) if len(why) == 2 else reason
    return _note(
        BAD,
        f"✗ {setting.label} = {_shown(value, setting)} refused ({why_text}). "
        f"Valid: {setting.valid}. The field shows the value in force.",
    )


def is_suspicious(setting: Setting, value) -> bool:
    """Whether a valid `value` (panel unit) is far from the default: SUSPICIOUS_FACTOR x."""
    if setting.default is None or isinstance(value, (list, tuple, str, bool)):
        return False
    v, d = float(value), setting.default
    return d > 0 and (v > SUSPICIOUS_FACTOR * d or 0 < v < d / SUSPICIOUS_FACTOR)


def confirm_html(setting: Setting, value) -> str:
    """The question asked before a suspicious value is applied."""
    ratio = float(value) / setting.default if setting.default else math.nan
    return _note(
        WARN,
        f"⚠ {setting.label} = {_shown(value, setting)} is {ratio:.3g}× the default "
        f"({_shown(setting.default, setting)}). Press “Apply anyway” to use it; "
        "any other change cancels.",
    )


def accepted_html(setting: Setting, value) -> str:
    """The confirmation of an applied change."""
    return _note(GOOD, f"✓ {setting.label} set to {_shown(value, setting)}.")
