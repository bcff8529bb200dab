"""Gateway settings: sources and their priority, one-line errors naming the setting."""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import settings as hsettings
from hypothesis import strategies as st

from lidar_ips.errors import SettingsError
from lidar_ips.settings import (
    Limits,
    Settings,
    async_database_url,
    display_database_url,
    load_settings,
)

INT_BOUNDS = {
    ("port",): (0, 65_535),
    ("workers",): (0, 256),
    ("raw_retention_days",): (0, 36_500),
    ("write_batch_size",): (1, 100_000),
    ("limits", "max_frame_bytes"): (118, 8192),
    ("limits", "connection_attempts_per_minute"): (1, 100_000),
}


def _env_name(loc: tuple[str, ...]) -> str:
    return "LIDAR_IPS_" + "__".join(p.upper() for p in loc)


def test_defaults() -> None:
    s = load_settings(environ={})
    assert (s.host, s.port, s.data_dir, s.log_level) == ("127.0.0.1", 8000, Path("data"), "info")
    assert s.database_url is None
    assert s.resolved_database_url == f"sqlite+aiosqlite:///{Path('data').absolute()}/lidar-ips.db"
    assert s.limits == Limits() and s.record_raw_streams is False
    assert s.recordings_dir == Path("data") / "recordings" and s.worker_count >= 1


def test_priority_overrides_then_environment_then_file(tmp_path: Path) -> None:
    cfg = tmp_path / "gw.toml"
    cfg.write_text(
        'port = 9001\nhost = "0.0.0.0"\nlog_level = "WARNING"\n[limits]\nmax_frame_bytes = 4096\n'
    )
    s = load_settings(cfg, environ={"LIDAR_IPS_PORT": "9002"})
    assert (s.port, s.host, s.log_level, s.limits.max_frame_bytes) == (
        9002,
        "0.0.0.0",
        "warning",
        4096,
    )
    s = load_settings(cfg, environ={"LIDAR_IPS_PORT": "9002"}, port=9003)
    assert s.port == 9003
    s = load_settings(
        environ={
            "LIDAR_IPS_CONFIG": str(cfg),
            "LIDAR_IPS_LIMITS__MAX_FRAME_BYTES": "2048",
            "lidar_ips_record_raw_streams": "true",
        }
    )
    assert (s.port, s.limits.max_frame_bytes, s.record_raw_streams) == (9001, 2048, True)


def test_every_problem_is_one_line_naming_setting_and_source(tmp_path: Path) -> None:
    cfg = tmp_path / "gw.toml"
    cfg.write_text('prot = 1\nworkers = -1\n[limits]\nmax_body_bytes = "big"\n')
    with pytest.raises(SettingsError) as exc:
        load_settings(cfg, environ={"LIDAR_IPS_PORT": "eighty", "LIDAR_IPS_HSOT": "x"})
    lines = str(exc.value).splitlines()
    assert lines[0] == "LIDAR_IPS_HSOT: unknown setting"
    assert any(line.startswith("port (LIDAR_IPS_PORT): ") and "'eighty'" in line for line in lines)
    assert f"prot ({cfg}): unknown setting" in lines
    assert any(line.startswith(f"workers ({cfg}): ") for line in lines)
    assert any(line.startswith(f"limits.max_body_bytes ({cfg}): ") for line in lines)
    assert len(lines) == 5


def test_config_file_errors_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(SettingsError, match=r"missing\.toml: cannot read it"):
        load_settings(tmp_path / "missing.toml", environ={})
    bad = tmp_path / "bad.toml"
    bad.write_text("port = \n")
    with pytest.raises(SettingsError, match=r"bad\.toml: not TOML: .*line 1"):
        load_settings(bad, environ={})
    binary = tmp_path / "bin.toml"
    binary.write_bytes(b"\xff\xfe")
    with pytest.raises(SettingsError, match="not UTF-8"):
        load_settings(binary, environ={})


def test_database_urls_get_the_async_driver() -> None:
    assert async_database_url("sqlite:///x.db") == "sqlite+aiosqlite:///x.db"
    assert async_database_url("postgres://u:p@h/db") == "postgresql+asyncpg://u:p@h/db"
    assert async_database_url("postgresql+psycopg://h/db") == "postgresql+asyncpg://h/db"
    assert display_database_url("postgresql+asyncpg://u:secret@h/db") == (
        "postgresql+asyncpg://u:***@h/db"
    )
    for bad, why in [
        ("mysql://h/db", "unsupported database 'mysql'"),
        ("sqlite://", "in-memory"),
        ("not a url", "not a database URL"),
    ]:
        with pytest.raises(
            SettingsError, match=f"database_url \\(LIDAR_IPS_DATABASE_URL\\): .*{why}"
        ):
            load_settings(environ={"LIDAR_IPS_DATABASE_URL": bad})
    s = load_settings(environ={"LIDAR_IPS_DATABASE_URL": "postgresql://gw@db:5432/lidar"})
    assert s.resolved_database_url == "postgresql+asyncpg://gw@db:5432/lidar"


def test_the_model_forbids_unknown_fields_directly() -> None:
    with pytest.raises(Exception, match="Extra inputs are not permitted"):
        Settings(nonsense=1)  # type: ignore[call-arg]


@hsettings(max_examples=60, deadline=None)
@given(loc=st.sampled_from(sorted(INT_BOUNDS)), value=st.integers(-(10**9), 10**9))
def test_integer_settings_are_accepted_exactly_within_their_bounds(
    loc: tuple[str, ...], value: int
) -> None:
    lo, hi = INT_BOUNDS[loc]
    env = {_env_name(loc): str(value)}
    if lo <= value <= hi:
        s = load_settings(environ=env)
        got = getattr(s.limits, loc[1]) if len(loc) == 2 else getattr(s, loc[0])
        assert got == value
    else:
        with pytest.raises(SettingsError) as exc:
            load_settings(environ=env)
        (line,) = str(exc.value).splitlines()
        assert line.startswith(f"{'.'.join(loc)} ({_env_name(loc)}): ")


_NAMES = [
    *(n for n in Settings.model_fields if n != "limits"),
    *(f"limits__{n}" for n in Limits.model_fields),
]


@hsettings(max_examples=150, deadline=None)
@given(
    env=st.dictionaries(
        st.one_of(
            st.sampled_from(_NAMES), st.text("abcdefghijklmnopqrstuvwxyz_", min_size=1, max_size=12)
        ).map(lambda n: "LIDAR_IPS_" + n.upper()),
        st.text(max_size=20).filter(lambda v: "\x00" not in v),
        max_size=4,
    )
)
def test_any_environment_gives_settings_or_lines_that_name_a_setting(
    env: dict[str, str],
) -> None:
    try:
        load_settings(environ=env)
    except SettingsError as exc:
        lines = str(exc).splitlines()
        assert lines
        for line in lines:
            name = line.split(" ", 1)[0].rstrip(":")
            assert name in env or any(name == n.replace("__", ".") for n in _NAMES), line
