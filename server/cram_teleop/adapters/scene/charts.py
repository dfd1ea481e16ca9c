"""The Charts tab: the last 20 s of measures, end-effector pose, joints and clearance (uPlot).

Samples are taken at `CHART_SAMPLE_HZ` from the scene thread, also while nobody watches, into
`panel.History` rings; the charts are redrawn at `CHART_PUSH_HZ`. The clearance chart (the
status's `clearance.min_m` in mm, with d_s and d_i as dashed lines) is empty while no
environment is loaded: its history is cleared on a status without a clearance, so that it
never shows the clearance of an environment that is gone.
"""

from __future__ import annotations

import math

import numpy as np
import viser

from cram_teleop.adapters.scene import panel
from cram_teleop.control.status_view import StatusView
from cram_teleop.core.robot import Robot

CHART_SAMPLE_HZ = 10.0
CHART_PUSH_HZ = 5.0
CHART_WINDOW_S = 20.0
_PALETTE = (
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


def _line(label: str, stroke: str, dash: tuple | None = None, scale: str = "y") -> dict:
    s = {"label": label, "stroke": stroke, "width": 1.5, "scale": scale}
    if dash:
        s["dash"] = dash
    return s


def _empty(k: int) -> tuple[np.ndarray, ...]:
    return tuple(np.zeros(0) for _ in range(k))


class Charts:
    """The four charts and their sample histories.

    Args:
        robot: the robot (its joint count and which joints are revolute).
    """

    def __init__(self, robot: Robot) -> None:
        self._robot = robot
        samples = int(CHART_WINDOW_S * CHART_SAMPLE_HZ)
        self._hist_measures = panel.History(samples, 5)
        self._hist_pose = panel.History(samples, 6)
        self._hist_joints = panel.History(samples, robot.n)
        self._samples = samples
        self._hist_clearance = panel.History(samples, 3)
        self._next_sample = -math.inf
        self._next_push = -math.inf
        self._charts: tuple = ()

    def build(self, gui: viser.GuiApi) -> None:
        """Add the four charts (in the tab that is current)."""
        x_series = {"label": "t [s]"}
        x_scale = {"time": False}
        measures_chart = gui.add_uplot(
            data=_empty(6),
            series=(
                x_series,
                _line("Δ_H", "#e03131"),
                _line("Δ_W", "#7048e8"),
                _line("LCI", "#1971c2"),
                _line("Δ", "#2f9e44"),
                _line("H₀", "#868e96", (4, 4)),
            ),
            scales={"x": x_scale, "y": {"auto": False, "range": (0.0, 1.0)}},
            title="Manipulability measures (Fig. 7)",
            aspect=1.6,
        )
        colors = ("#e03131", "#2f9e44", "#1971c2")
        pose_chart = gui.add_uplot(
            data=_empty(7),
            series=(
                x_series,
                *(_line(f"{a} desired", c, (4, 4)) for a, c in zip("xyz", colors, strict=True)),
                *(_line(f"{a} actual", c) for a, c in zip("xyz", colors, strict=True)),
            ),
            scales={"x": x_scale, "y": {"auto": True}},
            title="End effector: desired vs actual [m] (Fig. 6 top)",
            aspect=1.6,
        )
        n = self._robot.n
        joint_series = []
        for j in range(n):
            unit_scale = "deg" if self._robot.is_revolute[j] else "mm"
            unit = "°" if unit_scale == "deg" else "mm"
            joint_series.append(
                _line(f"q{j + 1} [{unit}]", _PALETTE[j % len(_PALETTE)], scale=unit_scale)
            )
        joints_chart = gui.add_uplot(
            data=_empty(n + 1),
            series=(x_series, *joint_series),
            scales={"x": x_scale, "deg": {"auto": True}, "mm": {"auto": True}},
            axes=({}, {"scale": "deg", "label": "°"}, {"scale": "mm", "side": 1, "label": "mm"}),
            title="Joints (Fig. 6 bottom)",
            aspect=1.3,
        )
        clearance_chart = gui.add_uplot(
            data=_empty(4),
            series=(
                x_series,
                _line("clearance [mm]", "#1971c2"),
                _line("d_s [mm]", "#e03131", (4, 4)),
                _line("d_i [mm]", "#f08c00", (4, 4)),
            ),
            scales={"x": x_scale, "y": {"auto": True}},
            title="Clearance: the nearest pair [mm] (no environment: empty)",
            aspect=1.6,
        )
        self._charts = (measures_chart, pose_chart, joints_chart, clearance_chart)

    def sample(
        self,
        st: StatusView,
        measures_seen,
        threshold: float,
        now: float,
        distances: tuple[float, float],
    ) -> None:
        """Record one sample every 1 / CHART_SAMPLE_HZ (also while nobody watches).

        Args:
            st: the status (its view; one without a commanded pose is not sampled).
            measures_seen: the newest non-None `measures` of a status (its view).
            threshold: H_0 in force (drawn as a line on the measures chart).
            now: the scene clock [s].
            distances: (d_i, d_s) in force [m] (drawn as lines on the clearance chart).
        """
        if now < self._next_sample:
            return
        if st.q_command is None or st.ee is None:
            return  # a controller of another version
        self._next_sample = max(self._next_sample + 1.0 / CHART_SAMPLE_HZ, now - 1.0)
        q = np.asarray(st.q_command, dtype=float)
        m = panel.measures_view(measures_seen)
        f = panel.finite_or
        self._hist_measures.append(
            now,
            [
                f(panel.normalised_measure(m, measure), 0.0)
                for measure, _ in panel.NORMALISED_MEASURES
            ]
            + [threshold],
        )
        ee = st.ee.position
        desired = st.target.position if st.target is not None else ee
        self._hist_pose.append(now, [*map(float, desired), *map(float, ee)])
        self._hist_joints.append(now, np.where(self._robot.is_revolute, np.degrees(q), q * 1e3))
        c = st.clearance
        if c is None:
            if len(self._hist_clearance):
                self._hist_clearance = panel.History(self._samples, 3)
        else:
            d_i, d_s = distances
            self._hist_clearance.append(now, [f(c.min_m, 0.0) * 1e3, d_s * 1e3, d_i * 1e3])

    def clearance_series(self, now: float) -> tuple[np.ndarray, ...]:
        """(t - now [s], clearance [mm], d_s [mm], d_i [mm]) as the clearance chart draws them;
        empty arrays while no environment is loaded."""
        return self._hist_clearance.read(now)

    def push(self, now: float) -> None:
        """Redraw the charts, at most CHART_PUSH_HZ times a second."""
        if now >= self._next_push:
            self._next_push = now + 1.0 / CHART_PUSH_HZ
            hists = (self._hist_measures, self._hist_pose, self._hist_joints, self._hist_clearance)
            for chart, hist in zip(self._charts, hists, strict=True):
                chart.data = hist.read(now)
