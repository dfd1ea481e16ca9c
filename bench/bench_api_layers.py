"""What the HTTP layers under the API cost: uvicorn's two protocols, with and without FastAPI.

Serves, in a subprocess each, a fixed 1.5 kB JSON body on `GET /api/v1/state` from

* `bare`: a three-line ASGI app (nothing but the protocol and the event loop), or
* `fastapi`: a FastAPI app with that one route returning `Response(content=bytes)`,

under `uvicorn_config` (the limits of `http_server.py`) with `--http` h11 or httptools, and
sends the same load as `bench_api.py` (its `run_load`), printing the server process's CPU
time per request. The difference between rows is what a layer costs; the real API adds its
own work on top (`bench_api.py`)::

    .venv/bin/python bench/bench_api_layers.py --requests 3000 --rounds 2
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
VARIANTS = ("bare/h11", "bare/httptools", "fastapi/h11", "fastapi/httptools")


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

    uvicorn.Server(uvicorn_config(app, "127.0.0.1", port, http=http)).run()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--requests", type=int, default=3000, help="per variant and round")
    parser.add_argument("--concurrency", type=int, default=4, help="client threads (4)")
    parser.add_argument("--rounds", type=int, default=2, help="each variant this often (2)")
    parser.add_argument("--client", choices=("httpx", "stdlib"), default="stdlib")
    parser.add_argument("--serve", help=argparse.SUPPRESS)  # the subprocess: VARIANT:PORT
    args = parser.parse_args(argv)
    if args.serve:
        variant, port = args.serve.rsplit(":", 1)
        serve(variant, int(port))
        return 0

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_api import process_cpu_s, run_load
    from cram_teleop.testing import free_port

    print(
        f"{args.requests} GET per row, {args.concurrency} keep-alive {args.client} clients; "
        f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}"
    )
    print(f"{'round':<6} {'variant':<18} {'req/s':>7} {'server CPU [ms]':>15}")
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
                rps, lat, cpu, _ = run_load(
                    lambda h: h.get("/state"),
                    f"http://127.0.0.1:{port}/api/v1",
                    "unused",
                    args.requests,
                    args.concurrency,
                    200,
                    lambda pid=proc.pid: process_cpu_s(pid),
                    args.client,
                )
            finally:
                proc.terminate()
                proc.wait(10)
            print(f"{r:<6} {variant:<18} {rps:>7.0f} {1e3 * cpu / len(lat):>15.3f}", flush=True)
    print(f"# load average at the end {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
