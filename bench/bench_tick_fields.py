"""Recording size by field and by channel: what each encoding of a moving tick's doubles packs to.

Part 1, fields: the doubles of `bench_recorder.py`'s simulated sessions (the command's position
and velocity, the measured position, the tick and receive times), each field compressed by
zstd level 1 in blocks of 125 ticks (a flush at 500 Hz) as raw doubles and as the errors of
several predictions of their IEEE bits (int64, wrapping, as format 4 writes them: 8-byte
little-endian, zigzag varints, or byte-shuffled within the block). Part 2, channels: a
format-4 file of the same session, each channel's messages of each chunk compressed alone, and
what is left of the file (MCAP's records and message indexes). Bytes per tick.

    python bench/bench_tick_fields.py [--ticks 3000]
"""

from __future__ import annotations

import argparse
import collections
import os
import sys
import tempfile
from pathlib import Path

import numpy as np
import zstandard

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "server"))

from mcap.records import Channel, Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk

from bench_recorder import HOME, session
from cram_teleop.adapters.recorder import SessionRecorder, robot_info
from cram_teleop.adapters.recording_format import floats
from cram_teleop.core.robot import load_robot

BLOCK = 125
_Z = zstandard.ZstdCompressor(level=1)


def packed(rows: np.ndarray, shuffle: bool = False) -> float:
    """Bytes per row of `rows` (N, k) compressed in blocks of `BLOCK` rows."""
    total = 0
    for i in range(0, len(rows), BLOCK):
        b = np.ascontiguousarray(rows[i : i + BLOCK])
        raw = (
            b.view(np.uint8).reshape(len(b), -1, 8).transpose(2, 1, 0).tobytes()
            if shuffle
            else b.tobytes()
        )
        total += len(_Z.compress(raw))
    return total / len(rows)


def varint_bytes(d: np.ndarray) -> float:
    u = ((d << 1) ^ (d >> 63)).astype(np.uint64)  # zigzag
    n = np.ones(u.shape, dtype=int)
    for k in range(1, 10):
        n += u >= np.uint64(1) << np.uint64(7 * k)
    return n.sum(axis=1).mean()


def predictions(b: np.ndarray) -> dict[str, np.ndarray]:
    """The errors (int64) of each prediction of the bit rows `b` (N, k)."""
    p1, p2, p3 = (np.vstack([b[:k], b[:-k]]) for k in (1, 2, 3))
    return {
        "previous value": b - p1,
        "linear (format 4)": b - (2 * p1 - p2),
        "quadratic": b - (3 * p1 - 3 * p2 + p3),
    }


def fields(items) -> None:
    bits = lambda a: np.ascontiguousarray(a, dtype="<f8").view("<i8")  # noqa: E731
    cmd_p = np.array([c.position for c, _, _ in items])
    cmd_v = np.array([c.velocity for c, _, _ in items])
    meas = np.array([i.measured.position for _, _, i in items])
    now = np.array([[s.time] for _, s, _ in items])
    ra = np.array([[i.measured.received_at] for _, _, i in items])
    print(f"  {'field / encoding':44} {'8-byte':>7} {'varint':>7} {'shuffled':>8}")
    for name, x in (("command position", cmd_p), ("command velocity", cmd_v), ("measured", meas)):
        print(f"  {name + ', raw doubles':44} {packed(x):7.1f} {'':>7} {packed(x, True):8.1f}")
        for pname, d in predictions(bits(x)).items():
            print(
                f"  {name + ', ' + pname:44} {packed(d):7.1f} {varint_bytes(d):7.1f} {packed(d, True):8.1f}"
            )
        x_or = bits(x) ^ np.vstack([bits(x)[:1], bits(x)[:-1]])
        print(
            f"  {name + ', XOR with the previous':44} {packed(x_or):7.1f} {'':>7} {packed(x_or, True):8.1f}"
        )
    pc = bits(meas) - np.vstack([bits(meas)[:1], bits(cmd_p)[:-1]])
    print(
        f"  {'measured, previous command':44} {packed(pc):7.1f} {varint_bytes(pc):7.1f} {packed(pc, True):8.1f}"
    )
    t = np.hstack([now, ra])
    tb = bits(t)
    lin = np.hstack([predictions(bits(now))["linear (format 4)"], tb[:, 1:] - tb[:, :1]])
    print(f"  {'tick + receive times, raw doubles':44} {packed(t):7.1f}")
    print(f"  {'tick + receive times, format 4':44} {packed(lin):7.1f} {varint_bytes(lin):7.1f}")


def channels(robot, ctrl, items, ticks: int) -> None:
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "s.mcap"
        rec = SessionRecorder(path, ctrl, robot_info(robot, None, None))
        rec._open(ctrl.config, floats(HOME), 0, 0.0)
        for k, item in enumerate(items):
            rec.on_tick(*item)
            while rec._queue:
                rec._write_item(rec._queue.popleft())
            if (k + 1) % BLOCK == 0:
                rec._write_stats()
        rec._closed = True
        rec._finish_file()
        total = path.stat().st_size
        packed_b: collections.Counter = collections.Counter()
        topics = {}
        with open(path, "rb") as f:
            for r in StreamReader(f, emit_chunks=True).records:
                if not isinstance(r, Chunk):
                    continue
                per = collections.defaultdict(list)
                for m in breakup_chunk(r):
                    if isinstance(m, Channel):
                        topics[m.id] = m.topic
                    elif isinstance(m, Message):
                        per[topics[m.channel_id]].append(m.data)
                for topic, msgs in per.items():
                    packed_b[topic] += len(_Z.compress(b"".join(msgs)))
    for topic, size in packed_b.most_common():
        print(f"  {topic:20} {size / ticks:7.1f}")
    rest = total - sum(packed_b.values())
    print(f"  {'MCAP records, index':20} {rest / ticks:7.1f}")
    print(f"  {'file':20} {total / ticks:7.1f}")


def main(ticks: int) -> None:
    robot = load_robot()
    print(
        f"# zstandard {zstandard.__version__}, load average at the start {os.getloadavg()[0]:.1f}"
    )
    print(f"# {ticks} ticks per session; B per tick, zstd level 1, blocks of {BLOCK} ticks")
    for moving in (True, False):
        ctrl, items, _ = session(robot, ticks, moving)
        print(f"{'moving' if moving else 'at rest'}: fields")
        fields(items)
        print(f"{'moving' if moving else 'at rest'}: channels of a format-4 file")
        channels(robot, ctrl, items, ticks)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=3000)
    main(parser.parse_args().ticks)
