"""What the GUI panel shows, as pure functions of a status: gauges, joint-limit bars, chart data.

No viser calls here: `server.py` puts the strings and arrays into viser handles. The HTML is
inline-styled (no scripts), built only from numbers and fixed labels.
"""

from __future__ import annotations

import html
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

# status code -> badge colour
CODE_COLORS = {
    "ESTOP": "#e03131",
    "DRIVE_LOST": "#e03131",
    "INVALID_INPUT": "#f08c00",
    "HALTED_STALE_INPUT": "#f08c00",
    "JOINT_LIMIT": "#f08c00",
    "NEAR_SINGULAR": "#f08c00",
    "TRACKING": "#1971c2",
    "CONVERGED": "#2f9e44",
    "IDLE": "#868e96",
}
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


def gauges_html(status: dict, measures: dict | None, scales: GaugeScales) -> str:
    """The gauge block: status code, drive, measures, λ, errors, loop rate.

    Args:
        status: the controller's status dict.
        measures: the newest non-None `status["measures"]` (None before the first one).
        scales: full scales and the threshold.
    """
    code = str(status.get("code", "?"))
    color = CODE_COLORS.get(code, "#868e96")
    connected = bool(status.get("drive_connected"))
    drive = (
        f'<span style="color:{GOOD}">● drive connected</span>'
        if connected
        else f'<span style="color:{BAD};font-weight:bold">● drive LOST</span>'
    )
    hint = ""
    if code == "ESTOP":
        hint = "stop latched: press Enable to clear it (starts no motion)"
    elif code == "DRIVE_LOST" and connected:
        hint = "the drive is back: press Enable to resume (starts no motion)"
    parts = [
        '<div style="font-family:sans-serif">',
        '<div style="display:flex;justify-content:space-between;align-items:center">'
        f'<span style="background:{color};color:white;padding:2px 8px;border-radius:4px;'
        f'font-weight:bold" data-testid="status-code">{html.escape(code)}</span>{drive}</div>',
        '<div style="font-size:12px;margin-top:2px">'
        f"mode {html.escape(str(status.get('mode', '?')))}"
        f" · source {html.escape(str(status.get('source') or '—'))}</div>",
    ]
    if hint:
        parts.append(f'<div style="font-size:12px;color:{BAD}">{hint}</div>')
    m = measures or {}
    h0 = scales.threshold
    for key, label in (
        ("harmonic_isotropy", "Δ<sub>H</sub> harmonic isotropy"),
        ("whim", "Δ<sub>W</sub> WHIM"),
        ("lci", "LCI"),
        ("isotropy", "Δ isotropy"),
    ):
        v = _num(m.get(key))
        mark = " ◀ damping" if key == scales.damping else ""
        parts.append(_bar(label + mark, _fmt(v), v, measure_color(v, h0)))
    v = _num(m.get("hmmi"))
    parts.append(_bar("HMMI [m/rad]", _fmt(v), v / scales.hmmi, NEUTRAL))
    v = _num(m.get("yoshikawa"))
    parts.append(_bar("μ Yoshikawa [(m/rad)³]", _fmt(v), v / scales.yoshikawa, NEUTRAL))
    lam = _num(status.get("lambda"))
    lam_frac = lam / scales.lambda_max if scales.lambda_max > 0 else 0.0
    parts.append(_bar("λ damping [m²]", _fmt(lam, 5), lam_frac, WARN if lam > 0 else GOOD))
    ep = _num(status.get("error_position"))
    er = _num(status.get("error_rotation"))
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
    loop = status.get("loop") or {}
    rate = _num(loop.get("rate_hz"))
    setpoint = _num(loop.get("rate_setpoint_hz"))
    p99 = _num(loop.get("period_error_p99_s"))
    rate_ok = math.isfinite(rate) and math.isfinite(setpoint) and rate >= 0.98 * setpoint
    parts.append(
        _bar(
            "loop rate [Hz]",
            f"{_fmt(rate, 1)} / {_fmt(setpoint, 0)} (p99 err {_fmt(p99 * 1e3, 3)} ms)",
            rate / setpoint if setpoint > 0 else 0.0,
            GOOD if rate_ok else WARN,
        )
    )
    rejected = int(finite_or(status.get("rejected"), 0.0))
    last = str(status.get("last_rejection") or "")
    if rejected:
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


def finite_or(value, fallback: float) -> float:
    v = _num(value)
    return v if math.isfinite(v) else fallback
