"""The timed capture format ``.x2t``: records to and from bytes (pure; file I/O is in ingest).

A capture is a sequence of records, with no file header::

    uint64 LE  t_us     acquisition time of the first sample of the first packet that
                        starts in this record, node clock, microseconds from capture start
    uint16 LE  n        byte count of the payload (0..65535)
    n bytes    payload  raw X2 bytes exactly as they came off the UART

Raw ``.bin`` dumps have no records; they are read with the nominal time base (sample n of
the ordinary packets at n / 3000 s). See ``docs/capture-format.md``.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field

from lidar_ips.errors import CaptureError, CaptureTruncatedError

RECORD_HEADER = struct.Struct("<QH")
RECORD_HEADER_BYTES = RECORD_HEADER.size  # 10
MAX_PAYLOAD_BYTES = 0xFFFF


@dataclass(frozen=True)
class Record:
    t_us: int
    payload: bytes


def encode_record(t_us: int, payload: bytes) -> bytes:
    """Bytes of one record; ``CaptureError`` for a negative time or an oversize payload."""
    if t_us < 0 or t_us >= 1 << 64:
        raise CaptureError(f"record time {t_us} us outside 0..2**64-1")
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise CaptureError(f"record payload {len(payload)} bytes > {MAX_PAYLOAD_BYTES}")
    return RECORD_HEADER.pack(t_us, len(payload)) + bytes(payload)


def encode_records(records: Iterable[Record | tuple[int, bytes]]) -> bytes:
    out = bytearray()
    for r in records:
        t_us, payload = (r.t_us, r.payload) if isinstance(r, Record) else r
        out += encode_record(t_us, payload)
    return bytes(out)


@dataclass
class RecordParser:
    """Streaming record parser: feed file bytes in any chunks, get whole records.

    ``finish()`` raises ``CaptureTruncatedError`` when the data ends inside a record; the
    records before it have already been returned, so nothing intact is lost.
    """

    records_read: int = 0
    bytes_read: int = 0
    _buf: bytearray = field(default_factory=bytearray)

    def feed(self, data: bytes) -> list[Record]:
        self._buf += data
        out: list[Record] = []
        pos = 0
        n = len(self._buf)
        while n - pos >= RECORD_HEADER_BYTES:
            t_us, size = RECORD_HEADER.unpack_from(self._buf, pos)
            end = pos + RECORD_HEADER_BYTES + size
            if end > n:
                break
            out.append(Record(t_us, bytes(self._buf[pos + RECORD_HEADER_BYTES : end])))
            pos = end
        del self._buf[:pos]
        self.bytes_read += pos
        self.records_read += len(out)
        return out

    def finish(self) -> None:
        if self._buf:
            raise CaptureTruncatedError(
                f"capture ends inside a record: {len(self._buf)} stray bytes at offset "
                f"{self.bytes_read} after {self.records_read} intact records",
                records_read=self.records_read,
                byte_offset=self.bytes_read,
            )


def decode_records(data: bytes) -> Iterator[Record]:
    """All records of a complete capture held in memory (raises at a damaged tail)."""
    parser = RecordParser()
    yield from parser.feed(data)
    parser.finish()
