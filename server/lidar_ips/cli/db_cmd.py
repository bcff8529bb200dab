"""``lidar-ips db upgrade|downgrade REV|current`` and ``lidar-ips check-config``.

Both read the gateway's settings (``--config FILE``, ``LIDAR_IPS_*``), so they act on the
database ``serve`` would use. ``check-config`` prints the resolved settings (the database
password masked) or every problem, one line each naming the setting, and exits 2.
"""

from __future__ import annotations

import argparse
import asyncio
import sys
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

from lidar_ips.errors import SettingsError, StorageError
from lidar_ips.settings import Settings, display_database_url, load_settings

if TYPE_CHECKING:
    from sqlalchemy.ext.asyncio import AsyncEngine

T = TypeVar("T")


def _add_config(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--config",
        type=Path,
        metavar="FILE",
        help="TOML settings file (default: $LIDAR_IPS_CONFIG, else none)",
    )


def register(sub: Any) -> None:
    db = sub.add_parser("db", help="database schema: upgrade, downgrade, current revision")
    _add_config(db)
    dsub = db.add_subparsers(dest="db_command", metavar="ACTION", required=True)
    up = dsub.add_parser("upgrade", help="apply the migrations (default: up to the newest)")
    up.add_argument("revision", nargs="?", default="head", help="target revision (head)")
    up.set_defaults(func=_upgrade)
    down = dsub.add_parser("downgrade", help="revert migrations down to REV ('base': empty)")
    down.add_argument("revision", help="target revision, or 'base'")
    down.set_defaults(func=_downgrade)
    cur = dsub.add_parser("current", help="print the database's revision and the code's")
    cur.set_defaults(func=_current)

    check = sub.add_parser("check-config", help="validate the gateway settings without starting")
    _add_config(check)
    check.set_defaults(func=_check_config)


def _settings(args: argparse.Namespace, **overrides: Any) -> Settings:
    """The settings of ``--config`` (if the command has it), the environment and
    ``overrides``; every problem printed on its own line with the command's prefix."""
    try:
        return load_settings(getattr(args, "config", None), **overrides)
    except SettingsError as exc:
        # One line per problem, each with the command's prefix (main prints only one).
        lines = str(exc).splitlines() or ["invalid settings"]
        for line in lines[:-1]:
            print(f"lidar-ips {args.command}: error: {line}", file=sys.stderr)
        raise SettingsError(lines[-1]) from exc


def _run(settings: Settings, work: Callable[[AsyncEngine], Awaitable[T]]) -> T:
    """Run ``work`` with an engine on the configured database; its errors as ours."""
    from alembic.util import CommandError
    from sqlalchemy.exc import SQLAlchemyError

    from lidar_ips.storage.database import create_engine

    where = display_database_url(settings.resolved_database_url)

    async def run() -> T:
        engine = create_engine(settings.resolved_database_url)
        try:
            return await work(engine)
        finally:
            await engine.dispose()

    try:
        return asyncio.run(run())
    except CommandError as exc:
        raise StorageError(f"{where}: {exc}") from exc
    except (OSError, SQLAlchemyError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise StorageError(f"cannot use the database {where}: {first}") from exc


def _upgrade(args: argparse.Namespace) -> int:
    from lidar_ips.storage import migrate

    settings = _settings(args)

    async def work(engine: AsyncEngine) -> tuple[str | None, str | None]:
        before = await migrate.current_revision(engine)
        await migrate.upgrade(engine, args.revision)
        return before, await migrate.current_revision(engine)

    before, after = _run(settings, work)
    where = display_database_url(settings.resolved_database_url)
    print(f"{where}: {before or 'empty'} -> {after or 'empty'}")
    return 0


def _downgrade(args: argparse.Namespace) -> int:
    from lidar_ips.storage import migrate

    settings = _settings(args)

    async def work(engine: AsyncEngine) -> tuple[str | None, str | None]:
        before = await migrate.current_revision(engine)
        await migrate.downgrade(engine, args.revision)
        return before, await migrate.current_revision(engine)

    before, after = _run(settings, work)
    where = display_database_url(settings.resolved_database_url)
    print(f"{where}: {before or 'empty'} -> {after or 'empty'}")
    return 0


def _current(args: argparse.Namespace) -> int:
    from lidar_ips.storage import migrate

    settings = _settings(args)
    state, rev = _run(settings, migrate.schema_state)
    where = display_database_url(settings.resolved_database_url)
    print(f"{where}: revision {rev or 'none'} ({state}; this lidar-ips: {migrate.head_revision()})")
    return 0 if state == "current" else 1


def _check_config(args: argparse.Namespace) -> int:
    settings = _settings(args)
    shown = settings.model_dump(mode="json")
    shown["database_url"] = display_database_url(settings.resolved_database_url)
    for key, value in shown.items():
        if isinstance(value, dict):
            for sub_key, sub_value in value.items():
                print(f"{key}.{sub_key} = {sub_value!r}")
        else:
            print(f"{key} = {value!r}")
    return 0
