"""Writing files so that they are either whole or untouched, and reading small files safely.

Everything the package writes (policies, metrics, checkpoints, reports, figures, presets) goes
through :func:`atomic_output`: the bytes go to a temporary file in the target's own folder, which
replaces the target (``os.replace``, atomic on POSIX and Windows) only once it is complete and
flushed to disk. An interruption at any moment (Ctrl-C, a crash, a full disk) leaves the earlier
file as it was and no temporary file behind.

:func:`read_regular` reads a small text file a user names (a preset file) as policies are read
(:mod:`cqi.policy.io`): only a regular file, checked before it is opened and again on the open
descriptor (opened non-blocking, so a named pipe can never block), and at most ``max_bytes``.
"""

from __future__ import annotations

import contextlib
import os
import stat
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

_UMASK = os.umask(0)
os.umask(_UMASK)


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike[str], mode: str = "wb", **open_kwargs: Any) -> Iterator[IO[Any]]:
    """A file object to write ``path``'s new content into; ``path`` is replaced when the block
    ends without an exception, and left as it was otherwise."""
    target = Path(path)
    if target.is_dir():
        raise IsADirectoryError(f"{target} is a folder; give a file name")
    folder = target.parent
    if not folder.is_dir():
        raise FileNotFoundError(f"the folder {folder} does not exist; create it first")
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{target.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, mode, **open_kwargs) as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes the file private; give it the usual mode
        os.replace(tmp, target)
    except BaseException:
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


def read_regular(path: str | os.PathLike[str], max_bytes: int, what: str = "") -> bytes:
    """The bytes of ``path`` if it is a regular file (symbolic links followed) of at most
    ``max_bytes`` bytes; :class:`UnreadableFile` otherwise, naming it as ``what`` says ("the
    preset file x.toml is a named pipe (FIFO), not a regular file"). A pipe, device or folder is
    never opened for reading, and a file that grows while it is read is cut at ``max_bytes + 1``
    bytes and refused."""
    name = f"{what} {os.fspath(path)}".lstrip()
    try:
        info = os.stat(path)
    except (OSError, ValueError) as e:  # ValueError: a NUL in the path
        raise UnreadableFile(f"cannot read {name}: {getattr(e, 'strerror', None) or e}") from None
    if not stat.S_ISREG(info.st_mode):
        raise UnreadableFile(f"{name} is {file_kind(info.st_mode)}, not a regular file")
    too_big = f"{name} holds more than {max_bytes} bytes"
    if info.st_size > max_bytes:
        raise UnreadableFile(too_big)
    nonblocking = getattr(os, "O_NONBLOCK", 0)
    flags = os.O_RDONLY | nonblocking | getattr(os, "O_BINARY", 0) | getattr(os, "O_NOCTTY", 0)
    try:
        fd = os.open(path, flags)
    except OSError as e:
        raise UnreadableFile(f"cannot read {name}: {e.strerror or e}") from None
    with os.fdopen(fd, "rb") as handle:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):  # replaced between the two checks
            raise UnreadableFile(f"{name} is {file_kind(mode)}, not a regular file")
        try:
            data = handle.read(max_bytes + 1)
        except OSError as e:
            raise UnreadableFile(f"cannot read {name}: {e.strerror or e}") from None
    if len(data) > max_bytes:
        raise UnreadableFile(too_big)
    return data
