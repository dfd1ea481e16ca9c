"""Chunk compression of format-3 recordings: CPU and bytes per tick of zstd levels and LZ4.

Records the simulated sessions of `bench_recorder.py` (the arm moving, and at rest) with the
recorder's own writer, keeps every chunk it compresses (the uncompressed bytes the writer
closes at each flush, 4 a second, or at `chunk_bytes`), then compresses the same chunks with
each candidate, `--repeats` times, and prints the fastest run's CPU time
(`time.thread_time_ns`) and the bytes, per tick and per hour at 500 Hz. A chunk of four
flushes' worth (1 s) shows what a longer flush interval would save (a SIGKILL would then lose
up to 1 s).

    python bench/bench_chunk_compression.py [--ticks 3000] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
import zlib
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "server"))

import lz4.frame
import zstandard

from bench_recorder import HOME, session
from cram_teleop.adapters.recorder import SessionRecorder, robot_info
from cram_teleop.adapters.recording_format import floats
from cram_teleop.core.robot import load_robot


class _Keep:
    """Stands in for the writer's compressor: keeps each chunk, compresses it as before."""

    def __init__(self, inner) -> None:
        self.inner, self.chunks = inner, []

    def compress(self, data: bytes) -> bytes:
        self.chunks.append(bytes(data))
        return self.inner.compress(data)


def chunks_of(robot, ticks: int, moving: bool) -> tuple[list[bytes], float]:
    ctrl, items, rate = session(robot, ticks, moving)
    with tempfile.TemporaryDirectory() as d:
        rec = SessionRecorder(Path(d) / "s.mcap", ctrl, robot_info(robot, None, None))
        rec._open(ctrl.config, floats(HOME), 0, 0.0)
        keep = rec._writer._zstd = _Keep(rec._writer._zstd)
        flush_every = max(1, round(0.25 * rate))
        for k, item in enumerate(items):
            rec.on_tick(*item)
            while rec._queue:
                rec._write_item(rec._queue.popleft())
            if (k + 1) % flush_every == 0:
                rec._write_stats()
        rec._closed = True
        rec._finish_file()
    return keep.chunks, rate


def main(ticks: int, repeats: int) -> None:
    robot = load_robot()
    print(
        f"# {os.cpu_count()} CPUs, zstandard {zstandard.__version__}, lz4 "
        f"{lz4.__version__}, load average at the start {os.getloadavg()[0]:.1f}"
    )
    print(f"# {ticks} ticks per session; CPU: the fastest of {repeats} runs over all chunks")
    for moving in (True, False):
        chunks, rate = chunks_of(robot, ticks, moving)
        raw = sum(map(len, chunks))
        label = "moving" if moving else "at rest"
        print(f"{label}: {len(chunks)} chunks, {raw / ticks:.0f} B/tick uncompressed")
        print(f"  {'compression':26} {'µs/tick':>8} {'B/tick':>7} {'MB/h':>6}")
        candidates = [
            (f"zstd level {lvl}", zstandard.ZstdCompressor(level=lvl).compress)
            for lvl in (-5, -1, 1, 2, 3, 5)
        ]
        candidates += [
            ("zstd.compress (mcap's: 3)", zstandard.compress),
            ("lz4.frame (mcap's LZ4)", lz4.frame.compress),
            ("crc32 alone (mcap's check)", lambda c: zlib.crc32(c).to_bytes(4, "little")),
        ]
        seconds = [b"".join(chunks[i : i + 4]) for i in range(0, len(chunks), 4)]
        runs = [(name, f, chunks) for name, f in candidates]
        runs.append(
            ("zstd level 1, 1-s chunks", zstandard.ZstdCompressor(level=1).compress, seconds)
        )
        for name, f, data in runs:
            best, size = float("inf"), 0
            for _ in range(repeats):
                t0 = time.thread_time_ns()
                out = [f(c) for c in data]
                best = min(best, time.thread_time_ns() - t0)
                size = sum(map(len, out))
            per_tick = size / ticks
            print(
                f"  {name:26} {best / ticks / 1e3:8.2f} {per_tick:7.1f} "
                f"{per_tick * rate * 3600 / 1e6:6.0f}"
            )


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=3000)
    parser.add_argument("--repeats", type=int, default=3)
    a = parser.parse_args()
    main(a.ticks, a.repeats)
