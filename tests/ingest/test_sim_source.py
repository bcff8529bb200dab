"""Simulated nodes as node sources: plausible X2 streams, real-time pacing, distinct walks."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from lidar_ips.core.x2 import StreamDecoder
from lidar_ips.errors import SceneError
from lidar_ips.ingest.node_sources import NodeSource
from lidar_ips.ingest.sim_source import PAPER_ROOM_WALKS, simulated_node_chunks, walking_paths
from lidar_ips.sim.scenes import build_scene
from lidar_ips.sim.trajectories import parse_path


def collect(source: NodeSource) -> list[tuple[int | None, bytes, int]]:
    """(stamp, bytes, node clock when yielded) of every chunk."""

    async def go() -> list[tuple[int | None, bytes, int]]:
        out = []
        async for t, d in source:
            out.append((t, d, time.monotonic_ns() // 1000))
        return out

    return asyncio.run(go())


def test_the_sim_source_is_a_plausible_x2_at_6_hz() -> None:
    src = simulated_node_chunks(
        "paper-room", "sim-7", "loop:N,L,G,H", seed=1, seconds=3.0, realtime=False, base_us=5000
    )
    assert not src.live
    chunks = collect(src)
    times = [t for t, _, _ in chunks]
    assert times[0] is not None and times[0] >= 5000
    assert all(t is not None for t in times) and times == sorted(times)  # type: ignore[type-var]
    dec = StreamDecoder()
    batch = dec.feed_many([(d, t) for t, d, _ in chunks])
    assert dec.stats.checksum_errors == 0
    freqs = batch.freq_hz[batch.ring_start]
    assert 16 <= int(batch.ring_start.sum()) <= 20  # ~6 revolutions a second for 3 s
    assert np.nanmedian(freqs) == pytest.approx(6.0, abs=0.3)
    # another node id is another capture (motor phase, noise), same installation
    other = collect(
        simulated_node_chunks(
            "paper-room", "sim-8", "loop:N,L,G,H", seed=1, seconds=1.0, realtime=False
        )
    )
    assert other[0][1] != chunks[0][1]


def test_the_sim_source_in_real_time_never_runs_ahead_of_its_stamps() -> None:
    src = simulated_node_chunks("paper-room", "cart-1", "static:M", seconds=0.4)
    assert src.live
    chunks = collect(src)
    assert len(chunks) >= 10
    base = chunks[0][0]
    assert base is not None
    for t, _, arrived in chunks:
        assert t is not None
        assert arrived >= t - 1000  # yielded no earlier than its stamp (1 ms clock slack)


def test_walking_paths_are_distinct_valid_walks_in_the_paper_room() -> None:
    paths = walking_paths(40, seed=3)
    assert paths[: len(PAPER_ROOM_WALKS)] == list(PAPER_ROOM_WALKS)
    assert len(set(paths)) == 40
    assert walking_paths(40, seed=3) == paths  # deterministic
    site = build_scene("paper-room").true_site()
    for p in paths:
        traj = parse_path(p, site, node_id="cart-1")
        x, y, _ = traj.pose(np.linspace(0.0, 30.0, 61))
        assert np.ptp(x) + np.ptp(y) > 500  # it walks
        assert np.all((x > 0) & (x < 5970) & (y > 0) & (y < 7647))
    assert walking_paths(0) == []
    with pytest.raises(SceneError):
        walking_paths(-1)


def test_a_bad_node_template_or_length_is_a_scene_error() -> None:
    with pytest.raises(SceneError, match="no node"):
        simulated_node_chunks("paper-room", "x", "static:M", scene_node="nope")
    with pytest.raises(SceneError, match="seconds"):
        simulated_node_chunks("paper-room", "x", "static:M", seconds=0)
