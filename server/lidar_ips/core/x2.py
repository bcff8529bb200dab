"""YDLIDAR X2 serial protocol: packets, checksums, angles, revolutions, sample times.

The protocol as implemented here is the one in ``docs/protocol-x2.md`` (restated from the
vendor's development manual and SDK; see ``docs/research/x2-protocol.md``):

* 115200 8N1, one-way (the X2 has no Rx line); it streams from power-on.
* Scan packet, little-endian: ``AA 55`` header, CT (bit 0 = ring start, bits 7..1 = scan
  frequency in 0.1 Hz on ring-start packets when non-zero), LSN (1..40 samples), FSA and LSA
  (start/end angle, unit 1/64 degree, shifted left by one over a check bit that must be 1),
  CS (16-bit XOR checksum), then LSN 16-bit distance words Si.
* ``CS = 0x55AA ^ FSA ^ S1 ^ ... ^ Sn ^ (CT | LSN << 8) ^ LSA`` over the full CT byte.
* Distance ``d = Si / 4`` mm; ``Si == 0`` means no return.
* First-level angle: ``A_i = FSA + diff * i / (LSN - 1)`` with ``diff = LSA - FSA`` plus 360
  when negative (the packet crosses 0 degrees).
* Second-level correction for d > 0: ``A_i += atan(21.8 * (155.3 - d) / (155.3 * d))``.
* ``A5 5A`` response/info frames (power-on) are not scan packets and are skipped.
* On any rejection the search for the next header restarts one byte after the ``AA``.

Frames and units. X2 angles are in degrees and grow **clockwise seen from above** (the
sensor's own frame). The room frame is in mm with x to the right and y up, bearings
counter-clockwise from +x; a node's ``heading_deg`` is the room bearing of its X2's 0 degree
mark, so a return at X2 angle ``a`` lies at room bearing ``heading_deg - a``
(:func:`x2_to_room_bearing_deg`).

Sample times. The X2 samples at a nominal 3000 Hz and sends no timestamps. Sample ``n`` of
the ordinary (non ring-start) packets is taken at ``anchor + (n - n_anchor) / 3000`` s,
where the anchor is re-set by each timed record (``.x2t``): the record's timestamp is the
acquisition time of the first sample of the first packet that starts in it. A ring-start
packet's single sample is given the time of the next ordinary sample (it occupies no slot).

The decoder is vectorised over whole buffers (blocks of up to 64 KiB): header candidates,
validation, checksums (one ``reduceat`` over a parity-split word table), angles (lookup
tables for the field angle and the correction) and distances are numpy operations over
every packet of a block at once; Python loops run only over packets whose spans overlap
(a false ``AA 55`` inside data), which is rare. Results are bit-for-bit independent of how
the stream is cut into chunks. ``benchmarks/decode.py`` measures the throughput.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from lidar_ips.core._jit import kernel, warmup_case
from lidar_ips.core.capture import RecordClock
from lidar_ips.errors import NoPacketsError, ProtocolError

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
U8 = npt.NDArray[np.uint8]
U16 = npt.NDArray[np.uint16]
BOOL = npt.NDArray[np.bool_]

BAUD_RATE = 115200
SAMPLE_RATE_HZ = 3000.0
"""Nominal ranging rate (datasheet; LDS getSamplingRateHz)."""
HEADER = b"\xaa\x55"
PH_WORD = 0x55AA
INFO_HEADER = b"\xa5\x5a"
"""Response / device-info frames the X2 emits at power-on; never scan data."""
PACKET_HEADER_BYTES = 10
MAX_LSN = 40
"""LDS, lds2d and the original SDK size buffers for 40 (the SDK's 80 is for the G4)."""
MAX_PACKET_BYTES = PACKET_HEADER_BYTES + 2 * MAX_LSN
ANGLE_UNITS_PER_DEG = 64
ANGLE_CORR_BASELINE_MM = 21.8
ANGLE_CORR_D0_MM = 155.3
RATED_MIN_MM = 120.0
RATED_MAX_MM = 8000.0
"""Datasheet range at 80 % reflectivity; returns outside it are kept and flagged."""
MAX_PLAUSIBLE_STEP_DEG = 1.5
"""Largest plausible angle step between samples: 0.96 deg at 8 Hz, with margin. A larger
step means a lost ring or a misplaced wrap; it is counted as a wrap anomaly, not fixed."""


# --------------------------------------------------------------------------- angles


def angle_correction_deg(distance_mm: npt.ArrayLike) -> F64:
    """Second-level correction in degrees for distances in mm (0 where ``d <= 0``).

    ``AngCorrect(d) = atan(21.8 * (155.3 - d) / (155.3 * d))`` (X2 development manual
    section 4; SDK ``parsePoints``). Shape follows the input.
    """
    d = np.asarray(distance_mm, dtype=np.float64)
    out = np.zeros(d.shape, dtype=np.float64)
    pos = d > 0
    dp = d[pos]
    out[pos] = np.degrees(
        np.arctan(ANGLE_CORR_BASELINE_MM * (ANGLE_CORR_D0_MM - dp) / (ANGLE_CORR_D0_MM * dp))
    )
    return out


# Correction depends only on the raw 16-bit distance word, so one table of 65536 entries
# replaces an arctan per sample in the hot path.
_CORRECTION_BY_WORD: F64 = angle_correction_deg(np.arange(65536, dtype=np.float64) / 4.0)


def x2_to_room_bearing_deg(x2_angle_deg: npt.ArrayLike, heading_deg: float) -> F64:
    """Room bearing (deg, CCW from +x) of a return at X2 angle (deg, clockwise)."""
    return np.mod(heading_deg - np.asarray(x2_angle_deg, dtype=np.float64), 360.0)


def room_to_x2_angle_deg(room_bearing_deg: npt.ArrayLike, heading_deg: float) -> F64:
    """Inverse of :func:`x2_to_room_bearing_deg`."""
    return np.mod(heading_deg - np.asarray(room_bearing_deg, dtype=np.float64), 360.0)


def angle_to_raw(angle_deg: float) -> int:
    """FSA/LSA field for an angle: ``(round(deg * 64) mod 23040) << 1 | 1`` (check bit set)."""
    units = round(angle_deg * ANGLE_UNITS_PER_DEG) % (360 * ANGLE_UNITS_PER_DEG)
    return (units << 1) | 1


def raw_to_angle_deg(raw: int) -> float:
    """Angle in degrees of an FSA/LSA field (check bit dropped)."""
    return (raw >> 1) / ANGLE_UNITS_PER_DEG


# --------------------------------------------------------------------------- encoding


def checksum(ct: int, lsn: int, fsa_raw: int, lsa_raw: int, samples: npt.ArrayLike) -> int:
    """XOR checksum of a packet (full CT byte; section 1.6 of the protocol note)."""
    words = np.asarray(samples, dtype=np.uint16)
    cs = PH_WORD ^ fsa_raw ^ (ct | (lsn << 8)) ^ lsa_raw
    if words.size:
        cs ^= int(np.bitwise_xor.reduce(words))
    return cs & 0xFFFF


def encode_packet(ct: int, fsa_raw: int, lsa_raw: int, samples: npt.ArrayLike) -> bytes:
    """Bytes of one scan packet with a correct checksum.

    ``samples``: (LSN,) raw distance words (quarter millimetres, 0 = no return).
    Raises ``ProtocolError`` for an LSN outside 1..40 or a field out of range.
    """
    words = np.asarray(samples, dtype=np.int64)
    lsn = int(words.size)
    if not 1 <= lsn <= MAX_LSN:
        raise ProtocolError(f"LSN must be 1..{MAX_LSN}, got {lsn}")
    if not (0 <= ct <= 0xFF and 0 <= fsa_raw <= 0xFFFF and 0 <= lsa_raw <= 0xFFFF):
        raise ProtocolError("CT must fit a byte and FSA/LSA 16 bits")
    if words.min() < 0 or words.max() > 0xFFFF:
        raise ProtocolError("sample words must be 0..65535")
    w16 = words.astype("<u2")
    cs = checksum(ct, lsn, fsa_raw, lsa_raw, w16)
    head = bytes([0xAA, 0x55, ct, lsn]) + np.array([fsa_raw, lsa_raw, cs], "<u2").tobytes()
    return head + w16.tobytes()


def ring_start_packet(angle_deg: float, freq_hz: float | None = None) -> bytes:
    """A ring-start (zero) packet at ``angle_deg``; ``freq_hz`` goes into CT bits 7..1."""
    ct = 0x01
    if freq_hz is not None:
        ct |= (min(127, max(0, round(freq_hz * 10))) << 1) & 0xFE
    raw = angle_to_raw(angle_deg)
    return encode_packet(ct, raw, raw, [0])


# --------------------------------------------------------------------------- decoding


@dataclass
class DecodeStats:
    """Counters of everything the decoder saw; never reset implicitly.

    A rejected or truncated candidate is counted once, and only when it is not sample data
    of an accepted packet. ``bytes_in == bytes_skipped + bytes of accepted packets +
    StreamDecoder.pending_bytes`` at all times (docs/protocol-x2.md, "Counters").
    """

    bytes_in: int = 0  # bytes fed
    packets: int = 0  # accepted packets (ring starts included)
    ring_starts: int = 0  # accepted packets with CT bit 0 set (= revolutions begun)
    samples: int = 0  # samples of accepted packets
    valid_samples: int = 0  # of which Si != 0 (a return)
    out_of_range_samples: int = 0  # returns outside the rated 120..8000 mm (kept)
    bytes_skipped: int = 0  # bytes not in any accepted packet (garbage, A5 5A frames, rejects)
    checksum_errors: int = 0  # complete candidates whose CS does not match
    lsn_errors: int = 0  # candidates with LSN 0 or > 40
    checkbit_errors: int = 0  # candidates with bit 0 of FSA or LSA clear
    truncated_packets: int = 0  # candidates cut off by finish() (end of stream)
    info_frames: int = 0  # A5 5A response / device-info headers outside packets
    wrap_anomalies: int = 0  # packets whose angle step exceeds 1.5 deg (lost ring, bad wrap)
    times_rejected: int = 0  # record times not believed (RecordClock: back, or a jump)
    time_gaps: int = 0  # forward jumps confirmed by the next record (the stream paused)
    short_revolutions: int = 0  # ring starts ignored: too few samples since the last one
    split_revolutions: int = 0  # revolutions cut at MAX_REVOLUTION_SAMPLES (ring start lost)

    @property
    def rejected_packets(self) -> int:
        return self.checksum_errors + self.lsn_errors + self.checkbit_errors

    def add(self, other: DecodeStats) -> None:
        for name in self.__dataclass_fields__:
            setattr(self, name, getattr(self, name) + getattr(other, name))

    def as_dict(self) -> dict[str, int]:
        return {name: int(getattr(self, name)) for name in self.__dataclass_fields__}


@dataclass(frozen=True)
class PacketBatch:
    """Decoded packets of one buffer and their samples, in stream order.

    Per packet (n,): ``offset`` stream byte offset of the header, ``ct``, ``lsn``,
    ``fsa_deg``/``lsa_deg`` (first-level, degrees), ``ring_start``, ``freq_hz`` (CT>>1 / 10
    on ring-start packets, NaN when zero or not a ring start), ``first_sample`` index into
    the sample arrays. Per sample (m,): ``packet`` index, ``angle_deg`` corrected X2 angle
    in [0, 360), ``distance_mm`` (0 = no return), ``t_s`` node-clock time in seconds.
    """

    offset: I64
    ct: U8
    lsn: I64
    fsa_deg: F64
    lsa_deg: F64
    ring_start: BOOL
    freq_hz: F64
    first_sample: I64
    packet: I64
    angle_deg: F64
    distance_mm: F64
    t_s: F64

    @property
    def n_packets(self) -> int:
        return int(self.offset.size)

    @property
    def n_samples(self) -> int:
        return int(self.angle_deg.size)

    @property
    def valid(self) -> BOOL:
        return self.distance_mm > 0

    @staticmethod
    def empty() -> PacketBatch:
        i = np.zeros(0, np.int64)
        f = np.zeros(0, np.float64)
        return PacketBatch(i, np.zeros(0, np.uint8), i, f, f, np.zeros(0, bool), f, i, i, f, f, f)

    def select_packets(self, start: int, stop: int) -> PacketBatch:
        """Packets ``start:stop`` with their samples (sample/packet indices re-based)."""
        s0 = int(self.first_sample[start]) if start < self.n_packets else self.n_samples
        s1 = int(self.first_sample[stop]) if stop < self.n_packets else self.n_samples
        return PacketBatch(
            self.offset[start:stop],
            self.ct[start:stop],
            self.lsn[start:stop],
            self.fsa_deg[start:stop],
            self.lsa_deg[start:stop],
            self.ring_start[start:stop],
            self.freq_hz[start:stop],
            self.first_sample[start:stop] - s0,
            self.packet[s0:s1] - start,
            self.angle_deg[s0:s1],
            self.distance_mm[s0:s1],
            self.t_s[s0:s1],
        )

    @staticmethod
    def concat(batches: list[PacketBatch]) -> PacketBatch:
        batches = [b for b in batches if b.n_packets]
        if not batches:
            return PacketBatch.empty()
        if len(batches) == 1:
            return batches[0]
        p_base = np.cumsum([0] + [b.n_packets for b in batches[:-1]])
        s_base = np.cumsum([0] + [b.n_samples for b in batches[:-1]])
        return PacketBatch(
            np.concatenate([b.offset for b in batches]),
            np.concatenate([b.ct for b in batches]),
            np.concatenate([b.lsn for b in batches]),
            np.concatenate([b.fsa_deg for b in batches]),
            np.concatenate([b.lsa_deg for b in batches]),
            np.concatenate([b.ring_start for b in batches]),
            np.concatenate([b.freq_hz for b in batches]),
            np.concatenate([b.first_sample + s for b, s in zip(batches, s_base, strict=True)]),
            np.concatenate([b.packet + p for b, p in zip(batches, p_base, strict=True)]),
            np.concatenate([b.angle_deg for b in batches]),
            np.concatenate([b.distance_mm for b in batches]),
            np.concatenate([b.t_s for b in batches]),
        )


# Lookup tables of the hot path: a table gather is one numpy call and no temporaries.
_FIELD_DEG: F64 = (np.arange(65536) >> 1) / float(ANGLE_UNITS_PER_DEG)
"""FSA/LSA field -> first-level angle in degrees (check bit dropped)."""
_CT = np.arange(256)
_RING_BY_CT: BOOL = (_CT & 1).astype(bool)
_FREQ_BY_CT: F64 = np.where(_RING_BY_CT & (_CT > 1), (_CT >> 1) / 10.0, np.nan)
"""CT -> reported scan frequency in Hz: CT>>1 / 10 on ring-start packets, NaN if 0 or none."""
_OUT_OF_RANGE_WORD: BOOL = np.zeros(65536, bool)
_OUT_OF_RANGE_WORD[1 : round(RATED_MIN_MM * 4)] = True
_OUT_OF_RANGE_WORD[round(RATED_MAX_MM * 4) + 1 :] = True
"""Distance word -> a return outside the rated 120..8000 mm (kept, counted)."""
del _CT

_BLOCK_BYTES = 32768
"""Feeds are decoded in blocks of at most this many new bytes, so temporaries stay small
(fresh multi-megabyte arrays cost a page fault per 4 KiB; measured slower above ~128 KiB)."""


@dataclass(frozen=True)
class _Located:
    """Packets accepted in a working buffer (buffer-relative) and how much of it is done."""

    starts: I64
    lsn: I64
    n_samples: int
    consumed: int


@dataclass(frozen=True)
class _Buffer:
    """One working buffer: the kept tail plus new bytes."""

    blob: bytes
    n: int  # bytes of data
    arr: U8  # the same bytes as uint8, read-only view

    @staticmethod
    def of(tail: bytes, data: bytes | bytearray | memoryview) -> _Buffer:
        blob = b"".join((tail, data)) if tail else bytes(data)
        return _Buffer(blob, len(blob), np.frombuffer(blob, np.uint8))


# Slots of the counters :func:`_scan_packets` returns.
_C_LSN, _C_CHECKBIT, _C_CHECKSUM, _C_TRUNCATED, _C_INFO, _C_STOP, _N_COUNTERS = range(7)


@kernel
def _scan_packets(arr: U8, final: bool) -> tuple[I64, I64, I64]:
    """Find the scan packets among the bytes ``arr`` (the sequential rule of the SDK note).

    Every ``AA 55`` is a candidate, unless it lies strictly inside a packet already
    accepted (sample data: neither decoded nor counted). A candidate is rejected as soon as
    what it claims is known to be wrong, in the order LSN (0 or > 40, byte 3), check bits
    (bit 0 of bytes 4 and 6), checksum (the XOR of all its little-endian 16-bit words,
    CS included, is 0); it is *pending* while the bytes a test needs have not arrived. A
    rejection resumes one byte after the ``AA``. Decoding stops at the first pending
    candidate, or before a final lone ``AA``/``A5`` that may start a header, unless
    ``final``: then pending candidates are truncated packets and the scan goes on.

    Returns ``(starts, lsn, counters)``: the accepted packets' byte offsets and sample
    counts, and the ``_C_*`` counters (LSN, check-bit and checksum errors, truncated
    packets, info frames: ``A5 5A`` before the stop outside accepted packets) with the stop
    (bytes decided) in ``_C_STOP``.
    """
    n = arr.size
    starts = np.empty(n // PACKET_HEADER_BYTES + 1, np.int64)
    lsns = np.empty(n // PACKET_HEADER_BYTES + 1, np.int64)
    counters = np.zeros(_N_COUNTERS, np.int64)
    n_acc = 0
    acc_end = 0  # end of the last accepted packet: candidates before it are its data
    stop = n
    c = 0
    while c + 1 < n:
        if arr[c] != 0xAA or arr[c + 1] != 0x55 or c < acc_end:
            c += 1
            continue
        r = n - c
        lsn = int(arr[c + 3]) if r > 3 else 0
        length = 2 * lsn + PACKET_HEADER_BYTES
        lsn_ok = 1 <= lsn <= MAX_LSN
        if r > 3 and not lsn_ok:
            counters[_C_LSN] += 1
            c += 1
            continue
        if r > 6 and not (arr[c + 4] & arr[c + 6] & 1):
            counters[_C_CHECKBIT] += 1
            c += 1
            continue
        if length <= r:
            lo = 0
            hi = 0
            for k in range(c, c + length, 2):
                lo ^= arr[k]
                hi ^= arr[k + 1]
            if lo == 0 and hi == 0:
                starts[n_acc] = c
                lsns[n_acc] = lsn
                n_acc += 1
                acc_end = c + length
                c = acc_end
                continue
            counters[_C_CHECKSUM] += 1
            c += 1
            continue
        if final:
            counters[_C_TRUNCATED] += 1
            c += 1
            continue
        stop = c
        break
    lone = n > 0 and (arr[n - 1] == 0xAA or arr[n - 1] == 0xA5) and not (n_acc and acc_end == n)
    if stop == n and not final and lone:
        stop = n - 1  # may be the first byte of an AA 55 or A5 5A split by the chunking
    # Info frames (A5 5A) in the decided part, outside the accepted packets.
    j = 0
    for i in range(stop):
        if arr[i] == 0xA5 and i + 1 < n and arr[i + 1] == 0x5A:
            while j < n_acc and starts[j] + 2 * lsns[j] + PACKET_HEADER_BYTES <= i:
                j += 1
            if not (j < n_acc and starts[j] < i):
                counters[_C_INFO] += 1
    counters[_C_STOP] = stop
    return starts[:n_acc].copy(), lsns[:n_acc].copy(), counters


# Slots of the per-batch counters :func:`_decode_packets` returns.
_D_RING, _D_VALID, _D_OUT_OF_RANGE, _D_WRAP, _D_K, _N_DECODE = range(6)


@kernel
def _decode_packets(  # noqa: PLR0917 - a kernel's arguments are positional
    arr: U8,
    starts: I64,
    lsn: I64,
    base: int,
    k0: int,
    anchor: F64,
    rate: float,
    rec_off: I64,
    rec_t: F64,
    applied: BOOL,
    field_deg: F64,
    correction_by_word: F64,
    freq_by_ct: F64,
    out_of_range_word: BOOL,
) -> tuple[I64, U8, F64, F64, BOOL, F64, I64, I64, F64, F64, F64, I64]:
    """Fields, angles, distances and times of the accepted packets (byte ``starts`` in
    ``arr``, stream offset ``base`` + start, ``lsn`` samples each).

    Angles: first level ``A_i = FSA + i * diff / (LSN - 1)``, ``diff = LSA - FSA (+360 if
    < 0)``, the step 0 for a one-sample packet; second level ``+ AngCorrect(d_i)`` (the
    table by raw word); then into [0, 360) with exactly the values of ``np.mod``
    (subtracting 360 is exact; adding it rounds as ``np.mod`` does and a tiny negative may
    round up to 360.0, clamped to the double below). Distances: the raw word / 4 (mm).

    Times: ordinary sample ``k`` (counted over the stream from ``k0`` at this batch) is at
    ``t_a + (k - k_a) / rate`` where ``(t_a, k_a)`` is the latest anchor (``anchor``
    carried in): a record's timestamp, set at the first packet that starts in the record
    (at or after its offset ``rec_off``, before the next record's; records sorted). Ring-start
    packets occupy no sample slot (their samples take the time of the next ordinary one).
    Records that anchor here are marked in ``applied``, and ``anchor`` is updated, in place.

    Returns ``(offset, ct, fsa_deg, lsa_deg, ring_start, freq_hz, first_sample, packet,
    angle_deg, distance_mm, t_s, counters)`` with the ``_D_*`` counters (ring starts, valid
    and out-of-range samples, implausible steps, and the sample count carried out).
    """
    n_p = starts.size
    offset = np.empty(n_p, np.int64)
    ct = np.empty(n_p, np.uint8)
    fsa = np.empty(n_p)
    lsa = np.empty(n_p)
    ring = np.empty(n_p, np.bool_)
    freq = np.empty(n_p)
    first = np.empty(n_p, np.int64)
    step = np.empty(n_p)
    k_before = np.empty(n_p, np.int64)
    counters = np.zeros(_N_DECODE, np.int64)
    m = 0
    k = k0
    for p in range(n_p):
        c = starts[p]
        offset[p] = base + c
        ct[p] = arr[c + 2]
        fsa[p] = field_deg[int(arr[c + 4]) | (int(arr[c + 5]) << 8)]
        lsa[p] = field_deg[int(arr[c + 6]) | (int(arr[c + 7]) << 8)]
        ring[p] = (ct[p] & 1) == 1
        freq[p] = freq_by_ct[ct[p]]
        first[p] = m
        m += lsn[p]
        diff = lsa[p] - fsa[p]
        if diff < 0.0:
            diff += 360.0
        step[p] = diff / (lsn[p] - 1.0) if lsn[p] > 1 else 0.0
        if abs(step[p]) > MAX_PLAUSIBLE_STEP_DEG:
            counters[_D_WRAP] += 1
        k_before[p] = k
        if ring[p]:
            counters[_D_RING] += 1
        else:
            k += lsn[p]
    counters[_D_K] = k
    # Each record's first packet; the anchors in stream order (two records never anchor at
    # one packet).
    n_r = rec_off.size
    anchor_at = np.empty(n_r, np.int64)
    anchor_time = np.empty(n_r)
    n_a = 0
    p = 0
    for i in range(n_r):
        while p < n_p and offset[p] < rec_off[i]:
            p += 1
        if p >= n_p:
            break  # later records start later still
        if not applied[i] and (i + 1 == n_r or offset[p] < rec_off[i + 1]):
            applied[i] = True
            anchor_at[n_a] = p
            anchor_time[n_a] = rec_t[i]
            n_a += 1
    t_packet = np.empty(n_p)
    at = anchor[0]
    ak = int(anchor[1])
    a = 0
    for p in range(n_p):
        if a < n_a and anchor_at[a] == p:
            at = anchor_time[a]
            ak = k_before[p]
            a += 1
        t_packet[p] = (k_before[p] - ak) / rate + at
    anchor[0] = at
    anchor[1] = ak
    angle = np.empty(m)
    dist = np.empty(m)
    packet = np.empty(m, np.int64)
    t_s = np.empty(m)
    below = 359.99999999999994  # math.nextafter(360.0, 0.0)
    dt = 1.0 / rate
    j = 0
    for p in range(n_p):
        b = starts[p] + PACKET_HEADER_BYTES
        t_step = 0.0 if ring[p] else dt
        for i in range(lsn[p]):
            raw = int(arr[b + 2 * i]) | (int(arr[b + 2 * i + 1]) << 8)
            x = step[p] * i + fsa[p] + correction_by_word[raw]
            while x >= 360.0:
                x -= 360.0
            if x < 0.0:
                while x < 0.0:
                    x += 360.0
                x = min(x, below)
            angle[j] = x
            dist[j] = raw * 0.25
            if raw != 0:
                counters[_D_VALID] += 1
            if out_of_range_word[raw]:
                counters[_D_OUT_OF_RANGE] += 1
            packet[j] = p
            t_s[j] = t_step * i + t_packet[p]
            j += 1
    return offset, ct, fsa, lsa, ring, freq, first, packet, angle, dist, t_s, counters


@dataclass
class _Record:
    offset: int  # stream byte offset where the timed record starts
    t_s: float
    applied: bool = False


@dataclass
class StreamDecoder:
    """Streaming X2 decoder: feed byte chunks in order, get packets with sample times.

    ``feed(data, t_us)``: ``t_us`` is the record timestamp (node clock, microseconds since
    the start of the capture) of this chunk, or ``None`` for raw bytes (a continuation of
    the previous record, or the nominal time base when there was none). Partial packets
    are kept between calls (at most 89 bytes); ``finish()`` flushes the tail (an
    incomplete packet there is counted as truncated). Packets, samples, times and counters
    do not depend on how the stream is cut into chunks, and neither does the work per byte
    (only the short kept tail is scanned again).
    """

    sample_rate_hz: float = SAMPLE_RATE_HZ
    stats: DecodeStats = field(default_factory=DecodeStats)
    _tail: bytes = b""
    _tail_offset: int = 0  # stream offset of _tail[0]
    _records: list[_Record] = field(default_factory=list)
    _k: int = 0  # ordinary samples decoded so far
    _anchor_t: float = 0.0
    _anchor_k: int = 0
    clock: RecordClock = field(default_factory=RecordClock)
    """Which record times are believed (:class:`lidar_ips.core.capture.RecordClock`): a
    rejected time leaves its record on the nominal time base of the one before."""

    @property
    def stream_offset(self) -> int:
        """Total bytes fed so far."""
        return self._tail_offset + len(self._tail)

    @property
    def pending_bytes(self) -> int:
        """Bytes kept for the next call (a packet or header not yet complete; < 90).

        Always ``stats.bytes_in == stats.bytes_skipped + bytes of accepted packets +
        pending_bytes``; 0 after ``finish()``.
        """
        return len(self._tail)

    def feed(self, data: bytes | bytearray | memoryview, t_us: int | None = None) -> PacketBatch:
        """Decode a chunk; returns the packets it completed, in stream order."""
        self._timed(self.stream_offset, t_us, len(data))
        return self._feed(data)

    def feed_many(
        self, chunks: Iterable[tuple[bytes | bytearray | memoryview, int | None]]
    ) -> PacketBatch:
        """Feed ``(data, t_us)`` chunks (e.g. the records of a capture) in one call.

        Same packets, times and counters as ``feed`` on each chunk in turn (the decoder does
        not depend on chunking), but the fixed cost of a decoding pass is paid per 64 KiB
        instead of per chunk: replaying 1 KiB records this way is several times faster.
        """
        out: list[PacketBatch] = []
        parts: list[bytes | bytearray | memoryview] = []
        pending = 0
        for data, t_us in chunks:
            self._timed(self.stream_offset + pending, t_us, len(data))
            parts.append(data)
            pending += len(data)
            if pending >= _BLOCK_BYTES:
                out.append(self._feed(b"".join(parts)))
                parts, pending = [], 0
        if parts:
            out.append(self._feed(b"".join(parts)))
        return PacketBatch.concat(out)

    def _timed(self, offset: int, t_us: int | None, size: int) -> None:
        """Judge a chunk's time (if any) and register it as an anchor when believed."""
        clock = self.clock
        if t_us is not None:
            t = clock.check(int(t_us))
            if t is not None:
                self._records.append(_Record(offset, t / 1e6))
            self.stats.times_rejected = clock.rejected
            self.stats.time_gaps = clock.gaps
        clock.add_bytes(size)

    def _feed(self, data: bytes | bytearray | memoryview) -> PacketBatch:
        size = len(data)
        self.stats.bytes_in += size
        if size <= _BLOCK_BYTES:
            return self._process(data, final=False)
        view = memoryview(data)
        return PacketBatch.concat(
            [
                self._process(view[i : i + _BLOCK_BYTES], final=False)
                for i in range(0, size, _BLOCK_BYTES)
            ]
        )

    def finish(self) -> PacketBatch:
        """Decode what is left, treating an unfinished packet as truncated."""
        self.clock.finish()
        self.stats.times_rejected = self.clock.rejected
        return self._process(b"", final=True)

    # ------------------------------------------------------------------ internals

    def _process(self, data: bytes | bytearray | memoryview, final: bool) -> PacketBatch:
        buf = _Buffer.of(self._tail, data)
        loc = self._locate(buf, final)
        base = self._tail_offset
        batch = self._decode(buf.arr, loc, base) if loc.starts.size else PacketBatch.empty()
        self._tail = buf.blob[loc.consumed : buf.n]
        self._tail_offset = base + loc.consumed
        if self._records:
            self._prune_records(self._tail_offset)
        return batch

    def _locate(self, buf: _Buffer, final: bool) -> _Located:
        """:func:`_scan_packets` over the buffer; its counters into ``stats``."""
        starts, lsn, c = _scan_packets(buf.arr, final)
        st = self.stats
        st.lsn_errors += int(c[_C_LSN])
        st.checkbit_errors += int(c[_C_CHECKBIT])
        st.checksum_errors += int(c[_C_CHECKSUM])
        st.truncated_packets += int(c[_C_TRUNCATED])
        st.info_frames += int(c[_C_INFO])
        stop = int(c[_C_STOP])
        m = int(lsn.sum())
        st.bytes_skipped += stop - PACKET_HEADER_BYTES * int(starts.size) - 2 * m
        return _Located(starts, lsn, m, stop)

    def _decode(self, arr: U8, loc: _Located, base: int) -> PacketBatch:
        """The accepted packets as a batch (:func:`_decode_packets`); updates counters and
        the record anchors."""
        recs = self._records
        applied = np.array([r.applied for r in recs], np.bool_)
        anchor = np.array([self._anchor_t, float(self._anchor_k)])
        out = _decode_packets(
            arr, loc.starts, loc.lsn, base, self._k, anchor, self.sample_rate_hz,
            np.array([r.offset for r in recs], np.int64), np.array([r.t_s for r in recs]),
            applied, _FIELD_DEG, _CORRECTION_BY_WORD, _FREQ_BY_CT, _OUT_OF_RANGE_WORD,
        )  # fmt: skip
        offset, ct, fsa, lsa, ring, freq, first, packet, angle, dist, t_s, c = out
        for i in np.flatnonzero(applied).tolist():
            recs[i].applied = True
        self._anchor_t, self._anchor_k, self._k = float(anchor[0]), int(anchor[1]), int(c[_D_K])
        st = self.stats
        st.packets += int(loc.lsn.size)
        st.ring_starts += int(c[_D_RING])
        st.samples += loc.n_samples
        st.valid_samples += int(c[_D_VALID])
        st.out_of_range_samples += int(c[_D_OUT_OF_RANGE])
        st.wrap_anomalies += int(c[_D_WRAP])
        return PacketBatch(
            offset=offset,
            ct=ct,
            lsn=loc.lsn,
            fsa_deg=fsa,
            lsa_deg=lsa,
            ring_start=ring,
            freq_hz=freq,
            first_sample=first,
            packet=packet,
            angle_deg=angle,
            distance_mm=dist,
            t_s=t_s,
        )

    def _prune_records(self, consumed: int) -> None:
        """Drop records no future packet can start in (all before ``consumed``)."""
        recs = self._records
        kept: list[_Record] = []
        for i, r in enumerate(recs):
            nxt = recs[i + 1].offset if i + 1 < len(recs) else None
            if r.offset >= consumed or (not r.applied and (nxt is None or nxt > consumed)):
                kept.append(r)
        self._records = kept


def require_packets(stats: DecodeStats, source: str) -> None:
    """Raise ``NoPacketsError`` naming ``source`` when the decoder found no valid packet.

    Every reader of a whole capture or stream calls this at its end (``lidar-ips decode``,
    :class:`lidar_ips.ingest.replay.Replay`): empty files, random bytes and noise are an
    error with this message, not an empty result."""
    if stats.packets == 0:
        raise NoPacketsError(
            f"no X2 packets found in {source} ({stats.bytes_skipped} bytes skipped)"
        )


def decode_bytes(data: bytes, t_us: int | None = None) -> tuple[PacketBatch, DecodeStats]:
    """Decode a complete byte string (one call, flushed); its first sample is at ``t_us``."""
    dec = StreamDecoder(clock=RecordClock(free_start=True))
    a = dec.feed(data, t_us)
    b = dec.finish()
    return PacketBatch.concat([a, b]), dec.stats


@dataclass(frozen=True)
class DecodedPacket:
    """One packet decoded strictly (for tools and tests)."""

    ct: int
    lsn: int
    ring_start: bool
    freq_hz: float | None
    fsa_deg: float
    lsa_deg: float
    checksum: int
    angle_deg: F64
    distance_mm: F64


def decode_packet(packet: bytes) -> DecodedPacket:
    """Decode exactly one packet; raise ``ProtocolError`` naming what is wrong."""
    if len(packet) < PACKET_HEADER_BYTES:
        raise ProtocolError(f"packet too short: {len(packet)} bytes < {PACKET_HEADER_BYTES}")
    if packet[:2] != HEADER:
        raise ProtocolError(f"bad header {packet[:2].hex()} (want aa55)")
    lsn = packet[3]
    if not 1 <= lsn <= MAX_LSN:
        raise ProtocolError(f"LSN {lsn} outside 1..{MAX_LSN}")
    if len(packet) != PACKET_HEADER_BYTES + 2 * lsn:
        raise ProtocolError(
            f"length {len(packet)} does not match LSN {lsn} ({PACKET_HEADER_BYTES + 2 * lsn})"
        )
    if not (packet[4] & 1 and packet[6] & 1):
        raise ProtocolError("FSA/LSA check bit not set")
    fsa_raw = int.from_bytes(packet[4:6], "little")
    lsa_raw = int.from_bytes(packet[6:8], "little")
    cs = int.from_bytes(packet[8:10], "little")
    want = checksum(packet[2], lsn, fsa_raw, lsa_raw, np.frombuffer(packet, "<u2", offset=10))
    if cs != want:
        raise ProtocolError(f"checksum mismatch: field 0x{cs:04x}, computed 0x{want:04x}")
    # Decoded by the stream decoder itself; an AA 55 inside the samples is data.
    batch, _ = decode_bytes(packet)
    freq = float(batch.freq_hz[0])
    return DecodedPacket(
        ct=int(batch.ct[0]),
        lsn=lsn,
        ring_start=bool(batch.ring_start[0]),
        freq_hz=None if math.isnan(freq) else freq,
        fsa_deg=float(batch.fsa_deg[0]),
        lsa_deg=float(batch.lsa_deg[0]),
        checksum=cs,
        angle_deg=batch.angle_deg.copy(),
        distance_mm=batch.distance_mm.copy(),
    )


# --------------------------------------------------------------------------- revolutions


@dataclass(frozen=True)
class Revolution:
    """One turn of the X2: from a ring-start packet up to the next one.

    ``index`` counts revolutions of the stream from 0; ``complete`` is False for the
    samples before the first ring start and for a tail cut off at the end of the stream.
    Samples (m,): ``t_s`` node-clock seconds, ``angle_deg`` corrected X2 angle (clockwise),
    ``distance_mm`` (0 = no return). ``reported_freq_hz`` is CT>>1/10 of the ring-start
    packet that *closed* this revolution (the X2 reports the previous frame's frequency),
    NaN when absent; ``measured_freq_hz`` is 1 / (time between the two ring starts).
    """

    index: int
    complete: bool
    t_start_s: float
    t_s: F64
    angle_deg: F64
    distance_mm: F64
    reported_freq_hz: float
    measured_freq_hz: float

    def to_state(self) -> dict[str, Any]:
        """JSON-safe and exact (floats round-trip through JSON by their repr)."""
        nan = math.isnan
        return {
            "index": self.index,
            "complete": self.complete,
            "t_start_s": None if nan(self.t_start_s) else self.t_start_s,
            "t_s": self.t_s.tolist(),
            "angle_deg": self.angle_deg.tolist(),
            "distance_mm": self.distance_mm.tolist(),
            "reported_freq_hz": None if nan(self.reported_freq_hz) else self.reported_freq_hz,
            "measured_freq_hz": None if nan(self.measured_freq_hz) else self.measured_freq_hz,
        }

    @classmethod
    def from_state(cls, d: dict[str, Any]) -> Revolution:
        def num(v: Any) -> float:
            return math.nan if v is None else float(v)

        t = np.asarray(d["t_s"], np.float64)
        angle = np.asarray(d["angle_deg"], np.float64)
        dist = np.asarray(d["distance_mm"], np.float64)
        if not t.ndim == angle.ndim == dist.ndim == 1 or not t.size == angle.size == dist.size:
            raise ValueError("a revolution's sample arrays differ in length")
        return cls(
            int(d["index"]), bool(d["complete"]), num(d["t_start_s"]), t, angle, dist,
            num(d["reported_freq_hz"]), num(d["measured_freq_hz"]),
        )  # fmt: skip

    @property
    def valid(self) -> BOOL:
        return self.distance_mm > 0

    @property
    def freq_hz(self) -> float:
        """CT frequency when the X2 reports one, else the measured one (NaN if neither)."""
        if not math.isnan(self.reported_freq_hz):
            return self.reported_freq_hz
        return self.measured_freq_hz


MIN_REVOLUTION_SAMPLES = 187
"""Fewest ordinary samples between two ring starts that make a revolution: the X2 turns at
most ~8 Hz (375 samples a turn at 3000 Hz); half of that (16 Hz) leaves a margin of 2. A ring
start sooner than this is damage (a crafted or corrupt stream: 200,000 ring-start packets in a
row would otherwise be 200,000 revolutions of no time, each a full positioning pass). It is
counted (``short_revolutions``) and ignored: the revolution continues."""
MAX_REVOLUTION_SAMPLES = 3000
"""Most ordinary samples in one revolution: one second, four turns at the X2's slowest ~4 Hz.
A revolution reaching it (its ring starts lost or never sent) is closed there, incomplete,
and counted (``split_revolutions``), so that the work per revolution stays bounded."""

MAX_SAMPLE_GAP_S = 0.5
"""Longest pause (s) between two consecutive samples inside one revolution: two turns at the
X2's slowest ~4 Hz. A longer pause (a stream that stopped and resumed, a node that rebooted)
closes the open revolution there, incomplete: a revolution spanning it would join scans taken
seconds and metres apart, and the engine would track across the pause instead of noticing it
(a calibration run's node carried from one mark to the next did exactly that)."""


@dataclass
class RevolutionAssembler:
    """Groups decoded packets into revolutions, delimited by CT bit 0 (never by angle).

    Bounded per byte of input: a ring start less than :data:`MIN_REVOLUTION_SAMPLES`
    ordinary samples after the previous one does not close a revolution, and a revolution
    is cut at :data:`MAX_REVOLUTION_SAMPLES` (``min_samples`` / ``max_samples``: tests of
    the framing with toy revolutions set them lower); both are counted in ``stats`` (pass the
    decoder's :class:`DecodeStats` to have them with the decoder's counters).
    """

    stats: DecodeStats = field(default_factory=DecodeStats)
    min_samples: int = MIN_REVOLUTION_SAMPLES
    max_samples: int = MAX_REVOLUTION_SAMPLES
    _parts: list[PacketBatch] = field(default_factory=list)
    _started: bool = False  # the open revolution began with a ring start
    _t_start: float = math.nan
    _index: int = 0
    _ordinary: int = 0  # ordinary samples in the open revolution
    _t_last: float = math.nan  # time of the last sample pushed (NaN before any)

    def to_state(self) -> dict[str, Any]:
        """JSON-safe state: the revolution in flight (its packets) and the counters."""
        open_rev = PacketBatch.concat(self._parts)
        return {
            "started": self._started,
            "t_start": None if math.isnan(self._t_start) else self._t_start,
            "index": self._index,
            "ordinary": self._ordinary,
            "t_last": None if math.isnan(self._t_last) else self._t_last,
            "open": {
                name: getattr(open_rev, name).tolist() for name in PacketBatch.__dataclass_fields__
            },
        }

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> RevolutionAssembler:
        fields = PacketBatch.__dataclass_fields__
        dtypes = {n: getattr(PacketBatch.empty(), n).dtype for n in fields}
        open_rev = PacketBatch(**{n: np.asarray(state["open"][n], dtype=dtypes[n]) for n in fields})
        asm = cls()
        asm._parts = [open_rev] if open_rev.n_packets else []
        asm._started = bool(state["started"])
        t = state["t_start"]
        asm._t_start = math.nan if t is None else float(t)
        asm._index = int(state["index"])
        asm._ordinary = int(state.get("ordinary", 0))
        t_last = state.get("t_last")  # absent in checkpoints before 0.5
        asm._t_last = math.nan if t_last is None else float(t_last)
        return asm

    def push(self, batch: PacketBatch) -> list[Revolution]:
        """Decoded packets in stream order -> the revolutions they close; a pause longer
        than :data:`MAX_SAMPLE_GAP_S` before a packet closes the open revolution first."""
        out: list[Revolution] = []
        if batch.n_packets == 0:
            return out
        if batch.n_samples == 0:
            self._push(batch, out)
            return out
        t = batch.t_s
        jumps = np.flatnonzero(np.diff(t, prepend=self._t_last) > MAX_SAMPLE_GAP_S)
        # A jump falls on a packet's first sample (a packet's samples are evenly spaced).
        cuts = np.searchsorted(batch.first_sample, jumps, side="right") - 1
        self._t_last = float(t[-1])
        a = 0
        for c in np.unique(cuts).tolist():
            if c > a:
                self._push(batch.select_packets(a, c), out)
            out += self.break_stream()
            a = c
        self._push(batch if a == 0 else batch.select_packets(a, batch.n_packets), out)
        return out

    def break_stream(self) -> list[Revolution]:
        """The stream paused or ended and goes on: the open revolution (if it holds samples)
        closes, incomplete, and the next one starts at the next ring start."""
        rev = self._close(closing_t=math.nan, reported=math.nan, complete=False)
        self._started = False
        self._t_start = math.nan
        return [rev] if rev is not None else []

    def _push(self, batch: PacketBatch, out: list[Revolution]) -> None:
        n = batch.n_packets
        cum = np.zeros(n + 1, np.int64)
        np.cumsum(np.where(batch.ring_start, 0, batch.lsn), out=cum[1:])
        prev = 0
        for r in np.flatnonzero(batch.ring_start).tolist():
            # The packets before this ring start go in first (closing the open revolution
            # wherever it reaches max_samples), so that the test below sees the same state
            # however the stream was cut into batches.
            self._append(batch, cum, prev, r, out)
            prev = r
            if self._started and self._ordinary < self.min_samples:
                self.stats.short_revolutions += 1  # too soon: damage, not a revolution
                continue
            t_ring = float(batch.t_s[batch.first_sample[r]])
            freq = float(batch.freq_hz[r])
            rev = self._close(closing_t=t_ring, reported=freq)
            if rev is not None:
                out.append(rev)
            self._started = True
            self._t_start = t_ring
        self._append(batch, cum, prev, n, out)

    def _append(self, batch: PacketBatch, cum: I64, a: int, b: int, out: list[Revolution]) -> None:
        """Packets ``a:b`` (a ring start only at ``a``) into the open revolution, closing it
        (incomplete) wherever it reaches ``max_samples``."""
        while a < b:
            need = self.max_samples - self._ordinary
            c = int(np.searchsorted(cum[a : b + 1], cum[a] + need, side="left")) + a
            if c > b:
                self._parts.append(batch.select_packets(a, b))
                self._ordinary += int(cum[b] - cum[a])
                return
            c = max(c, a + 1)
            self._parts.append(batch.select_packets(a, c))
            self._ordinary += int(cum[c] - cum[a])
            rev = self._close(closing_t=math.nan, reported=math.nan, complete=False)
            if rev is not None:
                out.append(rev)
            self.stats.split_revolutions += 1
            self._started = False
            self._t_start = math.nan
            a = c

    def finish(self) -> list[Revolution]:
        """Emit the open revolution (marked incomplete) if it holds any samples."""
        rev = self._close(closing_t=math.nan, reported=math.nan, complete=False)
        return [rev] if rev is not None else []

    def _close(self, closing_t: float, reported: float, complete: bool = True) -> Revolution | None:
        parts = PacketBatch.concat(self._parts)
        self._parts = []
        self._ordinary = 0
        if parts.n_samples == 0:
            return None
        started = self._started
        t0 = self._t_start if started else float(parts.t_s[0])
        measured = 1.0 / (closing_t - t0) if started and complete and closing_t > t0 else math.nan
        rev = Revolution(
            index=self._index,
            complete=complete and started,
            t_start_s=t0,
            t_s=parts.t_s,
            angle_deg=parts.angle_deg,
            distance_mm=parts.distance_mm,
            reported_freq_hz=reported if complete and started else math.nan,
            measured_freq_hz=measured,
        )
        self._index += 1
        return rev


@warmup_case
def _warm_decoder() -> None:
    """A ring start, a packet of 40 samples and a damaged one, fed in two pieces (the
    second cut inside a packet) and finished: both decoder kernels run."""
    data = (
        ring_start_packet(0.0, 6.0)
        + encode_packet(0x00, angle_to_raw(1.0), angle_to_raw(20.0), [4000] * 40)
        + b"\xaa\x55\x00\x05garbage"
        + encode_packet(0x00, angle_to_raw(21.0), angle_to_raw(25.0), [4000] * 5)
    )
    dec = StreamDecoder()
    dec.feed(data[:-7], 0)
    dec.feed(data[-7:], 20_000)
    dec.finish()
