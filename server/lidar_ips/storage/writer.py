"""Batched writes off the hot path: poses, range measurements and engine checkpoints.

The ingest hands rows to a :class:`BatchedWriter` with plain (non-async) calls that never
wait on the database; one asyncio task writes them in batches, each batch in one
transaction, whenever ``batch_size`` poses are queued or ``interval_s`` has passed.

**What is kept, what is shed** (the queues are bounded, the ingest never waits):

* **Poses** are accepted until ``max_poses`` are queued (the database has been down or
  slower than the ingest for a long time: the default 200,000 is about a minute of 500
  nodes at 6 Hz). Beyond that :meth:`BatchedWriter.add_pose` refuses the pose and returns
  False; the refusal is counted (``poses_dropped``) and logged once per episode. A pose is
  *accepted* when ``add_pose`` returns True, and every accepted pose is written before
  :meth:`BatchedWriter.stop` returns: the ingest acknowledges a node's frame only after the
  poses it produced were accepted, so nothing acknowledged is lost on a clean stop.
* **Range measurements** (several rows per pose) are the bulk of the writes and the least
  needed, so they are shed first: beyond ``max_measurements`` queued rows the new rows are
  dropped and counted (``measurements_dropped``) while their pose is still accepted. The
  measurements of a refused pose are dropped with it.
* **Checkpoints** keep only the newest state per node (a newer one replaces the one
  queued), so they cannot grow beyond the number of nodes and are never dropped.

Errors: a batch that fails for a transient reason (connection lost, database locked) is
kept and retried with a growing pause (0.1 s to 5 s), with the ingest still accepting rows
up to the bounds. A batch a row of which the database refuses (a node deleted meanwhile:
foreign key; a value out of range) is written row by row, each in a savepoint, so only
the refused rows are lost (counted in ``rows_rejected`` and logged).

The writer lives on the event loop thread; engine workers on other threads hand their
results over with ``loop.call_soon_threadsafe``.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from itertools import islice
from typing import Any

import numpy as np
import numpy.typing as npt
from sqlalchemy.exc import DataError, IntegrityError
from sqlalchemy.ext.asyncio import AsyncSession, async_sessionmaker

from lidar_ips.core.poses import PoseRecord
from lidar_ips.errors import StorageError
from lidar_ips.storage.models import Base, PoseRow, RangeMeasurementRow, utcnow
from lidar_ips.storage.repository import checkpoint_upsert, finite_or_none

logger = logging.getLogger(__name__)

MEASUREMENTS_PER_POSE = 16
"""Measurement rows written per pose of a batch at most (a site's references, generously)."""
STOP_ATTEMPTS = 5
"""Tries of the final flush at stop before the writer gives up and reports the loss."""


@dataclass(frozen=True)
class PoseWrite:
    """A ``poses`` row to write (see :class:`lidar_ips.storage.models.PoseRow`)."""

    node_id: int
    site_id: int | None
    t_us: int
    revolution: int
    quality: str
    x_mm: float | None
    y_mm: float | None
    heading_deg: float | None
    sigma_mm: float | None
    cov_xx: float | None
    cov_xy: float | None
    cov_yy: float | None
    residual_rms_mm: float | None
    refs_used: tuple[str, ...]
    node_t_s: float | None = None

    def row(self) -> tuple[Any, ...]:
        """The row's values in the order of :data:`_POSE_FIELDS` (the driver's executemany)."""
        return (
            self.node_id,
            self.site_id,
            self.t_us,
            self.revolution,
            self.quality,
            self.x_mm,
            self.y_mm,
            self.heading_deg,
            self.sigma_mm,
            self.cov_xx,
            self.cov_xy,
            self.cov_yy,
            self.residual_rms_mm,
            # The JSON column's text, as SQLAlchemy's JSON type would have serialised it.
            json.dumps(list(self.refs_used)),
            self.node_t_s,
        )


@dataclass(frozen=True)
class MeasurementWrite:
    """A ``range_measurements`` row (see :class:`lidar_ips.storage.models.RangeMeasurementRow`)."""

    node_id: int
    t_us: int
    ref_id: str
    used: bool
    reason: str | None = None
    detail: str | None = None
    range_mm: float | None = None
    x2_angle_deg: float | None = None
    sigma_mm: float | None = None
    residual_mm: float | None = None
    n_samples: int | None = None

    def row(self) -> tuple[Any, ...]:
        """The row's values in the order of :data:`_MEASUREMENT_FIELDS`."""
        return (
            self.node_id,
            self.t_us,
            self.ref_id,
            self.used,
            self.reason,
            self.detail,
            self.range_mm,
            self.x2_angle_deg,
            self.sigma_mm,
            self.residual_mm,
            self.n_samples,
        )


_POSE_FIELDS = tuple(f.name for f in fields(PoseWrite))
_MEASUREMENT_FIELDS = tuple(f.name for f in fields(MeasurementWrite))
_POSES = Base.metadata.tables[PoseRow.__tablename__]
_MEASUREMENTS = Base.metadata.tables[RangeMeasurementRow.__tablename__]


def _placeholders(paramstyle: str, n: int) -> str:
    if paramstyle == "qmark":
        return ", ".join("?" * n)
    if paramstyle == "numeric_dollar":
        return ", ".join(f"${i + 1}" for i in range(n))
    if paramstyle in ("format", "pyformat"):
        return ", ".join(["%s"] * n)
    raise StorageError(f"unsupported DBAPI paramstyle {paramstyle!r}")


def _insert_sql(table: str, columns: Sequence[str], paramstyle: str) -> str:
    return (
        f"INSERT INTO {table} ({', '.join(columns)}) "
        f"VALUES ({_placeholders(paramstyle, len(columns))})"
    )


@dataclass(frozen=True)
class CheckpointWrite:
    """An engine state to store for a node (``PositioningEngine.to_state``)."""

    node_id: int
    state: Mapping[str, Any]
    revolution: int
    t_us: int
    owner: str
    calibration_id: int | None = None

    def row(self) -> dict[str, Any]:
        return {
            "node_id": self.node_id,
            "state": dict(self.state),
            "state_version": int(self.state.get("version", 0)),
            "revolution": self.revolution,
            "t_us": self.t_us,
            "calibration_id": self.calibration_id,
            "owner": self.owner,
            "saved_at": utcnow(),
        }


def rows_from_pose(
    record: PoseRecord,
    *,
    node_id: int,
    site_id: int | None,
    t_us: int,
    ref_ids: Sequence[str],
    ref_xy: npt.ArrayLike,
) -> tuple[PoseWrite, list[MeasurementWrite]]:
    """The rows of one engine pose: the pose and one measurement per reference it reports.

    ``t_us``: the pose's gateway time (µs since the epoch, from the node clock mapping);
    ``ref_ids``/``ref_xy``: (n_refs,) ids and (n_refs, 2) mm coordinates of the site's
    references in engine order (the engine's current ones, so residuals match its model).
    A fused reference gets its raw range and X2 angle and ``residual_mm = range - |pose -
    ref|`` (NaN-free; NULL without a fix); one not fused gets its reason. NaN becomes NULL.
    """
    cov = np.asarray(record.cov, dtype=np.float64)
    pose = PoseWrite(
        node_id=node_id,
        site_id=site_id,
        t_us=t_us,
        revolution=int(record.revolution),
        quality=record.quality,
        x_mm=finite_or_none(record.x_mm),
        y_mm=finite_or_none(record.y_mm),
        heading_deg=finite_or_none(record.heading_deg),
        sigma_mm=finite_or_none(record.sigma_mm),
        cov_xx=finite_or_none(float(cov[0, 0])),
        cov_xy=finite_or_none(float(cov[0, 1])),
        cov_yy=finite_or_none(float(cov[1, 1])),
        residual_rms_mm=finite_or_none(record.residual_rms_mm),
        refs_used=tuple(record.refs_used),
        node_t_s=finite_or_none(record.t_s),
    )
    xy = np.asarray(ref_xy, dtype=np.float64).reshape(-1, 2)
    observed = {o.ref_index: o for o in record.observations}
    statuses = {s.ref_index: s for s in record.statuses}
    measurements = []
    for index in sorted(set(observed) | set(statuses)):
        obs = observed.get(index)
        status = statuses.get(index)
        used = obs is not None if status is None else status.used
        residual = None
        if obs is not None and record.has_fix:
            predicted = math.hypot(record.x_mm - xy[index, 0], record.y_mm - xy[index, 1])
            residual = finite_or_none(obs.range_mm - predicted)
        reason = None if status is None or status.reason is None else str(status.reason)
        measurements.append(
            MeasurementWrite(
                node_id=node_id,
                t_us=t_us,
                ref_id=ref_ids[index],
                used=used,
                reason=reason,
                detail=(status.detail[:256] or None) if status is not None else None,
                range_mm=None if obs is None else finite_or_none(obs.range_mm),
                x2_angle_deg=None if obs is None else finite_or_none(obs.x2_angle_deg),
                sigma_mm=None if obs is None else finite_or_none(obs.sigma_mm),
                residual_mm=residual,
                n_samples=None if obs is None else int(obs.n_samples),
            )
        )
    return pose, measurements


@dataclass
class WriterStats:
    """Counters since the writer started (exported as metrics by the gateway)."""

    poses_written: int = 0
    measurements_written: int = 0
    checkpoints_written: int = 0
    poses_dropped: int = 0
    measurements_dropped: int = 0
    rows_rejected: int = 0
    batches: int = 0
    batch_errors: int = 0
    lost_at_stop: int = 0
    last_error: str = field(default="")


class BatchedWriter:
    """Queues rows and writes them in batches on its own task (module docstring: policy).

    ``start()`` on the event loop, ``add_*`` from it without awaiting, ``await stop()`` at
    shutdown (writes everything accepted; :class:`StorageError` if the database refused it
    to the end).
    """

    def __init__(
        self,
        sessions: async_sessionmaker[AsyncSession],
        *,
        batch_size: int = 500,
        interval_s: float = 0.25,
        max_poses: int = 200_000,
        max_measurements: int = 200_000,
    ) -> None:
        if batch_size < 1 or interval_s <= 0 or max_poses < 1 or max_measurements < 1:
            raise StorageError("writer bounds must be positive")
        self._sessions = sessions
        self.batch_size = batch_size
        self.interval_s = interval_s
        self.max_poses = max_poses
        self.max_measurements = max_measurements
        self.stats = WriterStats()
        self._poses: deque[PoseWrite] = deque()
        self._measurements: deque[MeasurementWrite] = deque()
        self._checkpoints: dict[int, CheckpointWrite] = {}
        # Sequence numbers of accepted rows (in) and written-or-settled rows (out): a flush
        # waits for out to reach what in was when it was called.
        self._poses_in = self._poses_out = 0
        self._meas_in = self._meas_out = 0
        self._cp_in = self._cp_out = 0
        self._wake = asyncio.Event()
        self._progress = asyncio.Condition()
        self._task: asyncio.Task[None] | None = None
        self._stopping = False
        self._shedding = False
        self._flush_wanted = 0

    # ------------------------------------------------------------------ hot path

    @property
    def queued_poses(self) -> int:
        return len(self._poses)

    @property
    def queued_measurements(self) -> int:
        return len(self._measurements)

    def add_pose(self, pose: PoseWrite, measurements: Sequence[MeasurementWrite] = ()) -> bool:
        """Queue a pose and its measurements; False when the pose was refused (queue full)."""
        if self._stopping:
            raise StorageError("the writer is stopping: no new rows")
        if len(self._poses) >= self.max_poses:
            self.stats.poses_dropped += 1
            self.stats.measurements_dropped += len(measurements)
            if not self._shedding:
                self._shedding = True
                logger.warning(
                    "database writes behind: %d poses queued, refusing new poses (%s)",
                    len(self._poses),
                    self.stats.last_error or "no error, just slow",
                )
            return False
        self._shedding = False
        self._poses.append(pose)
        self._poses_in += 1
        room = self.max_measurements - len(self._measurements)
        if len(measurements) > room:
            self.stats.measurements_dropped += len(measurements) - max(room, 0)
            measurements = measurements[: max(room, 0)]
        self._measurements.extend(measurements)
        self._meas_in += len(measurements)
        if len(self._poses) >= self.batch_size:
            self._wake.set()
        return True

    def add_checkpoint(self, checkpoint: CheckpointWrite) -> None:
        """Queue a node's engine state, replacing one of that node still queued."""
        if self._stopping:
            raise StorageError("the writer is stopping: no new rows")
        self._checkpoints[checkpoint.node_id] = checkpoint
        self._cp_in += 1

    # ------------------------------------------------------------------ control

    def start(self) -> None:
        if self._task is not None:
            raise StorageError("the writer is started already")
        self._task = asyncio.create_task(self._run(), name="lidar-ips-writer")

    async def flush(self) -> None:
        """Wait until every row accepted before this call is written (or rejected)."""
        if self._task is None or self._task.done():
            raise StorageError("the writer is not running")
        target = (self._poses_in, self._meas_in, self._cp_in)
        self._flush_wanted += 1
        self._wake.set()
        try:
            async with self._progress:
                await self._progress.wait_for(lambda: self._reached(target) or self._ended())
        finally:
            self._flush_wanted -= 1

    def _reached(self, target: tuple[int, int, int]) -> bool:
        return (
            self._poses_out >= target[0]
            and self._meas_out >= target[1]
            and self._cp_out >= target[2]
        )

    def _ended(self) -> bool:
        return self._task is None or self._task.done()

    def _has_rows(self) -> bool:
        return bool(self._poses or self._measurements or self._checkpoints)

    async def stop(self) -> None:
        """Write everything accepted, then end the task; idempotent.

        Raises :class:`StorageError` when the final writes failed ``STOP_ATTEMPTS`` times
        (the rows are counted in ``stats.lost_at_stop``).
        """
        if self._task is None:
            return
        self._stopping = True
        self._wake.set()
        task, self._task = self._task, None
        await task
        if self.stats.lost_at_stop:
            raise StorageError(
                f"{self.stats.lost_at_stop} rows could not be written at stop: "
                f"{self.stats.last_error}"
            )

    # ------------------------------------------------------------------ task

    async def _run(self) -> None:
        failures = 0
        while True:
            if not self._stopping and not (self._flush_wanted and self._has_rows()):
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._wake.wait(), timeout=self.interval_s)
            self._wake.clear()
            while self._has_rows():
                if await self._write_batch():
                    failures = 0
                    continue
                failures += 1
                if self._stopping and failures >= STOP_ATTEMPTS:
                    lost = len(self._poses) + len(self._measurements) + len(self._checkpoints)
                    self.stats.lost_at_stop = lost
                    logger.error("giving up %d rows at stop: %s", lost, self.stats.last_error)
                    self._poses.clear()
                    self._measurements.clear()
                    self._checkpoints.clear()
                    break
                await asyncio.sleep(min(0.1 * 2 ** (failures - 1), 5.0))
                if not self._stopping and len(self._poses) < self.batch_size:
                    break  # back to waiting: the interval paces retries of small batches
            async with self._progress:
                self._progress.notify_all()
            if self._stopping and not self._has_rows():
                return

    async def _write_batch(self) -> bool:
        poses = list(islice(self._poses, self.batch_size))
        measurements = list(islice(self._measurements, self.batch_size * MEASUREMENTS_PER_POSE))
        checkpoints = dict(self._checkpoints)
        cp_seen = self._cp_in
        try:
            async with self._sessions() as session, session.begin():
                await self._insert(session, poses, measurements, checkpoints)
        except (IntegrityError, DataError) as exc:
            self.stats.last_error = _short_error(exc)
            logger.warning("a batch was refused, writing it row by row: %s", _short_error(exc))
            await self._write_rows(poses, measurements, checkpoints)
        except Exception as exc:  # connection, lock, timeout: keep the rows, retry
            self.stats.batch_errors += 1
            self.stats.last_error = _short_error(exc)
            logger.warning("database write failed, will retry: %s", _short_error(exc))
            return False
        else:
            self.stats.poses_written += len(poses)
            self.stats.measurements_written += len(measurements)
            self.stats.checkpoints_written += len(checkpoints)
        self.stats.batches += 1
        self._settle(len(poses), len(measurements), checkpoints, cp_seen)
        async with self._progress:
            self._progress.notify_all()
        return True

    @staticmethod
    async def _insert(
        session: AsyncSession,
        poses: Sequence[PoseWrite],
        measurements: Sequence[MeasurementWrite],
        checkpoints: Mapping[int, CheckpointWrite],
    ) -> None:
        # Poses and measurements are the bulk of the gateway's writes (500 nodes at 6 Hz:
        # 3,000 poses and ~10,000 measurements a second). They go as plain tuples to the
        # driver's executemany (SQLAlchemy's exec_driver_sql: no statement compilation and
        # no per-row parameter processing, which cost ~100 us a pose on the event loop and
        # held PostgreSQL at 2,900 poses/s); the rows carry no Python-side defaults, and
        # errors are still wrapped in SQLAlchemy's exceptions (the row-by-row retry below).
        conn = await session.connection()
        style = conn.dialect.paramstyle
        if checkpoints:
            rows = [c.row() for c in checkpoints.values()]
            await session.execute(checkpoint_upsert(session, rows))
        if poses:
            await conn.exec_driver_sql(
                _insert_sql(_POSES.name, _POSE_FIELDS, style), [p.row() for p in poses]
            )
        if measurements:
            await conn.exec_driver_sql(
                _insert_sql(_MEASUREMENTS.name, _MEASUREMENT_FIELDS, style),
                [m.row() for m in measurements],
            )

    async def _write_rows(
        self,
        poses: Sequence[PoseWrite],
        measurements: Sequence[MeasurementWrite],
        checkpoints: Mapping[int, CheckpointWrite],
    ) -> None:
        items: list[tuple[str, Any]] = [("pose", p) for p in poses]
        items += [("measurement", m) for m in measurements]
        items += [("checkpoint", c) for c in checkpoints.values()]
        async with self._sessions() as session, session.begin():
            for kind, item in items:
                try:
                    async with session.begin_nested():
                        await self._insert(
                            session,
                            [item] if kind == "pose" else [],
                            [item] if kind == "measurement" else [],
                            {item.node_id: item} if kind == "checkpoint" else {},
                        )
                except (IntegrityError, DataError) as exc:
                    self.stats.rows_rejected += 1
                    logger.warning(
                        "%s of node %d refused by the database: %s",
                        kind,
                        item.node_id,
                        _short_error(exc),
                    )
                    continue
                if kind == "pose":
                    self.stats.poses_written += 1
                elif kind == "measurement":
                    self.stats.measurements_written += 1
                else:
                    self.stats.checkpoints_written += 1

    def _settle(
        self, n_poses: int, n_meas: int, checkpoints: Mapping[int, CheckpointWrite], cp_seen: int
    ) -> None:
        for _ in range(n_poses):
            self._poses.popleft()
        for _ in range(n_meas):
            self._measurements.popleft()
        self._poses_out += n_poses
        self._meas_out += n_meas
        for node_id, written in checkpoints.items():
            # A newer state queued while this batch was written stays for the next one.
            if self._checkpoints.get(node_id) is written:
                del self._checkpoints[node_id]
        # The batch took every checkpoint queued up to cp_seen: each is written now.
        self._cp_out = max(self._cp_out, cp_seen)


def _short_error(exc: BaseException) -> str:
    text = str(getattr(exc, "orig", None) or exc).splitlines()[0] if str(exc) else repr(exc)
    return f"{type(exc).__name__}: {text[:200]}"
