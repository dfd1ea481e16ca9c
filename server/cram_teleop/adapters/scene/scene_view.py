"""What the scene thread draws from a status: the robot twice, the ellipsoids, the gauges.

`SceneView` owns the 3D scene's handles (lights, grid, frames, the commanded robot and the
measured ghost as `robot_view.RobotLayer`s, the velocity and task ellipsoids) and the
Control and Joints tabs' HTML (from `panel`). Only the scene thread calls `draw`; every
write goes through a `HandleWriter`, so an unchanged value is not resent.
"""

from __future__ import annotations

import math

import numpy as np
import viser

from cram_teleop.adapters.scene import panel
from cram_teleop.adapters.scene.handles import HandleWriter
from cram_teleop.adapters.scene.robot_view import RobotLayer, Visual
from cram_teleop.control.status_view import StatusView
from cram_teleop.core import measures
from cram_teleop.core.ellipsoid import task_ellipsoid, velocity_ellipsoid
from cram_teleop.core.robot import Robot
from cram_teleop.core.transforms import matrix_to_wxyz

ELLIPSOID_DISPLAY_S = 0.3
"""Drawn radius [m] = radius [m/rad] x this: the EE speed for a joint speed norm of 0.3 rad/s
(at the default camera distance, about 2.6 m, the ellipsoid then spans a visible part of the
view at a well-conditioned pose)."""
ELLIPSOID_MIN_RADIUS_M = 1e-3  # a singular (flat) ellipsoid is drawn this thin
SHORT_AXIS_MIN_HALF_LENGTH_M = 0.12
DRAW_DEADBAND = 1e-4
"""A drawn ellipsoid's scale [m], height [m] or orientation (quaternion components) is sent
again only when it moved by more than this since it was last sent."""
GHOST_RGB = (120, 170, 255)
GHOST_LOST_RGB = (255, 90, 90)
GHOST_OPACITY = 0.3
VELOCITY_ELLIPSOID_RGB = (20, 170, 160)
TASK_ELLIPSOID_RGB = (150, 80, 220)


def unbounded_scales(robot: Robot) -> tuple[float, float]:
    """95th percentiles of HMMI [m/rad] and μ [(m/rad)³] over random configurations: the
    full scale of their bars."""
    rng = np.random.default_rng(0)
    hm, mu = [], []
    for q in robot.random_q(rng, 200):
        _, J = robot.kinematics(q)
        block = measures.jacobian_block(J, robot.is_revolute)
        m = measures.all_measures(block)
        hm.append(m.hmmi)
        mu.append(m.yoshikawa)
    return max(float(np.percentile(hm, 95)), 1e-6), max(float(np.percentile(mu, 95)), 1e-9)


class SceneView:
    """The 3D scene and the status panels of one robot.

    Args:
        robot: the scene thread's robot model (kinematics of the commanded configuration).
        writer: the scene thread's handle writer.
    """

    def __init__(self, robot: Robot, writer: HandleWriter) -> None:
        self._robot = robot
        self._writer = writer
        self._scales = unbounded_scales(robot)
        self._rejected_seen: int | None = None
        self._rejected_until = -math.inf

    # --- construction -------------------------------------------------------------------------

    def build(self, server: viser.ViserServer, visuals: dict[str, list[Visual]]) -> None:
        """Add the lights, the grid, the frames, both robot layers and the ellipsoids."""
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
        self.ee_frame = scene.add_frame("/ee", axes_length=0.1, axes_radius=0.005)
        self.command_layer = RobotLayer(scene, self._robot, visuals, "/robot/command")
        self.ghost_layer = RobotLayer(
            scene,
            self._robot,
            visuals,
            "/robot/measured",
            opacity=GHOST_OPACITY,
            tint=GHOST_RGB,
        )
        self.ghost_layer.set_visible(False)
        self.ell_frame = scene.add_frame("/ellipsoid", show_axes=False)
        self.ell_velocity = scene.add_icosphere(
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
        self.ell_short = scene.add_cylinder(
            "/ellipsoid/short_axis",
            radius=0.006,
            height=2 * SHORT_AXIS_MIN_HALF_LENGTH_M,
            color=(240, 140, 0),
            wxyz=(math.sqrt(0.5), 0.0, math.sqrt(0.5), 0.0),  # local z -> x
            cast_shadow=False,
            visible=False,
        )
        self.task_frame = scene.add_frame("/task_ellipsoid", show_axes=False, visible=False)
        self.task_ell = scene.add_icosphere(
            "/task_ellipsoid/W",
            radius=1.0,
            color=TASK_ELLIPSOID_RGB,
            wireframe=True,
            subdivisions=2,
            cast_shadow=False,
            receive_shadow=False,
            scale=(0.05, 0.05, 0.05),
        )

    def add_gauges(self, gui: viser.GuiApi) -> None:
        """Add the gauges' HTML (in the tab that is current)."""
        self.gauges = gui.add_html("<i>waiting for the controller…</i>")

    def add_joint_limits(self, gui: viser.GuiApi) -> None:
        """Add the joint-limit bars' HTML (in the tab that is current)."""
        self.limits_html = gui.add_html("")

    # --- the scene thread ---------------------------------------------------------------------

    def draw(
        self,
        st: StatusView,
        measures_seen,
        cfg: dict,
        now: float,
        *,
        show_ghost: bool,
        show_task: bool,
    ) -> None:
        """Draw one status.

        Args:
            st: the status (its view).
            measures_seen: the newest non-None `measures` of a status (its view).
            cfg: the IK settings in force (`ConfigSync.ik_config()`).
            now: the scene clock [s].
            show_ghost: draw the measured configuration (when the status has one).
            show_task: draw the task ellipsoid of W.
        """
        if st.q_command is None:
            return  # a controller of another version: nothing to draw
        q = np.asarray(st.q_command, dtype=float)
        self.command_layer.set_q(q)
        qm = st.q_measured
        ghost = qm is not None and show_ghost
        self.ghost_layer.set_visible(ghost)
        if ghost:
            self.ghost_layer.set_tint(GHOST_RGB if st.drive_connected else GHOST_LOST_RGB)
            self.ghost_layer.set_q(np.asarray(qm, dtype=float))
        T, J = self._robot.kinematics(q)
        self._writer.set(self.ee_frame, "position", tuple(T[:3, 3]))
        self._writer.set(self.ee_frame, "wxyz", tuple(matrix_to_wxyz(T[:3, :3])))
        self._draw_ellipsoids(T, J, cfg, show_task)
        scales = panel.GaugeScales(
            hmmi=self._scales[0],
            yoshikawa=self._scales[1],
            lambda_max=cfg["lambda_max"],
            threshold=cfg["threshold"],
            damping=cfg["damping"],
        )
        rejected = st.rejected
        if rejected != self._rejected_seen:
            if self._rejected_seen is not None:
                self._rejected_until = now + panel.FEEDBACK_SHOW_S
            self._rejected_seen = rejected
        recent = now <= self._rejected_until  # an old rejection is not news: it clears
        self._writer.set(
            self.gauges,
            "content",
            panel.gauges_html(st, measures_seen, scales, show_rejection=recent),
        )
        lim = self._robot.limits
        self._writer.set(
            self.limits_html,
            "content",
            panel.joint_limits_html(q, lim.q_min, lim.q_max, self._robot.is_revolute),
        )

    def _draw_ellipsoids(self, T: np.ndarray, J: np.ndarray, cfg: dict, show_task: bool) -> None:
        put = self._writer.set
        block = measures.jacobian_block(J, self._robot.is_revolute)
        e = velocity_ellipsoid(block)
        p = tuple(T[:3, 3])
        put(self.ell_frame, "position", p)
        put(self.ell_frame, "wxyz", tuple(matrix_to_wxyz(e.axes)), eps=DRAW_DEADBAND)
        radii = np.maximum(e.radii * ELLIPSOID_DISPLAY_S, ELLIPSOID_MIN_RADIUS_M)
        put(self.ell_velocity, "scale", tuple(float(r) for r in radii), eps=DRAW_DEADBAND)
        h0 = cfg["threshold"]
        dH = float(measures.harmonic_isotropy(block))
        near = dH <= panel.NEAR_THRESHOLD_FACTOR * h0
        put(self.ell_short, "visible", near)
        if near:
            put(self.ell_short, "color", (224, 49, 49) if dH <= h0 else (240, 140, 0))
            half = max(float(radii[0]), SHORT_AXIS_MIN_HALF_LENGTH_M)
            put(self.ell_short, "height", 2.0 * half, eps=DRAW_DEADBAND)
        put(self.task_frame, "visible", show_task)
        if show_task:
            try:
                t = task_ellipsoid(cfg["W"], trace=float(np.trace(block @ block.T)))
            except ValueError:
                return
            put(self.task_frame, "position", p)
            put(self.task_frame, "wxyz", tuple(matrix_to_wxyz(t.axes)), eps=DRAW_DEADBAND)
            r = np.maximum(t.radii * ELLIPSOID_DISPLAY_S, ELLIPSOID_MIN_RADIUS_M)
            put(self.task_ell, "scale", tuple(float(x) for x in r), eps=DRAW_DEADBAND)
