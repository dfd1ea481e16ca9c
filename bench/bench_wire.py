"""Benchmark of the wire codec: encode and decode of one 12-joint command and state.

Times `cram_teleop.adapters.wire` call by call with `time.perf_counter_ns` (the timer's own
cost, about 0.1 µs, is included) after a warm-up, with the garbage collector off. Prints the
median and p99 per call in µs. The control loop encodes one command per 2 ms tick, so a few µs
is a few tenths of a percent of its period.

    python bench/bench_wire.py [--repeats 100000] [--n 12]
"""

from __future__ import annotations

import argparse
import gc
import platform
import time
from collections.abc import Callable

import numpy as np

from cram_teleop.adapters import wire
from cram_teleop.adapters.wire import Flags


def per_call_us(fn: Callable[[], object], repeats: int) -> np.ndarray:
    """Durations of `repeats` calls of `fn` [µs], after `repeats // 10` warm-up calls."""
    for _ in range(max(1, repeats // 10)):
        fn()
    out = np.empty(repeats)
    clock = time.perf_counter_ns
    gc.disable()
    try:
        for i in range(repeats):
            t0 = clock()
            fn()
            out[i] = clock() - t0
    finally:
        gc.enable()
    return out / 1e3


def main(repeats: int = 100_000, n: int = 12) -> None:
    """Time the four codec calls and print one line each."""
    q = np.linspace(0.0, 1.0, n)
    dq = np.zeros(n)
    command = wire.encode_command(5, Flags.ENABLED, 1, q, dq)
    state = wire.encode_state(5, Flags.ENABLED, 1, q, dq, 4)
    cases = {
        "encode_command": lambda: wire.encode_command(5, Flags.ENABLED, 1, q, dq),
        "decode_command": lambda: wire.decode_command(command, n),
        "encode_state": lambda: wire.encode_state(5, Flags.ENABLED, 1, q, dq, 4),
        "decode_state": lambda: wire.decode_state(state, n),
    }
    print(f"wire codec, n={n}, {repeats} calls each; python {platform.python_version()}")
    print(f"{'call':<16} {'median [µs]':>12} {'p99 [µs]':>10}")
    for name, fn in cases.items():
        us = per_call_us(fn, repeats)
        print(f"{name:<16} {np.median(us):>12.2f} {np.percentile(us, 99):>10.2f}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=100_000, help="calls timed per case")
    parser.add_argument("--n", type=int, default=12, help="joints per message")
    args = parser.parse_args()
    main(args.repeats, args.n)
