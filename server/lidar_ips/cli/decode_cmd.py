"""``lidar-ips decode``: X2 bytes from a capture or a serial port, as revolutions and counters.

::

    lidar-ips decode run.x2t                      one line per revolution, then the totals
    lidar-ips decode dump.bin --csv samples.csv   raw dump, every sample to CSV
    cat dump.bin | lidar-ips decode - --format raw --summary-only
    lidar-ips decode --serial /dev/ttyUSB0 --seconds 10 --record run.x2t

Garbage, bad checksums, bad LSN or check bits and truncated packets are counted in the
totals (``DecodeStats``), not fatal; but input without one valid X2 packet is an error
(``NoPacketsError``: "no X2 packets found in FILE (N bytes skipped)", after the totals). A
``.x2t`` file with damaged records or implausible record times is read past the damage
(docs/capture-format.md); a warning on stderr says what was damaged and the exit code stays
0. Exit statuses as in ``docs/cli.md``: 2 for a file or port that cannot be opened, for a
source that fails part-way (serial device unplugged: the totals first) and for input with
no X2 packet; 130 when interrupted (totals, then a one-line summary), a file decode and a
live ``--serial`` run alike; 1 when no byte arrived from the port.

Outputs (``--csv``, ``--record``) go through :mod:`lidar_ips.outputs`: replaced only when a
file decode completes. A live run is the exception: bytes from a port cannot be read again,
so its outputs are committed whatever ended it (Ctrl-C, unplugged) and the summary names
them; a run in which no byte arrived writes nothing.

CSV (``--csv PATH``, ``-`` for stdout, which moves the report to stderr): header
``t_s,rev,angle_deg,distance_mm,valid``, one row per sample in stream order. ``t_s``
node-clock seconds (6 decimals), ``rev`` revolution index, ``angle_deg`` corrected X2 angle
(clockwise, [0, 360), 4 decimals), ``distance_mm`` (2 decimals, 0 = no return), ``valid``
1 when ``distance_mm > 0``. See ``docs/capture-format.md``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from itertools import repeat
from typing import Any, BinaryIO, TextIO

import numpy as np

from lidar_ips.cli.args import (
    EXIT_OK,
    Interrupted,
    NothingUsable,
    add_format_option,
    add_parser,
    capture_format,
    existing_file,
    output_path,
    positive_int,
    seconds,
)
from lidar_ips.core.capture import encode_record
from lidar_ips.core.x2 import (
    BAUD_RATE,
    DecodeStats,
    Revolution,
    RevolutionAssembler,
    StreamDecoder,
    require_packets,
)
from lidar_ips.errors import LidarIpsError, SourceError, UsageError
from lidar_ips.ingest.file_source import CaptureFormat, Chunk, FileSource
from lidar_ips.ingest.serial_source import SerialSource
from lidar_ips.outputs import STDIO_PATH, OutputSet, check_outputs

CSV_HEADER = "t_s,rev,angle_deg,distance_mm,valid\n"
_CSV_ROW = "%.6f,%d,%.4f,%.2f,%d\n"

_STAT_LABELS = {
    "bytes_in": "bytes in",
    "packets": "packets",
    "ring_starts": "ring starts",
    "samples": "samples",
    "valid_samples": "valid samples",
    "out_of_range_samples": "out of rated range",
    "bytes_skipped": "bytes skipped",
    "checksum_errors": "checksum errors",
    "lsn_errors": "LSN errors",
    "checkbit_errors": "check-bit errors",
    "truncated_packets": "truncated packets",
    "info_frames": "info frames",
    "wrap_anomalies": "wrap anomalies",
    "times_rejected": "times rejected",
    "time_gaps": "time gaps",
    "short_revolutions": "short revolutions",
    "split_revolutions": "split revolutions",
}

_REV_HEADER = (
    f"{'rev':>6} {'t_start_s':>12} {'ct_hz':>6} {'meas_hz':>8} {'samples':>7} {'valid':>6} "
    f"{'complete':>8} {'min_mm':>9} {'median_mm':>9} {'max_mm':>9}"
)


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = add_parser(
        subparsers,
        "decode",
        help="decode X2 bytes from a capture file or a serial port",
        description=(
            "Decode YDLIDAR X2 bytes: a timed capture (.x2t), a raw dump (any other name, "
            "or '-' for stdin with --format) or a live X2 on a serial port. Prints one line "
            "per revolution and the decoder's counters; bad packets are counted, never fatal."
        ),
        epilog=(
            "revolution columns: index, start time (s, node clock), frequency the X2 reports "
            "(Hz, CT bits, '-' if none) and the one measured between ring starts (Hz), "
            "samples, valid samples, complete flag, min/median/max of the valid distances "
            "(mm).\nCSV columns: t_s (s, node clock), rev, angle_deg (deg, clockwise), "
            "distance_mm (mm, 0 = no return), valid (0/1); see docs/capture-format.md.\n"
            "Outputs (--csv, --record) replace their files only when the run completes; a "
            "live --serial run keeps what was read, even when stopped with Ctrl-C (exit 130) "
            "or unplugged (exit 2). No byte from the port: exit 1, nothing written."
        ),
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument(
        "file",
        nargs="?",
        metavar="FILE",
        type=existing_file(stdin=True),
        help=".x2t capture, raw dump, or - (standard input, needs --format)",
    )
    src.add_argument(
        "--serial",
        metavar="PORT",
        help="read a live X2 on this serial port (default: none, read FILE)",
    )
    add_format_option(p)
    p.add_argument(
        "--baud", type=positive_int("baud"), default=BAUD_RATE, help="serial baud rate, bit/s"
    )
    p.add_argument(
        "--seconds",
        type=seconds,
        metavar="S",
        help="stop reading the port after S s (> 0; default: until Ctrl-C)",
    )
    p.add_argument(
        "--max-bytes",
        type=positive_int("bytes"),
        metavar="N",
        help="stop reading the port after N bytes (default: no limit)",
    )
    p.add_argument(
        "--record",
        metavar="PATH",
        type=output_path,
        help="also save the bytes read from the port as a .x2t capture (--serial only; "
        "default: not saved)",
    )
    p.add_argument(
        "--csv",
        metavar="PATH",
        type=output_path,
        help="write every sample as CSV ('-': standard output, the report moves to stderr; "
        "default: no CSV)",
    )
    out = p.add_mutually_exclusive_group()
    out.add_argument(
        "--summary-only", action="store_true", help="only the totals, no revolution lines"
    )
    out.add_argument("--json", action="store_true", help="only the totals, as one JSON object")
    out.add_argument("-q", "--quiet", action="store_true", help="no report (warnings still)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    live = args.serial is not None
    if not live:
        for flag, value in (
            ("--seconds", args.seconds),
            ("--max-bytes", args.max_bytes),
            ("--record", args.record),
        ):
            if value is not None:
                raise UsageError(f"{flag} applies to --serial only")
        if args.baud != BAUD_RATE:
            raise UsageError("--baud applies to --serial only")
    elif args.format is not None:
        raise UsageError("--format applies to files only (a port is always raw bytes)")
    if args.record == STDIO_PATH:
        raise UsageError("--record needs a file path (stdout carries the report)")
    outputs = [("--csv", args.csv), ("--record", args.record)]
    check_outputs(outputs, [("--serial", args.serial)] if live else [("FILE", args.file)])

    report = sys.stderr if args.csv == STDIO_PATH else sys.stdout
    mode = next(
        (
            m
            for m, on in (
                ("quiet", args.quiet),
                ("json", args.json),
                ("summary", args.summary_only),
            )
            if on
        ),
        "full",
    )
    if live:
        return _run_serial(args, report, mode)
    return _run_file(args, report, mode)


def _run_file(args: argparse.Namespace, report: TextIO, mode: str) -> int:
    src = FileSource(args.file, capture_format(args.file, args.format))
    with OutputSet() as outs:
        csv_out = None if args.csv is None else outs.text("--csv", args.csv, encoding="ascii")
        out = _Output(report, mode, csv_out, live=False)
        end = decode_chunks(src, out)
        if end.failure is not None and src.bytes_read == 0:
            raise end.failure  # nothing was read (cannot open): no totals to show
        out.totals(
            source=src.name,
            fmt=src.format.value,
            records=src.records_read if src.format is CaptureFormat.X2T else None,
            damage=src.damage,
            interrupted=end.interrupted,
        )
        if end.failure is not None:
            raise end.failure
        if end.interrupted:
            kept = "" if args.csv in (None, STDIO_PATH) else f"; {args.csv} left as it was"
            raise Interrupted(
                f"after {src.bytes_read} bytes of {src.name} ({out.revolutions} revolutions, "
                f"in the totals above){kept}"
            )
        for note in (src.damage, out.time_note):
            if note is not None:
                print(f"lidar-ips decode: warning: {note}", file=sys.stderr)
        require_packets(out.stats, src.name)  # before the commit: garbage writes nothing
        outs.commit()
    return EXIT_OK


def _recorded(src: SerialSource, record: BinaryIO | None, counter: list[int]) -> Iterator[Chunk]:
    """The port's chunks, each also appended to ``record`` as a ``.x2t`` record first (what
    was read is on its way to disk before it is decoded). ``counter[0]``: bytes recorded."""
    for t_us, data in src:
        if record is not None:
            record.write(encode_record(t_us, data))
            counter[0] += len(data)
        yield t_us, data


def _run_serial(args: argparse.Namespace, report: TextIO, mode: str) -> int:
    port = args.serial
    with (
        SerialSource(port, args.baud, seconds=args.seconds, max_bytes=args.max_bytes) as src,
        OutputSet() as outs,
    ):
        csv_out = None if args.csv is None else outs.text("--csv", args.csv, encoding="ascii")
        record = None if args.record is None else outs.binary("--record", args.record)
        out = _Output(report, mode, csv_out, live=True)
        end = decode_chunks(_recorded(src, record, [0]), out)
        if src.bytes_read == 0:
            outs.abort()  # an empty "capture" would pretend to be one
            kept = "; nothing written" if args.record or args.csv not in (None, STDIO_PATH) else ""
            if end.failure is not None:
                raise end.failure
            waited = "" if args.seconds is None else f" in {args.seconds:g} s"
            if end.interrupted:
                raise Interrupted(f"no byte had arrived from {port}{kept}")
            raise NothingUsable(
                f"no byte arrived from {port}{waited}: is the X2 powered and its Tx wired "
                f"to the adapter's Rx?{kept}"
            )
        out.totals(
            source=port,
            fmt="serial",
            records=src.chunks_read,
            damage=None,
            interrupted=end.interrupted,
            recorded=args.record,
        )
        # Live data cannot be read again: what was read is kept, whatever ended the run.
        outs.commit()
    kept = ", ".join(p for p in outs.committed)
    kept_msg = f"; kept in {kept}" if kept else ""
    if end.failure is not None:
        raise SourceError(f"{end.failure}; the {src.bytes_read} bytes read{kept_msg}") from (
            end.failure
        )
    if end.interrupted:
        raise Interrupted(
            f"after {src.bytes_read} bytes from {port} ({out.revolutions} revolutions, in the "
            f"totals above){kept_msg}"
        )
    require_packets(out.stats, port)
    return EXIT_OK


@dataclass(frozen=True)
class DecodeEnd:
    """How :func:`decode_chunks` ended: normally, by Ctrl-C, or by a source failure."""

    interrupted: bool = False
    failure: LidarIpsError | None = None


def decode_chunks(chunks: Iterable[Chunk], out: _Output) -> DecodeEnd:
    """Feed every chunk through the decoder and assembler into ``out``.

    Ctrl-C or a failing source (``LidarIpsError``) ends the input early, but the decoder is
    still flushed, so the revolutions and totals cover everything that was read.
    """
    dec = StreamDecoder()
    asm = RevolutionAssembler(stats=dec.stats)
    end = DecodeEnd()
    try:
        for t_us, data in chunks:
            for rev in asm.push(dec.feed(data, t_us)):
                out.revolution(rev)
    except KeyboardInterrupt:
        end = DecodeEnd(interrupted=True)
    except LidarIpsError as exc:
        end = DecodeEnd(failure=exc)
    for rev in asm.push(dec.finish()):
        out.revolution(rev)
    for rev in asm.finish():
        out.revolution(rev)
    out.stats = dec.stats
    out.time_note = dec.clock.describe()
    return end


# --------------------------------------------------------------------------- output


def csv_rows(rev: Revolution) -> str:
    """CSV rows of one revolution (see the module docstring), formatted in one C-level pass."""
    angle = np.round(rev.angle_deg, 4)
    angle[angle >= 360.0] -= 360.0  # 359.99996 would print as 360.0000
    cols = zip(
        rev.t_s.tolist(),
        repeat(rev.index),
        angle.tolist(),
        rev.distance_mm.tolist(),
        rev.valid.astype(np.int64).tolist(),
        strict=False,
    )
    return "".join(map(_CSV_ROW.__mod__, cols))


def format_revolution(rev: Revolution) -> str:
    """One summary line, columns as in the header (``-`` where a value is unknown)."""
    d = rev.distance_mm[rev.distance_mm > 0]
    ct = "-" if math.isnan(rev.reported_freq_hz) else f"{rev.reported_freq_hz:.1f}"
    meas = "-" if math.isnan(rev.measured_freq_hz) else f"{rev.measured_freq_hz:.3f}"
    if d.size:
        dist = f"{d.min():9.2f} {np.median(d):9.2f} {d.max():9.2f}"
    else:
        dist = f"{'-':>9} {'-':>9} {'-':>9}"
    return (
        f"{rev.index:6d} {rev.t_start_s:12.6f} {ct:>6} {meas:>8} {rev.t_s.size:7d} "
        f"{d.size:6d} {'yes' if rev.complete else 'no':>8} {dist}"
    )


@dataclass
class _Output:
    report: TextIO
    mode: str  # full | summary | json | quiet
    csv: TextIO | None
    live: bool
    stats: DecodeStats = field(default_factory=DecodeStats)
    revolutions: int = 0
    complete: int = 0
    t_first: float = math.nan
    t_last: float = math.nan
    time_note: str | None = None
    _header_done: bool = False
    _csv_started: bool = False

    def revolution(self, rev: Revolution) -> None:
        self.revolutions += 1
        self.complete += int(rev.complete)
        if rev.t_s.size:
            if math.isnan(self.t_first):
                self.t_first = float(rev.t_s[0])
            self.t_last = float(rev.t_s[-1])
        if self.csv is not None:
            if not self._csv_started:
                self.csv.write(CSV_HEADER)
                self._csv_started = True
            self.csv.write(csv_rows(rev))
        if self.mode == "full":
            if not self._header_done:
                print(_REV_HEADER, file=self.report)
                self._header_done = True
            print(format_revolution(rev), file=self.report, flush=self.live)

    def totals(
        self,
        *,
        source: str,
        fmt: str,
        records: int | None,
        damage: str | None,
        interrupted: bool,
        recorded: str | None = None,
    ) -> None:
        if self.csv is not None:
            if not self._csv_started:
                self.csv.write(CSV_HEADER)  # a header even when there are no samples
                self._csv_started = True
            self.csv.flush()
        duration = self.t_last - self.t_first if self.revolutions else 0.0
        if self.mode == "quiet":
            return
        if self.mode == "json":
            doc: dict[str, Any] = {
                "source": source,
                "format": fmt,
                "records": records,
                "revolutions": self.revolutions,
                "complete_revolutions": self.complete,
                "duration_s": round(duration, 6) if math.isfinite(duration) else None,
                "stats": self.stats.as_dict(),
                "damage": damage,
                "interrupted": interrupted,
            }
            if recorded is not None:
                doc["recorded"] = recorded
            print(json.dumps(doc), file=self.report, flush=True)
            return
        lines = ["totals:"]
        src = f"{source} ({fmt}"
        if records is not None:
            src += f", {records} {'chunks' if fmt == 'serial' else 'records'}"
        lines.append(_kv("source", src + ")"))
        lines.append(_kv("revolutions", f"{self.revolutions} ({self.complete} complete)"))
        lines.append(_kv("duration", f"{duration:.6f} s"))
        for name, value in self.stats.as_dict().items():
            lines.append(_kv(_STAT_LABELS.get(name, name.replace("_", " ")), str(value)))
        if recorded is not None:
            lines.append(_kv("recorded to", recorded))
        if damage is not None:
            lines.append(_kv("damage", damage))
        if interrupted:
            lines.append(_kv("interrupted", "yes (Ctrl-C)"))
        print("\n".join(lines), file=self.report, flush=True)


def _kv(key: str, value: str) -> str:
    return f"  {key:<20} {value}"
