"""``lidar-ips db`` and ``lidar-ips check-config`` on real databases."""

from __future__ import annotations

from pathlib import Path

import pytest

from lidar_ips.cli import main


def test_db_upgrade_current_downgrade(
    database_url: str, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("LIDAR_IPS_DATABASE_URL", database_url)
    assert main(["db", "current"]) == 1
    assert "revision none (empty" in capsys.readouterr().out
    assert main(["db", "upgrade"]) == 0
    assert "empty -> 0001" in capsys.readouterr().out
    assert main(["db", "current"]) == 0
    assert "revision 0001 (current" in capsys.readouterr().out
    assert main(["db", "downgrade", "base"]) == 0
    assert "0001 -> empty" in capsys.readouterr().out
    assert main(["db", "downgrade", "nosuch"]) == 2
    assert "Can't locate revision" in capsys.readouterr().err


def test_db_reports_an_unreachable_database_in_one_line(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    # Port 1 on loopback: nothing listens there.
    monkeypatch.setenv("LIDAR_IPS_DATABASE_URL", "postgresql://gw:hunter2@127.0.0.1:1/x")
    assert main(["db", "current"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("lidar-ips db: error: cannot use the database ")
    assert "hunter2" not in err and len(err.strip().splitlines()) == 1


def test_check_config(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = tmp_path / "gw.toml"
    cfg.write_text('port = 9000\ndatabase_url = "postgresql://gw:hunter2@db/lidar"\n')
    assert main(["check-config", "--config", str(cfg)]) == 0
    out = capsys.readouterr().out
    assert "port = 9000" in out and "limits.max_frame_bytes = 2048" in out
    assert "database_url = 'postgresql+asyncpg://gw:***@db/lidar'" in out
    assert "hunter2" not in out
    monkeypatch.setenv("LIDAR_IPS_PORT", "-5")
    monkeypatch.setenv("LIDAR_IPS_WORKRES", "2")
    assert main(["check-config", "--config", str(cfg)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err == [
        "lidar-ips check-config: error: LIDAR_IPS_WORKRES: unknown setting",
        "lidar-ips check-config: error: port (LIDAR_IPS_PORT): Input should be greater than "
        "or equal to 0 (got '-5')",
    ]
