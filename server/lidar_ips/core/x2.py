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
_LSN_OK: BOOL = (_CT >= 1) & (_CT <= MAX_LSN)
_STEP_DIVISOR: F64 = np.where(_CT > 1, _CT - 1.0, np.inf)
"""LSN -> LSN - 1; inf for LSN <= 1 so the step of a one-sample packet is 0 (its angle is FSA)."""
_OUT_OF_RANGE_WORD: BOOL = np.zeros(65536, bool)
_OUT_OF_RANGE_WORD[1 : round(RATED_MIN_MM * 4)] = True
_OUT_OF_RANGE_WORD[round(RATED_MAX_MM * 4) + 1 :] = True
"""Distance word -> a return outside the rated 120..8000 mm (kept, counted)."""
del _CT

_PAD = bytes(128)
"""Zero bytes appended to every working buffer, more than a packet (90 bytes): the gathers a
header candidate makes (its header and checksum words) then stay in bounds unmasked."""
_BLOCK_BYTES = 65536
"""Feeds are decoded in blocks of at most this many new bytes, so temporaries stay small
(fresh multi-megabyte arrays cost a page fault per 4 KiB; measured slower above ~128 KiB)."""
_INDEX = np.arange((_BLOCK_BYTES + len(_PAD)) // 2 + 1, dtype=np.int64)
"""0, 1, 2, ... longer than the samples of any block (sliced, never recomputed)."""
_BELOW_360 = math.nextafter(360.0, 0.0)
_HEADER_WORDS = np.arange(4, dtype=np.int64)
_NONE = np.zeros(0, np.int64)


def _wrap_360(angle: F64) -> None:
    """Reduce angles into [0, 360) in place, with exactly the values of ``np.mod``.

    Subtracting 360 (a multiple of the ulp) from ``a >= 360`` is exact, so repeated steps
    give ``a - 360 k`` like ``fmod``; for ``a < 0`` the additions are exact until the last,
    which rounds as ``np.mod`` does and may round a tiny negative up to 360.0 (clamped to
    the double below). In-spec packets give angles in [-8, 810): at most two steps, and the
    masks cost a third of ``np.mod`` because nearly every angle is already in range.
    """
    while True:
        hi = angle >= 360.0
        if not hi.any():
            break
        np.subtract(angle, 360.0, out=angle, where=hi)
    lo = angle < 0.0
    if lo.any():
        neg = lo
        while neg.any():
            np.add(angle, 360.0, out=angle, where=neg)
            neg = angle < 0.0
        np.minimum(angle, _BELOW_360, out=angle, where=lo)


def _word_table(arr: U8) -> tuple[U16, int]:
    """Every little-endian 16-bit word of ``arr``, split by parity: ``(words, half)``.

    The word starting at byte ``p`` is ``words[(p >> 1) + (p & 1) * half]``; a packet's
    words all share its start's parity, so they are consecutive entries of ``words``.
    """
    le16 = np.dtype("<u2")
    even = arr[: arr.size // 2 * 2].view(le16)
    odd = arr[1 : 1 + (arr.size - 1) // 2 * 2].view(le16)
    words: U16 = np.concatenate((even, odd))
    return words, int(even.size)


@dataclass(frozen=True)
class _Located:
    """Packets accepted in a working buffer (buffer-relative) and how much of it is done."""

    starts: I64
    lsn: I64
    word0: I64  # index into the word table of each packet's first word (its AA 55)
    head: U16  # (n_p, 4) header words: PH, CT | LSN << 8, FSA, LSA
    n_samples: int
    consumed: int


@dataclass(frozen=True)
class _Buffer:
    """One working buffer: the kept tail plus new bytes, then ``_PAD`` zero bytes."""

    blob: bytes
    n: int  # bytes of data (without the padding)
    arr: U8  # the same bytes as uint8, read-only view
    words: U16  # word table, see _word_table
    half: int

    @staticmethod
    def of(tail: bytes, data: bytes | bytearray | memoryview) -> _Buffer:
        blob = b"".join((tail, data, _PAD))
        arr = np.frombuffer(blob, np.uint8)
        words, half = _word_table(arr)
        return _Buffer(blob, len(blob) - len(_PAD), arr, words, half)


def _locate(buf: _Buffer, final: bool, st: DecodeStats) -> _Located:
    """Find the scan packets among the first ``buf.n`` bytes of the buffer.

    Every ``AA 55`` is a candidate; it is rejected as soon as what it claims is known to be
    wrong, in the order LSN (0 or > 40), check bits (bit 0 of bytes 4 and 6), checksum; it
    is *pending* while the bytes a test needs have not arrived. Valid candidates are
    accepted in stream order, each at or after the end of the previous one; a candidate
    strictly inside an accepted packet is sample data (neither decoded nor counted). This
    equals the sequential rule "on a rejection resume one byte after the AA".

    Decoding stops (``consumed``) at the first pending candidate that is not data, or
    before a final lone ``AA``/``A5`` that may start a header, unless ``final``: then
    pending candidates are truncated packets. Counters of the decided part go into ``st``.
    """
    arr, n, words, half = buf.arr, buf.n, buf.words, buf.half
    if n >= 2:
        hits = np.flatnonzero(arr[: n - 1] == 0xAA)
        cand = hits[arr[hits + 1] == 0x55]
    else:
        cand = _NONE
    k = int(cand.size)
    stop = n
    if k == 0:
        vs = ve = vl = vw = _NONE
        head = np.zeros((0, 4), np.uint16)
    else:
        w0 = cand >> 1
        w0 += (cand & 1) * half
        head = words[w0[:, None] + _HEADER_WORDS]
        lsn = (head[:, 1] >> 8).astype(np.int64)
        length = 2 * lsn + PACKET_HEADER_BYTES
        fits = length <= n - cand
        lsn_ok = _LSN_OK[lsn]
        bits_ok = (head[:, 2] & head[:, 3] & 1).astype(bool)
        cs_ok = _checksums_ok(words, w0, lsn)
        valid = fits & lsn_ok & bits_ok & cs_ok
        n_valid = int(np.count_nonzero(valid))
        last_only = n_valid == k - 1 and not valid[-1]
        if n_valid == k:
            vs, vl, vw, vlen = cand, lsn, w0, length
        elif last_only:
            vs, vl, vw, vlen, head = cand[:-1], lsn[:-1], w0[:-1], length[:-1], head[:-1]
        else:
            vs, vl, vw, vlen, head = cand[valid], lsn[valid], w0[valid], length[valid], head[valid]
        ve = vs + vlen
        if vs.size > 1 and (vs[1:] < ve[:-1]).any():
            # Sequential acceptance; only when a valid candidate lies inside another.
            keep = np.zeros(vs.size, bool)
            pos = -1
            for i, (s_i, e_i) in enumerate(zip(vs.tolist(), ve.tolist(), strict=True)):
                if s_i >= pos:
                    keep[i] = True
                    pos = e_i
            vs, ve, vl, vw, head = vs[keep], ve[keep], vl[keep], vw[keep], head[keep]
        if last_only:
            # Usually the packet cut by the end of the chunk: classify it alone.
            c, r, ln = int(cand[-1]), n - int(cand[-1]), int(lsn[-1])
            ok_l = bool(lsn_ok[-1])
            ok_b = bool(bits_ok[-1])
            inside = bool(ve.size) and int(vs[-1]) < c < int(ve[-1])
            if not inside:
                if r > 3 and not ok_l:
                    st.lsn_errors += 1
                elif r > 6 and not ok_b:
                    st.checkbit_errors += 1
                elif r >= 2 * ln + PACKET_HEADER_BYTES:
                    st.checksum_errors += 1
                elif final:
                    st.truncated_packets += 1
                else:
                    stop = c
        elif n_valid != k:
            known_lsn = n - cand > 3
            bad_lsn = known_lsn & ~lsn_ok
            bad_bits = (n - cand > 6) & lsn_ok & ~bits_ok
            bad_cs = fits & lsn_ok & bits_ok & ~cs_ok
            pending = ~(valid | bad_lsn | bad_bits | bad_cs)
            free = ~_covered(vs, ve, cand)
            if not final:
                fp = np.flatnonzero(pending & free)
                if fp.size:
                    stop = int(cand[fp[0]])
            decided = free & (cand < stop)
            st.lsn_errors += int(np.count_nonzero(bad_lsn & decided))
            st.checkbit_errors += int(np.count_nonzero(bad_bits & decided))
            st.checksum_errors += int(np.count_nonzero(bad_cs & decided))
            if final:
                st.truncated_packets += int(np.count_nonzero(pending & decided))
            if stop < n:
                keep_acc = vs < stop
                vs, ve, vl, vw, head = (
                    vs[keep_acc],
                    ve[keep_acc],
                    vl[keep_acc],
                    vw[keep_acc],
                    head[keep_acc],
                )
    if (
        stop == n
        and n
        and not final
        and arr[n - 1] in (0xAA, 0xA5)
        and not (ve.size and int(ve[-1]) == n)
    ):
        stop = n - 1  # may be the first byte of an AA 55 or A5 5A split by the chunking
    m = int(vl.sum())
    st.bytes_skipped += stop - PACKET_HEADER_BYTES * int(vs.size) - 2 * m
    info = _info_positions(buf, stop)
    if info.size:
        st.info_frames += int(np.count_nonzero(~_covered(vs, ve, info)))
    return _Located(vs, vl, vw, head, m, stop)


_FIND_BELOW = 4096
"""Buffers up to this size look for ``A5 5A`` with ``bytes.find`` (fewer calls), larger ones
with numpy (``bytes.find`` of a two-byte needle costs ~1 ns per byte here)."""


def _info_positions(buf: _Buffer, stop: int) -> I64:
    """Offsets ``i < stop`` of every ``A5 5A`` (response/info frame header) in the buffer."""
    blob, arr = buf.blob, buf.arr
    if stop <= _FIND_BELOW:
        j = blob.find(INFO_HEADER, 0, stop + 1)
        if j < 0:
            return _NONE
        found = []
        while j >= 0:
            found.append(j)
            j = blob.find(INFO_HEADER, j + 2, stop + 1)
        return np.array(found, np.int64)
    a5 = np.flatnonzero(arr[:stop] == 0xA5)
    res: I64 = a5[arr[a5 + 1] == 0x5A]
    return res


def _checksums_ok(words: U16, w0: I64, lsn: I64) -> BOOL:
    """Whether each candidate's CS field matches (meaningful where its words are present).

    CS is right iff the XOR of all the packet's words, CS included, is 0 (section 1.6 of the
    note: CS = XOR of the other words). ``reduceat`` over (start, end) pairs of the word
    table XORs every span in one call; spans are put in table order first so the pieces
    reduced between spans stay short (unsorted, they could span half the table each).
    """
    end = w0 + np.minimum(lsn, MAX_LSN)
    end += PACKET_HEADER_BYTES // 2
    order = None
    starts = w0
    if w0.size > 1 and not (w0[1:] >= w0[:-1]).all():
        order = np.argsort(w0, kind="stable")
        starts, end = w0[order], end[order]
    bounds = np.empty(2 * starts.size, np.int64)
    bounds[0::2] = starts
    bounds[1::2] = end
    xor = np.bitwise_xor.reduceat(words, bounds)[0::2]
    ok: BOOL = xor == 0
    if order is not None:
        unsorted = np.empty_like(ok)
        unsorted[order] = ok
        ok = unsorted
    return ok


def _covered(vs: I64, ve: I64, points: I64) -> BOOL:
    """Which points lie strictly inside an accepted packet (``vs < p < ve``)."""
    if vs.size == 0 or points.size == 0:
        return np.zeros(points.size, bool)
    j = np.searchsorted(vs, points, side="right") - 1
    jj = np.maximum(j, 0)
    res: BOOL = (j >= 0) & (points < ve[jj]) & (points != vs[jj])
    return res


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
        loc = _locate(buf, final, self.stats)
        base = self._tail_offset
        batch = self._decode(buf.words, loc, base) if loc.starts.size else PacketBatch.empty()
        self._tail = buf.blob[loc.consumed : buf.n]
        self._tail_offset = base + loc.consumed
        if self._records:
            self._prune_records(self._tail_offset)
        return batch

    def _decode(self, words: U16, loc: _Located, base: int) -> PacketBatch:
        """Fields, angles, distances and times of the accepted packets; updates counters.

        First level: ``A_i = FSA + i * diff / (LSN - 1)``, ``diff = LSA - FSA (+360 if < 0)``;
        second level: ``+ AngCorrect(d_i)`` (table by raw word), then into [0, 360).
        """
        st = self.stats
        lsn = loc.lsn
        n_p, m = int(lsn.size), loc.n_samples
        head = loc.head
        ct = (head[:, 1] & 0xFF).astype(np.uint8)
        fsa = _FIELD_DEG[head[:, 2]]
        lsa = _FIELD_DEG[head[:, 3]]
        diff = lsa - fsa
        diff += np.where(diff < 0.0, 360.0, 0.0)  # crosses 0 deg (SDK-doc rule, once)
        step = diff / _STEP_DIVISOR[lsn]
        cum = np.cumsum(lsn)
        first = cum - lsn
        ar = _INDEX[:m] if m <= _INDEX.size else np.arange(m, dtype=np.int64)
        i_in = ar - np.repeat(first, lsn)
        raw = words[np.repeat(loc.word0 + (PACKET_HEADER_BYTES // 2), lsn) + i_in]
        angle = np.repeat(step, lsn)
        angle *= i_in
        angle += np.repeat(fsa, lsn)
        angle += _CORRECTION_BY_WORD[raw]
        _wrap_360(angle)
        ring = _RING_BY_CT[ct]
        offsets = loc.starts + base
        t_packet, t_step = self._packet_times(offsets, ring, lsn)
        t_s = np.repeat(t_step, lsn)
        t_s *= i_in
        t_s += np.repeat(t_packet, lsn)

        st.packets += n_p
        st.ring_starts += int(np.count_nonzero(ring))
        st.samples += m
        st.valid_samples += int(np.count_nonzero(raw))
        st.out_of_range_samples += int(np.count_nonzero(_OUT_OF_RANGE_WORD[raw]))
        st.wrap_anomalies += int(np.count_nonzero(np.abs(step) > MAX_PLAUSIBLE_STEP_DEG))
        return PacketBatch(
            offset=offsets,
            ct=ct,
            lsn=lsn,
            fsa_deg=fsa,
            lsa_deg=lsa,
            ring_start=ring,
            freq_hz=_FREQ_BY_CT[ct],
            first_sample=first,
            packet=np.repeat(_INDEX[:n_p], lsn),
            angle_deg=angle,
            distance_mm=raw * 0.25,
            t_s=t_s,
        )

    def _packet_times(self, offsets: I64, ring: BOOL, lsn: I64) -> tuple[F64, F64]:
        """Time of each packet's first sample and the step between its samples (s).

        Ordinary sample ``k`` (counted over the stream) is at ``t_a + (k - k_a) / rate``
        where ``(t_a, k_a)`` is the latest anchor: a record's timestamp, set at the first
        packet that starts in the record. Ring-start packets occupy no sample slot (step 0,
        the time of the next ordinary sample).
        """
        n_p = int(offsets.size)
        ordinary = np.where(ring, 0, lsn)
        k_before = np.cumsum(ordinary)
        k_before -= ordinary
        k_before += self._k
        rate = self.sample_rate_hz
        anchors: list[tuple[int, float, int]] = []
        recs = self._records
        if recs:
            rec_off = [r.offset for r in recs]
            # First packet starting at or after each record's start.
            first_p = np.searchsorted(offsets, rec_off, side="left").tolist()
            for i, rec in enumerate(recs):
                p = first_p[i]
                if p >= n_p:
                    break  # later records start later still
                if rec.applied:
                    continue
                if i + 1 == len(recs) or int(offsets[p]) < rec_off[i + 1]:
                    rec.applied = True
                    anchors.append((p, rec.t_s, int(k_before[p])))
        at, ak = self._anchor_t, self._anchor_k
        if not anchors:
            t_packet = (k_before - ak) / rate
            t_packet += at
        else:
            t_packet = np.empty(n_p, np.float64)
            lo = 0
            for p, t_a, k_a in [*anchors, (n_p, math.nan, 0)]:
                if p > lo:
                    seg = (k_before[lo:p] - ak) / rate
                    seg += at
                    t_packet[lo:p] = seg
                at, ak, lo = t_a, k_a, p
            self._anchor_t, self._anchor_k = anchors[-1][1], anchors[-1][2]
        self._k = int(k_before[-1] + ordinary[-1])
        t_step = np.where(ring, 0.0, 1.0 / rate)
        return t_packet, t_step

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
