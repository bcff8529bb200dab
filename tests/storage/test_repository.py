"""The queries of the API and the ingest, on SQLite and PostgreSQL."""

from __future__ import annotations

from dataclasses import replace
from datetime import UTC, datetime
from pathlib import Path

import pytest
from _storage_db import Sessions, run_db

from lidar_ips.core.engine import PositioningEngine
from lidar_ips.core.site import ReferencePoint
from lidar_ips.errors import ConflictError, NotFoundError, StorageError
from lidar_ips.site_document import load_site
from lidar_ips.storage import repository as repo
from lidar_ips.storage.models import PoseRow, RangeMeasurementRow

ROOT = Path(__file__).resolve().parents[2]
SITE = load_site(ROOT / "examples" / "paper-room.site.json")


def test_site_import_round_trips_and_revisions_only_what_changed(database_url: str) -> None:
    async def body(sessions: Sessions) -> None:
        async with sessions() as s, s.begin():
            row, made = await repo.import_site(s, SITE, author="survey")
            assert made == len(SITE.reference_points)
        async with sessions() as s:
            assert await repo.load_site(s, SITE.name) == SITE
        async with sessions() as s, s.begin():
            _, made = await repo.import_site(s, SITE)
            assert made == 0
        moved = replace(SITE.reference_points[1], x=SITE.reference_points[1].x + 12.5)
        edited = replace(
            SITE,
            reference_points=(SITE.reference_points[0], moved, *SITE.reference_points[3:]),
        )
        async with sessions() as s, s.begin():
            _, made = await repo.import_site(s, edited)
            assert made == 1 + (len(SITE.reference_points) >= 3)
        async with sessions() as s:
            again = await repo.load_site(s, SITE.name)
            assert again.reference_points == edited.reference_points
            history = await repo.reference_history(s, row.id, moved.id)
            assert [h.revision for h in history] == [1, 2]
            assert history[1].x_mm == moved.x and history[1].source == "document"
            assert history[0].author == "survey"

    run_db(database_url, body)


def test_revisions_keep_order_and_history_and_resurrect(database_url: str) -> None:
    async def body(sessions: Sessions) -> None:
        async with sessions() as s, s.begin():
            site, _ = await repo.import_site(s, SITE)
            first = SITE.reference_points[0]
            rev = await repo.add_reference_revision(
                s,
                site.id,
                first.id,
                kind=first.kind,
                x_mm=first.x + 1.0,
                y_mm=first.y,
                facing_deg=first.facing_deg,
                source="rpum",
                author="rpum",
                note="drift",
            )
            assert (rev.revision, rev.position) == (2, 0)
            await repo.delete_reference(s, site.id, first.id, author="ops")
            ids = [r.ref_id for r in await repo.current_references(s, site.id)]
            assert ids == [r.id for r in SITE.reference_points[1:]]
            with pytest.raises(NotFoundError):
                await repo.delete_reference(s, site.id, first.id)
            back = await repo.add_reference_revision(
                s,
                site.id,
                first.id,
                kind="pole",
                x_mm=5.0,
                y_mm=6.0,
                radius_mm=40.0,
                source="user",
            )
            assert (back.revision, back.position) == (4, 0)
            new = await repo.add_reference_revision(
                s, site.id, "Z", kind="pole", x_mm=1.0, y_mm=2.0, radius_mm=30.0, source="user"
            )
            assert new.position == len(SITE.reference_points)
            current = await repo.current_references(s, site.id)
            assert current[0].ref_id == first.id
            assert current[-1].ref_id == "Z"
            with pytest.raises(StorageError, match="source"):
                await repo.add_reference_revision(
                    s, site.id, "Q", kind="pole", x_mm=0, y_mm=0, source="magic"
                )
        async with sessions() as s:
            history = await repo.reference_history(s, site.id, first.id)
            assert [(h.revision, h.deleted, h.source) for h in history] == [
                (1, False, "document"),
                (2, False, "rpum"),
                (3, True, "user"),
                (4, False, "user"),
            ]
            loaded = await repo.load_site(s, SITE.name)
            assert loaded.reference_points[0] == ReferencePoint(
                id=first.id, x=5.0, y=6.0, kind="pole", radius_mm=40.0
            )

    run_db(database_url, body)


def test_sites_list_get_delete(database_url: str) -> None:
    async def body(sessions: Sessions) -> None:
        async with sessions() as s, s.begin():
            await repo.import_site(s, SITE)
            await repo.import_site(s, replace(SITE, name="annex", nodes=()))
        async with sessions() as s, s.begin():
            assert [r.name for r in await repo.list_sites(s)] == ["annex", SITE.name]
            await repo.delete_site(s, "annex")
            with pytest.raises(NotFoundError, match="annex"):
                await repo.get_site(s, "annex")
        async with sessions() as s:
            assert [r.name for r in await repo.list_sites(s)] == [SITE.name]

    run_db(database_url, body)


def test_calibration_in_force_is_the_latest_application(database_url: str) -> None:
    async def body(sessions: Sessions) -> None:
        async with sessions() as s, s.begin():
            site, _ = await repo.import_site(s, SITE)
            other, _ = await repo.import_site(s, replace(SITE, name="annex", nodes=()))
            assert await repo.calibration_in_force(s, site.id) is None
            a = await repo.add_calibration(s, site.id, {"method": "joint", "v": 1}, label="a")
            b = await repo.add_calibration(s, site.id, {"method": "paper", "v": 2}, label="b")
            foreign = await repo.add_calibration(s, other.id, {"method": "joint"}, label="x")
            await repo.apply_calibration(s, site.id, a.id, author="ops")
            assert (await repo.calibration_in_force(s, site.id)).id == a.id  # type: ignore[union-attr]
            await repo.apply_calibration(s, site.id, b.id)
            in_force = await repo.calibration_in_force(s, site.id)
            assert in_force is not None and in_force.document == {"method": "paper", "v": 2}
            assert in_force.method == "paper" and len(in_force.sha256) == 64
            await repo.apply_calibration(s, site.id, None)
            assert await repo.calibration_in_force(s, site.id) is None
            with pytest.raises(ConflictError, match="another site"):
                await repo.apply_calibration(s, site.id, foreign.id)
            with pytest.raises(NotFoundError):
                await repo.get_calibration(s, 10_000)
        async with sessions() as s:
            assert [c.label for c in await repo.list_calibrations(s, site.id)] == ["a", "b"]

    run_db(database_url, body)


def test_nodes_register_rotate_and_sessions(database_url: str) -> None:
    async def body(sessions: Sessions) -> None:
        async with sessions() as s, s.begin():
            site, _ = await repo.import_site(s, SITE)
            known = await repo.get_node(s, SITE.nodes[0].id)
            assert known.token_hash is None and known.heading_deg == SITE.nodes[0].heading_deg
            node = await repo.register_node(s, known.name, repo.hash_secret("t1"))
            assert repo.secret_matches("t1", node.token_hash)
            assert not repo.secret_matches("t2", node.token_hash)
            with pytest.raises(ConflictError, match="registered already"):
                await repo.register_node(s, known.name, repo.hash_secret("t3"))
        async with sessions() as s, s.begin():
            await repo.rotate_node_token(s, known.name, repo.hash_secret("t2"))
            fresh = await repo.register_node(
                s, "cart-2", repo.hash_secret("x"), site_id=site.id, heading_deg=45.0
            )
            live = await repo.open_session(s, fresh.id, gateway="gw:1", remote="10.0.0.5")
        async with sessions() as s, s.begin():
            assert (await repo.get_node(s, "cart-2")).status == "online"
            assert repo.secret_matches("t2", (await repo.get_node(s, known.name)).token_hash)
            await repo.update_session(s, live.id, {"frames": 10, "packets": 400}, firmware="1.2")
            await repo.close_session(
                s, live.id, {"frames": 12, "bad_frames": 1}, close_code=1000, close_reason="bye"
            )
            with pytest.raises(StorageError, match="unknown session counters"):
                await repo.update_session(s, live.id, {"fames": 1})
        async with sessions() as s:
            node = await repo.get_node(s, "cart-2")
            assert node.status == "offline" and node.last_seen_at is not None
            (closed,) = await repo.node_sessions(s, node.id)
            assert (closed.frames, closed.packets, closed.bad_frames) == (12, 400, 1)
            assert closed.firmware == "1.2" and closed.close_code == 1000
            assert closed.disconnected_at is not None and closed.disconnected_at.tzinfo is UTC
            assert [n.name for n in await repo.list_nodes(s, site.id)] == sorted(
                [SITE.nodes[0].id, "cart-2"]
            )

    run_db(database_url, body)


def test_api_keys(database_url: str) -> None:
    async def body(sessions: Sessions) -> None:
        async with sessions() as s, s.begin():
            key = await repo.create_api_key(
                s, name="ops", prefix="k1", key_hash=repo.hash_secret("secret"), role="operator"
            )
            with pytest.raises(ConflictError):
                await repo.create_api_key(s, name="dup", prefix="k1", key_hash="h", role="viewer")
        async with sessions() as s, s.begin():
            with pytest.raises(StorageError, match="role"):
                await repo.create_api_key(s, name="x", prefix="k2", key_hash="h", role="root")
            found = await repo.find_api_key(s, "k1")
            assert found is not None and repo.secret_matches("secret", found.key_hash)
            await repo.touch_api_key(s, key.id)
            revoked = await repo.revoke_api_key(s, "k1")
            assert revoked.revoked_at is not None
            assert await repo.find_api_key(s, "nope") is None
        async with sessions() as s:
            (only,) = await repo.list_api_keys(s)
            assert only.last_used_at is not None and only.revoked_at is not None

    run_db(database_url, body)


def _pose(node_id: int, t_us: int, i: int) -> PoseRow:
    return PoseRow(
        node_id=node_id,
        site_id=None,
        t_us=t_us,
        revolution=i,
        quality="ok",
        x_mm=float(i),
        y_mm=2.0 * i,
        heading_deg=90.0,
        sigma_mm=3.0,
        cov_xx=4.0,
        cov_xy=0.5,
        cov_yy=5.0,
        residual_rms_mm=1.0,
        refs_used=["A", "B", "C"],
    )


def test_latest_poses_and_paged_decimated_history(database_url: str) -> None:
    async def body(sessions: Sessions) -> None:
        async with sessions() as s, s.begin():
            site, _ = await repo.import_site(s, SITE)
            a = await repo.get_node(s, SITE.nodes[0].id)
            b = await repo.register_node(s, "cart-2", "h")
            c = await repo.register_node(s, "cart-3", "h", site_id=site.id)  # no poses
            # Two poses share a time stamp: the keyset cursor must not lose either.
            times = [0, 100_000, 100_000, 250_000, 1_000_000, 1_050_000, 2_500_000, 9_000_000]
            s.add_all(_pose(a.id, t, i) for i, t in enumerate(times))
            s.add_all(_pose(b.id, t, i) for i, t in enumerate([5, 7]))
        async with sessions() as s:
            latest = await repo.latest_poses(s)
            assert [(p.node_id, p.t_us) for p in latest] == [(a.id, 9_000_000), (b.id, 7)]
            assert [p.node_id for p in await repo.latest_poses(s, site_id=site.id)] == [a.id]
            assert [p.node_id for p in await repo.latest_poses(s, node_ids=[b.id, c.id])] == [b.id]
            seen: list[int] = []
            cursor = None
            while True:
                page = await repo.pose_history(s, a.id, limit=3, cursor=cursor)
                seen += [p.revolution for p in page.poses]
                if page.next_cursor is None:
                    break
                cursor = page.next_cursor
            assert seen == list(range(len(times)))
            window = await repo.pose_history(s, a.id, start_us=100_000, end_us=2_500_000)
            assert [p.t_us for p in window.poses] == [
                100_000,
                100_000,
                250_000,
                1_000_000,
                1_050_000,
            ]
            assert window.next_cursor is None
            decimated: list[int] = []
            cursor = None
            while True:
                page = await repo.pose_history(s, a.id, every_us=1_000_000, limit=2, cursor=cursor)
                decimated += [p.t_us for p in page.poses]
                if page.next_cursor is None:
                    break
                cursor = page.next_cursor
            assert decimated == [0, 1_000_000, 2_500_000, 9_000_000]
            with pytest.raises(StorageError, match="limit"):
                await repo.pose_history(s, a.id, limit=0)
            with pytest.raises(StorageError, match="cursor"):
                await repo.pose_history(s, a.id, cursor="garbage")

    run_db(database_url, body)


def test_measurements_of_a_revolution_and_retention(database_url: str) -> None:
    async def body(sessions: Sessions) -> None:
        async with sessions() as s, s.begin():
            node = await repo.register_node(s, "cart-2", "h")
            for t in (10, 20, 30):
                s.add(
                    RangeMeasurementRow(
                        node_id=node.id, t_us=t, ref_id="A", used=True, range_mm=1000.0 + t
                    )
                )
                s.add(
                    RangeMeasurementRow(
                        node_id=node.id, t_us=t, ref_id="B", used=False, reason="occluded"
                    )
                )
        async with sessions() as s, s.begin():
            rows = await repo.measurements_of(s, node.id, 20)
            assert [(r.ref_id, r.used, r.reason, r.range_mm) for r in rows] == [
                ("A", True, None, 1020.0),
                ("B", False, "occluded", None),
            ]
            assert await repo.purge_measurements(s, before_us=30) == 4
        async with sessions() as s:
            assert await repo.measurements_of(s, node.id, 20) == []
            assert len(await repo.measurements_of(s, node.id, 30)) == 2

    run_db(database_url, body)


def test_engine_checkpoint_round_trips_a_real_engine_state(database_url: str) -> None:
    engine = PositioningEngine(SITE, SITE.nodes[0].id)
    state = engine.to_state()

    async def body(sessions: Sessions) -> None:
        async with sessions() as s, s.begin():
            site, _ = await repo.import_site(s, SITE)
            node = await repo.get_node(s, SITE.nodes[0].id)
            assert await repo.load_checkpoint(s, node.id) is None
            await repo.save_checkpoint(
                s, node.id, {"version": 0}, revolution=1, t_us=1, owner="gw:1"
            )
            await repo.save_checkpoint(s, node.id, state, revolution=7, t_us=99, owner="gw:2")
        async with sessions() as s, s.begin():
            cp = await repo.load_checkpoint(s, node.id)
            assert cp is not None
            assert (cp.revolution, cp.t_us, cp.owner) == (7, 99, "gw:2")
            assert cp.state == state and cp.state_version == state["version"]
            resumed = PositioningEngine.from_state(cp.state, await repo.load_site(s, site.name))
            assert resumed.to_state() == state
            await repo.delete_checkpoint(s, node.id)
            assert await repo.load_checkpoint(s, node.id) is None

    run_db(database_url, body)


def test_calibration_runs(database_url: str) -> None:
    async def body(sessions: Sessions) -> None:
        async with sessions() as s, s.begin():
            site, _ = await repo.import_site(s, SITE)
            node = await repo.get_node(s, SITE.nodes[0].id)
            run = await repo.start_run(s, site.id, node.id, point="N", author="ops")
            await repo.run_progress(s, run.id, point="N", scans=40)
            await repo.run_progress(s, run.id, point="N", scans=120, finished_point=True)
            await repo.run_progress(s, run.id, point="L", scans=30)
            cal = await repo.add_calibration(
                s, site.id, {"method": "joint"}, label="r", source="run"
            )
            done = await repo.finish_run(s, run.id, result_calibration_id=cal.id)
            assert done.status == "finished" and done.finished_at is not None
            with pytest.raises(ConflictError, match="finished"):
                await repo.run_progress(s, run.id, point="L", scans=31)
            with pytest.raises(StorageError):
                await repo.finish_run(s, run.id, status="running")
        async with sessions() as s:
            (row,) = await repo.list_runs(s, site.id)
            assert row.scans == 150 and row.current_point is None
            assert [(p["point"], p["scans"], p["finished_at"] is not None) for p in row.points] == [
                ("N", 120, True),
                ("L", 30, False),
            ]
            assert row.result_calibration_id == cal.id

    run_db(database_url, body)


def test_datetimes_are_aware_utc_and_naive_ones_are_refused(database_url: str) -> None:
    async def body(sessions: Sessions) -> None:
        async with sessions() as s, s.begin():
            node = await repo.register_node(s, "n", "h")
            await repo.set_node_status(
                s, node.id, "online", seen_at=datetime(2026, 12, 20, 10, tzinfo=UTC)
            )
        async with sessions() as s:
            seen = (await repo.get_node(s, "n")).last_seen_at
            assert seen == datetime(2026, 12, 20, 10, tzinfo=UTC) and seen.tzinfo is UTC
        async with sessions() as s:
            with pytest.raises(Exception, match="naive datetime"):
                await repo.set_node_status(s, node.id, "online", seen_at=datetime(2026, 12, 20, 10))

    run_db(database_url, body)


def test_time_conversions() -> None:
    t = datetime(2026, 12, 20, 10, 0, 0, 123456, tzinfo=UTC)
    assert repo.from_us(repo.to_us(t)) == t
    assert repo.to_us(datetime(1970, 1, 1, 0, 0, 1, tzinfo=UTC)) == 1_000_000
    with pytest.raises(ValueError, match="naive"):
        repo.to_us(datetime(2026, 1, 1))
    assert repo.finite_or_none(float("nan")) is None and repo.finite_or_none(2.5) == 2.5
