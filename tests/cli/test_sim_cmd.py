"""``lidar-ips sim`` through the real CLI entry point."""

from __future__ import annotations

import csv
import io
import json
import os
import pty
import re
import select
import signal
import subprocess
import sys
import threading
import time
import tty
from pathlib import Path

import numpy as np
import pytest

from lidar_ips.cli import main
from lidar_ips.cli.sim_cmd import site_document, stream_paced
from lidar_ips.core.capture import decode_records
from lidar_ips.core.site import CalibrationPoint, InitialPose, NodeConfig, ReferencePoint, Site
from lidar_ips.core.x2 import StreamDecoder, decode_bytes
from lidar_ips.sim.scenes import paper_room
from lidar_ips.sim.trajectories import parse_path


def _decode_x2t(data: bytes) -> tuple[int, int]:
    """(ordinary samples, ring starts) decoded from a .x2t file's bytes."""
    dec = StreamDecoder()
    for r in decode_records(data):
        dec.feed(r.payload, r.t_us)
    dec.finish()
    return dec.stats.samples - dec.stats.ring_starts, dec.stats.ring_starts


def test_writes_a_timed_capture(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "m.x2t"
    rc = main(
        [
            "sim",
            "--scene",
            "paper-room",
            "--node",
            "cart-1",
            "--path",
            "static:M",
            "--seconds",
            "2",
            "-o",
            str(out),
        ]
    )
    assert rc == 0
    samples, rings = _decode_x2t(out.read_bytes())
    assert samples == 6000
    assert rings == pytest.approx(12, abs=1)
    assert "wrote" in capsys.readouterr().err


def test_line_walk_with_truth_and_site_outputs(tmp_path: Path) -> None:
    out, truth, site_json = tmp_path / "w.x2t", tmp_path / "t.csv", tmp_path / "site.json"
    rc = main(
        [
            "sim",
            "--path",
            "line:N,L",
            "--speed",
            "1000",
            "--seconds",
            "1.5",
            "--seed",
            "4",
            "-o",
            str(out),
            "--truth",
            str(truth),
            "--site-out",
            str(site_json),
        ]
    )
    assert rc == 0
    rows = list(csv.DictReader(truth.open()))
    assert len(rows) == 150
    assert list(rows[0]) == ["t_s", "x_mm", "y_mm", "heading_deg"]
    scene = paper_room(seed=4)
    expected = parse_path("line:N,L", scene.true_site(), speed_mm_s=1000.0).pose_at(1.0)
    got = rows[100]
    assert float(got["t_s"]) == pytest.approx(1.0)
    assert (float(got["x_mm"]), float(got["y_mm"])) == pytest.approx(expected[:2], abs=1e-3)
    doc = json.loads(site_json.read_text())
    assert doc == site_document(scene.site)
    assert doc["reference_points"][0]["id"] == "A"
    assert doc["nodes"] == [{"id": "cart-1", "heading_deg": 90, "initial": {"x": 2600, "y": 3000}}]
    assert {"id": "M", "x": 2603, "y": 3058} in doc["calibration_points"]
    assert doc["outline"] == [[0, 0], [5970, 0], [5970, 7647], [0, 7647]]


def test_raw_output_to_stdout(capsysbinary: pytest.CaptureFixture[bytes]) -> None:
    rc = main(
        [
            "sim",
            "--path",
            "static:M",
            "--seconds",
            "1",
            "--raw",
            "--garbage",
            "0.1",
            "--power-on",
            "-o",
            "-",
        ]
    )
    assert rc == 0
    data = capsysbinary.readouterr().out
    assert data.startswith(bytes.fromhex("a55a1400000004"))
    batch, stats = decode_bytes(data)
    assert batch.n_samples - stats.ring_starts == 3000
    assert stats.bytes_skipped > 34 and stats.info_frames == 2


def test_variant_seed_and_noise_change_the_stream(tmp_path: Path) -> None:
    def run(*extra: str) -> bytes:
        out = tmp_path / "x.x2t"
        assert main(["sim", "--seconds", "0.5", "-o", str(out), *extra]) == 0
        return out.read_bytes()

    base = run()
    assert run() == base
    assert run("--seed", "1") != base
    assert run("--run-seed", "1") != base
    assert run("--variant", "flush") != base
    assert run("--scene", "paper-room:poles") != base
    assert run("--noise", "ideal") != base
    assert run("--no-ct-freq") != base


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--path", "line:N"], "at least two points"),
        (["--scene", "kitchen"], "unknown scene 'kitchen'"),
        (["--node", "cart-9"], "no node 'cart-9'"),
        (["--variant", "round"], "unknown paper-room variant"),
        (["--seconds", "0"], "argument --seconds: must be > 0 (s), got 0"),
        (["--seconds", "-2"], "argument --seconds: must be > 0 (s), got -2"),
        (["--seconds", "nan"], "argument --seconds: expected a finite number (s)"),
        (["--garbage", "3"], "argument --garbage: must be <= 1 (probability), got 3"),
        (["--truth-rate", "0", "--truth", "TRUTH"], "argument --truth-rate: must be > 0 (Hz)"),
        (["--seed", "-1"], "argument --seed: must be >= 0 (seed), got -1"),
        (["--seed", "1.5"], "argument --seed: expected a whole number (seed), got '1.5'"),
        (["--run-seed", "-3"], "argument --run-seed: must be >= 0 (seed), got -3"),
        (["--speed", "0"], "argument --speed: must be > 0 (mm/s), got 0"),
        (["--motor-hz", "40"], "argument --motor-hz: must be <= 12 (Hz), got 40"),
    ],
)
def test_bad_arguments_exit_2_with_a_message(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str], message: str
) -> None:
    argv = [a.replace("TRUTH", str(tmp_path / "t.csv")) for a in argv]
    rc = main(["sim", "-o", str(tmp_path / "x.x2t"), *argv])
    assert rc == 2
    err = capsys.readouterr().err
    assert message in err
    assert len(err.splitlines()) == 1 and err.startswith("lidar-ips sim: error: ")
    assert list(tmp_path.iterdir()) == []  # nothing written, no temporary file left


def test_needs_exactly_one_output(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "--seconds", "1"]) == 2
    assert "exactly one of" in capsys.readouterr().err


def test_output_in_a_missing_folder_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    target = tmp_path / "no" / "dir.x2t"
    assert main(["sim", "--seconds", "0.2", "-o", str(target)]) == 2
    assert capsys.readouterr().err == (
        f"lidar-ips sim: error: -o/--output {target}: folder {target.parent} does not exist\n"
    )


def test_serial_streams_the_bytes_through_a_pty() -> None:
    master, slave = pty.openpty()
    tty.setraw(slave)
    name = os.ttyname(slave)
    received = bytearray()
    writer_done = threading.Event()

    def reader() -> None:
        """Read the master side until the writer is done and the pty has drained."""
        while True:
            ready, _, _ = select.select([master], [], [], 0.2)
            if not ready:
                if writer_done.is_set():
                    return
                continue
            try:
                chunk = os.read(master, 65536)
            except OSError:  # EIO: the slave side hung up
                return
            received.extend(chunk)

    thread = threading.Thread(target=reader, daemon=True)
    thread.start()
    try:
        rc = main(["sim", "--path", "static:M", "--seconds", "1", "--serial", name])
        writer_done.set()
        thread.join(timeout=5)
    finally:
        writer_done.set()
        os.close(slave)
        thread.join(timeout=5)
        os.close(master)
    assert rc == 0
    batch, stats = decode_bytes(bytes(received))
    assert stats.samples - stats.ring_starts == 3000
    assert stats.checksum_errors == stats.bytes_skipped == 0
    assert np.count_nonzero(batch.distance_mm) > 2900


def test_serial_port_that_cannot_open_is_a_source_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["sim", "--seconds", "1", "--serial", str(tmp_path / "ttyNONE")]) == 2
    assert "cannot open serial port" in capsys.readouterr().err


class _Port:
    def __init__(self, clock: list[float]) -> None:
        self.clock = clock
        self.writes: list[tuple[float, bytes]] = []

    def write(self, data: bytes, /) -> int:
        self.writes.append((self.clock[0], data))
        return len(data)

    def flush(self) -> None:
        pass


def test_stream_paced_writes_each_record_at_its_timestamp() -> None:
    now = [100.0]

    def sleep(s: float) -> None:
        now[0] += s

    port = _Port(now)
    records = [(0, b"a"), (30_000, b"bb"), (20_000, b"c"), (1_000_000, b"dddd")]
    n, size = stream_paced(port, records, clock=lambda: now[0], sleep=sleep)
    assert (n, size) == (4, 8)
    times = [t - 100.0 for t, _ in port.writes]
    assert times == pytest.approx([0.0, 0.03, 0.03, 1.0])  # a late record goes at once


def test_site_document_of_poles_and_missing_optionals() -> None:
    site = Site(
        name="s",
        reference_points=(
            ReferencePoint("P", 1.5, 2.0, "pole", radius_mm=60.0),
            # a site document needs 3 references, not all on one line
            ReferencePoint("Q", 3000.0, 2.0, "pole", radius_mm=60.0),
            ReferencePoint("R", 0.0, 3000.0, "pole", radius_mm=60.0),
        ),
        nodes=(NodeConfig("n"), NodeConfig("m", 10.0, InitialPose(1.0, 2.0))),
        calibration_points=(CalibrationPoint("X", 0.0, 0.25),),
    )
    doc = site_document(site)
    assert "outline" not in doc
    assert doc["reference_points"][0] == {
        "id": "P",
        "x": 1.5,
        "y": 2,
        "kind": "pole",
        "radius_mm": 60,
    }
    assert doc["nodes"][0] == {"id": "n"}
    assert doc["calibration_points"] == [{"id": "X", "x": 0, "y": 0.25}]


# --------------------------------------------------------------------------- output safety

AS_IN_A_TERMINAL = (
    "import signal, sys\n"
    # A shell's background jobs start with SIGINT ignored; a terminal's command does not.
    "signal.signal(signal.SIGINT, signal.default_int_handler)\n"
    "from lidar_ips.cli import main\n"
    "sys.exit(main(sys.argv[1:]))\n"
)


class FakeTerminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_seconds_omitted_is_ten_seconds_to_a_file(tmp_path: Path) -> None:
    out = tmp_path / "m.x2t"
    assert main(["sim", "--path", "static:M", "-o", str(out)]) == 0
    samples, _ = _decode_x2t(out.read_bytes())
    assert samples == 30_000  # 10 s at 3000 Hz


@pytest.mark.parametrize("option", ["--truth", "--site-out", "-o"])
def test_every_output_is_checked_before_any_is_written(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], option: str
) -> None:
    """A bad --truth or --site-out path fails before the capture (or any other output) is
    written, with one line naming the option."""
    paths = {"-o": tmp_path / "m.x2t", "--truth": tmp_path / "t.csv",
             "--site-out": tmp_path / "s.json"}  # fmt: skip
    for p in paths.values():
        p.write_text("previous\n")
    (tmp_path / "dir").mkdir()
    label = "-o/--output" if option == "-o" else option
    missing = tmp_path / "missing" / "x"
    for bad, message in (
        (missing, f"{label} {missing}: folder {missing.parent} does not exist"),
        (tmp_path / "dir", f"{label} {tmp_path / 'dir'}: is a directory, expected a file name"),
    ):
        argv = ["sim", "--seconds", "0.5"]
        for opt, p in paths.items():
            argv += [opt, str(bad if opt == option else p)]
        assert main(argv) == 2
        assert capsys.readouterr().err == f"lidar-ips sim: error: {message}\n"
    assert all(p.read_text() == "previous\n" for p in paths.values())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dir", "m.x2t", "s.json", "t.csv"]


def test_two_outputs_naming_one_file_are_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    same = tmp_path / "x"
    assert main(["sim", "--seconds", "0.5", "-o", str(same), "--truth", str(same)]) == 2
    assert capsys.readouterr().err == (
        f"lidar-ips sim: error: -o/--output and --truth both name {same}\n"
    )
    assert not same.exists()


def test_truth_with_an_endless_stream_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["sim", "--serial", "/dev/null", "--truth", str(tmp_path / "t.csv")]) == 2
    assert "--truth with --serial needs --seconds" in capsys.readouterr().err


def test_ctrl_c_leaves_every_output_as_it_was(tmp_path: Path) -> None:
    outs = {"-o": tmp_path / "long.x2t", "--truth": tmp_path / "t.csv",
            "--site-out": tmp_path / "s.json"}  # fmt: skip
    for p in outs.values():
        p.write_text("previous\n")
    argv = ["sim", "--path", "loop:N,L,G,H", "--seconds", "3600", "--truth-rate", "1"]
    for opt, p in outs.items():
        argv += [opt, str(p)]
    proc = subprocess.Popen([sys.executable, "-c", AS_IN_A_TERMINAL, *argv],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip
    try:
        # At work once the capture's temporary file has grown (an hour takes minutes).
        for _ in range(600):
            parts = [p for p in tmp_path.iterdir() if p.name.startswith(".long.x2t.")]
            if parts and parts[0].stat().st_size > 100_000:
                break
            time.sleep(0.05)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 130, err
    assert re.fullmatch(
        rb"lidar-ips sim: interrupted: after \d+ records \(\d+ bytes\); every output left as "
        rb"it was\n",
        err,
    ), err
    assert all(p.read_text() == "previous\n" for p in outs.values())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["long.x2t", "s.json", "t.csv"]


def test_progress_bar_on_a_terminal_only(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    argv = ["sim", "--path", "static:M", "--seconds", "1", "-o", str(tmp_path / "m.x2t")]
    assert main(argv) == 0
    assert capsys.readouterr().err.count("\n") == 1  # the summary line, nothing else
    terminal = FakeTerminal()
    monkeypatch.setattr(sys, "stderr", terminal)
    assert main(argv) == 0
    monkeypatch.undo()
    assert "sim:" in terminal.getvalue() and "\r" in terminal.getvalue()


def test_progress_bar_on_a_real_terminal(tmp_path: Path) -> None:
    """The installed command, its stderr a pty: the bar is drawn (tqdm's own tty test)."""
    master, slave = pty.openpty()
    try:
        done = subprocess.run(
            [str(Path(sys.executable).parent / "lidar-ips"), "sim", "--seconds", "2", "-o",
             str(tmp_path / "m.x2t")],
            stderr=slave, stdout=subprocess.DEVNULL, check=False, timeout=120,
        )  # fmt: skip
        os.close(slave)
        drawn = b""
        while select.select([master], [], [], 0.5)[0]:
            try:
                chunk = os.read(master, 65536)
            except OSError:
                break
            if not chunk:
                break
            drawn += chunk
    finally:
        os.close(master)
    assert done.returncode == 0
    assert b"sim:" in drawn and b"\r" in drawn
    assert b"lidar-ips sim: wrote" in drawn
