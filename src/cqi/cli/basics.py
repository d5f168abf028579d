"""What every command's parser needs and nothing more: the error type, the one-line parser,
whole-number flags and output paths checked before any work. Kept apart from
:mod:`cqi.cli.common` (learners, environments), so that ``cqi show`` and ``cqi edit`` start
without importing the training stack."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, NoReturn


class UsageError(ValueError):
    """A mistake in how the command was called (a ``ValueError``: ``main`` prints it as one line)."""


class OneLineParser(argparse.ArgumentParser):
    """argparse, with its errors on one line (no usage block): ``cqi train: error: ...``."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def at_least(low: int, high: int | None = None) -> Any:
    """An argparse ``type`` for whole numbers >= ``low`` (and <= ``high`` when given)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}") from None
        if high is not None and not low <= value <= high:
            raise argparse.ArgumentTypeError(f"must be a whole number in [{low}, {high}], got {value}")
        if value < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}, got {value}")
        return value

    parse.__name__ = f"whole number >= {low}"
    return parse


# -- outputs, checked before any work -------------------------------------------------------
def output_file(flag_name: str, path: str, suffixes: tuple[str, ...] = ()) -> Path:
    """``path`` as a file the command may write: its folder exists, it is not a folder itself,
    and its suffix is one of ``suffixes`` (when given)."""
    out = Path(path)
    if out.is_dir():
        raise UsageError(f"{flag_name} {path}: is a folder; give a file name")
    if not out.parent.is_dir():
        raise UsageError(f"{flag_name} {path}: the folder {out.parent} does not exist; create it first")
    if suffixes and out.suffix.lower() not in suffixes:
        raise UsageError(f"{flag_name} {path}: give a file ending in {' or '.join(suffixes)}")
    return out


def output_dir(flag_name: str, path: str) -> Path:
    """``path`` as a folder the command may write into (made, with its parents, if missing)."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise UsageError(f"{flag_name} {path}: is a file, not a folder; give a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UsageError(f"{flag_name} {path}: cannot make the folder ({e.strerror or e})") from None
    return out
