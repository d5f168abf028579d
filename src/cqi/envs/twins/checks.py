"""What the twins of Box-action environments check of an instance before they follow it."""

from __future__ import annotations

import numpy as np
from gymnasium.spaces import Box


def plain(*values: object) -> bool:
    """Whether every value is a Python int or float (the types whose arithmetic the twins follow;
    a numpy scalar would change NumPy's promotions)."""
    return all(type(v) in (int, float) for v in values)


def one_float32(space: object) -> bool:
    """Whether ``space`` is a ``Box`` of one float32 value (the action the twins read)."""
    return isinstance(space, Box) and space.shape == (1,) and space.dtype == np.float32
