"""Soak: the memory of `serve --with-drive-sim` and of its children over a bounded run.

Starts `cram-teleop serve --headless --with-drive-sim` on loopback, optionally moves the arm
back and forth between two targets the whole time (`--track`) and records the session
(`--record`, into a temporary folder), samples the resident set size (RSS) of serve, the
controller and the drive every `--every` seconds, and prints the samples and each process's
growth rate after the warm-up (least-squares slope, KB/s and MB/h)::

    .venv/bin/python bench/bench_soak.py                     # 120 s, idle, no recording
    .venv/bin/python bench/bench_soak.py --duration 3600 --track --record
    .venv/bin/python bench/bench_soak.py --duration 600 --track --record --browsers 1

`--browsers N` runs `serve` with its viser scene (not `--headless`) and keeps N headless
Chromium pages on it, so that the scene pushes frames the whole time.

`--probe DIR` makes every process of the run (serve and its children) append its RSS, C heap
and, with `--probe-frames N`, the tracemalloc sources that grew most to `DIR/<pid>.txt` (see
`bench/soak_probe/sitecustomize.py`): what tells warm-up, a Python leak and a native leak
apart.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from cram_teleop.client import ApiError, NotEnabled, ServerUnavailable
from cram_teleop.testing import CramServer, launch_chromium


def rss_kb(pid: int, field: str = "VmRSS") -> int | None:
    """Resident set size of `pid` [KB] (`field` "RssAnon": its anonymous part only), or None
    when it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(f"{field}:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def children(pid: int) -> list[int]:
    """Direct children of `pid` (Linux /proc)."""
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    return [int(p) for p in text.split()]


def name_of(pid: int) -> str:
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return "?"
    words = [a.decode(errors="replace") for a in argv]
    for role in ("controller", "drive-sim", "drive_sim"):
        if role in words or any(w.endswith(role) for w in words):
            return "drive" if "drive" in role else "controller"
    return "child"


def watch_scene(url: str, pages: int, stop: threading.Event) -> None:
    """Keep `pages` headless Chromium pages open on the scene at `url` until `stop`."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = launch_chromium(pw)
        try:
            for _ in range(pages):
                browser.new_context().new_page().goto(url, wait_until="load")
            stop.wait()
        finally:
            browser.close()


def enable_again(client, stop: threading.Event) -> None:
    """Enable, retrying every second until it works or `stop`."""
    while not stop.wait(1.0):
        try:
            client.enable()
            return
        except ApiError as exc:
            print(f"  enable failed ({exc}); retrying", flush=True)


def track(server: CramServer, stop: threading.Event, counts: dict) -> None:
    """Move between the start pose and one 5 cm away until `stop`.

    A move refused because the controller is not enabled (a drive loss, say) or is away
    (503) is counted and followed by an enable, so that one event does not end the tracking
    for the run (a 503 under heavy load once ended it after two minutes of an hour's soak).
    """
    client = server.client
    home = server.home
    offset = np.array([0.05, 0.0, -0.05])  # [m]
    away = {"position": (np.array(home["position"]) + offset).tolist()}
    away["wxyz"] = home["wxyz"]
    while not stop.is_set():
        for pose in (away, home):
            if stop.is_set():
                return
            try:
                client.move_to(pose, timeout=10)
                counts["moves"] += 1
            except (NotEnabled, ServerUnavailable) as exc:
                # not enabled after a drive loss; 503 while the controller is away (a starved
                # or restarted controller comes back stopped): enable and go on tracking
                counts["refused"] += 1
                print(f"  move refused ({exc}); enabling", flush=True)
                enable_again(client, stop)


def slope_kb_per_s(t: np.ndarray, kb: np.ndarray) -> float:
    """Least-squares slope of RSS over time [KB/s]."""
    if t.size < 2:
        return float("nan")
    return float(np.polyfit(t, kb, 1)[0])


def main(
    duration: float = 120.0,
    every: float = 10.0,
    warmup: float = 20.0,
    track_motion: bool = False,
    record: bool = False,
    probe: str | None = None,
    probe_frames: int = 0,
    browsers: int = 0,
    probe_roles: str = "",
) -> None:
    """Run the soak and print RSS over time and the growth rates."""
    if (
        probe is not None
    ):  # the children inherit the environment (CramServer passes on all but CRAM_*)
        Path(probe).mkdir(parents=True, exist_ok=True)
        here = str(Path(__file__).resolve().parent / "soak_probe")
        paths = [here, *filter(None, [os.environ.get("PYTHONPATH")])]
        os.environ["PYTHONPATH"] = os.pathsep.join(paths)
        os.environ["SOAK_PROBE_DIR"] = str(Path(probe).resolve())
        os.environ["SOAK_PROBE_EVERY"] = str(max(every, 5.0))
        os.environ["SOAK_PROBE_WARMUP"] = str(warmup)
        os.environ["SOAK_PROBE_FRAMES"] = str(probe_frames)
        os.environ["SOAK_PROBE_ROLES"] = probe_roles
    data_dir = tempfile.mkdtemp(prefix="cram-soak-") if record else None
    counts = {"moves": 0, "refused": 0}
    with CramServer(
        record=record, data_dir=data_dir, startup_timeout=180.0, headless=browsers == 0
    ) as server:
        procs = {"serve": server.proc.pid}
        for pid in children(server.proc.pid):
            procs[name_of(pid)] = pid
        stop = threading.Event()
        threads = []
        if browsers > 0:
            url = server.client.info()["viser_url"]
            threads.append(threading.Thread(target=watch_scene, args=(url, browsers, stop)))
        if track_motion:
            threads.append(threading.Thread(target=track, args=(server, stop, counts)))
        for thread in threads:
            thread.daemon = True
            thread.start()
        names = list(procs)
        print(
            f"soak {duration:g} s, track={track_motion}, record={record}, "
            f"scene browsers={browsers}: RSS [KB]"
        )
        print("t [s]  " + "  ".join(f"{n:>12}" for n in names))
        samples: dict[str, list[tuple[float, int]]] = {n: [] for n in names}
        anon: dict[str, list[tuple[float, int]]] = {n: [] for n in names}
        t0 = time.monotonic()
        try:
            while (t := time.monotonic() - t0) <= duration:
                row = []
                for n in names:
                    kb = rss_kb(procs[n])
                    row.append("gone" if kb is None else str(kb))
                    if kb is not None:
                        samples[n].append((t, kb))
                    kb_anon = rss_kb(procs[n], "RssAnon")
                    if kb_anon is not None:
                        anon[n].append((t, kb_anon))
                print(f"{t:5.0f}  " + "  ".join(f"{v:>12}" for v in row), flush=True)
                time.sleep(max(0.0, every - (time.monotonic() - t0 - t)))
        finally:
            stop.set()
            for thread in threads:
                thread.join(15)
    # RSS also counts pages of shared libraries as they are first touched (a code path run for
    # the first time, e.g. on a drive loss); the anonymous part is the heaps, where a leak is.
    for what, table in (("RSS", samples), ("anonymous RSS", anon)):
        print(f"growth of {what} after {warmup:g} s of warm-up:")
        for n in names:
            pts = np.array([p for p in table[n] if p[0] >= warmup], dtype=float).reshape(-1, 2)
            rate = slope_kb_per_s(pts[:, 0], pts[:, 1])
            grown = pts[-1, 1] - pts[0, 1] if len(pts) else float("nan")
            print(
                f"  {n:>10}: {rate:8.2f} KB/s  ({rate * 3600 / 1024:7.1f} MB/h), "
                f"{grown / 1024:+6.1f} MB from {warmup:g} s to the end"
            )
    if track_motion:
        print(
            f"moves done: {counts['moves']}, "
            f"refused (not enabled or controller away): {counts['refused']}"
        )
    if data_dir is not None:
        files = sorted(Path(data_dir).glob("*.mcap"))
        size = sum(f.stat().st_size for f in files) / 2**20
        print(f"recorded: {len(files)} file(s), {size:.0f} MiB in {data_dir}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=120.0, help="run time [s] (120)")
    parser.add_argument("--every", type=float, default=10.0, help="sample period [s] (10)")
    parser.add_argument("--warmup", type=float, default=20.0, help="ignored at the start [s]")
    parser.add_argument("--track", action="store_true", help="move between two targets")
    parser.add_argument("--record", action="store_true", help="record the session")
    parser.add_argument(
        "--probe-roles", default="", help="trace only these, e.g. serve,controller (all)"
    )
    parser.add_argument(
        "--browsers", type=int, default=0, help="headless Chromium pages on the scene (0: headless)"
    )
    parser.add_argument("--probe", metavar="DIR", help="per-process memory reports into DIR")
    parser.add_argument(
        "--probe-frames", type=int, default=0, help="tracemalloc depth with --probe (0: off)"
    )
    a = parser.parse_args()
    main(a.duration, a.every, a.warmup, a.track, a.record, a.probe, a.probe_frames, a.browsers)
