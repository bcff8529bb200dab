"""``lidar_ips.outputs``: outputs replaced only when complete, refused when unsafe."""

from __future__ import annotations

import io
import os
import stat
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from lidar_ips.errors import OutputError
from lidar_ips.outputs import OutputSet, check_output_folder, check_outputs


def unwritable_folder(tmp_path: Path) -> Iterator[Path]:
    """A folder no file can be created in, for this user: a read-only folder, or for root
    (who writes anywhere permissions allow) ``/sys``, which refuses new files to anyone."""
    if os.geteuid() != 0:
        folder = tmp_path / "ro"
        folder.mkdir()
        folder.chmod(0o500)
        yield folder
        folder.chmod(0o700)
        return
    folder = Path("/sys")
    try:
        fd = os.open(folder / "lidar-ips-test-probe", os.O_WRONLY | os.O_CREAT | os.O_EXCL)
    except OSError:
        yield folder
        return
    os.close(fd)  # pragma: no cover - a /sys that takes files: nothing to test against
    pytest.skip("no folder refuses files to root here")


@pytest.fixture
def ro_folder(tmp_path: Path) -> Iterator[Path]:
    yield from unwritable_folder(tmp_path)


def leftovers(folder: Path) -> list[str]:
    """Temporary files of OutputSet left in ``folder``."""
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".part"))


# --------------------------------------------------------------------------- writing


def test_target_replaced_only_at_commit(tmp_path: Path) -> None:
    target = tmp_path / "poses.csv"
    target.write_text("old\n")
    with OutputSet() as outs:
        f = outs.text("-o/--output", target)
        f.write("new\n")
        f.flush()
        assert target.read_text() == "old\n"  # written beside, not over it
        assert len(leftovers(tmp_path)) == 1
        outs.commit()
    assert target.read_text() == "new\n"
    assert leftovers(tmp_path) == []
    assert outs.committed == [str(target)]


@pytest.mark.parametrize("failure", [RuntimeError("boom"), KeyboardInterrupt()])
def test_failure_or_ctrl_c_leaves_the_previous_file(tmp_path: Path, failure: BaseException) -> None:
    target = tmp_path / "poses.csv"
    target.write_text("old\n")
    new = tmp_path / "new.csv"
    with pytest.raises(type(failure)), OutputSet() as outs:
        outs.text("-o", target).write("partial")
        outs.binary("--truth", new).write(b"partial")
        raise failure
    assert target.read_text() == "old\n"
    assert not new.exists()
    assert leftovers(tmp_path) == []


def test_abort_without_commit_is_the_default(tmp_path: Path) -> None:
    target = tmp_path / "c.json"
    with OutputSet() as outs:
        outs.write("-o", target, "{}")
    assert not target.exists() and leftovers(tmp_path) == []


def test_symlink_keeps_its_link_and_mode_is_kept(tmp_path: Path) -> None:
    real = tmp_path / "real.csv"
    real.write_text("old")
    real.chmod(0o640)
    link = tmp_path / "link.csv"
    link.symlink_to(real)
    with OutputSet() as outs:
        outs.write("-o", link, "new")
        outs.commit()
    assert link.is_symlink() and real.read_text() == "new"
    assert stat.S_IMODE(real.stat().st_mode) == 0o640


def test_dash_is_standard_output(monkeypatch: pytest.MonkeyPatch) -> None:
    buf = io.StringIO()
    monkeypatch.setattr(sys, "stdout", buf)
    with OutputSet() as outs:
        outs.text("-o", "-").write("row\n")
        outs.commit()
    assert buf.getvalue() == "row\n" and outs.committed == []


def test_commit_is_idempotent_and_abort_after_commit_does_nothing(tmp_path: Path) -> None:
    target = tmp_path / "a.bin"
    outs = OutputSet()
    outs.write("-o", target, b"\x01\x02")
    outs.commit()
    outs.commit()
    outs.abort()
    assert target.read_bytes() == b"\x01\x02"


# --------------------------------------------------------------------------- checks


def test_output_naming_an_input_is_refused_in_every_spelling(tmp_path: Path) -> None:
    capture = tmp_path / "c.x2t"
    capture.write_bytes(b"capture")
    hard = tmp_path / "hard.x2t"
    os.link(capture, hard)
    soft = tmp_path / "soft.x2t"
    soft.symlink_to(capture)
    sub = tmp_path / "sub"
    sub.mkdir()
    spellings = [capture, hard, soft, sub / ".." / "c.x2t"]
    for out in spellings:
        with pytest.raises(OutputError, match="same file as capture"):
            check_outputs([("-o/--output", out)], [("capture", capture)])
    # The input given through a link is the same file too.
    with pytest.raises(OutputError, match="refusing to overwrite an input"):
        check_outputs([("--csv", capture)], [("FILE", soft)])
    assert capture.read_bytes() == b"capture"


def test_two_outputs_naming_one_file_are_refused(tmp_path: Path) -> None:
    a = tmp_path / "a.csv"
    with pytest.raises(OutputError, match="-o and --truth both name"):
        check_outputs([("-o", a), ("--truth", tmp_path / "." / "a.csv")])


def test_directory_missing_folder_and_device_are_refused(tmp_path: Path) -> None:
    with pytest.raises(OutputError, match="is a directory, expected a file name"):
        check_outputs([("-o", tmp_path)])
    with pytest.raises(OutputError, match=r"folder .* does not exist"):
        check_outputs([("-o", tmp_path / "missing" / "p.csv")])
    with pytest.raises(OutputError, match="not a regular file"):
        check_outputs([("-o", "/dev/null")])
    file_as_folder = tmp_path / "f"
    file_as_folder.write_text("")
    with pytest.raises(OutputError, match="is not a folder"):
        check_outputs([("-o", file_as_folder / "p.csv")])


def test_unwritable_folder_is_refused(ro_folder: Path) -> None:
    with pytest.raises(OutputError, match="cannot write in folder"):
        check_outputs([("--truth", ro_folder / "t.csv")])
    with pytest.raises(OutputError, match="cannot write in folder"):
        check_output_folder("--plots", ro_folder / "plots")


def test_what_is_fine_passes_and_leaves_nothing(tmp_path: Path) -> None:
    check_outputs([("-o", tmp_path / "new.csv"), ("--csv", "-"), ("--record", None)],
                  [("FILE", "-"), ("--calibration", None)])  # fmt: skip
    check_output_folder("--plots", tmp_path / "plots")  # created later, by the command
    check_output_folder("--plots", tmp_path)
    assert list(tmp_path.iterdir()) == []  # the probes are gone
    f = tmp_path / "f"
    f.write_text("")
    with pytest.raises(OutputError, match="is not a folder"):
        check_output_folder("--plots", f)
