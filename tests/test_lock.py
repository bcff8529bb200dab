"""The dependency lock: requirements/*.txt pin exactly what pyproject.toml's ranges admit.

A dependency added to pyproject.toml without `make lock`, or a lock edited by hand so that a pin
falls outside its range, fails here instead of on a newcomer's machine.
"""

from __future__ import annotations

import re
import tomllib
from importlib import metadata
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[1]
_PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;\\]+)")


def _pins(path: Path) -> dict[str, Version]:
    """``name -> version`` of every ``name==version`` line of a pip-compile output."""
    pins: dict[str, Version] = {}
    for line in path.read_text().splitlines():
        m = _PIN.match(line)
        if m:
            pins[canonicalize_name(m.group(1))] = Version(m.group(2))
    return pins


def _project() -> dict[str, list[str]]:
    data = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    return {"runtime": data["dependencies"], "dev": data["optional-dependencies"]["dev"]}


@pytest.mark.parametrize(
    ("lock", "groups"), [("runtime", ["runtime"]), ("dev", ["runtime", "dev"])]
)
def test_every_declared_dependency_is_pinned_inside_its_range(lock: str, groups: list[str]) -> None:
    pins = _pins(ROOT / "requirements" / f"{lock}.txt")
    declared = [Requirement(r) for g in groups for r in _project()[g]]
    for req in declared:
        name = canonicalize_name(req.name)
        assert name in pins, f"{req.name} is declared in pyproject.toml but not locked: make lock"
        assert req.specifier.contains(pins[name], prereleases=True), (
            f"{req.name}=={pins[name]} in requirements/{lock}.txt is outside {req.specifier}"
        )


def test_every_pin_carries_hashes() -> None:
    for lock in ("runtime", "dev"):
        text = (ROOT / "requirements" / f"{lock}.txt").read_text()
        blocks = re.split(r"\n(?=[A-Za-z0-9])", text)
        for block in blocks:
            if _PIN.match(block):
                assert "--hash=sha256:" in block, f"requirements/{lock}.txt: {block.split()[0]}"


def test_runtime_and_dev_locks_agree() -> None:
    runtime, dev = _pins(ROOT / "requirements/runtime.txt"), _pins(ROOT / "requirements/dev.txt")
    for name, version in runtime.items():
        assert dev.get(name) == version, f"{name}: runtime {version}, dev {dev.get(name)}"


def test_the_running_environment_is_the_lock() -> None:
    """The suite runs in exactly the locked set (scripts/setup), not whatever resolved today."""
    pins = _pins(ROOT / "requirements/dev.txt")
    for name, version in pins.items():
        if name in {"pip", "setuptools", "wheel"}:
            continue  # the venv's own tools; pinned too, but a developer may bump pip by hand
        installed = Version(metadata.version(name))
        assert installed == version, f"{name}: installed {installed}, locked {version}"
