"""The browser 3D scene and operator panel (viser): see `server.SceneServer`."""

from cram_teleop.adapters.scene import server as _server
from cram_teleop.adapters.scene.inputs import source_of
from cram_teleop.adapters.scene.server import SceneError, ScenePortBusy, SceneServer

__all__ = [
    "HOME_Q",
    "PRESETS",
    "STRAIGHT_Q",
    "SceneError",
    "ScenePortBusy",
    "SceneServer",
    "source_of",
]


def __getattr__(name: str):
    """`HOME_Q`, `PRESETS` and `STRAIGHT_Q` from `server` (read on first use)."""
    if name in ("HOME_Q", "PRESETS", "STRAIGHT_Q"):
        return getattr(_server, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
