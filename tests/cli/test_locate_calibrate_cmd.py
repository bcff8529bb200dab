"""The installer's procedure through the real CLI: sim -> calibrate -> locate."""

from __future__ import annotations

import csv
import io
import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from lidar_ips.cli import main
from lidar_ips.cli.locate_cmd import CSV_HEADER

SEED = ["--seed", "4"]


class FakeTerminal(io.StringIO):
    """A stderr that says it is a terminal (what the progress bar asks)."""

    def isatty(self) -> bool:
        return True


def _sim(tmp: Path, name: str, path: str, seconds: float, *extra: str) -> Path:
    out = tmp / f"{name}.x2t"
    args = ["sim", "--scene", "paper-room", "--node", "cart-1", "--path", path]
    args += ["--seconds", str(seconds), "-o", str(out), *SEED, *extra]
    assert main(args) == 0
    return out


@pytest.fixture(scope="module")
def installation(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Captures of one simulated installation (surveyed site, 4 points, a walk, a test)."""
    tmp = tmp_path_factory.mktemp("install")
    site = tmp / "site.json"
    files = {"site": site}
    files["truth"] = tmp / "truth.csv"
    files["test"] = _sim(tmp, "test", "static:J", 6.0, "--site-out", str(site), "--truth",
                         str(files["truth"]))  # fmt: skip
    for p in ("N", "L", "G", "H"):
        files[p] = _sim(tmp, p, f"static:{p}", 3.0)
    files["walk"] = _sim(tmp, "walk", "loop:N,L,G,H;speed=1000;dwell=0", 15.0)
    return files


def _read_poses(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    with path.open() as fh:
        reader = csv.DictReader(fh)
        return list(reader.fieldnames or []), list(reader)


def _mean_error(rows: list[dict[str, str]], truth: Path, t_min: float) -> float:
    tr = np.genfromtxt(truth, delimiter=",", names=True)
    fixes = [r for r in rows if r["x_mm"] and float(r["t_s"]) >= t_min]
    t = np.array([float(r["t_s"]) for r in fixes])
    x = np.interp(t, tr["t_s"], tr["x_mm"])
    y = np.interp(t, tr["t_s"], tr["y_mm"])
    ex = np.array([float(r["x_mm"]) for r in fixes]) - x
    ey = np.array([float(r["y_mm"]) for r in fixes]) - y
    return float(np.mean(np.hypot(ex, ey)))


def test_calibrate_then_locate(
    installation: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cal = tmp_path / "calibration.json"
    args = ["calibrate", "--site", str(installation["site"]), "-o", str(cal)]
    for p in ("N", "L", "G", "H"):
        args += ["--point", p, str(installation[p])]
    args += ["--walk", str(installation["walk"])]
    assert main(args) == 0
    report = capsys.readouterr().out
    for word in ("references:", "calibration points", "before mm", "after mm", "A", "B", "C"):
        assert word in report
    assert "facing" in report
    doc = json.loads(cal.read_text())
    assert doc["method"] == "joint"
    # The plates' facings are estimated, with their uncertainty, and written down.
    for r in doc["references"]:
        assert r["facing_estimated"] is True and 0.0 < r["facing_sigma_deg"] < 2.0

    raw = tmp_path / "raw.csv"
    calibrated = tmp_path / "cal.csv"
    base = ["locate", "--site", str(installation["site"]), str(installation["test"])]
    assert main([*base, "--no-ec", "-o", str(raw)]) == 0
    assert main([*base, "--calibration", str(cal), "-o", str(calibrated)]) == 0
    header, rows = _read_poses(calibrated)
    assert tuple(header) == CSV_HEADER
    assert len(rows) >= 30  # at least one row per revolution (6 s at ~6 Hz)
    assert {r["quality"] for r in rows} <= {"ok", "degraded", "coasting", "acquiring", "reinit"}
    _, raw_rows = _read_poses(raw)
    before = _mean_error(raw_rows, installation["truth"], 4.0)
    after = _mean_error(rows, installation["truth"], 4.0)
    assert after < 8.0, (before, after)
    assert after < before


def test_paper_method_needs_a_paper_calibration(
    installation: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    site = str(installation["site"])
    rc = main(["locate", "--site", site, str(installation["test"]), "--method", "paper"])
    assert rc == 2
    assert "paper calibration" in capsys.readouterr().err
    cal = tmp_path / "paper.json"
    args = ["calibrate", "--site", site, "--method", "paper", "-o", str(cal)]
    for p in ("N", "L", "G", "H"):
        args += ["--point", p, str(installation[p])]
    assert main(args) == 0
    out = tmp_path / "paper.csv"
    rc = main(["locate", "--site", site, str(installation["test"]), "--method", "paper",
               "--calibration", str(cal), "-o", str(out)])  # fmt: skip
    assert rc == 0
    _, rows = _read_poses(out)
    assert any(r["x_mm"] for r in rows)


def test_calibrate_reports_bad_input(
    installation: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    site = str(installation["site"])
    out = str(tmp_path / "c.json")
    assert main(["calibrate", "--site", site, "-o", out]) == 2
    assert "--point" in capsys.readouterr().err
    rc = main(["calibrate", "--site", site, "--point", "Z", str(installation["N"]), "-o", out])
    assert rc == 2
    assert "'Z'" in capsys.readouterr().err
    rc = main(["calibrate", "--site", site, "--point", "N", str(installation["N"]), "-o", out])
    assert rc == 2  # one point cannot determine the references
    assert "point" in capsys.readouterr().err
    rc = main(["locate", "--site", site, str(tmp_path / "missing.x2t")])
    assert rc == 2
    assert "missing.x2t" in capsys.readouterr().err


def test_locate_smooth_labels_every_row_and_keeps_the_times(
    installation: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    base = ["locate", "--site", str(installation["site"]), str(installation["walk"]), "--no-ec"]
    causal, smoothed = tmp_path / "causal.csv", tmp_path / "smoothed.csv"
    assert main([*base, "-o", str(causal)]) == 0
    assert main([*base, "--smooth", "-o", str(smoothed)]) == 0
    assert "smoothed offline" in capsys.readouterr().err
    header, rows_c = _read_poses(causal)
    header_s, rows_s = _read_poses(smoothed)
    assert tuple(header_s) == tuple(header) == CSV_HEADER
    assert [r["t_s"] for r in rows_s] == [r["t_s"] for r in rows_c]
    pairs = list(zip(rows_s, rows_c, strict=True))
    assert all(r["quality"] == c["quality"] + "+smoothed" for r, c in pairs)
    moved = [abs(float(r["x_mm"]) - float(c["x_mm"])) for r, c in pairs if r["x_mm"] and c["x_mm"]]
    assert moved and max(moved) > 0.1  # the smoother changed the walk's poses
    rc = main([*base, "--method", "paper", "--smooth", "-o", str(tmp_path / "p.csv")])
    assert rc == 2
    assert "--smooth needs --method ours" in capsys.readouterr().err


# --------------------------------------------------------------------------- bad input


AS_IN_A_TERMINAL = (
    "import signal, sys\n"
    # A shell's background jobs (CI runners) start with SIGINT ignored, which Python keeps;
    # a command in a terminal gets Ctrl-C as KeyboardInterrupt. Be the latter.
    "signal.signal(signal.SIGINT, signal.default_int_handler)\n"
    "from lidar_ips.cli import main\n"
    "sys.exit(main(sys.argv[1:]))\n"
)


def _one_error_line(err: str, command: str) -> str:
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"lidar-ips {command}: error: "), err
    return lines[0]


def _calibration(installation: dict[str, Path], tmp: Path) -> Path:
    cal = tmp / "calibration.json"
    args = ["calibrate", "--site", str(installation["site"]), "-o", str(cal)]
    for p in ("N", "L", "G", "H"):
        args += ["--point", p, str(installation[p])]
    assert main(args) == 0
    return cal


def test_outputs_naming_an_input_are_refused_and_inputs_kept(
    installation: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`locate c.x2t -o c.x2t`, the same through a hard link and a symlink, `-o` naming the
    site or the calibration, and `calibrate --site s.json -o s.json`: all exit 2 and every
    input is byte for byte as it was."""
    capture = tmp_path / "c.x2t"
    capture.write_bytes(installation["test"].read_bytes())
    site = tmp_path / "s.json"
    site.write_text(installation["site"].read_text())
    hard, soft = tmp_path / "hard.x2t", tmp_path / "soft.csv"
    os.link(capture, hard)
    soft.symlink_to(capture)
    before = {p: p.read_bytes() for p in (capture, site)}
    base = ["locate", "--site", str(site), str(capture)]
    for out in (capture, hard, soft, site):
        assert main([*base, "-o", str(out)]) == 2
        line = _one_error_line(capsys.readouterr().err, "locate")
        assert "refusing to overwrite an input" in line
    rc = main(["calibrate", "--site", str(site), "--point", "N", str(capture), "-o", str(site)])
    assert rc == 2
    assert "is the same file as --site" in _one_error_line(capsys.readouterr().err, "calibrate")
    rc = main(["calibrate", "--site", str(site), "--point", "N", str(capture), "-o", str(hard)])
    assert rc == 2
    assert "same file as --point N" in _one_error_line(capsys.readouterr().err, "calibrate")
    assert {p: p.read_bytes() for p in (capture, site)} == before


def test_missing_input_does_not_touch_the_output(
    installation: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    poses = tmp_path / "poses.csv"
    poses.write_text("precious\n")
    site = str(installation["site"])
    missing = str(tmp_path / "missing.x2t")
    assert main(["locate", "--site", site, missing, "-o", str(poses)]) == 2
    assert "missing.x2t: no such file" in _one_error_line(capsys.readouterr().err, "locate")
    assert main(["locate", "--site", str(tmp_path / "nosite.json"), missing]) == 2
    assert "nosite.json: no such file" in capsys.readouterr().err
    rc = main(["calibrate", "--site", site, "--point", "N", missing, "-o", str(poses)])
    assert rc == 2
    assert "--point: " in _one_error_line(capsys.readouterr().err, "calibrate")
    assert poses.read_text() == "precious\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["poses.csv"]


@pytest.mark.parametrize("command", ["locate", "calibrate"])
def test_unusable_output_paths_are_one_line_before_any_work(
    installation: dict[str, Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    command: str,
) -> None:
    site, capture = str(installation["site"]), str(installation["test"])
    argv = {
        "locate": ["locate", "--site", site, capture, "-o"],
        "calibrate": ["calibrate", "--site", site, "--point", "N", capture, "-o"],
    }[command]
    (tmp_path / "file").write_text("")
    for target, message in (
        (tmp_path / "no" / "out", "does not exist"),
        (tmp_path, "is a directory, expected a file name"),
        (tmp_path / "file" / "out", "is not a folder"),
        (Path("/dev/null"), "is not a regular file"),
        (Path("/sys/out"), "cannot write in folder /sys"),
    ):
        if target == Path("/sys/out") and os.access("/sys", os.W_OK) and os.geteuid() != 0:
            continue  # pragma: no cover - /sys writable and not root: nothing to test
        assert main([*argv, str(target)]) == 2
        line = _one_error_line(capsys.readouterr().err, command)
        assert f"-o/--output {target}" in line and message in line


def test_calibration_documents_that_are_not_are_one_line(
    installation: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    site, capture = str(installation["site"]), str(installation["test"])
    rng = np.random.default_rng(14)
    docs = {
        "binary.json": (rng.bytes(200), "not UTF-8 text"),
        "text.json": (b"calibration", "invalid JSON"),
        "list.json": (b"[1, 2]", "expected an object, got array"),
        "empty.json": (b"{}", "not a calibration document"),
        "deep.json": (b"[" * 100_000, "invalid JSON"),
    }
    out = tmp_path / "p.csv"
    for name, (data, message) in docs.items():
        (tmp_path / name).write_bytes(data)
        rc = main(["locate", "--site", site, capture, "--calibration", str(tmp_path / name),
                   "-o", str(out)])  # fmt: skip
        assert rc == 2, name
        line = _one_error_line(capsys.readouterr().err, "locate")
        assert f"{tmp_path / name}" in line and message in line
    assert not out.exists()


def test_negative_scale_in_a_calibration_is_bad_input(
    installation: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cal = _calibration(installation, tmp_path)
    doc = json.loads(cal.read_text())
    doc["scale"] = -1
    cal.write_text(json.dumps(doc))
    capsys.readouterr()
    rc = main(["locate", "--site", str(installation["site"]), str(installation["test"]),
               "--calibration", str(cal), "-o", str(tmp_path / "p.csv")])  # fmt: skip
    assert rc == 2
    assert "scale" in _one_error_line(capsys.readouterr().err, "locate")


def test_no_fix_at_all_exits_1_and_writes_nothing(
    tmp_path: Path, installation: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    short = tmp_path / "short.x2t"  # about one revolution: localisation needs two
    assert main(["sim", "--path", "static:J", "--seconds", "0.15", "-o", str(short), *SEED]) == 0
    poses = tmp_path / "poses.csv"
    poses.write_text("previous run\n")
    capsys.readouterr()
    assert main(["locate", "--site", str(installation["site"]), str(short), "-o", str(poses)]) == 1
    err = capsys.readouterr().err.splitlines()
    assert re.fullmatch(
        r"lidar-ips locate: no fix in \d revolutions \(\d+ packets of \d+ bytes\); "
        + re.escape(f"{poses} not written"),
        err[-1],
    ), err
    assert poses.read_text() == "previous run\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["poses.csv", "short.x2t"]


def test_locate_reads_standard_input_with_format(
    installation: dict[str, Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    site, blob = str(installation["site"]), installation["test"].read_bytes()
    monkeypatch.setattr(sys, "stdin", io.TextIOWrapper(io.BytesIO(blob)))
    assert main(["locate", "--site", site, "-"]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert err == (
        "lidar-ips locate: error: reading standard input ('-') needs --format x2t or --format raw\n"
    )
    assert main(["locate", "--site", site, "-", "--format", "x2t"]) == 0
    from_stdin = capsys.readouterr().out
    out_csv = tmp_path / "file.csv"
    assert main(["locate", "--site", site, str(installation["test"]), "-o", str(out_csv)]) == 0
    assert from_stdin == out_csv.read_text()  # stdin and the file give the same poses


def run_interrupted(
    argv: list[str], interrupt: Callable[[subprocess.Popen[bytes]], None]
) -> subprocess.CompletedProcess[str]:
    """Start the real command; ``interrupt`` waits until it is at work and sends SIGINT
    (what Ctrl-C sends); collect the result."""
    proc = subprocess.Popen(
        [sys.executable, "-c", AS_IN_A_TERMINAL, *argv],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        interrupt(proc)
        out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    return subprocess.CompletedProcess(argv, proc.returncode, out.decode(), err.decode())


def test_ctrl_c_during_locate_and_calibrate_leaves_the_outputs(
    installation: dict[str, Path], tmp_path: Path
) -> None:
    fifo = tmp_path / "live.x2t"
    os.mkfifo(fifo)
    blob = installation["walk"].read_bytes()

    def feed_half(proc: subprocess.Popen[bytes]) -> None:
        # Opening the FIFO for writing returns once the command has opened it for reading.
        with fifo.open("wb") as fh:
            fh.write(blob[: len(blob) // 2])
            fh.flush()
            time.sleep(0.3)  # let it read; the signal may come at any point anyway
            proc.send_signal(signal.SIGINT)
            proc.wait(timeout=60)

    poses = tmp_path / "poses.csv"
    poses.write_text("previous run\n")
    done = run_interrupted(["locate", "--site", str(installation["site"]), str(fifo), "-o",
                       str(poses)], feed_half)  # fmt: skip
    assert done.returncode == 130, done.stderr
    last = done.stderr.splitlines()[-1]
    assert re.fullmatch(
        r"lidar-ips locate: interrupted: after \d+ revolutions \(\d+ poses, \d+ with a fix\); "
        + re.escape(f"{poses} left as it was"),
        last,
    ), done.stderr
    assert poses.read_text() == "previous run\n"

    cal = tmp_path / "calibration.json"
    cal.write_text("{}\n")
    argv = ["calibrate", "--site", str(installation["site"]), "--point", "N", str(fifo),
            "--point", "L", str(installation["L"]), "-o", str(cal)]  # fmt: skip
    done = run_interrupted(argv, feed_half)
    assert done.returncode == 130, done.stderr
    assert done.stderr.splitlines()[-1] == (
        f"lidar-ips calibrate: interrupted: calibration not finished; {cal} left as it was"
    )
    assert cal.read_text() == "{}\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["calibration.json", "live.x2t", "poses.csv"]
    )


def test_progress_bar_on_a_terminal_only(
    installation: dict[str, Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    site, capture = str(installation["site"]), str(installation["N"])
    locate = ["locate", "--site", site, capture, "--no-ec", "-o", str(tmp_path / "p.csv")]
    calibrate = ["calibrate", "--site", site, "-o", str(tmp_path / "c.json")]
    for p in ("N", "L", "G", "H"):
        calibrate += ["--point", p, str(installation[p])]
    for argv in (locate, calibrate):
        assert main(argv) == 0
        err = capsys.readouterr().err
        assert "\r" not in err and "rev/s" not in err and "pose/s" not in err
        terminal = FakeTerminal()
        monkeypatch.setattr(sys, "stderr", terminal)
        assert main(argv) == 0
        monkeypatch.undo()
        drawn = terminal.getvalue()
        assert f"{argv[0]}:" in drawn and "\r" in drawn, drawn


@pytest.mark.parametrize("data", [b"", bytes(5000), b"\xaa\x55" * 3000])
def test_locate_of_a_capture_without_x2_packets_is_an_error(
    installation: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str], data: bytes
) -> None:
    path = tmp_path / "junk.x2t"
    path.write_bytes(data)
    rc = main(["locate", "--site", str(installation["site"]), str(path)])
    assert rc == 2
    assert f"no X2 packets found in {path}" in capsys.readouterr().err
