"""WebSocket `/stream`: state pushed at the client's rate, twist jogs and heartbeats back.

Handshake: `GET /api/v1/stream?rate=<Hz, 1..100>&client_id=<id>`, the token as query
parameter `token`, as subprotocol `bearer.<token>` (the server selects `cram.v1` when also
offered) or as an Authorization header; a browser's Origin must be allowed (else 403).

Server -> client (JSON text):
    {"type": "hello", "client_id", "rate_hz", "heartbeat_timeout_s", "n_joints"}
    {"type": "state", "state": {... as GET /state ...}}
    {"type": "error", "status": 409|413|422, "detail": "...", "holder"?: "..."}
    {"type": "halted", "reason": "..."}   a held jog stopped by the watchdog
    {"type": "ack", "op": "stop"}

Client -> server:
    {"type": "heartbeat"}
    {"type": "twist", "linear": [m/s]*3, "angular": [rad/s]*3, "frame": "base"|"tool",
     "duration": s (<= 0.2, default 0.1)}
    {"type": "joints", "velocity": [...] | {"<index>": v}, "duration": s (<= 0.2)}
    {"type": "stop"}

Hold-to-run: a non-zero jog is held and re-sent to the controller every 50 ms (each time with
a 0.1 s expiry) for as long as the client is heard from (any message is a heartbeat); a zero
jog from the client releases at once. The budget: a client refreshes every 50 ms; a busy
browser may deliver them late, so up to 250 ms of silence (five periods) is tolerated; the
watchdog looks every 25 ms, so a silent client's jog is released (zero jog) at most 275 ms
after its last message, within the 300 ms stop deadline. Even if this process hangs, the
last jog expires in the controller by itself within 0.1 s of its last refresh.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import re
from typing import Any

from fastapi import APIRouter, WebSocket
from fastapi.responses import JSONResponse
from pydantic import TypeAdapter, ValidationError
from starlette.websockets import WebSocketDisconnect

from cram_teleop.adapters.api.deps import DEFAULT_CLIENT_ID, ApiContext, context_of
from cram_teleop.adapters.api.errors import issues, one_line
from cram_teleop.adapters.api.jsonlimits import JsonLimitError, parse_json
from cram_teleop.adapters.api.models import (
    CLIENT_ID_PATTERN,
    ClientMessage,
    JointsMsg,
    TwistMsg,
)
from cram_teleop.adapters.api.security import (
    MAX_BODY_BYTES,
    token_matches,
    websocket_credentials,
)
from cram_teleop.control.lease import LeaseHeld

HEARTBEAT_TIMEOUT_S = 0.25
"""Silence after which a held jog is stopped [s]: five refresh periods of a client's jitter;
plus the watchdog's look period (REFRESH_PERIOD_S / 2), within the 0.3 s stop deadline."""
REFRESH_PERIOD_S = 0.05
"""A held jog is re-sent to the controller this often [s]."""
REFRESH_DURATION_S = 0.1
"""Expiry of a re-sent jog in the controller [s]."""
RELEASE_DURATION_S = 0.05
"""Expiry of the zero jog that releases a held one [s]."""
MIN_RATE_HZ = 1.0
MAX_RATE_HZ = 100.0
DEFAULT_RATE_HZ = 20.0
MAX_MESSAGE_BYTES = MAX_BODY_BYTES

_client_message = TypeAdapter(ClientMessage)
_client_id_re = re.compile(CLIENT_ID_PATTERN)

router = APIRouter(tags=["stream"])


class InvalidMessage(ValueError):
    """A client message that is not valid JSON or not a known message."""


def _no_constants(name: str) -> Any:
    raise InvalidMessage(f"non-finite number {name} is not allowed")


def parse_message(raw: str | bytes) -> TwistMsg | JointsMsg | Any:
    """Parse one client message strictly (no NaN/Infinity, unknown fields refused).

    Raises:
        InvalidMessage: the message says what is wrong and where.
    """
    try:
        obj = parse_json(raw, parse_constant=_no_constants)
    except (InvalidMessage, JsonLimitError) as exc:
        raise InvalidMessage(str(exc)) from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise InvalidMessage(f"malformed JSON: {exc}") from None
    try:
        return _client_message.validate_python(obj)
    except ValidationError as exc:
        raise InvalidMessage(one_line(issues(exc.errors()))) from None


def parse_rate(value: str | None) -> float:
    """The `rate` query parameter [Hz], 1..100 (default 20).

    Raises:
        ValueError: not a finite number in range (the message names `rate`).
    """
    if value is None:
        return DEFAULT_RATE_HZ
    try:
        rate = float(value)
    except ValueError:
        raise ValueError("rate: expected a number of Hz") from None
    if not MIN_RATE_HZ <= rate <= MAX_RATE_HZ:  # also false for NaN
        raise ValueError(f"rate: must be in [{MIN_RATE_HZ:g}, {MAX_RATE_HZ:g}] Hz")
    return rate


def parse_client_id(value: str | None) -> str:
    if value is None:
        return DEFAULT_CLIENT_ID
    if not _client_id_re.match(value):
        raise ValueError("client_id: 1 to 64 of letters, digits and _.:@-")
    return value


async def deny(websocket: WebSocket, status: int, detail: str) -> None:
    """Refuse a handshake: an HTTP `status` response where the server supports it, else
    close code 1008 (which servers answer with HTTP 403)."""
    if "websocket.http.response" in websocket.scope.get("extensions", {}):
        headers = {"WWW-Authenticate": "Bearer"} if status == 401 else None
        await websocket.send_denial_response(
            JSONResponse({"detail": detail}, status_code=status, headers=headers)
        )
    else:
        await websocket.close(code=1008, reason=detail[:120])


class StreamSession:
    """One accepted WebSocket: pushes state, forwards jogs, runs the heartbeat watchdog."""

    def __init__(self, websocket: WebSocket, ctx: ApiContext, client_id: str, rate_hz: float):
        self.ws = websocket
        self.ctx = ctx
        self.client_id = client_id
        self.period = 1.0 / rate_hz
        self.rate_hz = rate_hz
        self._send_lock = asyncio.Lock()
        self._loop = asyncio.get_running_loop()
        self.last_heard = self._loop.time()
        self.last_forward = -1.0
        self.held: TwistMsg | JointsMsg | None = None

    # --- sending --------------------------------------------------------------------------

    async def send(self, message: dict | str) -> None:
        text = message if isinstance(message, str) else json.dumps(message, allow_nan=False)
        async with self._send_lock:
            await self.ws.send_text(text)

    async def error(self, status: int, detail: str, **extra: Any) -> None:
        await self.send({"type": "error", "status": status, "detail": detail, **extra})

    # --- motion ---------------------------------------------------------------------------

    def _forward(self, msg: TwistMsg | JointsMsg, duration: float) -> None:
        if isinstance(msg, TwistMsg):
            self.ctx.client.send_twist(msg.to_json(duration), self.client_id)
        else:
            self.ctx.client.send_joint_jog(msg.to_json(duration), self.client_id)
        self.last_forward = self._loop.time()

    def _zero_of(self, msg: TwistMsg | JointsMsg) -> TwistMsg | JointsMsg:
        if isinstance(msg, TwistMsg):
            return TwistMsg(type="twist", frame=msg.frame, duration=RELEASE_DURATION_S)
        return JointsMsg(
            type="joints", velocity=[0.0] * self.ctx.n_joints, duration=RELEASE_DURATION_S
        )

    def release(self) -> None:
        """Stop a held jog now (a zero jog with a short expiry)."""
        held, self.held = self.held, None
        if held is not None:
            self._forward(self._zero_of(held), RELEASE_DURATION_S)

    async def _refuse_motion(self) -> bool:
        """Send an error and drop the held jog when the caller may not move the arm now."""
        status = self.ctx.status()
        if status is not None and status.get("controller_connected") is False:
            self.held = None  # a held jog never outlives the controller it was sent to
            await self.error(
                503, "the controller is gone: it comes back stopped and needs POST /enable"
            )
            return True
        if status is None or not status.get("enabled", False):
            self.held = None
            code = None if status is None else status.get("code")
            await self.error(
                409, f"the controller is not enabled (status {code}): POST /api/v1/enable first"
            )
            return True
        try:
            self.ctx.check_lease(self.client_id)
        except LeaseHeld as exc:
            self.held = None
            await self.error(409, str(exc), holder=exc.holder)
            return True
        return False

    async def _jog(self, msg: TwistMsg | JointsMsg) -> None:
        if isinstance(msg, JointsMsg):
            n = self.ctx.n_joints
            v = msg.velocity
            if (isinstance(v, list) and len(v) != n) or (
                isinstance(v, dict) and any(not 0 <= int(k) < n for k in v)
            ):
                await self.error(422, f"velocity: expected {n} values or indices 0..{n - 1}")
                return
        if msg.is_zero():
            self.release()
            return
        if await self._refuse_motion():
            return
        self.held = msg
        self._forward(msg, msg.duration)

    # --- tasks ----------------------------------------------------------------------------

    async def _push_state(self) -> None:
        loop = self._loop
        next_at = loop.time()
        while True:
            entry = self.ctx.status_entry()
            if entry is not None:
                try:
                    state = self.ctx.state_json(entry).decode()
                except ValidationError:
                    await self.error(503, "malformed status from the controller")
                else:
                    await self.send('{"type":"state","state":' + state + "}")
            next_at += self.period
            delay = next_at - loop.time()
            if delay < 0:
                next_at, delay = loop.time(), 0.0
            await asyncio.sleep(delay)

    async def _watchdog(self) -> None:
        loop = self._loop
        while True:
            await asyncio.sleep(REFRESH_PERIOD_S / 2)
            if self.held is None:
                continue
            now = loop.time()
            if now - self.last_heard > HEARTBEAT_TIMEOUT_S:
                self.release()
                await self.send(
                    {
                        "type": "halted",
                        "reason": f"heartbeat silent for {HEARTBEAT_TIMEOUT_S:g} s: jog stopped",
                    }
                )
            elif now - self.last_forward >= REFRESH_PERIOD_S and not await self._refuse_motion():
                held = self.held
                if held is not None:
                    self._forward(held, REFRESH_DURATION_S)

    async def _receive(self) -> None:
        while True:
            message = await self.ws.receive()
            if message["type"] == "websocket.disconnect":
                return
            raw = message.get("text")
            if raw is None:
                raw = message.get("bytes")
            if raw is None:
                continue
            size = len(raw.encode()) if isinstance(raw, str) else len(raw)
            self.last_heard = self._loop.time()
            if size > MAX_MESSAGE_BYTES:
                await self.error(413, f"message exceeds {MAX_MESSAGE_BYTES} bytes")
                continue
            try:
                msg = parse_message(raw)
            except InvalidMessage as exc:
                await self.error(422, str(exc))
                continue
            if msg.type == "stop":
                self.held = None
                self.ctx.client.stop(self.client_id)
                await self.send({"type": "ack", "op": "stop"})
            elif msg.type in ("twist", "joints"):
                await self._jog(msg)

    async def run(self) -> None:
        await self.send(
            {
                "type": "hello",
                "client_id": self.client_id,
                "rate_hz": self.rate_hz,
                "heartbeat_timeout_s": HEARTBEAT_TIMEOUT_S,
                "n_joints": self.ctx.n_joints,
            }
        )
        tasks = [asyncio.create_task(self._push_state()), asyncio.create_task(self._watchdog())]
        receiver = asyncio.create_task(self._receive())
        try:
            await asyncio.wait([receiver, *tasks], return_when=asyncio.FIRST_COMPLETED)
        finally:
            self.release()
            for task in (receiver, *tasks):
                task.cancel()
            for task in (receiver, *tasks):
                with contextlib.suppress(asyncio.CancelledError, WebSocketDisconnect, Exception):
                    await task


@router.websocket("/stream")
async def stream(websocket: WebSocket) -> None:
    """The state stream and jog channel (see the module docstring for the protocol)."""
    ctx = context_of(websocket)
    origin = websocket.headers.get("origin")
    if not ctx.origins.allows(origin, websocket.headers.get("host")):
        await deny(websocket, 403, f"Origin {origin!r} is not allowed")
        return
    token, subprotocol = websocket_credentials(
        websocket.query_params.get("token"),
        websocket.scope.get("subprotocols", ()),
        websocket.headers.get("authorization"),
    )
    if not token_matches(token, ctx.token):
        detail = "missing bearer token" if token is None else "invalid bearer token"
        await deny(websocket, 401, f"{detail}: pass ?token= or the subprotocol bearer.<token>")
        return
    try:
        rate = parse_rate(websocket.query_params.get("rate"))
        cid = parse_client_id(websocket.query_params.get("client_id"))
    except ValueError as exc:
        await deny(websocket, 422, str(exc))
        return
    await websocket.accept(subprotocol=subprotocol)
    await StreamSession(websocket, ctx, cid, rate).run()
    with contextlib.suppress(Exception):
        await websocket.close()
