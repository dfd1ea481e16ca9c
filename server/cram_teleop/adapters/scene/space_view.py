"""The confined space in the scene: the environment's obstacles, the closest pair, a gauge.

`SpaceView` draws the environment in force (`ControllerPort.environment`) translucent under
``/environment`` (boxes, cylinders, spheres, and a start-up file's meshes as the triangles
the checker measures: `Obstacle.mesh_vertices`, `mesh_faces`), and redraws it whenever that
environment changes (a PUT or DELETE /environment, a restarted controller). The status's
`clearance` is drawn as a line between the pair's two closest points, coloured by
`clearance_rgb`, and shown in the Control tab's gauge in mm.
Only the scene thread calls `draw`; every write goes through a `HandleWriter`.
"""

from __future__ import annotations

import html
import logging
import math

import numpy as np
import viser

from cram_teleop.adapters.scene.handles import HandleWriter
from cram_teleop.core.environment import LoadedEnvironment
from cram_teleop.core.transforms import matrix_to_wxyz

log = logging.getLogger(__name__)

OBSTACLE_RGB = (150, 160, 175)
OBSTACLE_OPACITY = 0.25
FAR_RGB = (47, 158, 68)  # beyond d_i
NEAR_RGB = (240, 140, 0)  # within d_i
AT_SECURITY_RGB = (224, 49, 49)  # at or below d_s
PAIR_LINE_THICKNESS_M = 0.004


def clearance_rgb(min_m: float, d_i: float, d_s: float) -> tuple[int, int, int]:
    """The closest pair's colour: green beyond the influence distance `d_i`, orange within
    it, red at or below the security distance `d_s` [m]."""
    if min_m <= d_s:
        return AT_SECURITY_RGB
    if min_m <= d_i:
        return NEAR_RGB
    return FAR_RGB


def _hex(rgb: tuple[int, int, int]) -> str:
    return "#{:02x}{:02x}{:02x}".format(*rgb)


def clearance_html(st, d_i: float, d_s: float, skipped: tuple[str, ...] = ()) -> str:
    """The Control tab's clearance gauge: the least distance [mm] and the pair, or a line
    saying there is no environment."""
    env = getattr(st, "environment", None)
    c = getattr(st, "clearance", None)
    if c is None or c.min_m is None or not math.isfinite(c.min_m):
        text = "no environment loaded" if env is None else "clearance: —"
        return f'<div style="font-family:sans-serif;font-size:12px">{html.escape(text)}</div>'
    rgb = clearance_rgb(c.min_m, d_i, d_s)
    pair = " – ".join(c.pair or ())
    frac = max(0.0, min(1.0, c.min_m / d_i)) if d_i > 0 else 1.0
    parts = [
        '<div style="font-family:sans-serif;font-size:12px" data-testid="clearance">',
        f"<div>clearance <b>{c.min_m * 1e3:.1f} mm</b> · {html.escape(pair)}"
        f" <span style='color:#868e96'>(d_i {d_i * 1e3:.0f} mm, d_s {d_s * 1e3:.0f} mm"
        f"{', ' + html.escape(env) if env else ''})</span></div>",
        '<div style="background:#e9ecef;height:6px;border-radius:3px">'
        f'<div style="background:{_hex(rgb)};width:{frac * 100:.0f}%;height:6px;'
        'border-radius:3px"></div></div>',
    ]
    if skipped:
        parts.append(f"<div>not drawn (meshes): {html.escape(', '.join(skipped))}</div>")
    parts.append("</div>")
    return "".join(parts)


class SpaceView:
    """The environment's handles, the closest pair's line and the clearance gauge.

    Args:
        writer: the scene thread's handle writer.
    """

    def __init__(self, writer: HandleWriter) -> None:
        self._writer = writer
        self._scene: viser.SceneApi | None = None
        self._drawn: LoadedEnvironment | None = None
        self.obstacles: dict[str, object] = {}
        """The obstacles' handles by obstacle name (for tests)."""
        self.skipped: tuple[str, ...] = ()
        self.pair_line = None
        self.gauge = None

    def build(self, scene: viser.SceneApi) -> None:
        """Add the closest pair's line (hidden until a status has a clearance)."""
        self._scene = scene
        self.pair_line = scene.add_line_segments(
            "/clearance/pair",
            points=np.zeros((1, 2, 3), dtype=np.float32),
            colors=np.array([[FAR_RGB, FAR_RGB]], dtype=np.uint8),
            thickness=PAIR_LINE_THICKNESS_M,
            visible=False,
        )

    def add_gauge(self, gui: viser.GuiApi) -> None:
        """Add the clearance gauge's HTML (in the tab that is current)."""
        self.gauge = gui.add_html("")

    def _redraw(self, loaded: LoadedEnvironment | None) -> None:
        scene = self._scene
        for handle in self.obstacles.values():
            handle.remove()
        self.obstacles = {}
        skipped = []
        if loaded is not None:
            for ob in loaded.environment.obstacles:
                T = ob.T_base_obstacle
                pose = {"position": tuple(T[:3, 3]), "wxyz": _wxyz(T)}
                name = f"/environment/{ob.name}"
                common = {"color": OBSTACLE_RGB, "opacity": OBSTACLE_OPACITY, **pose}
                if ob.kind == "box":
                    h = scene.add_box(name, dimensions=tuple(ob.size), **common)
                elif ob.kind == "cylinder":
                    h = scene.add_cylinder(name, radius=ob.size[0], height=ob.size[1], **common)
                elif ob.kind == "sphere":
                    h = scene.add_icosphere(name, radius=ob.size[0], subdivisions=3, **common)
                elif ob.mesh_vertices is not None and len(ob.mesh_faces):
                    h = scene.add_mesh_simple(
                        name,
                        vertices=np.asarray(ob.mesh_vertices, dtype=np.float32),
                        faces=np.asarray(ob.mesh_faces, dtype=np.uint32),
                        side="double",  # a triangle soup need not be closed or wound outward
                        **common,
                    )
                else:  # a mesh without triangles
                    skipped.append(ob.name)
                    continue
                self.obstacles[ob.name] = h
        if skipped:
            log.info("environment meshes not drawn: %s", ", ".join(skipped))
        self.skipped = tuple(skipped)
        self._drawn = loaded

    def draw(self, st, loaded: LoadedEnvironment | None, d_i: float, d_s: float) -> None:
        """Draw one status: the environment (again if it changed), the pair, the gauge.

        Args:
            st: the status (its view).
            loaded: the environment in force (None: none).
            d_i: the influence distance [m]; d_s: the security distance [m].
        """
        if loaded is not self._drawn:
            self._redraw(loaded)
        put = self._writer.set
        c = getattr(st, "clearance", None)
        shown = c is not None and c.points is not None and c.min_m is not None
        if shown:
            points = np.asarray(c.points, dtype=np.float32).reshape(1, 2, 3)
            rgb = clearance_rgb(float(c.min_m), d_i, d_s)
            put(self.pair_line, "points", points)
            put(self.pair_line, "colors", np.array([[rgb, rgb]], dtype=np.uint8))
        put(self.pair_line, "visible", shown)
        put(self.gauge, "content", clearance_html(st, d_i, d_s, self.skipped))


def _wxyz(T: np.ndarray) -> tuple[float, ...]:
    return tuple(float(v) for v in matrix_to_wxyz(T[:3, :3]))
