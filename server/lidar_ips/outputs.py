"""Outputs that never destroy what the user owns (the CLI now, the gateway's exports later).

Three rules, in the order a command applies them (``docs/cli.md``, "Output safety"):

1. **Checked before any work.** :func:`check_outputs` refuses, before anything is opened for
   writing and before the (possibly long) work starts: an output naming a directory, one in
   a missing folder or in a folder that cannot be written (tested by creating and removing
   a file there, the only test that holds for root and read-only mounts alike), one that is
   an existing non-regular file (``/dev/null``, a FIFO, a serial port: a rename would
   replace the node itself), one that resolves to the same file as any input of the run
   (``os.path.samefile`` for files that exist, resolved paths for the others), and two
   outputs naming the same file.
2. **Written beside, renamed when complete.** :class:`OutputSet` writes each output to a
   hidden temporary file in the target's own folder (same file system, so the rename is
   atomic), and :meth:`OutputSet.commit` flushes, ``fsync``s and ``os.replace``s each over
   its target. Until then the previous file is untouched: an error, a Ctrl-C or a run that
   produced nothing usable ends with :meth:`OutputSet.abort`, which deletes the temporary
   files. A symlinked target keeps its link: the file it points to is replaced. An existing
   target's permission bits are kept; a new one gets ``0o666`` less the umask.
3. **``-`` is standard output**, written directly (it cannot be taken back).

The one exception is data that cannot be read again (a live serial recording): the caller
commits what was read even after an error or Ctrl-C, and says so.
"""

from __future__ import annotations

import contextlib
import io
import os
import stat
import sys
import uuid
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType
from typing import BinaryIO, TextIO

from lidar_ips.errors import OutputError

STDIO_PATH = "-"

Named = tuple[str, "str | os.PathLike[str] | None"]
"""``(label, path)``: the option or role that names a file (``-o/--output``), for messages."""


def _real(path: str | os.PathLike[str]) -> Path:
    return Path(os.path.realpath(os.fspath(path)))


def _same(a: str | os.PathLike[str], b: str | os.PathLike[str]) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:  # one does not exist (yet): compare where they would be
        return _real(a) == _real(b)


def check_writable_folder(label: str, folder: str | os.PathLike[str], *, shown: str) -> None:
    """Raise :class:`OutputError` unless a file can be created in ``folder`` (probed)."""
    f = Path(folder)
    if not f.exists():
        raise OutputError(f"{label} {shown}: folder {f} does not exist")
    if not f.is_dir():
        raise OutputError(f"{label} {shown}: {f} is not a folder")
    probe = f / f".lidar-ips-probe.{os.getpid()}.{uuid.uuid4().hex[:8]}"
    try:
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except OSError as exc:
        raise OutputError(
            f"{label} {shown}: cannot write in folder {f}: {exc.strerror or exc}"
        ) from exc
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(probe)


def check_outputs(outputs: Sequence[Named], inputs: Sequence[Named] = ()) -> None:
    """Refuse unsafe outputs before any work (rule 1 of the module docstring).

    ``outputs`` and ``inputs`` are ``(label, path)`` pairs; a None path (option not given)
    and ``-`` (standard input/output) are skipped. Raises :class:`OutputError` naming the
    option, the path and what is wrong.
    """
    given = [(label, os.fspath(p)) for label, p in outputs if p is not None]
    files = [(label, p) for label, p in given if p != STDIO_PATH]
    sources = [(label, os.fspath(p)) for label, p in inputs if p is not None]
    sources = [(label, p) for label, p in sources if p != STDIO_PATH]
    for i, (label, path) in enumerate(files):
        target = _real(path)
        if target.is_dir():
            raise OutputError(f"{label} {path}: is a directory, expected a file name")
        if target.exists() and not stat.S_ISREG(target.stat().st_mode):
            raise OutputError(
                f"{label} {path}: exists and is not a regular file (use '-' for stdout)"
            )
        for in_label, in_path in sources:
            if _same(path, in_path):
                raise OutputError(
                    f"{label} {path} is the same file as {in_label} {in_path}: "
                    f"refusing to overwrite an input"
                )
        for other_label, other in files[:i]:
            if _same(path, other):
                raise OutputError(f"{other_label} and {label} both name {path}")
        check_writable_folder(label, target.parent, shown=path)


def check_output_folder(label: str, path: str | os.PathLike[str]) -> None:
    """Refuse, before any work, an output *folder* (``bench --plots DIR``) that is a file,
    or that does not exist and cannot be created because its parent is missing or cannot
    be written; an existing folder must be writable. Nothing is created here."""
    shown = os.fspath(path)
    target = _real(path)
    if target.exists():
        if not target.is_dir():
            raise OutputError(f"{label} {shown}: is not a folder")
        check_writable_folder(label, target, shown=shown)
        return
    check_writable_folder(label, target.parent, shown=shown)


class _Pending:
    """One output being written to its temporary file."""

    def __init__(self, label: str, path: str) -> None:
        self.label = label
        self.path = path
        self.target = _real(path)
        self.tmp = self.target.with_name(
            f".{self.target.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.part"
        )
        try:
            # os.open with 0o666 keeps the user's umask (mkstemp would force 0600).
            fd = os.open(self.tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except OSError as exc:
            raise OutputError(f"{label} {path}: cannot write: {exc.strerror or exc}") from exc
        with contextlib.suppress(OSError):
            os.chmod(fd, stat.S_IMODE(os.stat(self.target).st_mode))  # keep the old mode
        self.raw: BinaryIO = os.fdopen(fd, "wb")
        self.wrapper: io.TextIOWrapper | None = None

    def commit(self) -> None:
        try:
            if self.wrapper is not None:
                self.wrapper.flush()
                self.wrapper.detach()
                self.wrapper = None
            self.raw.flush()
            os.fsync(self.raw.fileno())
            self.raw.close()
            os.replace(self.tmp, self.target)
        except OSError as exc:
            self.discard()
            raise OutputError(
                f"{self.label} {self.path}: cannot write: {exc.strerror or exc}"
            ) from exc
        _fsync_folder(self.target.parent)

    def discard(self) -> None:
        with contextlib.suppress(OSError, ValueError):
            if self.wrapper is not None:
                self.wrapper.close()  # closes the raw file too
            self.raw.close()
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.tmp)


def _fsync_folder(folder: Path) -> None:
    # The rename is durable only once the folder's entry is on disk (POSIX).
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


class OutputSet:
    """The outputs of one run, committed together when the run has succeeded.

    ::

        with OutputSet() as outs:
            f = outs.text("-o/--output", "poses.csv")
            ...                      # write; an exception or Ctrl-C leaves poses.csv as it was
            outs.commit()            # now every output replaces its target

    Leaving the ``with`` block without :meth:`commit` (an exception, a Ctrl-C, or a run that
    decided its result is not usable) aborts: the temporary files are deleted and every
    target is left as it was. ``committed`` lists the paths replaced, in order.
    """

    def __init__(self) -> None:
        self._pending: list[_Pending] = []
        self._stdout_used = False
        self._done = False
        self.committed: list[str] = []

    def binary(self, label: str, path: str | os.PathLike[str]) -> BinaryIO:
        """A binary stream for ``path`` (``-``: standard output's buffer, written directly)."""
        p = os.fspath(path)
        if p == STDIO_PATH:
            self._stdout_used = True
            return sys.stdout.buffer
        pending = _Pending(label, p)
        self._pending.append(pending)
        return pending.raw

    def text(
        self,
        label: str,
        path: str | os.PathLike[str],
        *,
        encoding: str = "utf-8",
        newline: str | None = "",
    ) -> TextIO:
        """A text stream for ``path`` (``-``: standard output). ``newline=""`` writes the
        line ends given (``csv`` wants that)."""
        p = os.fspath(path)
        if p == STDIO_PATH:
            self._stdout_used = True
            return sys.stdout
        pending = _Pending(label, p)
        self._pending.append(pending)
        pending.wrapper = io.TextIOWrapper(pending.raw, encoding=encoding, newline=newline)
        return pending.wrapper

    def write(self, label: str, path: str | os.PathLike[str], data: str | bytes) -> None:
        """The whole content of one output at once (a document, a plot)."""
        if isinstance(data, str):
            self.text(label, path).write(data)
        else:
            self.binary(label, path).write(data)

    def commit(self) -> None:
        """Flush, ``fsync`` and rename every output over its target (idempotent).

        Outputs are renamed one after the other, in the order they were opened: a failure
        of one (disk full at ``fsync``) leaves the earlier ones replaced and the later ones
        as they were, and raises :class:`OutputError` naming it."""
        if self._done:
            return
        self._done = True
        self._flush_stdout()
        for i, pending in enumerate(self._pending):
            try:
                pending.commit()
            except OutputError:
                for rest in self._pending[i + 1 :]:
                    rest.discard()
                raise
            self.committed.append(pending.path)

    def abort(self) -> None:
        """Delete every temporary file; every target stays as it was (idempotent)."""
        if self._done:
            return
        self._done = True
        with contextlib.suppress(OSError, ValueError):
            self._flush_stdout()
        for pending in self._pending:
            pending.discard()

    def _flush_stdout(self) -> None:
        if self._stdout_used:
            sys.stdout.flush()
            buffer = getattr(sys.stdout, "buffer", None)
            if buffer is not None:
                buffer.flush()

    def __enter__(self) -> OutputSet:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.abort()  # no-op after commit
