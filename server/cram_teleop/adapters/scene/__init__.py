"""The browser 3D scene and operator panel (viser): see `server.SceneServer`."""

from cram_teleop.adapters.scene.server import (
    HOME_Q,
    PRESETS,
    STRAIGHT_Q,
    SceneError,
    ScenePortBusy,
    SceneServer,
    source_of,
)

__all__ = [
    "HOME_Q",
    "PRESETS",
    "STRAIGHT_Q",
    "SceneError",
    "ScenePortBusy",
    "SceneServer",
    "source_of",
]
