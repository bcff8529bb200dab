"""YDLIDAR X2 serial protocol: packets, checksums, angles, revolutions, sample times.

The protocol as implemented here is the one in ``docs/protocol-x2.md`` (restated from the
vendor's development manual and SDK; see ``shared/research/x2-protocol.md``):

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

The decoder is vectorised over whole buffers: header candidates, validation, checksums,
angles and distances are numpy operations over every packet of a buffer at once; the only
Python loop runs over packets whose spans overlap (false ``AA 55`` inside data), which is rare.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from lidar_ips.errors import ProtocolError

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
    """Counters of everything the decoder saw; never reset implicitly."""

    bytes_in: int = 0
    packets: int = 0
    ring_starts: int = 0
    samples: int = 0
    valid_samples: int = 0
    out_of_range_samples: int = 0
    bytes_skipped: int = 0
    checksum_errors: int = 0
    lsn_errors: int = 0
    checkbit_errors: int = 0
    truncated_packets: int = 0
    info_frames: int = 0
    wrap_anomalies: int = 0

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
        return PacketBatch(
            i, np.zeros(0, np.uint8), i, f, f, np.zeros(0, bool), f, i, i, f, f, f
        )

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


@dataclass(frozen=True)
class _Scan:
    """Result of locating packets in a byte buffer (offsets relative to the buffer)."""

    starts: I64
    lsn: I64
    consumed: int
    stats: DecodeStats


def _words(buf: U8) -> U16:
    """Little-endian 16-bit word starting at every byte offset: (n-1,)."""
    if buf.size < 2:
        return np.zeros(0, np.uint16)
    return buf[:-1].astype(np.uint16) | (buf[1:].astype(np.uint16) << 8)


def _scan(buf: U8, words: U16, final: bool) -> _Scan:
    """Find the scan packets in ``buf``; see the module docstring for the rules.

    Every ``AA 55`` is a candidate. A candidate is rejected as soon as what it claims is
    known to be wrong (LSN, check bits, checksum); it is *pending* while its bytes are
    incomplete. Packets are accepted in stream order, each next one starting at or after
    the end of the previous; a candidate inside an accepted packet is data. Decoding stops
    at the first pending candidate not inside an accepted packet (``consumed``) unless
    ``final``, in which case pending candidates are truncated packets.
    """
    n = int(buf.size)
    stats = DecodeStats()
    if n < 2:
        consumed = 0 if (n == 1 and buf[0] == 0xAA and not final) else n
        stats.bytes_skipped = consumed
        return _Scan(np.zeros(0, np.int64), np.zeros(0, np.int64), consumed, stats)

    cand = np.flatnonzero((buf[:-1] == 0xAA) & (buf[1:] == 0x55)).astype(np.int64)

    has_lsn = cand + 3 < n
    lsn = np.zeros(cand.size, np.int64)
    lsn[has_lsn] = buf[cand[has_lsn] + 3]
    bad_lsn = has_lsn & ((lsn == 0) | (lsn > MAX_LSN))

    has_bits = cand + 6 < n
    cb = np.ones(cand.size, bool)
    hb = cand[has_bits]
    cb[has_bits] = ((buf[hb + 4] & 1) == 1) & ((buf[hb + 6] & 1) == 1)
    bad_bits = has_bits & ~cb & ~bad_lsn

    length = PACKET_HEADER_BYTES + 2 * lsn
    complete = has_lsn & (cand + length <= n) & ~bad_lsn & ~bad_bits
    cs_ok = np.zeros(cand.size, bool)
    ci = np.flatnonzero(complete)
    if ci.size:
        s = cand[ci]
        ln = lsn[ci]
        acc = words[s] ^ words[s + 2] ^ words[s + 4] ^ words[s + 6]
        j = np.arange(MAX_LSN, dtype=np.int64)
        idx = s[:, None] + PACKET_HEADER_BYTES + 2 * j[None, :]
        mask = j[None, :] < ln[:, None]
        sample_words = np.where(mask, words[np.where(mask, idx, 0)], 0).astype(np.uint16)
        acc = acc ^ np.bitwise_xor.reduce(sample_words, axis=1)
        cs_ok[ci] = acc == words[s + 8]
    valid = complete & cs_ok
    bad_cs = complete & ~cs_ok
    pending = ~(valid | bad_lsn | bad_bits | bad_cs)

    vs = cand[valid]
    ve = vs + length[valid]
    vl = lsn[valid]
    # Sequential acceptance; the loop only runs when some valid spans overlap.
    if vs.size > 1 and bool(np.any(vs[1:] < ve[:-1])):
        keep = np.zeros(vs.size, bool)
        pos = -1
        for i in range(vs.size):
            if vs[i] >= pos:
                keep[i] = True
                pos = int(ve[i])
        vs, ve, vl = vs[keep], ve[keep], vl[keep]

    def covered(points: I64) -> BOOL:
        """Which points lie strictly inside an accepted packet (start < p < end)."""
        if vs.size == 0 or points.size == 0:
            return np.zeros(points.size, bool)
        k = np.searchsorted(vs, points, side="right") - 1
        ok = k >= 0
        res = np.zeros(points.size, bool)
        res[ok] = (points[ok] < ve[k[ok]]) & (points[ok] != vs[k[ok]])
        return res

    stop = n
    pend = cand[pending]
    if pend.size and not final:
        free = pend[~covered(pend)]
        if free.size:
            stop = int(free[0])
    if stop == n and not final and buf[-1] == 0xAA and not bool(covered(np.array([n - 1]))[0]):
        stop = n - 1  # a lone 0xAA may be the first byte of the next header

    keep_acc = vs < stop
    vs, ve, vl = vs[keep_acc], ve[keep_acc], vl[keep_acc]

    # Rejections before the stop point that are not data of an accepted packet.
    def count(flag: BOOL) -> int:
        pts = cand[flag]
        pts = pts[pts < stop]
        return int(np.count_nonzero(~covered(pts)))

    stats.lsn_errors = count(bad_lsn)
    stats.checkbit_errors = count(bad_bits)
    stats.checksum_errors = count(bad_cs)
    if final:
        stats.truncated_packets = count(pending)
    stats.bytes_skipped = stop - int(np.sum(ve - vs))
    info = np.flatnonzero((buf[:-1] == 0xA5) & (buf[1:] == 0x5A)).astype(np.int64)
    info = info[info < stop]
    stats.info_frames = int(np.count_nonzero(~covered(info)))
    return _Scan(vs, vl, stop, stats)


def _decode_packets(
    buf: U8, words: U16, starts: I64, lsn: I64, base_offset: int
) -> tuple[PacketBatch, int, int]:
    """Fields, angles and distances of accepted packets (times filled in by the caller).

    Returns the batch (``t_s`` zeros), the count of wrap anomalies and of samples outside
    the rated range.
    """
    n_p = int(starts.size)
    ct = buf[starts + 2]
    fsa_raw = words[starts + 4].astype(np.int64)
    lsa_raw = words[starts + 6].astype(np.int64)
    fsa = (fsa_raw >> 1) / ANGLE_UNITS_PER_DEG
    lsa = (lsa_raw >> 1) / ANGLE_UNITS_PER_DEG
    diff = lsa - fsa
    diff = np.where(diff < 0, diff + 360.0, diff)
    first = np.zeros(n_p, np.int64)
    if n_p:
        np.cumsum(lsn[:-1], out=first[1:])
    m = int(lsn.sum())
    packet = np.repeat(np.arange(n_p, dtype=np.int64), lsn)
    i_in = np.arange(m, dtype=np.int64) - first[packet]
    raw = words[starts[packet] + PACKET_HEADER_BYTES + 2 * i_in]
    distance = raw * 0.25
    denom = np.maximum(lsn - 1, 1).astype(np.float64)
    angle = fsa[packet] + (diff / denom)[packet] * i_in
    angle += _CORRECTION_BY_WORD[raw]
    np.mod(angle, 360.0, out=angle)
    ring = (ct & 1).astype(bool)
    fbits = (ct >> 1).astype(np.float64)
    freq = np.where(ring & (fbits > 0), fbits / 10.0, np.nan)
    wrap = int(np.count_nonzero((diff / denom > MAX_PLAUSIBLE_STEP_DEG) & (lsn > 1)))
    oor = int(np.count_nonzero((raw > 0) & ((distance < RATED_MIN_MM) | (distance > RATED_MAX_MM))))
    batch = PacketBatch(
        offset=starts + base_offset,
        ct=ct,
        lsn=lsn,
        fsa_deg=fsa,
        lsa_deg=lsa,
        ring_start=ring,
        freq_hz=freq,
        first_sample=first,
        packet=packet,
        angle_deg=angle,
        distance_mm=distance,
        t_s=np.zeros(m, np.float64),
    )
    return batch, wrap, oor


@dataclass
class _Record:
    offset: int  # stream byte offset where the timed record starts
    t_s: float
    applied: bool = False


@dataclass
class StreamDecoder:
    """Streaming X2 decoder: feed byte chunks in order, get packets with sample times.

    ``feed(data, t_us)``: ``t_us`` is the record timestamp (node clock, microseconds since
    the start of the capture) of this chunk, or ``None`` for raw bytes. Partial packets are
    kept between calls; ``finish()`` flushes the tail (an incomplete packet there is counted
    as truncated). Results do not depend on how the stream is cut into chunks.
    """

    sample_rate_hz: float = SAMPLE_RATE_HZ
    stats: DecodeStats = field(default_factory=DecodeStats)
    _buf: bytearray = field(default_factory=bytearray)
    _buf_offset: int = 0  # stream offset of _buf[0]
    _records: list[_Record] = field(default_factory=list)
    _k: int = 0  # ordinary samples decoded so far
    _anchor_t: float = 0.0
    _anchor_k: int = 0

    @property
    def stream_offset(self) -> int:
        """Total bytes fed so far."""
        return self._buf_offset + len(self._buf)

    def feed(self, data: bytes | bytearray | memoryview, t_us: int | None = None) -> PacketBatch:
        if t_us is not None:
            self._records.append(_Record(self.stream_offset, t_us / 1e6))
        self._buf += data
        self.stats.bytes_in += len(data)
        return self._process(final=False)

    def finish(self) -> PacketBatch:
        """Decode what is left, treating an unfinished packet as truncated."""
        return self._process(final=True)

    # ------------------------------------------------------------------ internals

    def _process(self, final: bool) -> PacketBatch:
        buf = np.frombuffer(bytes(self._buf), dtype=np.uint8)
        words = _words(buf)
        scan = _scan(buf, words, final)
        batch, wrap, oor = _decode_packets(buf, words, scan.starts, scan.lsn, self._buf_offset)
        self._assign_times(batch)
        st = scan.stats
        st.packets = batch.n_packets
        st.ring_starts = int(np.count_nonzero(batch.ring_start))
        st.samples = batch.n_samples
        st.valid_samples = int(np.count_nonzero(batch.distance_mm > 0))
        st.out_of_range_samples = oor
        st.wrap_anomalies = wrap
        self.stats.add(st)
        consumed_global = self._buf_offset + scan.consumed
        del self._buf[: scan.consumed]
        self._buf_offset = consumed_global
        self._prune_records(consumed_global)
        return batch

    def _assign_times(self, batch: PacketBatch) -> None:
        n_p = batch.n_packets
        if n_p == 0:
            return
        ordinary = np.where(batch.ring_start, 0, batch.lsn)
        k_before = self._k + np.concatenate(([0], np.cumsum(ordinary)[:-1]))
        anchor_t = np.full(n_p, np.nan)
        anchor_k = np.zeros(n_p, np.int64)
        if self._records:
            rec_off = np.array([r.offset for r in self._records], np.int64)
            ri = np.searchsorted(rec_off, batch.offset, side="right") - 1
            first_of_rec = np.ones(n_p, bool)
            first_of_rec[1:] = ri[1:] != ri[:-1]
            for p in np.flatnonzero(first_of_rec & (ri >= 0)):
                rec = self._records[int(ri[p])]
                if rec.applied:
                    continue
                rec.applied = True
                anchor_t[p] = rec.t_s
                anchor_k[p] = k_before[p]
        # Forward-fill anchors; packets before the first new anchor keep the carried one.
        has = ~np.isnan(anchor_t)
        idx = np.where(has, np.arange(n_p), -1)
        np.maximum.accumulate(idx, out=idx)
        carried = idx < 0
        at = np.where(carried, self._anchor_t, anchor_t[np.maximum(idx, 0)])
        ak = np.where(carried, self._anchor_k, anchor_k[np.maximum(idx, 0)])
        t_packet = at + (k_before - ak) / self.sample_rate_hz
        m = batch.n_samples
        i_in = np.arange(m, dtype=np.int64) - batch.first_sample[batch.packet]
        step = np.where(batch.ring_start, 0.0, 1.0 / self.sample_rate_hz)[batch.packet]
        batch.t_s[:] = t_packet[batch.packet] + i_in * step
        self._k = int(k_before[-1] + ordinary[-1])
        self._anchor_t = float(at[-1])
        self._anchor_k = int(ak[-1])

    def _prune_records(self, consumed: int) -> None:
        kept: list[_Record] = []
        for i, r in enumerate(self._records):
            nxt = self._records[i + 1].offset if i + 1 < len(self._records) else None
            if r.offset >= consumed:
                kept.append(r)
            elif not r.applied and (nxt is None or nxt > consumed):
                kept.append(r)
        self._records = kept


def decode_bytes(data: bytes, t_us: int | None = None) -> tuple[PacketBatch, DecodeStats]:
    """Decode a complete byte string (one call, flushed)."""
    dec = StreamDecoder()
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
    batch, stats = decode_bytes(packet)
    if batch.n_packets != 1:
        cs = int.from_bytes(packet[8:10], "little")
        raise ProtocolError(f"checksum mismatch (field 0x{cs:04x})")
    freq = float(batch.freq_hz[0])
    return DecodedPacket(
        ct=int(batch.ct[0]),
        lsn=lsn,
        ring_start=bool(batch.ring_start[0]),
        freq_hz=None if math.isnan(freq) else freq,
        fsa_deg=float(batch.fsa_deg[0]),
        lsa_deg=float(batch.lsa_deg[0]),
        checksum=int.from_bytes(packet[8:10], "little"),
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

    @property
    def valid(self) -> BOOL:
        return self.distance_mm > 0

    @property
    def freq_hz(self) -> float:
        """CT frequency when the X2 reports one, else the measured one (NaN if neither)."""
        if not math.isnan(self.reported_freq_hz):
            return self.reported_freq_hz
        return self.measured_freq_hz


@dataclass
class RevolutionAssembler:
    """Groups decoded packets into revolutions, delimited by CT bit 0 (never by angle)."""

    _parts: list[PacketBatch] = field(default_factory=list)
    _started: bool = False  # the open revolution began with a ring start
    _t_start: float = math.nan
    _index: int = 0

    def push(self, batch: PacketBatch) -> list[Revolution]:
        out: list[Revolution] = []
        rings = np.flatnonzero(batch.ring_start)
        prev = 0
        for r in rings:
            r = int(r)
            if r > prev:
                self._parts.append(batch.select_packets(prev, r))
            t_ring = float(batch.t_s[batch.first_sample[r]])
            freq = float(batch.freq_hz[r])
            rev = self._close(closing_t=t_ring, reported=freq)
            if rev is not None:
                out.append(rev)
            self._started = True
            self._t_start = t_ring
            prev = r
        if prev < batch.n_packets:
            self._parts.append(batch.select_packets(prev, batch.n_packets))
        return out

    def finish(self) -> list[Revolution]:
        """Emit the open revolution (marked incomplete) if it holds any samples."""
        rev = self._close(closing_t=math.nan, reported=math.nan, complete=False)
        return [rev] if rev is not None else []

    def _close(self, closing_t: float, reported: float, complete: bool = True) -> Revolution | None:
        parts = PacketBatch.concat(self._parts)
        self._parts = []
        if parts.n_samples == 0:
            return None
        started = self._started
        t0 = self._t_start if started else float(parts.t_s[0])
        measured = (
            1.0 / (closing_t - t0)
            if started and complete and closing_t > t0
            else math.nan
        )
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
