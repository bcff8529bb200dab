"""Pose-insert throughput of the batched writer, on SQLite and on the local PostgreSQL.

    .venv/bin/python benchmarks/storage.py [--poses 20000] [--batch 500] [--postgres URL]

Writes ``--poses`` poses with three range measurements each through
:class:`lidar_ips.storage.writer.BatchedWriter` (the gateway's path: ORM-free bulk INSERT,
one transaction per batch) into a fresh, migrated database, and prints poses/s and rows/s
from the first add to the end of the final flush. PostgreSQL: a database is created on the
server at ``--postgres`` (default ``TEST_POSTGRES_URL`` or postgres@127.0.0.1/test) and
dropped after; skipped with a note when unreachable.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import secrets
import tempfile
import time
from pathlib import Path

from sqlalchemy import text
from sqlalchemy.engine import make_url
from sqlalchemy.ext.asyncio import create_async_engine

from lidar_ips.storage import migrate
from lidar_ips.storage import repository as repo
from lidar_ips.storage.database import create_engine, session_maker
from lidar_ips.storage.writer import BatchedWriter, MeasurementWrite, PoseWrite


async def _bench(url: str, n: int, batch: int) -> tuple[float, float]:
    engine = create_engine(url)
    try:
        await migrate.upgrade(engine)
        sessions = session_maker(engine)
        async with sessions() as s, s.begin():
            node = (await repo.register_node(s, "bench", "h")).id
        writer = BatchedWriter(
            sessions, batch_size=batch, interval_s=0.05, max_poses=n + 1, max_measurements=3 * n + 1
        )
        writer.start()
        t0 = time.perf_counter()
        for i in range(n):
            t_us = 1_700_000_000_000_000 + 166_667 * i
            pose = PoseWrite(
                node,
                None,
                t_us,
                i,
                "ok",
                1000.0 + i % 100,
                2000.0,
                90.0,
                3.0,
                9.0,
                0.1,
                9.0,
                1.5,
                ("A", "B", "C"),
                0.166667 * i,
            )
            meas = [
                MeasurementWrite(
                    node,
                    t_us,
                    r,
                    True,
                    range_mm=3000.0,
                    x2_angle_deg=10.0,
                    sigma_mm=2.0,
                    residual_mm=0.5,
                    n_samples=6,
                )
                for r in ("A", "B", "C")
            ]
            writer.add_pose(pose, meas)
            if i % batch == 0:
                await asyncio.sleep(0)  # let the writer run, as the event loop would
        await writer.stop()
        dt = time.perf_counter() - t0
        return n / dt, 4 * n / dt
    finally:
        await engine.dispose()


async def _pg(admin: str, *statements: str) -> None:
    engine = create_async_engine(
        make_url(admin).set(drivername="postgresql+asyncpg"), isolation_level="AUTOCOMMIT"
    )
    try:
        async with engine.connect() as conn:
            for st in statements:
                await conn.execute(text(st))
    finally:
        await engine.dispose()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--poses", type=int, default=20_000)
    p.add_argument("--batch", type=int, default=500)
    p.add_argument(
        "--postgres",
        default=os.environ.get("TEST_POSTGRES_URL", "postgresql://postgres@127.0.0.1:5432/test"),
    )
    args = p.parse_args()
    print(f"{args.poses} poses x (1 pose + 3 measurements), batches of {args.batch}")
    with tempfile.TemporaryDirectory() as tmp:
        poses, rows = asyncio.run(_bench(f"sqlite:///{Path(tmp) / 'b.db'}", args.poses, args.batch))
        print(f"sqlite (WAL, synchronous=NORMAL): {poses:10,.0f} poses/s  {rows:10,.0f} rows/s")
    name = f"lidar_ips_bench_{secrets.token_hex(4)}"
    try:
        asyncio.run(_pg(args.postgres, f'CREATE DATABASE "{name}"'))
    except Exception as exc:  # unreachable server: report, do not fail
        print(f"postgresql: skipped ({type(exc).__name__}: {str(exc).splitlines()[0]})")
        return
    try:
        url = make_url(args.postgres).set(database=name).render_as_string(hide_password=False)
        poses, rows = asyncio.run(_bench(url, args.poses, args.batch))
        print(f"postgresql (asyncpg, fsync on):   {poses:10,.0f} poses/s  {rows:10,.0f} rows/s")
    finally:
        asyncio.run(_pg(args.postgres, f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))


if __name__ == "__main__":
    main()
