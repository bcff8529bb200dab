"""The .x2t record codec (lidar_ips.core.capture), pure bytes in and out."""

from __future__ import annotations

import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lidar_ips.core.capture import (
    MAX_PAYLOAD_BYTES,
    RECORD_HEADER_BYTES,
    TIME_SLACK_US,
    Frame,
    Record,
    RecordClock,
    RecordParser,
    decode_records,
    encode_record,
    encode_records,
    max_advance_us,
)
from lidar_ips.errors import CaptureError, CaptureTruncatedError

records_st = st.lists(
    st.builds(Record, st.integers(0, 2**64 - 1), st.binary(max_size=300)), max_size=20
)


def test_record_layout_is_u64_u16_little_endian() -> None:
    data = encode_record(0x0102030405060708, b"\xaa\x55\x01")
    assert data == bytes.fromhex("08070605040302010300aa5501")
    assert RECORD_HEADER_BYTES == 10


def test_empty_and_maximal_payloads() -> None:
    big = bytes(range(256)) * 255 + bytes(range(255))
    assert len(big) == MAX_PAYLOAD_BYTES
    data = encode_records([Record(0, b""), Record(2**64 - 1, big)])
    assert list(decode_records(data)) == [Record(0, b""), Record(2**64 - 1, big)]


@pytest.mark.parametrize("t_us", [-1, -(2**40), 2**64])
def test_time_outside_u64_is_rejected(t_us: int) -> None:
    with pytest.raises(CaptureError, match="outside"):
        encode_record(t_us, b"")


def test_oversize_payload_is_rejected() -> None:
    with pytest.raises(CaptureError, match="65536 bytes"):
        encode_record(0, bytes(MAX_PAYLOAD_BYTES + 1))


def test_encode_records_accepts_tuples() -> None:
    assert encode_records([(5, b"ab")]) == encode_records([Record(5, b"ab")])


@given(records_st)
def test_round_trip(records: list[Record]) -> None:
    data = encode_records(records)
    assert len(data) == sum(RECORD_HEADER_BYTES + len(r.payload) for r in records)
    assert list(decode_records(data)) == records


@given(records_st, st.lists(st.integers(1, 64), min_size=1, max_size=50))
def test_parser_result_is_independent_of_chunking(records: list[Record], cuts: list[int]) -> None:
    data = encode_records(records)
    parser = RecordParser()
    got: list[Record] = []
    pos = 0
    i = 0
    while pos < len(data):
        step = cuts[i % len(cuts)]
        got += parser.feed(data[pos : pos + step])
        pos += step
        i += 1
    parser.finish()
    assert got == records
    assert parser.records_read == len(records)
    assert parser.bytes_read == len(data)


@given(records_st.filter(bool), st.data())
def test_truncation_keeps_intact_records_and_raises(
    records: list[Record], data: st.DataObject
) -> None:
    blob = encode_records(records)
    cut = data.draw(st.integers(0, len(blob) - 1))
    ends = []
    pos = 0
    for r in records:
        pos += RECORD_HEADER_BYTES + len(r.payload)
        ends.append(pos)
    intact = sum(1 for e in ends if e <= cut)
    parser = RecordParser()
    got = parser.feed(blob[:cut])
    assert got == records[:intact]
    at_boundary = cut == 0 or cut in ends
    if at_boundary:
        parser.finish()
    else:
        with pytest.raises(CaptureTruncatedError) as info:
            parser.finish()
        assert info.value.records_read == intact
        assert info.value.byte_offset == (ends[intact - 1] if intact else 0)
        assert f"{cut - info.value.byte_offset} stray bytes" in str(info.value)


def test_header_declaring_more_than_present_is_truncation() -> None:
    blob = struct.pack("<QH", 7, 100) + bytes(40)
    with pytest.raises(CaptureTruncatedError, match="50 stray bytes at offset 0 after 0"):
        list(decode_records(blob))


# --------------------------------------------------------------------------- resync mode

PROPS = settings(max_examples=150, deadline=None)

plausible_records_st = st.lists(
    st.tuples(st.integers(0, TIME_SLACK_US), st.binary(max_size=120)), max_size=12
).map(
    lambda pairs: [Record(sum(s for s, _ in pairs[: i + 1]), p) for i, (_, p) in enumerate(pairs)]
)


def _frames(data: bytes, cuts: list[int]) -> tuple[list[Frame], RecordParser]:
    """Resync-mode frames of ``data`` fed in pieces of the ``cuts`` sizes, adjacent untimed
    frames merged (where the parser hands skipped bytes on depends on the chunking, what it
    hands on does not)."""
    parser = RecordParser(resync=True)
    got: list[Frame] = []
    pos = i = 0
    while pos < len(data):
        step = cuts[i % len(cuts)]
        got += parser.feed_frames(data[pos : pos + step])
        pos += step
        i += 1
    got += parser.finish_frames()
    merged: list[Frame] = []
    for f in got:
        if f.t_us is None and merged and merged[-1].t_us is None:
            merged[-1] = Frame(None, merged[-1].payload + f.payload)
        elif f.t_us is not None or f.payload:
            merged.append(f)
    return merged, parser


@PROPS
@given(plausible_records_st, st.lists(st.integers(1, 64), min_size=1, max_size=20))
def test_resync_mode_reads_plausible_records_exactly(
    records: list[Record], cuts: list[int]
) -> None:
    frames, parser = _frames(encode_records(records), cuts)
    assert frames == [Frame(r.t_us, r.payload) for r in records]
    assert parser.resyncs == 0 and parser.truncated is None


@PROPS
@given(
    plausible_records_st,
    st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255)), max_size=6),
    st.integers(0, 2000),
    st.lists(st.integers(1, 300), min_size=1, max_size=20),
)
def test_resync_mode_on_damaged_captures_is_independent_of_chunking(
    records: list[Record], flips: list[tuple[int, int]], cut: int, cuts: list[int]
) -> None:
    data = bytearray(encode_records(records))
    for at, value in flips:
        if data:
            data[at % len(data)] = value
    blob = bytes(data[: len(data) - cut % (len(data) + 1)])
    whole, parser = _frames(blob, [len(blob) + 1])
    pieces, _ = _frames(blob, cuts)
    assert pieces == whole
    # Nothing is invented: every payload byte handed on is a byte of the file.
    assert sum(len(f.payload) for f in whole) <= len(blob)
    assert parser.bytes_read == len(blob)


@PROPS
@given(st.binary(max_size=3000), st.lists(st.integers(1, 500), min_size=1, max_size=10))
def test_resync_mode_never_raises_on_arbitrary_bytes(data: bytes, cuts: list[int]) -> None:
    whole, _ = _frames(data, [len(data) + 1])
    assert _frames(data, cuts)[0] == whole
    assert sum(len(f.payload) for f in whole) <= len(data)


def test_resync_mode_skips_a_corrupt_length_and_keeps_the_rest() -> None:
    records = [Record(1000 * i, bytes([i]) * 50) for i in range(10)]
    data = bytearray(encode_records(records))
    data[3 * 60 + 8] ^= 0x40  # record 3: 50 -> 114 bytes, over record 4 and into 5
    frames, parser = _frames(bytes(data), [7])
    assert parser.resyncs == 1
    assert "framing lost at byte" in (parser.first_resync or "")
    timed = [f for f in frames if f.t_us is not None]
    assert [f.t_us for f in timed] == [0, 1000, 2000, 3000, 6000, 7000, 8000, 9000]


def test_plain_feed_refuses_resync_mode() -> None:
    with pytest.raises(CaptureError, match="feed_frames"):
        RecordParser(resync=True).feed(b"")


# --------------------------------------------------------------------------- record clock


def test_the_bound_is_the_x2_rate_with_a_margin_of_two() -> None:
    # n bytes carry at most n / 2 samples of 1 / 3000 s: n / 6000 s, doubled, + span + slack.
    assert max_advance_us(0) == 30_000 + TIME_SLACK_US
    assert max_advance_us(6000) == 2_030_000 + TIME_SLACK_US


def _clock_run(times: list[int], size: int = 200) -> tuple[list[int | None], RecordClock]:
    clock = RecordClock()
    out = []
    for t in times:
        out.append(clock.check(t))
        clock.add_bytes(size)
    clock.finish()
    return out, clock


def test_one_time_jumping_forward_is_rejected_and_the_rest_believed() -> None:
    times = [1000 + 30_000 * i for i in range(10)]
    times[4] += 1 << 40  # the flipped bit of the issue: 12 days later
    got, clock = _clock_run(times)
    assert got == [t if i != 4 else None for i, t in enumerate(times)]
    assert (clock.rejected_jump, clock.rejected_back, clock.gaps) == (1, 0, 0)
    assert "record 4" in (clock.describe() or "") and "jumps forward" in (clock.describe() or "")


def test_one_time_going_back_is_rejected_and_the_rest_believed() -> None:
    times = [1000 + 30_000 * i for i in range(10)]
    times[6] -= 100_000
    got, clock = _clock_run(times)
    assert got == [t if i != 6 else None for i, t in enumerate(times)]
    assert (clock.rejected_back, clock.rejected_jump) == (1, 0)


def test_a_jump_confirmed_by_the_next_record_is_a_gap() -> None:
    times = [1000 + 30_000 * i for i in range(5)] + [60_000_000 + 30_000 * i for i in range(5)]
    got, clock = _clock_run(times)
    assert got[5] is None and got[6:] == times[6:]  # the pause costs one record's anchor
    assert (clock.gaps, clock.rejected) == (1, 0)


def test_a_jump_at_the_end_is_rejected_at_finish() -> None:
    got, clock = _clock_run([1000, 31_000, 10**12])
    assert got == [1000, 31_000, None] and clock.rejected_jump == 1


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(-(2**63), 2**64), max_size=30), st.integers(0, 70_000))
def test_the_clock_only_believes_plausible_times(times: list[int], size: int) -> None:
    got, clock = _clock_run(times, size)
    base, since, jumps = 0, 0, 0
    for t in got:
        if t is not None:
            assert t >= base  # never back
            jumps += t > base + max_advance_us(since)
            base, since = t, 0
        since += size
    assert jumps <= clock.gaps  # a step beyond the bound only where a pause was confirmed
    assert clock.rejected + clock.gaps + sum(t is not None for t in got) >= len(times)
