"""Two linked pseudo-terminals (socat's pty pair) for the tests that play a simulated X2
into one end of a serial line and read the other end, as a USB adapter would carry it."""

from __future__ import annotations

import shutil
import subprocess
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest


@contextmanager
def socat_pty_pair(folder: Path) -> Iterator[tuple[Path, Path]]:
    """``(a, b)``: links in ``folder`` to two raw ptys joined by socat, removed on exit."""
    socat = shutil.which("socat")
    if socat is None:  # scripts/setup installs it (docs/deployment.md, System packages)
        pytest.fail("socat is missing: run scripts/setup as root")
    a, b = folder / "ttyA", folder / "ttyB"
    pair = subprocess.Popen(
        [socat, f"pty,raw,echo=0,link={a}", f"pty,raw,echo=0,link={b}"],
        stderr=subprocess.DEVNULL,
    )
    try:
        for _ in range(200):
            if a.exists() and b.exists():
                break
            time.sleep(0.02)
        yield a, b
    finally:
        pair.kill()
        pair.wait()
