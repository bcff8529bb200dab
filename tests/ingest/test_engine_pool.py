"""The engine pool: per-node order, parallel nodes, bounded queues, failures isolated."""

from __future__ import annotations

import asyncio
import logging
import threading
from functools import cache

import pytest

from lidar_ips.core.engine import PositioningEngine
from lidar_ips.core.poses import PoseRecord
from lidar_ips.core.x2 import DecodeStats, StreamDecoder
from lidar_ips.ingest.engine_pool import (
    HOLD_MAX_BYTES,
    HOLD_MAX_S,
    NULL_ENGINE_STATE,
    NULL_REFS_OBSERVED,
    STREAM_BREAK,
    Chunk,
    EnginePool,
    JobResult,
    NodeProcessor,
    NullProcessor,
)
from lidar_ips.sim.scenes import build_scene
from lidar_ips.sim.trajectories import parse_path
from lidar_ips.sim.x2_emulator import Capture, render
from lidar_ips.storage.writer import rows_from_pose

SCENE = build_scene("paper-room", seed=3, variant="nominal")


@cache
def _capture(path: str, seconds: float, seed: int) -> Capture:
    traj = parse_path(path, SCENE.site, node_id="cart-1")
    return render(SCENE, "cart-1", traj, seconds, seed=seed)


def _engine() -> PositioningEngine:
    return PositioningEngine(SCENE.site, "cart-1")


def _offline(cap: Capture) -> list[tuple[float, float, float, str]]:
    dec = StreamDecoder()
    eng = _engine()
    recs = eng.feed(dec.feed_many([(p, t) for t, p in cap.records]))
    recs += eng.feed(dec.finish()) + eng.finish()
    return [_key(r) for r in recs]


def _key(r: PoseRecord) -> tuple[float, float, float, str]:
    return (r.t_s, r.x_mm, r.y_mm, r.quality)


def _stream(pool: EnginePool, node: str, cap: Capture) -> None:
    for t_us, payload in cap.records:
        pool.submit(node, payload, t_us)


def test_two_nodes_interleaved_each_get_exactly_their_offline_poses() -> None:
    caps = {"a": _capture("static:M", 3.0, 1), "b": _capture("line:N,L", 3.0, 2)}
    got: dict[str, list[tuple[float, float, float, str]]] = {"a": [], "b": []}
    finals: list[str] = []

    def on_result(res: JobResult) -> None:
        assert res.error is None
        got[res.node_id] += [_key(r) for r in res.poses]
        if res.final:
            finals.append(res.node_id)

    async def main() -> None:
        pool = EnginePool(on_result, workers=2)
        for node in caps:
            pool.add_node(node, lambda: NodeProcessor(_engine()))
        recs = {n: list(c.records) for n, c in caps.items()}
        for i in range(max(len(r) for r in recs.values())):
            for node, rr in recs.items():
                if i < len(rr):
                    pool.submit(node, rr[i][1], rr[i][0])
            if i % 7 == 0:
                await asyncio.sleep(0)  # let jobs start and finish between submissions
        states = [await pool.remove_node(n) for n in caps]
        assert all(s is not None for s in states)
        await pool.close()

    asyncio.run(main())
    for node, cap in caps.items():
        assert got[node] == _offline(cap), node
        assert len(got[node]) > 10
    assert sorted(finals) == ["a", "b"]


class _Blocking(NodeProcessor):
    """A processor whose jobs wait for a gate: an engine that cannot keep up."""

    def __init__(self, gate: threading.Event) -> None:
        super().__init__(_engine())
        self.gate = gate
        self.seen: list[Chunk] = []

    def process(self, chunks: list[Chunk]) -> tuple[list[PoseRecord], DecodeStats]:
        self.gate.wait(10)
        self.seen += chunks
        return [], DecodeStats()


def test_a_slow_engine_drops_its_oldest_queued_bytes_and_never_blocks_ingest() -> None:
    gate = threading.Event()
    proc = _Blocking(gate)
    results: list[JobResult] = []

    async def main() -> None:
        pool = EnginePool(results.append, workers=1, max_pending_bytes=1000)
        pool.add_node("a", lambda: proc)
        for i in range(50):  # the first chunk starts a job that blocks; 49 queue behind it
            pool.submit("a", bytes([i]) * 100, i * 1000)
        st = pool.stats("a")
        assert st.pending_bytes <= 1000
        assert st.dropped_chunks == 49 - 10 and st.dropped_bytes == 3900
        gate.set()
        await pool.drain("a")
        await pool.close()

    asyncio.run(main())
    # the first chunk (already running) and the newest ten survive, in order
    assert [c[1] for c in proc.seen] == [0] + [i * 1000 for i in range(40, 50)]


class _Failing(NodeProcessor):
    def process(self, chunks: list[Chunk]) -> tuple[list[PoseRecord], DecodeStats]:
        raise RuntimeError("kernel bug")


def test_a_failing_engine_is_restarted_and_the_other_node_is_untouched() -> None:
    made: list[str] = []
    results: list[JobResult] = []
    cap = _capture("static:M", 2.0, 1)

    def factory() -> NodeProcessor:
        made.append("x")
        return _Failing(_engine()) if len(made) == 1 else NodeProcessor(_engine())

    failures: list[int] = []

    async def main() -> None:
        pool = EnginePool(results.append, workers=2)
        pool.add_node("bad", factory)
        pool.add_node("good", lambda: NodeProcessor(_engine()))
        pool.submit("bad", b"\xaa\x55" * 10, 0)
        await pool.drain("bad")
        _stream(pool, "good", cap)
        _stream(pool, "bad", cap)
        await pool.drain("bad")
        failures.append(pool.stats("bad").failures)
        await pool.close()

    asyncio.run(main())
    assert failures == [1]
    errors = [r for r in results if r.error]
    assert len(errors) == 1 and "kernel bug" in (errors[0].error or "")
    assert len(made) == 2
    good = [_key(p) for r in results if r.node_id == "good" for p in r.poses]
    bad = [_key(p) for r in results if r.node_id == "bad" and not r.error for p in r.poses]
    assert good == _offline(cap)
    assert bad == good  # the restarted engine positions the same stream the same way


def test_a_stream_break_flushes_the_tail_and_a_state_comes_with_the_next_result() -> None:
    cap = _capture("static:M", 2.0, 1)
    results: list[JobResult] = []
    recs = list(cap.records)
    # the first stream ends inside a packet: its 5 trailing bytes must not join the next
    cut_t, cut_payload = recs[len(recs) // 2]

    async def main() -> None:
        pool = EnginePool(results.append, workers=1)
        pool.add_node("a", lambda: NodeProcessor(_engine()))
        for t_us, payload in recs[: len(recs) // 2]:
            pool.submit("a", payload, t_us)
        pool.submit("a", cut_payload[:5], cut_t)
        pool.break_stream("a")
        for t_us, payload in recs[len(recs) // 2 + 1 :]:
            pool.submit("a", payload, t_us)
        await pool.drain("a")
        pool.request_state("a")
        await pool.drain("a")
        await pool.close()

    asyncio.run(main())
    stats = DecodeStats()
    for r in results:
        stats.add(r.stats)
    assert stats.truncated_packets == 1  # the cut packet, counted once at the break
    states = [r.state for r in results if r.state is not None]
    assert len(states) == 1 and states[0]["revolutions"] > 5
    poses = [p for r in results for p in r.poses]
    assert sum(p.has_fix for p in poses) >= len(poses) - 4  # acquisition, then a fix each


def test_a_stream_break_closes_the_revolution_in_flight() -> None:
    """The revolution open at a break ends there (incomplete) instead of joining the next
    stream's samples (a rebooted node's first revolution would otherwise span the reboot and
    the engine would track across it)."""
    recs: list[Chunk] = [(payload, t) for t, payload in _capture("static:M", 2.0, 1).records]
    k = len(recs) // 2
    whole, broken = NodeProcessor(_engine()), NodeProcessor(_engine())
    whole.process(recs)
    whole.finish()
    broken.process([*recs[:k], STREAM_BREAK, *recs[k:]])
    broken.finish()
    assert broken.engine.revolutions == whole.engine.revolutions + 1


def _packets(*ring: bool) -> bytes:
    """X2 packets of one sample each; ``True`` marks a ring start (CT bit 0)."""
    return b"".join(bytes([0xAA, 0x55, int(r), 1]) + bytes(8) for r in ring)


def test_the_null_processor_publishes_one_fixed_pose_per_ring_start() -> None:
    site = SCENE.site
    ids = tuple(r.id for r in site.reference_points)
    proc = NullProcessor(ids, site.ref_xy())
    # The stream's very first packet is a ring start: it closes nothing (an empty revolution,
    # as for the decoder). Then ring starts mid-chunk, at a chunk's start and two in a chunk;
    # a chunk without bytes, and bytes that are not packets, move nothing.
    poses, stats = proc.process(
        [(_packets(True, False, True), 10), (b"", 99), (_packets(False), 20), (b"junk", 30)]
    )
    poses += proc.process([(_packets(True, False), 40), (_packets(True, True), None)])[0]
    assert [round(p.t_s * 1e6) for p in poses] == [10, 40, 0, 0]
    assert [p.revolution for p in poses] == [0, 1, 2, 3]
    assert stats.as_dict() == DecodeStats().as_dict()
    cx, cy = site.ref_xy().mean(axis=0)
    p = poses[0]
    assert p.quality == "ok" and p.has_fix and (p.x_mm, p.y_mm) == (cx, cy)
    assert p.refs_used == ids[:NULL_REFS_OBSERVED]
    # Each observed reference becomes a measurement row, as for a real fix.
    _, rows = rows_from_pose(p, node_id=1, site_id=1, t_us=0, ref_ids=ids, ref_xy=site.ref_xy())
    assert [r.ref_id for r in rows] == list(ids[:NULL_REFS_OBSERVED])
    assert all(r.used and r.residual_mm is not None and abs(r.residual_mm) < 1e-9 for r in rows)
    assert proc.finish()[0] == []
    assert proc.checkpoint() == {NULL_ENGINE_STATE: True, "revolutions": 4}


class _Counting(NodeProcessor):
    """Records the chunks of every job (no engine)."""

    def __init__(self) -> None:
        self.jobs: list[list[Chunk]] = []

    def process(self, chunks: list[Chunk]) -> tuple[list[PoseRecord], DecodeStats]:
        self.jobs.append(list(chunks))
        return [], DecodeStats()

    def finish(self) -> tuple[list[PoseRecord], DecodeStats]:
        return [], DecodeStats()

    def checkpoint(self) -> dict[str, object]:
        return {}


def _counting_pool() -> tuple[EnginePool, _Counting]:
    proc = _Counting()
    pool = EnginePool(lambda res: None, workers=1)
    pool.add_node("n", lambda: proc)
    return pool, proc


def test_chunks_without_a_ring_start_wait_for_the_one_that_completes_a_revolution() -> None:
    async def main() -> None:
        pool, proc = _counting_pool()
        for i in range(5):
            pool.submit("n", bytes([i]) * 10, i, complete=False)
            await asyncio.sleep(0.01)
        assert proc.jobs == []  # held: none of them can complete a revolution
        pool.submit("n", b"\xff" * 10, 5, complete=True)
        await pool.drain("n")
        assert [len(j) for j in proc.jobs] == [6]  # one job, every chunk in order
        assert [t for _, t in proc.jobs[0]] == [0, 1, 2, 3, 4, 5]
        await pool.close()

    asyncio.run(main())


def test_held_chunks_go_after_the_hold_time_or_the_byte_bound_or_a_drain() -> None:
    async def main() -> None:
        pool, proc = _counting_pool()
        pool.submit("n", b"a" * 10, 0, complete=False)
        await asyncio.sleep(HOLD_MAX_S + 0.2)
        assert [len(j) for j in proc.jobs] == [1]  # the hold timer started it

        pool.submit("n", b"b" * (HOLD_MAX_BYTES // 2), 1, complete=False)
        pool.submit("n", b"c" * (HOLD_MAX_BYTES // 2), 2, complete=False)
        await asyncio.sleep(0.05)
        assert [len(j) for j in proc.jobs] == [1, 2]  # the byte bound started it

        pool.submit("n", b"d" * 10, 3, complete=False)
        await asyncio.wait_for(pool.drain("n"), HOLD_MAX_S / 2)  # a drain does not wait
        assert [len(j) for j in proc.jobs] == [1, 2, 1]
        await pool.close()

    asyncio.run(main())


def test_a_hold_timer_does_not_start_a_later_hold_early() -> None:
    """A hold that went out with a ring start leaves its timer behind; when it fires it must
    not start the next hold's chunks (that would split a revolution over two jobs)."""

    async def main() -> None:
        pool, proc = _counting_pool()
        step = HOLD_MAX_S / 5
        pool.submit("n", b"a", 0, complete=False)  # hold 1 and its timer (fires at 5 steps)
        await asyncio.sleep(step)
        pool.submit("n", b"b", 1, complete=True)  # a ring start: hold 1 goes now
        await asyncio.sleep(2 * step)
        pool.submit("n", b"c", 2, complete=False)  # hold 2, 3 steps in
        await asyncio.sleep(3 * step)  # hold 1's timer has fired meanwhile
        assert [len(j) for j in proc.jobs] == [2]
        await asyncio.sleep(3 * step)  # hold 2's own timer (8 steps in) starts it
        assert [len(j) for j in proc.jobs] == [2, 1]
        await pool.close()

    asyncio.run(main())


def test_a_job_s_engine_events_go_to_the_log_not_into_the_engine(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """A live engine never drains its own events: the processor logs them per job (a day of
    a node's acquisition attempts would otherwise stay in memory)."""
    recs: list[Chunk] = [(payload, t) for t, payload in _capture("static:M", 2.0, 1).records]
    proc = NodeProcessor(_engine())
    with caplog.at_level(logging.INFO, logger="lidar_ips.ingest.engine_pool"):
        proc.process(recs)
    assert not proc.engine.events
    assert any("node cart-1: revolution" in r.getMessage() and "localised" in r.getMessage()
               for r in caplog.records), caplog.text  # fmt: skip
