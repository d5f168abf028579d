"""Names that are safe to show: feature and action names reach terminals (``cqi show``), pages
(the studio) and source code (``to_python``), so none may hold a character that acts instead of
showing: a control character (ANSI escapes retitle and clear a terminal; a newline forges tree
lines), a format character (bidirectional overrides, zero-width characters), a line or paragraph
separator (``str.splitlines`` breaks on them) or a lone surrogate (not encodable as UTF-8).

Policies refuse such names wherever they are built (:class:`cqi.TreePolicy`, so the loader, the
learners and the editing API too); the exports escape them anyway (:func:`escaped`), so that a name
changed on a policy after it was built still cannot act.
"""

from __future__ import annotations

import unicodedata

UNSAFE = {
    "Cc": "a control character",
    "Cf": "a format character",
    "Cs": "a surrogate",
    "Zl": "a line separator",
    "Zp": "a paragraph separator",
}


def first_unsafe(text: str) -> str | None:
    """The first character of ``text`` that may not be shown as it is, or None."""
    if text.isprintable():  # (the fast path: printable text holds none of them)
        return None
    return next((ch for ch in text if unicodedata.category(ch) in UNSAFE), None)


def code_point(ch: str) -> str:
    return f"U+{ord(ch):04X}"


def escaped(text: str) -> str:
    """``text`` with every unsafe character written as a Python escape (``\\x1b``, ``\\n``,
    ``\\u202e``), everything else as it is."""
    if first_unsafe(text) is None:
        return text
    return "".join(
        ch.encode("unicode_escape", "backslashreplace").decode("ascii") if unicodedata.category(ch) in UNSAFE else ch
        for ch in text
    )


def unsafe_name_problem(names: list[str], key: str) -> str | None:
    """Why one of ``names`` (the list ``key``: ``feature_names`` or ``action_names``) may not be
    used, or None when all are safe."""
    for i, name in enumerate(names):
        ch = first_unsafe(name)
        if ch is not None:
            shown = escaped(name[:40]) + ("..." if len(name) > 40 else "")
            kind = UNSAFE[unicodedata.category(ch)]
            return (
                f'{key}[{i}] "{shown}" holds {kind} ({code_point(ch)}); names are shown in terminals and pages, '
                "so they may hold no control, format or line-separator characters: rename it"
            )
    return None
