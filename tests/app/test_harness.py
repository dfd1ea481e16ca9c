"""The process harness (`app.harness`): one way to start and stop the controller, the drive
simulator and the router (settings, logging, signals, session)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading

import pytest
from test_drive_sim import ROOT, clean_env

from cram_teleop.app.harness import EXIT_BAD_SETTINGS, EXIT_FAILED, run_process
from cram_teleop.errors import CramError, InvalidInput


class Settings:
    log_level = "INFO"


def test_invalid_settings_print_one_line_and_exit_with_2(capsys):
    def load():
        raise InvalidInput("rate_hz: must be > 0")

    ran = []
    code = run_process("drive-sim", load, lambda s, stop: ran.append(s) or 0)
    assert code == EXIT_BAD_SETTINGS and not ran
    assert capsys.readouterr().err == "drive-sim: rate_hz: must be > 0\n"


def test_a_cram_error_in_the_body_is_logged_and_exits_with_1(caplog):
    def body(settings, stop):
        raise CramError("cannot open a zenoh peer session")

    assert run_process("controller", Settings, body) == EXIT_FAILED
    assert "controller: cannot open a zenoh peer session" in caplog.text


def test_sigterm_sets_stop_and_the_handlers_are_restored_after():
    before = signal.getsignal(signal.SIGTERM)

    def body(settings, stop: threading.Event) -> int:
        assert signal.getsignal(signal.SIGTERM) is not before
        os.kill(os.getpid(), signal.SIGTERM)
        return 0 if stop.wait(10) else 3

    assert run_process("router", Settings, body) == 0
    assert signal.getsignal(signal.SIGTERM) is before


@pytest.mark.parametrize(
    ("command", "prefix"),
    [
        (["controller", "--rate-hz", "5"], "controller: invalid ControllerSettings"),
        (["drive-sim", "--rate-hz", "-1"], "drive-sim: invalid DriveSimSettings"),
        (["router", "--listen", "tcp/nowhere"], "cram-teleop router: endpoint"),
    ],
    ids=["controller", "drive-sim", "router"],
)
def test_each_process_reports_bad_settings_the_same_way(command, prefix):
    proc = subprocess.run(
        [sys.executable, "-m", "cram_teleop.cli", *command],
        capture_output=True,
        text=True,
        timeout=60,
        env=clean_env(),
        cwd=ROOT,
    )
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.startswith(prefix), proc.stderr
    assert "Traceback" not in proc.stderr


def test_freeze_startup_heap_keeps_the_live_objects_out_of_later_collections():
    """In a fresh interpreter (the suite's own heap is frozen by the root conftest): objects
    alive at the call are frozen (no longer tracked by the collector's generations), cyclic
    garbage made before it is collected first, and objects made after it are collected as
    usual."""
    code = textwrap.dedent(
        """
        import gc, weakref
        from cram_teleop.app.harness import freeze_startup_heap

        class Node:
            pass

        kept = [Node() for _ in range(1000)]
        before = Node(); before.me = before  # cyclic garbage made before the call
        dead_before = weakref.ref(before); del before
        frozen = freeze_startup_heap()
        assert dead_before() is None, "garbage made before the call is collected first"
        assert frozen == gc.get_freeze_count() >= len(kept)
        tracked = {id(o) for o in gc.get_objects()}
        assert not any(id(k) in tracked for k in kept), "live objects are frozen"
        after = Node(); after.me = after  # cyclic garbage made after the call
        dead_after = weakref.ref(after); del after
        gc.collect()
        assert dead_after() is None, "objects made after the call are collected as usual"
        print("ok")
        """
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=False
    )
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr
