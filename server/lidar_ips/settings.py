"""The gateway's settings: one pydantic-settings class, built by :func:`load_settings`.

Sources, highest priority first:

1. keyword overrides (the command line's ``--host``, ``--port``, ...);
2. environment variables ``LIDAR_IPS_<NAME>``, nested groups with a double underscore
   (``LIDAR_IPS_LIMITS__MAX_FRAME_BYTES``);
3. a TOML config file (``--config FILE`` or ``LIDAR_IPS_CONFIG``): top-level keys are the
   settings, ``[limits]`` the limits group (``docs/deployment.md`` has an example);
4. the defaults below.

TOML because the standard library reads it (``tomllib``), it has comments and typed values,
and it is what ``pyproject.toml`` already taught every Python user. Relative paths (in any
source) are relative to the working directory the gateway starts in.

Nothing is built at import: :func:`load_settings` is called by the command line or by the
app factory, and tests build their own. Every problem is reported, one line each, naming
the setting and where its value came from (:func:`settings_problems`, used by
``lidar-ips check-config``). An unknown setting is an error wherever it appears (a typo
in ``LIDAR_IPS_PROT`` would otherwise leave the port at its default without a word).
"""

from __future__ import annotations

import os
import secrets
import tomllib
from collections.abc import Mapping
from contextvars import ContextVar
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, SecretStr, ValidationError, field_validator
from pydantic_settings import (
    BaseSettings,
    EnvSettingsSource,
    InitSettingsSource,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
)
from sqlalchemy.engine import URL, make_url
from sqlalchemy.exc import ArgumentError

from lidar_ips.core._jit import CACHE_ENV
from lidar_ips.errors import SettingsError
from lidar_ips.protocol import DEFAULT_MAX_FRAME_BYTES, MAX_FRAME_BYTES, MIN_MAX_FRAME_BYTES

ENV_PREFIX = "LIDAR_IPS_"
CONFIG_ENV = "LIDAR_IPS_CONFIG"
"""The environment variable naming the config file when ``--config`` is not given."""
ENVIRONMENT_ONLY = (CONFIG_ENV, CACHE_ENV)
"""``LIDAR_IPS_*`` variables that are not settings: the config file, and the compiled
kernels' cache folder (read by the engine when it is first imported, before any settings
are loaded: ``lidar_ips.core._jit``)."""
DATABASE_FILE = "lidar-ips.db"
"""The SQLite file in ``data_dir`` when ``database_url`` is not set."""

LogLevel = Literal["debug", "info", "warning", "error", "critical"]

_ASYNC_DRIVERS = {"sqlite": "sqlite+aiosqlite", "postgresql": "postgresql+asyncpg"}
_BACKEND_ALIASES = {"postgres": "postgresql"}


def async_database_url(url: str) -> str:
    """``url`` with the async driver the gateway uses for its backend (aiosqlite, asyncpg).

    Accepts any SQLAlchemy URL of SQLite or PostgreSQL (``sqlite:///path``,
    ``postgresql://user@host/db``, ``postgres://...``, with or without a driver);
    ``ValueError`` for anything else.
    """
    try:
        parsed = make_url(url)
    except ArgumentError as exc:
        raise ValueError(f"not a database URL: {exc}") from exc
    backend = _BACKEND_ALIASES.get(parsed.get_backend_name(), parsed.get_backend_name())
    if backend not in _ASYNC_DRIVERS:
        raise ValueError(f"unsupported database {backend!r}: use sqlite:/// or postgresql://")
    if backend == "sqlite" and parsed.database in (None, "", ":memory:"):
        # Each connection of a pool would get its own empty in-memory database.
        raise ValueError("an in-memory SQLite database cannot be shared: give a file path")
    out: URL = parsed.set(drivername=_ASYNC_DRIVERS[backend])
    return out.render_as_string(hide_password=False)


def display_database_url(url: str) -> str:
    """``url`` with its password masked, for logs and ``check-config``."""
    return make_url(url).render_as_string(hide_password=True)


class Limits(BaseModel):
    """Bounds on what the network may send (counted and refused beyond them)."""

    model_config = ConfigDict(extra="forbid")

    max_frame_bytes: int = Field(
        default=DEFAULT_MAX_FRAME_BYTES,
        ge=MIN_MAX_FRAME_BYTES,
        le=MAX_FRAME_BYTES,
        description=(
            "Largest node message accepted, bytes (header + X2 packets), announced to nodes "
            "in WELCOME (docs/protocol.md). A 100 ms frame of an X2 is about 1.2 kB; larger "
            "messages are counted as bad and dropped."
        ),
    )
    max_body_bytes: int = Field(
        default=4 * 1024 * 1024,
        ge=1024,
        le=1024 * 1024 * 1024,
        description="Largest REST request body, bytes (site and calibration documents).",
    )
    connection_attempts_per_minute: int = Field(
        default=30,
        ge=1,
        le=100_000,
        description="Stream connections one node may open per minute; further ones get 429.",
    )


class Settings(BaseSettings):
    """Everything the gateway reads at start (docs/deployment.md lists each with its default)."""

    model_config = SettingsConfigDict(
        env_prefix=ENV_PREFIX,
        env_nested_delimiter="__",
        extra="forbid",
        validate_default=True,
        case_sensitive=False,
    )

    data_dir: Path = Field(
        default=Path("data"),
        description="Folder of the SQLite database and the raw-stream recordings.",
    )
    database_url: str | None = Field(
        default=None,
        description=(
            "SQLAlchemy URL, sqlite:///FILE or postgresql://USER@HOST/DB; the async driver "
            f"is chosen here. Default: SQLite in data_dir/{DATABASE_FILE}."
        ),
    )
    host: str = Field(default="127.0.0.1", min_length=1, description="Address to bind.")
    port: int = Field(default=8000, ge=0, le=65_535, description="TCP port (0: any free one).")
    limits: Limits = Field(default_factory=Limits)
    raw_retention_days: int = Field(
        default=30,
        ge=0,
        le=36_500,
        description=(
            "Days the per-revolution range measurements are kept (0: forever). Poses, "
            "sessions and revisions are kept until deleted."
        ),
    )
    record_raw_streams: bool = Field(
        default=False,
        description="Record each node's raw stream to data_dir/recordings/*.x2t (for locate).",
    )
    workers: int = Field(
        default=0,
        ge=0,
        le=256,
        description="Engine worker count (0: one per CPU core).",
    )
    write_batch_size: int = Field(
        default=500,
        ge=1,
        le=100_000,
        description="Poses written per database transaction at most.",
    )
    write_interval_s: float = Field(
        default=0.25,
        gt=0.0,
        le=60.0,
        description="Longest time an accepted pose waits before its batch is written, s.",
    )
    write_queue_poses: int = Field(
        default=200_000,
        ge=1,
        le=100_000_000,
        description="Poses held while the database is slow before new ones are dropped.",
    )
    write_queue_measurements: int = Field(
        default=200_000,
        ge=1,
        le=100_000_000,
        description="Range measurements held before new ones are dropped (shed first).",
    )
    log_level: LogLevel = Field(default="info", description="Gateway log level.")
    engine: Literal["positioning", "none"] = Field(
        default="positioning",
        description=(
            "A benchmark aid (benchmarks/load.py): 'none' replaces every node's decoder and "
            "engine by a stand-in that publishes one fixed pose per 1/6 s of node data, to "
            "measure the gateway's own cost (ingest, storage, push) without the engine's. "
            "Never set it on a gateway whose poses matter."
        ),
    )
    secret_key: SecretStr | None = Field(
        default=None,
        min_length=16,
        description=(
            "Signs the short-lived WebSocket tickets of browsers. Default: a random key made "
            "once and kept in data_dir/secret_key (mode 0600). Set the same value on every "
            "gateway process that shares a database, so each accepts the others' tickets."
        ),
    )
    public_url: str | None = Field(
        default=None,
        description=(
            "The address users reach the gateway at (behind a reverse proxy), printed at "
            "start; default http://HOST:PORT."
        ),
    )

    @field_validator("log_level", mode="before")
    @classmethod
    def _lower_level(cls, value: object) -> object:
        return value.lower() if isinstance(value, str) else value

    @field_validator("database_url")
    @classmethod
    def _async_url(cls, value: str | None) -> str | None:
        return None if value is None else async_database_url(value)

    @property
    def resolved_database_url(self) -> str:
        """The async URL the gateway connects to (the default SQLite file filled in)."""
        if self.database_url is not None:
            return self.database_url
        path = (self.data_dir / DATABASE_FILE).absolute()
        return f"sqlite+aiosqlite:///{path}"

    @property
    def recordings_dir(self) -> Path:
        """Where raw streams are recorded (``record_raw_streams``)."""
        return self.data_dir / "recordings"

    def signing_secret(self) -> bytes:
        """``secret_key``, or the key kept in ``data_dir/secret_key`` (made on first use)."""
        if self.secret_key is not None:
            return self.secret_key.get_secret_value().encode("utf-8")
        path = self.data_dir / "secret_key"
        try:
            return path.read_bytes()
        except FileNotFoundError:
            pass
        self.data_dir.mkdir(parents=True, exist_ok=True)
        key = secrets.token_urlsafe(32).encode("ascii")
        # O_EXCL: two processes starting at once on one data_dir agree on the first key.
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        except FileExistsError:
            return path.read_bytes()
        with os.fdopen(fd, "wb") as fh:
            fh.write(key)
        return key

    @property
    def worker_count(self) -> int:
        """``workers`` with 0 resolved to the CPU count."""
        return self.workers or (os.cpu_count() or 1)

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        # No .env file and no secrets dir: a gateway reads its environment and its one
        # config file, nothing it might pick up by accident from the working directory.
        build = _BUILD.get()
        if build is None:
            return (init_settings, env_settings)
        environ, file_values = build
        env = EnvSettingsSource(settings_cls)
        # case_sensitive=False: pydantic-settings matches lower-cased names.
        env.env_vars = {k.lower(): v for k, v in environ.items()}
        return (init_settings, env, InitSettingsSource(settings_cls, file_values))


# The environment and config-file values of the one construction in load_settings, for
# settings_customise_sources (a classmethod takes no arguments; a context variable keeps
# concurrent loads in threads or tasks apart).
_BUILD: ContextVar[tuple[Mapping[str, str], dict[str, Any]] | None] = ContextVar(
    "lidar_ips_settings_build", default=None
)


def read_config_file(path: Path) -> dict[str, Any]:
    """The settings table of a TOML file; :class:`SettingsError` naming the file and line."""
    try:
        text = path.read_bytes().decode("utf-8")
    except OSError as exc:
        raise SettingsError(f"config file {path}: cannot read it ({exc.strerror})") from exc
    except UnicodeDecodeError as exc:
        raise SettingsError(f"config file {path}: not UTF-8 text") from exc
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SettingsError(f"config file {path}: not TOML: {exc}") from exc


def _env_name(loc: tuple[str, ...]) -> str:
    return ENV_PREFIX + "__".join(part.upper() for part in loc)


def _unknown_env(environ: Mapping[str, str]) -> list[str]:
    known_top = set(Settings.model_fields)
    known_limits = set(Limits.model_fields)
    problems = []
    for key in sorted(environ):
        upper = key.upper()
        if not upper.startswith(ENV_PREFIX) or upper in ENVIRONMENT_ONLY:
            continue
        parts = upper[len(ENV_PREFIX) :].lower().split("__")
        ok = (len(parts) == 1 and parts[0] in known_top) or (
            len(parts) == 2 and parts[0] == "limits" and parts[1] in known_limits
        )
        if not ok:
            problems.append(f"{key}: unknown setting")
    return problems


def _has(values: Mapping[str, Any], loc: tuple[str, ...]) -> bool:
    node: Any = values
    for part in loc:
        if not isinstance(node, Mapping) or part not in node:
            return False
        node = node[part]
    return True


def _source(
    loc: tuple[str, ...],
    environ: Mapping[str, str],
    file_values: Mapping[str, Any],
    overrides: Mapping[str, Any],
    config_file: Path | None,
) -> str:
    upper_env = {k.upper() for k in environ}
    if _has(overrides, loc):
        return "command line"
    if _env_name(loc) in upper_env:
        return _env_name(loc)
    if len(loc) > 1 and _env_name(loc[:1]) in upper_env:
        return _env_name(loc[:1])
    if config_file is not None and _has(file_values, loc):
        return str(config_file)
    return "default"


def _short(value: object) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def settings_problems(
    error: ValidationError,
    *,
    environ: Mapping[str, str],
    file_values: Mapping[str, Any] | None = None,
    overrides: Mapping[str, Any] | None = None,
    config_file: Path | None = None,
) -> list[str]:
    """One line per problem: ``setting (source): message [got VALUE]``."""
    lines = []
    for err in error.errors():
        loc = tuple(str(p) for p in err["loc"])
        name = ".".join(loc) if loc else "settings"
        where = _source(loc, environ, file_values or {}, overrides or {}, config_file)
        if err["type"] == "extra_forbidden":
            lines.append(f"{name} ({where}): unknown setting")
            continue
        msg = err["msg"].removeprefix("Value error, ")
        got = "" if err["type"] == "missing" else f" (got {_short(err.get('input'))})"
        lines.append(f"{name} ({where}): {msg}{got}")
    return lines


def load_settings(
    config_file: Path | str | None = None,
    *,
    environ: Mapping[str, str] | None = None,
    **overrides: Any,
) -> Settings:
    """Settings from ``overrides``, the environment, the config file and the defaults.

    ``config_file``: a TOML file; when None, ``LIDAR_IPS_CONFIG`` names one (or none).
    ``environ``: the environment to read (default ``os.environ``). Raises
    :class:`SettingsError` with every problem, one per line, each naming its setting.
    """
    env = dict(os.environ if environ is None else environ)
    if config_file is None and env.get(CONFIG_ENV):
        config_file = env[CONFIG_ENV]
    path = None if config_file is None else Path(config_file)
    file_values = {} if path is None else read_config_file(path)
    problems = _unknown_env(env)
    settings: Settings | None = None
    token = _BUILD.set((env, file_values))
    try:
        settings = Settings(**overrides)
    except ValidationError as exc:
        problems += settings_problems(
            exc, environ=env, file_values=file_values, overrides=overrides, config_file=path
        )
    finally:
        _BUILD.reset(token)
    if problems or settings is None:
        raise SettingsError("\n".join(problems))
    return settings
