"""``lidar-ips serve``, ``demo``, ``admin create-key`` and ``node add`` as a user runs them:
real processes, real sockets, signals, and the database they leave behind."""

from __future__ import annotations

import asyncio
import json
import os
import re
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from lidar_ips.cli import main
from lidar_ips.credentials import matches
from lidar_ips.storage import repository as repo
from lidar_ips.storage.database import create_engine, session_maker
from pty_pair import socat_pty_pair

BANNER = re.compile(r"gateway on (http://127\.0\.0\.1:\d+)")


def _db_url(data_dir: Path) -> str:
    return f"sqlite+aiosqlite:///{data_dir / 'lidar-ips.db'}"


def _poses_by_node(data_dir: Path) -> dict[str, int]:
    async def work() -> dict[str, int]:
        engine = create_engine(_db_url(data_dir))
        try:
            async with session_maker(engine)() as db:
                out = {}
                for node in await repo.list_nodes(db):
                    page = await repo.pose_history(db, node.id, limit=5000)
                    out[node.name] = sum(p.x_mm is not None for p in page.poses)
                return out
        finally:
            await engine.dispose()

    return asyncio.run(work())


def _start(argv: list[str], env: dict[str, str], cwd: Path) -> tuple[subprocess.Popen[str], str]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "lidar_ips.cli", *argv],
        cwd=cwd,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None
    deadline = time.monotonic() + 120
    lines = []
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
        m = BANNER.search(line)
        if m:
            return proc, m.group(1)
    proc.kill()
    raise AssertionError(
        "no banner: " + "".join(lines) + (proc.stderr.read() if proc.stderr else "")
    )


def _wait_for_poses(base: str, key: str | None, timeout_s: float = 60) -> None:
    """Until /metrics counts published poses."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        text = urllib.request.urlopen(f"{base}/metrics", timeout=5).read().decode()
        counts = [
            float(v) for v in re.findall(r'lidar_ips_poses_total\{quality="ok"\} (\S+)', text)
        ]
        if counts and counts[0] >= 20:
            return
        time.sleep(0.5)
    raise AssertionError("no poses published in time")


def test_node_add_and_create_key_print_secrets_stored_only_as_digests(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("LIDAR_IPS_DATA_DIR", str(tmp_path))
    assert main(["node", "add", "pi-1", "--heading", "90"]) == 0
    token = capsys.readouterr().out.strip()
    assert main(["admin", "create-key", "--role", "operator", "--name", "ops"]) == 0
    key = capsys.readouterr().out.strip()
    assert main(["node", "add", "pi-1"]) == 2
    assert "registered already" in capsys.readouterr().err

    async def check() -> None:
        engine = create_engine(_db_url(tmp_path))
        try:
            async with session_maker(engine)() as db:
                node = await repo.get_node(db, "pi-1")
                assert node.heading_deg == 90 and node.token_hash is not None
                assert matches(token, node.token_hash) and token not in node.token_hash
                (row,) = await repo.list_api_keys(db)
                assert row.role == "operator" and row.name == "ops"
                assert matches(key, row.key_hash)
        finally:
            await engine.dispose()

    asyncio.run(check())


def test_serve_with_a_simulated_node_stops_on_sigterm_with_every_pose_written(
    tmp_path: Path,
) -> None:
    env = dict(os.environ, LIDAR_IPS_DATA_DIR=str(tmp_path))
    proc, base = _start(["serve", "--port", "0", "--simulate", "1"], env, tmp_path)
    try:
        health = json.loads(urllib.request.urlopen(f"{base}/healthz", timeout=5).read())
        assert health["status"] == "ok"
        _wait_for_poses(base, None)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert "every accepted pose was written" in err
    # The kernels were made ready before the gateway listened (the suite warmed the cache).
    assert re.search(r"engine kernels ready in [0-9.]+ s \(0 compiled", err), err
    poses = _poses_by_node(tmp_path)
    assert poses["sim-1"] >= 20


def test_the_demo_runs_three_calibrated_nodes_and_ctrl_c_exits_130(tmp_path: Path) -> None:
    data = tmp_path / "demo"
    proc, base = _start(
        ["demo", "--port", "0", "--data-dir", str(data)], dict(os.environ), tmp_path
    )
    try:
        _wait_for_poses(base, None, timeout_s=90)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 130, err
    assert "admin API key (shown once): lips_key_" in out
    assert (data / "demo-calibration.json").exists()
    poses = _poses_by_node(data)
    assert set(poses) == {"cart-1", "cart-2", "cart-3"}
    assert all(n > 0 for n in poses.values()), poses


def test_serve_refuses_bad_settings_in_one_line(tmp_path: Path) -> None:
    env = dict(os.environ, LIDAR_IPS_DATA_DIR=str(tmp_path), LIDAR_IPS_PROT="9000")
    out = subprocess.run(
        [sys.executable, "-m", "lidar_ips.cli", "serve", "--seconds", "1"],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert out.returncode == 2
    assert "LIDAR_IPS_PROT" in out.stderr and "Traceback" not in out.stderr


def test_serve_attaches_an_x2_on_a_serial_port_as_a_node(tmp_path: Path) -> None:
    """``serve --serial PORT --node ID``: a simulated X2 writes to one end of a socat pty
    pair in real time, the gateway reads the other end and positions it."""
    with socat_pty_pair(tmp_path) as (a, b):
        site = tmp_path / "site.json"
        sim = [sys.executable, "-m", "lidar_ips.cli", "sim", "--scene", "paper-room", "--seed",
               "7", "--path", "static:M"]  # fmt: skip
        subprocess.run(
            [*sim, "--seconds", "1", "-o", str(tmp_path / "x.x2t"), "--site-out", str(site)],
            check=True,
        )
        env = dict(os.environ, LIDAR_IPS_DATA_DIR=str(tmp_path / "data"))
        argv = ["serve", "--port", "0", "--site", str(site), "--serial", str(b), "--node", "cart-1"]
        proc, base = _start(argv, env, tmp_path)
        x2 = subprocess.Popen([*sim, "--serial", str(a)], stderr=subprocess.DEVNULL)
        try:
            _wait_for_poses(base, None, timeout_s=60)
            proc.send_signal(signal.SIGTERM)
            _, err = proc.communicate(timeout=60)
        finally:
            x2.kill()
            proc.kill()
        assert proc.returncode == 0, err
        assert _poses_by_node(tmp_path / "data")["cart-1"] >= 20
