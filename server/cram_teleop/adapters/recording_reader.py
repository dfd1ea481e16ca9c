"""Reading a session recording back: `read_recording` (complete files, or files cut short by
a kill) and `iter_messages`. Format in `cram_teleop.adapters.recording_format`; version 1
and 2 files read alike (version 2 changed only the status schema's text); version 3's
protobuf messages (`cram_teleop.adapters.recording_channels`) are decoded with the schemas in
the file into the same dicts; version 4's ticks (the command only on status ticks, the time
and measured position predicted) are rebuilt in file order by
`recording_channels.TickDecoder`."""

from __future__ import annotations

import dataclasses
import json
import struct
from collections.abc import Iterator
from pathlib import Path

from mcap.exceptions import McapError
from mcap.records import Channel, Chunk, Footer, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

from cram_teleop.adapters import recording_channels, recording_proto
from cram_teleop.adapters.recording_format import FORMAT, FORMAT_VERSION, TOPICS, RecordingError

__all__ = ["RecordedTick", "Recording", "iter_messages", "read_recording"]


@dataclasses.dataclass
class RecordedTick:
    """One recorded tick: the decoded "inputs" and "command" of `/cram/tick`, and
    `/cram/status` (None on the ticks a version-3 or 4 file has no status for).

    Attributes:
        command: None on the ticks a version-4 file wrote no command for (all but its
            status ticks; replay recomputes it).
        commands_crc32: version 4, on the ticks with a command: the CRC-32 of the commands
            of every tick since the previous tick with a command, this one's included
            (`recording_channels.commands_crc32`); None otherwise.
    """

    tick: int
    now: float
    inputs: dict
    command: dict | None = None
    status: dict | None = None
    commands_crc32: int | None = None


@dataclasses.dataclass
class Recording:
    """A session read back.

    Attributes:
        path: the file.
        session: the `/cram/session` message.
        configs: the `/cram/config` messages, in order (the first is the initial one).
        ticks: the ticks, in tick order (versions 1 and 2: those with both a tick and a
            status message; version 3: every tick message, `status` on some).
        stats: the last `/cram/recorder` message, or None.
        truncated: the file ends before its footer (the writer was killed); everything up to
            the last complete chunk is here.
        messages: number of messages read.
        events: the `/cram/event` messages (safety transitions), in order; empty for files
            written before they were recorded.
        environments: the `/cram/environment` messages (``tick``, ``environment_version``,
            ``name``, ``urdf``: the environment in force from that tick on; null name and
            URDF: none), in order, the first at the start of the file; empty for files
            written before they were recorded.
    """

    path: Path
    session: dict
    configs: list[dict]
    ticks: list[RecordedTick]
    stats: dict | None
    truncated: bool
    messages: int
    events: list[dict] = dataclasses.field(default_factory=list)
    environments: list[dict] = dataclasses.field(default_factory=list)

    def missing_ticks(self) -> list[int]:
        """Tick numbers absent between the first and the last recorded tick."""
        if not self.ticks:
            return []
        have = {t.tick for t in self.ticks}
        return [k for k in range(self.ticks[0].tick, self.ticks[-1].tick + 1) if k not in have]


_READ_ERRORS = (McapError, EOFError, struct.error, ValueError, RuntimeError, OSError)


def _decoder(schema: Schema | None, topic: str):
    """A decoding function for a protobuf channel (None: one this reader does not know)."""
    if schema is None or schema.encoding != "protobuf":
        return None
    try:
        s = recording_proto.schema_from_descriptor_set(schema.data, schema.name)
    except recording_proto.ProtoError:
        return None
    if topic == TOPICS["tick"]:  # stateful: format 4 predicts from the ticks before
        return recording_channels.TickDecoder(s)
    if topic == TOPICS["status"]:
        return lambda data: recording_channels.status_from_proto(recording_proto.decode(s, data))
    return lambda data: recording_proto.decode(s, data)


def iter_messages(path: str | Path, state: dict | None = None) -> Iterator[tuple[str, int, dict]]:
    """(topic, log time [ns], decoded message) of every message, in file order: JSON, or
    protobuf decoded into the same dicts.

    Reads the file as a stream, chunk by chunk, checking each chunk's CRC, so a file whose
    writer was killed reads up to its last complete chunk. With `state` (a dict), sets
    `state["truncated"]` to whether the footer was missing or the tail damaged.
    """
    state = {} if state is None else state
    state["truncated"] = True
    channels: dict[int, Channel] = {}
    schemas: dict[int, Schema] = {}
    decoders: dict[int, object] = {}
    with open(path, "rb") as f:
        reader = StreamReader(f, emit_chunks=True, validate_crcs=False)
        records = reader.records
        while True:
            try:
                record = next(records)
                inner = (
                    breakup_chunk(record, validate_crc=True)
                    if isinstance(record, Chunk)
                    else [record]
                )
            except StopIteration:
                break
            except _READ_ERRORS:  # cut short or damaged: stop at the last whole record
                state["truncated"] = True
                return
            for r in inner:
                if isinstance(r, Channel):
                    channels[r.id] = r
                    if r.message_encoding == "protobuf":
                        decoders[r.id] = _decoder(schemas.get(r.schema_id), r.topic)
                elif isinstance(r, Message):
                    ch = channels.get(r.channel_id)
                    if ch is None:
                        continue
                    try:
                        if ch.message_encoding == "json":
                            msg = json.loads(r.data)
                        elif (decode := decoders.get(r.channel_id)) is not None:
                            msg = decode(r.data)
                        else:
                            continue
                    except ValueError:  # ProtoError is one
                        continue
                    yield ch.topic, r.log_time, msg
                elif isinstance(r, Footer):
                    state["truncated"] = False
                elif isinstance(r, Schema):
                    schemas[r.id] = r


def read_recording(path: str | Path) -> Recording:
    """Read a session file (complete, or cut short by a kill).

    Raises:
        RecordingError: not an MCAP file, or no CRAM session message in it.
    """
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"no such file: {path}")
    with open(path, "rb") as f:
        if f.read(8) != b"\x89MCAP0\r\n":
            raise RecordingError(f"{path}: not an MCAP file")
    state: dict = {}
    session = None
    configs: list[dict] = []
    events: list[dict] = []
    environments: list[dict] = []
    ticks: dict[int, RecordedTick] = {}
    stats = None
    n = 0
    rev = {v: k for k, v in TOPICS.items()}
    for topic, _, msg in iter_messages(path, state):
        n += 1
        key = rev.get(topic)
        if key == "session":
            session = msg
        elif key == "config":
            configs.append(msg)
        elif key == "tick":
            t = ticks.setdefault(msg["tick"], RecordedTick(msg["tick"], msg["now"], {}))
            t.now, t.inputs, t.command = msg["now"], msg["inputs"], msg["command"]
            t.commands_crc32 = msg.get("commands_crc32")
        elif key == "status":
            t = ticks.setdefault(msg["tick"], RecordedTick(msg["tick"], msg["time"], {}))
            t.status = msg
        elif key == "recorder":
            stats = msg
        elif key == "event":
            events.append(msg)
        elif key == "environment":
            environments.append(msg)
    if session is None or session.get("format") != FORMAT:
        raise RecordingError(f"{path}: no {FORMAT} session message (not a CRAM recording?)")
    if session.get("format_version", 0) > FORMAT_VERSION:
        raise RecordingError(
            f"{path}: format version {session['format_version']} is newer than this "
            f"software reads ({FORMAT_VERSION})"
        )
    # versions 1, 2: a tick is complete with both its messages (a kill can separate the two);
    # versions 3, 4: its tick message is the tick (a status is written only on some; version
    # 4: a command too); a status-only entry has empty inputs
    need_status = session.get("format_version", 0) < 3
    ordered = [
        ticks[k] for k in sorted(ticks) if ticks[k].inputs and (ticks[k].status or not need_status)
    ]
    return Recording(
        path, session, configs, ordered, stats, state["truncated"], n, events, environments
    )
