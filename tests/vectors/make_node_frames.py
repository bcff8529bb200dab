"""GENERATOR of ``tests/vectors/node_frames.json`` and of the firmware's protocol header.

Regenerate:  ``.venv/bin/python tests/vectors/make_node_frames.py``          (rewrites both)
Check:       ``.venv/bin/python tests/vectors/make_node_frames.py --check``  (exit 1 on a diff)

Writes, deterministically:

* ``tests/vectors/node_frames.json``: golden messages of the node ingest protocol 1.1
  (and 1.0 messages a 1.1 peer still takes)
  (docs/protocol.md). The bytes are packed **here, from the byte tables of the document**,
  with struct formats written out by hand (not from ``lidar_ips.protocol``'s layouts), so a
  test that the decoder gives the recorded fields checks the module against the document.
  The firmware's host tests (issue 17) read the same file: its encoder must produce the
  valid ``hex`` from the ``fields``, its decoder must reject the invalid ones.
* ``firmware/esp32/lib/x2node/include/x2node/protocol_constants.h`` from
  ``lidar_ips.protocol.c_header()``.

File layout: ``{"format", "protocol", "generated_by", "vectors": [...]}``; each vector is
``{"name", "why", "direction": "node_to_gateway" | "gateway_to_node", "hex", "expect"}``
with ``expect`` either ``{"type": "DATA" | "DATA_COMPACT" | "STATUS" | ..., "fields": {...}}``
(DATA and DATA_COMPACT: also
``payload_hex`` and ``payload_error``, the class ``check_payload`` raises or null) or
``{"error": class name, "code": ErrorCode value}``. ``max_frame_bytes`` (optional) is the
configured limit the decoder is called with.
"""

from __future__ import annotations

import json
import struct
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "server"))

from lidar_ips.protocol import c_header  # noqa: E402

JSON_PATH = Path(__file__).with_name("node_frames.json")
HEADER_PATH = ROOT / "firmware/esp32/lib/x2node/include/x2node/protocol_constants.h"

MAGIC = b"LI"
# Formats from docs/protocol.md's tables (common header "<2sBBBBH" first).
DATA_FMT = "<2sBBBBHIHHQHH"  # 28 bytes
COMPACT_FMT = "<2sBBBBHIHIH"  # 20 bytes (clock: u32 low + u16 high = 48 bits)
COMPACT_COUNTERS_FMT = "<HH"  # 4 more when flag bit 1 (COUNTERS) is set
STATUS_FMT = "<2sBBBBHQIIIIIIIIHHHbB24s"  # 80 bytes
HELLO_FMT = "<2sBBBBHIII"  # 20 bytes
WELCOME_FMT = "<2sBBBBHIIHHHH"  # 24 bytes
ACK_FMT = "<2sBBBBHII"  # 16 bytes
ERROR_FMT = "<2sBBBBHHHI"  # 16 bytes
ERRORS = {  # class -> ErrorCode
    "FrameMagicError": 1,
    "FrameTruncatedError": 2,
    "FrameTooLargeError": 3,
    "FrameVersionError": 4,
    "FrameLengthError": 5,
    "FrameFieldError": 6,
    "FramePayloadError": 7,
}


def x2_packet(ct: int, fsa_raw: int, lsa_raw: int, samples: list[int]) -> bytes:
    """An X2 scan packet (docs/protocol-x2.md): CS is the XOR of every other 16-bit word."""
    lsn = len(samples)
    fsa, lsa = (fsa_raw << 1) | 1, (lsa_raw << 1) | 1
    cs = 0x55AA ^ (ct | lsn << 8) ^ fsa ^ lsa
    for s in samples:
        cs ^= s
    return struct.pack(f"<2sBBHHH{lsn}H", b"\xaa\x55", ct, lsn, fsa, lsa, cs, *samples)


RING = x2_packet(0x3D, 0x0A00, 0x0A00, [0])  # ring start, 6.0 Hz reported, 12 bytes
ORDINARY = x2_packet(0x00, 0x0A40, 0x0B20, [4000 + 40 * i for i in range(8)])  # 26 bytes
FULL = x2_packet(0x00, 0x0B40, 0x0D00, [0 if i % 7 == 0 else 8000 + i for i in range(40)])


def data(
    seq: int,
    clock_us: int,
    payload: bytes,
    count: int,
    *,
    dropped: int = 0,
    uart: int = 0,
    flags: int = 0,
    major: int = 1,
    minor: int = 1,
    kind: int = 0x01,
    header_len: int = 28,
    payload_len: int | None = None,
) -> bytes:
    length = len(payload) if payload_len is None else payload_len
    head = struct.pack(
        DATA_FMT, MAGIC, major, minor, kind, flags, header_len, seq, length, count, clock_us,
        dropped, uart,
    )  # fmt: skip
    return head + payload


def compact(
    seq: int,
    clock_us: int,
    payload: bytes,
    *,
    dropped: int = 0,
    uart: int = 0,
    flags: int | None = None,
    minor: int = 1,
    header_len: int | None = None,
    payload_len: int | None = None,
    extra: bytes = b"",
) -> bytes:
    """DATA_COMPACT: the COUNTERS flag and its 4 bytes when a counter is not zero (unless
    ``flags``/``header_len`` say otherwise, for the invalid ones); ``extra``: a newer
    minor's header bytes."""
    counters = bool(dropped or uart)
    f = (0x02 if counters else 0) if flags is None else flags
    tail = struct.pack(COMPACT_COUNTERS_FMT, dropped, uart) if f & 0x02 else b""
    hl = 20 + len(tail) + len(extra) if header_len is None else header_len
    length = len(payload) if payload_len is None else payload_len
    head = struct.pack(
        COMPACT_FMT, MAGIC, 1, minor, 0x04, f, hl, seq, length, clock_us & 0xFFFFFFFF,
        clock_us >> 32,
    )  # fmt: skip
    return head + tail + extra + payload


def status(version: bytes = b"x2node 0.1.0", rssi: int = -61, minor: int = 1) -> bytes:
    return struct.pack(
        STATUS_FMT, MAGIC, 1, minor, 0x02, 0, 80, 3_600_000_123, 3600, 187_000, 150_000, 2, 5,
        17, 3, 1, 4, 601, 512, rssi, 1, version,
    )  # fmt: skip


STATUS_FIELDS = {
    "node_clock_us": 3_600_000_123,
    "uptime_s": 3600,
    "free_heap_bytes": 187_000,
    "min_free_heap_bytes": 150_000,
    "uart_overruns": 2,
    "uart_errors": 5,
    "dropped_packets": 17,
    "ring_dropped_frames": 3,
    "reconnects": 1,
    "ring_frames": 4,
    "scan_freq_centihz": 601,
    "motor_duty_permille": 512,
    "rssi_dbm": -61,
    "reset_reason": 1,
    "firmware_version": "x2node 0.1.0",
    "flags": 0,
    "minor": 1,
}


def hello(boot_id: int, oldest: int, nxt: int, minor: int = 1) -> bytes:
    return struct.pack(HELLO_FMT, MAGIC, 1, minor, 0x03, 0, 20, boot_id, oldest, nxt)


def welcome(boot_id: int, resume: int, max_bytes: int = 2048, minor: int = 1) -> bytes:
    return struct.pack(WELCOME_FMT, MAGIC, 1, minor, 0x81, 0, 24, boot_id, resume, max_bytes,
                       16, 250, 10)  # fmt: skip


def ack(boot_id: int, nxt: int) -> bytes:
    return struct.pack(ACK_FMT, MAGIC, 1, 1, 0x82, 0, 16, boot_id, nxt)


def error(code: int, reason: bytes, seq: int, reason_len: int | None = None) -> bytes:
    n = len(reason) if reason_len is None else reason_len
    return struct.pack(ERROR_FMT, MAGIC, 1, 1, 0x83, 0, 16, code, n, seq) + reason


def ok(kind: str, fields: dict[str, Any], **extra: Any) -> dict[str, Any]:
    return {"type": kind, "fields": fields, **extra}


def bad(cls: str) -> dict[str, Any]:
    return {"error": cls, "code": ERRORS[cls]}


def data_fields(seq: int, clock_us: int, count: int, **kw: int) -> dict[str, Any]:
    return {
        "seq": seq,
        "node_clock_us": clock_us,
        "packet_count": count,
        "dropped_packets": kw.get("dropped", 0),
        "uart_errors": kw.get("uart", 0),
        "flags": kw.get("flags", 0),
        "minor": kw.get("minor", 1),
    }


def compact_fields(seq: int, clock_us: int, **kw: int) -> dict[str, Any]:
    return {**data_fields(seq, clock_us, 0, **kw), "packet_count": None, "compact": True}


def vectors() -> list[dict[str, Any]]:
    two = RING + ORDINARY
    big = FULL * 22  # 1980 bytes: 2008 with the header, under the default 2048
    out: list[tuple[str, str, str, bytes, dict[str, Any], int | None]] = [
        ("data_one_packet", "the smallest useful frame: one 26-byte packet", "n",
         data(0, 1_000_000, ORDINARY, 1), ok("DATA", data_fields(0, 1_000_000, 1),
         payload_hex=ORDINARY.hex(" "), payload_error=None), None),
        ("data_ring_and_packet", "a ring-start packet then an ordinary one, counters set",
         "n", data(41, 2_000_123, two, 2, dropped=3, uart=1),
         ok("DATA", data_fields(41, 2_000_123, 2, dropped=3, uart=1),
            payload_hex=two.hex(" "), payload_error=None), None),
        ("data_resent_flag", "RESENT flag (bit 0) on a frame sent again after a reconnect",
         "n", data(7, 123_456_789_012, ORDINARY, 1, flags=1),
         ok("DATA", data_fields(7, 123_456_789_012, 1, flags=1),
            payload_hex=ORDINARY.hex(" "), payload_error=None), None),
        ("data_large_clock_and_seq", "u64 clock above 2^32 us and the last allowed seq",
         "n", data(0xFFFFFFFE, 0x0000_0123_4567_89AB, FULL, 1),
         ok("DATA", data_fields(0xFFFFFFFE, 0x0000_0123_4567_89AB, 1),
            payload_hex=FULL.hex(" "), payload_error=None), None),
        ("data_22_full_packets", "a frame near the default 2048-byte limit", "n",
         data(9, 5_000_000, big, 22), ok("DATA", data_fields(9, 5_000_000, 22),
         payload_hex=big.hex(" "), payload_error=None), None),
        ("data_future_minor", "minor 2 with 4 extra header bytes: skipped by header_len",
         "n", data(3, 10, ORDINARY, 1, minor=2, header_len=32)[:28] + b"\x01\x02\x03\x04"
         + ORDINARY, ok("DATA", data_fields(3, 10, 1, minor=2),
         payload_hex=ORDINARY.hex(" "), payload_error=None), None),
        ("data_payload_count_mismatch", "header says 2 packets, the payload holds 1 full "
         "and a 12-byte one that is really the first bytes of another: decodes, payload "
         "check fails", "n", data(5, 99, ORDINARY + ORDINARY[:12], 2),
         ok("DATA", data_fields(5, 99, 2), payload_hex=(ORDINARY + ORDINARY[:12]).hex(" "),
            payload_error="FramePayloadError"), None),
        ("data_payload_not_packets", "a payload that does not start with AA 55", "n",
         data(6, 99, b"\x00" * 12, 1), ok("DATA", data_fields(6, 99, 1),
         payload_hex=("00 " * 12).strip(), payload_error="FramePayloadError"), None),
        ("data_v1_0", "a 1.0 node's DATA frame (minor 0): a 1.1 gateway takes it", "n",
         data(12, 3_000_000, two, 2, minor=0), ok("DATA", data_fields(12, 3_000_000, 2,
         minor=0), payload_hex=two.hex(" "), payload_error=None), None),
        ("compact_one_packet", "DATA_COMPACT: 20-byte header, no counters (nearly every "
         "frame of a 1.1 node)", "n", compact(0, 1_000_000, ORDINARY),
         ok("DATA_COMPACT", compact_fields(0, 1_000_000), payload_hex=ORDINARY.hex(" "),
            payload_error=None), None),
        ("compact_counters", "DATA_COMPACT with the COUNTERS flag: 3 dropped packets and 1 "
         "UART error in 4 more header bytes", "n", compact(41, 2_000_123, two, dropped=3,
         uart=1), ok("DATA_COMPACT", compact_fields(41, 2_000_123, dropped=3, uart=1),
         payload_hex=two.hex(" "), payload_error=None), None),
        ("compact_resent_large_clock", "DATA_COMPACT resent (RESENT flag), clock above 2^32 "
         "us, the last allowed seq", "n", compact(0xFFFFFFFE, 0x0000_0123_4567_89AB, FULL,
         flags=1), ok("DATA_COMPACT", compact_fields(0xFFFFFFFE, 0x0000_0123_4567_89AB,
         flags=1), payload_hex=FULL.hex(" "), payload_error=None), None),
        ("compact_future_minor", "minor 2 DATA_COMPACT with 4 extra header bytes after the "
         "counters: skipped by header_len", "n", compact(3, 10, ORDINARY, uart=2, minor=2,
         extra=b"\x01\x02\x03\x04"), ok("DATA_COMPACT", compact_fields(3, 10, uart=2,
         minor=2), payload_hex=ORDINARY.hex(" "), payload_error=None), None),
        ("compact_payload_not_packets", "a DATA_COMPACT payload that does not start with "
         "AA 55: decodes, payload check fails", "n", compact(6, 99, b"\x00" * 12),
         ok("DATA_COMPACT", compact_fields(6, 99), payload_hex=("00 " * 12).strip(),
            payload_error="FramePayloadError"), None),
        ("status", "a STATUS frame", "n", status(), ok("STATUS", STATUS_FIELDS), None),
        ("hello_first_boot", "HELLO of a node that just booted", "n",
         hello(0xC0FFEE01, 0, 0), ok("HELLO", {"boot_id": 0xC0FFEE01, "oldest_seq": 0,
         "next_seq": 0, "flags": 0, "minor": 1}), None),
        ("hello_v1_0", "HELLO of a 1.0 node: the gateway answers with a 1.0 WELCOME", "n",
         hello(0xC0FFEE02, 0, 0, minor=0), ok("HELLO", {"boot_id": 0xC0FFEE02,
         "oldest_seq": 0, "next_seq": 0, "flags": 0, "minor": 0}), None),
        ("hello_with_ring", "HELLO after an outage: frames 1200..1449 still in the ring", "n",
         hello(0xC0FFEE01, 1200, 1450), ok("HELLO", {"boot_id": 0xC0FFEE01,
         "oldest_seq": 1200, "next_seq": 1450, "flags": 0, "minor": 1}), None),
        ("welcome", "the gateway's reply: resume at 1300, default limits", "g",
         welcome(0xC0FFEE01, 1300), ok("WELCOME", {"boot_id": 0xC0FFEE01,
         "resume_seq": 1300, "max_frame_bytes": 2048, "ack_every_frames": 16,
         "ack_interval_ms": 250, "status_interval_s": 10, "flags": 0, "minor": 1}), None),
        ("welcome_v1_0", "a 1.0 gateway's WELCOME: the node sends DATA, not DATA_COMPACT",
         "g", welcome(0xC0FFEE01, 0, minor=0), ok("WELCOME", {"boot_id": 0xC0FFEE01,
         "resume_seq": 0, "max_frame_bytes": 2048, "ack_every_frames": 16,
         "ack_interval_ms": 250, "status_interval_s": 10, "flags": 0, "minor": 0}), None),
        ("ack", "cumulative ACK: frames below 1316 are done", "g", ack(0xC0FFEE01, 1316),
         ok("ACK", {"boot_id": 0xC0FFEE01, "next_seq": 1316, "flags": 0, "minor": 1}), None),
        ("error", "ERROR about frame 77", "g", error(1, b"bad magic 0000 (want 4c49)", 77),
         ok("ERROR", {"code": 1, "reason": "bad magic 0000 (want 4c49)", "seq": 77,
         "flags": 0, "minor": 1}), None),
        # ---- invalid node -> gateway
        ("bad_magic", "first two bytes not 'LI'", "n",
         b"XX" + data(0, 0, ORDINARY, 1)[2:], bad("FrameMagicError"), None),
        ("bad_magic_x2_bytes", "raw X2 bytes sent without a header", "n", ORDINARY,
         bad("FrameMagicError"), None),
        ("empty", "an empty message", "n", b"", bad("FrameTruncatedError"), None),
        ("truncated_common", "5 bytes: shorter than the common header", "n",
         data(0, 0, ORDINARY, 1)[:5], bad("FrameTruncatedError"), None),
        ("truncated_header", "20 of the 28 header bytes", "n", data(0, 0, ORDINARY, 1)[:20],
         bad("FrameTruncatedError"), None),
        ("truncated_payload", "payload_len 26, 25 bytes follow", "n",
         data(0, 0, ORDINARY, 1)[:-1], bad("FrameTruncatedError"), None),
        ("trailing_bytes", "two bytes after the declared payload", "n",
         data(0, 0, ORDINARY, 1) + b"\x00\x00", bad("FrameLengthError"), None),
        ("header_len_wrong", "header_len 30 in a 1.1 DATA frame", "n",
         data(0, 0, ORDINARY, 1, header_len=30), bad("FrameLengthError"), None),
        ("header_len_short_future", "minor 2 cannot shrink the header", "n",
         data(0, 0, ORDINARY, 1, minor=2, header_len=24), bad("FrameLengthError"), None),
        ("compact_header_len_wrong", "DATA_COMPACT header_len 24 without the COUNTERS flag",
         "n", compact(0, 0, ORDINARY, header_len=24), bad("FrameLengthError"), None),
        ("compact_counters_short", "DATA_COMPACT with the COUNTERS flag but header_len 20",
         "n", compact(0, 0, ORDINARY, flags=0x02, header_len=20)[:20] + ORDINARY,
         bad("FrameLengthError"), None),
        ("compact_truncated_payload", "DATA_COMPACT payload_len 26, 25 bytes follow", "n",
         compact(0, 0, ORDINARY)[:-1], bad("FrameTruncatedError"), None),
        ("compact_reserved_flag", "flag bit 2 set in a 1.1 DATA_COMPACT frame", "n",
         compact(0, 0, ORDINARY, flags=0x04), bad("FrameFieldError"), None),
        ("compact_empty_payload", "DATA_COMPACT without a packet", "n", compact(0, 0, b""),
         bad("FrameFieldError"), None),
        ("compact_seq_no_seq", "DATA_COMPACT seq 0xFFFFFFFF is reserved", "n",
         compact(0xFFFFFFFF, 0, ORDINARY), bad("FrameFieldError"), None),
        ("major_2", "major version 2", "n", data(0, 0, ORDINARY, 1, major=2),
         bad("FrameVersionError"), None),
        ("major_0", "major version 0", "n", data(0, 0, ORDINARY, 1, major=0),
         bad("FrameVersionError"), None),
        ("too_large", "2008-byte frame against a configured 1024-byte limit", "n",
         data(9, 5_000_000, big, 22), bad("FrameTooLargeError"), 1024),
        ("too_large_protocol", "8218 bytes: over the protocol's ceiling", "n",
         data(0, 0, FULL * 91, 91), bad("FrameTooLargeError"),
         None),
        ("unknown_type", "type 0x05", "n", data(0, 0, ORDINARY, 1, kind=0x05),
         bad("FrameFieldError"), None),
        ("wrong_direction", "an ACK sent by a node", "n", ack(1, 1), bad("FrameFieldError"),
         None),
        ("reserved_flag", "flag bit 1 (COUNTERS, DATA_COMPACT only) set in a DATA frame", "n",
         data(0, 0, ORDINARY, 1, flags=0x02), bad("FrameFieldError"), None),
        ("zero_packets", "packet_count 0", "n", data(0, 0, ORDINARY, 0),
         bad("FrameFieldError"), None),
        ("too_many_packets", "packet_count 3 in 26 bytes (at least 12 each)", "n",
         data(0, 0, ORDINARY, 3), bad("FrameFieldError"), None),
        ("empty_payload", "no payload", "n", data(0, 0, b"", 1), bad("FrameFieldError"), None),
        ("seq_no_seq", "seq 0xFFFFFFFF is reserved", "n", data(0xFFFFFFFF, 0, ORDINARY, 1),
         bad("FrameFieldError"), None),
        ("status_bad_version_text", "firmware_version with a control byte", "n",
         status(b"x2node\x01"), bad("FrameFieldError"), None),
        ("status_text_after_nul", "firmware_version with text after its NUL padding", "n",
         status(b"x2\x00node"), bad("FrameFieldError"), None),
        ("hello_boot_zero", "boot_id 0 is not allowed", "n", hello(0, 0, 0),
         bad("FrameFieldError"), None),
        ("hello_oldest_after_next", "oldest_seq after next_seq", "n", hello(5, 10, 9),
         bad("FrameFieldError"), None),
        # ---- invalid gateway -> node
        ("welcome_limit_too_small", "max_frame_bytes 100 < 118 (one full packet)", "g",
         welcome(1, 0, 100), bad("FrameFieldError"), None),
        ("error_bad_utf8", "ERROR reason that is not UTF-8", "g", error(2, b"\xff\xfe", 0),
         bad("FrameFieldError"), None),
        ("error_reason_truncated", "reason_len 10, 4 bytes follow", "g",
         error(2, b"oops", 0, reason_len=10), bad("FrameTruncatedError"), None),
        ("gateway_data", "a DATA frame sent by the gateway", "g", data(0, 0, ORDINARY, 1),
         bad("FrameFieldError"), None),
    ]  # fmt: skip
    result = []
    for name, why, direction, raw, expect, limit in out:
        v: dict[str, Any] = {
            "name": name,
            "why": why,
            "direction": "node_to_gateway" if direction == "n" else "gateway_to_node",
            "hex": raw.hex(" "),
            "expect": expect,
        }
        if limit is not None:
            v["max_frame_bytes"] = limit
        result.append(v)
    return result


def render() -> str:
    doc = {
        "format": "lidar-ips node frames 1",
        "protocol": "1.1",
        "generated_by": "tests/vectors/make_node_frames.py (do not edit; regenerate)",
        "vectors": vectors(),
    }
    return json.dumps(doc, indent=1) + "\n"


def main(argv: list[str]) -> int:
    outputs = {JSON_PATH: render(), HEADER_PATH: c_header()}
    if "--check" in argv:
        stale = [p for p, text in outputs.items() if not p.exists() or p.read_text() != text]
        for p in stale:
            print(f"{p.relative_to(ROOT)} is stale: run tests/vectors/make_node_frames.py")
        return 1 if stale else 0
    for p, text in outputs.items():
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text, encoding="utf-8")
        print(f"wrote {p.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
