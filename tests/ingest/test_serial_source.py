"""SerialSource through a real pseudo-terminal: the master side plays the X2."""

from __future__ import annotations

import os
import pty
import threading
import time
import tty
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from lidar_ips.core.capture import Record
from lidar_ips.core.x2 import (
    StreamDecoder,
    angle_to_raw,
    decode_bytes,
    encode_packet,
    ring_start_packet,
)
from lidar_ips.errors import CaptureError, SourceError
from lidar_ips.ingest.file_source import read_capture
from lidar_ips.ingest.serial_source import SerialSource


def x2_stream(n_revs: int, seed: int, freq_hz: float = 6.0, lsn: int = 40) -> bytes:
    """``n_revs`` revolutions: a ring start, then ordinary packets over 360 degrees."""
    rng = np.random.default_rng(seed)
    n = round(3000 / freq_hz)
    step = 360.0 / n
    out = []
    for _ in range(n_revs):
        out.append(ring_start_packet(0.0, freq_hz))
        for k in range(0, n, lsn):
            m = min(lsn, n - k)
            words = rng.integers(480, 32000, m)
            words[rng.random(m) < 0.1] = 0
            fsa, lsa = angle_to_raw(k * step), angle_to_raw((k + m - 1) * step)
            out.append(encode_packet(0, fsa, lsa, words))
    return b"".join(out)


@dataclass
class Pty:
    """A pseudo-terminal: the test writes X2 bytes on ``master``, pyserial opens ``port``."""

    master: int
    slave: int
    port: str
    stop: threading.Event = field(default_factory=threading.Event)
    threads: list[threading.Thread] = field(default_factory=list)
    closed: bool = False

    def play(self, data: bytes, piece: int = 173) -> None:
        """Write ``data`` from a thread, in pieces, until done or :meth:`close_master`."""

        def run() -> None:
            view = memoryview(data)
            while view and not self.stop.is_set():
                try:
                    n = os.write(self.master, view[:piece])
                except BlockingIOError:
                    time.sleep(0.002)
                    continue
                except OSError:
                    return
                view = view[n:]

        t = threading.Thread(target=run, daemon=True)
        t.start()
        self.threads.append(t)

    def close_master(self) -> None:
        """The cable comes out. Writers stop first: a closed fd number is soon reused."""
        self.stop.set()
        for t in self.threads:
            t.join(5)
        if not self.closed:
            self.closed = True
            os.close(self.master)


@pytest.fixture
def fake_x2() -> Iterator[Pty]:
    master, slave = pty.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    p = Pty(master, slave, os.ttyname(slave))
    yield p
    p.close_master()
    os.close(slave)


def test_bytes_arrive_intact_and_decode(fake_x2: Pty, tmp_path: Path) -> None:
    stream = x2_stream(3, seed=1)
    record = tmp_path / "live.x2t"
    with SerialSource(fake_x2.port, max_bytes=len(stream), record_to=record, timeout_s=0.05) as src:
        fake_x2.play(stream)
        chunks = list(src)
    assert b"".join(d for _, d in chunks) == stream
    assert src.bytes_read == len(stream)
    assert src.chunks_read == len(chunks)
    times = [t for t, _ in chunks]
    assert times[0] == 0  # the stream starts with a header: origin = first byte
    assert times == sorted(times)

    dec = StreamDecoder()
    for t_us, data in chunks:
        dec.feed(data, t_us)
    dec.finish()
    _, expected = decode_bytes(stream)
    assert dec.stats.packets == expected.packets == 3 * 14  # ring start + 13 packets
    assert dec.stats.samples == expected.samples
    assert dec.stats.checksum_errors == 0
    assert dec.stats.bytes_skipped == 0

    assert read_capture(record) == [Record(t, d) for t, d in chunks]


def test_chunk_time_is_read_time_minus_wire_time_from_first_header(fake_x2: Pty) -> None:
    # 7 bytes of garbage before the first packet. Written before the first read, so that read
    # returns a full block; its stamp refers to the header, 7 bytes (10 bits each) after the
    # first byte, which is the time origin.
    data = b"\x00" * 7 + x2_stream(1, seed=2)[:500]
    with SerialSource(fake_x2.port, max_bytes=len(data), read_bytes=256, timeout_s=1.0) as src:
        assert os.write(fake_x2.master, data) == len(data)
        chunks = list(src)
    assert [len(d) for _, d in chunks] == [256, 251]
    assert chunks[0][0] == round(7 * 10 / 115200 * 1e6)
    assert chunks[1][0] >= chunks[0][0]


def test_max_bytes_cuts_the_last_chunk(fake_x2: Pty) -> None:
    stream = x2_stream(1, seed=3)
    with SerialSource(fake_x2.port, max_bytes=1000, read_bytes=300, timeout_s=0.05) as src:
        fake_x2.play(stream)
        chunks = list(src)
    assert b"".join(d for _, d in chunks) == stream[:1000]
    assert all(len(d) <= 300 for _, d in chunks)


def test_stop_event_ends_the_iteration(fake_x2: Pty) -> None:
    stop = threading.Event()
    got = []
    with SerialSource(fake_x2.port, stop=stop, timeout_s=0.05) as src:
        fake_x2.play(x2_stream(1, seed=4))
        for chunk in src:
            got.append(chunk)
            stop.set()
    assert len(got) == 1


def test_seconds_limit_ends_an_idle_port(fake_x2: Pty) -> None:
    with SerialSource(fake_x2.port, seconds=0.2, timeout_s=0.05) as src:
        assert list(src) == []
    with SerialSource(fake_x2.port, seconds=0) as src:
        assert list(src) == []


def test_nonexistent_port_is_a_source_error() -> None:
    port = "/dev/ttyNONEXISTENT-lidar-ips"
    with pytest.raises(SourceError, match=r"cannot open serial port /dev/ttyNONEXISTENT-lidar-ips"):
        SerialSource(port).open()
    with pytest.raises(SourceError, match="no such device"):
        list(SerialSource(port))


def test_unplugged_device_is_a_source_error_and_keeps_the_recording(
    fake_x2: Pty, tmp_path: Path
) -> None:
    stream = x2_stream(1, seed=5)
    record = tmp_path / "cut.x2t"
    got: list[tuple[int, bytes]] = []
    with (
        pytest.raises(SourceError, match=r"serial port .* failed while reading"),
        SerialSource(fake_x2.port, record_to=record, timeout_s=0.05) as src,
    ):
        fake_x2.play(stream)
        for chunk in src:
            got.append(chunk)
            if sum(len(d) for _, d in got) == len(stream):
                fake_x2.close_master()  # the cable comes out
    assert b"".join(d for _, d in got) == stream
    assert read_capture(record) == [Record(t, d) for t, d in got]


def test_recording_into_missing_directory_closes_the_port(fake_x2: Pty, tmp_path: Path) -> None:
    src = SerialSource(fake_x2.port, record_to=tmp_path / "no" / "x.x2t")
    with pytest.raises(CaptureError, match="cannot write capture"):
        src.open()
    with SerialSource(fake_x2.port, seconds=0) as again:  # the port was released
        assert list(again) == []


@pytest.mark.parametrize(
    "kwargs",
    [{"baudrate": 0}, {"seconds": -1.0}, {"max_bytes": -1}, {"read_bytes": 0}, {"timeout_s": 0.0}],
)
def test_bad_options(kwargs: dict[str, Any]) -> None:
    with pytest.raises(SourceError):
        SerialSource("/dev/null", **kwargs)


def test_iterates_once(fake_x2: Pty) -> None:
    with SerialSource(fake_x2.port, seconds=0) as src:
        list(src)
        with pytest.raises(SourceError, match="only once"):
            list(src)
