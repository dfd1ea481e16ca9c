"""The recorder's per-message path into an `mcap.writer.Writer`, without its per-field Python.

`Writer.add_message` builds a `Message` record object and writes it field by field (five
``struct.pack`` calls and a seek back for the length), and `MessageIndex.write` packs each
index entry's two integers one at a time: about half of what a recorded tick cost. A
`MessageAppender` does the same bookkeeping on the writer's own state (its statistics, the
chunk being built, the chunk's message index) and writes each message record with one
``struct.pack``; the chunk's message indexes are written with one ``pack`` each. The file is
the same, byte for byte (tests/adapters/test_recording_mcap.py writes one both ways).

`RecordingWriter` is the library's `Writer` whose zstd chunks are compressed at a level of
its choice, with one compressor kept for the writer (the library compresses at zstd's
default level 3 with a new context per chunk): level 1 costs about half the CPU of level 3
for files about 1 % larger (docs/benchmarks.md, "Recording").

The writer's state is private to the `mcap` library (name-mangled attributes of
``mcap-python`` 1.x). A writer without them (another version, chunking off) gets the
library's own `Writer.add_message`: slower, never wrong; `RecordingWriter` checks them when
it is built and raises if they are missing (`recording_mcap_available`).
"""

from __future__ import annotations

import itertools
import struct
import zlib
from collections.abc import Callable

import zstandard
from mcap._chunk_builder import ChunkBuilder
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import Chunk, ChunkIndex, MessageIndex, Statistics
from mcap.writer import CompressionType, IndexType, Writer

__all__ = [
    "DEFAULT_ZSTD_LEVEL",
    "MESSAGE_RECORD_BYTES",
    "MessageAppender",
    "RecordingWriter",
    "new_writer",
]

DEFAULT_ZSTD_LEVEL = 1
"""The recorder's zstd level (bench/bench_recorder.py, docs/benchmarks.md: level 3, the
library's, packs a moving arm's ticks 1 % smaller for twice the CPU)."""

_MESSAGE = struct.Struct("<BQHIQQ")
"""opcode, record length, channel id, sequence (u32), log time, publish time (u64) [ns]."""
_MESSAGE_FIXED = 22  # channel id, sequence, log and publish time: the record before the data
MESSAGE_RECORD_BYTES = _MESSAGE.size
"""Bytes a message record takes around its data (31)."""


class _MessageIndex(MessageIndex):
    """`MessageIndex` whose records are packed in one call (the same bytes)."""

    def write(self, stream: RecordBuilder) -> None:
        records = self.records
        stream.start_record(Opcode.MESSAGE_INDEX)
        stream.write2(self.channel_id)
        stream.write4(len(records) * 16)
        stream.write(struct.pack(f"<{2 * len(records)}Q", *itertools.chain.from_iterable(records)))
        stream.finish_record()


def _internals(writer: Writer):
    """(statistics, chunk builder, chunk size, finalize-chunk) of `writer`, or None."""
    try:
        stats = writer._Writer__statistics
        chunk = writer._Writer__chunk_builder
        size = writer._Writer__chunk_size
        finalize = writer._Writer__finalize_chunk
    except AttributeError:
        return None
    if not (
        isinstance(stats, Statistics)
        and type(chunk) is ChunkBuilder
        and isinstance(getattr(chunk, "record_writer", None), RecordBuilder)
        and hasattr(chunk.record_writer, "_buffer")
        and isinstance(size, int)
    ):
        return None
    return stats, chunk, size, finalize


class MessageAppender:
    """`add(channel_id, log_ns, data, sequence)`: `writer.add_message` with the publish time
    equal to the log time, and the same file.

    Args:
        writer: a started `Writer` with chunking on (else `add` is its `add_message`).

    Attributes:
        fast: whether `add` takes the fast path (False: the library's `add_message`).
    """

    def __init__(self, writer: Writer) -> None:
        parts = _internals(writer)
        self.fast = parts is not None
        if parts is None:
            self.add: Callable[[int, int, bytes, int], None] = lambda c, t, d, s: (
                writer.add_message(c, t, d, t, s)
            )
            return
        stats, chunk, chunk_size, finalize = parts
        pack = _MESSAGE.pack
        counts = stats.channel_message_counts
        indices = chunk.message_indices
        opcode = int(Opcode.MESSAGE)

        def add(channel_id: int, log_ns: int, data: bytes, sequence: int) -> None:
            # Writer.add_message: the file's statistics
            if stats.message_count == 0 or log_ns < stats.message_start_time:
                stats.message_start_time = log_ns
            if log_ns > stats.message_end_time:
                stats.message_end_time = log_ns
            counts[channel_id] += 1
            stats.message_count += 1
            # ChunkBuilder.add_message: the chunk's times and message index
            if chunk.num_messages == 0 or log_ns < chunk.message_start_time:
                chunk.message_start_time = log_ns
            if log_ns > chunk.message_end_time:
                chunk.message_end_time = log_ns
            buf = chunk.record_writer._buffer  # replaced by each chunk's end()
            offset = buf.tell()
            index = indices.get(channel_id)
            if index is None:
                index = indices[channel_id] = _MessageIndex(channel_id=channel_id, records=[])
            index.records.append((log_ns, offset))
            chunk.num_messages += 1
            # Message.write, in one pack
            buf.write(
                pack(opcode, _MESSAGE_FIXED + len(data), channel_id, sequence, log_ns, log_ns)
            )
            buf.write(data)
            if buf.tell() > chunk_size:  # Writer.__maybe_finalize_chunk
                finalize()

        self.add = add


class RecordingWriter(Writer):
    """`mcap.writer.Writer` with zstd chunks compressed at `zstd_level` by one compressor.

    Args:
        output: the stream to write to.
        zstd_level: zstd's compression level (the library's is 3).
        **kwargs: `Writer`'s (``compression`` is ZSTD).

    Raises:
        RuntimeError: this `mcap` version keeps its state elsewhere (see the module doc).
    """

    def __init__(self, output, *, zstd_level: int = DEFAULT_ZSTD_LEVEL, **kwargs) -> None:
        super().__init__(output, compression=CompressionType.ZSTD, **kwargs)
        if _internals(self) is None or not hasattr(self, "_Writer__chunk_indices"):
            raise RuntimeError("this mcap version's Writer has another layout")
        self._zstd = zstandard.ZstdCompressor(level=zstd_level)

    def _Writer__finalize_chunk(self) -> None:  # overrides the library's (name-mangled)
        """`Writer.__finalize_chunk` (mcap-python 1.x) with this writer's compressor."""
        builder = self._Writer__chunk_builder
        if not builder or builder.num_messages == 0:
            return
        self._Writer__statistics.chunk_count += 1
        chunk_data = builder.end()
        compressed = self._zstd.compress(chunk_data)
        chunk = Chunk(
            compression="zstd",
            data=compressed,
            message_start_time=builder.message_start_time,
            message_end_time=builder.message_end_time,
            uncompressed_crc=zlib.crc32(chunk_data) if self._Writer__enable_crcs else 0,
            uncompressed_size=len(chunk_data),
        )
        records, stream = self._Writer__record_builder, self._Writer__stream
        self._Writer__flush()
        chunk_start_offset = stream.tell()
        chunk.write(records)
        index = ChunkIndex(
            message_start_time=chunk.message_start_time,
            message_end_time=chunk.message_end_time,
            chunk_start_offset=chunk_start_offset,
            chunk_length=records.count,
            message_index_offsets={},
            message_index_length=0,
            compression=chunk.compression,
            compressed_size=len(compressed),
            uncompressed_size=chunk.uncompressed_size,
        )
        self._Writer__flush()
        message_index_start = stream.tell()
        if self._Writer__index_types & IndexType.MESSAGE:
            for channel_id, message_index in builder.message_indices.items():
                index.message_index_offsets[channel_id] = message_index_start + records.count
                message_index.write(records)
        index.message_index_length = records.count
        self._Writer__flush()
        self._Writer__chunk_indices.append(index)
        builder.reset()


def new_writer(stream, chunk_bytes: int, *, protobuf: bool) -> Writer:
    """The recorder's writer on `stream`. Format 3 (`protobuf`): zstd (the mcap library's
    own dependency) at `DEFAULT_ZSTD_LEVEL`, which packs its doubles about a third smaller
    than LZ4 for about the same CPU (docs/benchmarks.md, "Recording"), by a
    `RecordingWriter` (the library's own zstd with another `mcap` version); format 2: LZ4
    when installed, else zstd."""
    if protobuf:
        try:
            return RecordingWriter(stream, chunk_size=chunk_bytes)
        except RuntimeError:
            return Writer(stream, chunk_size=chunk_bytes, compression=CompressionType.ZSTD)
    try:
        import lz4.frame  # noqa: F401
    except ImportError:
        return Writer(stream, chunk_size=chunk_bytes, compression=CompressionType.ZSTD)
    return Writer(stream, chunk_size=chunk_bytes, compression=CompressionType.LZ4)
