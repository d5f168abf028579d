"""The ``cqi`` command line (``cqi --help``); ``main`` is its entry point."""

from __future__ import annotations

from typing import Any

__all__ = ["main"]


def __getattr__(name: str) -> Any:
    if name == "main":  # (imported when used: ``cqi.cli.common`` and the rest need not load the commands)
        from cqi.cli.main import main

        return main
    raise AttributeError(f"module 'cqi.cli' has no attribute {name!r}")
