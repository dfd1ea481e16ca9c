"""API throughput and latency: GET /state and PUT /target on loopback.

Starts `cram-teleop serve --headless --with-drive-sim` (or uses `--url`/`--token` of a
running one), then sends a bounded load from a few concurrent httpx clients (keep-alive,
one per thread) and prints requests per second, p50/p99 latency and the server (web)
process's CPU time per request for each endpoint (the last only for a server it started)::

    .venv/bin/python bench/bench_api.py --requests 2000 --concurrency 4 [--client stdlib] [--threads]
    .venv/bin/python bench/bench_api.py --client wrk --seconds 10 --concurrency 4

`--client wrk` sends the load with `wrk` (C, one thread, `--concurrency` keep-alive
connections, for `--seconds` per endpoint; Debian: `apt-get install wrk`) instead of
Python threads: a load generator that needs far less CPU per request than the server, so
that on a 2-core machine the requests per second are the server's (with httpx or
http.client the 4 threads' one GIL costs more per request than the server does). Its
latencies are wrk's (p50, p99; no mean), and "client" is wrk's CPU (its user + system
time from `wait4`).

Server CPU is the user + system time of the serve process (its own threads; the controller
and the drive simulator are other processes), read from /proc before and after the timed
requests. The process also works while idle (it receives ~100 statuses a second):
"net" subtracts that background rate, measured for `--idle-s` before the load, times the
load's wall time. The load generator runs in this process, so none of its cost is counted
there; "client" is this process's own CPU time per request (its 4 clients share one GIL, so
it bounds the requests per second the bench can reach: about 1 / client). `--threads` splits
the serve process's CPU by thread name (the event loop's Python thread, Zenoh's runtime
threads...), background included.
"""

from __future__ import annotations

import argparse
import http.client
import json
import math
import os
import re
import resource
import shutil
import statistics
import subprocess
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from urllib.parse import urlsplit

import httpx
import numpy as np

from cram_teleop.testing import CramServer


class StdlibClient:
    """A keep-alive HTTP/1.1 connection of the standard library (`http.client`), with the
    part of `httpx.Client`'s interface the cases use: the lighter load generator, for the
    server's throughput where httpx's own CPU time would be the bound."""

    def __init__(self, base_url: str, headers: dict[str, str], timeout: float) -> None:
        parts = urlsplit(base_url)
        self._prefix = parts.path.rstrip("/")
        self._headers = dict(headers)
        self._conn = http.client.HTTPConnection(parts.hostname, parts.port, timeout=timeout)

    def __enter__(self) -> StdlibClient:
        return self

    def __exit__(self, *exc) -> None:
        self._conn.close()

    def _request(self, method: str, path: str, body: bytes | None, headers: dict) -> httpx.Response:
        self._conn.request(method, self._prefix + path, body, {**self._headers, **headers})
        r = self._conn.getresponse()
        return httpx.Response(r.status, content=r.read())

    def get(self, path: str) -> httpx.Response:
        return self._request("GET", path, None, {})

    def put(self, path: str, json: dict) -> httpx.Response:
        body = _json_dumps(json).encode()
        return self._request("PUT", path, body, {"Content-Type": "application/json"})


_json_dumps = json.dumps
CLIENTS = {"httpx": httpx.Client, "stdlib": StdlibClient}


def run_load(
    make_request: Callable[[httpx.Client], httpx.Response],
    base_url: str,
    token: str,
    requests: int,
    concurrency: int,
    expect_status: int,
    cpu_s: Callable[[], float] | None = None,
    client: str = "httpx",
) -> tuple[float, np.ndarray, float, float]:
    """Send `requests` requests over `concurrency` threads.

    Args:
        cpu_s: the server process's CPU time so far [s] (None: not known).
        client: the HTTP client of each thread, a key of `CLIENTS`.

    Returns:
        (requests per second, latencies [s] of every request, server CPU time [s] spent
        while the timed requests ran (NaN when `cpu_s` is None), their wall time [s]).
    """
    per_thread = [
        requests // concurrency + (i < requests % concurrency) for i in range(concurrency)
    ]
    latencies: list[list[float]] = [[] for _ in range(concurrency)]
    errors: list[str] = []
    start = threading.Barrier(concurrency + 1)

    def worker(i: int) -> None:
        with CLIENTS[client](
            base_url=base_url, headers={"Authorization": f"Bearer {token}"}, timeout=10.0
        ) as http:
            for _ in range(5):  # warm the connection
                make_request(http)
            start.wait()
            out = latencies[i]
            for _ in range(per_thread[i]):
                t0 = time.perf_counter()
                r = make_request(http)
                out.append(time.perf_counter() - t0)
                if r.status_code != expect_status:
                    errors.append(f"HTTP {r.status_code}: {r.text[:200]}")

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(concurrency)]
    for t in threads:
        t.start()
    start.wait()  # every worker has finished its warm-up
    cpu0 = cpu_s() if cpu_s else math.nan
    t0 = time.perf_counter()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    cpu = (cpu_s() - cpu0) if cpu_s else math.nan
    if errors:
        raise SystemExit(f"{len(errors)} unexpected answers, first: {errors[0]}")
    flat = np.array([x for per in latencies for x in per])
    return requests / wall, flat, cpu, wall


WRK_UNITS_S = {"us": 1e-6, "ms": 1e-3, "s": 1.0, "m": 60.0}


def _wrk_seconds(text: str) -> float:
    value, unit = re.fullmatch(r"([0-9.]+)(us|ms|s|m)", text).groups()
    return float(value) * WRK_UNITS_S[unit]


def run_wrk(
    url: str,
    token: str,
    seconds: float,
    connections: int,
    cpu_s: Callable[[], float] | None = None,
    method: str = "GET",
    json_body: dict | None = None,
) -> tuple[float, dict[str, float], float, float, int, float]:
    """`wrk` with `connections` keep-alive connections on one thread for `seconds`.

    Returns:
        (requests per second, latency percentiles [s] by "p50"/"p99", server CPU time [s]
        while it ran (NaN when `cpu_s` is None), its wall time [s], requests, wrk's own
        CPU time [s]). Exits when an answer is not 2xx or a socket error happened.
    """
    wrk = shutil.which("wrk")
    if wrk is None:
        raise SystemExit("--client wrk: wrk not found (Debian: apt-get install wrk)")
    with tempfile.NamedTemporaryFile("w", suffix=".lua") as script:
        script.write(f"wrk.method = {json.dumps(method)}\n")
        if json_body is not None:
            script.write('wrk.headers["Content-Type"] = "application/json"\n')
            script.write(f"wrk.body = {json.dumps(json.dumps(json_body))}\n")
        script.flush()
        argv = [wrk, "-t1", f"-c{connections}", f"-d{seconds:g}s", "--latency", "-s"]
        argv += [script.name, "-H", f"Authorization: Bearer {token}", url]
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, text=True)
        cpu0 = cpu_s() if cpu_s else math.nan
        t0 = time.perf_counter()
        out, _ = proc.communicate()
        wall = time.perf_counter() - t0
        cpu = (cpu_s() - cpu0) if cpu_s else math.nan
    own = resource.getrusage(resource.RUSAGE_CHILDREN)  # cumulative: the caller diffs it
    if proc.returncode != 0 or "Non-2xx" in out or "Socket errors" in out:
        raise SystemExit(f"wrk: unexpected answers or errors:\n{out}")
    n = int(re.search(r"(\d+) requests in", out).group(1))
    lat = {
        f"p{q}": _wrk_seconds(re.search(rf"^\s+{q}%\s+(\S+)", out, re.M).group(1)) for q in (50, 99)
    }
    # the measured window is wrk's whole run, its connecting and its end included
    return n / wall, lat, cpu, wall, n, own.ru_utime + own.ru_stime


def process_cpu_s(pid: int) -> float:
    """User + system CPU time [s] of process `pid` so far (Linux /proc; its own threads only)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def thread_cpu_s(pid: int) -> dict[str, float]:
    """User + system CPU time [s] so far of process `pid`'s live threads, summed by thread
    name with its digits dropped (`rx-0`, `rx-1` -> `rx-`; the Python threads are named
    after the interpreter)."""
    out: dict[str, float] = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            text = (task / "stat").read_text()
        except OSError:  # the thread ended meanwhile
            continue
        name = text[text.index("(") + 1 : text.rindex(")")].rstrip("0123456789")
        fields = text.rsplit(")", 1)[1].split()
        cpu = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        out[name] = out.get(name, 0.0) + cpu
    return out


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url", help="a running server (default: start one)")
    parser.add_argument("--token", help="its token (with --url)")
    parser.add_argument("--requests", type=int, default=2000, help="per endpoint (2000)")
    parser.add_argument("--concurrency", type=int, default=4, help="client threads (4)")
    parser.add_argument(
        "--client",
        choices=[*sorted(CLIENTS), "wrk"],
        default="httpx",
        help="each thread's HTTP client: httpx (default) or the standard library's "
        "http.client; or wrk (a C load generator, another process)",
    )
    parser.add_argument(
        "--seconds", type=float, default=10.0, help="with --client wrk: per endpoint (10)"
    )
    parser.add_argument(
        "--idle-s", type=float, default=3.0, help="background CPU measured this long (3 s)"
    )
    parser.add_argument(
        "--threads",
        action="store_true",
        help="also print the serve process's CPU per request by thread name",
    )
    args = parser.parse_args(argv)
    if args.requests < args.concurrency or args.concurrency < 1:
        parser.error("need --requests >= --concurrency >= 1")

    server = None
    if args.url:
        if not args.token:
            parser.error("--url needs --token")
        url, token = args.url.rstrip("/"), args.token
    else:
        server = CramServer().start()
        url, token = server.url, server.token
    cpu_s = None
    idle_ms_per_s = math.nan
    if server is not None and server.proc is not None and Path("/proc/self/stat").exists():
        pid = server.proc.pid
        cpu_s = lambda: process_cpu_s(pid)  # noqa: E731
        c0 = cpu_s()
        time.sleep(args.idle_s)
        idle_ms_per_s = 1e3 * (cpu_s() - c0) / args.idle_s
    try:
        with httpx.Client(
            base_url=url + "/api/v1", headers={"Authorization": f"Bearer {token}"}, timeout=10
        ) as http:
            home = http.get("/state").json()["ee"]
        base = url + "/api/v1"
        cases = [
            ("GET /state", lambda h: h.get("/state"), 200),
            ("PUT /target", lambda h: h.put("/target", json=home), 202),
        ]
        rows, by_thread = [], []
        for name, request, status in cases:
            own0 = time.process_time()
            threads0 = thread_cpu_s(pid) if args.threads and cpu_s else {}
            if args.client == "wrk":
                wrk0 = resource.getrusage(resource.RUSAGE_CHILDREN)
                method, body = ("GET", None) if name.startswith("GET") else ("PUT", home)
                path = base + name.split()[1]
                rps, pct, cpu, wall, n, wrk_cpu = run_wrk(
                    path, token, args.seconds, args.concurrency, cpu_s, method, body
                )
                own = wrk_cpu - (wrk0.ru_utime + wrk0.ru_stime)  # wrk's CPU
                lat = None
            else:
                rps, lat, cpu, wall = run_load(
                    request,
                    base,
                    token,
                    args.requests,
                    args.concurrency,
                    status,
                    cpu_s,
                    args.client,
                )
                own = time.process_time() - own0  # this process's CPU, warm-up included
                n = len(lat)
                pct = {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99))}
            if threads0:  # warm-up included, as for `own`
                threads1 = thread_cpu_s(pid)
                used = {k: v - threads0.get(k, 0.0) for k, v in threads1.items()}
                by_thread.append((name, {k: 1e3 * v / n for k, v in used.items()}))
            net = cpu - 1e-3 * idle_ms_per_s * wall
            rows.append(
                (
                    name,
                    n,
                    rps,
                    1e3 * pct["p50"],
                    1e3 * pct["p99"],
                    math.nan if lat is None else 1e3 * statistics.fmean(lat),
                    1e3 * cpu / n,
                    1e3 * net / n,
                    1e3 * own / n,
                )
            )
    finally:
        if server is not None:
            server.stop()

    print(
        f"\nloopback, {args.concurrency} concurrent keep-alive {args.client} clients, {url}; "
        f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}"
    )
    print(
        "server CPU = user + system time of the serve (web) process per request; net = "
        f"less its background rate (idle: {idle_ms_per_s:.1f} ms of CPU per s); client = "
        "CPU of this process (the load generator) per request"
    )
    header = f"{'endpoint':<12} {'requests':>8} {'req/s':>8} {'p50 [ms]':>9} {'p99 [ms]':>9} "
    print(header + f"{'mean [ms]':>9} {'server CPU [ms]':>15} {'net [ms]':>8} {'client [ms]':>11}")
    for name, n, rps, p50, p99, mean, cpu_ms, net_ms, own_ms in rows:
        print(
            f"{name:<12} {n:>8d} {rps:>8.0f} {p50:>9.2f} {p99:>9.2f} {mean:>9.2f} "
            f"{cpu_ms:>15.3f} {net_ms:>8.3f} {own_ms:>11.3f}"
        )
    for name, per_thread in by_thread:
        top = sorted(per_thread.items(), key=lambda kv: -kv[1])
        parts = ", ".join(f"{k or '?'} {v:.3f}" for k, v in top if v > 0)
        print(f"{name}: server CPU by thread [ms per request, background included]: {parts}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
