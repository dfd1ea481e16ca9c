"""Ctrl-C on `serve` (SIGINT to the whole process group, as a terminal sends it) stops
everything in order: no traceback, no restart of the children, nothing left running."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time

import httpx

from cram_teleop.testing import free_port


def test_ctrl_c_stops_serve_and_its_children_cleanly(tmp_path):
    api, viser, zenoh_port = free_port(), free_port(), free_port()
    log = tmp_path / "serve.log"
    with log.open("w") as out:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "cram_teleop.cli",
                "serve",
                "--with-drive-sim",
                "--api-port",
                str(api),
                "--viser-port",
                str(viser),
                "--zenoh-listen",
                f"tcp/127.0.0.1:{zenoh_port}",
            ],
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # its own process group, like a shell job
        )
    try:
        deadline = time.monotonic() + 60
        healthy = False
        while time.monotonic() < deadline and not healthy:
            try:
                r = httpx.get(f"http://127.0.0.1:{api}/api/v1/health", timeout=1)
                healthy = r.status_code == 200 and r.json()["drive_connected"]
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        assert healthy, log.read_text()
        children = [int(p) for p in re.findall(r"started \S+ \(pid (\d+)\)", log.read_text())]
        assert len(children) == 2, log.read_text()

        os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in the terminal does
        # uvicorn shuts down, then re-raises the signal: "killed by SIGINT", as a shell expects
        assert proc.wait(20) in (0, -signal.SIGINT)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    text = log.read_text()
    assert "Traceback" not in text, text
    assert "restarting" not in text, text
    for pid in children:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            continue
        # it may still be a zombie of the exited serve, reaped by init shortly
        with open(f"/proc/{pid}/stat") as f:
            assert f.read().split()[2] == "Z", f"child {pid} is still running"
