"""Child processes that `serve` starts, watches, restarts on a crash and stops with itself."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Mapping, Sequence

log = logging.getLogger(__name__)


def child_env(values: Mapping[str, object]) -> dict[str, str]:
    """The current environment plus `CRAM_<NAME>` variables for `values` (None is omitted).

    Lists become JSON lists, booleans `true`/`false`.
    """
    import json

    env = dict(os.environ)
    for key, value in values.items():
        name = f"CRAM_{key.upper()}"
        if value is None:
            env.pop(name, None)
        elif isinstance(value, bool):
            env[name] = "true" if value else "false"
        elif isinstance(value, (list, tuple)):
            env[name] = json.dumps(
                [str(v) if not isinstance(v, (int, float)) else v for v in value]
            )
        else:
            env[name] = str(value)
    return env


class Supervised:
    """A child process kept running: restarted (with back-off) when it exits by itself.

    Args:
        name: for logs.
        argv: the command (e.g. `[sys.executable, "-m", "cram_teleop.cli", "controller"]`).
        env: its environment.
        max_restarts: give up after this many restarts within `window_s`.
        restart_args: appended to `argv` when the child is restarted after it died (the
            controller gets `--restarted`: it then starts with the stop latched).
    """

    def __init__(
        self,
        name: str,
        argv: Sequence[str],
        env: Mapping[str, str] | None = None,
        *,
        max_restarts: int = 5,
        window_s: float = 60.0,
        restart_args: Sequence[str] = (),
    ):
        self.name = name
        self.argv = list(argv)
        self.env = dict(env) if env is not None else None
        self.max_restarts = max_restarts
        self.restart_args = list(restart_args)
        self.window_s = window_s
        self.proc: subprocess.Popen | None = None
        self.restarts = 0
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None
        self._starts: list[float] = []

    def start(self) -> None:
        self._spawn()
        self._thread = threading.Thread(
            target=self._watch, name=f"supervise-{self.name}", daemon=True
        )
        self._thread.start()

    def _spawn(self, restart: bool = False) -> None:
        self._starts.append(time.monotonic())
        argv = self.argv + self.restart_args if restart else self.argv
        self.proc = subprocess.Popen(argv, env=self.env, preexec_fn=_child_setup)
        what = "restarted" if restart else "started"
        log.info("%s %s (pid %d)", what, self.name, self.proc.pid)

    def _watch(self) -> None:
        while not self._stopping.is_set():
            proc = self.proc
            if proc is None:
                return
            try:
                code = proc.wait(timeout=0.2)
            except subprocess.TimeoutExpired:
                continue
            if self._stopping.is_set():
                return
            now = time.monotonic()
            recent = [t for t in self._starts if now - t < self.window_s]
            if len(recent) > self.max_restarts:
                log.error("%s exited (code %s) too often; not restarting", self.name, code)
                return
            log.warning("%s exited with code %s; restarting it", self.name, code)
            time.sleep(min(2.0, 0.2 * len(recent)))
            if not self._stopping.is_set():
                self.restarts += 1
                self._spawn(restart=True)

    @property
    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout: float = 5.0) -> None:
        """SIGTERM, then SIGKILL after `timeout`."""
        self._stopping.set()
        proc = self.proc
        if proc is not None and proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop in %.1f s; killing it", self.name, timeout)
                proc.kill()
                proc.wait()
        if self._thread is not None:
            self._thread.join(timeout=1.0)


def _child_setup() -> None:  # pragma: no cover (runs in the child before exec)
    """In the child, before exec: die with the parent, and ignore SIGINT.

    Ctrl-C in a terminal signals the whole foreground process group; the children must not
    exit on it by themselves (the supervisor would see an unexpected exit and restart them)
    but be stopped by the parent, in order, with SIGTERM. They stay in the parent's process
    group, so that whoever kills the group kills them too. The ignored SIGINT survives exec,
    and `signals.stop_on_signals` leaves an inherited SIG_IGN alone.
    """
    die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def die_with_parent() -> None:  # pragma: no cover (runs in the child before exec)
    """In the child, before exec: ask Linux to SIGTERM it when the parent dies, so that a
    `serve` killed with SIGKILL leaves no controller or drive behind (no-op elsewhere). The
    signal follows the thread that started the child: start children from the main thread."""
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        PR_SET_PDEATHSIG = 1
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):
        pass


def cram_command(subcommand: str, *args: str) -> list[str]:
    """argv for running a cram-teleop subcommand with this interpreter."""
    return [sys.executable, "-m", "cram_teleop.cli", subcommand, *args]
