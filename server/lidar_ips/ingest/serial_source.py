"""An X2 wired straight to this host's serial port (USB-UART adapter), as a chunk source.

The X2 streams 115200 8N1 from power-on and has no Rx line, so the source only reads. Each
read gives a chunk ``(t_us, data)`` in the form :class:`lidar_ips.core.x2.StreamDecoder`
takes, like a ``.x2t`` record (``lidar_ips.ingest.file_source``), so live data and captures
go through the same code; ``record_to`` saves the chunks as a ``.x2t`` capture.

Timestamps are a **host-side approximation**. The record convention wants the acquisition
time of the first sample of the first packet that starts in the chunk; here::

    t = t_read - (len(data) - i_header) * 10 / baud         [s, host monotonic clock]

``t_read`` is ``time.monotonic_ns()`` when the read returned, ``i_header`` the offset of the
first ``AA 55`` in the chunk (0 if none) and 10 bits per byte is the 8N1 frame: the bytes
from the header on are assumed to have arrived back to back just before the read returned.
Times are microseconds from the estimated arrival of the first byte read, never decreasing.
What this ignores, and the ESP32 node (which stamps at the UART) will not: the X2 sends a
packet after measuring its samples (up to 40 / 3000 s = 13 ms earlier), the line is only
~60 % busy so the bytes are not back to back, and USB adapters deliver in bursts (FTDI
latency timer 16 ms by default). Expect stamps late by ~10-30 ms with a few ms of jitter;
the input buffer is flushed at open so stale bytes do not get fresh stamps. Reads ask for
``read_bytes`` bytes: pyserial returns as soon as that many have arrived, so ``t_read`` is
close to the arrival of the last one.
"""

from __future__ import annotations

import errno
import logging
import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from types import TracebackType

import serial

from lidar_ips.core.x2 import BAUD_RATE, HEADER
from lidar_ips.errors import LidarIpsError, SourceError
from lidar_ips.ingest.file_source import CaptureWriter

logger = logging.getLogger(__name__)

BITS_PER_BYTE = 10
"""8N1: start bit, 8 data bits, stop bit."""
DEFAULT_READ_BYTES = 256
"""About 38 ms of X2 stream (6.75 kB/s at LSN 40): short latency, few calls."""
DEFAULT_TIMEOUT_S = 0.1
IDLE_WARNING_S = 2.0


class SerialSource:
    """Chunks ``(t_us, data)`` read from an X2 on ``port``.

    ::

        with SerialSource("/dev/ttyUSB0", seconds=10, record_to="run.x2t") as src:
            for t_us, data in src:
                ...

    Stops at the first of: ``seconds`` of reading (host clock, from the first read),
    ``max_bytes`` bytes (the last chunk is cut to fit), ``stop`` set (checked after every read,
    so within ``timeout_s``), or the consumer leaving the loop. Without any it runs until
    interrupted. Opening happens at ``with`` entry (or at iteration); the recording, if any,
    is committed by :meth:`close` even after an error or Ctrl-C, since what was read is valid.

    ``SourceError`` (with the port and the cause) when the port cannot be opened (missing,
    permission, busy) or fails while reading (device unplugged).
    """

    def __init__(
        self,
        port: str,
        baudrate: int = BAUD_RATE,
        *,
        seconds: float | None = None,
        max_bytes: int | None = None,
        stop: threading.Event | None = None,
        record_to: str | os.PathLike[str] | None = None,
        read_bytes: int = DEFAULT_READ_BYTES,
        timeout_s: float = DEFAULT_TIMEOUT_S,
    ) -> None:
        if baudrate <= 0:
            raise SourceError(f"baud rate must be positive, got {baudrate}")
        if seconds is not None and seconds < 0:
            raise SourceError(f"seconds must be >= 0, got {seconds}")
        if max_bytes is not None and max_bytes < 0:
            raise SourceError(f"max_bytes must be >= 0, got {max_bytes}")
        if read_bytes < 1 or timeout_s <= 0:
            raise SourceError("read_bytes must be >= 1 and timeout_s > 0")
        self.port = port
        self.baudrate = baudrate
        self.seconds = seconds
        self.max_bytes = max_bytes
        self.stop = stop
        self.record_to = None if record_to is None else Path(record_to)
        self.read_bytes = read_bytes
        self.timeout_s = timeout_s
        self.bytes_read = 0
        self.chunks_read = 0
        self._serial: serial.Serial | None = None
        self._writer: CaptureWriter | None = None
        self._used = False

    # ------------------------------------------------------------------ lifecycle

    def open(self) -> None:
        if self._serial is not None:
            return
        try:
            ser = serial.Serial(
                self.port,
                self.baudrate,
                bytesize=serial.EIGHTBITS,
                parity=serial.PARITY_NONE,
                stopbits=serial.STOPBITS_ONE,
                timeout=self.timeout_s,
            )
            ser.reset_input_buffer()
        except (serial.SerialException, OSError, ValueError) as exc:
            raise SourceError(f"cannot open serial port {self.port}: {_cause(exc)}") from exc
        self._serial = ser
        if self.record_to is not None:
            writer = CaptureWriter(self.record_to, commit_on_error=True)
            try:
                writer.open()
            except LidarIpsError:
                ser.close()
                self._serial = None
                raise
            self._writer = writer
        logger.info("reading X2 on %s at %d baud", self.port, self.baudrate)

    def close(self) -> None:
        """Close the port and commit the recording (idempotent)."""
        ser, self._serial = self._serial, None
        writer, self._writer = self._writer, None
        try:
            if writer is not None:
                writer.commit()
                logger.info(
                    "recorded %d records (%d bytes) to %s",
                    writer.records_written,
                    writer.bytes_written,
                    writer.path,
                )
        finally:
            if ser is not None:
                ser.close()

    def __enter__(self) -> SerialSource:
        self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # ------------------------------------------------------------------ reading

    def __iter__(self) -> Iterator[tuple[int, bytes]]:
        if self._used:
            raise SourceError(f"serial source {self.port} can be iterated only once")
        self._used = True
        self.open()
        ser = self._serial
        assert ser is not None
        ns_per_byte = BITS_PER_BYTE * 1_000_000_000 / self.baudrate
        t_start_ns = time.monotonic_ns()
        t_origin_ns: int | None = None
        last_t_us = 0
        last_data_ns = t_start_ns
        warned_idle = False
        while True:
            if self.stop is not None and self.stop.is_set():
                return
            if self.seconds is not None and time.monotonic_ns() - t_start_ns >= self.seconds * 1e9:
                return
            want = self.read_bytes
            if self.max_bytes is not None:
                want = min(want, self.max_bytes - self.bytes_read)
                if want <= 0:
                    return
            try:
                data = ser.read(want)
            except (serial.SerialException, OSError) as exc:
                raise SourceError(
                    f"serial port {self.port} failed while reading: {_cause(exc)}"
                ) from exc
            t_read_ns = time.monotonic_ns()
            if not data:
                if not warned_idle and t_read_ns - last_data_ns > IDLE_WARNING_S * 1e9:
                    logger.warning(
                        "no bytes from %s for %.0f s: is the X2 powered and its Tx wired?",
                        self.port,
                        IDLE_WARNING_S,
                    )
                    warned_idle = True
                continue
            last_data_ns = t_read_ns
            warned_idle = False
            if t_origin_ns is None:
                t_origin_ns = round(t_read_ns - len(data) * ns_per_byte)
            i_header = data.find(HEADER)
            from_header = len(data) - max(i_header, 0)
            t_ns = t_read_ns - from_header * ns_per_byte
            t_us = max(last_t_us, round((t_ns - t_origin_ns) / 1000))
            last_t_us = t_us
            self.bytes_read += len(data)
            self.chunks_read += 1
            if self._writer is not None:
                self._writer.write(t_us, data)
            yield t_us, data


_ERRNO_NAMES = {
    errno.ENOENT: "no such device",
    errno.EACCES: "permission denied",
    errno.EBUSY: "device busy",
    errno.EIO: "input/output error (device unplugged?)",
}


def _cause(exc: BaseException) -> str:
    """The most specific reason in a pyserial/OS exception, for one-line messages."""
    code = getattr(exc, "errno", None)
    name = _ERRNO_NAMES.get(code) if isinstance(code, int) else None
    if name is not None:
        return f"{name} ({exc})"
    return str(exc) or type(exc).__name__
