"""Engine start-up: import plus the first revolutions, with an empty and a warm kernel cache.

    python benchmarks/startup.py

Each figure is a fresh process (``LIDAR_IPS_CACHE_DIR`` a temporary folder): the time from
the interpreter's start to the end of the second tracking revolution of the golden walk
capture (``tests/golden/captures/walk.x2t``: acquisition, then tracking, so every kernel the
engine calls has been called), the import and the first revolution alone, and the same
after ``lidar-ips warmup``. Issue 18's targets:
cold (empty cache) under 30 s, warm under 1 s.

Python's own bytecode matters too: an installed package (pip, the Docker image) has its
modules compiled (``__pycache__``), while a source checkout run with
``PYTHONDONTWRITEBYTECODE=1`` (as this machine's shell sets it) compiles every module of the
package again in each process, about 0.15 s of the import. The warm rows are measured both
ways: as the shell runs them, and with bytecode (the variable removed, so the first run
writes the package's ``__pycache__``, which git ignores, and the next ones read it).
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from lidar_ips.core._jit import KERNEL_MODULES

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "tests" / "golden" / "captures"

CHILD = """
import time
t0 = time.perf_counter()
from lidar_ips.core.engine import EngineConfig, PositioningEngine
from lidar_ips.ingest.replay import Replay
from lidar_ips.site_document import load_site
t_import = time.perf_counter() - t0
site = load_site({site!r})
engine = PositioningEngine(site, site.nodes[0].id, None, EngineConfig(use_ec=False))
n = tracked = 0
t_first = 0.0
for rev in Replay({capture!r}).revolutions():
    t1 = time.perf_counter()
    engine.process_revolution(rev)
    t_first = t_first or time.perf_counter() - t1
    n += 1
    tracked += engine.tracking
    if tracked >= 2:  # a tracking revolution after the one that started the track
        break
print(f"{{t_import:.3f}} {{time.perf_counter() - t0:.3f}} {{n}} {{t_first:.3f}}")
"""


def _child(cache: Path, bytecode: bool = False) -> tuple[float, float, int, float]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_")}
    if bytecode:
        env.pop("PYTHONDONTWRITEBYTECODE", None)
    env["LIDAR_IPS_CACHE_DIR"] = str(cache)
    code = CHILD.format(site=str(GOLDEN / "site.json"), capture=str(GOLDEN / "walk.x2t"))
    t0 = time.perf_counter()
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    )
    wall = time.perf_counter() - t0
    t_import, _, n, t_first = out.stdout.split()
    return float(t_import), wall, int(n), float(t_first)


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        cache = Path(tmp) / "kernels"
        print(
            f"{'cache':<24}{'import s':>9}{'1st rev s':>10}{'process to 2nd tracking rev s':>31}"
            f"{'revs':>6}"
        )

        def row(label: str, got: tuple[float, float, int, float]) -> None:
            t_import, wall, n, t_first = got
            print(f"{label:<24}{t_import:>9.2f}{t_first:>10.2f}{wall:>31.2f}{n:>6}")

        row("empty", _child(cache))
        for i in range(2):
            row(f"warm (run {i + 1})", _child(cache))
        _child(cache, bytecode=True)  # writes the package's bytecode
        for i in range(2):
            row(f"warm, bytecode ({i + 1})", _child(cache, bytecode=True))
        env = {**os.environ, "LIDAR_IPS_CACHE_DIR": str(Path(tmp) / "warmed")}
        t0 = time.perf_counter()
        exe = Path(sys.executable).with_name("lidar-ips")
        subprocess.run([str(exe), "warmup"], env=env, capture_output=True, check=True)
        t_warm = time.perf_counter() - t0
        row("after lidar-ips warmup", _child(Path(tmp) / "warmed"))
        workers = min(os.cpu_count() or 1, len(KERNEL_MODULES))
        print(f"lidar-ips warmup itself (empty cache, {workers} worker processes): {t_warm:.2f} s")
    print("target: empty cache < 30 s, warm < 1 s (issue 18)")


if __name__ == "__main__":
    main()
