"""One connected node on the gateway: its link, its engine, and where its poses go.

A :class:`NodeSession` is made when a node's stream socket authenticates and lives until
the node's last connection closes. The socket handler hands it every message
(:meth:`NodeSession.receive`) and a timer tick (:meth:`NodeSession.poll`), and sends back
what they return. Everything else happens here, on the event loop, in O(1) per frame:

- **Protocol.** A :class:`~lidar_ips.ingest.link.GatewayLink` (acks, duplicates, gaps, bad
  frames, the node clock fit). Bad frames are logged with node, sequence and first bytes.
- **Engine.** Each delivered frame's X2 bytes go to the node's engine on the
  :class:`~lidar_ips.ingest.engine_pool.EnginePool` (decoding included: nothing heavy on
  the loop). The engine runs on one continuous *engine time*: the node's clock plus a
  per-stream offset, so a node that reboots (a new ``boot_id``, its clock back at zero)
  continues its timeline, where the gateway's gap between the streams says it should.
- **Poses.** Each pose's engine time is mapped back to its stream's node clock and then to
  gateway time with that stream's clock fit; it is published on the push hub (within a
  millisecond of the engine returning it) and queued for the database writer with its
  range measurements.
- **Checkpoints.** Every ``checkpoint_interval_s`` (and at the end) the engine's state, the
  link's resume point and the time base are queued for the database, so a restarted
  gateway resumes the node without a new acquisition.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import numpy.typing as npt

from lidar_ips.core.calibration import Calibration
from lidar_ips.core.capture import encode_record
from lidar_ips.core.engine import PositioningEngine
from lidar_ips.core.poses import PoseRecord
from lidar_ips.core.site import Site
from lidar_ips.errors import EstimationError
from lidar_ips.ingest.clock import ClockFit
from lidar_ips.ingest.engine_pool import (
    NULL_ENGINE_STATE,
    EnginePool,
    JobResult,
    NodeProcessor,
    NullProcessor,
)
from lidar_ips.ingest.link import GatewayLink, LinkConfig, LinkEvents
from lidar_ips.push import PushHub
from lidar_ips.storage.writer import BatchedWriter, CheckpointWrite, rows_from_pose

log = logging.getLogger(__name__)

#: checkpoint layout version (the engine's own state has its own)
CHECKPOINT_VERSION = 1


@dataclass(frozen=True)
class NodeContext:
    """What the database says about a node when it connects."""

    node_pk: int
    name: str
    site_id: int
    site: Site
    calibration: Calibration | None
    calibration_id: int | None
    checkpoint: dict[str, Any] | None = None


@dataclass
class _Stream:
    """One boot of the node: engine time = its node clock + ``offset_us``."""

    boot_id: int
    offset_us: int
    start_engine_us: int
    fit: ClockFit | None = None


def iso_utc(t_s: float) -> str:
    """Seconds since the epoch as ``2026-12-20T10:00:00.123Z`` (the push format)."""
    dt = datetime.fromtimestamp(t_s, tz=UTC)
    return dt.strftime("%Y-%m-%dT%H:%M:%S.") + f"{dt.microsecond // 1000:03d}Z"


def _finite(v: float) -> float | None:
    return v if math.isfinite(v) else None


@dataclass
class NodeSession:
    """One node's live state on the gateway (module docstring)."""

    ctx: NodeContext
    pool: EnginePool
    writer: BatchedWriter
    hub: PushHub
    link_config: LinkConfig
    owner: str
    checkpoint_interval_s: float = 30.0
    observe_latency: Callable[[float], None] | None = None
    count_pose: Callable[[str], None] | None = None
    record_dir: Path | None = None
    """Record each stream's X2 bytes to ``record_dir/NODE-TIME-BOOT.x2t`` (for ``locate``)."""
    null_engine: bool = False
    """The ``engine = "none"`` setting: a :class:`NullProcessor` instead of the engine."""
    link: GatewayLink = field(init=False)
    poses_published: int = 0
    poses_refused: int = 0
    engine_failures: int = 0
    last_pose: dict[str, Any] | None = None
    _streams: list[_Stream] = field(default_factory=list)
    _last_engine_us: int = 0
    _last_gateway_s: float = 0.0
    _last_pose_s: float = 0.0
    _next_checkpoint_s: float = 0.0
    _ref_ids: tuple[str, ...] = ()
    _ref_xy: npt.NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 2)))
    _recording: BinaryIO | None = None
    _recording_boot: int | None = None
    _recording_t0: int = 0

    def __post_init__(self) -> None:
        cp = self.ctx.checkpoint or {}
        link_state = cp.get("link") if cp.get("version") == CHECKPOINT_VERSION else None
        self.link = GatewayLink(self.ctx.name, self.link_config, state=link_state)
        if link_state is not None:
            tb = cp.get("timebase") or {}
            self._last_engine_us = int(tb.get("last_engine_us", 0))
            self._last_gateway_s = float(tb.get("last_gateway_s", 0.0))
            self._last_pose_s = float(tb.get("last_pose_s", 0.0))
            if self.link.boot_id is not None and "offset_us" in tb:
                self._streams.append(
                    _Stream(self.link.boot_id, int(tb["offset_us"]), self._last_engine_us)
                )
        site = self.ctx.site
        self._ref_ids = tuple(r.id for r in site.reference_points)
        cal = self.ctx.calibration
        self._ref_xy = cal.ref_xy() if cal is not None else site.ref_xy()
        self.pool.add_node(self.ctx.name, self._processor_factory(cp.get("engine")))
        self._next_checkpoint_s = time.monotonic() + self.checkpoint_interval_s

    # ------------------------------------------------------------------ engine

    def _processor_factory(self, state: dict[str, Any] | None) -> Callable[[], NodeProcessor]:
        site, cal, name = self.ctx.site, self.ctx.calibration, self.ctx.name
        first = [state]
        if self.null_engine:
            ids, xy = self._ref_ids, self._ref_xy
            return lambda: NullProcessor(ids, xy)

        def make() -> NodeProcessor:
            saved, first[0] = first[0], None  # a restart after a failure starts afresh
            if saved is not None and NULL_ENGINE_STATE in saved:
                saved = None  # left by a benchmark's stand-in: nothing to resume
            if saved is not None:
                try:
                    return NodeProcessor(PositioningEngine.from_state(saved, site, cal))
                except EstimationError as exc:
                    log.warning("node %s: checkpoint not usable (%s); acquiring anew", name, exc)
            return NodeProcessor(PositioningEngine(site, name, cal))

        return make

    # ------------------------------------------------------------------ socket

    def connected(self, now_s: float) -> None:
        self.link.connected(now_s)

    def disconnected(self) -> None:
        self.link.disconnected()

    def poll(self, now_s: float) -> LinkEvents:
        ev = self.link.poll(now_s)
        if time.monotonic() >= self._next_checkpoint_s:
            self._next_checkpoint_s = time.monotonic() + self.checkpoint_interval_s
            self.pool.request_state(self.ctx.name)
        return ev

    def receive(self, data: bytes, now_s: float) -> LinkEvents:
        """One binary message from the node, arrived at gateway time ``now_s``."""
        ev = self.link.receive(data, now_s)
        for bad in ev.bad:
            if bad.report:
                log.warning("%s", bad.describe())
        for gap in ev.gaps:
            log.warning(
                "node %s: frames %d..%d of stream %08x never came (%d lost in the node's ring)",
                self.ctx.name,
                gap.first_seq,
                gap.last_seq,
                gap.boot_id,
                gap.frames,
            )
        for d in ev.deliveries:
            stream = self._stream_for(d.boot_id, d.frame.node_clock_us, d.gateway_time_s)
            engine_us = d.frame.node_clock_us + stream.offset_us
            self._last_engine_us = max(self._last_engine_us, engine_us)
            self._last_gateway_s = d.gateway_time_s
            self.pool.submit(self.ctx.name, d.frame.payload, engine_us, complete=d.ring_start)
            if self.record_dir is not None:
                self._record(d.boot_id, d.frame.node_clock_us, d.frame.payload)
        if ev.deliveries and self._streams:
            self._streams[-1].fit = self.link.clock.fit
        return ev

    def _record(self, boot_id: int, node_us: int, payload: bytes) -> None:
        """Append a frame to the stream's recording (one ``.x2t`` per stream, times from
        its first frame); a buffered write on the loop, flushed per 64 KiB."""
        if self._recording is None or self._recording_boot != boot_id:
            self._close_recording()
            assert self.record_dir is not None
            self.record_dir.mkdir(parents=True, exist_ok=True)
            stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
            path = self.record_dir / f"{self.ctx.name}-{stamp}-{boot_id:08x}.x2t"
            try:
                self._recording = path.open("ab", buffering=64 * 1024)
            except OSError as exc:
                log.error(
                    "node %s: cannot record to %s (%s); not recording", self.ctx.name, path, exc
                )
                self.record_dir = None
                return
            self._recording_boot, self._recording_t0 = boot_id, node_us
            log.info("node %s: recording its stream to %s", self.ctx.name, path)
        try:
            self._recording.write(encode_record(max(node_us - self._recording_t0, 0), payload))
        except OSError as exc:  # a full disk must not stop positioning
            log.error("node %s: recording failed (%s); not recording", self.ctx.name, exc)
            self._close_recording()
            self.record_dir = None

    def _close_recording(self) -> None:
        if self._recording is not None:
            with contextlib.suppress(OSError):
                self._recording.close()
            self._recording = None

    def _stream_for(self, boot_id: int, node_us: int, gateway_s: float) -> _Stream:
        if self._streams and self._streams[-1].boot_id == boot_id:
            return self._streams[-1]
        if not self._streams:
            # The first stream since the gateway knew this node: engine time = node time.
            offset = 0
        else:
            # A reboot: continue the timeline by the gateway's gap since the last frame.
            gap_us = max(int((gateway_s - self._last_gateway_s) * 1e6), 1)
            offset = self._last_engine_us + gap_us - node_us
            self.pool.break_stream(self.ctx.name)
            log.info(
                "node %s: new stream %08x (a reboot or a new node clock)", self.ctx.name, boot_id
            )
        stream = _Stream(boot_id, offset, node_us + offset)
        self._streams.append(stream)
        del self._streams[:-8]  # poses of older streams than that are long out
        return stream

    # ------------------------------------------------------------------ results

    def gateway_time_s(self, engine_t_s: float) -> float:
        """Gateway time (s since the epoch) of an engine time, by the stream it falls in."""
        engine_us = engine_t_s * 1e6
        for stream in reversed(self._streams):
            if engine_us >= stream.start_engine_us or stream is self._streams[0]:
                fit = stream.fit if stream.fit is not None else self.link.clock.fit
                node_s = (engine_us - stream.offset_us) * 1e-6
                return fit.to_gateway(node_s) if fit is not None else time.time()
        return time.time()

    def on_result(self, res: JobResult) -> None:
        """Poses of an engine job (on the event loop): publish, store, count."""
        if res.error is not None:
            self.engine_failures += 1
        now_mono = time.monotonic()
        for rec in res.poses:
            # A node's poses never go back in time, even while its clock fit is young and
            # moving (a refit can shift the mapping by the latency it learns).
            t_s = max(self.gateway_time_s(rec.t_s), self._last_pose_s + 1e-6)
            self._last_pose_s = t_s
            msg = self._message(rec, t_s)
            self.hub.publish(msg)
            self.last_pose = msg
            self.poses_published += 1
            if self.count_pose is not None:
                self.count_pose(rec.quality)
            pose, measurements = rows_from_pose(
                rec,
                node_id=self.ctx.node_pk,
                site_id=self.ctx.site_id,
                t_us=round(t_s * 1e6),
                ref_ids=self._ref_ids,
                ref_xy=self._ref_xy,
            )
            if not self.writer.add_pose(pose, measurements):
                self.poses_refused += 1
        if res.poses and self.observe_latency is not None and res.submitted_s:
            self.observe_latency(now_mono - res.submitted_s)
        if res.state is not None:
            self._checkpoint(res.state, res.poses)

    def _checkpoint(self, engine_state: dict[str, Any], poses: list[PoseRecord]) -> None:
        stream = self._streams[-1] if self._streams else None
        state = {
            "version": CHECKPOINT_VERSION,
            "engine": engine_state,
            "link": self.link.to_state(),
            "timebase": {
                "last_engine_us": self._last_engine_us,
                "last_gateway_s": self._last_gateway_s,
                "last_pose_s": self._last_pose_s,
                **({"offset_us": stream.offset_us} if stream is not None else {}),
            },
        }
        self.writer.add_checkpoint(
            CheckpointWrite(
                node_id=self.ctx.node_pk,
                state=state,
                revolution=int(engine_state.get("revolutions", 0)),
                t_us=int(self._last_gateway_s * 1e6),
                owner=self.owner,
                calibration_id=self.ctx.calibration_id,
            )
        )

    def _message(self, rec: PoseRecord, t_s: float) -> dict[str, Any]:
        cov = np.asarray(rec.cov, dtype=np.float64)
        fix = rec.has_fix
        return {
            "type": "pose",
            "node": self.ctx.name,
            "site": self.ctx.site.name,
            "t": iso_utc(t_s),
            "x_mm": _finite(round(rec.x_mm, 2)) if fix else None,
            "y_mm": _finite(round(rec.y_mm, 2)) if fix else None,
            "heading_deg": _finite(round(rec.heading_deg, 3)),
            "sigma_mm": _finite(round(rec.sigma_mm, 2)) if fix else None,
            "cov_mm2": [_finite(round(float(v), 3)) for v in (cov[0, 0], cov[0, 1], cov[1, 1])]
            if fix
            else None,
            "refs_used": list(rec.refs_used),
            "residual_rms_mm": _finite(round(rec.residual_rms_mm, 2)) if fix else None,
            "quality": rec.quality,
            "revolution": int(rec.revolution),
        }

    def status_message(self, state: str, **extra: Any) -> dict[str, Any]:
        """The ``node_status`` push message: connection state, counters, the node's STATUS."""
        c = self.link.counters
        st = self.link.last_status
        msg: dict[str, Any] = {
            "type": "node_status",
            "node": self.ctx.name,
            "site": self.ctx.site.name,
            "state": state,
            "frames": c.frames,
            "duplicates": c.duplicates,
            "frames_lost": c.frames_lost,
            "bad_frames": c.bad_frames,
            "poses": self.poses_published,
            **extra,
        }
        if st is not None:
            msg.update(
                firmware=st.firmware_version,
                rssi_dbm=st.rssi_dbm,
                uptime_s=st.uptime_s,
                free_heap_bytes=st.free_heap_bytes,
                uart_overruns=st.uart_overruns,
                scan_hz=st.scan_freq_centihz / 100 if st.scan_freq_centihz else None,
            )
        return msg

    async def close(self) -> dict[str, Any] | None:
        """The node is gone: finish its engine, queue the last checkpoint."""
        self._close_recording()
        state = await self.pool.remove_node(self.ctx.name)
        if state is not None:
            self._checkpoint(state, [])
        return state


class NodeManager:
    """Every node session of one gateway process, and the engine pool they share.

    The pool's results arrive here and go to their session. A node connecting again while
    its session lives (a reconnect, or a second socket of the same node) keeps its session;
    the socket handler closes the older socket (``REPLACED``).
    """

    def __init__(
        self,
        writer: BatchedWriter,
        hub: PushHub,
        link_config: LinkConfig,
        *,
        owner: str,
        workers: int,
        max_pending_bytes: int = 256 * 1024,
        checkpoint_interval_s: float = 30.0,
        observe_latency: Callable[[float], None] | None = None,
        count_pose: Callable[[str], None] | None = None,
        record_dir: Path | None = None,
        null_engine: bool = False,
    ) -> None:
        self.record_dir = record_dir
        self.writer = writer
        self.null_engine = null_engine
        self.hub = hub
        self.link_config = link_config
        self.owner = owner
        self.checkpoint_interval_s = checkpoint_interval_s
        self._observe_latency = observe_latency
        self._count_pose = count_pose
        self.pool = EnginePool(
            self._on_result, workers=workers, max_pending_bytes=max_pending_bytes
        )
        self.sessions: dict[str, NodeSession] = {}
        self.sockets: dict[str, object] = {}
        """The socket currently owning each node (the handler's own token)."""
        self.pending_end: dict[str, asyncio.Task[None]] = {}
        """Sessions whose node went away, ending unless it reconnects in time."""

    def _on_result(self, res: JobResult) -> None:
        session = self.sessions.get(res.node_id)
        if session is not None:
            session.on_result(res)

    def session(self, ctx: NodeContext) -> NodeSession:
        """The live session of ``ctx.name``, made if there is none."""
        existing = self.sessions.get(ctx.name)
        if existing is not None:
            return existing
        s = NodeSession(
            ctx,
            self.pool,
            self.writer,
            self.hub,
            self.link_config,
            self.owner,
            checkpoint_interval_s=self.checkpoint_interval_s,
            observe_latency=self._observe_latency,
            count_pose=self._count_pose,
            record_dir=self.record_dir,
            null_engine=self.null_engine,
        )
        self.sessions[ctx.name] = s
        return s

    async def end(self, name: str) -> None:
        """Close ``name``'s session (its last socket closed)."""
        s = self.sessions.get(name)
        if s is None:
            return
        await s.close()
        del self.sessions[name]
        self.sockets.pop(name, None)

    def end_later(self, name: str, delay_s: float) -> None:
        """End ``name``'s session in ``delay_s`` unless a socket of it opens meanwhile."""

        async def later() -> None:
            await asyncio.sleep(delay_s)
            self.pending_end.pop(name, None)
            if name not in self.sockets:
                await self.end(name)

        old = self.pending_end.pop(name, None)
        if old is not None:
            old.cancel()
        self.pending_end[name] = asyncio.get_running_loop().create_task(later())

    async def close(self) -> None:
        for task in self.pending_end.values():
            task.cancel()
        self.pending_end.clear()
        for name in list(self.sessions):
            await self.end(name)
        await self.pool.close()
