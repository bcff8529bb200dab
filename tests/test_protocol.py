"""The node ingest protocol: golden frames, the generated firmware header, round trips, and
decoders that give a message or a FrameError for any bytes."""

from __future__ import annotations

import contextlib
import importlib.util
import json
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lidar_ips import errors, protocol
from lidar_ips.core import x2
from lidar_ips.core.x2 import encode_packet, ring_start_packet
from lidar_ips.errors import FrameError
from lidar_ips.protocol import (
    Ack,
    DataFrame,
    ErrorMessage,
    Hello,
    MessageType,
    StatusFrame,
    Welcome,
    check_payload,
    decode_gateway_message,
    decode_node_message,
)

VECTORS_DIR = Path(__file__).parent / "vectors"
ROOT = Path(__file__).parents[1]


def _load_generator() -> ModuleType:
    spec = importlib.util.spec_from_file_location(
        "node_frame_generator", VECTORS_DIR / "make_node_frames.py"
    )
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


GEN = _load_generator()
DOC: dict[str, Any] = json.loads((VECTORS_DIR / "node_frames.json").read_text(encoding="utf-8"))
CLASSES = {
    "DATA": DataFrame,
    "DATA_COMPACT": DataFrame,
    "STATUS": StatusFrame,
    "HELLO": Hello,
    "WELCOME": Welcome,
    "ACK": Ack,
    "ERROR": ErrorMessage,
}


def _decode(v: dict[str, Any]) -> protocol.NodeMessage | protocol.GatewayMessage:
    raw = bytes.fromhex(v["hex"])
    if v["direction"] == "node_to_gateway":
        return decode_node_message(raw, v.get("max_frame_bytes", protocol.MAX_FRAME_BYTES))
    return decode_gateway_message(raw)


# --------------------------------------------------------------------------- generated files


def test_committed_vectors_are_the_generators_output() -> None:
    text = (VECTORS_DIR / "node_frames.json").read_text(encoding="utf-8")
    assert text == GEN.render(), "run: .venv/bin/python tests/vectors/make_node_frames.py"


def test_committed_firmware_header_is_generated_from_the_constants() -> None:
    path = ROOT / "firmware/esp32/lib/x2node/include/x2node/protocol_constants.h"
    assert path.read_text(encoding="utf-8") == protocol.c_header(), (
        "run: .venv/bin/python tests/vectors/make_node_frames.py"
    )


def test_the_header_states_the_numbers_the_firmware_needs() -> None:
    h = protocol.c_header()
    for line in (
        "constexpr uint8_t kMagic0 = 0x4C;",
        "constexpr size_t kDataHeaderBytes = 28;",
        "constexpr uint16_t kCloseVersionMismatch = 4426;",
        "constexpr size_t kNodeClockUs = 16;",  # data:: offset
        "constexpr uint32_t kSeqMax = 4294967294u;",
    ):
        assert line in h


def test_the_generators_hand_written_formats_match_the_module_layouts() -> None:
    import struct

    for kind, fmt in (
        (MessageType.DATA, GEN.DATA_FMT),
        (MessageType.DATA_COMPACT, GEN.COMPACT_FMT),
        (MessageType.STATUS, GEN.STATUS_FMT),
        (MessageType.HELLO, GEN.HELLO_FMT),
        (MessageType.WELCOME, GEN.WELCOME_FMT),
        (MessageType.ACK, GEN.ACK_FMT),
        (MessageType.ERROR, GEN.ERROR_FMT),
    ):
        assert struct.calcsize(fmt) == protocol.HEADER_BYTES[kind]
        assert fmt == "<" + "".join(code for _, code in protocol.LAYOUTS[kind])
    counters = "".join(code for _, code in protocol.COMPACT_COUNTER_FIELDS)
    assert "<" + counters == GEN.COMPACT_COUNTERS_FMT


def test_x2_sizes_agree_with_the_x2_decoder() -> None:
    assert protocol.X2_PACKET_HEADER_BYTES == x2.PACKET_HEADER_BYTES
    assert protocol.X2_MAX_LSN == x2.MAX_LSN
    assert protocol.X2_MAX_PACKET_BYTES == x2.MAX_PACKET_BYTES
    assert protocol.X2_SAMPLE_RATE_HZ == x2.SAMPLE_RATE_HZ
    assert abs(protocol.X2_BYTE_US - 10e6 / x2.BAUD_RATE) < 0.5


# --------------------------------------------------------------------------- golden vectors


VALID = [v for v in DOC["vectors"] if "type" in v["expect"]]
INVALID = [v for v in DOC["vectors"] if "error" in v["expect"]]


@pytest.mark.parametrize("v", VALID, ids=[v["name"] for v in VALID])
def test_golden_frame_decodes_to_the_recorded_fields(v: dict[str, Any]) -> None:
    msg = _decode(v)
    expect = v["expect"]
    assert type(msg) is CLASSES[expect["type"]]
    for name, value in expect["fields"].items():
        assert getattr(msg, name) == value, name
    if isinstance(msg, DataFrame):
        assert msg.payload.hex(" ") == expect["payload_hex"]
        if expect["payload_error"] is None:
            check_payload(msg.payload, msg.packet_count)
        else:
            with pytest.raises(getattr(errors, expect["payload_error"])):
                check_payload(msg.payload, msg.packet_count)


@pytest.mark.parametrize("v", VALID, ids=[v["name"] for v in VALID])
def test_golden_frame_is_what_the_encoder_writes(v: dict[str, Any]) -> None:
    msg = _decode(v)
    raw = bytes.fromhex(v["hex"])
    if msg.minor > protocol.VERSION_MINOR:
        pytest.skip("a newer minor's extra header bytes are skipped, not re-encoded")
    assert msg.encode() == raw


@pytest.mark.parametrize("v", INVALID, ids=[v["name"] for v in INVALID])
def test_invalid_golden_frame_raises_the_recorded_error(v: dict[str, Any]) -> None:
    cls = getattr(errors, v["expect"]["error"])
    with pytest.raises(cls) as info:
        _decode(v)
    assert type(info.value) is cls
    assert info.value.code == v["expect"]["code"]
    assert str(info.value)  # says what was wrong


def test_error_codes_match_the_error_classes() -> None:
    for name, code in GEN.ERRORS.items():
        assert getattr(errors, name).code == code == protocol.ErrorCode[_snake(code)]


def _snake(code: int) -> str:
    return protocol.ErrorCode(code).name


# --------------------------------------------------------------------------- round trips

u16 = st.integers(0, protocol.U16_MAX)
u32 = st.integers(0, protocol.U32_MAX)


@st.composite
def payloads(draw: st.DrawFn) -> tuple[bytes, int]:
    n = draw(st.integers(1, 8))
    parts = []
    for _ in range(n):
        lsn = draw(st.integers(1, 40))
        samples = draw(st.lists(u16, min_size=lsn, max_size=lsn))
        parts.append(x2.encode_packet(draw(st.integers(0, 255)), 3, 7, samples))
    return b"".join(parts), n


@settings(max_examples=150, deadline=None)
@given(
    seq=st.integers(0, protocol.SEQ_MAX),
    clock=st.integers(0, protocol.U64_MAX),
    body=payloads(),
    dropped=u16,
    uart=u16,
    resent=st.booleans(),
)
def test_data_frames_round_trip(
    *, seq: int, clock: int, body: tuple[bytes, int], dropped: int, uart: int, resent: bool
) -> None:
    payload, n = body
    f = DataFrame(seq, clock, n, payload, dropped, uart, flags=int(resent))
    raw = f.encode()
    assert len(raw) == protocol.DATA_HEADER_BYTES + len(payload)
    assert decode_node_message(raw) == f
    check_payload(payload, n)


@settings(max_examples=150, deadline=None)
@given(
    seq=st.integers(0, protocol.SEQ_MAX),
    clock=st.integers(0, protocol.U48_MAX),
    body=payloads(),
    dropped=st.one_of(st.just(0), u16),
    uart=st.one_of(st.just(0), u16),
    resent=st.booleans(),
)
def test_compact_data_frames_round_trip_8_or_4_bytes_shorter(
    *, seq: int, clock: int, body: tuple[bytes, int], dropped: int, uart: int, resent: bool
) -> None:
    payload, n = body
    f = DataFrame(seq, clock, n, payload, dropped, uart, flags=int(resent), compact=True)
    raw = f.encode()
    counters = bool(dropped or uart)
    assert raw[4] == MessageType.DATA_COMPACT
    assert len(raw) == protocol.DATA_HEADER_BYTES + len(payload) - (4 if counters else 8)
    got = decode_node_message(raw)
    assert isinstance(got, DataFrame) and got.packet_count is None  # the header has none
    assert got == DataFrame(seq, clock, None, payload, dropped, uart, int(resent), compact=True)
    assert protocol.walk_payload(got.payload)[0] == n
    assert got.encode() == raw


def test_a_compact_frame_needs_a_48_bit_clock_and_a_data_frame_its_count() -> None:
    with pytest.raises(errors.FrameFieldError, match="node_clock_us"):
        DataFrame(0, protocol.U48_MAX + 1, 1, bytes(12), compact=True)
    with pytest.raises(errors.FrameFieldError, match="packet_count"):
        DataFrame(0, 0, None, bytes(12))
    with pytest.raises(errors.FrameFieldError, match="at least one"):
        DataFrame(0, 0, None, bytes(5), compact=True)


@settings(max_examples=100, deadline=None)
@given(
    numbers=st.lists(u32, min_size=8, max_size=8),
    small=st.lists(u16, min_size=3, max_size=3),
    clock=st.integers(0, protocol.U64_MAX),
    rssi=st.integers(-128, 127),
    reset=st.integers(0, 255),
    version=st.text(st.characters(min_codepoint=32, max_codepoint=126), max_size=24),
)
def test_status_frames_round_trip(
    *, numbers: list[int], small: list[int], clock: int, rssi: int, reset: int, version: str
) -> None:
    names = [n for n, _ in protocol.LAYOUTS[MessageType.STATUS]][6:-1]
    values = [clock, *numbers, *small, rssi, reset]
    s = StatusFrame(**dict(zip(names, values, strict=True)), firmware_version=version)
    assert decode_node_message(s.encode()) == s


@settings(max_examples=100, deadline=None)
@given(boot=st.integers(1, protocol.U32_MAX), a=u32, b=u32, limit=st.integers(118, 8192))
def test_control_messages_round_trip(boot: int, a: int, b: int, limit: int) -> None:
    oldest, nxt = sorted((a, b))
    for node_msg in (Hello(boot, oldest, nxt),):
        assert decode_node_message(node_msg.encode()) == node_msg
    for gw_msg in (
        Welcome(boot, a, limit, 1 + b % 1000, 1 + a % 60000, 1 + b % 3600),
        Ack(boot, b),
        ErrorMessage(a % 9, "é" * 48, seq=b),
    ):
        assert decode_gateway_message(gw_msg.encode()) == gw_msg


def test_error_message_of_an_exception_fits_its_reason_on_a_character_boundary() -> None:
    exc = errors.FrameFieldError("é" * 200)
    msg = ErrorMessage.of(exc, 5)
    assert msg.code == protocol.ErrorCode.BAD_FIELD
    assert len(msg.reason.encode()) <= protocol.MAX_ERROR_REASON_BYTES
    assert decode_gateway_message(msg.encode()) == msg


@pytest.mark.parametrize(
    ("build", "message"),
    [
        (lambda: DataFrame(protocol.SEQ_MAX + 1, 0, 1, bytes(12)), "seq"),
        (lambda: DataFrame(0, -1, 1, bytes(12)), "node_clock_us"),
        (lambda: DataFrame(0, 0, 1, bytes(12), dropped_packets=70000), "dropped_packets"),
        (lambda: DataFrame(0, 0, 1, bytes(8200)), "payload"),
        (lambda: DataFrame(0, 0, 1, bytes(12), flags=0x80), "reserved flag"),
        (lambda: Hello(0, 0, 0), "boot_id"),
        (lambda: Welcome(1, 0, ack_every_frames=0), "ack_every_frames"),
        (lambda: ErrorMessage(1, "x" * 97), "reason"),
        (lambda: StatusFrame(0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, "é"), "firmware"),
    ],
)
def test_encoders_refuse_what_the_decoders_would(build: Any, message: str) -> None:
    with pytest.raises(FrameError, match=message):
        build()


# --------------------------------------------------------------------------- total decoders

GOLDEN = [bytes.fromhex(v["hex"]) for v in DOC["vectors"]]


@st.composite
def mutated(draw: st.DrawFn) -> bytes:
    """A golden message with a few bytes changed, cut or appended (near-valid input)."""
    raw = bytearray(draw(st.sampled_from(GOLDEN)))
    for _ in range(draw(st.integers(0, 3))):
        if raw:
            i = draw(st.integers(0, len(raw) - 1))
            raw[i] = draw(st.integers(0, 255))
    cut = draw(st.integers(0, len(raw)))
    return bytes(raw[:cut]) + draw(st.binary(max_size=8))


@settings(max_examples=400, deadline=None)
@given(data=st.one_of(st.binary(max_size=200), mutated()))
def test_any_bytes_give_a_message_or_a_frame_error(data: bytes) -> None:
    for decode in (decode_node_message, decode_gateway_message):
        try:
            msg = decode(data)
        except FrameError as exc:
            assert exc.code in set(protocol.ErrorCode)
        else:
            assert msg.encode() == data or msg.minor > protocol.VERSION_MINOR
    with contextlib.suppress(errors.FramePayloadError):
        check_payload(data, 1)


def _outcome(decode: Any, data: bytes, limit: int) -> Any:
    try:
        return decode(data, limit)
    except FrameError as exc:
        return type(exc), str(exc)


@settings(max_examples=400, deadline=None)
@given(
    data=st.one_of(mutated(), st.binary(max_size=64)),
    limit=st.sampled_from([protocol.MIN_MAX_FRAME_BYTES, 2048, protocol.MAX_FRAME_BYTES]),
)
def test_the_data_fast_path_decodes_exactly_as_the_general_path(data: bytes, limit: int) -> None:
    fast = _outcome(decode_node_message, data, limit)
    general = _outcome(protocol._decode_node_message, data, limit)
    assert fast == general


def test_a_message_over_the_configured_limit_is_refused_before_parsing() -> None:
    raw = b"\x00" * 3000
    with pytest.raises(errors.FrameTooLargeError):
        decode_node_message(raw, max_frame_bytes=2048)


def test_check_payload_says_whether_a_ring_start_packet_is_in_the_frame() -> None:
    plain = encode_packet(0x00, 0x0101, 0x0201, [1000, 1001])
    start = ring_start_packet(10.0, freq_hz=6.0)
    assert check_payload(plain + plain, 2) is False
    assert check_payload(plain + start, 2) is True
    assert check_payload(start, 1) is True
    # CT bits 7..1 without bit 0 (a frequency field on an ordinary packet) is no ring start
    assert check_payload(encode_packet(0x3C, 0x0101, 0x0201, [1000]), 1) is False


def test_ring_start_indices_walk_the_packets_and_stop_at_bytes_that_are_not_one() -> None:
    ring, data = ring_start_packet(10.0, 6.0), encode_packet(0x00, 3, 7, [1, 2, 3])
    payload = ring + data + data + ring + data
    assert protocol.ring_start_indices(payload) == [0, 3]
    assert protocol.ring_start_indices(data + ring + b"\x00junk" + ring) == [1]
    assert protocol.ring_start_indices(b"") == []
