"""Continuous actions as a recorded set: how a tree acts in a ``Box`` action space.

A tree's leaf chooses one of ``k`` actions; in a ``Box`` action space (Pendulum's torque,
MountainCarContinuous' force) action ``i`` is row ``i`` of an :class:`ActionSet`'s ``values``,
which the environment receives as an array of the space's shape and dtype. Learners, kernels and
compiled loops keep working with the index; only the edge that talks to the environment (and
``predict``) turns it into values.

A set is made from the space (:meth:`ActionSet.from_space`):

* ``values``: the actions given explicitly (one number per action for a one-dimensional space,
  else one list of ``d`` numbers each), inside the space's bounds;
* else ``bins``: per dimension, that many evenly spaced values from the low bound to the high
  one (``bins`` one number, or one per dimension); in several dimensions every combination of
  them while there are at most :data:`MAX_PRODUCT`, else the *axis set*: the centre of the box
  and, for each dimension, each of its values with the other dimensions at their centre
  (``1 + sum(bins - 1)`` actions; the centre is the value nearest to the middle of the bounds
  on each dimension's grid).

Every value is stored as the number the space's dtype holds (a float32 space's values are
float32 numbers), so what is recorded, what the tree acts and what the environment receives
agree exactly. The set is saved with the policy (``TreePolicy.to_dict()["action_set"]``).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np

MAX_PRODUCT = 64
MAX_ACTIONS = 4_096
DEFAULT_BINS = 5


class ActionSet:
    """``k`` continuous actions in a Box space: ``values`` (shape ``(k, d)``, float64 holding
    numbers of ``dtype``), the space's ``low``/``high`` (flat, ``d`` each), ``shape`` and
    ``dtype``; ``bins`` records how the set was made (None: given explicitly)."""

    def __init__(
        self,
        values: Any,
        low: Any,
        high: Any,
        shape: Sequence[int],
        dtype: Any = np.float32,
        bins: int | tuple[int, ...] | None = None,
    ) -> None:
        self.dtype = np.dtype(dtype)
        if self.dtype.kind != "f":
            raise ValueError(f"a continuous action space must hold floats, not {self.dtype}")
        self.shape = tuple(int(s) for s in shape)
        d = math.prod(self.shape)
        self.low = np.asarray(low, dtype=np.float64).reshape(-1)
        self.high = np.asarray(high, dtype=np.float64).reshape(-1)
        if self.low.shape != (d,) or self.high.shape != (d,):
            raise ValueError(f"the bounds must have {d} values each (the space's shape {self.shape})")
        table = np.asarray(values, dtype=np.float64)
        if table.ndim == 1 and d == 1:
            table = table[:, None]
        if table.ndim != 2 or table.shape[1] != d or not 1 <= len(table) <= MAX_ACTIONS:
            raise ValueError(
                f"actions must be 1 to {MAX_ACTIONS} actions of {d} value{'s' if d > 1 else ''} each, "
                f"got shape {table.shape}"
            )
        if not np.isfinite(table).all():
            raise ValueError("every action value must be finite")
        table = table.astype(self.dtype).astype(np.float64)  # the numbers the space's dtype holds
        outside = np.flatnonzero(((table < self.low) | (table > self.high)).any(axis=1))
        if len(outside):
            raise ValueError(
                f"action {int(outside[0])} {table[outside[0]].tolist()} lies outside the action space's bounds "
                f"[{self.low.tolist()}, {self.high.tolist()}]"
            )
        if len(np.unique(table, axis=0)) != len(table):
            raise ValueError("the actions must be different from each other")
        self.values = table
        self.values.flags.writeable = False
        self.bins = bins

    def with_values(self, values: Any) -> ActionSet:
        """Other actions in the same space (given explicitly: ``bins`` None)."""
        return ActionSet(values, self.low, self.high, self.shape, self.dtype)

    # -- size -------------------------------------------------------------------------------
    @property
    def n(self) -> int:
        return len(self.values)

    @property
    def dims(self) -> int:
        return self.values.shape[1]

    # -- acting -----------------------------------------------------------------------------
    def action(self, index: int) -> np.ndarray:
        """Action ``index`` as the environment takes it (a new array of ``shape`` and ``dtype``)."""
        return self.values[index].astype(self.dtype).reshape(self.shape)

    def actions(self, indices: np.ndarray) -> np.ndarray:
        """The actions of ``indices``, shape ``(n, *shape)``."""
        return self.values[np.asarray(indices, dtype=np.int64)].astype(self.dtype).reshape(-1, *self.shape)

    def index_of(self, action: Any) -> int | None:
        """The index of ``action`` in the set (exactly one of its rows), else None."""
        value = np.asarray(action, dtype=np.float64).reshape(-1)
        if value.shape != (self.dims,):
            return None
        matches = np.flatnonzero((self.values == value.astype(self.dtype).astype(np.float64)).all(axis=1))
        return int(matches[0]) if len(matches) else None

    def nearest(self, actions: np.ndarray) -> np.ndarray:
        """For each continuous action (rows), the index of the set's nearest one, distances in
        units of each dimension's range."""
        x = np.asarray(actions, dtype=np.float64).reshape(len(actions), self.dims)
        scale = np.where(self.high > self.low, self.high - self.low, 1.0)
        distance = (((x[:, None, :] - self.values[None, :, :]) / scale) ** 2).sum(axis=2)
        return np.argmin(distance, axis=1).astype(np.int64)

    def names(self) -> list[str]:
        """One readable name per action: its value (``+2``, ``-0.5``), or its values in brackets."""

        def one(v: float) -> str:
            return f"{v:+.4g}"

        if self.dims == 1:
            return [one(v) for v in self.values[:, 0]]
        return ["[" + ", ".join(one(v) for v in row) + "]" for row in self.values]

    def fits(self, space: Any) -> str | None:
        """Why this set cannot act in ``space`` (None: it can)."""
        if not isinstance(space, gym.spaces.Box):
            return f"the environment's action space {space} is not a Box"
        if tuple(space.shape) != self.shape:
            return f"the environment's actions have shape {tuple(space.shape)}, the policy's {self.shape}"
        low = np.asarray(space.low, dtype=np.float64).reshape(-1)
        high = np.asarray(space.high, dtype=np.float64).reshape(-1)
        if ((self.values < low) | (self.values > high)).any():
            return f"the policy's actions lie outside the environment's bounds [{low.tolist()}, {high.tolist()}]"
        return None

    # -- making and records -----------------------------------------------------------------
    @classmethod
    def from_space(
        cls, space: gym.spaces.Box, *, bins: int | Sequence[int] | None = None, values: Any = None
    ) -> ActionSet:
        """A set for ``space``: ``values`` when given, else a grid of ``bins`` (default
        :data:`DEFAULT_BINS`) per dimension (see the module docstring)."""
        if not isinstance(space, gym.spaces.Box):
            raise ValueError(f"an action set is for a Box action space, got {type(space).__name__}")
        low = np.asarray(space.low, dtype=np.float64).reshape(-1)
        high = np.asarray(space.high, dtype=np.float64).reshape(-1)
        if values is not None:
            return cls(values, low, high, space.shape, space.dtype)
        if not (np.isfinite(low).all() and np.isfinite(high).all()):
            raise ValueError(
                f"the action space {space} has infinite bounds: give the actions explicitly (actions=[...])"
            )
        per_dim = as_bins(DEFAULT_BINS if bins is None else bins, len(low))
        grids = [np.linspace(lo, hi, b) for lo, hi, b in zip(low, high, per_dim, strict=True)]
        if math.prod(per_dim) <= MAX_PRODUCT:
            table = np.array(list(itertools.product(*grids)), dtype=np.float64)
        else:
            centre = np.array([g[np.argmin(np.abs(g - (g[0] + g[-1]) / 2))] for g in grids])
            rows = [centre]
            for k, grid in enumerate(grids):
                for v in grid:
                    if v != centre[k]:
                        row = centre.copy()
                        row[k] = v
                        rows.append(row)
            table = np.array(rows)
        recorded = per_dim[0] if len(set(per_dim)) == 1 else tuple(per_dim)
        return cls(table, low, high, space.shape, space.dtype, bins=recorded)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (what a policy file records)."""
        out: dict[str, Any] = {
            "values": self.values.tolist(),
            "low": self.low.tolist(),
            "high": self.high.tolist(),
            "shape": list(self.shape),
            "dtype": self.dtype.name,
        }
        if self.bins is not None:
            out["bins"] = list(self.bins) if isinstance(self.bins, tuple) else self.bins
        return out

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ActionSet):
            return NotImplemented
        return self.to_dict() == other.to_dict()

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        return f"ActionSet({self.n} actions in a Box of shape {self.shape})"


def as_bins(bins: Any, dims: int) -> list[int]:
    """``bins`` (one whole number >= 2, or one per dimension) as one per dimension."""
    given = [bins] * dims if isinstance(bins, (int, np.integer)) and not isinstance(bins, bool) else list(bins)
    if len(given) != dims or not all(
        isinstance(b, (int, np.integer)) and not isinstance(b, bool) and 2 <= b <= MAX_ACTIONS for b in given
    ):
        raise ValueError(
            f"action_bins must be a whole number in [2, {MAX_ACTIONS}] or one per action dimension ({dims}), "
            f"got {bins!r}"
        )
    return [int(b) for b in given]
