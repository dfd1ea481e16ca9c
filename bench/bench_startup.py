"""How long `serve --with-drive-sim --headless` takes to be ready, against Zenoh's own retry.

A test server (`cram_teleop.testing.CramServer`, headless, not recording) is started and
stopped again, alternating two variants in the same run:

- **ours**: `bus.CONNECT_RETRY` (a connect endpoint that does not answer yet is retried
  after 0.1 s, doubling to at most 1 s);
- **zenoh default**: the same server with `--zenoh-config` of a file that sets Zenoh's own
  schedule (1 s doubling to 4 s), which `build_config` keeps.

With `--tree DIR` a third variant starts the servers of another checkout (`DIR/server` first
on `PYTHONPATH`, e.g. a `git worktree` of an older commit), alternating with the others.

Ready means what `CramServer` waits for: `/api/v1/health` reports the controller and the
drive, and the controller is enabled. It prints, per variant, the median and p99 (the
highest of a few trials) of the time from `Popen` to ready, and the ratio of the medians.

    python bench/bench_startup.py [--trials 5] [--tree DIR]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

from cram_teleop.adapters.bus import CONNECT_RETRY
from cram_teleop.testing import CramServer

ZENOH_DEFAULT_RETRY = "{ connect: { retry: { period_init_ms: 1000, period_max_ms: 4000, period_increase_factor: 2 } } }\n"


def time_to_ready(extra_args: list[str], pythonpath: str | None = None) -> float:
    """Seconds from the start of `serve` to ready; `pythonpath` for its processes."""
    saved = os.environ.get("PYTHONPATH")
    if pythonpath is not None:
        os.environ["PYTHONPATH"] = pythonpath  # the server's processes inherit it
    try:
        t0 = time.perf_counter()
        with CramServer(extra_args=extra_args):
            return time.perf_counter() - t0
    finally:
        if saved is None:
            os.environ.pop("PYTHONPATH", None)
        else:
            os.environ["PYTHONPATH"] = saved


def p99(values: list[float]) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(0.99 * (len(ordered) - 1)))]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=5, help="starts per variant (5)")
    parser.add_argument("--tree", type=Path, help="another checkout to start, alternating")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        default_file = Path(tmp) / "zenoh_default_retry.json5"
        default_file.write_text(ZENOH_DEFAULT_RETRY)
        variants: dict[str, tuple[list[str], str | None]] = {
            f"ours {CONNECT_RETRY}": ([], None),
            "zenoh default (1 s doubling to 4 s)": (["--zenoh-config", str(default_file)], None),
        }
        if args.tree is not None:
            variants[f"the checkout {args.tree.name}"] = ([], str(args.tree.resolve() / "server"))
        times: dict[str, list[float]] = {name: [] for name in variants}
        for _ in range(args.trials):
            for name, (extra, pythonpath) in variants.items():  # alternating: the same machine
                times[name].append(time_to_ready(extra, pythonpath))
    print(
        f"# {platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}, "
        f"load average {os.getloadavg()[0]:.1f}; {args.trials} starts per variant, alternating"
    )
    print("| variant | median s | p99 s | min s |")
    print("|---|---|---|---|")
    for name, values in times.items():
        print(
            f"| {name} | {statistics.median(values):.2f} | {p99(values):.2f} | {min(values):.2f} |"
        )
    names = list(times)
    ours = statistics.median(times[names[0]])
    for name in names[1:]:
        print(f"# median ratio ours / {name}: {ours / statistics.median(times[name]):.2f}")


if __name__ == "__main__":
    main()
