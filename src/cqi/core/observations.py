"""The one rule for what an observation and a reward may be, used by every path (``observe``,
``act``, ``predict``, ``learn``, ``evaluate``, ``TreePolicy``).

An observation is a 1-D array (or sequence) of ``n_features`` real numbers: float32 and float64
arrays are used as they are (the compiled kernels take both); booleans, integers and other
float widths (float16, longdouble) are converted to float64; complex numbers, strings and
objects are refused. Values must be finite (NaN and infinity are refused where they are
checked: by the kernels while learning, and before routing in ``predict``).

A reward is a real number: a Python or numpy bool, int or float, or a 0-d real array (not a
string, not complex).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

REAL_KINDS = "biuf"  # numpy dtype kinds that are real numbers
USED_AS_IS = "fd"  # dtype chars of float32 and float64


def _shown(value: Any) -> str:
    text = " ".join(repr(value).split())  # one line, whatever numpy's repr does
    return text if len(text) <= 80 else text[:77] + "..."


def as_observation(obs: Any, n_features: int, *, batch: bool = False, finite: bool = False) -> np.ndarray:
    """``obs`` as a float32 or float64 array of shape ``(n_features,)`` (``batch``: also
    ``(n, n_features)``), or a ``ValueError`` naming what it is and what is expected."""
    want = f"({n_features},)" + (f" or (n, {n_features})" if batch else "")
    try:
        x = np.asarray(obs)
    except (TypeError, ValueError):
        x = None
    if x is None or x.dtype.kind not in REAL_KINDS:
        kind = "no array" if x is None else f"dtype {x.dtype}"
        raise ValueError(
            f"observation {_shown(obs)} ({kind}) is not an array of real numbers; "
            f"expected shape {want} of float32 or float64 (other real dtypes are converted)"
        )
    if x.dtype.char not in USED_AS_IS:
        x = x.astype(np.float64)
    shape_ok = x.shape == (n_features,) or (batch and x.ndim == 2 and x.shape[1] == n_features)
    if not shape_ok:
        raise ValueError(
            f"observation {_shown(obs)} has shape {x.shape} and dtype {x.dtype}; expected shape {want} "
            "of real numbers (check the environment's observation space)"
        )
    if finite and not np.isfinite(x).all():
        raise ValueError(f"observation {_shown(obs)} contains NaN or infinity; every value must be finite")
    return np.ascontiguousarray(x)


def is_plain_observation(obs: Any, n_features: int) -> bool:
    """True for what the loops pass to the kernels without a copy: a C-contiguous 1-D float32 or
    float64 array of the right length (the check of the per-step fast path)."""
    return (
        type(obs) is np.ndarray
        and obs.ndim == 1
        and obs.dtype.char in USED_AS_IS
        and obs.shape[0] == n_features
        and obs.flags.c_contiguous
    )


def finite_return(total: float) -> float:
    """An episode's return, or a ``ValueError`` when a reward in it was not finite (NaN or inf
    would make every mean, and so every comparison of trees, meaningless)."""
    if not math.isfinite(total):
        raise ValueError(f"an episode's return is {total}: the environment gave a reward that is not finite")
    return total


def as_reward(reward: Any) -> float:
    """``reward`` as a float, or a ``ValueError`` when it is not a real number."""
    if type(reward) is float:
        return reward
    ok = isinstance(reward, (int, float, np.integer, np.floating, np.bool_))
    if not ok and isinstance(reward, np.ndarray) and reward.ndim == 0 and reward.dtype.kind in REAL_KINDS:
        ok = True
    if not ok:
        raise ValueError(
            f"reward {_shown(reward)} ({type(reward).__name__}) is not a real number; "
            "the environment must return an int or a float"
        )
    return float(reward)
