"""Exceptions of the public API."""

from __future__ import annotations


def first_line(error: BaseException) -> str:
    """The first line of an error's message (its type's name when it has none), for a one-line
    error that wraps it."""
    text = str(error).strip()
    return text.splitlines()[0] if text else type(error).__name__


class PolicyFormatError(ValueError):
    """A policy or learner file, or a dict meant to become one, is malformed.

    The message names what is wrong and where; loading never executes anything from a file.
    """
