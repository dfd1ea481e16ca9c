"""A probe of `PUT /target` inside the real server (`bench_api.py`'s serve process).

Not part of the app: put this directory first on `PYTHONPATH` and Python imports this file
at start-up in every process. In the serve process only, with `PUT_PROBE=<file>` set, it
wraps `ControllerClient.send_target` (Zenoh's `put` of the target) and
`GuardedHttpToolsProtocol.on_message_complete` (where the early answer of a PUT is made and
written) once both modules are imported, and appends to `<file>` one line per 1000 targets:
the wall time (median, mean, max) and this thread's CPU time (mean) of each, in ms.
`PUT_PROBE_NOOP=1` also skips the `put` itself (the target is not sent: the controller then
never receives it; for measurement only). `PUT_PROBE_SWITCH_S=<s>` sets
`sys.setswitchinterval` in every process started with this path. `PUT_PROBE_EXPRESS=0`
re-declares the target's publisher with `express=False` (Zenoh's `tx-` thread batches)::

    PUT_PROBE=/tmp/put.txt PYTHONPATH=server:bench/put_probe \\
        .venv/bin/python bench/bench_api.py --client wrk --seconds 8 --concurrency 4
"""

import os
import statistics
import sys
import threading
import time

_SWITCH = os.environ.get("PUT_PROBE_SWITCH_S")
if _SWITCH:
    sys.setswitchinterval(float(_SWITCH))

_OUT = os.environ.get("PUT_PROBE")
_MODULES = ("cram_teleop.adapters.ctrl_bus", "cram_teleop.adapters.api.http_server")


def _patch(out: str) -> None:
    from cram_teleop.adapters import ctrl_bus
    from cram_teleop.adapters.api import http_server

    send_target = ctrl_bus.ControllerClient.send_target
    message_complete = http_server.GuardedHttpToolsProtocol.on_message_complete
    noop = os.environ.get("PUT_PROBE_NOOP") == "1"
    times: dict[str, list[float]] = {"put_w": [], "put_c": [], "msg_w": [], "msg_c": []}

    def report() -> None:
        w, c, mw, mc = (times[k] for k in ("put_w", "put_c", "msg_w", "msg_c"))
        line = (
            f"put wall p50 {statistics.median(w):.3f} mean {statistics.fmean(w):.3f} "
            f"max {max(w):.3f} cpu mean {statistics.fmean(c):.3f} | "
            f"message wall p50 {statistics.median(mw):.3f} mean {statistics.fmean(mw):.3f} "
            f"cpu mean {statistics.fmean(mc):.3f} [ms], noop {noop}\n"
        )
        with open(out, "a") as f:
            f.write(line)
        for v in times.values():
            v.clear()

    def timed_send_target(self, pose: dict, source: str) -> None:
        c0, w0 = time.thread_time(), time.perf_counter()
        if not noop:
            send_target(self, pose, source)
        times["put_w"].append(1e3 * (time.perf_counter() - w0))
        times["put_c"].append(1e3 * (time.thread_time() - c0))
        if len(times["put_w"]) >= 1000 and times["msg_w"]:
            report()

    def timed_message_complete(self) -> None:
        c0, w0 = time.thread_time(), time.perf_counter()
        message_complete(self)
        times["msg_w"].append(1e3 * (time.perf_counter() - w0))
        times["msg_c"].append(1e3 * (time.thread_time() - c0))

    ctrl_bus.ControllerClient.send_target = timed_send_target
    if os.environ.get("PUT_PROBE_EXPRESS") == "0":
        init = ctrl_bus.ControllerClient.__init__

        def init_not_express(self, session, robot_id, *args, **kwargs) -> None:
            init(self, session, robot_id, *args, **kwargs)
            self._pubs["target"].undeclare()
            self._pubs["target"] = session.declare_publisher(
                self.keys["target"], congestion_control=ctrl_bus.zenoh.CongestionControl.DROP
            )
            with open(out, "a") as f:  # the client was built after the patch: say so
                f.write("target publisher re-declared with express=False\n")

        ctrl_bus.ControllerClient.__init__ = init_not_express
    http_server.GuardedHttpToolsProtocol.on_message_complete = timed_message_complete


def _wait_and_patch(out: str) -> None:
    while not all(m in sys.modules for m in _MODULES):
        time.sleep(0.05)
    time.sleep(0.2)  # their imports complete
    _patch(out)


if _OUT and "serve" in sys.argv:
    threading.Thread(target=_wait_and_patch, args=(_OUT,), daemon=True).start()
