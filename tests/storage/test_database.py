"""SQLite transactions: read-then-write never fails on a concurrent commit; reads never
hold the write lock (lidar_ips.storage.database)."""

from __future__ import annotations

import asyncio
from pathlib import Path

from sqlalchemy import text

from lidar_ips.storage.database import create_engine, reading, session_maker


def test_read_then_write_waits_for_a_concurrent_writer_instead_of_failing(
    tmp_path: Path,
) -> None:
    async def main() -> list[int]:
        engine = create_engine(f"sqlite:///{tmp_path / 'db.sqlite'}")
        sessions = session_maker(engine)
        async with engine.begin() as conn:
            await conn.execute(text("CREATE TABLE t (v INTEGER)"))
        order: list[int] = []

        async def reader_writer() -> None:
            async with sessions() as a:
                await a.execute(text("SELECT count(*) FROM t"))  # a read first ...
                await asyncio.sleep(0.2)  # ... while the other one wants to commit
                await a.execute(text("INSERT INTO t VALUES (1)"))  # ... then a write
                await a.commit()
                order.append(1)

        async def writer() -> None:
            await asyncio.sleep(0.05)
            async with sessions() as b:
                await b.execute(text("INSERT INTO t VALUES (2)"))
                await b.commit()
                order.append(2)

        async def long_reader() -> int:
            async with sessions() as r:
                await reading(r)
                n = (await r.execute(text("SELECT count(*) FROM t"))).scalar_one()
                await asyncio.sleep(0.4)  # a slow export: must not block the writers
                return int(n)

        _, _, seen = await asyncio.gather(reader_writer(), writer(), long_reader())
        async with sessions() as s:
            total = (await s.execute(text("SELECT count(*) FROM t"))).scalar_one()
        await engine.dispose()
        return [*order, int(total), seen]

    order_a, order_b, total, _ = asyncio.run(main())
    assert {order_a, order_b} == {1, 2} and total == 2
