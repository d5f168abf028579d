"""A controller someone wrote for CartPole, to distil into a tree (``cqi distill --teacher
examples.cartpole_rule:push_with_the_pole``): push the cart the way the pole is falling, looking
half a second ahead. It balances the pole for all 500 steps, but it is oblique (a sum of two
features), which an axis-aligned tree can only approximate."""

from __future__ import annotations


def push_with_the_pole(obs) -> int:
    """Push right (1) iff pole angle + 0.5 x pole angular velocity > 0, else left (0)."""
    return 1 if obs[2] + 0.5 * obs[3] > 0 else 0
