"""The node's half of the node ingest protocol, in Python (pure): the reference encoder.

The same logic as the firmware core (issue 17) so that both sides can be tested against each
other in memory, and so that ``lidar-ips node stream`` and the simulated nodes speak exactly
what an ESP32 speaks:

* :class:`X2Framer` finds whole, valid X2 packets in a byte stream (``AA 55`` hunt, LSN,
  check bits, checksum; a rejected candidate is a dropped packet, the hunt resumes one byte
  after its ``AA``).
* :class:`NodeUplink` stamps each packet with the node clock at its first sample, packs
  packets into DATA frames (closed when the next packet would not fit, or when the first
  packet's last byte is ``flush_after_us`` old; DATA_COMPACT frames once a gateway's
  WELCOME said it speaks minor 1, 8 bytes less a frame), keeps every frame in a ring until it is
  acknowledged (the oldest dropped, and counted, when the ring is full), says HELLO on each
  connection and, after WELCOME, resends the ring from the gateway's resume point before
  streaming new frames.

Calls return the encoded messages to send now, in order; the caller owns the socket and the
clock (``now_us``: node clock, us since boot, the same clock as the stamps).
"""

from __future__ import annotations

import sys
from collections import deque
from dataclasses import dataclass, field

from lidar_ips.errors import FrameError
from lidar_ips.protocol import (
    DATA_HEADER_BYTES,
    DEFAULT_FLUSH_AFTER_US,
    DEFAULT_MAX_FRAME_BYTES,
    DEFAULT_RING_BYTES,
    RSSI_UNKNOWN,
    SEQ_MAX,
    U16_MAX,
    U48_MAX,
    X2_BYTE_US,
    X2_MAX_LSN,
    X2_PACKET_HEADER_BYTES,
    X2_SAMPLE_RATE_HZ,
    Ack,
    DataFlag,
    DataFrame,
    ErrorMessage,
    Hello,
    MessageType,
    StatusFrame,
    Welcome,
    decode_gateway_message,
    field_offsets,
)

_FLAGS_AT = field_offsets(DataFrame.kind)["flags"]
_TYPE_AT = field_offsets(DataFrame.kind)["type"]
_LITTLE = sys.byteorder == "little"


@dataclass(frozen=True)
class FramedPacket:
    """One valid X2 packet: its bytes, stream offset of its ``AA``, sample count, ring flag."""

    data: bytes
    offset: int
    lsn: int
    ring_start: bool


@dataclass
class X2Framer:
    """Whole valid X2 packets out of a byte stream fed in any chunks (docs/protocol-x2.md)."""

    dropped_packets: int = 0  # candidates rejected: LSN, check bit or checksum
    bytes_skipped: int = 0  # bytes in no packet (garbage, A5 5A frames, rejected headers)
    _buf: bytearray = field(default_factory=bytearray)
    _base: int = 0  # stream offset of _buf[0]

    @property
    def stream_offset(self) -> int:
        return self._base + len(self._buf)

    def feed(self, data: bytes | bytearray | memoryview) -> list[FramedPacket]:
        buf = self._buf
        buf += data
        out: list[FramedPacket] = []
        pos = 0
        size = len(buf)
        while True:
            i = buf.find(b"\xaa\x55", pos)
            if i < 0:
                # keep a trailing AA: it may be the first half of a header
                keep = size - 1 if size > pos and buf[size - 1] == 0xAA else size
                self.bytes_skipped += keep - pos
                pos = keep
                break
            self.bytes_skipped += i - pos
            pos = i
            if size - i < X2_PACKET_HEADER_BYTES:
                break
            lsn = buf[i + 3]
            if not 1 <= lsn <= X2_MAX_LSN or not (buf[i + 4] & 1 and buf[i + 6] & 1):
                self._reject()
                pos = i + 1
                continue
            end = i + X2_PACKET_HEADER_BYTES + 2 * lsn
            if end > size:
                break
            packet = bytes(buf[i:end])
            if _xor_words(packet) != 0:  # CS is the XOR of every other word
                self._reject()
                pos = i + 1
                continue
            out.append(FramedPacket(packet, self._base + i, lsn, bool(packet[2] & 1)))
            pos = end
        del buf[:pos]
        self._base += pos
        return out

    def _reject(self) -> None:
        self.dropped_packets += 1
        self.bytes_skipped += 1


def _xor_words(packet: bytes) -> int:
    words = memoryview(packet).cast("H")
    x = 0
    for w in words:
        x ^= w
    return x if _LITTLE else int.from_bytes(x.to_bytes(2, "big"), "little")


@dataclass(frozen=True)
class UplinkConfig:
    """``max_frame_bytes`` until a WELCOME says otherwise; ``flush_after_us``: the framing
    latency budget; ``ring_bytes``: unacknowledged frames kept (encoded size)."""

    max_frame_bytes: int = DEFAULT_MAX_FRAME_BYTES
    flush_after_us: int = DEFAULT_FLUSH_AFTER_US
    ring_bytes: int = DEFAULT_RING_BYTES
    sample_rate_hz: int = X2_SAMPLE_RATE_HZ


@dataclass
class UplinkCounters:
    """The node's totals since boot (they go into STATUS)."""

    frames: int = 0
    packets: int = 0
    ring_dropped_frames: int = 0
    frames_sent: int = 0
    frames_resent: int = 0
    acks: int = 0
    errors_received: int = 0
    connections: int = 0
    uart_errors: int = 0
    uart_overruns: int = 0
    bad_gateway_messages: int = 0


@dataclass
class _Slot:
    seq: int
    data: bytearray
    sent: bool = False


class NodeUplink:
    """One node's framing, ring and resend logic (see the module docstring)."""

    def __init__(self, boot_id: int, config: UplinkConfig | None = None) -> None:
        self.boot_id = boot_id
        self.config = config or UplinkConfig()
        self.framer = X2Framer()
        self.counters = UplinkCounters()
        self.next_seq = 0
        self.ring: deque[_Slot] = deque()
        self.ring_size = 0
        self.max_frame_bytes = self.config.max_frame_bytes
        self.welcome: Welcome | None = None
        self.last_error: ErrorMessage | None = None
        self._state = "offline"  # offline -> hello_sent -> streaming
        self._packets: list[FramedPacket] = []
        self._stamp_us = 0
        self._first_done_us = 0
        self._frame_bytes = 0
        self._dropped_reported = 0
        self._uart_reported = 0
        # sample-time anchoring (feed_samples): same rule as the .x2t decoder
        self._records: list[tuple[int, int]] = []  # (stream offset, t_us)
        self._anchor_us = 0.0
        self._anchor_k = 0
        self._k = 0  # ordinary samples framed so far
        self._last_ack_us = 0
        # DATA_COMPACT once a gateway said it speaks minor 1 (before any WELCOME: DATA,
        # which every gateway takes)
        self.compact = False

    # ------------------------------------------------------------------ properties

    @property
    def streaming(self) -> bool:
        return self._state == "streaming"

    @property
    def oldest_seq(self) -> int:
        return self.ring[0].seq if self.ring else self.next_seq

    # ------------------------------------------------------------------ X2 bytes in

    def feed_samples(
        self, data: bytes | bytearray | memoryview, t_us: int | None, now_us: int
    ) -> list[bytes]:
        """X2 bytes whose timing is known by sample (a capture, the simulator).

        ``t_us``: node-clock time of the first sample of the first packet that starts in
        ``data`` (the ``.x2t`` record rule), or None to continue by counting samples at
        ``sample_rate_hz``. ``now_us``: when these bytes became available.
        """
        if t_us is not None:
            self._records.append((self.framer.stream_offset, t_us))
        stamps: list[int] = []
        packets = self.framer.feed(data)
        for p in packets:
            if self._records and self._records[0][0] <= p.offset:
                # the latest record at or before this packet anchors it (earlier ones
                # have no packet of their own)
                while len(self._records) > 1 and self._records[1][0] <= p.offset:
                    self._records.pop(0)
                self._anchor_us, self._anchor_k = float(self._records.pop(0)[1]), self._k
            stamp = self._anchor_us + (self._k - self._anchor_k) * 1e6 / self.config.sample_rate_hz
            stamps.append(round(stamp))
            if not p.ring_start:
                self._k += p.lsn
        return self._add(packets, stamps, now_us)

    def feed_received(self, data: bytes | bytearray | memoryview, rx_end_us: int) -> list[bytes]:
        """X2 bytes off a UART, the last of them received at node time ``rx_end_us``.

        A packet's first sample is stamped ``t_header - LSN * 1e6 / 3000`` us (0 samples
        for a ring start): the X2 sends a packet once its samples are taken, and its first
        header byte arrived ``(bytes after it) * 87 us`` before the end of the chunk (the
        clock-stamp rule of docs/protocol.md).
        """
        packets = self.framer.feed(data)
        end = self.framer.stream_offset
        rate = self.config.sample_rate_hz
        stamps = [
            max(
                0,
                rx_end_us
                - (end - p.offset) * X2_BYTE_US
                - (0 if p.ring_start else p.lsn * 1_000_000 // rate),
            )
            for p in packets
        ]
        return self._add(packets, stamps, rx_end_us)

    def note_uart_errors(self, errors: int, overruns: int = 0) -> None:
        """UART error events reported by the driver (overruns are counted in both)."""
        self.counters.uart_errors += errors
        self.counters.uart_overruns += overruns

    def poll(self, now_us: int) -> list[bytes]:
        """The timer: close a frame whose first packet has waited ``flush_after_us``."""
        out: list[bytes] = []
        if self._packets and now_us - self._first_done_us >= self.config.flush_after_us:
            self._close(out)
        return out

    def flush_due_us(self) -> int | None:
        """Node time at which :meth:`poll` closes the open frame; None when none is open
        (a client sleeps until then instead of polling on a fixed tick)."""
        return self._first_done_us + self.config.flush_after_us if self._packets else None

    def flush(self) -> list[bytes]:
        """Close the open frame now, however young (the end of a finite source)."""
        out: list[bytes] = []
        if self._packets:
            self._close(out)
        return out

    @property
    def unacked_sent(self) -> int:
        """Frames in the ring that went out at least once and have no ACK yet."""
        return sum(1 for s in self.ring if s.sent)

    def ack_overdue(self, now_us: int, timeout_us: int) -> bool:
        """Frames are outstanding on a streaming link and no ACK came for ``timeout_us``."""
        sent = any(s.sent for s in self.ring)
        return self.streaming and sent and now_us - self._last_ack_us >= timeout_us

    def _add(self, packets: list[FramedPacket], stamps: list[int], now_us: int) -> list[bytes]:
        out: list[bytes] = []
        limit = self.max_frame_bytes - DATA_HEADER_BYTES
        for p, stamp in zip(packets, stamps, strict=True):
            if self._packets and self._frame_bytes + len(p.data) > limit:
                self._close(out)
            if not self._packets:
                self._stamp_us = stamp
                self._first_done_us = now_us
            self._packets.append(p)
            self._frame_bytes += len(p.data)
            self.counters.packets += 1
        if self._packets and now_us - self._first_done_us >= self.config.flush_after_us:
            self._close(out)
        return out

    def _close(self, out: list[bytes]) -> None:
        """Make the frame of the packets gathered, ring it, and send it when streaming."""
        c = self.counters
        dropped = self.framer.dropped_packets - self._dropped_reported
        uart = c.uart_errors - self._uart_reported
        self._dropped_reported += dropped
        self._uart_reported += uart
        if self.next_seq > SEQ_MAX:
            raise FrameError("the stream's sequence numbers are used up: draw a new boot_id")
        frame = DataFrame(
            seq=self.next_seq,
            node_clock_us=self._stamp_us,
            packet_count=len(self._packets),
            payload=b"".join(p.data for p in self._packets),
            dropped_packets=min(dropped, U16_MAX),
            uart_errors=min(uart, U16_MAX),
            compact=self.compact and self._stamp_us <= U48_MAX,
        )
        self.next_seq += 1
        self._packets = []
        self._frame_bytes = 0
        c.frames += 1
        slot = _Slot(frame.seq, bytearray(frame.encode()))
        self.ring.append(slot)
        self.ring_size += len(slot.data)
        while self.ring_size > self.config.ring_bytes:
            self._drop_oldest()
        if self.streaming and self.ring and self.ring[-1] is slot:
            out.append(self._send(slot))

    def _drop_oldest(self) -> None:
        old = self.ring.popleft()
        self.ring_size -= len(old.data)
        self.counters.ring_dropped_frames += 1

    def _send(self, slot: _Slot) -> bytes:
        if slot.sent:
            slot.data[_FLAGS_AT] |= DataFlag.RESENT
            self.counters.frames_resent += 1
        slot.sent = True
        self.counters.frames_sent += 1
        return bytes(slot.data)

    # ------------------------------------------------------------------ connection

    def connect(self) -> bytes:
        """A socket opened: the HELLO to send first (then wait for WELCOME)."""
        self.counters.connections += 1
        self._state = "hello_sent"
        return Hello(self.boot_id, self.oldest_seq, self.next_seq).encode()

    def disconnect(self) -> None:
        self._state = "offline"

    def on_message(self, data: bytes, now_us: int) -> list[bytes]:
        """A gateway message: WELCOME starts streaming (the ring is resent), ACK frees."""
        try:
            msg = decode_gateway_message(data)
        except FrameError:
            self.counters.bad_gateway_messages += 1
            return []
        out: list[bytes] = []
        if isinstance(msg, ErrorMessage):
            self.counters.errors_received += 1
            self.last_error = msg
        elif msg.boot_id != self.boot_id:
            self.counters.bad_gateway_messages += 1  # about another stream of ours
        elif isinstance(msg, Welcome):
            if self._state != "hello_sent":
                self.counters.bad_gateway_messages += 1
                return out
            self.welcome = msg
            self.max_frame_bytes = min(self.config.max_frame_bytes, msg.max_frame_bytes)
            self._free_below(msg.resume_seq)
            # Frames built for a larger limit than this gateway takes are dropped (counted),
            # and DATA_COMPACT frames when it speaks only 1.0 (it could not read them).
            self.compact = msg.minor >= 1
            kept = deque(
                s
                for s in self.ring
                if len(s.data) <= msg.max_frame_bytes
                and (self.compact or s.data[_TYPE_AT] != MessageType.DATA_COMPACT)
            )
            self.counters.ring_dropped_frames += len(self.ring) - len(kept)
            self.ring = kept
            self.ring_size = sum(len(s.data) for s in kept)
            self._state = "streaming"
            self._last_ack_us = now_us
            out.extend(self._send(s) for s in self.ring)
        elif isinstance(msg, Ack):
            self.counters.acks += 1
            self._last_ack_us = now_us
            self._free_below(msg.next_seq)
        return out

    def _free_below(self, seq: int) -> None:
        while self.ring and self.ring[0].seq < seq:
            old = self.ring.popleft()
            self.ring_size -= len(old.data)

    # ------------------------------------------------------------------ status

    def status(
        self,
        node_clock_us: int,
        firmware_version: str,
        *,
        free_heap_bytes: int = 0,
        min_free_heap_bytes: int = 0,
        scan_freq_centihz: int = 0,
        motor_duty_permille: int = U16_MAX,
        rssi_dbm: int = RSSI_UNKNOWN,
        reset_reason: int = 0,
        uptime_s: int | None = None,
    ) -> bytes:
        """The STATUS message from this uplink's counters and the platform's readings.

        ``uptime_s``: seconds since the node started (default: the node clock, us since
        boot, as on the ESP32; a host client passes its own run time)."""
        c = self.counters
        return StatusFrame(
            node_clock_us=node_clock_us,
            uptime_s=node_clock_us // 1_000_000 if uptime_s is None else uptime_s,
            free_heap_bytes=free_heap_bytes,
            min_free_heap_bytes=min_free_heap_bytes,
            uart_overruns=c.uart_overruns,
            uart_errors=c.uart_errors,
            dropped_packets=self.framer.dropped_packets,
            ring_dropped_frames=c.ring_dropped_frames,
            reconnects=max(0, c.connections - 1),
            ring_frames=min(len(self.ring), U16_MAX),
            scan_freq_centihz=scan_freq_centihz,
            motor_duty_permille=motor_duty_permille,
            rssi_dbm=rssi_dbm,
            reset_reason=reset_reason,
            firmware_version=firmware_version,
        ).encode()
