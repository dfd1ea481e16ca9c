"""What the HTTP layers under the API cost: uvicorn's two protocols, with and without FastAPI,
and the real API with and without its fast path.

Serves, in a subprocess each,

* `bare`: a fixed 1.5 kB JSON body on `GET /api/v1/state` from a three-line ASGI app
  (nothing but the protocol and the event loop),
* `fastapi`: the same body from a FastAPI app with that one route returning
  `Response(content=bytes)`,
* `api-routes`, `api-middleware`, `api-fast`: the real `create_app` over a controller port
  holding one fixed status (a real controller's, the one the API tests use) that records
  nothing: `GET /api/v1/state` and `PUT /api/v1/target` (the status never changes, so its
  serialised part is built once; the real server's is rebuilt per status, ~100 a second:
  `bench_api.py` measures that). `api-routes` is `fast_path=False` (FastAPI's routes answer
  all), `api-fast` the default (GET /state answered by the protocol, `EarlyState`; PUT
  /target by `FastPathMiddleware`), `api-middleware` the default without the protocol's
  answer (GET /state by the middleware, as before it),

under `uvicorn_config` (the limits of `http_server.py`) with `--http` h11 or httptools, and
sends the same load as `bench_api.py` (its `run_load`, or with `--client wrk` its
`run_wrk` for `--seconds` per row: `wrk` must be installed, Debian `apt-get install wrk`),
printing the server process's CPU time per request. The difference between rows is what a
layer costs::

    .venv/bin/python bench/bench_api_layers.py --requests 3000 --rounds 2
    .venv/bin/python bench/bench_api_layers.py --client wrk --seconds 5 --rounds 2
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

BODY = b'{"x":' + b"1" * 1500 + b"}"
START_TIMEOUT_S = 300.0
VARIANTS = (
    "bare/h11",
    "bare/httptools",
    "fastapi/h11",
    "fastapi/httptools",
    "api-routes/httptools",
    "api-middleware/httptools",
    "api-fast/httptools",
)
TOKEN = "bench-api-layers-token"
Q0 = (0.65, 0.3, -0.3, 0.3, -0.3, 0.3, -0.3, 0.3, -0.3, 0.3, -0.3, 0.3)


async def bare(scope, receive, send) -> None:
    """The fixed body, for any HTTP request."""
    if scope["type"] != "http":
        return
    await send(
        {
            "type": "http.response.start",
            "status": 200,
            "headers": [
                (b"content-type", b"application/json"),
                (b"content-length", str(len(BODY)).encode()),
            ],
        }
    )
    await send({"type": "http.response.body", "body": BODY})


class StaticPort:
    """The part of `ControllerPort` the two routes use: one enabled controller's status (its
    first after the drive settled), targets accepted and dropped."""

    def __init__(self) -> None:
        import numpy as np

        from cram_teleop.control.config import ControllerConfig
        from cram_teleop.control.controller import Controller, MeasuredState, TickInputs
        from cram_teleop.core.jsonsafe import json_safe
        from cram_teleop.core.robot import load_robot

        self.robot = load_robot()
        config = ControllerConfig.from_robot(self.robot)
        q0 = np.array(Q0)
        controller = Controller(self.robot, config, q0)
        t, seq, status = 0.0, 0, None
        while status is None or not status.enabled:  # the drive settles, then it enables
            t, seq = t + config.dt, seq + 1
            measured = MeasuredState(q0, seq, t)
            _, status = controller.tick(t, TickInputs(measured=measured, drive_alive=True))
        self.status = json_safe(status.to_json())
        self.status["loop"] = {
            "rate_hz": 500.0,
            "rate_setpoint_hz": 500.0,
            "period_error_p99_s": 1e-5,
            "overruns": 0,
        }
        self.listeners = []

    def add_status_listener(self, fn) -> None:
        self.listeners.append(fn)

    def send_target(self, pose: dict, source: str) -> None:
        pass


def api_app(fast_path: bool):
    """The real API over a `StaticPort`."""
    from cram_teleop.adapters.api import create_app
    from cram_teleop.control.lease import ControlLease

    port = StaticPort()
    app = create_app(
        client=port,
        lease=ControlLease(idle_timeout_s=3.0),
        token=TOKEN,
        robot=port.robot,
        fast_path=fast_path,
    )
    for fn in port.listeners:
        fn(port.status)
    return app


def serve(variant: str, port: int) -> None:
    """Run the variant's server until terminated."""
    import uvicorn
    from fastapi import FastAPI, Response

    from cram_teleop.adapters.api.http_server import uvicorn_config

    kind, http = variant.split("/")
    app = bare
    if kind == "fastapi":
        app = FastAPI()

        @app.get("/api/v1/state")
        async def state() -> Response:
            return Response(content=BODY, media_type="application/json")

    elif kind.startswith("api-"):
        app = api_app(fast_path=kind != "api-routes")
        if kind == "api-middleware":
            del app.state.early_state  # the protocol then leaves GET /state to the app
    uvicorn.Server(uvicorn_config(app, "127.0.0.1", port, http=http)).run()


POSE = {"position": [0.5, 0.5, 1.0], "wxyz": [1.0, 0.0, 0.0, 0.0]}


def cases(variant: str) -> list[tuple[str, object, int]]:
    """(name, request, expected status) of each load a variant is measured under."""
    rows = [("GET /state", lambda h: h.get("/state"), 200)]
    if variant.startswith("api-"):
        rows.append(("PUT /target", lambda h: h.put("/target", json=POSE), 202))
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--requests", type=int, default=3000, help="per variant and round")
    parser.add_argument("--concurrency", type=int, default=4, help="client threads (4)")
    parser.add_argument("--rounds", type=int, default=2, help="each variant this often (2)")
    parser.add_argument("--client", choices=("httpx", "stdlib", "wrk"), default="stdlib")
    parser.add_argument("--seconds", type=float, default=5.0, help="per row with wrk (5)")
    parser.add_argument("--serve", help=argparse.SUPPRESS)  # the subprocess: VARIANT:PORT
    args = parser.parse_args(argv)
    if args.serve:
        variant, port = args.serve.rsplit(":", 1)
        serve(variant, int(port))
        return 0

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_api import process_cpu_s, run_load, run_wrk
    from cram_teleop.testing import free_port

    per_row = f"{args.seconds:g} s" if args.client == "wrk" else f"{args.requests} requests"
    print(
        f"{per_row} per row, {args.concurrency} keep-alive {args.client} "
        f"clients; {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}"
    )
    print(f"{'round':<6} {'variant':<24} {'request':<12} {'req/s':>7} {'server CPU [ms]':>15}")
    for r in range(1, args.rounds + 1):
        for variant in VARIANTS:
            port = free_port()
            proc = subprocess.Popen(
                [sys.executable, __file__, "--serve", f"{variant}:{port}"], env=os.environ.copy()
            )
            try:
                # importing the package may compile its numba kernels first (20-60 s each)
                deadline = time.monotonic() + START_TIMEOUT_S
                while True:
                    try:
                        socket.create_connection(("127.0.0.1", port), 0.2).close()
                        break
                    except OSError:
                        if time.monotonic() > deadline or proc.poll() is not None:
                            raise SystemExit(f"{variant}: the server did not start") from None
                        time.sleep(0.1)
                base = f"http://127.0.0.1:{port}/api/v1"
                cpu_s = lambda pid=proc.pid: process_cpu_s(pid)  # noqa: E731
                for name, request, status in cases(variant):
                    if args.client == "wrk":
                        get = name.startswith("GET")
                        rps, _, cpu, _, n, _ = run_wrk(
                            base + name.split()[1],
                            TOKEN,
                            args.seconds,
                            args.concurrency,
                            cpu_s,
                            "GET" if get else "PUT",
                            None if get else POSE,
                        )
                    else:
                        rps, lat, cpu, _ = run_load(
                            request,
                            base,
                            TOKEN,
                            args.requests,
                            args.concurrency,
                            status,
                            cpu_s,
                            args.client,
                        )
                        n = len(lat)
                    print(
                        f"{r:<6} {variant:<24} {name:<12} {rps:>7.0f} {1e3 * cpu / n:>15.3f}",
                        flush=True,
                    )
            finally:
                proc.terminate()
                proc.wait(10)
    print(f"# load average at the end {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
