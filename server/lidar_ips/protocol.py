"""The node ingest protocol, version 1.1: constants, byte layouts, encoders and decoders (pure).

``docs/protocol.md`` is the prose of this module: read it for the conversation (hello,
welcome, data, acks, resend), the clock-stamp rule and the close codes. This module is the
single source of the numbers: the firmware's ``x2node/protocol_constants.h`` is generated
from it (:func:`c_header`, written by ``tests/vectors/make_node_frames.py``) and a test
fails when the committed header drifts.

Every message is one binary WebSocket message that starts with the same 8-byte common
header, little-endian::

    0  2  magic        "LI" (4C 49)
    2  1  major        1; a different major is refused (close code 4426)
    3  1  minor        1; a newer minor may append header fields (skipped by header_len)
    4  1  type         node -> gateway 0x01..0x7F, gateway -> node 0x81..0xFF
    5  1  flags        per type; bits not defined at the sender's minor must be 0
    6  2  header_len   bytes from the message start to its payload (or its end)

Node -> gateway: HELLO (first message of every connection), DATA (header plus whole X2
packets exactly as they came off the UART), DATA_COMPACT (the same with a 20-byte header,
minor 1: what a node sends once a gateway's WELCOME says it speaks minor 1), STATUS
(periodic health). Gateway -> node:
WELCOME (reply to hello: negotiated version, resume point, limits), ACK (cumulative),
ERROR (a rejected message, for the node's log). All of them are fixed binary layouts: a
firmware reads a field with two or four byte loads at a constant offset, no parser and no
heap (JSON would need a tokenizer, number parsing and string handling for 3 small messages).

Decoders are strict and total: any byte string gives a message or a ``FrameError``
subclass naming what was wrong (``errors.py``), never another exception. Encoders validate
the same ranges, so what they write the decoders accept.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum
from typing import Any, ClassVar, Final

from lidar_ips.errors import (
    FrameError,
    FrameFieldError,
    FrameLengthError,
    FrameMagicError,
    FramePayloadError,
    FrameTooLargeError,
    FrameTruncatedError,
    FrameVersionError,
)

# --------------------------------------------------------------------------- constants

MAGIC: Final = b"LI"
"""First two bytes of every message ("Lidar-Ips"); 0x494C as a little-endian u16."""
VERSION_MAJOR: Final = 1
VERSION_MINOR: Final = 1
"""1.1 added DATA_COMPACT (and its COUNTERS flag); 1.0 peers still interoperate."""

#: X2 packet sizes (docs/protocol-x2.md): 10-byte header plus LSN (1..40) 16-bit samples
X2_PACKET_HEADER_BYTES: Final = 10
X2_MAX_LSN: Final = 40
X2_MIN_PACKET_BYTES: Final = X2_PACKET_HEADER_BYTES + 2
X2_MAX_PACKET_BYTES: Final = X2_PACKET_HEADER_BYTES + 2 * X2_MAX_LSN
X2_SAMPLE_RATE_HZ: Final = 3000
"""Nominal X2 ranging rate; the clock-stamp rule counts samples at this rate."""
X2_BYTE_US: Final = 87
"""One UART byte at 115200 8N1 (10 bits): 86.8 us, rounded; used by the stamp rule."""

MAX_FRAME_BYTES: Final = 8192
"""The protocol's ceiling for any message; the gateway's WebSocket max message size.
A gateway configures a lower ``max_frame_bytes`` and tells the node in WELCOME."""
DEFAULT_MAX_FRAME_BYTES: Final = 2048
"""Default configured limit: 22 full X2 packets, about 0.3 s of data at 6 Hz."""
MAX_ERROR_REASON_BYTES: Final = 96
FIRMWARE_VERSION_BYTES: Final = 24
RSSI_UNKNOWN: Final = 127
"""``rssi_dbm`` of a node without a radio reading (wired, or not associated)."""

#: Acknowledgement policy the gateway announces in WELCOME (and follows): an ACK after this
#: many frames, or this long after the first frame it has not yet acknowledged.
DEFAULT_ACK_EVERY_FRAMES: Final = 16
DEFAULT_ACK_INTERVAL_MS: Final = 250
DEFAULT_STATUS_INTERVAL_S: Final = 10

#: Timers of the conversation (docs/protocol.md, "Timers").
HELLO_TIMEOUT_MS: Final = 5000
"""The gateway closes a connection (4400) that has sent no HELLO within this time."""
WELCOME_TIMEOUT_MS: Final = 5000
"""A node that has no WELCOME this long after its HELLO reconnects."""
ACK_TIMEOUT_MS: Final = 5000
"""A node with frames outstanding and no ACK for this long treats the link as dead."""
RECONNECT_MIN_MS: Final = 500
RECONNECT_MAX_MS: Final = 30000
RECONNECT_JITTER_PERCENT: Final = 25
RECONNECT_SLOW_MS: Final = 300000
"""Back-off after an authentication or version refusal: a person has to act first."""

#: Node-side reference defaults (the firmware may choose others within the limits).
DEFAULT_FLUSH_AFTER_US: Final = 18000
"""A frame is sent once its first packet's last byte is this old (latency budget 20 ms).
18 ms gathers two 40-sample packets (13.3 ms apart at 3000 samples/s) into nearly every
frame: 37.5 frames/s instead of 42 at 15 ms."""
DEFAULT_RING_BYTES: Final = 98304
"""Unacknowledged frames kept: 96 KiB, over 12 s of X2 data at 6 Hz with headers."""


class MessageType(IntEnum):
    """``type`` byte. The high bit is the direction: set on gateway -> node messages."""

    DATA = 0x01
    STATUS = 0x02
    HELLO = 0x03
    DATA_COMPACT = 0x04
    """DATA with a 20-byte header (minor 1): 48-bit clock, counters only when not zero."""
    WELCOME = 0x81
    ACK = 0x82
    ERROR = 0x83


class DataFlag(IntEnum):
    """``flags`` bits of a DATA or DATA_COMPACT frame."""

    RESENT = 0x01
    """Sent before, on an earlier connection (informational: duplicates go by ``seq``)."""
    COUNTERS = 0x02
    """DATA_COMPACT only: ``dropped_packets`` and ``uart_errors`` follow the 20-byte
    header (``header_len`` 24); without it both are 0. A layout bit: the decoder does not
    pass it on in :attr:`DataFrame.flags`."""


DATA_FLAGS_KNOWN: Final = int(DataFlag.RESENT)
COMPACT_FLAGS_KNOWN: Final = int(DataFlag.RESENT | DataFlag.COUNTERS)


class CloseCode(IntEnum):
    """WebSocket close codes of the node stream and what the node does on each.

    1000-1015 are RFC 6455's; 4000-4999 are ours (private use), numbered after the HTTP
    status that means the same thing.
    """

    NORMAL = 1000
    """Orderly close (the node asked, or the gateway is done with it): reconnect at once."""
    GOING_AWAY = 1001
    """The gateway is shutting down or restarting: reconnect with back-off."""
    MESSAGE_TOO_BIG = 1009
    """A message over MAX_FRAME_BYTES (the WebSocket layer refused it): fix the encoder."""
    INTERNAL_ERROR = 1011
    """The gateway failed: reconnect with back-off."""
    TRY_AGAIN_LATER = 1013
    """The gateway is overloaded: reconnect with back-off."""
    BAD_HELLO = 4400
    """No valid HELLO within HELLO_TIMEOUT_MS, or HELLO contradicts the stream: back-off."""
    UNAUTHORIZED = 4401
    """Missing or malformed token: back off RECONNECT_SLOW_MS."""
    FORBIDDEN = 4403
    """Wrong token for this node: back off RECONNECT_SLOW_MS."""
    UNKNOWN_NODE = 4404
    """No node of that id is registered: back off RECONNECT_SLOW_MS."""
    REPLACED = 4409
    """A newer connection of the same node took over: do not reconnect this socket."""
    VERSION_MISMATCH = 4426
    """The gateway does not speak the node's major version: back off RECONNECT_SLOW_MS."""
    RATE_LIMITED = 4429
    """Too many connection attempts: back off at least RECONNECT_MAX_MS."""


class ErrorCode(IntEnum):
    """``code`` of an ERROR message: the ``FrameError`` subclass the gateway raised."""

    BAD_MAGIC = 1
    TRUNCATED = 2
    TOO_LARGE = 3
    BAD_VERSION = 4
    LENGTH_MISMATCH = 5
    BAD_FIELD = 6
    BAD_PAYLOAD = 7
    OUT_OF_SEQUENCE = 8


NO_SEQ: Final = 0xFFFFFFFF
"""``seq`` of an ERROR that is not about a DATA frame; never a frame's sequence."""
SEQ_MAX: Final = 0xFFFFFFFE
"""The last sequence number of a stream (so ``seq + 1`` fits an ACK); a node that reaches it
draws a new ``boot_id`` and starts again at 0."""
U16_MAX: Final = 0xFFFF
U32_MAX: Final = 0xFFFFFFFF
U48_MAX: Final = 0xFFFFFFFFFFFF
"""The largest DATA_COMPACT clock stamp (8.9 years of node uptime, in us)."""
U64_MAX: Final = 0xFFFFFFFFFFFFFFFF

# --------------------------------------------------------------------------- layouts

_COMMON_FIELDS: tuple[tuple[str, str], ...] = (
    ("magic", "2s"),
    ("major", "B"),
    ("minor", "B"),
    ("type", "B"),
    ("flags", "B"),
    ("header_len", "H"),
)

#: Every message's fields in wire order, with their struct codes (little-endian, no padding).
#: Offsets, sizes and the C header all derive from these tables.
LAYOUTS: Final[dict[MessageType, tuple[tuple[str, str], ...]]] = {
    MessageType.DATA: (
        *_COMMON_FIELDS,
        ("seq", "I"),
        ("payload_len", "H"),
        ("packet_count", "H"),
        ("node_clock_us", "Q"),
        ("dropped_packets", "H"),
        ("uart_errors", "H"),
    ),
    MessageType.DATA_COMPACT: (
        *_COMMON_FIELDS,
        ("seq", "I"),
        ("payload_len", "H"),
        ("node_clock_lo", "I"),  # node_clock_us, bits 0..31
        ("node_clock_hi", "H"),  # node_clock_us, bits 32..47
    ),
    MessageType.STATUS: (
        *_COMMON_FIELDS,
        ("node_clock_us", "Q"),
        ("uptime_s", "I"),
        ("free_heap_bytes", "I"),
        ("min_free_heap_bytes", "I"),
        ("uart_overruns", "I"),
        ("uart_errors", "I"),
        ("dropped_packets", "I"),
        ("ring_dropped_frames", "I"),
        ("reconnects", "I"),
        ("ring_frames", "H"),
        ("scan_freq_centihz", "H"),
        ("motor_duty_permille", "H"),
        ("rssi_dbm", "b"),
        ("reset_reason", "B"),
        ("firmware_version", f"{FIRMWARE_VERSION_BYTES}s"),
    ),
    MessageType.HELLO: (
        *_COMMON_FIELDS,
        ("boot_id", "I"),
        ("oldest_seq", "I"),
        ("next_seq", "I"),
    ),
    MessageType.WELCOME: (
        *_COMMON_FIELDS,
        ("boot_id", "I"),
        ("resume_seq", "I"),
        ("max_frame_bytes", "H"),
        ("ack_every_frames", "H"),
        ("ack_interval_ms", "H"),
        ("status_interval_s", "H"),
    ),
    MessageType.ACK: (
        *_COMMON_FIELDS,
        ("boot_id", "I"),
        ("next_seq", "I"),
    ),
    MessageType.ERROR: (
        *_COMMON_FIELDS,
        ("code", "H"),
        ("reason_len", "H"),
        ("seq", "I"),
    ),
}


#: DATA_COMPACT's optional tail of its header, present when its COUNTERS flag is set.
COMPACT_COUNTER_FIELDS: Final[tuple[tuple[str, str], ...]] = (
    ("dropped_packets", "H"),
    ("uart_errors", "H"),
)


def _struct(fields: tuple[tuple[str, str], ...]) -> struct.Struct:
    return struct.Struct("<" + "".join(code for _, code in fields))


def field_offsets(kind: MessageType) -> dict[str, int]:
    """Byte offset of every header field of ``kind`` (for docs, tests and the C header)."""
    out: dict[str, int] = {}
    at = 0
    fields = LAYOUTS[kind]
    if kind is MessageType.DATA_COMPACT:
        fields = (*fields, *COMPACT_COUNTER_FIELDS)
    for name, code in fields:
        out[name] = at
        at += struct.calcsize("<" + code)
    return out


_COMMON = _struct(_COMMON_FIELDS)
_STRUCTS: Final = {kind: _struct(fields) for kind, fields in LAYOUTS.items()}
COMMON_HEADER_BYTES: Final = _COMMON.size
HEADER_BYTES: Final[dict[MessageType, int]] = {k: s.size for k, s in _STRUCTS.items()}
"""Header size of each type at this minor version (DATA 28, STATUS 80, HELLO 20, ...)."""
DATA_HEADER_BYTES: Final = HEADER_BYTES[MessageType.DATA]
COMPACT_HEADER_BYTES: Final = HEADER_BYTES[MessageType.DATA_COMPACT]
_COMPACT_COUNTERS = _struct(COMPACT_COUNTER_FIELDS)
COMPACT_COUNTERS_BYTES: Final = _COMPACT_COUNTERS.size
MIN_MAX_FRAME_BYTES: Final = DATA_HEADER_BYTES + X2_MAX_PACKET_BYTES
"""The smallest ``max_frame_bytes`` a gateway may announce: one full packet must fit."""
MAX_PAYLOAD_BYTES: Final = MAX_FRAME_BYTES - DATA_HEADER_BYTES

# --------------------------------------------------------------------------- messages


def _check_uint(name: str, value: int, limit: int) -> None:
    if not 0 <= value <= limit:
        raise FrameFieldError(f"{name} must be 0..{limit}, got {value}")


@dataclass(frozen=True, slots=True)
class DataFrame:
    """X2 packets with their node-clock stamp (node -> gateway), as DATA or DATA_COMPACT.

    ``node_clock_us``: node clock (us since the node's boot) at the first sample of the
    first packet (docs/protocol.md, "Clock stamp"). ``dropped_packets``/``uart_errors``:
    events since the previous frame (saturating at 65535); ``payload``: whole X2 packets.
    ``compact``: sent as DATA_COMPACT (minor 1), whose header states no ``packet_count``:
    a decoded compact frame has None there (:func:`walk_payload` counts them), and its
    clock must fit 48 bits.
    """

    seq: int
    node_clock_us: int
    packet_count: int | None
    payload: bytes
    dropped_packets: int = 0
    uart_errors: int = 0
    flags: int = 0
    minor: int = VERSION_MINOR
    compact: bool = False

    kind: ClassVar[MessageType] = MessageType.DATA

    def __post_init__(self) -> None:
        _check_uint("seq", self.seq, SEQ_MAX)
        _check_uint("node_clock_us", self.node_clock_us, U48_MAX if self.compact else U64_MAX)
        _check_uint("dropped_packets", self.dropped_packets, U16_MAX)
        _check_uint("uart_errors", self.uart_errors, U16_MAX)
        _check_flags(self.flags, DATA_FLAGS_KNOWN, self.minor)
        header = DATA_HEADER_BYTES
        if self.compact:
            counters = self.dropped_packets or self.uart_errors
            header = COMPACT_HEADER_BYTES + (COMPACT_COUNTERS_BYTES if counters else 0)
        n, size = self.packet_count, len(self.payload)
        if size > MAX_FRAME_BYTES - header:
            raise FrameTooLargeError(f"payload of {size} bytes > {MAX_FRAME_BYTES - header}")
        if n is None:
            if not self.compact:
                raise FrameFieldError("a DATA frame states its packet_count")
            if size < X2_MIN_PACKET_BYTES:
                raise FrameFieldError(
                    f"payload of {size} bytes: at least one {X2_MIN_PACKET_BYTES}-byte packet"
                )
        elif not 1 <= n <= size // X2_MIN_PACKET_BYTES or size > n * X2_MAX_PACKET_BYTES:
            raise FrameFieldError(
                f"packet_count {n} impossible for a payload of {size} bytes "
                f"({X2_MIN_PACKET_BYTES}..{X2_MAX_PACKET_BYTES} bytes a packet, at least one)"
            )

    @property
    def resent(self) -> bool:
        return bool(self.flags & DataFlag.RESENT)

    def encode(self) -> bytes:
        if self.compact:
            return self._encode_compact()
        if self.packet_count is None:  # pragma: no cover - __post_init__ refuses it
            raise FrameFieldError("a DATA frame states its packet_count")
        return (
            _STRUCTS[self.kind].pack(
                MAGIC,
                VERSION_MAJOR,
                self.minor,
                self.kind,
                self.flags,
                DATA_HEADER_BYTES,
                self.seq,
                len(self.payload),
                self.packet_count,
                self.node_clock_us,
                self.dropped_packets,
                self.uart_errors,
            )
            + self.payload
        )

    def _encode_compact(self) -> bytes:
        counters = bool(self.dropped_packets or self.uart_errors)
        kind = MessageType.DATA_COMPACT
        head = _STRUCTS[kind].pack(
            MAGIC,
            VERSION_MAJOR,
            self.minor,
            kind,
            self.flags | (DataFlag.COUNTERS if counters else 0),
            COMPACT_HEADER_BYTES + (COMPACT_COUNTERS_BYTES if counters else 0),
            self.seq,
            len(self.payload),
            self.node_clock_us & U32_MAX,
            self.node_clock_us >> 32,
        )
        if counters:
            head += _COMPACT_COUNTERS.pack(self.dropped_packets, self.uart_errors)
        return head + self.payload


@dataclass(frozen=True, slots=True)
class StatusFrame:
    """Periodic node health (node -> gateway), every ``status_interval_s`` of WELCOME.

    Counters are totals since boot; ``uart_errors`` includes ``uart_overruns``.
    ``scan_freq_centihz``: measured revolution rate in 0.01 Hz (0 unknown);
    ``motor_duty_permille``: M_CTR duty (U16_MAX unknown); ``rssi_dbm``: RSSI_UNKNOWN when
    there is none; ``reset_reason``: ESP-IDF ``esp_reset_reason_t`` (0 unknown);
    ``firmware_version``: printable ASCII, at most 24 characters.
    """

    node_clock_us: int
    uptime_s: int
    free_heap_bytes: int
    min_free_heap_bytes: int
    uart_overruns: int
    uart_errors: int
    dropped_packets: int
    ring_dropped_frames: int
    reconnects: int
    ring_frames: int
    scan_freq_centihz: int
    motor_duty_permille: int
    rssi_dbm: int
    reset_reason: int
    firmware_version: str
    flags: int = 0
    minor: int = VERSION_MINOR

    kind: ClassVar[MessageType] = MessageType.STATUS

    def __post_init__(self) -> None:
        _check_uint("node_clock_us", self.node_clock_us, U64_MAX)
        for name in (
            "uptime_s",
            "free_heap_bytes",
            "min_free_heap_bytes",
            "uart_overruns",
            "uart_errors",
            "dropped_packets",
            "ring_dropped_frames",
            "reconnects",
        ):
            _check_uint(name, getattr(self, name), U32_MAX)
        for name in ("ring_frames", "scan_freq_centihz", "motor_duty_permille"):
            _check_uint(name, getattr(self, name), U16_MAX)
        if not -128 <= self.rssi_dbm <= 127:
            raise FrameFieldError(f"rssi_dbm must be -128..127, got {self.rssi_dbm}")
        _check_uint("reset_reason", self.reset_reason, 0xFF)
        _check_flags(self.flags, 0, self.minor)
        v = self.firmware_version
        if len(v) > FIRMWARE_VERSION_BYTES or not all(" " <= c <= "~" for c in v):
            raise FrameFieldError(
                f"firmware_version must be printable ASCII of at most "
                f"{FIRMWARE_VERSION_BYTES} characters, got {v!r}"
            )

    @property
    def scan_freq_hz(self) -> float | None:
        return self.scan_freq_centihz / 100 if self.scan_freq_centihz else None

    def encode(self) -> bytes:
        return _STRUCTS[self.kind].pack(
            MAGIC,
            VERSION_MAJOR,
            self.minor,
            self.kind,
            self.flags,
            HEADER_BYTES[self.kind],
            self.node_clock_us,
            self.uptime_s,
            self.free_heap_bytes,
            self.min_free_heap_bytes,
            self.uart_overruns,
            self.uart_errors,
            self.dropped_packets,
            self.ring_dropped_frames,
            self.reconnects,
            self.ring_frames,
            self.scan_freq_centihz,
            self.motor_duty_permille,
            self.rssi_dbm,
            self.reset_reason,
            self.firmware_version.encode("ascii"),  # struct pads with NULs
        )


@dataclass(frozen=True, slots=True)
class Hello:
    """First message of every connection (node -> gateway).

    ``boot_id``: random, non-zero, drawn at each boot: (node, boot_id) names a stream whose
    ``seq`` starts at 0. ``oldest_seq``: the oldest frame still in the node's ring (equal
    to ``next_seq`` when the ring is empty); frames below it are gone for good.
    ``next_seq``: the seq the node's next new frame gets.
    """

    boot_id: int
    oldest_seq: int
    next_seq: int
    flags: int = 0
    minor: int = VERSION_MINOR

    kind: ClassVar[MessageType] = MessageType.HELLO

    def __post_init__(self) -> None:
        _check_uint("boot_id", self.boot_id, U32_MAX)
        _check_uint("oldest_seq", self.oldest_seq, U32_MAX)
        _check_uint("next_seq", self.next_seq, U32_MAX)
        _check_flags(self.flags, 0, self.minor)
        if self.boot_id == 0:
            raise FrameFieldError("boot_id must not be 0")
        if self.oldest_seq > self.next_seq:
            raise FrameFieldError(f"oldest_seq {self.oldest_seq} is after next_seq {self.next_seq}")

    def encode(self) -> bytes:
        return _STRUCTS[self.kind].pack(
            MAGIC,
            VERSION_MAJOR,
            self.minor,
            self.kind,
            self.flags,
            HEADER_BYTES[self.kind],
            self.boot_id,
            self.oldest_seq,
            self.next_seq,
        )


@dataclass(frozen=True, slots=True)
class Welcome:
    """The gateway's reply to HELLO: the node frees every frame with ``seq < resume_seq``,
    resends the rest of its ring in order, then streams; it never sends a frame longer than
    ``max_frame_bytes`` and sends STATUS every ``status_interval_s``. ``minor`` is the
    negotiated minor (the lower of the two sides')."""

    boot_id: int
    resume_seq: int
    max_frame_bytes: int = DEFAULT_MAX_FRAME_BYTES
    ack_every_frames: int = DEFAULT_ACK_EVERY_FRAMES
    ack_interval_ms: int = DEFAULT_ACK_INTERVAL_MS
    status_interval_s: int = DEFAULT_STATUS_INTERVAL_S
    flags: int = 0
    minor: int = VERSION_MINOR

    kind: ClassVar[MessageType] = MessageType.WELCOME

    def __post_init__(self) -> None:
        _check_uint("boot_id", self.boot_id, U32_MAX)
        _check_uint("resume_seq", self.resume_seq, U32_MAX)
        _check_flags(self.flags, 0, self.minor)
        if self.boot_id == 0:
            raise FrameFieldError("boot_id must not be 0")
        if not MIN_MAX_FRAME_BYTES <= self.max_frame_bytes <= MAX_FRAME_BYTES:
            raise FrameFieldError(
                f"max_frame_bytes must be {MIN_MAX_FRAME_BYTES}..{MAX_FRAME_BYTES}, "
                f"got {self.max_frame_bytes}"
            )
        for name in ("ack_every_frames", "ack_interval_ms", "status_interval_s"):
            value = getattr(self, name)
            if not 1 <= value <= U16_MAX:
                raise FrameFieldError(f"{name} must be 1..{U16_MAX}, got {value}")

    def encode(self) -> bytes:
        return _STRUCTS[self.kind].pack(
            MAGIC,
            VERSION_MAJOR,
            self.minor,
            self.kind,
            self.flags,
            HEADER_BYTES[self.kind],
            self.boot_id,
            self.resume_seq,
            self.max_frame_bytes,
            self.ack_every_frames,
            self.ack_interval_ms,
            self.status_interval_s,
        )


@dataclass(frozen=True, slots=True)
class Ack:
    """Cumulative acknowledgement: the gateway needs no frame with ``seq < next_seq`` of
    stream ``boot_id`` any more (it has them, or has given up on them as lost)."""

    boot_id: int
    next_seq: int
    flags: int = 0
    minor: int = VERSION_MINOR

    kind: ClassVar[MessageType] = MessageType.ACK

    def __post_init__(self) -> None:
        _check_uint("boot_id", self.boot_id, U32_MAX)
        _check_uint("next_seq", self.next_seq, U32_MAX)
        _check_flags(self.flags, 0, self.minor)
        if self.boot_id == 0:
            raise FrameFieldError("boot_id must not be 0")

    def encode(self) -> bytes:
        return _STRUCTS[self.kind].pack(
            MAGIC,
            VERSION_MAJOR,
            self.minor,
            self.kind,
            self.flags,
            HEADER_BYTES[self.kind],
            self.boot_id,
            self.next_seq,
        )


@dataclass(frozen=True, slots=True)
class ErrorMessage:
    """A message the gateway rejected (for the node's log; the connection stays open).

    ``code``: an ``ErrorCode`` value (a node ignores codes it does not know); ``seq``: the
    rejected DATA frame's sequence when it could be read, else NO_SEQ; ``reason``: UTF-8, at
    most 96 bytes.
    """

    code: int
    reason: str
    seq: int = NO_SEQ
    flags: int = 0
    minor: int = VERSION_MINOR

    kind: ClassVar[MessageType] = MessageType.ERROR

    def __post_init__(self) -> None:
        _check_uint("code", self.code, U16_MAX)
        _check_uint("seq", self.seq, U32_MAX)
        _check_flags(self.flags, 0, self.minor)
        size = len(self.reason.encode("utf-8", "surrogatepass"))
        if size > MAX_ERROR_REASON_BYTES:
            raise FrameFieldError(f"reason of {size} bytes > {MAX_ERROR_REASON_BYTES}")

    @staticmethod
    def of(exc: FrameError, seq: int = NO_SEQ) -> ErrorMessage:
        """The ERROR reporting ``exc``, its reason cut to fit on a character boundary."""
        raw = str(exc).encode("utf-8")[:MAX_ERROR_REASON_BYTES]
        return ErrorMessage(exc.code, raw.decode("utf-8", "ignore"), seq)

    def encode(self) -> bytes:
        reason = self.reason.encode("utf-8")
        return (
            _STRUCTS[self.kind].pack(
                MAGIC,
                VERSION_MAJOR,
                self.minor,
                self.kind,
                self.flags,
                HEADER_BYTES[self.kind],
                self.code,
                len(reason),
                self.seq,
            )
            + reason
        )


NodeMessage = DataFrame | StatusFrame | Hello
GatewayMessage = Welcome | Ack | ErrorMessage


def _check_flags(flags: int, known: int, minor: int) -> None:
    _check_uint("flags", flags, 0xFF)
    # A newer minor may define more bits; at our minor or older they must be clear.
    if minor <= VERSION_MINOR and flags & ~known:
        raise FrameFieldError(f"reserved flag bits set: 0x{flags & ~known:02x}")


# --------------------------------------------------------------------------- decoding


@dataclass(frozen=True, slots=True)
class CommonHeader:
    """The 8 bytes every message starts with."""

    major: int
    minor: int
    type: int
    flags: int
    header_len: int


def peek_header(data: bytes | bytearray | memoryview) -> CommonHeader:
    """The common header of ``data`` after checking magic, length and major version."""
    if bytes(data[: len(MAGIC)]) != MAGIC[: len(data)]:
        raise FrameMagicError(f"bad magic {bytes(data[:2]).hex()} (want {MAGIC.hex()})")
    if len(data) < COMMON_HEADER_BYTES:
        raise FrameTruncatedError(
            f"{len(data)} bytes, shorter than the {COMMON_HEADER_BYTES}-byte common header"
        )
    _, major, minor, kind, flags, header_len = _COMMON.unpack_from(data)
    if major != VERSION_MAJOR:
        raise FrameVersionError(
            f"protocol version {major}.{minor}; this side speaks {VERSION_MAJOR}.x"
        )
    return CommonHeader(major, minor, kind, flags, header_len)


def _decode(
    data: bytes | bytearray | memoryview, allowed: tuple[MessageType, ...], max_bytes: int
) -> tuple[MessageType, CommonHeader, dict[str, Any], bytes]:
    """Validated common header, the type's header fields by name, the bytes after them."""
    if len(data) > max_bytes:
        raise FrameTooLargeError(f"{len(data)} bytes > the {max_bytes}-byte limit")
    head = peek_header(data)
    try:
        kind = MessageType(head.type)
    except ValueError:
        raise FrameFieldError(f"unknown message type 0x{head.type:02x}") from None
    if kind not in allowed:
        raise FrameFieldError(f"{kind.name} (0x{kind:02x}) is not sent in this direction")
    want = HEADER_BYTES[kind]
    if kind is MessageType.DATA_COMPACT and head.flags & DataFlag.COUNTERS:
        want += COMPACT_COUNTERS_BYTES
    if head.minor <= VERSION_MINOR and head.header_len != want:
        raise FrameLengthError(
            f"header_len {head.header_len} for {kind.name} {head.major}.{head.minor}, want {want}"
        )
    if head.header_len < want:
        raise FrameLengthError(f"header_len {head.header_len} < {want} for {kind.name}")
    if len(data) < head.header_len:
        raise FrameTruncatedError(
            f"{kind.name}: {len(data)} bytes, shorter than its {head.header_len}-byte header"
        )
    values = _STRUCTS[kind].unpack_from(data)
    names = [name for name, _ in LAYOUTS[kind]]
    fields = dict(zip(names, values, strict=True))
    if kind is MessageType.DATA_COMPACT and head.flags & DataFlag.COUNTERS:
        at = HEADER_BYTES[kind]
        fields.update(
            zip(
                ("dropped_packets", "uart_errors"),
                _COMPACT_COUNTERS.unpack_from(data, at),
                strict=True,
            )
        )
    for name, _ in _COMMON_FIELDS:
        del fields[name]
    return kind, head, fields, bytes(data[head.header_len :])


def _check_rest(kind: MessageType, rest: bytes, declared: int) -> None:
    if len(rest) < declared:
        raise FrameTruncatedError(
            f"{kind.name}: {len(rest)} bytes after the header, {declared} declared"
        )
    if len(rest) > declared:
        raise FrameLengthError(f"{kind.name}: {len(rest) - declared} bytes after the declared end")


_DATA_STRUCT: Final = _STRUCTS[MessageType.DATA]
_COMPACT_STRUCT: Final = _STRUCTS[MessageType.DATA_COMPACT]


def decode_node_message(
    data: bytes | bytearray | memoryview, max_frame_bytes: int = MAX_FRAME_BYTES
) -> NodeMessage:
    """Decode one node -> gateway message (DATA, STATUS or HELLO); raises a FrameError.

    ``max_frame_bytes``: the configured limit (at most MAX_FRAME_BYTES). The payload of a
    DATA frame is checked for length only; :func:`check_payload` walks its packets.
    """
    size = len(data)
    if (
        COMPACT_HEADER_BYTES <= size <= min(max_frame_bytes, MAX_FRAME_BYTES)
        and data[4] == MessageType.DATA_COMPACT
        and not data[5] & DataFlag.COUNTERS
    ):
        # The same for DATA_COMPACT without counters (what a 1.1 node sends nearly always).
        magic, major, minor, kind, flags, header_len, seq, payload_len, lo, hi = (
            _COMPACT_STRUCT.unpack_from(data)
        )
        if (
            magic == MAGIC
            and major == VERSION_MAJOR
            and minor <= VERSION_MINOR
            and header_len == COMPACT_HEADER_BYTES
            and payload_len == size - COMPACT_HEADER_BYTES
            and not flags & ~COMPACT_FLAGS_KNOWN
            and payload_len >= X2_MIN_PACKET_BYTES
        ):
            payload = bytes(data[COMPACT_HEADER_BYTES:])
            return DataFrame(seq, lo | hi << 32, None, payload, 0, 0, flags, minor, True)
    elif DATA_HEADER_BYTES <= size <= min(max_frame_bytes, MAX_FRAME_BYTES):
        # The gateway's hot path (every frame of every node): a DATA frame of our major, of
        # a minor up to ours, whose lengths agree, is what the general path below would
        # return; anything else goes there for its check and its error.
        (magic, major, minor, kind, flags, header_len, seq, payload_len, count, clock,
         dropped, uart) = _DATA_STRUCT.unpack_from(data)  # fmt: skip
        if (
            kind == MessageType.DATA
            and magic == MAGIC
            and major == VERSION_MAJOR
            and minor <= VERSION_MINOR
            and header_len == DATA_HEADER_BYTES
            and payload_len == size - DATA_HEADER_BYTES
        ):
            payload = bytes(data[DATA_HEADER_BYTES:])
            return DataFrame(seq, clock, count, payload, dropped, uart, flags, minor)
    return _decode_node_message(data, max_frame_bytes)


def _decode_node_message(
    data: bytes | bytearray | memoryview, max_frame_bytes: int = MAX_FRAME_BYTES
) -> NodeMessage:
    """:func:`decode_node_message` for any message (the general path)."""
    kind, head, f, rest = _decode(
        data,
        (MessageType.DATA, MessageType.DATA_COMPACT, MessageType.STATUS, MessageType.HELLO),
        min(max_frame_bytes, MAX_FRAME_BYTES),
    )
    minor, flags = head.minor, head.flags
    if kind is MessageType.DATA:
        _check_rest(kind, rest, f.pop("payload_len"))
        return DataFrame(**f, payload=rest, flags=flags, minor=minor)
    if kind is MessageType.DATA_COMPACT:
        _check_rest(kind, rest, f.pop("payload_len"))
        if minor <= VERSION_MINOR and flags & ~COMPACT_FLAGS_KNOWN:
            raise FrameFieldError(f"reserved flag bits set: 0x{flags & ~COMPACT_FLAGS_KNOWN:02x}")
        clock = f.pop("node_clock_lo") | f.pop("node_clock_hi") << 32
        return DataFrame(
            **f,
            node_clock_us=clock,
            packet_count=None,
            payload=rest,
            flags=flags & ~DataFlag.COUNTERS,
            minor=minor,
            compact=True,
        )
    _check_rest(kind, rest, 0)
    if kind is MessageType.STATUS:
        version: bytes = f.pop("firmware_version")
        text = version.rstrip(b"\0")
        if b"\0" in text or not all(0x20 <= c <= 0x7E for c in text):
            raise FrameFieldError(
                f"firmware_version must be printable ASCII padded with NULs: {version.hex()}"
            )
        return StatusFrame(**f, firmware_version=text.decode("ascii"), flags=flags, minor=minor)
    return Hello(**f, flags=flags, minor=minor)


def decode_gateway_message(data: bytes | bytearray | memoryview) -> GatewayMessage:
    """Decode one gateway -> node message (WELCOME, ACK or ERROR); raises a FrameError."""
    kind, head, f, rest = _decode(
        data, (MessageType.WELCOME, MessageType.ACK, MessageType.ERROR), MAX_FRAME_BYTES
    )
    minor, flags = head.minor, head.flags
    if kind is MessageType.ERROR:
        _check_rest(kind, rest, f.pop("reason_len"))
        try:
            reason = rest.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise FrameFieldError(f"ERROR reason is not UTF-8: {exc.reason}") from None
        return ErrorMessage(**f, reason=reason, flags=flags, minor=minor)
    _check_rest(kind, rest, 0)
    if kind is MessageType.WELCOME:
        return Welcome(**f, flags=flags, minor=minor)
    return Ack(**f, flags=flags, minor=minor)


def walk_payload(payload: bytes) -> tuple[int, bool]:
    """The number of whole X2 packets back to back in ``payload``, and whether one of them
    is a ring start (CT bit 0: the packet that completes a revolution).

    Walks the ``AA 55`` headers by their LSN (no checksums: the X2 decoder counts those).
    Raises ``FramePayloadError`` naming the first packet that breaks the chain.
    """
    at = 0
    n = 0
    ring = False
    size = len(payload)
    while at < size:
        if size - at < X2_PACKET_HEADER_BYTES:
            raise FramePayloadError(
                f"packet {n} at byte {at}: {size - at} bytes left, shorter than a header"
            )
        if payload[at] != 0xAA or payload[at + 1] != 0x55:
            raise FramePayloadError(
                f"packet {n} at byte {at}: header {payload[at : at + 2].hex()} (want aa55)"
            )
        lsn = payload[at + 3]
        if not 1 <= lsn <= X2_MAX_LSN:
            raise FramePayloadError(f"packet {n} at byte {at}: LSN {lsn} outside 1..40")
        end = at + X2_PACKET_HEADER_BYTES + 2 * lsn
        if end > size:
            raise FramePayloadError(
                f"packet {n} at byte {at}: ends at byte {end}, after the payload's {size}"
            )
        ring = ring or bool(payload[at + 2] & 1)
        at = end
        n += 1
    return n, ring


def ring_start_indices(payload: bytes) -> list[int]:
    """The indices of the ring-start packets (CT bit 0) among the X2 packets back to back
    in ``payload``, walking their headers by LSN; the walk stops at the first byte that is
    not a packet header (a payload :func:`walk_payload` would refuse: whatever came before
    it counts)."""
    out: list[int] = []
    at = k = 0
    while at + 4 <= len(payload) and payload[at] == 0xAA and payload[at + 1] == 0x55:
        if payload[at + 2] & 1:
            out.append(k)
        at += X2_PACKET_HEADER_BYTES + 2 * payload[at + 3]
        k += 1
    return out


def check_payload(payload: bytes, packet_count: int | None) -> bool:
    """Check that ``payload`` is ``packet_count`` whole X2 packets back to back (any number
    when None: a DATA_COMPACT frame states none); True when one of them is a ring start.
    Raises ``FramePayloadError`` naming the first packet that breaks the chain."""
    n, ring = walk_payload(payload)
    if packet_count is not None and n != packet_count:
        raise FramePayloadError(f"payload holds {n} packets, the header says {packet_count}")
    return ring


# --------------------------------------------------------------------------- C header


def c_header() -> str:
    """``firmware/esp32/lib/x2node/include/x2node/protocol_constants.h``, generated.

    C++17 ``constexpr`` values only (no STL: the core builds with picolibc); offsets per
    message in a namespace per type, so the firmware writes fields with byte stores at
    these offsets and never overlays a packed struct (alignment, endianness).
    """
    lines = [
        "// GENERATED from server/lidar_ips/protocol.py by tests/vectors/make_node_frames.py.",
        "// Do not edit: regenerate with `.venv/bin/python tests/vectors/make_node_frames.py`;",
        "// tests/test_protocol.py fails when this file and the Python constants drift.",
        "// The protocol is described in docs/protocol.md. All fields are little-endian.",
        "#pragma once",
        "",
        "#include <stddef.h>",
        "#include <stdint.h>",
        "",
        "namespace x2node {",
        "namespace protocol {",
        "",
        f"constexpr uint8_t kMagic0 = 0x{MAGIC[0]:02X};  // '{chr(MAGIC[0])}'",
        f"constexpr uint8_t kMagic1 = 0x{MAGIC[1]:02X};  // '{chr(MAGIC[1])}'",
        f"constexpr uint8_t kVersionMajor = {VERSION_MAJOR};",
        f"constexpr uint8_t kVersionMinor = {VERSION_MINOR};",
        "",
        "// Message types (the high bit is set on gateway -> node messages).",
    ]
    lines += [f"constexpr uint8_t kType{_camel(t.name)} = 0x{t:02X};" for t in MessageType]
    lines += ["", "// DATA flags."]
    lines += [f"constexpr uint8_t kDataFlag{_camel(f.name)} = 0x{f:02X};" for f in DataFlag]
    lines += ["", "// Sizes in bytes."]
    sizes: list[tuple[str, int]] = [
        ("CommonHeaderBytes", COMMON_HEADER_BYTES),
        *((f"{_camel(k.name)}HeaderBytes", HEADER_BYTES[k]) for k in MessageType),
        ("CompactCountersBytes", COMPACT_COUNTERS_BYTES),
        ("MaxFrameBytes", MAX_FRAME_BYTES),
        ("DefaultMaxFrameBytes", DEFAULT_MAX_FRAME_BYTES),
        ("MinMaxFrameBytes", MIN_MAX_FRAME_BYTES),
        ("MaxPayloadBytes", MAX_PAYLOAD_BYTES),
        ("MaxErrorReasonBytes", MAX_ERROR_REASON_BYTES),
        ("FirmwareVersionBytes", FIRMWARE_VERSION_BYTES),
        ("X2PacketHeaderBytes", X2_PACKET_HEADER_BYTES),
        ("X2MinPacketBytes", X2_MIN_PACKET_BYTES),
        ("X2MaxPacketBytes", X2_MAX_PACKET_BYTES),
        ("DefaultRingBytes", DEFAULT_RING_BYTES),
    ]
    lines += [f"constexpr size_t k{name} = {value};" for name, value in sizes]
    lines += ["", "// Other numbers."]
    numbers: list[tuple[str, str, int]] = [
        ("uint8_t", "X2MaxLsn", X2_MAX_LSN),
        ("uint32_t", "X2SampleRateHz", X2_SAMPLE_RATE_HZ),
        ("uint32_t", "X2ByteUs", X2_BYTE_US),
        ("int8_t", "RssiUnknown", RSSI_UNKNOWN),
        ("uint32_t", "NoSeq", NO_SEQ),
        ("uint32_t", "SeqMax", SEQ_MAX),
        ("uint64_t", "U48Max", U48_MAX),
        ("uint16_t", "DefaultAckEveryFrames", DEFAULT_ACK_EVERY_FRAMES),
        ("uint16_t", "DefaultAckIntervalMs", DEFAULT_ACK_INTERVAL_MS),
        ("uint16_t", "DefaultStatusIntervalS", DEFAULT_STATUS_INTERVAL_S),
        ("uint32_t", "HelloTimeoutMs", HELLO_TIMEOUT_MS),
        ("uint32_t", "WelcomeTimeoutMs", WELCOME_TIMEOUT_MS),
        ("uint32_t", "AckTimeoutMs", ACK_TIMEOUT_MS),
        ("uint32_t", "ReconnectMinMs", RECONNECT_MIN_MS),
        ("uint32_t", "ReconnectMaxMs", RECONNECT_MAX_MS),
        ("uint32_t", "ReconnectJitterPercent", RECONNECT_JITTER_PERCENT),
        ("uint32_t", "ReconnectSlowMs", RECONNECT_SLOW_MS),
        ("uint32_t", "DefaultFlushAfterUs", DEFAULT_FLUSH_AFTER_US),
    ]
    lines += [
        f"constexpr {ctype} k{name} = {value}{'' if ctype.startswith('int') else 'u'};"
        for ctype, name, value in numbers
    ]
    lines += ["", "// WebSocket close codes (docs/protocol.md, 'Close codes')."]
    lines += [f"constexpr uint16_t kClose{_camel(c.name)} = {c.value};" for c in CloseCode]
    lines += ["", "// ERROR message codes."]
    lines += [f"constexpr uint16_t kError{_camel(e.name)} = {e.value};" for e in ErrorCode]
    for kind in MessageType:
        lines += ["", f"// {kind.name} field offsets.", f"namespace {kind.name.lower()} {{"]
        lines += [
            f"constexpr size_t k{_camel(name)} = {offset};"
            for name, offset in field_offsets(kind).items()
        ]
        lines.append(f"}}  // namespace {kind.name.lower()}")
    lines += ["", "}  // namespace protocol", "}  // namespace x2node", ""]
    return "\n".join(lines)


def _camel(name: str) -> str:
    return "".join(part.capitalize() for part in name.lower().split("_"))
