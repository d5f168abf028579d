"""How much random work a property test does: fewer examples in the plain-Python run.

``tests/test_nojit.py`` runs the core tests again with ``NUMBA_DISABLE_JIT=1``, where every
kernel is interpreted and about a hundred times slower. There the same properties are checked on
fewer random cases (a sample of what the compiled run covers in full).
"""

from __future__ import annotations

import os

NO_JIT = os.environ.get("NUMBA_DISABLE_JIT") == "1"


def examples(n: int) -> int:
    """``n`` hypothesis examples compiled, an eighth of them (at least 5) in plain Python."""
    return max(5, n // 8) if NO_JIT else n


def steps(n: int, plain: int) -> int:
    """``n`` training steps compiled, ``plain`` in plain Python: a shorter run of the same
    kernels (``plain`` chosen so that what the test asserts still holds: the tree still splits)."""
    return plain if NO_JIT else n


def sizes(compiled: tuple[int, ...], plain: tuple[int, ...]) -> tuple[int, ...]:
    """Problem sizes a test goes through: all of ``compiled`` compiled, ``plain`` (the smaller
    ones, which run the same code) in plain Python."""
    return plain if NO_JIT else compiled
