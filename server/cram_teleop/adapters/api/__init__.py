"""The HTTP/WebSocket API (FastAPI) and the operator console's static files.

`create_app(client=..., lease=..., token=..., robot=...)` builds the application from its
collaborators; routers: health, state, target, jog, control (stop/enable), config, lease,
and the `/stream` WebSocket. The API reaches the controller only through `ControllerPort`.
"""

from cram_teleop.adapters.api.factory import create_app

__all__ = ["create_app"]
