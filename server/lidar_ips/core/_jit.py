"""The core's compiled kernels: where numba caches them, and the warm-up that compiles them.

Every kernel of the core is declared with :func:`kernel` (``@njit(cache=True, nogil=True)``:
compiled once, cached on disk, and run without the GIL so a gateway's worker threads can
run several nodes' revolutions at once). Kernel modules import numba through this module
only, never directly, because numba reads its cache folder (``NUMBA_CACHE_DIR``) once, when
it is first imported, and by default writes its cache beside the package's source: a
package installed read-only (a system site-packages, a container image) could not cache,
and every process would compile again. So the first :func:`kernel` sets ``NUMBA_CACHE_DIR``
to :func:`cache_dir` before it imports numba:

1. ``LIDAR_IPS_CACHE_DIR``, when set;
2. else ``NUMBA_CACHE_DIR``, when set (numba's own setting, respected);
3. else ``$XDG_CACHE_HOME/lidar-ips/numba``, else ``~/.cache/lidar-ips/numba`` (per user).

A folder that cannot be created or written is replaced by one under the system's temporary
folder (with a warning), so the engine still runs, compiling in each new process.

:func:`warm_up` (``lidar-ips warmup``) imports every kernel module of :data:`KERNEL_MODULES`
and runs each module's warm-up cases (its public functions on tiny inputs, so the kernels
are compiled for the argument types the engine passes): a container build or a service
start runs it, so no node's first revolution pays the compilation. Importing this module has
no effect of its own (the gateway's settings read :data:`CACHE_ENV` from it).

``NUMBA_DISABLE_JIT=1`` makes every kernel the plain Python function (numba's own switch):
the kernels' unit tests pass that way too, so a failure can be stepped through.
"""

from __future__ import annotations

import importlib
import logging
import os
import sys
import tempfile
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar, cast

logger = logging.getLogger(__name__)

CACHE_ENV = "LIDAR_IPS_CACHE_DIR"
"""The environment variable naming the kernels' cache folder."""

KERNEL_MODULES: tuple[str, ...] = (
    "lidar_ips.core.consistency",
    "lidar_ips.core.deskew",
    "lidar_ips.core.extraction",
    "lidar_ips.core.localisation",
    "lidar_ips.core.site",
    "lidar_ips.core.tracking",
    "lidar_ips.core.trilateration",
    "lidar_ips.core.wall_motion",
    "lidar_ips.core.x2",
)
"""Every core module that declares kernels (a test checks the list against the sources)."""
_BY_COST = (
    "lidar_ips.core.extraction",
    "lidar_ips.core.tracking",
    "lidar_ips.core.wall_motion",
    *(
        m
        for m in KERNEL_MODULES
        if m.rsplit(".", 1)[1] not in ("extraction", "tracking", "wall_motion")
    ),
)
"""The modules, the slowest to compile first (a parallel warm-up's workers finish together)."""

F = TypeVar("F", bound=Callable[..., Any])

_KERNELS: dict[str, Any] = {}
"""``module.function`` -> its numba dispatcher (the plain function under NUMBA_DISABLE_JIT)."""
_WARMUPS: dict[str, Callable[[], None]] = {}
_CONFIGURED: dict[str, Path] = {}
"""``"cache_dir"`` -> the folder :func:`configure` set (once per process)."""


def cache_dir(environ: Mapping[str, str] | None = None) -> Path:
    """The kernels' cache folder the environment asks for (see the module docstring)."""
    env = os.environ if environ is None else environ
    for name in (CACHE_ENV, "NUMBA_CACHE_DIR"):
        if env.get(name):
            return Path(env[name]).expanduser()
    xdg = env.get("XDG_CACHE_HOME")
    base = Path(xdg).expanduser() if xdg else Path.home() / ".cache"
    return base / "lidar-ips" / "numba"


def _writable(path: Path) -> bool:
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return False
    return os.access(path, os.W_OK | os.X_OK)


def configure() -> Path:
    """Set numba's cache folder (once per process) and return it."""
    if "cache_dir" in _CONFIGURED:
        return _CONFIGURED["cache_dir"]
    path = cache_dir()
    if not _writable(path):
        fallback = Path(tempfile.gettempdir()) / f"lidar-ips-{os.getuid()}" / "numba"
        logger.warning(
            "kernel cache folder %s cannot be written; using %s (set %s)",
            path,
            fallback,
            CACHE_ENV,
        )
        path = fallback
        path.mkdir(parents=True, exist_ok=True)
    os.environ["NUMBA_CACHE_DIR"] = str(path)
    if "numba" in sys.modules:  # imported before the core (by another library): tell it too
        from numba.core import config

        config.CACHE_DIR = str(path)  # type: ignore[attr-defined]  # set at numba's import
    _CONFIGURED["cache_dir"] = path
    return path


def kernel(fn: F) -> F:
    """``@njit(cache=True, nogil=True)``, numba's cache folder set first; the kernel is
    listed for :func:`warm_up`."""
    configure()
    import numba

    compiled = cast(F, numba.njit(cache=True, nogil=True)(fn))
    _KERNELS[f"{fn.__module__}.{fn.__name__}"] = compiled
    return compiled


def warmup_case(fn: Callable[[], None]) -> Callable[[], None]:
    """Declare a warm-up case: a function calling its module's public functions on tiny
    inputs of the types the engine passes (run by :func:`warm_up`)."""
    _WARMUPS[f"{fn.__module__}.{fn.__name__}"] = fn
    return fn


@dataclass(frozen=True)
class WarmedKernel:
    """One kernel after :func:`warm_up`: ``how`` is ``compiled`` (compiled now),
    ``cached`` (loaded from the cache folder), ``in caller`` (not loaded by itself: a kernel
    called only from other kernels is compiled into their cached code) or ``python``
    (NUMBA_DISABLE_JIT); ``signatures`` the argument types it is compiled for."""

    name: str
    how: str
    signatures: int


@dataclass(frozen=True)
class WarmUp:
    """What :func:`warm_up` did: the cache folder, each kernel, and the time each warm-up
    case took (s, wall clock, compilation or cache loading included)."""

    cache_dir: Path
    kernels: tuple[WarmedKernel, ...]
    case_seconds: tuple[tuple[str, float], ...]
    total_s: float
    workers: int = 1
    """Worker processes that compiled the kernels into the cache first (1: none)."""


def _warm_module(module: str) -> None:
    """Run one kernel module's warm-up cases (in a worker process of :func:`warm_up`)."""
    importlib.import_module(module)
    for name, case in list(_WARMUPS.items()):
        if name.rsplit(".", 1)[0] == module:
            case()


def _cache_is_empty(path: Path) -> bool:
    """No kernel of any version was ever cached in ``path`` (numba's ``*.nbi`` indexes)."""
    return next(path.rglob("*.nbi"), None) is None


def warm_up(jobs: int | None = None) -> WarmUp:
    """Import every kernel module and run its warm-up cases: afterwards every kernel is
    compiled (or loaded from the cache) for the engine's argument types.

    ``jobs`` > 1: the modules are first compiled into the cache by that many worker
    processes (numba compiles one function at a time per process), then loaded here. The
    default: as many workers as cores (at most one per module) when the cache folder is
    empty, else none (loading a warm cache is faster in-process)."""
    t_start = time.perf_counter()
    path = configure()
    if jobs is None:
        jobs = min(os.cpu_count() or 1, len(KERNEL_MODULES)) if _cache_is_empty(path) else 1
    if jobs > 1 and os.environ.get("NUMBA_DISABLE_JIT") != "1":
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        t0 = time.perf_counter()
        ctx = multiprocessing.get_context("spawn")  # a clean interpreter: no inherited state
        with ProcessPoolExecutor(jobs, mp_context=ctx) as pool:
            list(pool.map(_warm_module, _BY_COST))
        logger.info("kernels compiled by %d processes in %.1f s", jobs, time.perf_counter() - t0)
    for module in KERNEL_MODULES:
        importlib.import_module(module)
    times = []
    for name, case in _WARMUPS.items():
        t0 = time.perf_counter()
        case()
        times.append((name, time.perf_counter() - t0))
    kernels = []
    for name, dispatcher in _KERNELS.items():
        stats = getattr(dispatcher, "stats", None)
        if stats is None:
            kernels.append(WarmedKernel(name, "python", 0))
            continue
        n = len(dispatcher.signatures)
        how = "compiled" if stats.cache_misses else "cached" if stats.cache_hits else "in caller"
        kernels.append(WarmedKernel(name, how, n))
    return WarmUp(path, tuple(kernels), tuple(times), time.perf_counter() - t_start, max(jobs, 1))
