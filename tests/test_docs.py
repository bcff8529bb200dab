"""The documents tell the truth about the repository: every file they cite is in it."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = sorted([ROOT / "README.md", ROOT / "CHANGELOG.md", *(ROOT / "docs").rglob("*.md")])
# repository folders a backticked path may start with
TOP = ("docs/", "server/", "tests/", "benchmarks/", "scripts/", "examples/", "requirements/")
LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")
TICKED = re.compile(r"`((?:" + "|".join(re.escape(t) for t in TOP) + r")[^`\s*]+)`")


def _cited(path: Path) -> list[tuple[str, Path]]:
    text = path.read_text(encoding="utf-8")
    cited: list[tuple[str, Path]] = []
    for target in LINK.findall(text):
        if "://" in target or target.startswith("mailto:"):
            continue
        cited.append((target, (path.parent / target).resolve()))
    if "research" in path.parts:
        return cited  # the design notes quote other projects' paths in backticks
    for target in TICKED.findall(text):
        if any(ch in target for ch in "{}<>") or target.endswith(("NAME.py", "/")):
            continue  # a pattern ("benchmarks/NAME.py"), not a file
        cited.append((target, (ROOT / target.split(":")[0]).resolve()))
    return cited


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_cited_file_exists(doc: Path) -> None:
    missing = [target for target, resolved in _cited(doc) if not resolved.exists()]
    assert not missing, f"{doc.relative_to(ROOT)} cites files not in the repository: {missing}"


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_no_document_cites_the_team_folder(doc: Path) -> None:
    """``shared/`` is outside the repository: a reader of a clone cannot open it."""
    text = doc.read_text(encoding="utf-8")
    assert "shared/research" not in text and "../shared" not in text
