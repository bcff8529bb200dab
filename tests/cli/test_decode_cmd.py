"""``lidar-ips decode`` end to end through ``lidar_ips.cli.main``."""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import pty
import re
import signal
import subprocess
import sys
import threading
import time
import tty
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from lidar_ips.cli import main
from lidar_ips.core.capture import encode_records
from lidar_ips.core.x2 import angle_to_raw, decode_bytes, encode_packet, ring_start_packet
from lidar_ips.ingest.file_source import write_capture

DOCS = Path(__file__).resolve().parents[2] / "docs"
STAT_LABELS = [
    "bytes in",
    "packets",
    "ring starts",
    "samples",
    "valid samples",
    "out of rated range",
    "bytes skipped",
    "checksum errors",
    "LSN errors",
    "check-bit errors",
    "truncated packets",
    "info frames",
    "wrap anomalies",
    "times rejected",
    "time gaps",
    "short revolutions",
    "split revolutions",
]


def x2_packets(n_revs: int, seed: int, freq_hz: float = 6.0, lsn: int = 40) -> list[bytes]:
    """Packets of ``n_revs`` revolutions: ring start, then ordinary packets over 360 deg."""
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
    return out


def x2t_records(
    packets: list[bytes], per_record: int = 5, t0_us: int = 2000
) -> list[tuple[int, bytes]]:
    """Records of ``per_record`` packets stamped on the nominal 3000 Hz time base."""
    records = []
    k = 0
    for i in range(0, len(packets), per_record):
        group = packets[i : i + per_record]
        records.append((t0_us + round(k * 1e6 / 3000), b"".join(group)))
        k += sum(p[3] for p in group if not p[2] & 1)
    return records


def run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = main(["decode", *argv])
    out, err = capsys.readouterr()
    return code, out, err


def totals(out: str) -> dict[str, str]:
    block = out[out.index("totals:") :].splitlines()[1:]
    return {line[2:22].strip(): line[23:] for line in block}


@pytest.fixture
def capture(tmp_path: Path) -> Path:
    path = tmp_path / "run.x2t"
    write_capture(path, x2t_records(x2_packets(4, seed=1)))
    return path


# --------------------------------------------------------------------------- files


def test_x2t_summary_lines_and_totals(capture: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run([str(capture)], capsys)
    assert code == 0
    assert err == ""
    lines = out.splitlines()
    assert lines[0].split() == [
        "rev", "t_start_s", "ct_hz", "meas_hz", "samples", "valid", "complete",
        "min_mm", "median_mm", "max_mm",
    ]  # fmt: skip
    revs = [ln.split() for ln in lines[1:5]]
    assert [r[0] for r in revs] == ["0", "1", "2", "3"]
    assert [r[6] for r in revs] == ["yes", "yes", "yes", "no"]
    assert [r[4] for r in revs] == ["501"] * 4  # 500 samples + the ring start's
    # Revolution 0 starts at the first record's stamp; each lasts 500 / 3000 s.
    assert [float(r[1]) for r in revs] == pytest.approx([0.002 + i / 6 for i in range(4)], abs=1e-6)
    assert [r[2] for r in revs] == ["6.0", "6.0", "6.0", "-"]
    assert [float(r[3]) for r in revs[:3]] == pytest.approx([6.0] * 3, abs=1e-3)
    for r in revs:
        assert 120 <= float(r[7]) <= float(r[8]) <= float(r[9]) <= 8000
    t = totals(out)
    assert list(t)[3:] == STAT_LABELS
    assert t["source"] == f"{capture} (x2t, 12 records)"
    assert t["revolutions"] == "4 (3 complete)"
    assert t["packets"] == "56"
    assert t["ring starts"] == "4"
    assert t["samples"] == "2004"
    assert t["checksum errors"] == "0"


def test_csv_rows_match_the_decoder(
    capture: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out_csv = tmp_path / "s.csv"
    code, out, _ = run([str(capture), "--csv", str(out_csv), "--json"], capsys)
    assert code == 0
    stats = json.loads(out)["stats"]
    text = out_csv.read_text()
    assert text.startswith("t_s,rev,angle_deg,distance_mm,valid\n")
    rows = list(csv.reader(io.StringIO(text)))[1:]
    assert len(rows) == stats["samples"] == 2004
    row_re = re.compile(r"^\d+\.\d{6},\d+,\d+\.\d{4},\d+\.\d{2},[01]$")
    assert all(row_re.match(",".join(r)) for r in rows)
    a = np.array(rows, dtype=np.float64)
    batch, _ = decode_bytes(b"".join(p for _, p in x2t_records(x2_packets(4, seed=1))))
    np.testing.assert_allclose(a[:, 2], batch.angle_deg, atol=5e-5)
    np.testing.assert_array_equal(a[:, 3], batch.distance_mm)
    np.testing.assert_array_equal(a[:, 4], batch.distance_mm > 0)
    assert np.all((a[:, 2] >= 0) & (a[:, 2] < 360))
    assert np.all(np.diff(a[:, 0]) >= 0)
    np.testing.assert_array_equal(np.unique(a[:, 1]), [0, 1, 2, 3])
    assert stats["valid_samples"] == int(a[:, 4].sum())


def test_csv_to_stdout_moves_the_report_to_stderr(
    capture: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, out, err = run([str(capture), "--csv", "-"], capsys)
    assert code == 0
    assert out.splitlines()[0] == "t_s,rev,angle_deg,distance_mm,valid"
    assert len(out.splitlines()) == 1 + 2004
    assert "totals:" in err
    assert "rev" in err.splitlines()[0]


@pytest.mark.parametrize(
    ("name", "data"),
    [
        ("e.bin", b""),
        ("e.x2t", b""),
        ("r.bin", np.random.default_rng(3).integers(0, 256, 4000).astype(np.uint8).tobytes()),
        ("r.x2t", np.random.default_rng(4).integers(0, 256, 4000).astype(np.uint8).tobytes()),
    ],
)
def test_input_without_x2_packets_is_an_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], name: str, data: bytes
) -> None:
    path = tmp_path / name
    path.write_bytes(data)
    code, _, err = run([str(path), "--csv", "-"], capsys)
    assert code == 2
    assert f"no X2 packets found in {path} ({len(data)} bytes skipped)" in err
    assert totals(err)["revolutions"] == "0 (0 complete)"  # the totals still say what was seen


def test_stdin_without_x2_packets_is_an_error(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr("sys.stdin", io.TextIOWrapper(io.BytesIO(b"\x00" * 100)))
    code, _, err = run(["-", "--format", "raw", "--summary-only"], capsys)
    assert code == 2
    assert "no X2 packets found in <stdin> (100 bytes skipped)" in err


def test_report_modes(capture: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _, out, _ = run([str(capture), "--summary-only"], capsys)
    assert out.startswith("totals:")
    _, out, _ = run([str(capture), "--quiet"], capsys)
    assert out == ""
    _, out, _ = run([str(capture), "--json"], capsys)
    doc = json.loads(out)
    assert doc["revolutions"] == 4
    assert doc["complete_revolutions"] == 3
    assert doc["records"] == 12
    assert doc["damage"] is None
    assert set(doc["stats"]) >= {"packets", "checksum_errors", "truncated_packets"}


def test_garbage_corruption_and_truncation_are_counted_not_fatal(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pk = x2_packets(2, seed=2)
    corrupt = bytearray(pk[3])
    corrupt[12] ^= 0x01  # a distance bit: checksum mismatch
    bad_lsn = bytearray(pk[5])
    bad_lsn[3] = 0  # LSN 0
    info = bytes.fromhex("a55a0500004081")  # the X2's power-on response header
    data = (
        info
        + b"\x13\x37" * 5
        + b"".join(pk[:3])
        + bytes(corrupt)
        + pk[4]
        + bytes(bad_lsn)
        + b"".join(pk[6:])
        + pk[1][:30]
    )
    path = tmp_path / "dirty.bin"
    path.write_bytes(data)
    code, out, err = run([str(path), "--json"], capsys)
    assert code == 0
    assert err == ""
    s = json.loads(out)["stats"]
    assert s["packets"] == len(pk) - 2
    assert s["checksum_errors"] == 1
    assert s["lsn_errors"] == 1
    assert s["truncated_packets"] == 1
    assert s["info_frames"] == 1
    assert s["bytes_skipped"] == len(info) + 10 + len(corrupt) + len(bad_lsn) + 30
    assert s["bytes_in"] == len(data)
    code, out, _ = run([str(path)], capsys)
    assert code == 0
    assert totals(out)["checksum errors"] == "1"


def test_damaged_x2t_warns_and_exits_zero(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    records = x2t_records(x2_packets(3, seed=3))
    whole = tmp_path / "whole.x2t"
    write_capture(whole, records)
    cut = tmp_path / "cut.x2t"
    cut.write_bytes(whole.read_bytes()[:-25])
    code, out, err = run([str(cut), "--json"], capsys)
    assert code == 0
    doc = json.loads(out)
    assert doc["records"] == len(records) - 1
    assert "damaged capture" in doc["damage"]
    assert err.startswith("lidar-ips decode: warning: ")
    assert f"after {len(records) - 1} intact records (its bytes were decoded untimed)" in err
    _, ref, _ = run([str(whole), "--json"], capsys)
    intact = b"".join(p for _, p in records[:-1])
    # What is left of the cut record's payload is decoded too, without its time.
    kept = len(intact) + len(records[-1][1]) - 25
    assert doc["stats"]["bytes_in"] == kept < json.loads(ref)["stats"]["bytes_in"]
    code, out, err = run([str(cut)], capsys)
    assert code == 0
    assert "damaged capture" in totals(out)["damage"]
    assert "warning" in err


def test_stdin_raw_and_forced_x2t(
    capture: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    blob = capture.read_bytes()
    monkeypatch.setattr(sys, "stdin", io.TextIOWrapper(io.BytesIO(blob)))
    _, out, _ = run(["-", "--format", "x2t", "--json"], capsys)
    timed = json.loads(out)
    assert timed["source"] == "<stdin>"
    assert timed["records"] == 12
    monkeypatch.setattr(sys, "stdin", io.TextIOWrapper(io.BytesIO(blob)))
    code, out, err = run(["-", "--json"], capsys)
    assert (code, out) == (2, "")  # stdin has no suffix: the format must be given
    assert err == (
        "lidar-ips decode: error: reading standard input ('-') needs --format x2t or --format raw\n"
    )
    monkeypatch.setattr(sys, "stdin", io.TextIOWrapper(io.BytesIO(blob)))
    _, out, _ = run(["-", "--format", "bin", "--json"], capsys)  # bin: raw's other name
    raw = json.loads(out)
    assert raw["format"] == "raw"
    # Read as raw, the record headers are garbage between packets, yet no packet is lost.
    assert raw["stats"]["packets"] == timed["stats"]["packets"]
    assert raw["stats"]["bytes_skipped"] == 12 * 10


class _InterruptingReader:
    """A binary stdin whose second read is a Ctrl-C."""

    def __init__(self, first: bytes) -> None:
        self.first: bytes | None = first

    def read(self, size: int = -1) -> bytes:
        if self.first is None:
            raise KeyboardInterrupt
        data, self.first = self.first, None
        return data


def test_interrupted_file_decode_prints_totals_and_exits_130(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    data = b"".join(x2_packets(2, seed=4))
    monkeypatch.setattr(sys, "stdin", SimpleNamespace(buffer=_InterruptingReader(data)))
    code, out, err = run(["-", "--format", "raw", "--json"], capsys)
    assert code == 130
    assert err.splitlines() == [
        f"lidar-ips decode: interrupted: after {len(data)} bytes of <stdin> (2 revolutions, "
        "in the totals above)"
    ]
    doc = json.loads(out)
    assert doc["interrupted"] is True
    assert doc["stats"]["bytes_in"] == len(data)
    assert doc["revolutions"] == 2


def test_docs_example_decodes_to_the_documented_csv(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    doc = (DOCS / "capture-format.md").read_text()

    def block(name: str) -> str:
        m = re.search(
            rf"<!-- {name}: begin -->\s*```\n(.*?)```\s*<!-- {name}: end -->", doc, re.DOTALL
        )
        assert m is not None, name
        return m.group(1)

    hexdump = block("capture-example-hex")
    blob = bytes.fromhex("".join(line[6:] for line in hexdump.splitlines()))
    path = tmp_path / "example.x2t"
    path.write_bytes(blob)
    code, out, err = run([str(path), "--csv", "-"], capsys)
    assert code == 0
    assert out == block("capture-example-csv")
    assert totals(err)["checksum errors"] == "0"


# --------------------------------------------------------------------------- usage errors


@pytest.mark.parametrize(
    "argv",
    [
        [],
        ["a.bin", "--serial", "/dev/ttyUSB0"],
        ["a.bin", "--seconds", "3"],
        ["a.bin", "--record", "x.x2t"],
        ["a.bin", "--baud", "9600"],
        ["a.bin", "--max-bytes", "10"],
        ["--serial", "/dev/ttyUSB0", "--format", "raw"],
        ["--serial", "/dev/ttyUSB0", "--seconds", "-1"],
        ["--serial", "/dev/ttyUSB0", "--record", "-"],
        ["a.bin", "--format", "csv"],
        ["a.bin", "--json", "--quiet"],
    ],
)
def test_bad_usage_exits_2(
    argv: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    dump = tmp_path / "a.bin"
    dump.write_bytes(b"".join(x2_packets(1, seed=2)))
    argv = [str(dump) if a == "a.bin" else a for a in argv]
    assert main(["decode", *argv]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("lidar-ips decode: error: "), err


def test_missing_file_is_an_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run([str(tmp_path / "none.x2t")], capsys)
    assert code == 2
    assert out == ""
    assert err.startswith("lidar-ips decode: error: argument FILE: ")
    assert "none.x2t: no such file" in err


def test_csv_into_missing_directory_is_an_error(
    capture: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, out, err = run([str(capture), "--csv", str(tmp_path / "no" / "s.csv")], capsys)
    assert (code, out) == (2, "")  # checked before decoding: no report either
    assert (
        err == f"lidar-ips decode: error: --csv {tmp_path / 'no' / 's.csv'}: folder "
        f"{tmp_path / 'no'} does not exist\n"
    )


def test_missing_serial_port_is_an_error(capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = run(["--serial", "/dev/ttyNOPE-lidar-ips", "--seconds", "1"], capsys)
    assert code == 2
    assert "cannot open serial port /dev/ttyNOPE-lidar-ips" in err


# --------------------------------------------------------------------------- live serial


@dataclass
class StreamingX2:
    """A pty whose master side streams X2 revolutions from a thread, until unplugged."""

    port: str
    master: int
    slave: int
    stop: threading.Event
    thread: threading.Thread
    unplugged: bool = False

    def unplug(self) -> None:
        # Stop the writer first: closing an fd another thread still writes to could hit a
        # reused descriptor.
        self.stop.set()
        self.thread.join(5)
        if not self.unplugged:
            self.unplugged = True
            os.close(self.master)


@pytest.fixture
def streaming_x2() -> Iterator[StreamingX2]:
    master, slave = pty.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    stream = b"".join(x2_packets(6, seed=5))
    stop = threading.Event()

    def play() -> None:
        pos = 0
        while not stop.is_set():
            try:
                n = os.write(master, stream[pos : pos + 600])
            except BlockingIOError:
                n = 0
            except OSError:
                return
            pos = (pos + n) % len(stream)
            time.sleep(0.005)

    thread = threading.Thread(target=play, daemon=True)
    thread.start()
    x2 = StreamingX2(os.ttyname(slave), master, slave, stop, thread)
    yield x2
    x2.unplug()
    os.close(slave)


def test_serial_live_decode_with_seconds_and_record(
    streaming_x2: StreamingX2, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    port = streaming_x2.port
    record = tmp_path / "live.x2t"
    argv = ["--serial", port, "--seconds", "0.6", "--record", str(record)]
    code, out, err = run(argv, capsys)
    assert code == 0, err
    assert out.splitlines()[0].split()[0] == "rev"
    t = totals(out)
    assert t["source"].startswith(f"{port} (serial, ")
    assert t["recorded to"] == str(record)
    assert int(t["packets"]) > 0
    assert int(t["ring starts"]) > 0
    assert t["checksum errors"] == "0"
    # The recording decodes to exactly what was decoded live.
    code, out, _ = run([str(record), "--json"], capsys)
    assert code == 0
    recorded: dict[str, Any] = json.loads(out)
    live = {name: int(t[label]) for name, label in zip(recorded["stats"], STAT_LABELS, strict=True)}
    assert recorded["stats"] == live
    assert recorded["damage"] is None


def test_serial_max_bytes_and_csv(
    streaming_x2: StreamingX2, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out_csv = tmp_path / "live.csv"
    argv = ["--serial", streaming_x2.port, "--max-bytes", "4000", "--csv", str(out_csv), "--json"]
    code, out, _ = run(argv, capsys)
    assert code == 0
    doc = json.loads(out)
    assert doc["format"] == "serial"
    assert doc["stats"]["bytes_in"] == 4000
    with contextlib.closing(out_csv.open()) as f:
        assert sum(1 for _ in f) == 1 + doc["stats"]["samples"]


def test_serial_unplugged_prints_totals_then_fails(
    streaming_x2: StreamingX2, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    record = tmp_path / "cut.x2t"
    unplug = threading.Timer(0.3, streaming_x2.unplug)
    unplug.start()
    code, out, err = run(["--serial", streaming_x2.port, "--json", "--record", str(record)], capsys)
    unplug.join()
    assert code == 2
    assert "failed while reading" in err
    live = json.loads(out)
    assert live["stats"]["bytes_in"] > 0
    code, out, _ = run([str(record), "--json"], capsys)  # the recording was kept
    assert code == 0
    assert json.loads(out)["stats"] == live["stats"]


# --------------------------------------------------------------------------- output safety

AS_IN_A_TERMINAL = (
    "import signal, sys\n"
    # A shell's background jobs start with SIGINT ignored; a terminal's command does not.
    "signal.signal(signal.SIGINT, signal.default_int_handler)\n"
    "from lidar_ips.cli import main\n"
    "sys.exit(main(sys.argv[1:]))\n"
)


def test_csv_naming_the_capture_is_refused(
    capture: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    before = capture.read_bytes()
    link = tmp_path / "link.csv"
    link.symlink_to(capture)
    for target in (capture, link):
        code, out, err = run([str(capture), "--csv", str(target)], capsys)
        assert (code, out) == (2, "")
        assert err == (
            f"lidar-ips decode: error: --csv {target} is the same file as FILE {capture}: "
            "refusing to overwrite an input\n"
        )
    assert capture.read_bytes() == before


def test_interrupted_file_decode_leaves_the_csv(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    data = b"".join(x2_packets(2, seed=4))
    out_csv = tmp_path / "s.csv"
    out_csv.write_text("previous\n")
    monkeypatch.setattr(sys, "stdin", SimpleNamespace(buffer=_InterruptingReader(data)))
    code, _, err = run(["-", "--format", "raw", "--csv", str(out_csv), "--quiet"], capsys)
    assert code == 130
    assert err.endswith(f"; {out_csv} left as it was\n")
    assert out_csv.read_text() == "previous\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.csv"]


def test_seconds_zero_is_refused_for_the_port_too(capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = run(["--serial", "/dev/ttyUSB0", "--seconds", "0"], capsys)
    assert code == 2
    assert err.startswith("lidar-ips decode: error: argument --seconds: must be > 0 (s), got 0")


def test_serial_with_no_byte_exits_1_and_records_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    master, slave = pty.openpty()
    tty.setraw(slave)
    record = tmp_path / "silent.x2t"
    try:
        argv = ["--serial", os.ttyname(slave), "--seconds", "0.3", "--record", str(record)]
        code, out, err = run(argv, capsys)
    finally:
        os.close(slave)
        os.close(master)
    assert (code, out) == (1, "")
    assert err == (
        f"lidar-ips decode: no byte arrived from {argv[1]} in "
        "0.3 s: is the X2 powered and its Tx wired to the adapter's Rx?; nothing written\n"
    )
    assert list(tmp_path.iterdir()) == []  # no 0-byte file pretending to be a capture


def test_ctrl_c_on_a_live_port_exits_130_and_keeps_the_recording(
    streaming_x2: StreamingX2, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    record = tmp_path / "live.x2t"
    argv = ["decode", "--serial", streaming_x2.port, "--record", str(record), "--json"]
    proc = subprocess.Popen([sys.executable, "-c", AS_IN_A_TERMINAL, *argv],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip
    try:
        for _ in range(600):  # at work once the recording has bytes
            parts = [p for p in tmp_path.iterdir() if p.name.startswith(".live.x2t.")]
            if parts and parts[0].stat().st_size > 2000:
                break
            time.sleep(0.05)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 130, err
    live = json.loads(out)
    assert live["interrupted"] is True and live["stats"]["bytes_in"] > 2000
    assert re.fullmatch(
        rf"lidar-ips decode: interrupted: after {live['stats']['bytes_in']} bytes from "
        rf"{re.escape(streaming_x2.port)} \(\d+ revolutions, in the totals above\); kept in "
        rf"{re.escape(str(record))}\n",
        err.decode(),
    ), err
    code, out2, _ = run([str(record), "--json"], capsys)  # what was read is the capture
    assert code == 0
    assert json.loads(out2)["stats"]["bytes_in"] == live["stats"]["bytes_in"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["live.x2t"]


@pytest.mark.parametrize("bit", [40, 63, 25])
def test_one_flipped_time_bit_keeps_the_duration_and_every_packet(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], bit: int
) -> None:
    records = x2t_records(x2_packets(4, seed=8))
    clean = tmp_path / "clean.x2t"
    write_capture(clean, records)
    t, p = records[5]
    records[5] = (t ^ (1 << bit), p)
    flipped = tmp_path / "flipped.x2t"
    flipped.write_bytes(encode_records(records))
    _, ref, _ = run([str(clean), "--json"], capsys)
    code, out, err = run([str(flipped), "--json"], capsys)
    assert code == 0
    doc, want = json.loads(out), json.loads(ref)
    assert doc["duration_s"] == pytest.approx(want["duration_s"], abs=0.02)  # not 1,099,517 s
    assert doc["stats"]["packets"] == want["stats"]["packets"]
    assert doc["stats"]["times_rejected"] == 1
    assert "record 5 at" in err and "rejected as implausible" in err
