"""SIGINT/SIGTERM to a `threading.Event`, safely.

A Python signal handler runs in the main thread between two bytecodes, possibly while that
thread holds the lock inside `stop.wait()`. Calling `stop.set()` from the handler then
deadlocks on that lock: a controller blocked like this ignored SIGTERM for good. So the
handler here only writes a byte to a pipe (`os.write` takes no Python lock), and a small
daemon thread that blocks on the pipe sets the event.
"""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Callable, Iterable

_STOP, _QUIT = b"s", b"q"


def stop_on_signals(
    stop: threading.Event, signals: Iterable[int] = (signal.SIGINT, signal.SIGTERM)
) -> Callable[[], None]:
    """Set `stop` when one of `signals` arrives. Returns a function that restores the
    previous handlers.

    A signal ignored when the process started (SIG_IGN inherited, as `serve` does for its
    children's SIGINT, or `nohup` for SIGHUP) stays ignored. Off the main thread (where Python
    cannot install handlers) it does nothing and returns a no-op.
    """
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    r, w = os.pipe()

    def relay() -> None:
        try:
            if os.read(r, 1) == _STOP:
                stop.set()
        finally:
            os.close(r)

    def handler(signum, frame) -> None:
        try:
            os.write(w, _STOP)
        except OSError:  # restored and closed meanwhile
            pass

    threading.Thread(target=relay, name="cram-signal-relay", daemon=True).start()
    previous = {
        sig: signal.signal(sig, handler)
        for sig in signals
        if signal.getsignal(sig) is not signal.SIG_IGN
    }

    def restore() -> None:
        for sig, old in previous.items():
            signal.signal(sig, old)
        try:
            os.write(w, _QUIT)  # wake the relay without setting `stop`
        except OSError:  # the relay has already read a signal and closed its end
            pass
        finally:
            os.close(w)

    return restore
