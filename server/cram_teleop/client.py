"""Python client of the CRAM Teleop API (httpx for HTTP, `websockets` for the stream).

Example::

    from cram_teleop.client import Client

    with Client("http://127.0.0.1:8000", token="...") as cram:
        print(cram.state()["code"])
        if cram.status().code is StatusCode.ESTOP:  # typed: a `StatusView`
            cram.enable()
        result = cram.move_to({"position": [0.6, 0.6, 1.0], "wxyz": [1, 0, 0, 0]}, timeout=5)
        print(result["reached"], result["error_position"])
        for state in cram.stream(rate=50):
            print(state["measures"]["whim"])
            break

Units are SI (metres, radians, seconds); poses are in the base frame {1} with quaternions
in `wxyz` order. Every failure is a subclass of `cram_teleop.errors.CramError`.

The states are the API's JSON dicts (`state`, `stream`, ...), or typed (`status`,
`StateStream.next_status`): a `StatusView`, the frozen view of the controller's status
that `cram_teleop.control.status_view` derives from `cram_teleop.control.status.Status`
(one attribute per field, ``code`` a `StatusCode`, ``view.ee.position``, ``view.loop``).
The status's enums (`StatusCode`, `Activity`, `Condition`, `Mode`) and `StatusView` are
importable from here; they are loaded on first use, so that importing the client stays
light (the status module brings the robot's kinematics with it). The configuration is a dict
(`config`) or typed (`config_view`): a `ConfigView`, one field per row of the one table of
tunables (`cram_teleop.control.config_view`).
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from typing import TYPE_CHECKING, Any
from urllib.parse import urlencode, urlsplit, urlunsplit

import httpx

from cram_teleop.errors import CramError

if TYPE_CHECKING:  # at run time loaded on first use (module `__getattr__`)
    from cram_teleop.control.status import Activity, Condition, Mode, StatusCode
    from cram_teleop.control.status_view import StatusView

API_PREFIX = "/api/v1"
DEFAULT_TIMEOUT_S = 10.0
CLOSE_TIMEOUT_S = 2.0

_STATUS_NAMES = {
    "Activity": "cram_teleop.control.status",
    "Condition": "cram_teleop.control.status",
    "Mode": "cram_teleop.control.status",
    "StatusCode": "cram_teleop.control.status",
    "StatusView": "cram_teleop.control.status_view",
}
"""The typed status names this module re-exports, and where each is defined."""


def __getattr__(name: str) -> Any:
    if name in _STATUS_NAMES:
        import importlib

        return getattr(importlib.import_module(_STATUS_NAMES[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _status_view(state: Mapping) -> StatusView:
    """The typed `StatusView` of a state dict (`control.status_view.status_view`)."""
    from cram_teleop.control.status_view import status_view

    return status_view(state)


__all__ = [
    "Activity",
    "ApiError",
    "AuthError",
    "Client",
    "Condition",
    "ConnectionFailed",
    "LeaseConflict",
    "Mode",
    "NotEnabled",
    "ServerUnavailable",
    "StateStream",
    "StatusCode",
    "StatusView",
    "StreamError",
    "ValidationFailed",
]


# --- errors -------------------------------------------------------------------------------


class ConnectionFailed(CramError):
    """The server could not be reached (refused, timed out, DNS...)."""


class ApiError(CramError):
    """The server answered with an error status.

    Attributes:
        status_code: the HTTP status.
        message: the server's explanation.
        body: the decoded JSON body (or None).
    """

    def __init__(self, status_code: int, message: str, body: Any = None):
        super().__init__(f"HTTP {status_code}: {message}")
        self.status_code = status_code
        self.message = message
        self.body = body


class AuthError(ApiError):
    """401: the token is missing or wrong."""


class LeaseConflict(ApiError):
    """409: another client holds the control lease; `holder` names it."""

    def __init__(self, status_code: int, message: str, body: Any = None):
        super().__init__(status_code, message, body)
        self.holder: str | None = body.get("holder") if isinstance(body, dict) else None


class NotEnabled(ApiError):
    """409: the controller is stopped or lost the drive (call `enable()`), or refused."""


class ValidationFailed(ApiError):
    """422: the request was invalid; `issues` lists {loc, msg, type} per problem."""

    def __init__(self, status_code: int, message: str, body: Any = None):
        super().__init__(status_code, message, body)
        detail = body.get("detail") if isinstance(body, dict) else None
        self.issues: list[dict] = detail if isinstance(detail, list) else []


class ServerUnavailable(ApiError):
    """503/504: the controller behind the API is not reachable or did not confirm."""


class StreamError(CramError):
    """The WebSocket stream could not be opened or broke."""


def _error_for(response: httpx.Response) -> ApiError:
    try:
        body = response.json()
    except ValueError:
        body = None
    message = response.text or response.reason_phrase
    if isinstance(body, dict):
        message = str(body.get("message") or body.get("detail") or message)
    code = response.status_code
    if code == 401:
        return AuthError(code, message, body)
    if code == 409:
        if isinstance(body, dict) and body.get("holder") is not None:
            return LeaseConflict(code, message, body)
        return NotEnabled(code, message, body)
    if code == 422:
        return ValidationFailed(code, message, body)
    if code in (503, 504):
        return ServerUnavailable(code, message, body)
    return ApiError(code, message, body)


def _pose(pose: Any) -> dict:
    """A `{"position", "wxyz"}` dict from a mapping or a (position, wxyz) pair."""
    if isinstance(pose, Mapping):
        return {"position": list(pose["position"]), "wxyz": list(pose["wxyz"])}
    position, wxyz = pose
    return {"position": list(position), "wxyz": list(wxyz)}


def _floats(values: Sequence[float]) -> list[float]:
    return [float(v) for v in values]


# --- the client ---------------------------------------------------------------------------


class Client:
    """A CRAM Teleop server.

    Args:
        url: the server, e.g. `http://127.0.0.1:8000` (a trailing `/api/v1` is fine).
        token: the bearer token `cram-teleop serve` printed.
        client_id: who you are for the control lease (the `X-Client-Id` header).
        timeout: HTTP timeout [s] (a waiting `move_to` adds its own wait to it).
        transport: an httpx transport (tests: `httpx.ASGITransport`, `httpx.MockTransport`).
    """

    def __init__(
        self,
        url: str,
        token: str,
        *,
        client_id: str = "api",
        timeout: float = DEFAULT_TIMEOUT_S,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        parts = urlsplit(url.rstrip("/"))
        if parts.scheme not in ("http", "https") or not parts.netloc:
            raise CramError(f"Client: expected an http(s):// URL, got {url!r}")
        path = parts.path
        if path.endswith(API_PREFIX):
            path = path[: -len(API_PREFIX)]
        self.url = urlunsplit((parts.scheme, parts.netloc, path, "", ""))
        self.token = token
        self.client_id = client_id
        self.timeout = timeout
        self._http = httpx.Client(
            base_url=self.url + API_PREFIX,
            headers={"Authorization": f"Bearer {token}", "X-Client-Id": client_id},
            timeout=timeout,
            transport=transport,
        )

    # --- plumbing -------------------------------------------------------------------------

    def _request(self, method: str, path: str, **kwargs: Any) -> Any:
        try:
            response = self._http.request(method, path, **kwargs)
        except httpx.TransportError as exc:
            raise ConnectionFailed(f"{method} {self.url}{API_PREFIX}{path}: {exc}") from exc
        if response.status_code >= 400:
            raise _error_for(response)
        return response.json()

    def close(self) -> None:
        """Close the HTTP connection pool."""
        self._http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- reading --------------------------------------------------------------------------

    def health(self) -> dict:
        """`{"status": "ok", "controller": bool, "drive_connected": bool, ...}` (no token)."""
        return self._request("GET", "/health")

    def info(self) -> dict:
        """Joint count and names, the viser scene URL, the API version."""
        return self._request("GET", "/info")

    def state(self) -> dict:
        """The controller's newest state (see GET /api/v1/state)."""
        return self._request("GET", "/state")

    def status(self) -> StatusView:
        """The controller's newest state, typed: a `StatusView` (``code`` a `StatusCode`,
        ``ee.position`` [m], ``loop.rate_hz`` [Hz], ...); the API's own keys (``age_s``,
        ``fresh``, ``lease_holder``) are in `state`."""
        return _status_view(self.state())

    def config(self) -> dict:
        """The controller configuration (flat keys)."""
        return self._request("GET", "/config")

    def config_view(self) -> Any:
        """The controller configuration, typed: a `ConfigView` (one field per tunable, in its
        SI unit; choices as their enums; other keys, such as the version, in ``extra``)."""
        from cram_teleop.control.config_view import config_view

        return config_view(self.config())

    # --- moving ---------------------------------------------------------------------------

    def move_to(self, pose: Any, *, wait: bool = True, timeout: float = 10.0) -> dict:
        """Track a pose target.

        Args:
            pose: `{"position": [x, y, z] [m], "wxyz": [w, x, y, z]}` or a (position, wxyz)
                pair, in the base frame {1}.
            wait: return only once converged on it, or at `timeout`.
            timeout: the longest wait [s] (at most 30).

        Returns:
            `{"reached": bool | None, "reason", "code", "error_position" [m],
            "error_rotation" [rad], "elapsed_s", "target"}`. An unreachable target is not an
            error: `reached` is False, with `"reason": "unreachable"` once the controller
            has given it up, or `"timeout"`.
        """
        params = {"wait": "true" if wait else "false", "timeout": repr(float(timeout))}
        return self._request(
            "PUT",
            "/target",
            json=_pose(pose),
            params=params,
            timeout=self.timeout + (timeout if wait else 0.0),
        )

    def jog(
        self,
        linear: Sequence[float] = (0.0, 0.0, 0.0),
        angular: Sequence[float] = (0.0, 0.0, 0.0),
        *,
        frame: str = "base",
        duration: float = 0.1,
    ) -> dict:
        """Jog the end effector at `linear` [m/s] and `angular` [rad/s] for `duration` [s]
        (<= 1 s; call again to keep moving), axes of `frame` ("base" or "tool")."""
        body = {
            "linear": _floats(linear),
            "angular": _floats(angular),
            "frame": frame,
            "duration": float(duration),
        }
        return self._request("POST", "/jog/twist", json=body)

    def jog_joints(
        self, velocity: Sequence[float] | Mapping[int, float], *, duration: float = 0.1
    ) -> dict:
        """Jog joints: one velocity per joint [m/s or rad/s], or {index: velocity}."""
        if isinstance(velocity, Mapping):
            v: Any = {str(int(k)): float(x) for k, x in velocity.items()}
        else:
            v = _floats(velocity)
        return self._request(
            "POST", "/jog/joints", json={"velocity": v, "duration": float(duration)}
        )

    def stop(self) -> dict:
        """Latch the stop (never needs the lease)."""
        return self._request("POST", "/stop")

    def enable(self) -> dict:
        """Clear a latched stop or drive loss; starts no motion."""
        return self._request("POST", "/enable")

    def configure(self, **patch: Any) -> dict:
        """Patch the configuration (e.g. `lambda_max=0.03, damping="whim"`); the new one."""
        return self._request("PATCH", "/config", json=patch)

    # --- the environment ------------------------------------------------------------------

    def environment(self) -> dict:
        """The environment in force: `{"name", "source", "obstacles", "inspection_points"}`."""
        return self._request("GET", "/environment")

    def set_environment(self, urdf: str) -> dict:
        """Replace the environment by this URDF text (primitives only; the arm stopped, the
        lease free or held); the new one, once the controller reports it."""
        headers = {"Content-Type": "application/xml"}
        return self._request("PUT", "/environment", content=urdf.encode(), headers=headers)

    def remove_environment(self) -> dict:
        """Remove the environment (the arm stopped); `{"name": None, ...}`."""
        return self._request("DELETE", "/environment")

    # --- the lease ------------------------------------------------------------------------

    def lease(self) -> dict:
        """`{"holder": str | None, "yours": bool, "expires_in_s": float | None}`."""
        return self._request("GET", "/lease")

    def take_lease(self) -> dict:
        """Hold the control lease until `release_lease` (LeaseConflict if someone has it)."""
        return self._request("POST", "/lease")

    def release_lease(self) -> dict:
        """Release the lease if this client holds it."""
        return self._request("DELETE", "/lease")

    # --- the stream -----------------------------------------------------------------------

    def open_stream(self, rate: float = 20.0, *, open_timeout: float = 5.0) -> StateStream:
        """Open the WebSocket: iterate it for states, send jogs and heartbeats on it."""
        return StateStream(self, rate, open_timeout=open_timeout)

    def stream(self, rate: float = 20.0) -> Iterator[dict]:
        """States pushed at `rate` [Hz] (1..100), until the caller stops iterating."""
        with self.open_stream(rate) as s:
            yield from s


class StateStream:
    """An open `/stream` WebSocket (sync). Iterating yields state dicts.

    Jogs sent here are hold-to-run: keep sending them (or `heartbeat()`) at least every
    200 ms, or the server stops the motion.

    Attributes:
        hello: the server's first message (client_id, rate_hz, heartbeat_timeout_s, ...).
        errors: error messages the server sent (most recent last).
    """

    def __init__(self, client: Client, rate: float, *, open_timeout: float = 5.0) -> None:
        from websockets.exceptions import InvalidStatus, WebSocketException
        from websockets.sync.client import connect

        parts = urlsplit(client.url)
        scheme = "wss" if parts.scheme == "https" else "ws"
        query = urlencode({"rate": repr(float(rate)), "client_id": client.client_id})
        uri = urlunsplit((scheme, parts.netloc, parts.path + API_PREFIX + "/stream", query, ""))
        try:
            self._ws = connect(
                uri,
                subprotocols=["cram.v1", f"bearer.{client.token}"],  # type: ignore[list-item]
                open_timeout=open_timeout,
                close_timeout=CLOSE_TIMEOUT_S,
                max_size=2**20,
                max_queue=256,
                compression=None,
            )
        except InvalidStatus as exc:
            status = exc.response.status_code
            try:
                detail = json.loads(exc.response.body or b"{}").get("detail", "")
            except ValueError:
                detail = ""
            raise StreamError(f"stream refused: HTTP {status} {detail}".rstrip()) from exc
        except (OSError, WebSocketException, TimeoutError) as exc:
            raise StreamError(f"cannot open {uri.split('?')[0]}: {exc}") from exc
        self.errors: list[dict] = []
        self.hello = self._recv_json(open_timeout)

    def _recv_json(self, timeout: float | None) -> dict:
        from websockets.exceptions import ConnectionClosed

        try:
            return json.loads(self._ws.recv(timeout=timeout))
        except ConnectionClosed as exc:
            raise StreamError(f"the stream closed: {exc}") from exc
        except TimeoutError as exc:
            raise StreamError(f"no message within {timeout} s") from exc

    def recv(self, timeout: float | None = 5.0) -> dict:
        """The next message of any type (state, error, halted, ack)."""
        msg = self._recv_json(timeout)
        if msg.get("type") == "error":
            self.errors.append(msg)
        return msg

    def next_state(self, timeout: float | None = 5.0) -> dict:
        """The next state, skipping other messages."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            msg = self.recv(left)
            if msg.get("type") == "state" and msg.get("state") is not None:
                return msg["state"]

    def next_status(self, timeout: float | None = 5.0) -> StatusView:
        """The next state, typed: a `StatusView` (see `Client.status`)."""
        return _status_view(self.next_state(timeout))

    def latest_status(self, timeout: float | None = 5.0) -> StatusView:
        """The newest state, typed: a `StatusView` (see `latest_state`)."""
        return _status_view(self.latest_state(timeout))

    def latest_state(self, timeout: float | None = 5.0) -> dict:
        """The newest state: skips the states queued since the last read (or waits for one)."""
        newest = None
        while True:
            try:
                msg = self.recv(timeout=0)
            except StreamError:
                break
            if msg.get("type") == "state" and msg.get("state") is not None:
                newest = msg["state"]
        return newest if newest is not None else self.next_state(timeout)

    def __iter__(self) -> Iterator[dict]:
        while True:
            yield self.next_state(timeout=None)

    def send(self, message: dict) -> None:
        from websockets.exceptions import ConnectionClosed

        try:
            self._ws.send(json.dumps(message, allow_nan=False))
        except ConnectionClosed as exc:
            raise StreamError(f"the stream closed: {exc}") from exc

    def twist(
        self,
        linear: Sequence[float] = (0.0, 0.0, 0.0),
        angular: Sequence[float] = (0.0, 0.0, 0.0),
        *,
        frame: str = "base",
        duration: float = 0.1,
    ) -> None:
        """Jog at `linear` [m/s], `angular` [rad/s]; a zero twist releases at once."""
        self.send(
            {
                "type": "twist",
                "linear": _floats(linear),
                "angular": _floats(angular),
                "frame": frame,
                "duration": float(duration),
            }
        )

    def heartbeat(self) -> None:
        """Keep a held jog going (send one at least every 200 ms)."""
        self.send({"type": "heartbeat"})

    def stop(self) -> None:
        """Latch the stop over the stream."""
        self.send({"type": "stop"})

    def close(self) -> None:
        """Close the stream (a held jog stops at once)."""

        # With its receive queue full, the connection stops reading from the socket and
        # would not see the server's close frame: keep draining while closing.
        def drain() -> None:
            try:
                while True:
                    self._ws.recv(timeout=CLOSE_TIMEOUT_S)
            except Exception:
                return

        drainer = threading.Thread(target=drain, name="cram-stream-drain", daemon=True)
        drainer.start()
        self._ws.close()
        drainer.join(timeout=CLOSE_TIMEOUT_S)

    def __enter__(self) -> StateStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
