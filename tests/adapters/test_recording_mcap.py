"""The recorder's fast path into the MCAP writer: the same file as the `mcap` library writes,
byte for byte, and files at the recorder's zstd level that read back whole."""

from __future__ import annotations

import io

import numpy as np
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from cram_teleop.adapters.recording_mcap import (
    MESSAGE_RECORD_BYTES,
    MessageAppender,
    RecordingWriter,
)

CHUNK_BYTES = 4096  # small, so that the session below closes chunks by size as well


def messages(seed: int = 0) -> list[tuple[int, int, bytes, int]]:
    """(channel key, log time [ns], data, sequence): three channels, sizes from 0 to 3 kB
    (some past the chunk size), times mostly rising with a few steps back."""
    rng = np.random.default_rng(seed)
    out, t = [], 1_700_000_000_000_000_000
    for k in range(600):
        t += int(rng.integers(-500_000, 2_000_000))  # steps back too: min/max must track
        size = int(rng.choice([0, 7, 120, 300, 3000, 5000], p=[0.05, 0.3, 0.3, 0.25, 0.08, 0.02]))
        data = rng.integers(0, 4, size, dtype=np.uint8).tobytes()  # compressible, like doubles
        out.append((k % 3, t, data, k))
    return out


def write(writer: Writer, add) -> bytes:
    """A session on `writer` (started on a BytesIO) with `add(channel, log, data, seq)`:
    an attachment, three channels, flushes every 50 messages, metadata, the summary."""
    writer.start(profile="", library="test")
    writer.add_attachment(5, 5, "a.txt", "text/plain", b"attached")
    schema = writer.register_schema("S", "protobuf", b"descriptor")
    channels = [writer.register_channel(f"/c{k}", "protobuf", schema) for k in range(3)]
    for k, (c, t, data, seq) in enumerate(messages()):
        add(channels[c], t, data, seq)
        if k % 50 == 49:
            writer.flush()
    writer.add_metadata("m", {"k": "v"})
    writer.finish()


def session_bytes(make_writer, fast: bool) -> bytes:
    stream = io.BytesIO()
    writer = make_writer(stream)
    if fast:
        appender = MessageAppender(writer)
        assert appender.fast
        write(writer, appender.add)
    else:
        write(writer, lambda c, t, d, s: writer.add_message(c, t, d, t, s))
    return stream.getvalue()


def library(stream) -> Writer:
    return Writer(stream, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)


def test_the_appender_writes_the_file_the_library_writes():
    """Statistics, chunk times, message indexes, chunk boundaries and summary: every byte."""
    assert session_bytes(library, fast=True) == session_bytes(library, fast=False)


def test_the_recording_writer_at_zstd_level_3_writes_the_library_s_file():
    """Its chunk finalisation is the library's (at the library's level 3, the same bytes);
    only the compressor it keeps and its level differ."""

    def level_3(stream) -> Writer:
        return RecordingWriter(stream, chunk_size=CHUNK_BYTES, zstd_level=3)

    assert session_bytes(level_3, fast=True) == session_bytes(library, fast=False)


def test_a_level_1_file_reads_back_every_message_in_order():
    def level_1(stream) -> Writer:
        return RecordingWriter(stream, chunk_size=CHUNK_BYTES, zstd_level=1)

    data = session_bytes(level_1, fast=True)
    reader = make_reader(io.BytesIO(data))
    got = [
        (m.log_time, m.data, m.sequence) for _, _, m in reader.iter_messages(log_time_order=False)
    ]
    want = [(t, d, s) for _, t, d, s in messages()]
    assert got == want
    summary = reader.get_summary()
    assert summary.statistics.message_count == len(want)
    assert summary.statistics.message_start_time == min(t for _, t, _, _ in messages())
    assert summary.statistics.message_end_time == max(t for _, t, _, _ in messages())
    assert {c.compression for c in summary.chunk_indexes} == {"zstd"}


def test_a_writer_without_chunks_gets_the_library_s_add_message():
    def unchunked(stream) -> Writer:
        return Writer(stream, use_chunking=False)

    stream = io.BytesIO()
    writer = unchunked(stream)
    appender = MessageAppender(writer)
    assert not appender.fast
    write(writer, appender.add)
    assert stream.getvalue() == session_bytes(unchunked, fast=False)


def test_the_record_size_is_the_mcap_message_record_around_its_data():
    """opcode (1) + record length (8) + channel id (2) + sequence (4) + log and publish
    times (8 + 8): the MCAP specification's message record."""
    assert MESSAGE_RECORD_BYTES == 1 + 8 + 2 + 4 + 8 + 8
