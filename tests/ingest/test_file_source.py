"""Capture files on disk: FileSource (reading, damage), CaptureWriter / write_capture."""

from __future__ import annotations

import io
import logging
import os
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lidar_ips.core.capture import RECORD_HEADER_BYTES, TIME_SLACK_US, Record, encode_records
from lidar_ips.errors import CaptureError, CaptureTruncatedError
from lidar_ips.ingest.file_source import (
    CaptureFormat,
    CaptureWriter,
    FileSource,
    detect_format,
    read_capture,
    write_capture,
)


# Non-decreasing times that advance as a streaming X2 allows (capture.max_advance_us: any
# step up to TIME_SLACK_US is plausible whatever the bytes), as every writer produces them.
def _plausible_times(pairs: list[tuple[int, bytes]]) -> list[Record]:
    out, t = [], 0
    for step, p in pairs:
        t += step
        out.append(Record(t, p))
    return out


records_st = st.lists(
    st.tuples(st.integers(0, TIME_SLACK_US), st.binary(max_size=200)), max_size=15
).map(_plausible_times)


# --------------------------------------------------------------------------- formats


@pytest.mark.parametrize(
    ("name", "fmt"),
    [
        ("a.x2t", "x2t"),
        ("A.X2T", "x2t"),
        ("a.bin", "raw"),
        ("a", "raw"),
        ("a.x2t.bin", "raw"),
        ("-", "raw"),
    ],
)
def test_detect_format(name: str, fmt: str) -> None:
    assert detect_format(name) == CaptureFormat(fmt)


def test_unknown_forced_format_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(CaptureError, match=r"unknown capture format 'csv'"):
        FileSource(tmp_path / "a.bin", "csv")


# --------------------------------------------------------------------------- round trips


@settings(max_examples=60, deadline=None)
@given(records_st, st.integers(1, 97))
def test_any_records_round_trip_through_a_file(records: list[Record], block: int) -> None:
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "cap.x2t"
        assert write_capture(path, records) == len(records)
        assert path.read_bytes() == encode_records(records)
        src = FileSource(path, block_size=block)
        assert [Record(t, p) for t, p in src if t is not None] == records
        assert src.damage is None
        assert src.records_read == len(records)
        assert src.bytes_read == path.stat().st_size
        assert os.listdir(d) == ["cap.x2t"]  # no temporary file left behind


@settings(max_examples=80, deadline=None)
@given(records_st.filter(bool), st.data())
def test_any_truncation_yields_the_intact_records_and_a_damage_message(
    records: list[Record], data: st.DataObject
) -> None:
    blob = encode_records(records)
    cut = data.draw(st.integers(0, len(blob) - 1), label="cut")
    block = data.draw(st.integers(1, 64), label="block")
    ends = []
    pos = 0
    for r in records:
        pos += RECORD_HEADER_BYTES + len(r.payload)
        ends.append(pos)
    intact = sum(1 for e in ends if e <= cut)
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "cut.x2t"
        path.write_bytes(blob[:cut])
        src = FileSource(path, block_size=block)
        got = [Record(t, p) for t, p in src if t is not None]
        assert got == records[:intact]
        if cut == 0 or cut in ends:
            assert src.damage is None
        else:
            assert src.damage is not None
            assert str(path) in src.damage
            assert f"{cut - (ends[intact - 1] if intact else 0)} stray bytes" in src.damage
            assert f"after {intact} intact records" in src.damage
            with pytest.raises(CaptureTruncatedError) as info:
                list(FileSource(path, block_size=block, strict=True))
            assert info.value.records_read == intact


def test_damage_is_logged_as_warning(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    path = tmp_path / "cut.x2t"
    path.write_bytes(encode_records([(0, b"abc"), (10, b"defg")])[:-2])
    with caplog.at_level(logging.WARNING, logger="lidar_ips.ingest.file_source"):
        assert list(FileSource(path)) == [(0, b"abc"), (None, b"de")]  # the cut tail, untimed
    assert [r.levelname for r in caplog.records] == ["WARNING"]
    assert "damaged capture" in caplog.records[0].getMessage()


def test_time_going_back_keeps_the_framing_and_every_record(tmp_path: Path) -> None:
    # One bad time (a flipped bit) with a plausible successor: the framing is intact, every
    # record is read; judging the time is the decoder's clock's job (RecordClock).
    blob = encode_records([(1000, b"\x01" * 8), (2000, b"\x02" * 8), (5, b"\x03"), (3000, b"")])
    path = tmp_path / "flipped.x2t"
    path.write_bytes(blob)
    src = FileSource(path, block_size=5)
    assert list(src) == [(1000, b"\x01" * 8), (2000, b"\x02" * 8), (5, b"\x03"), (3000, b"")]
    assert src.damage is None
    assert src.records_read == 4
    # strict: the plain framing, which stops at a time going back.
    with pytest.raises(CaptureTruncatedError, match="goes back in time") as info:
        list(FileSource(path, strict=True))
    assert info.value.byte_offset == 36


def _sim_records(n: int = 60) -> list[Record]:
    """Records like a recording's: ~200-byte payloads, ~30 ms apart."""
    rng = np.random.default_rng(5)
    return [
        Record(
            1000 + 30_000 * i,
            rng.integers(0, 256, int(rng.integers(150, 260))).astype(np.uint8).tobytes(),
        )
        for i in range(n)
    ]


@pytest.mark.parametrize("index", [0, 7, 30, 59])
@pytest.mark.parametrize("bit", [3, 20, 40, 63])
def test_one_flipped_time_bit_costs_one_time_never_the_rest(
    tmp_path: Path, index: int, bit: int
) -> None:
    records = _sim_records()
    bad = list(records)
    bad[index] = Record(records[index].t_us ^ (1 << bit), records[index].payload)
    path = tmp_path / "flip.x2t"
    path.write_bytes(encode_records(bad))
    got = list(FileSource(path, block_size=997))
    assert [p for _, p in got] == [r.payload for r in records]  # every byte, same framing
    assert [t for t, _ in got] == [r.t_us for r in bad]


@pytest.mark.parametrize("index", [0, 5, 31, 58])
@pytest.mark.parametrize("delta", [1, -1, 300, -150, 0x4000])
def test_corrupt_length_field_resynchronises_on_the_next_records(
    tmp_path: Path, index: int, delta: int
) -> None:
    records = _sim_records()
    blob = bytearray(encode_records(records))
    at = sum(RECORD_HEADER_BYTES + len(r.payload) for r in records[:index]) + 8
    size = int.from_bytes(blob[at : at + 2], "little")
    blob[at : at + 2] = ((size + delta) % 65536).to_bytes(2, "little")
    path = tmp_path / "len.x2t"
    path.write_bytes(bytes(blob))
    src = FileSource(path, block_size=4096)
    got = list(src)
    # Every byte of the file reaches the decoder (payloads, and the misread part untimed).
    assert sum(len(p) for _, p in got) <= len(blob)
    timed = [(t, p) for t, p in got if t is not None]
    # Framing is found again at the first record that starts after the damaged record's
    # claimed end (one inside it cannot be told from its payload): the rest is intact.
    starts = np.cumsum([0] + [RECORD_HEADER_BYTES + len(r.payload) for r in records])
    claimed_end = at + 2 + (size + delta) % 65536
    tail = [
        (r.t_us, r.payload) for r, s0 in zip(records, starts, strict=False) if s0 >= claimed_end
    ]
    assert timed[len(timed) - len(tail) :] == tail
    assert len(timed) >= len(tail) + index
    assert src.damage is not None and ("framing" in src.damage or "ends inside" in src.damage)


@pytest.mark.parametrize("size", [0, 1, 9, 10, 100, 5000, 200_000])
def test_noise_named_x2t_is_read_untimed_without_error(tmp_path: Path, size: int) -> None:
    data = np.random.default_rng(size).integers(0, 256, size).astype(np.uint8).tobytes()
    path = tmp_path / "noise.x2t"
    path.write_bytes(data)
    got = list(FileSource(path))
    assert b"".join(p for _, p in got) in (data, data[RECORD_HEADER_BYTES:]) or len(data) < 11


def test_equal_times_are_not_damage(tmp_path: Path) -> None:
    path = tmp_path / "eq.x2t"
    write_capture(path, [(5, b"a"), (5, b""), (5, b"b")])
    src = FileSource(path)
    assert list(src) == [(5, b"a"), (5, b""), (5, b"b")]
    assert src.damage is None


@pytest.mark.parametrize("block", [1, 7, 64, 1 << 16])
def test_raw_dump_chunks_concatenate_to_the_file(tmp_path: Path, block: int) -> None:
    data = bytes(range(256)) * 10 + b"\xaa"
    path = tmp_path / "dump.bin"
    path.write_bytes(data)
    src = FileSource(path, block_size=block)
    chunks = list(src)
    assert all(t is None for t, _ in chunks)
    assert all(len(c) <= block for _, c in chunks)
    assert b"".join(c for _, c in chunks) == data
    assert src.bytes_read == len(data)
    assert src.records_read == 0


def test_forced_format_overrides_the_suffix(tmp_path: Path) -> None:
    blob = encode_records([(7, b"xyz")])
    path = tmp_path / "timed.bin"
    path.write_bytes(blob)
    assert list(FileSource(path, "x2t")) == [(7, b"xyz")]
    assert list(FileSource(path)) == [(None, blob)]
    assert list(FileSource(path, CaptureFormat.RAW)) == [(None, blob)]


def test_stdin(tmp_path: Path) -> None:
    blob = encode_records([(1, b"ab"), (2, b"cd")])
    assert list(FileSource("-", "x2t", stdin=io.BytesIO(blob))) == [(1, b"ab"), (2, b"cd")]
    src = FileSource("-", stdin=io.BytesIO(blob))
    assert list(src) == [(None, blob)]
    assert src.name == "<stdin>"


def test_source_can_be_iterated_again(tmp_path: Path) -> None:
    path = tmp_path / "c.x2t"
    write_capture(path, [(1, b"a"), (2, b"b")])
    src = FileSource(path)
    assert list(src) == list(src) == [(1, b"a"), (2, b"b")]
    assert src.records_read == 2


# --------------------------------------------------------------------------- errors


def test_missing_file_names_the_path(tmp_path: Path) -> None:
    path = tmp_path / "nope.x2t"
    with pytest.raises(CaptureError, match=r"cannot open capture .*nope\.x2t: no such file"):
        list(FileSource(path))


def test_directory_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(CaptureError, match="is a directory"):
        list(FileSource(tmp_path))


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads files whatever their mode")
def test_unreadable_file_names_the_path(tmp_path: Path) -> None:
    path = tmp_path / "secret.bin"
    path.write_bytes(b"x")
    path.chmod(0)
    with pytest.raises(CaptureError, match=r"secret\.bin: permission denied"):
        list(FileSource(path))


def test_bad_block_size(tmp_path: Path) -> None:
    with pytest.raises(CaptureError, match="block size"):
        FileSource(tmp_path / "a.bin", block_size=0)


def test_read_capture_raises_at_damage(tmp_path: Path) -> None:
    path = tmp_path / "c.x2t"
    write_capture(path, [(1, b"a"), (2, b"bc")])
    assert read_capture(path) == [Record(1, b"a"), Record(2, b"bc")]
    path.write_bytes(path.read_bytes()[:-1])
    with pytest.raises(CaptureTruncatedError, match=r"c\.x2t: damaged capture"):
        read_capture(path)


# --------------------------------------------------------------------------- writer


def test_writer_is_atomic_and_discards_on_error(tmp_path: Path) -> None:
    path = tmp_path / "cap.x2t"
    write_capture(path, [(1, b"old")])
    with pytest.raises(RuntimeError), CaptureWriter(path) as w:
        w.write(1, b"new")
        assert sorted(os.listdir(tmp_path))[0].startswith(".cap.x2t.")  # temp beside it
        assert path.read_bytes() == encode_records([(1, b"old")])  # old one untouched
        raise RuntimeError("boom")
    assert os.listdir(tmp_path) == ["cap.x2t"]
    assert path.read_bytes() == encode_records([(1, b"old")])


def test_writer_commit_on_error_keeps_what_was_written(tmp_path: Path) -> None:
    path = tmp_path / "live.x2t"
    with pytest.raises(KeyboardInterrupt), CaptureWriter(path, commit_on_error=True) as w:
        w.write(10, b"ab")
        raise KeyboardInterrupt
    assert read_capture(path) == [Record(10, b"ab")]
    assert w.records_written == 1
    assert w.bytes_written == RECORD_HEADER_BYTES + 2


def test_writer_rejects_decreasing_times_and_bad_records(tmp_path: Path) -> None:
    path = tmp_path / "c.x2t"
    with pytest.raises(CaptureError, match="must not decrease"):
        write_capture(path, [(5, b""), (4, b"")])
    with pytest.raises(CaptureError, match="outside"):
        write_capture(path, [(-1, b"")])
    with pytest.raises(CaptureError, match="65535"):
        write_capture(path, [(0, bytes(70000))])
    assert os.listdir(tmp_path) == []


def test_writer_into_missing_directory(tmp_path: Path) -> None:
    with pytest.raises(CaptureError, match=r"cannot write capture .*no such file"):
        write_capture(tmp_path / "no" / "c.x2t", [(0, b"")])


def test_writer_misuse(tmp_path: Path) -> None:
    w = CaptureWriter(tmp_path / "c.x2t")
    with pytest.raises(CaptureError, match="not open"):
        w.write(0, b"")
    with w:
        pass
    with pytest.raises(CaptureError, match="already used"):
        w.open()
    assert read_capture(tmp_path / "c.x2t") == []


def test_writer_to_stdout(capsysbinary: pytest.CaptureFixture[bytes]) -> None:
    write_capture("-", [(3, b"hi")])
    assert capsysbinary.readouterr().out == encode_records([(3, b"hi")])
