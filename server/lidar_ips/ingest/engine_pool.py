"""Engines off the event loop: one decoder and engine per node, run on a worker pool.

The gateway's socket handlers receive X2 bytes on the asyncio event loop; decoding and
positioning cost milliseconds per revolution and must not run there (a browser's push or a
node's acknowledgement would wait behind them). :class:`EnginePool` hands each node's bytes
to a thread pool with three guarantees:

- **Order per node.** At most one job per node is in flight; bytes that arrive meanwhile
  queue and go, coalesced, into the node's next job. An engine is never entered by two
  threads and sees its stream in arrival order. Different nodes run in parallel.
- **One job a revolution, not one a frame.** A node sends ~35 frames a second and the engine
  can only produce a pose when a revolution completes, which takes a ring-start packet. A
  chunk submitted with ``complete=False`` (the link saw no ring start in it) is held until
  one that may complete a revolution arrives, ``HOLD_MAX_BYTES`` are held, or the oldest
  held chunk is ``HOLD_MAX_S`` old; a pose is never later for it, and the thread hand-off
  (a wake-up of a worker and of the loop) is paid ~6 times a second instead of ~35.
- **Ingest never waits.** :meth:`EnginePool.submit` only appends to a queue and returns. When
  a node's queue exceeds ``max_pending_bytes`` (its engine cannot keep up: an overloaded
  box, a pathological scan), the oldest queued chunks are dropped and counted
  (``dropped_bytes``): a live map wants the newest revolutions, and the decoder resynchronises
  on the next packet header, with every chunk's node-clock stamp intact. Nothing else is
  ever dropped.
- **A failing engine fails alone.** An exception in a node's job is logged with the node id
  and the job size, counted, and the node gets a fresh processor from its factory (a new
  acquisition); other nodes and the gateway carry on.

Results come back on the event loop through ``on_result``, in each node's order. The threads
share the GIL with the loop today (numpy releases it only in its larger operations); once the
engine's kernels release it (``nogil``) the same pool runs them truly in parallel, and a
process pool sharded by node can replace it behind the same interface.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from lidar_ips.core.capture import RecordClock
from lidar_ips.core.engine import PositioningEngine
from lidar_ips.core.observations import RangeObservation, ReferenceStatus
from lidar_ips.core.poses import PoseRecord
from lidar_ips.core.x2 import DecodeStats, StreamDecoder
from lidar_ips.errors import LidarIpsError
from lidar_ips.protocol import ring_start_indices

log = logging.getLogger(__name__)

#: one chunk of a node's stream: its X2 bytes and the engine-time microsecond of its first byte
Chunk = tuple[bytes, int | None]
#: the end of one byte stream and the start of another (a node that rebooted): the decoder's
#: tail is flushed so that a packet cut off at the end of one cannot join the next
STREAM_BREAK: Chunk = (b"", None)


@dataclass
class JobResult:
    """What one job of one node produced: its poses in order, and its decoder's counters."""

    node_id: str
    poses: list[PoseRecord]
    stats: DecodeStats
    bytes_in: int
    error: str | None = None
    final: bool = False
    state: dict[str, Any] | None = None
    """The engine's state after the job, when asked for (:meth:`EnginePool.request_state`)."""
    submitted_s: float = 0.0
    """``time.monotonic()`` when the job's oldest chunk that could complete a revolution
    (a ring start) was submitted, or its oldest chunk when none could: a pose's latency
    counts from the frame that completed it, not from the chunks held for it."""


class NodeProcessor:
    """One node's streaming decoder and engine; owned by whichever worker runs its job."""

    def __init__(self, engine: PositioningEngine) -> None:
        self.engine = engine
        self.decoder = StreamDecoder(clock=RecordClock(free_start=True))

    def process(self, chunks: list[Chunk]) -> tuple[list[PoseRecord], DecodeStats]:
        """Decode ``chunks`` in order and position the revolutions they complete."""
        before = _copy_stats(self.decoder.stats)
        poses: list[PoseRecord] = []
        start = 0
        for i, chunk in enumerate([*chunks, STREAM_BREAK]):
            if chunk is not STREAM_BREAK:
                continue
            if i > start:
                poses += self.engine.feed(self.decoder.feed_many(chunks[start:i]))
            if i < len(chunks):  # a real break, not the end of this job
                poses += self.engine.feed(self.decoder.finish()) + self.engine.break_stream()
                self.decoder = _continued(self.decoder)
            start = i + 1
        self._log_events()
        return poses, _stats_delta(self.decoder.stats, before)

    def finish(self) -> tuple[list[PoseRecord], DecodeStats]:
        """End of the node's stream: flush the decoder's tail and the revolution in flight."""
        before = _copy_stats(self.decoder.stats)
        poses = self.engine.feed(self.decoder.finish()) + self.engine.finish()
        self._log_events()
        return poses, _stats_delta(self.decoder.stats, before)

    def _log_events(self) -> None:
        """The engine's events of this job into the gateway's log (and out of the engine: a
        live engine would otherwise keep a day's events)."""
        events = self.engine.events
        while events:
            log.info("node %s: %s", self.engine.node_id, events.popleft())

    def checkpoint(self) -> dict[str, Any]:
        """The engine's state (JSON-able) for the database, so a restart resumes the track."""
        return self.engine.to_state()


HOLD_MAX_BYTES = 4096
"""Held chunks of a node beyond which a job starts anyway (~3.5 revolutions of X2 data)."""
HOLD_MAX_S = 0.25
"""Age of the oldest held chunk beyond which a job starts anyway (a stream without ring
starts, or one that stopped: its counters and partial data still reach the engine)."""

NULL_REFS_OBSERVED = 3
"""References a :class:`NullProcessor` pose observes (one measurement row each)."""


class NullProcessor(NodeProcessor):
    """A stand-in for a node's decoder and engine (the ``engine = "none"`` setting), a
    benchmark aid: ``benchmarks/load.py`` runs the same load with it to measure what the
    gateway itself costs per revolution (link, hand-off, push, storage) without the engine.

    It decodes nothing: one fixed pose (quality ``ok``, at the centroid of the references,
    the first :data:`NULL_REFS_OBSERVED` of them observed at their true range, so storage
    writes as many rows as for a real fix) for each ring-start packet (CT bit 0) in the
    chunks, stamped with its chunk's stamp: where and when the real decoder closes a
    revolution, so the hand-off, push and storage see the same rhythm as with the engine.
    The stream's very first packet closes nothing (as for the decoder: an empty revolution).
    """

    def __init__(self, ref_ids: tuple[str, ...], ref_xy: npt.ArrayLike) -> None:
        # No engine and no decoder: NodeProcessor's attributes are deliberately not set.
        self._ref_ids = ref_ids
        self._ref_xy = np.asarray(ref_xy, dtype=np.float64).reshape(-1, 2)
        self.revolutions = 0
        self._started = False

    def process(self, chunks: list[Chunk]) -> tuple[list[PoseRecord], DecodeStats]:
        poses: list[PoseRecord] = []
        for data, t_us in chunks:
            if not data:
                continue
            for k in ring_start_indices(data):
                if self._started or k > 0:
                    poses.append(self._pose(0 if t_us is None else t_us))
            self._started = True
        return poses, DecodeStats()

    def _pose(self, t_us: int) -> PoseRecord:
        xy = self._ref_xy
        x, y = (float(v) for v in xy.mean(axis=0)) if len(xy) else (0.0, 0.0)
        t_s = t_us * 1e-6
        seen = range(min(NULL_REFS_OBSERVED, len(xy), len(self._ref_ids)))
        obs = tuple(
            RangeObservation(
                ref_index=i,
                t_s=t_s,
                range_mm=math.hypot(xy[i, 0] - x, xy[i, 1] - y),
                x2_angle_deg=0.0,
                sigma_mm=2.0,
                sigma_angle_deg=0.5,
                n_samples=6,
                fit_rms_mm=1.0,
            )
            for i in seen
        )
        rec = PoseRecord(
            t_s=t_s,
            x_mm=x,
            y_mm=y,
            heading_deg=0.0,
            sigma_mm=3.0,
            cov=np.diag([9.0, 9.0]),
            refs_used=tuple(self._ref_ids[i] for i in seen),
            residual_rms_mm=0.5,
            quality="ok",
            revolution=self.revolutions,
            statuses=tuple(ReferenceStatus(i, True) for i in seen),
            observations=obs,
        )
        self.revolutions += 1
        return rec

    def finish(self) -> tuple[list[PoseRecord], DecodeStats]:
        return [], DecodeStats()

    def checkpoint(self) -> dict[str, Any]:
        return {NULL_ENGINE_STATE: True, "revolutions": self.revolutions}


NULL_ENGINE_STATE = "null_engine"
"""The key that marks a :class:`NullProcessor`'s checkpoint (never restored into an engine)."""


def _continued(old: StreamDecoder) -> StreamDecoder:
    """A fresh decoder for the next stream that keeps counting where ``old`` stopped."""
    new = StreamDecoder(clock=RecordClock(free_start=True))
    new.stats.add(old.stats)
    return new


def _job(
    processor: NodeProcessor, chunks: list[Chunk], want_state: bool
) -> tuple[list[PoseRecord], DecodeStats, dict[str, Any] | None]:
    """One worker job: the chunks, then the state if it was asked for."""
    poses, stats = processor.process(chunks) if chunks else ([], DecodeStats())
    return poses, stats, processor.checkpoint() if want_state else None


def _copy_stats(st: DecodeStats) -> DecodeStats:
    out = DecodeStats()
    out.add(st)
    return out


def _stats_delta(now: DecodeStats, before: DecodeStats) -> DecodeStats:
    now_d, before_d = now.as_dict(), before.as_dict()
    out = DecodeStats()
    for name in now_d:
        if hasattr(out, name):
            setattr(out, name, now_d[name] - before_d.get(name, 0))
    return out


@dataclass
class NodeQueueStats:
    """Per-node counters of the pool (for status and metrics)."""

    jobs: int = 0
    bytes_processed: int = 0
    dropped_bytes: int = 0
    dropped_chunks: int = 0
    failures: int = 0
    pending_bytes: int = 0
    max_pending_bytes_seen: int = 0


@dataclass
class _Node:
    node_id: str
    processor: NodeProcessor
    factory: Callable[[], NodeProcessor]
    pending: deque[Chunk] = field(default_factory=deque)
    running: bool = False
    urgent: bool = False
    """A pending chunk may complete a revolution: start a job as soon as none runs."""
    drainers: int = 0
    """Callers of :meth:`EnginePool.drain` waiting: nothing is held meanwhile."""
    closing: bool = False
    want_state: bool = False
    oldest_submit_s: float = 0.0
    urgent_since_s: float = 0.0
    """When the oldest pending chunk that may complete a revolution came (while urgent)."""
    stats: NodeQueueStats = field(default_factory=NodeQueueStats)
    idle: asyncio.Event = field(default_factory=asyncio.Event)


class EnginePool:
    """Per-node ordered, never-blocking, bounded hand-off of X2 bytes to worker threads.

    Every method is called on the event loop that created the pool (the socket handlers'
    loop); ``on_result`` is called there too.
    """

    def __init__(
        self,
        on_result: Callable[[JobResult], None],
        *,
        workers: int = 2,
        max_pending_bytes: int = 256 * 1024,
    ) -> None:
        if workers < 1:
            raise ValueError("workers must be >= 1")
        if max_pending_bytes < 1:
            raise ValueError("max_pending_bytes must be >= 1")
        self._on_result = on_result
        self._max_pending = max_pending_bytes
        self._executor = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="engine")
        self._nodes: dict[str, _Node] = {}
        self._loop: asyncio.AbstractEventLoop | None = None

    # ------------------------------------------------------------------ nodes

    def add_node(self, node_id: str, factory: Callable[[], NodeProcessor]) -> None:
        """Start processing ``node_id`` with a processor from ``factory`` (kept for restarts)."""
        if node_id in self._nodes:
            raise LidarIpsError(f"node {node_id!r} is already attached to the engine pool")
        node = _Node(node_id, processor=factory(), factory=factory)
        node.idle.set()
        self._nodes[node_id] = node

    def __contains__(self, node_id: object) -> bool:
        return node_id in self._nodes

    def stats(self, node_id: str) -> NodeQueueStats:
        return self._nodes[node_id].stats

    @property
    def queued_bytes(self) -> int:
        """Bytes waiting for a worker over all nodes (a gauge for /metrics)."""
        return sum(n.stats.pending_bytes for n in self._nodes.values())

    # ------------------------------------------------------------------ data

    def submit(self, node_id: str, data: bytes, t_us: int | None, *, complete: bool = True) -> None:
        """Queue ``data`` (stamped ``t_us``, node clock) for ``node_id``; never blocks.

        ``complete=False``: the chunk cannot complete a revolution (no ring-start packet in
        it), so it may be held for the node's next job (module docstring).
        """
        node = self._nodes.get(node_id)
        if node is None or node.closing:
            raise LidarIpsError(f"node {node_id!r} is not attached to the engine pool")
        if not data:
            return
        now = time.monotonic()
        if not node.pending:
            node.oldest_submit_s = now
            if not complete:
                asyncio.get_running_loop().call_later(
                    HOLD_MAX_S, self._held_too_long, node, node.oldest_submit_s
                )
        node.pending.append((data, t_us))
        if complete and not node.urgent:
            node.urgent, node.urgent_since_s = True, now
        st = node.stats
        st.pending_bytes += len(data)
        # Drop the oldest chunks, never the newest: a live map wants the latest revolutions.
        while st.pending_bytes > self._max_pending and len(node.pending) > 1:
            old, _ = node.pending.popleft()
            st.pending_bytes -= len(old)
            st.dropped_bytes += len(old)
            st.dropped_chunks += 1
        st.max_pending_bytes_seen = max(st.max_pending_bytes_seen, st.pending_bytes)
        if not node.running and (
            node.urgent
            or st.pending_bytes >= HOLD_MAX_BYTES
            or now - node.oldest_submit_s >= HOLD_MAX_S
        ):
            self._start(node_id, node)

    def _held_too_long(self, node: _Node, since_s: float) -> None:
        """The hold timer of the chunks held since ``since_s``: start their job if none did
        since. A timer whose hold already went out in a job (a newer hold began) does
        nothing: that hold has its own timer, and starting it early would split a
        revolution over two jobs again."""
        if node.oldest_submit_s != since_s:
            return
        if node.pending and not node.running and not node.closing:
            self._start(node.node_id, node)

    def break_stream(self, node_id: str) -> None:
        """The node's byte stream ended and a new one begins (``STREAM_BREAK``)."""
        node = self._nodes[node_id]
        if not node.pending:
            node.oldest_submit_s = time.monotonic()
        node.pending.append(STREAM_BREAK)
        if not node.urgent:
            node.urgent, node.urgent_since_s = True, time.monotonic()
        if not node.running:
            self._start(node_id, node)

    def request_state(self, node_id: str) -> None:
        """Ask for the engine's state with the node's next result (its checkpoint); taken on
        the worker between two jobs, so it is always a consistent state."""
        node = self._nodes[node_id]
        node.want_state = True
        if not node.running:
            self._start(node_id, node)

    async def drain(self, node_id: str) -> None:
        """Wait until everything submitted for ``node_id`` so far has been processed."""
        node = self._nodes[node_id]
        node.drainers += 1  # held chunks go at once while someone waits for them
        try:
            if node.pending and not node.running:
                self._start(node_id, node)
            while node.running or node.pending:
                node.idle.clear()
                await node.idle.wait()
        finally:
            node.drainers -= 1

    async def remove_node(self, node_id: str) -> dict[str, Any] | None:
        """Process what is queued, flush the stream's end, detach; returns the final engine
        state (for the checkpoint), or None if the engine failed at the end."""
        node = self._nodes[node_id]
        await self.drain(node_id)
        node.closing = True
        loop = asyncio.get_running_loop()
        try:
            poses, stats = await loop.run_in_executor(self._executor, node.processor.finish)
            state: dict[str, Any] | None = await loop.run_in_executor(
                self._executor, node.processor.checkpoint
            )
        except Exception as exc:  # an engine bug must not stop a disconnect
            log.exception("node %s: engine failed at the end of its stream", node_id)
            self._on_result(JobResult(node_id, [], DecodeStats(), 0, repr(exc), final=True))
            del self._nodes[node_id]
            return None
        self._on_result(JobResult(node_id, poses, stats, 0, final=True))
        del self._nodes[node_id]
        return state

    async def close(self) -> None:
        """Detach every node (flushing each) and stop the workers."""
        for node_id in list(self._nodes):
            await self.remove_node(node_id)
        self._executor.shutdown(wait=True)

    # ------------------------------------------------------------------ jobs

    def _start(self, node_id: str, node: _Node) -> None:
        chunks = list(node.pending)
        node.pending.clear()
        size = sum(len(c[0]) for c in chunks)
        node.stats.pending_bytes = 0
        # A pose's latency counts from the chunk that completed its revolution (the oldest
        # such chunk in the job, so never less); chunks held before it waited by design.
        submitted = node.urgent_since_s if node.urgent else node.oldest_submit_s
        node.urgent = False
        node.running = True
        node.idle.clear()
        want_state, node.want_state = node.want_state, False
        loop = asyncio.get_running_loop()
        fut = loop.run_in_executor(self._executor, _job, node.processor, chunks, want_state)
        fut.add_done_callback(lambda f: self._done(node_id, node, f, size, submitted))

    def _done(
        self, node_id: str, node: _Node, fut: asyncio.Future[Any], size: int, submitted: float
    ) -> None:
        node.running = False
        st = node.stats
        st.jobs += 1
        st.bytes_processed += size
        exc = fut.exception()
        if exc is not None:
            st.failures += 1
            log.error(
                "node %s: engine failed on a job of %d bytes (failure %d): %r; "
                "restarting its engine (new acquisition)",
                node_id,
                size,
                st.failures,
                exc,
                exc_info=exc,
            )
            node.processor = node.factory()
            self._on_result(
                JobResult(node_id, [], DecodeStats(), size, repr(exc), submitted_s=submitted)
            )
        else:
            poses, stats, state = fut.result()
            self._on_result(
                JobResult(node_id, poses, stats, size, state=state, submitted_s=submitted)
            )
        held_long = node.pending and (
            node.stats.pending_bytes >= HOLD_MAX_BYTES
            or time.monotonic() - node.oldest_submit_s >= HOLD_MAX_S
        )
        go = node.urgent or node.want_state or held_long or (node.drainers and node.pending)
        if go and not node.closing:
            self._start(node_id, node)
        elif node.pending and not node.closing:
            pass  # held: the next complete chunk, or the hold timer, starts the job
        else:
            node.idle.set()
