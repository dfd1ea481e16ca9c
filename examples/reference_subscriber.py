"""Reference subscriber: print CRAM joint messages from Zenoh, using only zenoh and struct."""

import struct

import zenoh

HEADER = struct.Struct("<4sBBHIIQ")  # magic, version, kind, n, seq, flags, stamp [ns]


def decode(payload):
    """(kind, seq, flags, stamp_ns, position, velocity, last_command_seq), None if malformed."""
    if len(payload) < HEADER.size:
        return None
    magic, version, kind, n, seq, flags, stamp_ns = HEADER.unpack_from(payload)
    size = HEADER.size + 16 * n + (4 if kind == 2 else 0)
    if magic != b"CRAM" or version != 1 or kind not in (1, 2) or n == 0 or len(payload) != size:
        return None  # drop it, never apply it
    values = struct.unpack_from(f"<{2 * n}d", payload, HEADER.size)
    last = struct.unpack_from("<I", payload, size - 4)[0] if kind == 2 else None
    return kind, seq, flags, stamp_ns, values[:n], values[n:], last


def main(connect="tcp/127.0.0.1:7447", robot_id="cram", what="command", count=10):
    config = zenoh.Config()
    config.insert_json5("mode", '"peer"')
    config.insert_json5("connect/endpoints", f'["{connect}"]')
    config.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(config) as session:
        subscriber = session.declare_subscriber(f"cram/{robot_id}/joint/{what}")
        for _ in range(count):
            msg = decode(subscriber.recv().payload.to_bytes())
            if msg is not None:  # a malformed payload is dropped
                _, seq, flags, stamp_ns, q, dq, last = msg
                print(f"{what} seq={seq} flags={flags:#x} stamp={stamp_ns} q[0]={q[0]:.4f}", end="")
                print(f" dq[0]={dq[0]:.4f}" + ("" if last is None else f" last={last}"))


if __name__ == "__main__":
    main()
