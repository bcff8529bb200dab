"""Replay of damaged and hostile captures end to end (lidar_ips.ingest.replay): what the
decoder, the assembler and the engine make of bytes a file or a network can carry."""

from __future__ import annotations

from functools import cache
from pathlib import Path

import numpy as np
import pytest

from lidar_ips.core.capture import Record, decode_records, encode_records
from lidar_ips.core.engine import EngineConfig, PositioningEngine
from lidar_ips.core.poses import PoseRecord
from lidar_ips.core.site import Site
from lidar_ips.core.x2 import MIN_REVOLUTION_SAMPLES, encode_packet, ring_start_packet
from lidar_ips.errors import NoPacketsError
from lidar_ips.ingest.replay import Replay
from lidar_ips.sim.scenes import build_scene
from lidar_ips.sim.trajectories import parse_path
from lidar_ips.sim.x2_emulator import render


@cache
def _sim() -> tuple[Site, bytes]:
    scene = build_scene("paper-room", seed=0)
    traj = parse_path("static:M", scene.site, node_id="cart-1")
    cap = render(scene, "cart-1", traj, 5.0, seed=0)
    return scene.site, cap.x2t_bytes()


def _locate(site: Site, path: Path) -> tuple[list[PoseRecord], Replay, PositioningEngine]:
    eng = PositioningEngine(site, "cart-1", config=EngineConfig(use_ec=False, use_rpum=False))
    replay = Replay(path)
    recs: list[PoseRecord] = []
    for batch in replay.batches():
        recs += eng.feed(batch)
    recs += eng.finish()
    return recs, replay, eng


def _assert_published_poses_are_sane(recs: list[PoseRecord], eng: PositioningEngine) -> None:
    for r in recs:
        assert eng.rejection(r) is None
        assert 0.0 <= r.t_s < 60.0  # a 5 s capture: never 12 days later


@pytest.mark.parametrize(("index", "bit"), [(40, 40), (100, 63), (3, 30), (150, 22)])
def test_one_flipped_time_bit_costs_nothing_but_that_time(
    tmp_path: Path, index: int, bit: int
) -> None:
    site, blob = _sim()
    recs = list(decode_records(blob))
    recs[index] = Record(recs[index].t_us ^ (1 << bit), recs[index].payload)
    path = tmp_path / "flip.x2t"
    path.write_bytes(encode_records(recs))
    poses, replay, eng = _locate(site, path)
    clean, ref_replay, _ = _locate(site, _write(tmp_path / "clean.x2t", blob))
    assert replay.stats.packets == ref_replay.stats.packets  # nothing dropped
    assert replay.stats.times_rejected == 1
    assert "rejected as implausible" in (replay.damage or "")
    assert len(poses) == len(clean)
    assert max(r.t_s for r in poses) == pytest.approx(max(r.t_s for r in clean), abs=0.05)
    _assert_published_poses_are_sane(poses, eng)
    assert sum(r.has_fix for r in poses) >= sum(r.has_fix for r in clean) - 2


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("every", [1000, 300])
def test_a_byte_flipped_every_n_bytes_never_becomes_a_wild_pose(
    tmp_path: Path, seed: int, every: int
) -> None:
    site, blob = _sim()
    rng = np.random.default_rng(seed)
    data = bytearray(blob)
    for at in range(int(rng.integers(0, every)), len(data), every):
        data[at] ^= int(rng.integers(1, 256))
    poses, replay, eng = _locate(site, _write(tmp_path / "noisy.x2t", bytes(data)))
    _assert_published_poses_are_sane(poses, eng)
    assert replay.stats.packets > 0.5 * len(blob) / 90  # most of the data still decoded
    assert eng.revolutions <= 5.0 * 12 + 5  # revolutions bounded by the time the data spans


def test_ring_start_flood_is_counted_not_worked_on(tmp_path: Path) -> None:
    site, _ = _sim()
    flood = ring_start_packet(10.0) * 20_000 + encode_packet(0, 0x0501, 0x0881, [4000] * 8)
    poses, replay, eng = _locate(site, _write(tmp_path / "rings.bin", flood))
    assert replay.stats.ring_starts == 20_000
    assert eng.revolution_stats.short_revolutions == 19_999  # every ring start but the first
    assert eng.revolutions <= 2 and len(poses) <= 2
    assert not any(r.has_fix for r in poses)


def test_revolutions_need_the_samples_of_a_turn(tmp_path: Path) -> None:
    # A ring start after fewer ordinary samples than a turn at 16 Hz does not split.
    few = encode_packet(0, 0x0501, 0x0881, [4000] * 40)
    n_short = MIN_REVOLUTION_SAMPLES // 40  # 4 packets: 160 samples < 187
    one = ring_start_packet(0.0) + few * n_short
    site, _ = _sim()
    path = _write(tmp_path / "short.bin", one * 50)
    _, _, eng = _locate(site, path)
    assert eng.revolution_stats.short_revolutions > 0
    replay = Replay(path)
    revs = list(replay.revolutions())
    assert replay.stats.short_revolutions == eng.revolution_stats.short_revolutions
    assert all(r.t_s.size >= MIN_REVOLUTION_SAMPLES for r in revs if r.complete)
    assert eng.revolutions <= 50 * n_short * 40 // MIN_REVOLUTION_SAMPLES + 1


@pytest.mark.parametrize(
    ("name", "data"),
    [
        ("empty.x2t", b""),
        ("empty.bin", b""),
        ("random.bin", np.random.default_rng(1).integers(0, 256, 5000).astype(np.uint8).tobytes()),
        ("random.x2t", np.random.default_rng(2).integers(0, 256, 5000).astype(np.uint8).tobytes()),
        ("zeros.x2t", bytes(3000)),
        ("text.bin", b"not an X2 capture\n" * 100),
    ],
)
def test_a_capture_without_x2_packets_is_an_error(tmp_path: Path, name: str, data: bytes) -> None:
    path = _write(tmp_path / name, data)
    with pytest.raises(NoPacketsError, match=r"no X2 packets found in .*\(\d+ bytes skipped\)"):
        list(Replay(path).batches())


def test_ten_megabytes_of_noise_is_an_error(tmp_path: Path) -> None:
    data = np.random.default_rng(10).integers(0, 256, 10_000_000).astype(np.uint8).tobytes()
    path = _write(tmp_path / "noise.bin", data)
    with pytest.raises(NoPacketsError, match=r"noise\.bin \(\d{7,8} bytes skipped\)"):
        list(Replay(path).revolutions())
