"""The kernels' cache folder and warm-up (core/_jit.py)."""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

from lidar_ips.core import _jit
from lidar_ips.core._jit import CACHE_ENV, KERNEL_MODULES, cache_dir

ROOT = Path(__file__).resolve().parents[2]
CORE = ROOT / "server" / "lidar_ips" / "core"


def test_the_cache_folder_is_per_user_unless_set(tmp_path: Path) -> None:
    home = Path.home()
    assert cache_dir({}) == home / ".cache" / "lidar-ips" / "numba"
    assert cache_dir({"XDG_CACHE_HOME": str(tmp_path)}) == tmp_path / "lidar-ips" / "numba"
    # numba's own variable is respected, ours wins over it; "~" is the user's home
    assert cache_dir({"NUMBA_CACHE_DIR": "/srv/nb", "XDG_CACHE_HOME": "/x"}) == Path("/srv/nb")
    both = {CACHE_ENV: "~/kernels", "NUMBA_CACHE_DIR": "/srv/nb"}
    assert cache_dir(both) == home / "kernels"
    assert cache_dir({CACHE_ENV: ""}) == home / ".cache" / "lidar-ips" / "numba"


def test_every_module_with_kernels_is_warmed_up() -> None:
    """KERNEL_MODULES lists exactly the core modules that declare a @kernel (a module left
    out would compile on a node's first revolution instead of in ``lidar-ips warmup``)."""
    declaring = set()
    for path in sorted(CORE.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef) and any(
                isinstance(d, ast.Name) and d.id == "kernel" for d in node.decorator_list
            ):
                declaring.add(f"lidar_ips.core.{path.stem}")
    assert declaring == set(KERNEL_MODULES)
    assert declaring, "no kernel at all: the engine is numpy only again?"


def _warmup(env_extra: dict[str, str], tmp_path: Path) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_")}
    env.pop(CACHE_ENV, None)
    env.update(env_extra)
    exe = Path(sys.executable).with_name("lidar-ips")
    return subprocess.run(
        [str(exe), "warmup"], env=env, capture_output=True, text=True, check=False, timeout=240
    )


def test_warmup_compiles_into_the_cache_folder_and_the_next_process_loads_it(
    tmp_path: Path,
) -> None:
    cache = tmp_path / "kernels"
    first = _warmup({CACHE_ENV: str(cache)}, tmp_path)
    assert first.returncode == 0, first.stderr
    assert f"cache folder {cache}" in first.stdout
    lines = {line.split()[0]: line.split()[1] for line in first.stdout.splitlines()[1:-1]}
    # An empty cache on a machine of several cores: worker processes compile into the cache
    # first, then this process loads what they wrote; on one core it compiles itself.
    parallel = (os.cpu_count() or 1) > 1
    assert ("worker processes first" in first.stdout) == parallel, first.stdout
    want = "cached" if parallel else "compiled"
    assert lines["lidar_ips.core.wall_motion._wall_fit"] == want, first.stdout
    index = sorted(p.name for p in cache.rglob("*.nbi"))
    assert any(name.startswith("wall_motion._wall_fit-") for name in index), index
    # Nothing is written beside the package's sources (a read-only install stays clean).
    assert not list((ROOT / "server" / "lidar_ips").rglob("*.nb[ic]"))
    second = _warmup({CACHE_ENV: str(cache)}, tmp_path)
    assert second.returncode == 0, second.stderr
    lines = {line.split()[0]: line.split()[1] for line in second.stdout.splitlines()[1:-1]}
    assert lines["lidar_ips.core.wall_motion._wall_fit"] == "cached", second.stdout
    assert "compiled" not in lines.values(), second.stdout
    assert "worker processes" not in second.stdout  # a warm cache loads in-process


def test_warmup_jobs_must_be_positive(tmp_path: Path) -> None:
    exe = Path(sys.executable).with_name("lidar-ips")
    got = subprocess.run(
        [str(exe), "warmup", "--jobs", "0"], capture_output=True, text=True, check=False
    )
    assert got.returncode == 2 and "--jobs must be >= 1" in got.stderr, got.stderr


def test_an_unwritable_cache_folder_falls_back_to_the_temporary_folder(tmp_path: Path) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_")}
    env.update({CACHE_ENV: str(blocker / "kernels"), "TMPDIR": str(tmp)})
    # Importing a kernel module sets the folder (compiling waits for the first call).
    code = (
        "import os, lidar_ips.core.wall_motion, numba.core.config as c; "
        "print(os.environ['NUMBA_CACHE_DIR']); print(c.CACHE_DIR)"
    )
    got = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=False
    )
    assert got.returncode == 0, got.stderr
    assert "cannot be written" in got.stderr and CACHE_ENV in got.stderr
    fallback = tmp / f"lidar-ips-{os.getuid()}" / "numba"
    assert got.stdout.split() == [str(fallback), str(fallback)]
    assert fallback.is_dir()


@pytest.mark.kernel
def test_warm_up_in_process_reports_every_kernel() -> None:
    done = _jit.warm_up()
    names = {k.name for k in done.kernels}
    assert "lidar_ips.core.wall_motion._wall_fit" in names
    expected = {"python"} if os.environ.get("NUMBA_DISABLE_JIT") == "1" else None
    hows = {k.how for k in done.kernels}
    if expected is not None:
        assert hows == expected
    else:
        assert hows <= {"compiled", "cached", "in caller"}
        assert all(k.signatures >= 1 for k in done.kernels if k.how != "in caller")
    # Every kernel module has a warm-up case, and every kernel was compiled by one.
    assert {name.rsplit(".", 1)[0] for name, _ in done.case_seconds} == set(_jit.KERNEL_MODULES)
    assert "lidar_ips.core.consistency._warm" in {name for name, _ in done.case_seconds}
    assert done.total_s >= sum(s for _, s in done.case_seconds)


def test_the_cache_variable_is_not_an_unknown_gateway_setting(tmp_path: Path) -> None:
    from lidar_ips.settings import load_settings

    settings = load_settings(environ={CACHE_ENV: str(tmp_path)})
    assert settings.port == 8000


def test_after_the_warm_up_the_engine_compiles_nothing() -> None:
    """The warm-up cases pass the argument types the engine passes: positioning a capture
    (ours and the paper's, with a calibration) adds no signature to any kernel, so no
    node's first revolution compiles."""
    if os.environ.get("NUMBA_DISABLE_JIT") == "1":
        return  # plain Python functions: nothing is compiled at all
    sys.path.insert(0, str(ROOT / "tests" / "golden"))
    try:
        import _golden
    finally:
        sys.path.pop(0)
    _jit.warm_up()
    before = {name: len(d.signatures) for name, d in _jit._KERNELS.items()}
    for case in _golden.LOCATE_CASES:
        if case.capture == "walk" and not case.smooth:
            assert _golden.locate(case)
    after = {name: len(d.signatures) for name, d in _jit._KERNELS.items()}
    assert after == before
