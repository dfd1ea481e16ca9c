"""`stop_on_signals`: a signal sets the event even when it lands while the main thread holds
the event's own lock (where `stop.set()` in the handler deadlocks), an inherited SIG_IGN stays
ignored, and restoring puts the previous handlers back without setting the event."""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
import threading

from cram_teleop.app.signals import stop_on_signals

DEADLOCK_PROBE = textwrap.dedent(
    """
    import signal, sys, threading
    {install}
    with stop._cond:  # what the main thread holds inside stop.wait()
        signal.raise_signal(signal.SIGUSR1)  # the handler runs here, in this thread
        x = 1  # a bytecode boundary inside the block: pending handlers run before it
    print("set" if stop.wait(5) else "not set")
    """
)
SAFE = """
from cram_teleop.app.signals import stop_on_signals
stop = threading.Event()
stop_on_signals(stop, (signal.SIGUSR1,))
"""
NAIVE = """
stop = threading.Event()
signal.signal(signal.SIGUSR1, lambda *_: stop.set())
"""


def _probe(install: str, timeout: float) -> subprocess.CompletedProcess | None:
    code = DEADLOCK_PROBE.format(install=install)
    try:
        return subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout
        )
    except subprocess.TimeoutExpired:
        return None  # deadlocked


def test_a_signal_while_the_main_thread_holds_the_events_lock_sets_it():
    r = _probe(SAFE, 30)
    assert r is not None, "stop_on_signals deadlocked"
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "set"


def test_the_naive_handler_does_deadlock_there():
    # the hazard the helper exists for: Event.set() from the handler, inside the event's lock
    assert _probe(NAIVE, 5) is None  # the probe alone takes well under 1 s


def test_an_inherited_sig_ign_stays_ignored_and_restore_puts_handlers_back():
    stop = threading.Event()
    before_usr2 = signal.signal(signal.SIGUSR2, signal.SIG_IGN)
    before_usr1 = signal.getsignal(signal.SIGUSR1)
    try:
        restore = stop_on_signals(stop, (signal.SIGUSR1, signal.SIGUSR2))
        assert signal.getsignal(signal.SIGUSR2) is signal.SIG_IGN
        assert signal.getsignal(signal.SIGUSR1) is not before_usr1
        signal.raise_signal(signal.SIGUSR2)  # ignored
        assert not stop.wait(0.3)
        restore()
        assert signal.getsignal(signal.SIGUSR1) is before_usr1
        assert not stop.wait(0.3)  # restoring wakes the relay but does not set the event
    finally:
        signal.signal(signal.SIGUSR2, before_usr2)
