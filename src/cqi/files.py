"""Writing files so that they are either whole or untouched, and reading small files safely.

Everything the package writes (policies, metrics, checkpoints, reports, figures, presets) goes
through :func:`atomic_output`: the bytes go to a temporary file in the target's own folder, which
replaces the target (``os.replace``, atomic on POSIX and Windows) only once it is complete and
flushed to disk. An interruption at any moment (Ctrl-C, a crash, a full disk) leaves the earlier
file as it was and no temporary file behind. Files that belong together (a training run's folder)
are replaced together by a :class:`FileSet`: written beside their targets, swapped in whole.

:func:`read_regular` reads a small text file a user names (a preset file) as policies are read
(:mod:`cqi.policy.io`): only a regular file, checked before it is opened and again on the open
descriptor (opened non-blocking, so a named pipe can never block), and at most ``max_bytes``.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import stat
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO, Any

_UMASK = os.umask(0)
os.umask(_UMASK)


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike[str], mode: str = "wb", **open_kwargs: Any) -> Iterator[IO[Any]]:
    """A file object to write ``path``'s new content into; ``path`` is replaced when the block
    ends without an exception, and left as it was otherwise."""
    from cqi.interrupts import sigint_blocked

    target = Path(path)
    if target.is_dir():
        raise IsADirectoryError(f"{target} is a folder; give a file name")
    folder = target.parent
    if not folder.is_dir():
        raise FileNotFoundError(f"the folder {folder} does not exist; create it first")
    tmp: str | None = None
    handle: IO[Any] | None = None
    try:
        with sigint_blocked():  # a Ctrl-C between making the temporary file and knowing its name would leave it
            fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{target.name}.", suffix=".tmp")
            handle = os.fdopen(fd, mode, **open_kwargs)
        with handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes the file private; give it the usual mode
        os.replace(tmp, target)
    except BaseException:
        if handle is not None:
            with contextlib.suppress(OSError):
                handle.close()
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
        raise


def write_text(path: str | os.PathLike[str], text: str) -> Path:
    """``path`` holds ``text`` (UTF-8), written atomically."""
    with atomic_output(path, "w", encoding="utf-8") as handle:
        handle.write(text)
    return Path(path)


def write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """``path`` holds ``data``, written atomically."""
    with atomic_output(path, "wb") as handle:
        handle.write(data)
    return Path(path)


def save_figure(figure: Any, path: str | os.PathLike[str], **savefig_kwargs: Any) -> Path:
    """A matplotlib figure saved atomically; the format comes from the file's suffix."""
    target = Path(path)
    fmt = savefig_kwargs.pop("format", None) or target.suffix.lstrip(".").lower() or None
    with atomic_output(target, "wb") as handle:
        figure.savefig(handle, format=fmt, **savefig_kwargs)
    return target


_KINDS = (
    (stat.S_ISDIR, "a folder"),
    (stat.S_ISFIFO, "a named pipe (FIFO)"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISSOCK, "a socket"),
)


class UnreadableFile(ValueError):
    """A file :func:`read_regular` refuses or cannot read; the message names it and why."""


def file_kind(mode: int) -> str:
    """What a ``st_mode`` is, in words ("a named pipe (FIFO)", ...)."""
    return next((name for test, name in _KINDS if test(mode)), "not a regular file")


class FileTooLarge(UnreadableFile):
    """A file :func:`open_regular` or :func:`read_regular` refuses for its size (``size`` bytes,
    or at least that many)."""

    def __init__(self, name: str, size: int, max_bytes: int) -> None:
        super().__init__(f"{name} holds more than {max_bytes} bytes")
        self.size = size


def open_regular(path: str | os.PathLike[str], max_bytes: int, what: str = "") -> IO[bytes]:
    """``path`` opened for reading in binary if it is a regular file (symbolic links followed) of
    at most ``max_bytes`` bytes; :class:`UnreadableFile` otherwise, naming it as ``what`` says
    ("the preset file x.toml is a named pipe (FIFO), not a regular file").

    The type is checked with ``stat`` before opening, so that no device or pipe is ever opened,
    and again with ``fstat`` on the descriptor, which is opened with ``O_NONBLOCK`` (a pipe put in
    place between the two checks cannot block the open either). The size is the size at opening
    time: readers must still cap what they read."""
    name = f"{what} {os.fspath(path)}".lstrip()
    try:
        info = os.stat(path)
    except (OSError, ValueError) as e:  # ValueError: a NUL in the path
        raise UnreadableFile(f"cannot read {name}: {getattr(e, 'strerror', None) or e}") from None
    if not stat.S_ISREG(info.st_mode):
        raise UnreadableFile(f"{name} is {file_kind(info.st_mode)}, not a regular file")
    if info.st_size > max_bytes:
        raise FileTooLarge(name, info.st_size, max_bytes)
    nonblocking = getattr(os, "O_NONBLOCK", 0)
    flags = os.O_RDONLY | nonblocking | getattr(os, "O_BINARY", 0) | getattr(os, "O_NOCTTY", 0)
    try:
        fd = os.open(path, flags)
    except OSError as e:
        raise UnreadableFile(f"cannot read {name}: {e.strerror or e}") from None
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):  # replaced between the two checks
            raise UnreadableFile(f"{name} is {file_kind(mode)}, not a regular file")
        if nonblocking:
            os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def read_regular(path: str | os.PathLike[str], max_bytes: int, what: str = "") -> bytes:
    """The bytes of ``path`` if :func:`open_regular` opens it; a file that grows while it is read
    is cut at ``max_bytes + 1`` bytes and refused."""
    name = f"{what} {os.fspath(path)}".lstrip()
    with open_regular(path, max_bytes, what) as handle:
        try:
            data = handle.read(max_bytes + 1)
        except OSError as e:
            raise UnreadableFile(f"cannot read {name}: {e.strerror or e}") from None
    if len(data) > max_bytes:
        raise FileTooLarge(name, len(data), max_bytes)
    return data


STAGING_PREFIX = ".cqi-staging-"


class FileSet:
    """Files that make one unit in a folder (a training run: its policy, metrics, episodes and
    pictures), replaced together so that the folder never holds parts of two units.

    Write every file of the new unit to :meth:`path` (a staging folder inside ``folder``: the
    same filesystem), then :meth:`commit` moves each over its target and removes the files of
    ``names`` (every file a unit may hold: any list the caller gives) that this unit did not
    write, with Ctrl-C held back until all of it is done (:func:`cqi.interrupts.sigint_blocked`).
    Until the commit the folder is untouched; if the block ends in an exception (Ctrl-C
    included), the staging folder is removed and the folder keeps its earlier unit whole. Other
    files in the folder (a user's own) are never touched. A staging folder left by a killed
    process (``kill -9``) is removed by the next FileSet in that folder.

    Use as ``with FileSet(out, names) as files: save(files.path("policy.json")); ...``; the
    commit happens when the block ends without an exception.
    """

    def __init__(self, folder: str | os.PathLike[str], names: Iterable[str] = ()) -> None:
        self.folder = Path(folder)
        self.names = list(dict.fromkeys(names))
        self.staged: list[str] = []
        self.staging: Path | None = None

    def __enter__(self) -> FileSet:
        from cqi.interrupts import sigint_blocked

        remove_dead_staging(self.folder)
        try:
            with sigint_blocked():  # (a Ctrl-C between making the folder and knowing it would leave it behind)
                self.staging = Path(tempfile.mkdtemp(dir=self.folder, prefix=f"{STAGING_PREFIX}{os.getpid()}-"))
        except BaseException:  # the held Ctrl-C, given once the folder is known
            self.discard()
            raise
        return self

    def path(self, name: str) -> Path:
        """Where to write the file ``name`` of the new unit (a plain file name)."""
        if self.staging is None:
            raise RuntimeError("FileSet.path() is for inside its with block")
        if Path(name).name != name or name in ("", ".", ".."):
            raise ValueError(f"a FileSet holds plain file names, got {name!r}")
        if name not in self.staged:
            self.staged.append(name)
        return self.staging / name

    def commit(self) -> list[Path]:
        """Swap the new unit in (see the class docstring); returns its files' final paths."""
        from cqi.interrupts import sigint_blocked

        assert self.staging is not None
        written = [n for n in self.staged if (self.staging / n).exists()]
        with sigint_blocked():
            try:
                for name in written:
                    os.replace(self.staging / name, self.folder / name)
                for name in self.names:
                    if name not in written:
                        with contextlib.suppress(FileNotFoundError):
                            os.unlink(self.folder / name)
                sync_folder(self.folder)
            finally:
                self.discard()
        return [self.folder / name for name in written]

    def discard(self) -> None:
        """Remove the staging folder and whatever is still in it (Ctrl-C held back meanwhile)."""
        from cqi.interrupts import sigint_blocked

        if self.staging is not None:
            with sigint_blocked():
                shutil.rmtree(self.staging, ignore_errors=True)
                self.staging = None

    def __exit__(self, kind: type[BaseException] | None, *exc: object) -> None:
        if kind is None:
            self.commit()
        else:
            self.discard()


def sync_folder(folder: Path) -> None:
    """Flush a folder's entries (the renames in it) to disk, where the OS allows it."""
    with contextlib.suppress(OSError, AttributeError):
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def remove_dead_staging(folder: Path) -> None:
    """Remove staging folders of FileSets whose process no longer runs (killed mid-write)."""
    for entry in folder.glob(f"{STAGING_PREFIX}*"):
        pid = entry.name[len(STAGING_PREFIX) :].partition("-")[0]
        if pid.isdigit() and int(pid) != os.getpid() and not process_alive(int(pid)):
            shutil.rmtree(entry, ignore_errors=True)


def process_alive(pid: int) -> bool:
    """Whether process ``pid`` runs (True when the OS cannot tell, or on Windows, where
    ``os.kill(pid, 0)`` would end it)."""
    if os.name == "nt":
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True  # (someone else's, or the OS cannot say: keep it)
    return True
