"""Exceptions of the public API."""

from __future__ import annotations


class PolicyFormatError(ValueError):
    """A policy or learner file, or a dict meant to become one, is malformed.

    The message names what is wrong and where; loading never executes anything from a file.
    """
