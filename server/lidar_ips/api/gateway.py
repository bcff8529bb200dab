"""The running gateway's parts, built and torn down by the app's lifespan.

One :class:`Gateway` per app (``app.state.gateway``): the database engine and its session
maker, the batched writer, the push hub, the node manager (links, engines, the engine
pool), metrics, and the ticket signing secret. Start order: database (schema checked or
created), writer, node manager; stop order the reverse, so nothing accepted is lost: the
node sockets close (``GOING_AWAY``), every engine finishes what it was given, and the writer
writes every pose it accepted before the database is closed.
"""

from __future__ import annotations

import asyncio
import logging
import os
import socket
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field

from sqlalchemy.ext.asyncio import AsyncEngine, AsyncSession, async_sessionmaker

from lidar_ips import __version__
from lidar_ips.api.metrics import Metrics
from lidar_ips.ingest.link import LinkConfig
from lidar_ips.ingest.sessions import NodeManager
from lidar_ips.push import PushHub
from lidar_ips.settings import Settings, display_database_url
from lidar_ips.storage.database import create_engine, session_maker
from lidar_ips.storage.migrate import prepare
from lidar_ips.storage.repository import purge_measurements
from lidar_ips.storage.writer import BatchedWriter

log = logging.getLogger(__name__)

#: how often old range measurements are purged (s)
RETENTION_INTERVAL_S = 3600.0
#: the node sockets' timer period (s): ACKs due by time, HELLO deadlines, checkpoints, metrics
TICK_S = 0.05


@dataclass
class Gateway:
    settings: Settings
    engine: AsyncEngine
    sessions: async_sessionmaker[AsyncSession]
    writer: BatchedWriter
    hub: PushHub
    nodes: NodeManager
    metrics: Metrics
    secret: bytes
    owner: str
    started_s: float = field(default_factory=time.time)
    node_sockets: dict[str, Callable[[int, str], Awaitable[None]]] = field(default_factory=dict)
    """Per node, how to close its current socket (code, reason): a newer one replaces it."""
    connection_attempts: dict[str, list[float]] = field(default_factory=dict)
    background: list[asyncio.Task[None]] = field(default_factory=list)
    node_ticks: dict[object, Callable[[float], None]] = field(default_factory=dict)
    """Per open node socket, its timer (gateway time, s): one ticker serves them all
    (a sleeping task per socket cost 20 wake-ups a second each)."""

    @classmethod
    async def start(cls, settings: Settings) -> Gateway:
        settings.data_dir.mkdir(parents=True, exist_ok=True)
        engine = create_engine(settings.resolved_database_url)
        try:
            await prepare(engine)
        except BaseException:
            await engine.dispose()
            raise
        sessions = session_maker(engine)
        writer = BatchedWriter(
            sessions,
            batch_size=settings.write_batch_size,
            interval_s=settings.write_interval_s,
            max_poses=settings.write_queue_poses,
            max_measurements=settings.write_queue_measurements,
        )
        writer.start()
        metrics = Metrics()
        hub = PushHub()
        owner = f"{socket.gethostname()}:{os.getpid()}"
        nodes = NodeManager(
            writer,
            hub,
            LinkConfig(max_frame_bytes=settings.limits.max_frame_bytes, decode=False),
            owner=owner,
            workers=settings.worker_count,
            observe_latency=metrics.latency.observe,
            count_pose=lambda q: metrics.poses.labels(quality=q).inc(),
            record_dir=settings.recordings_dir if settings.record_raw_streams else None,
            null_engine=settings.engine == "none",
        )
        gw = cls(
            settings=settings,
            engine=engine,
            sessions=sessions,
            writer=writer,
            hub=hub,
            nodes=nodes,
            metrics=metrics,
            secret=settings.signing_secret(),
            owner=owner,
        )
        gw.background.append(asyncio.create_task(gw._retention_loop()))
        gw.background.append(asyncio.create_task(gw._tick_loop()))
        if settings.engine == "none":
            log.warning("engine = none: poses are stand-ins, not positions (a benchmark aid)")
        log.info(
            "lidar-ips %s gateway %s: database %s",
            __version__,
            owner,
            display_database_url(settings.resolved_database_url),
        )
        return gw

    async def purge_old_measurements(self, now_s: float | None = None) -> int:
        """Delete range measurements older than ``raw_retention_days`` (0: keep forever);
        poses, sessions and revisions are kept. Returns the rows deleted."""
        days = self.settings.raw_retention_days
        if days <= 0:
            return 0
        before_us = int(((time.time() if now_s is None else now_s) - days * 86400) * 1e6)
        async with self.sessions() as db:
            deleted = await purge_measurements(db, before_us)
            await db.commit()
        if deleted:
            log.info("retention: %d range measurements older than %d days deleted", deleted, days)
        return deleted

    async def _retention_loop(self) -> None:
        while True:
            try:
                await self.purge_old_measurements()
            except Exception:  # a failed purge is retried next time; the gateway goes on
                log.exception("retention purge failed")
            await asyncio.sleep(RETENTION_INTERVAL_S)

    async def _tick_loop(self) -> None:
        while True:
            await asyncio.sleep(TICK_S)
            now = time.time()
            for key, tick in list(self.node_ticks.items()):
                try:
                    tick(now)
                except Exception:  # one socket's timer must not stop the others'
                    log.exception("a node socket's timer failed; it is stopped")
                    self.node_ticks.pop(key, None)

    async def stop(self) -> None:
        for task in self.background:
            task.cancel()
        for close in list(self.node_sockets.values()):
            try:
                await close(1001, "gateway shutting down")
            except Exception:  # a socket already gone
                log.debug("closing a node socket at shutdown failed", exc_info=True)
        await self.nodes.close()
        self.hub.close()
        try:
            await self.writer.stop()
        finally:
            await self.engine.dispose()
        log.info(
            "gateway stopped: %d poses written, %d dropped",
            self.writer.stats.poses_written,
            self.writer.stats.poses_dropped,
        )

    def refresh_gauges(self) -> None:
        m = self.metrics
        m.nodes_connected.set(len(self.node_sockets))
        m.engine_queue_bytes.set(self.nodes.pool.queued_bytes)
        m.writer_queue_poses.set(self.writer.queued_poses)
        m.writer_queue_measurements.set(self.writer.queued_measurements)
        m.push_subscribers.set(self.hub.subscribers)
