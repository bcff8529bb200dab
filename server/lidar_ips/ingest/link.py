"""The gateway's half of the node ingest protocol: one node's link state machine (pure).

The node's WebSocket handler drives a :class:`GatewayLink` per node: ``connected`` when a
socket opens, ``receive`` for every binary message, ``poll`` on a timer (time-based acks,
the hello timeout), ``disconnected`` when it closes, and ``take_packets`` whenever it wants
the decoded X2 packets (decoding is batched: one decoder pass over many small frames costs a
tenth of a pass per frame). The link never does I/O and never raises for what a node sends:
it returns :class:`LinkEvents` (messages to send back, frames delivered, a gap, a bad frame
described for the log, a close request) and keeps :class:`LinkCounters`.

Sequence rules (docs/protocol.md, "Sequence, acks and resend"). A stream is (node,
``boot_id``); within it every DATA frame has a ``seq`` from 0 up. WebSocket over TCP delivers
one connection's messages in order, and the node sends in ``seq`` order (its unacknowledged
ring first after a reconnect, then new frames), so a frame above ``next_seq`` means the
frames between were dropped by the node's ring: the gap is counted at once and the stream
moves on (holding frames back for a resend that cannot come would only add latency). A
frame below ``next_seq`` is a duplicate (already delivered) or late (inside a gap given up
on); both are counted and dropped. So every frame is delivered at most once, in ``seq``
order, and ``next_seq`` is what the ACKs carry.

The link's durable state is the resume point ``(boot_id, next_seq)`` (:meth:`to_state`):
checkpointed with the data it covers, it lets a restarted gateway resume a node without
asking for frames it already stored.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Any

from lidar_ips.core.capture import RecordClock
from lidar_ips.core.x2 import PacketBatch, StreamDecoder
from lidar_ips.errors import FrameError, FramePayloadError, FrameSequenceError, FrameVersionError
from lidar_ips.ingest.clock import ClockFit, NodeClock
from lidar_ips.protocol import (
    DEFAULT_ACK_EVERY_FRAMES,
    DEFAULT_ACK_INTERVAL_MS,
    DEFAULT_MAX_FRAME_BYTES,
    DEFAULT_STATUS_INTERVAL_S,
    HELLO_TIMEOUT_MS,
    MAGIC,
    MAX_FRAME_BYTES,
    MIN_MAX_FRAME_BYTES,
    VERSION_MINOR,
    Ack,
    CloseCode,
    DataFrame,
    ErrorMessage,
    GatewayMessage,
    Hello,
    MessageType,
    StatusFrame,
    Welcome,
    decode_node_message,
    field_offsets,
    walk_payload,
)

#: bytes of a rejected message shown in its log description
HEAD_BYTES_SHOWN = 32
#: gap ranges remembered (to tell a late frame from a duplicate, and for the status page)
GAPS_KEPT = 64
_SEQ_AT = field_offsets(MessageType.DATA)["seq"]
assert field_offsets(MessageType.DATA_COMPACT)["seq"] == _SEQ_AT  # the same place in both


@dataclass(frozen=True)
class LinkConfig:
    """What the gateway announces in WELCOME and enforces (limits from settings).

    ``max_frame_bytes``: the configured limit (MIN_MAX_FRAME_BYTES..MAX_FRAME_BYTES);
    ``ack_every_frames``/``ack_interval_ms``: ack after that many frames or that long after
    the first frame not yet acknowledged; ``report_interval_s``: at most one logged
    description and one ERROR reply per this many seconds (the counters count them all).
    """

    max_frame_bytes: int = DEFAULT_MAX_FRAME_BYTES
    ack_every_frames: int = DEFAULT_ACK_EVERY_FRAMES
    ack_interval_ms: int = DEFAULT_ACK_INTERVAL_MS
    status_interval_s: int = DEFAULT_STATUS_INTERVAL_S
    hello_timeout_ms: int = HELLO_TIMEOUT_MS
    decode: bool = True
    """Keep deliveries for :meth:`GatewayLink.take_packets`. The gateway passes False: it
    decodes on its engine workers, off the event loop, from ``LinkEvents.deliveries``."""
    report_interval_s: float = 10.0

    def __post_init__(self) -> None:
        if not MIN_MAX_FRAME_BYTES <= self.max_frame_bytes <= MAX_FRAME_BYTES:
            raise ValueError(
                f"max_frame_bytes must be {MIN_MAX_FRAME_BYTES}..{MAX_FRAME_BYTES}, "
                f"got {self.max_frame_bytes}"
            )
        # The WELCOME checks the remaining ranges; build one to fail here, at start-up.
        Welcome(1, 0, self.max_frame_bytes, self.ack_every_frames, self.ack_interval_ms,
                self.status_interval_s)  # fmt: skip


@dataclass
class LinkCounters:
    """Everything one node's link saw since the gateway started it (never reset).

    ``bad_frames`` are messages rejected whole (by ``FrameError`` class name in
    ``bad_by_kind``); ``payload_errors`` are delivered frames whose payload is not whole
    X2 packets; ``corrupt_packets`` are X2 candidates the decoder rejected (checksum, LSN,
    check bit) or found truncated; ``node_dropped_packets``/``node_uart_errors`` are the
    node's own counts, summed from delivered frames.
    """

    messages: int = 0
    bytes: int = 0
    frames: int = 0  # DATA frames delivered
    packets: int = 0  # packets the delivered frames declared
    duplicates: int = 0
    late_frames: int = 0
    gaps: int = 0
    frames_lost: int = 0
    bad_frames: int = 0
    bad_by_kind: dict[str, int] = field(default_factory=dict)
    payload_errors: int = 0
    corrupt_packets: int = 0
    node_dropped_packets: int = 0
    node_uart_errors: int = 0
    status_frames: int = 0
    hellos: int = 0
    streams: int = 0  # streams (boot ids) started
    connections: int = 0
    acks_sent: int = 0
    reports_suppressed: int = 0

    def as_dict(self) -> dict[str, Any]:
        out = dict(self.__dict__)
        out["bad_by_kind"] = dict(self.bad_by_kind)
        return out


@dataclass(frozen=True)
class Gap:
    """Frames ``first_seq..last_seq`` (inclusive) of stream ``boot_id`` that never came."""

    boot_id: int
    first_seq: int
    last_seq: int

    @property
    def frames(self) -> int:
        return self.last_seq - self.first_seq + 1


@dataclass(frozen=True)
class Delivery:
    """One DATA frame accepted in order: its payload goes to the decoder and the recorder.

    ``gateway_time_s``: the frame's first sample in gateway time (s since the epoch), from
    the node clock's fit at arrival. ``ring_start``: the payload holds a ring-start packet
    (so it may complete a revolution), or could not be walked (then it is assumed to).
    """

    boot_id: int
    frame: DataFrame
    arrival_s: float
    gateway_time_s: float
    ring_start: bool = True


@dataclass(frozen=True)
class BadFrame:
    """A message rejected (or a payload found malformed), described for the log.

    ``report``: whether this one should be logged (and answered with ERROR); at most one
    per ``report_interval_s``, the rest only counted.
    """

    node_id: str
    seq: int | None
    error: FrameError
    size: int
    head: bytes
    report: bool

    def describe(self) -> str:
        seq = "?" if self.seq is None else str(self.seq)
        return (
            f"node {self.node_id}: bad frame seq {seq} ({self.size} bytes, "
            f"{type(self.error).__name__}): {self.error}; first bytes {self.head.hex(' ')}"
        )


@dataclass(frozen=True)
class Close:
    code: CloseCode
    reason: str


@dataclass
class LinkEvents:
    """What one call produced; the handler sends ``replies`` and acts on the rest."""

    replies: list[GatewayMessage] = field(default_factory=list)
    deliveries: list[Delivery] = field(default_factory=list)
    gaps: list[Gap] = field(default_factory=list)
    bad: list[BadFrame] = field(default_factory=list)
    status: StatusFrame | None = None
    close: Close | None = None


@dataclass(frozen=True)
class DecodedPackets:
    """Packets of consecutive deliveries of one stream, sample times on the node clock.

    ``batch.t_s`` is node-clock seconds (monotonic per stream; what an engine wants);
    ``clock`` maps them to gateway time (``clock.to_gateway(t_s)``), None only before the
    first frame of the stream.
    """

    boot_id: int
    batch: PacketBatch
    clock: ClockFit | None


class GatewayLink:
    """One node's protocol state on the gateway; see the module docstring for the rules."""

    def __init__(
        self,
        node_id: str,
        config: LinkConfig | None = None,
        state: dict[str, Any] | None = None,
    ) -> None:
        self.node_id = node_id
        self.config = config or LinkConfig()
        self.counters = LinkCounters()
        self.boot_id: int | None = None
        self.next_seq = 0
        self.gaps: deque[Gap] = deque(maxlen=GAPS_KEPT)
        self.last_status: StatusFrame | None = None
        self.clock = NodeClock()
        self._decoder = StreamDecoder(clock=RecordClock(free_start=True))
        self._pending: list[Delivery] = []
        self._decoded_boot: int | None = None
        self._hello_seen = False
        self._hello_deadline_s: float | None = None
        self._minor = VERSION_MINOR
        self._unacked = 0
        self._unacked_since_s = 0.0
        self._last_report_s = -float("inf")
        if state is not None:
            self.boot_id = int(state["boot_id"]) if state["boot_id"] is not None else None
            self.next_seq = int(state["next_seq"])

    # ------------------------------------------------------------------ state

    def to_state(self) -> dict[str, Any]:
        """The resume point: everything of stream ``boot_id`` below ``next_seq`` is done."""
        return {"boot_id": self.boot_id, "next_seq": self.next_seq}

    @property
    def ready(self) -> bool:
        """A HELLO was accepted on the current connection."""
        return self._hello_seen

    # ------------------------------------------------------------------ connection

    def connected(self, now_s: float) -> None:
        """A new socket for this node opened (a previous one, if any, is gone)."""
        self.counters.connections += 1
        self._hello_seen = False
        self._hello_deadline_s = now_s + self.config.hello_timeout_ms / 1000
        self._unacked = 0

    def disconnected(self) -> None:
        self._hello_seen = False
        self._hello_deadline_s = None
        self._unacked = 0

    def poll(self, now_s: float) -> LinkEvents:
        """The timer: an ACK that is due, or a close for a connection that never said hello."""
        ev = LinkEvents()
        if (
            not self._hello_seen
            and self._hello_deadline_s is not None
            and now_s >= self._hello_deadline_s
        ):
            self._hello_deadline_s = None
            ev.close = Close(CloseCode.BAD_HELLO, "no valid HELLO in time")
        elif self._unacked and now_s - self._unacked_since_s >= self.config.ack_interval_ms / 1000:
            self._ack(ev)
        return ev

    # ------------------------------------------------------------------ messages

    def receive(self, data: bytes, now_s: float) -> LinkEvents:
        """Handle one binary message from the node that arrived at gateway time ``now_s``."""
        ev = LinkEvents()
        c = self.counters
        c.messages += 1
        c.bytes += len(data)
        try:
            msg = decode_node_message(data, self.config.max_frame_bytes)
        except FrameVersionError as exc:
            self._bad(ev, data, exc, now_s)
            ev.close = Close(CloseCode.VERSION_MISMATCH, str(exc)[:120])
            return ev
        except FrameError as exc:
            self._bad(ev, data, exc, now_s)
            return ev
        if isinstance(msg, Hello):
            self._hello(ev, msg, now_s)
        elif isinstance(msg, StatusFrame):
            c.status_frames += 1
            self.last_status = msg
            ev.status = msg
        elif not self._hello_seen or self.boot_id is None:
            self._bad(ev, data, FrameSequenceError("DATA before HELLO"), now_s)
        else:
            self._data(ev, msg, data, now_s)
        return ev

    def _hello(self, ev: LinkEvents, hello: Hello, now_s: float) -> None:
        c = self.counters
        c.hellos += 1
        same = hello.boot_id == self.boot_id and hello.next_seq >= self.next_seq
        if same:
            if hello.oldest_seq > self.next_seq:  # the node's ring dropped them meanwhile
                self._gap(ev, self.next_seq, hello.oldest_seq - 1)
                self.next_seq = hello.oldest_seq
        else:
            # A new boot (or a node whose story contradicts ours: start over rather than
            # wait for frames it says it never made). Frames before oldest_seq were never
            # seen by this gateway; nothing says whether another one stored them, so they
            # are not counted as a gap.
            self.boot_id = hello.boot_id
            self.next_seq = hello.oldest_seq
            self.clock = NodeClock()
            c.streams += 1
        self._hello_seen = True
        self._hello_deadline_s = None
        self._minor = min(hello.minor, VERSION_MINOR)
        self._unacked = 0
        cfg = self.config
        ev.replies.append(
            Welcome(
                hello.boot_id,
                self.next_seq,
                cfg.max_frame_bytes,
                cfg.ack_every_frames,
                cfg.ack_interval_ms,
                cfg.status_interval_s,
                minor=self._minor,
            )
        )

    def _data(self, ev: LinkEvents, frame: DataFrame, data: bytes, now_s: float) -> None:
        c = self.counters
        assert self.boot_id is not None
        seq = frame.seq
        if seq < self.next_seq:
            if any(
                g.first_seq <= seq <= g.last_seq for g in self.gaps if g.boot_id == self.boot_id
            ):
                c.late_frames += 1
            else:
                c.duplicates += 1
            # The node resends what we have: its ack was lost; count it toward the next one.
            self._count_unacked(ev, now_s)
            return
        if seq > self.next_seq:
            self._gap(ev, self.next_seq, seq - 1)
        self.next_seq = seq + 1
        ring_start = True
        packets = frame.packet_count
        try:
            n, ring_start = walk_payload(frame.payload)
            if packets is None:  # DATA_COMPACT states no count: the walk is it
                packets = n
            elif n != packets:
                raise FramePayloadError(f"payload holds {n} packets, the header says {packets}")
        except FrameError as exc:
            # Delivered anyway: the decoder resynchronises and keeps the good packets.
            ring_start = True
            c.payload_errors += 1
            self._bad(ev, data, exc, now_s, count=False)
        c.frames += 1
        c.packets += packets or 0  # a compact frame that does not walk: its count is unknown
        c.node_dropped_packets += frame.dropped_packets
        c.node_uart_errors += frame.uart_errors
        fit = self.clock.observe(frame.node_clock_us, now_s)
        d = Delivery(
            self.boot_id,
            frame,
            now_s,
            fit.to_gateway(frame.node_clock_us * 1e-6),
            ring_start,
        )
        ev.deliveries.append(d)
        if self.config.decode:
            self._pending.append(d)
        self._count_unacked(ev, now_s)

    # ------------------------------------------------------------------ decoding

    def take_packets(self) -> list[DecodedPackets]:
        """Decode every delivery not yet decoded, in order (one result per stream run)."""
        out: list[DecodedPackets] = []
        pending, self._pending = self._pending, []
        i = 0
        while i < len(pending):
            boot = pending[i].boot_id
            j = i
            while j < len(pending) and pending[j].boot_id == boot:
                j += 1
            if boot != self._decoded_boot:
                self._flush_stream()
                self._decoded_boot = boot
            batch = self._decode([(d.frame.payload, d.frame.node_clock_us) for d in pending[i:j]])
            out.append(
                DecodedPackets(boot, batch, self.clock.fit if boot == self.boot_id else None)
            )
            i = j
        return out

    def _decode(self, chunks: list[tuple[bytes, int | None]]) -> PacketBatch:
        st = self._decoder.stats
        before = st.rejected_packets + st.truncated_packets
        batch = self._decoder.feed_many(chunks)
        self.counters.corrupt_packets += st.rejected_packets + st.truncated_packets - before
        return batch

    def _flush_stream(self) -> None:
        """End of a stream: a packet cut off at its end must not join the next stream (its
        bytes are counted as truncated and dropped)."""
        if self._decoder.pending_bytes:
            st = self._decoder.stats
            before = st.truncated_packets + st.rejected_packets
            self._decoder.finish()
            self.counters.corrupt_packets += st.truncated_packets + st.rejected_packets - before

    # ------------------------------------------------------------------ helpers

    def _count_unacked(self, ev: LinkEvents, now_s: float) -> None:
        if not self._unacked:
            self._unacked_since_s = now_s
        self._unacked += 1
        if self._unacked >= self.config.ack_every_frames:
            self._ack(ev)

    def _ack(self, ev: LinkEvents) -> None:
        assert self.boot_id is not None
        ev.replies.append(Ack(self.boot_id, self.next_seq, minor=self._minor))
        self.counters.acks_sent += 1
        self._unacked = 0

    def _gap(self, ev: LinkEvents, first: int, last: int) -> None:
        assert self.boot_id is not None
        gap = Gap(self.boot_id, first, last)
        self.gaps.append(gap)
        ev.gaps.append(gap)
        self.counters.gaps += 1
        self.counters.frames_lost += gap.frames

    def _bad(
        self, ev: LinkEvents, data: bytes, exc: FrameError, now_s: float, count: bool = True
    ) -> None:
        c = self.counters
        if count:
            c.bad_frames += 1
            kind = type(exc).__name__
            c.bad_by_kind[kind] = c.bad_by_kind.get(kind, 0) + 1
        seq = _seq_of(data)
        report = now_s - self._last_report_s >= self.config.report_interval_s
        if report:
            self._last_report_s = now_s
            ev.replies.append(ErrorMessage.of(exc, seq if seq is not None else 0xFFFFFFFF))
        else:
            c.reports_suppressed += 1
        ev.bad.append(BadFrame(self.node_id, seq, exc, len(data), data[:HEAD_BYTES_SHOWN], report))


def _seq_of(data: bytes) -> int | None:
    """The sequence number of something that looks like a DATA header, for the log."""
    data_types = (MessageType.DATA, MessageType.DATA_COMPACT)
    if len(data) >= _SEQ_AT + 4 and data[:2] == MAGIC and data[4] in data_types:
        seq = int.from_bytes(data[_SEQ_AT : _SEQ_AT + 4], "little")
        return seq if seq < 0xFFFFFFFF else None
    return None
