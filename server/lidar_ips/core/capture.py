"""The timed capture format ``.x2t``: records to and from bytes (pure; file I/O is in ingest).

A capture is a sequence of records, with no file header::

    uint64 LE  t_us     acquisition time of the first sample of the first packet that
                        starts in this record, node clock, microseconds from capture start
    uint16 LE  n        byte count of the payload (0..65535)
    n bytes    payload  raw X2 bytes exactly as they came off the UART

Raw ``.bin`` dumps have no records; they are read with the nominal time base (sample n of
the ordinary packets at n / 3000 s). See ``docs/capture-format.md``.

Record times are checked (:class:`RecordClock`) before a decoder anchors sample times to
them: one flipped bit of a ``t_us`` must not stretch a 10 s capture to 12 days.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from lidar_ips.errors import CaptureError, CaptureTruncatedError

RECORD_HEADER = struct.Struct("<QH")
RECORD_HEADER_BYTES = RECORD_HEADER.size  # 10
MAX_PAYLOAD_BYTES = 0xFFFF

MIN_STREAM_BYTES_PER_S = 3000.0
"""Bound of the X2's data rate for judging record times (bytes per second of acquisition).
Every sample of a scan packet is a 2-byte word and takes one slot of the nominal 3000 Hz
ranging clock (docs/protocol-x2.md), so ``n`` bytes of stream carry at most ``n / 2``
samples, ``n / 6000`` s of acquisition; headers, ring-start packets (no slot), rejected
packets and garbage only add bytes. The margin of 2 (``n / 3000`` s) covers a ranging clock
slower than nominal and a line that idles between packets (it is ~60 % busy at 115200 baud):
a record stamped later than that after the previous one is not believed."""
MAX_PACKET_SPAN_BYTES = 90
"""A record's time is the time of the first packet that *starts* in it, up to one packet
(10 + 2 x 40 bytes) into the record: the bytes between two records' anchors are the first
one's payload plus up to this."""
TIME_SLACK_US = 100_000
"""Stamping error allowed on top of the byte bound: host stamps of a ``--serial`` recording
run 10-30 ms late with a few ms of jitter (``ingest/serial_source.py``), the simulator's 1 ms."""


def max_advance_us(n_bytes: int) -> int:
    """Largest plausible advance (us) of the record clock over ``n_bytes`` of X2 stream:
    ``(n_bytes + 90) / 3000 B/s + 0.1 s`` (:data:`MIN_STREAM_BYTES_PER_S`)."""
    return int((n_bytes + MAX_PACKET_SPAN_BYTES) * 1e6 / MIN_STREAM_BYTES_PER_S) + TIME_SLACK_US


@dataclass
class RecordClock:
    """Which record times to believe: a plausibility check of ``t_us`` against the bytes.

    Feed it, in stream order, :meth:`check` at the start of every timed record and
    :meth:`add_bytes` for every byte of the stream (timed or not). The clock starts at 0
    (``t_us`` counts from the start of the capture). A record time is *plausible* when it
    is not earlier than the last believed one and not later than it by more than
    :func:`max_advance_us` of the bytes since that record began. Otherwise:

    * a time that goes back is rejected (writers never decrease; a corrupt length or a
      flipped bit);
    * a time that jumps forward is held as a *suspect* and rejected too, unless the next
      timed record is plausible after it and not after the last believed one: then the
      stream really paused (a cable unplugged, the X2 power-cycled), the jump is a
      ``gap`` and the next record is believed. One flipped bit thus costs the anchor of one
      record (its samples take the nominal 3000 Hz time base), never the rest of the
      capture; a real pause costs one record's anchor too.

    ``free_start``: believe the first record's time whatever it is. A live node's clock
    counts from its boot, not from 0 (the gateway's streams); a capture file's starts at 0,
    and there a corrupt first time must not become the reference for the rest.

    ``check`` returns the time to anchor to, or None (use the nominal time base). Counters:
    ``rejected_back``, ``rejected_jump``, ``gaps``; ``first_rejection`` describes the first
    rejected time (record index, times) for messages. O(1) per call.
    """

    rejected_back: int = 0
    rejected_jump: int = 0
    gaps: int = 0
    first_rejection: str | None = None
    records: int = 0
    free_start: bool = False
    _base_t: int = 0
    _since_base: int = 0
    _suspect_t: int | None = None
    _since_suspect: int = 0

    @property
    def rejected(self) -> int:
        """Record times not used: went back, or jumped forward unconfirmed."""
        return self.rejected_back + self.rejected_jump

    def add_bytes(self, n: int) -> None:
        self._since_base += n
        if self._suspect_t is not None:
            self._since_suspect += n

    def check(self, t_us: int) -> int | None:
        index = self.records
        self.records += 1
        if index == 0 and self.free_start:
            return self._believe(t_us)
        if self._suspect_t is not None:
            suspect, since = self._suspect_t, self._since_suspect
            self._suspect_t = None
            if suspect <= t_us <= suspect + max_advance_us(since) and not self._plausible(t_us):
                self.gaps += 1  # the stream paused: the suspect's jump was real
                return self._believe(t_us)
            self._reject_jump(index - 1, suspect)
        if self._plausible(t_us):
            return self._believe(t_us)
        if t_us < self._base_t:
            self.rejected_back += 1
            self._note(index, t_us, "goes back")
        else:
            self._suspect_t, self._since_suspect = t_us, 0
        return None

    def finish(self) -> None:
        """End of stream: a suspect left unconfirmed is a rejected time."""
        if self._suspect_t is not None:
            self._reject_jump(self.records - 1, self._suspect_t)
            self._suspect_t = None

    def describe(self) -> str | None:
        """One line on the rejected times, or None when every time was believed."""
        if not self.rejected:
            return None
        return (
            f"{self.rejected} record time(s) rejected as implausible "
            f"({self.rejected_back} going back, {self.rejected_jump} jumping forward beyond "
            f"the X2's data rate; those records use the nominal 3000 Hz time base); first: "
            f"{self.first_rejection}"
        )

    def _plausible(self, t_us: int) -> bool:
        return self._base_t <= t_us <= self._base_t + max_advance_us(self._since_base)

    def _believe(self, t_us: int) -> int:
        self._base_t, self._since_base = t_us, 0
        return t_us

    def _reject_jump(self, index: int, t_us: int) -> None:
        self.rejected_jump += 1
        self._note(index, t_us, "jumps forward")

    def _note(self, index: int, t_us: int, what: str) -> None:
        if self.first_rejection is None:
            self.first_rejection = (
                f"record {index} at {t_us} us {what} from {self._base_t} us "
                f"({self._since_base} bytes later)"
            )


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


class Frame(NamedTuple):
    """What :class:`RecordParser` yields: a record's ``(t_us, payload)``, or with ``t_us``
    None the bytes skipped while the record framing was lost (passed on untimed: they still
    hold X2 packets, which the decoder finds and times on the nominal base)."""

    t_us: int | None
    payload: bytes


@dataclass
class RecordParser:
    """Streaming record parser: feed file bytes in any chunks, get whole records.

    ``finish()`` raises ``CaptureTruncatedError`` when the data ends inside a record; the
    records before it have already been returned, so nothing intact is lost.

    With ``resync=True`` (what :class:`lidar_ips.ingest.file_source.FileSource` uses) the
    parser survives a corrupt length field instead: a ``.x2t`` has no sync marks, but record
    times are checked against the bytes (:func:`max_advance_us`). A record whose time is
    implausible *and* whose successor's time is plausible neither after the last believed
    time nor after its own is a lost framing (a flipped ``t_us`` alone leaves the next record
    plausible: the framing is kept and only that time is doubted, by the decoder's
    :class:`RecordClock`). From there the parser scans byte by byte for a header whose time
    is plausible and whose successor (or the end of the file) follows it plausibly, and hands
    the bytes in between on untimed (:class:`Frame` with ``t_us`` None). Use
    :meth:`feed_frames` / :meth:`finish_frames`; ``resyncs`` counts the losses,
    ``resync_bytes`` the bytes passed on untimed, ``first_resync`` describes the first.
    Results do not depend on how the input is cut into chunks, and the work is O(1) per byte
    (the scan is vectorised; at most two records are held back for the look-ahead).
    """

    resync: bool = False
    records_read: int = 0
    bytes_read: int = 0
    resyncs: int = 0
    resync_bytes: int = 0
    first_resync: str | None = None
    truncated: str | None = None
    """Resync mode: why the input ended inside a record (None when it did not)."""
    _buf: bytearray = field(default_factory=bytearray)
    _lost: bool = False
    _wait_for: int = 0  # buffered bytes a pending verdict needs (0: none pending)
    _base_t: int = 0
    _since_base: int = 0  # payload bytes since the believed record began

    def feed(self, data: bytes) -> list[Record]:
        """Plain framing (``resync=False``): the whole records completed by ``data``."""
        if self.resync:
            raise CaptureError("RecordParser(resync=True) yields frames: use feed_frames")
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

    # ------------------------------------------------------------------ resync mode

    def feed_frames(self, data: bytes) -> list[Frame]:
        """Resync mode: the frames ``data`` completes (records, and untimed skipped bytes)."""
        self._buf += data
        if len(self._buf) < self._wait_for:
            return []  # the pending verdict needs more bytes: do not scan again
        return self._frames(final=False)

    def finish_frames(self) -> list[Frame]:
        """Resync mode, end of input: the last frames. When the data ends inside a record,
        its bytes are the last frame (untimed) and :attr:`truncated` says so; nothing raises."""
        return self._frames(final=True)

    def _frames(self, final: bool) -> list[Frame]:
        buf = self._buf
        n = len(buf)
        out: list[Frame] = []
        pos = 0
        self._wait_for = 0
        while pos < n:
            if self._lost:
                j, resumed = self._scan(pos, final)
                if j > pos:
                    out.append(Frame(None, bytes(buf[pos:j])))
                    self.resync_bytes += j - pos
                    self._since_base += j - pos
                    pos = j
                if not resumed:
                    break
                self._lost = False
                continue
            if n - pos < RECORD_HEADER_BYTES:
                break
            t0, n0 = RECORD_HEADER.unpack_from(buf, pos)
            end0 = pos + RECORD_HEADER_BYTES + n0
            plausible = self._plausible(t0, self._base_t, self._since_base)
            if end0 > n:
                if final and not plausible:
                    self._lose(pos, t0)  # a wrong time and a length past the end: misread
                    out.append(Frame(None, bytes(buf[pos : pos + 1])))
                    self.resync_bytes += 1
                    self._since_base += 1
                    pos += 1
                    continue
                self._wait_for = end0 if plausible else end0 + RECORD_HEADER_BYTES
                break
            if plausible:
                self._base_t, self._since_base = t0, n0
            elif n - end0 < RECORD_HEADER_BYTES and not (final and end0 == n):
                self._wait_for = end0 + RECORD_HEADER_BYTES
                break  # the verdict needs the next header
            elif end0 == n:
                self._since_base += n0  # the last record: nothing contradicts its framing
            else:
                t1, _ = RECORD_HEADER.unpack_from(buf, end0)
                after_base = self._plausible(t1, self._base_t, self._since_base + n0)
                if after_base:
                    self._since_base += n0  # t0 alone is wrong (the decoder's clock doubts it)
                elif self._plausible(t1, t0, n0):
                    self._base_t, self._since_base = t0, n0  # the stream paused: a gap
                else:
                    self._lose(pos, t0)
                    out.append(Frame(None, bytes(buf[pos : pos + 1])))  # not a header
                    self.resync_bytes += 1
                    self._since_base += 1
                    pos += 1
                    continue
            out.append(Frame(t0, bytes(buf[pos + RECORD_HEADER_BYTES : end0])))
            self.records_read += 1
            pos = end0
        if final and pos < n:
            stray = n - pos
            self.truncated = (
                f"capture ends inside a record: {stray} stray bytes at offset "
                f"{self.bytes_read + pos} after {self.records_read} intact records"
            )
            if stray > RECORD_HEADER_BYTES:
                out.append(Frame(None, bytes(buf[pos + RECORD_HEADER_BYTES : n])))
            pos = n
        del buf[:pos]
        self.bytes_read += pos
        self._wait_for = max(0, self._wait_for - pos)
        return out

    def _plausible(self, t_us: int, base_t: int, since: int) -> bool:
        return base_t <= t_us <= base_t + max_advance_us(since)

    def _lose(self, pos: int, t_us: int) -> None:
        self._lost = True
        self.resyncs += 1
        if self.first_resync is None:
            self.first_resync = (
                f"record framing lost at byte {self.bytes_read + pos} (time {t_us} us after "
                f"{self._base_t} us, and the next header no more plausible)"
            )

    def _scan(self, pos: int, final: bool) -> tuple[int, bool]:
        """Where the framing resumes at or after ``pos``: ``(j, True)``; or ``(j, False)``:
        no resumption before ``j``, and what follows cannot be decided yet (or, at the end
        of the input, ``j`` is its end). The bytes before ``j`` are junk either way."""
        buf = self._buf
        n = len(buf)
        m = n - RECORD_HEADER_BYTES + 1 - pos  # offsets with a whole header
        if m <= 0:
            return (n, False) if final else (pos, False)
        arr = np.frombuffer(bytes(buf[pos:n]), np.uint8)
        t = np.zeros(m, np.uint64)
        for k in range(8):  # the little-endian u64 at every offset, in 8 vector passes
            t |= arr[k : k + m].astype(np.uint64) << np.uint64(8 * k)
        since = self._since_base + np.arange(m, dtype=np.int64)
        slack = ((since + MAX_PACKET_SPAN_BYTES) * (1e6 / MIN_STREAM_BYTES_PER_S)).astype(np.int64)
        bound = (self._base_t + TIME_SLACK_US + slack).astype(np.uint64)
        ok = (t >= np.uint64(self._base_t)) & (t <= bound)
        for j in (np.flatnonzero(ok) + pos).tolist():
            verdict = self._chain_ok(j, final)
            if verdict is None:
                return j, False
            if verdict:
                return j, True
        return (n, False) if final else (pos + m, False)

    def _chain_ok(self, j: int, final: bool) -> bool | None:
        """Whether the record at ``j`` (its time already plausible) is followed, where its
        payload ends, by a header whose time follows plausibly or by the end of the input
        (None: not decidable before more data arrives)."""
        buf = self._buf
        n = len(buf)
        t: int
        size: int
        t, size = RECORD_HEADER.unpack_from(buf, j)
        nxt = j + RECORD_HEADER_BYTES + size
        if n - nxt < RECORD_HEADER_BYTES:
            if not final:
                self._wait_for = nxt + RECORD_HEADER_BYTES
                return None
            return bool(nxt == n)
        t1: int = RECORD_HEADER.unpack_from(buf, nxt)[0]
        return self._plausible(t1, t, size)


def decode_records(data: bytes) -> Iterator[Record]:
    """All records of a complete capture held in memory (raises at a damaged tail)."""
    parser = RecordParser()
    yield from parser.feed(data)
    parser.finish()
