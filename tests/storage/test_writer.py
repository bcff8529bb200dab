"""The batched writer: flush on stop, batching, the drop policy, refused rows, retries."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from _storage_db import Sessions, run_db
from sqlalchemy import func, select

from lidar_ips.core.observations import RangeObservation, ReferenceStatus, RejectReason
from lidar_ips.core.poses import PoseRecord
from lidar_ips.errors import StorageError
from lidar_ips.storage import migrate
from lidar_ips.storage import repository as repo
from lidar_ips.storage.models import EngineCheckpointRow, PoseRow, RangeMeasurementRow
from lidar_ips.storage.writer import (
    BatchedWriter,
    CheckpointWrite,
    MeasurementWrite,
    PoseWrite,
    rows_from_pose,
)


def _pose(node_id: int, i: int) -> PoseWrite:
    return PoseWrite(
        node_id=node_id,
        site_id=None,
        t_us=1_000_000 * i,
        revolution=i,
        quality="ok",
        x_mm=float(i),
        y_mm=1.0,
        heading_deg=0.0,
        sigma_mm=2.0,
        cov_xx=4.0,
        cov_xy=0.0,
        cov_yy=4.0,
        residual_rms_mm=1.0,
        refs_used=("A", "B"),
        node_t_s=0.1 * i,
    )


def _meas(node_id: int, i: int, ref: str) -> MeasurementWrite:
    return MeasurementWrite(
        node_id=node_id, t_us=1_000_000 * i, ref_id=ref, used=True, range_mm=1000.0 + i
    )


async def _count(sessions: Sessions, model: type) -> int:
    async with sessions() as s:
        return int(await s.scalar(select(func.count()).select_from(model)) or 0)


async def _node(sessions: Sessions, name: str = "cart-1") -> int:
    async with sessions() as s, s.begin():
        return (await repo.register_node(s, name, "h")).id


def test_stop_writes_everything_accepted(database_url: str) -> None:
    async def body(sessions: Sessions) -> None:
        node = await _node(sessions)
        # A long interval and a large batch: nothing is written before stop() unless the
        # stop flushes it.
        writer = BatchedWriter(sessions, batch_size=10_000, interval_s=60.0)
        writer.start()
        for i in range(1234):
            assert writer.add_pose(_pose(node, i), [_meas(node, i, "A"), _meas(node, i, "B")])
        writer.add_checkpoint(CheckpointWrite(node, {"version": 1, "n": 1}, 1, 1, "gw"))
        writer.add_checkpoint(CheckpointWrite(node, {"version": 1, "n": 2}, 2, 2, "gw"))
        await writer.stop()
        assert await _count(sessions, PoseRow) == 1234
        assert await _count(sessions, RangeMeasurementRow) == 2468
        async with sessions() as s:
            cp = await repo.load_checkpoint(s, node)
            assert cp is not None and cp.state == {"version": 1, "n": 2}
        assert writer.stats.poses_written == 1234 and writer.stats.poses_dropped == 0
        with pytest.raises(StorageError, match="stopping"):
            writer.add_pose(_pose(node, 0))
        await writer.stop()  # idempotent

    run_db(database_url, body)


def test_flush_writes_in_batches_of_the_configured_size(database_url: str) -> None:
    async def body(sessions: Sessions) -> None:
        node = await _node(sessions)
        writer = BatchedWriter(sessions, batch_size=10, interval_s=60.0)
        writer.start()
        for i in range(25):
            writer.add_pose(_pose(node, i))
        await writer.flush()
        assert await _count(sessions, PoseRow) == 25
        assert writer.stats.batches == 3
        await writer.flush()  # nothing queued: returns at once
        async with sessions() as s:
            (latest,) = await repo.latest_poses(s)
            assert latest.revolution == 24 and latest.refs_used == ["A", "B"]
        await writer.stop()

    run_db(database_url, body)


def test_full_queues_shed_measurements_first_and_refuse_poses_last(database_url: str) -> None:
    async def body(sessions: Sessions) -> None:
        node = await _node(sessions)
        writer = BatchedWriter(sessions, max_poses=5, max_measurements=3)
        # Not started: the database is "behind", the queues fill.
        accepted = [
            writer.add_pose(_pose(node, i), [_meas(node, i, "A"), _meas(node, i, "B")])
            for i in range(7)
        ]
        assert accepted == [True] * 5 + [False] * 2
        assert writer.queued_poses == 5 and writer.queued_measurements == 3
        # 5 accepted poses brought 10 rows, 3 kept; 2 refused poses brought 4 more.
        assert writer.stats.measurements_dropped == 7 + 4
        assert writer.stats.poses_dropped == 2
        for i in range(3):
            writer.add_checkpoint(CheckpointWrite(node, {"version": 1, "i": i}, i, i, "gw"))
        writer.start()
        await writer.stop()
        assert await _count(sessions, PoseRow) == 5
        assert await _count(sessions, RangeMeasurementRow) == 3
        assert await _count(sessions, EngineCheckpointRow) == 1
        async with sessions() as s:
            cp = await repo.load_checkpoint(s, node)
            assert cp is not None and cp.state["i"] == 2

    run_db(database_url, body)


def test_a_refused_row_costs_only_itself(database_url: str) -> None:
    async def body(sessions: Sessions) -> None:
        node = await _node(sessions)
        writer = BatchedWriter(sessions, batch_size=100)
        writer.start()
        writer.add_pose(_pose(node, 0))
        writer.add_pose(_pose(node + 1000, 1))  # no such node: the foreign key refuses it
        writer.add_pose(_pose(node, 2))
        await writer.stop()
        assert writer.stats.rows_rejected == 1 and writer.stats.poses_written == 2
        async with sessions() as s:
            revs = await s.scalars(select(PoseRow.revolution).order_by(PoseRow.revolution))
            assert list(revs) == [0, 2]

    run_db(database_url, body)


def test_a_failing_database_is_retried_until_it_recovers(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'late.db'}"

    async def body(sessions: Sessions) -> None:
        writer = BatchedWriter(sessions, batch_size=1, interval_s=0.01)
        writer.start()
        # No schema yet: every write fails ("no such table") and is kept for a retry.
        writer.add_pose(_pose(1, 0))
        while writer.stats.batch_errors < 2:
            await _sleep()
        assert writer.queued_poses == 1 and "no such table" in writer.stats.last_error
        engine = sessions.kw["bind"]
        await migrate.upgrade(engine)
        async with sessions() as s, s.begin():
            await repo.register_node(s, "cart-1", "h")
        await writer.flush()
        await writer.stop()
        assert await _count(sessions, PoseRow) == 1

    run_db(url, body, migrated=False)


def test_stop_reports_rows_it_could_not_write(tmp_path: Path) -> None:
    async def body(sessions: Sessions) -> None:
        writer = BatchedWriter(sessions)
        writer.start()
        writer.add_pose(_pose(1, 0), [_meas(1, 0, "A")])
        with pytest.raises(StorageError, match="2 rows could not be written"):
            await writer.stop()

    run_db(f"sqlite:///{tmp_path / 'never.db'}", body, migrated=False)


async def _sleep() -> None:
    import asyncio

    await asyncio.sleep(0.01)


def test_rows_from_pose_reports_every_reference() -> None:
    ref_xy = np.array([[0.0, 0.0], [3000.0, 0.0], [0.0, 4000.0]])
    obs = RangeObservation(
        ref_index=0,
        t_s=1.0,
        range_mm=1005.0,
        x2_angle_deg=90.0,
        sigma_mm=2.0,
        sigma_angle_deg=0.5,
        n_samples=7,
        fit_rms_mm=1.0,
    )
    record = PoseRecord(
        t_s=1.5,
        x_mm=1000.0,
        y_mm=0.0,
        heading_deg=math.nan,
        sigma_mm=3.0,
        cov=np.array([[4.0, 1.0], [1.0, 9.0]]),
        refs_used=("A",),
        residual_rms_mm=5.0,
        quality="degraded",
        revolution=12,
        statuses=(
            ReferenceStatus(0, True),
            ReferenceStatus(1, False, RejectReason.OCCLUDED, "nearer return"),
            ReferenceStatus(2, False, RejectReason.NOT_VISIBLE),
        ),
        observations=(obs,),
    )
    pose, rows = rows_from_pose(
        record, node_id=3, site_id=4, t_us=77, ref_ids=["A", "B", "C"], ref_xy=ref_xy
    )
    assert (pose.t_us, pose.revolution, pose.quality, pose.heading_deg) == (
        77,
        12,
        "degraded",
        None,
    )
    assert (pose.cov_xx, pose.cov_xy, pose.cov_yy, pose.node_t_s) == (4.0, 1.0, 9.0, 1.5)
    assert [(r.ref_id, r.used, r.reason) for r in rows] == [
        ("A", True, None),
        ("B", False, "occluded"),
        ("C", False, "not_visible"),
    ]
    assert rows[0].residual_mm == pytest.approx(5.0) and rows[0].n_samples == 7
    assert rows[1].detail == "nearer return" and rows[1].range_mm is None
    acquiring = PoseRecord(
        t_s=1.5,
        x_mm=math.nan,
        y_mm=math.nan,
        heading_deg=math.nan,
        sigma_mm=math.nan,
        cov=np.full((2, 2), np.nan),
        refs_used=(),
        residual_rms_mm=math.nan,
        quality="acquiring",
        revolution=1,
        observations=(obs,),
    )
    pose, rows = rows_from_pose(
        acquiring, node_id=3, site_id=None, t_us=1, ref_ids=["A", "B", "C"], ref_xy=ref_xy
    )
    assert pose.x_mm is None and pose.cov_xx is None and pose.sigma_mm is None
    assert rows[0].residual_mm is None and rows[0].used
