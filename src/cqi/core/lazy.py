"""Submodules imported on first use: ``cqi.core.seeding`` after ``import cqi`` works as it did when
``import cqi`` imported everything, without every command paying for every module (PEP 562)."""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any


def submodules(package: str) -> Callable[[str], Any]:
    """A module ``__getattr__`` for ``package``: an unknown attribute is its submodule of that
    name, imported then; else ``AttributeError`` as usual."""

    def __getattr__(name: str) -> Any:
        if not name.startswith("__"):
            try:
                return importlib.import_module(f"{package}.{name}")
            except ModuleNotFoundError as e:
                if e.name != f"{package}.{name}":
                    raise
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    return __getattr__
