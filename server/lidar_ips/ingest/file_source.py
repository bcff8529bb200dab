"""Captures on disk: read ``.x2t`` timed captures and raw ``.bin`` dumps, write ``.x2t``.

Reading yields *chunks* ``(t_us, data)``, the unit :class:`lidar_ips.core.x2.StreamDecoder`
takes: for a ``.x2t`` file one chunk per record (``t_us`` node-clock microseconds from the
start of the capture, see :mod:`lidar_ips.core.capture`), for a raw dump blocks of bytes with
``t_us = None`` (the decoder then uses the nominal 3000 Hz time base from 0 s). Files are read
in blocks of :data:`DEFAULT_BLOCK_BYTES`, so memory stays bounded whatever the file size.

Damage. A ``.x2t`` file has no sync marks, so the record framing is checked against the
record times (:class:`lidar_ips.core.capture.RecordParser` with ``resync=True``): a record
whose time is implausible while the next one's is plausible only has a bad time (a flipped
bit of ``t_us``: the decoder's :class:`~lidar_ips.core.capture.RecordClock` doubts it and
its samples take the nominal time base); two implausible in a row mean a corrupt length
field, and the reader scans on for the next plausible pair of records, passing the bytes in
between on untimed (they still hold X2 packets). A file that ends inside a record has its
last bytes passed on untimed too. Reading never stops early: ``damage`` holds a one-line
description and a WARNING is logged. ``strict=True`` uses the plain framing instead and
raises ``CaptureTruncatedError`` at the first damage (a truncated tail, or a time going
back). Raw dumps cannot be damaged in this sense; the decoder counts whatever bytes are not
packets.

Writing goes through :class:`CaptureWriter`: to a temporary file beside the target, renamed
over it only when complete, so a reader never sees half a capture under the final name.

The path ``-`` means standard input (reading, raw unless a format is forced) or standard
output (writing, not atomic).
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import uuid
from collections.abc import Iterable, Iterator
from enum import StrEnum
from pathlib import Path
from types import TracebackType
from typing import BinaryIO

from lidar_ips.core.capture import RECORD_HEADER_BYTES, Record, RecordParser, encode_record
from lidar_ips.errors import CaptureError, CaptureTruncatedError

logger = logging.getLogger(__name__)

Chunk = tuple[int | None, bytes]
"""``(t_us, data)``: record time in node-clock microseconds (None for raw bytes), raw X2 bytes."""

DEFAULT_BLOCK_BYTES = 1 << 16
STDIO_PATH = "-"
X2T_SUFFIX = ".x2t"


class CaptureFormat(StrEnum):
    X2T = "x2t"
    """Timed records (``lidar_ips.core.capture``)."""
    RAW = "raw"
    """Bytes exactly as they came off the X2's UART, no timestamps."""


def detect_format(path: str | os.PathLike[str]) -> CaptureFormat:
    """``X2T`` for a ``.x2t`` suffix (any case), ``RAW`` for anything else, stdin included."""
    p = os.fspath(path)
    if p != STDIO_PATH and Path(p).suffix.lower() == X2T_SUFFIX:
        return CaptureFormat.X2T
    return CaptureFormat.RAW


def _open_error(path: str, exc: OSError, action: str) -> CaptureError:
    if isinstance(exc, FileNotFoundError):
        reason = "no such file or directory"
    elif isinstance(exc, PermissionError):
        reason = "permission denied"
    elif isinstance(exc, IsADirectoryError):
        reason = "is a directory"
    else:
        reason = exc.strerror or str(exc)
    return CaptureError(f"cannot {action} capture {path}: {reason}")


class FileSource:
    """The chunks of one capture file (or stdin), in file order.

    ``fmt`` forces the format (``"x2t"`` / ``"raw"``); by default it follows the suffix
    (:func:`detect_format`). Iterate to get :data:`Chunk` tuples. After (or during) the
    iteration: ``records_read`` (``.x2t`` records yielded; 0 for raw), ``bytes_read`` (file
    bytes read), ``resyncs`` (losses of the record framing), ``damage`` (None, or what was
    damaged and how it was read past; see the module docstring).
    A file can be iterated again (counters restart); stdin only once.

    Raises ``CaptureError`` naming the path when the file cannot be opened or read, and with
    ``strict=True`` ``CaptureTruncatedError`` at damage instead of stopping quietly.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        fmt: CaptureFormat | str | None = None,
        *,
        block_size: int = DEFAULT_BLOCK_BYTES,
        strict: bool = False,
        stdin: BinaryIO | None = None,
    ) -> None:
        if block_size < 1:
            raise CaptureError(f"block size must be >= 1 byte, got {block_size}")
        self._path = os.fspath(path)
        try:
            self.format = detect_format(self._path) if fmt is None else CaptureFormat(fmt)
        except ValueError as exc:
            choices = ", ".join(f.value for f in CaptureFormat)
            raise CaptureError(f"unknown capture format {fmt!r} (choose {choices})") from exc
        self.block_size = block_size
        self.strict = strict
        self._stdin = stdin
        self.records_read = 0
        self.bytes_read = 0
        self.resyncs = 0
        self.damage: str | None = None

    @property
    def is_stdin(self) -> bool:
        return self._path == STDIO_PATH

    @property
    def name(self) -> str:
        """The path as given, ``<stdin>`` for ``-`` (for messages)."""
        return "<stdin>" if self.is_stdin else self._path

    def __iter__(self) -> Iterator[Chunk]:
        self.records_read = 0
        self.bytes_read = 0
        self.resyncs = 0
        self.damage = None
        if self.is_stdin:
            stream = self._stdin if self._stdin is not None else sys.stdin.buffer
            yield from self._chunks(stream)
            return
        try:
            f = open(self._path, "rb")  # noqa: SIM115 - closed by the with below
        except OSError as exc:
            raise _open_error(self._path, exc, "open") from exc
        with f:
            yield from self._chunks(f)

    # ------------------------------------------------------------------ internals

    def _blocks(self, stream: BinaryIO) -> Iterator[bytes]:
        while True:
            try:
                block = stream.read(self.block_size)
            except OSError as exc:
                raise _open_error(self.name, exc, "read") from exc
            if not block:
                return
            self.bytes_read += len(block)
            yield block

    def _chunks(self, stream: BinaryIO) -> Iterator[Chunk]:
        if self.format is CaptureFormat.RAW:
            for block in self._blocks(stream):
                yield None, block
            return
        if self.strict:
            yield from self._strict_chunks(stream)
            return
        parser = RecordParser(resync=True)
        for block in self._blocks(stream):
            for frame in parser.feed_frames(block):
                self.records_read = parser.records_read
                yield frame.t_us, frame.payload
        for frame in parser.finish_frames():
            yield frame.t_us, frame.payload
        self.records_read = parser.records_read
        self.resyncs = parser.resyncs
        notes = []
        if parser.resyncs:
            notes.append(
                f"{parser.resyncs} loss(es) of the record framing, {parser.resync_bytes} bytes "
                f"read on as untimed X2 bytes until the next plausible records; first: "
                f"{parser.first_resync}"
            )
        if parser.truncated is not None:
            notes.append(parser.truncated + " (its bytes were decoded untimed)")
        if notes:
            self._damaged("; ".join(notes), parser.bytes_read)

    def _strict_chunks(self, stream: BinaryIO) -> Iterator[Chunk]:
        """Plain framing, stopping (raising) at the first sign of damage."""
        parser = RecordParser()
        offset = 0  # file offset of the next record
        last_t = -1
        for block in self._blocks(stream):
            for rec in parser.feed(block):
                if rec.t_us < last_t:
                    self._damaged(
                        f"record {self.records_read} at byte {offset} goes back in time "
                        f"({rec.t_us} us after {last_t} us): its framing is corrupt; "
                        f"stopped after {self.records_read} intact records",
                        offset,
                    )
                    return
                last_t = rec.t_us
                offset += RECORD_HEADER_BYTES + len(rec.payload)
                self.records_read += 1
                yield rec.t_us, rec.payload
        try:
            parser.finish()
        except CaptureTruncatedError as exc:
            self._damaged(str(exc), exc.byte_offset)

    def _damaged(self, what: str, byte_offset: int) -> None:
        self.damage = f"{self.name}: damaged capture: {what}"
        if self.strict:
            raise CaptureTruncatedError(self.damage, self.records_read, byte_offset)
        logger.warning("%s", self.damage)


def read_capture(path: str | os.PathLike[str]) -> list[Record]:
    """Every record of a ``.x2t`` file, in memory (small files, tests); raises at damage."""
    src = FileSource(path, CaptureFormat.X2T, strict=True)
    return [Record(t, data) for t, data in src if t is not None]


class CaptureWriter:
    """Write a ``.x2t`` capture atomically.

    ::

        with CaptureWriter("run.x2t") as w:
            w.write(t_us, payload)

    Bytes go to a hidden temporary file in the target's directory, which replaces the target
    (``os.replace``) on :meth:`commit`, called by a clean ``with`` exit. An exception inside
    the block discards the temporary file, unless ``commit_on_error`` (recordings of live
    data, where what was read before a Ctrl-C or an unplugged cable is still valid). ``-``
    writes to standard output, directly.

    ``write`` raises ``CaptureError`` for a time that goes backwards (readers treat that as
    damage), a negative time or a payload over 65535 bytes.
    """

    def __init__(self, path: str | os.PathLike[str], *, commit_on_error: bool = False) -> None:
        self.path = os.fspath(path)
        self.commit_on_error = commit_on_error
        self.records_written = 0
        self.bytes_written = 0
        self._file: BinaryIO | None = None
        self._tmp: str | None = None
        self._last_t = -1
        self._done = False

    @property
    def is_stdout(self) -> bool:
        return self.path == STDIO_PATH

    def open(self) -> CaptureWriter:
        if self._file is not None or self._done:
            raise CaptureError(f"capture writer for {self.path} already used")
        if self.is_stdout:
            self._file = sys.stdout.buffer
            return self
        target = Path(self.path)
        tmp = target.with_name(f".{target.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.part")
        try:
            # os.open with 0o666 keeps the user's umask (mkstemp would force 0600).
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except OSError as exc:
            raise _open_error(self.path, exc, "write") from exc
        self._tmp = os.fspath(tmp)
        self._file = os.fdopen(fd, "wb", buffering=DEFAULT_BLOCK_BYTES)
        return self

    def write(self, t_us: int, payload: bytes | bytearray | memoryview) -> None:
        if self._file is None:
            raise CaptureError(f"capture writer for {self.path} is not open")
        if t_us < self._last_t:
            raise CaptureError(
                f"record time {t_us} us before the previous record's {self._last_t} us "
                f"(capture times must not decrease)"
            )
        data = encode_record(int(t_us), bytes(payload))
        try:
            self._file.write(data)
        except OSError as exc:
            raise _open_error(self.path, exc, "write") from exc
        self._last_t = int(t_us)
        self.records_written += 1
        self.bytes_written += len(data)

    def write_record(self, record: Record) -> None:
        self.write(record.t_us, record.payload)

    def commit(self) -> None:
        """Flush, sync and move the capture into place (idempotent)."""
        if self._done or self._file is None:
            return
        f, self._file = self._file, None
        self._done = True
        try:
            f.flush()
            if self._tmp is None:
                return  # stdout: nothing to rename, and not ours to close
            os.fsync(f.fileno())
            f.close()
            os.replace(self._tmp, self.path)
            self._tmp = None
        except OSError as exc:
            self._remove_tmp()
            raise _open_error(self.path, exc, "write") from exc

    def abort(self) -> None:
        """Discard what was written (the target, if it existed, is left untouched)."""
        if self._done or self._file is None:
            return
        f, self._file = self._file, None
        self._done = True
        if self._tmp is not None:
            f.close()
        self._remove_tmp()

    def _remove_tmp(self) -> None:
        if self._tmp is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self._tmp)
            self._tmp = None

    def __enter__(self) -> CaptureWriter:
        return self.open()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None or self.commit_on_error:
            self.commit()
        else:
            self.abort()


def write_capture(
    path: str | os.PathLike[str], records: Iterable[Record | tuple[int, bytes]]
) -> int:
    """Write ``records`` as a ``.x2t`` capture (atomically); returns the record count."""
    with CaptureWriter(path) as w:
        for r in records:
            if isinstance(r, Record):
                w.write_record(r)
            else:
                w.write(r[0], r[1])
    return w.records_written
