"""Soak probe: every Python process started with this folder on PYTHONPATH reports its memory.

`bench/bench_soak.py --probe DIR` puts this folder first on PYTHONPATH and sets
`SOAK_PROBE_DIR`; Python imports `sitecustomize` at start-up, so `serve` and the
controller and drive processes it starts (they inherit the environment) each run a daemon
thread that, every `SOAK_PROBE_EVERY` seconds (30), appends to `DIR/<pid>.txt`:

- RSS and the C heap in use (glibc `mallinfo2`: `uordblks + hblkhd`), which is native memory
  as well as Python's;
- with `SOAK_PROBE_FRAMES` > 0 (tracemalloc's traceback depth, 0: off), the Python memory
  allocated since `SOAK_PROBE_WARMUP` seconds (60) and still held, and its 15 largest
  sources. Tracing starts only then, so start-up (imports, caches) runs at full speed and
  what is shown is exactly what steady operation kept. `SOAK_PROBE_ROLES` (comma-separated
  subcommands, e.g. `serve`; default: all) limits tracing to those processes.

Growth of RSS with a flat C heap is fragmentation or freed memory not given back; a C heap
growing with a flat Python heap is a native leak (an extension); a growing Python heap names
its line. Without `SOAK_PROBE_DIR` this does nothing.
"""

import os

_DIR = os.environ.get("SOAK_PROBE_DIR")


def _start() -> None:
    import ctypes
    import ctypes.util
    import threading
    import time
    import tracemalloc
    from pathlib import Path

    every = float(os.environ.get("SOAK_PROBE_EVERY", "30"))
    warmup = float(os.environ.get("SOAK_PROBE_WARMUP", "60"))
    frames = int(os.environ.get("SOAK_PROBE_FRAMES", "0"))
    roles = [r for r in os.environ.get("SOAK_PROBE_ROLES", "").split(",") if r]

    class MallInfo2(ctypes.Structure):
        _fields_ = [
            (n, ctypes.c_size_t)
            for n in (
                "arena",
                "ordblks",
                "smblks",
                "hblks",
                "hblkhd",
                "usmblks",
                "fsmblks",
                "uordblks",
                "fordblks",
                "keepcost",
            )
        ]

    libc = ctypes.CDLL(ctypes.util.find_library("c"))
    libc.mallinfo2.restype = MallInfo2
    pid = os.getpid()
    out = Path(_DIR) / f"{pid}.txt"
    t0 = time.monotonic()

    def rss_kb() -> int:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
        return -1

    def write(text: str) -> None:
        with out.open("a") as f:
            f.write(text)

    def run() -> None:
        cmd = Path("/proc/self/cmdline").read_bytes().replace(b"\0", b" ").decode()
        write(f"# pid {pid}: {cmd}\n")
        trace = frames > 0 and (not roles or any(r in cmd.split() for r in roles))
        while True:
            time.sleep(every)
            t = time.monotonic() - t0
            if trace and t >= warmup and not tracemalloc.is_tracing():
                tracemalloc.start(frames)
                write(f"  (tracemalloc started at {t:.0f} s)\n")
            info = libc.mallinfo2()
            heap_kb = (info.uordblks + info.hblkhd) // 1024
            line = f"t {t:7.0f} s  rss {rss_kb():8d} KB  c_heap {heap_kb:8d} KB"
            if not tracemalloc.is_tracing():
                write(line + f"  threads {threading.active_count()}\n")
                continue
            traced, _ = tracemalloc.get_traced_memory()
            write(
                line + f"  py_traced {traced // 1024:8d} KB  threads {threading.active_count()}\n"
            )
            snap = tracemalloc.take_snapshot().filter_traces(
                (tracemalloc.Filter(False, tracemalloc.__file__),)
            )
            for s in snap.statistics("traceback")[:15]:
                where = " <- ".join(f"{f.filename}:{f.lineno}" for f in reversed(s.traceback))
                write(f"  {s.size / 1024:9.1f} KB {s.count:7d} blocks  {where}\n")

    threading.Thread(target=run, name="cram-soak-probe", daemon=True).start()


if _DIR:
    try:
        _start()
    except Exception as exc:  # a probe must never stop the process it watches
        import sys

        print(f"soak probe not started: {exc}", file=sys.stderr)
