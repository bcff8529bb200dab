"""The installer's procedure through the real CLI: sim -> calibrate -> locate."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from lidar_ips.cli import main
from lidar_ips.cli.locate_cmd import CSV_HEADER

SEED = ["--seed", "4"]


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


@pytest.mark.parametrize("data", [b"", bytes(5000), b"\xaa\x55" * 3000])
def test_locate_of_a_capture_without_x2_packets_is_an_error(
    installation: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str], data: bytes
) -> None:
    path = tmp_path / "junk.x2t"
    path.write_bytes(data)
    rc = main(["locate", "--site", str(installation["site"]), str(path)])
    assert rc == 2
    assert f"no X2 packets found in {path}" in capsys.readouterr().err
