"""What a node streams: X2 bytes with node-clock stamps, as async iterators for the node client.

A :class:`NodeSource` is an async iterator of chunks ``(t_us, data)`` plus two facts the
client (``lidar_ips.ingest.node_client``) needs to handle them:

* ``stamping``: what ``t_us`` means. ``SAMPLES``: the node-clock time (us) of the first
  sample of the first packet that starts in ``data``, the ``.x2t`` record rule
  (docs/capture-format.md), or None to go on counting samples at 3000 Hz; the uplink stamps
  packets from it (``NodeUplink.feed_samples``). ``RECEIPT``: the node-clock time the chunk
  was read off the UART, its last byte having just arrived; the uplink back-dates each
  packet by the stamp rule of docs/protocol.md (``NodeUplink.feed_received``).
* ``live``: the bytes come at their own pace (an X2, a real-time replay or simulation).
  The client never holds a live source back: while the gateway is away the ring drops its
  oldest frames, as the firmware's does. A source that is not live (a capture replayed as
  fast as possible) is read only while the ring has room, so nothing is dropped and the
  replay runs as fast as the gateway acknowledges.

The node clock of this process is :func:`node_clock_us` (CLOCK_MONOTONIC in us, the host's
``esp_timer_get_time``). Captures replayed keep their own sample times, rebased: the first
record is stamped ``base_us`` (default: the node clock when the replay starts) and the others
keep their distances to it, so the gateway sees the capture's timing and, in real time, a
clock that matches its arrivals.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import threading
import time
from collections.abc import AsyncGenerator, AsyncIterator
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

from lidar_ips.core.x2 import BAUD_RATE
from lidar_ips.errors import SourceError
from lidar_ips.ingest.file_source import CaptureFormat, FileSource
from lidar_ips.ingest.serial_source import DEFAULT_READ_BYTES, DEFAULT_TIMEOUT_S, SerialSource
from lidar_ips.ingest.uplink import X2Framer
from lidar_ips.protocol import X2_SAMPLE_RATE_HZ

NodeChunk = tuple[int | None, bytes]
"""``(t_us, data)``: a node-clock stamp in us (meaning per :class:`Stamping`), raw X2 bytes."""

REALTIME_RAW_BLOCK_BYTES = 256
"""Block size of a raw ``.bin`` replayed in real time: ~38 ms of X2 data, like a UART read."""
_YIELD_EVERY = 64  # chunks between yields to the event loop when nothing else would


def node_clock_us() -> int:
    """The node clock of a host node: CLOCK_MONOTONIC, microseconds."""
    return time.monotonic_ns() // 1000


class Stamping(StrEnum):
    SAMPLES = "samples"
    """``t_us`` is the node time of the first sample of the chunk's first packet (or None)."""
    RECEIPT = "receipt"
    """``t_us`` is the node time the chunk was read; packets are back-dated from it."""


@dataclass
class NodeSource:
    """An async iterator of :data:`NodeChunk` with its ``stamping`` and ``live`` facts (see
    the module docstring); ``name`` is for messages. Iterate once; ``aclose`` (or leaving an
    ``aclosing`` block) releases what it holds (a serial port, a file)."""

    chunks: AsyncGenerator[NodeChunk, None]
    stamping: Stamping
    live: bool
    name: str

    def __aiter__(self) -> AsyncIterator[NodeChunk]:
        return self.chunks

    async def aclose(self) -> None:
        await self.chunks.aclose()


async def _pace(start_ns: int, offset_us: int) -> None:
    """Sleep until ``offset_us`` after ``start_ns`` (monotonic); at once when behind."""
    delay = (start_ns + offset_us * 1000 - time.monotonic_ns()) / 1e9
    if delay > 0:
        await asyncio.sleep(delay)


# --------------------------------------------------------------------------- captures


def capture_source(
    path: str | os.PathLike[str],
    *,
    realtime: bool = False,
    base_us: int | None = None,
    seconds: float | None = None,
) -> NodeSource:
    """A ``.x2t`` or raw ``.bin`` capture (format by suffix, as ``FileSource``).

    ``realtime``: send each record when the wall clock reaches its stamp (a raw dump is
    paced by its sample count at 3000 Hz), a live source; otherwise as fast as the ring
    and the gateway allow. ``base_us``: the first record's node-clock stamp (default: the
    node clock at the start). ``seconds``: stop after this much capture time. Raises
    ``CaptureError`` for a file that cannot be read (at the first iteration).
    """
    if seconds is not None and not seconds > 0:
        raise SourceError(f"seconds must be > 0, got {seconds}")
    src = FileSource(path)
    if src.format is CaptureFormat.X2T:
        chunks = _x2t_chunks(src, realtime, base_us, seconds)
    else:
        if realtime:
            src = FileSource(path, block_size=REALTIME_RAW_BLOCK_BYTES)
        chunks = _raw_chunks(src, realtime, base_us, seconds)
    return NodeSource(chunks, Stamping.SAMPLES, realtime, src.name)


async def _x2t_chunks(
    src: FileSource, realtime: bool, base_us: int | None, seconds: float | None
) -> AsyncGenerator[NodeChunk, None]:
    start_ns = time.monotonic_ns()
    base = node_clock_us() if base_us is None else base_us
    first: int | None = None
    for i, (t_us, data) in enumerate(src):
        assert t_us is not None  # every .x2t record has a time
        if first is None:
            first = t_us
        offset = t_us - first
        if seconds is not None and offset >= seconds * 1e6:
            return
        if realtime:
            await _pace(start_ns, offset)
        elif i % _YIELD_EVERY == 0:
            await asyncio.sleep(0)
        yield base + offset, data


async def _raw_chunks(
    src: FileSource, realtime: bool, base_us: int | None, seconds: float | None
) -> AsyncGenerator[NodeChunk, None]:
    start_ns = time.monotonic_ns()
    base = node_clock_us() if base_us is None else base_us
    # Raw bytes carry no time: the first chunk anchors the stream at ``base`` and the uplink
    # counts samples from there; pacing (and --seconds) count them here the same way.
    framer = X2Framer()
    samples = 0
    for i, (_, data) in enumerate(src):
        offset = samples * 1_000_000 // X2_SAMPLE_RATE_HZ
        if seconds is not None and offset >= seconds * 1e6:
            return
        if realtime:
            await _pace(start_ns, offset)
        elif i % _YIELD_EVERY == 0:
            await asyncio.sleep(0)
        yield (base if i == 0 else None), data
        samples += sum(p.lsn for p in framer.feed(data) if not p.ring_start)


# --------------------------------------------------------------------------- serial port


def serial_source(
    port: str,
    *,
    baudrate: int = BAUD_RATE,
    seconds: float | None = None,
    max_bytes: int | None = None,
    record_to: str | os.PathLike[str] | None = None,
    read_bytes: int = DEFAULT_READ_BYTES,
    timeout_s: float = DEFAULT_TIMEOUT_S,
) -> NodeSource:
    """An X2 on a serial port (a USB-UART adapter; a pty in tests), read in a thread.

    Each chunk is stamped with :func:`node_clock_us` right after pyserial's read returned
    (``RECEIPT``), the ``t_read`` of the stamp rule. ``seconds``/``max_bytes``/``record_to``
    /``read_bytes``/``timeout_s`` as :class:`~lidar_ips.ingest.serial_source.SerialSource`.
    The port is opened here, so a missing or busy port raises ``SourceError`` at once.
    """
    reader = SerialSource(
        port,
        baudrate,
        seconds=seconds,
        max_bytes=max_bytes,
        stop=threading.Event(),
        record_to=None if record_to is None else Path(record_to),
        read_bytes=read_bytes,
        timeout_s=timeout_s,
    )
    reader.open()
    return NodeSource(_serial_chunks(reader), Stamping.RECEIPT, True, port)


_END = object()


async def _serial_chunks(reader: SerialSource) -> AsyncGenerator[NodeChunk, None]:
    loop = asyncio.get_running_loop()
    queue: asyncio.Queue[object] = asyncio.Queue()
    stop = reader.stop
    assert stop is not None

    def put(item: object) -> None:
        with contextlib.suppress(RuntimeError):  # the loop is gone: nobody is listening
            loop.call_soon_threadsafe(queue.put_nowait, item)

    def read() -> None:
        # The blocking reads live in this thread so the event loop never waits on the UART;
        # the stamp is taken here, right after the read returned.
        try:
            for _, data in reader:
                put((node_clock_us(), data))
        except BaseException as exc:
            put(exc)
        finally:
            put(_END)

    thread = threading.Thread(target=read, name=f"serial {reader.port}", daemon=True)
    thread.start()
    try:
        while True:
            item = await queue.get()
            if item is _END:
                return
            if isinstance(item, BaseException):
                raise item
            assert isinstance(item, tuple)
            yield item
    finally:
        stop.set()  # the reader checks it after every read (within timeout_s)
        await asyncio.to_thread(thread.join)
        reader.close()
