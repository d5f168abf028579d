"""Where every random number comes from: one seed, independent streams by purpose.

A seed (a non-negative integer) gives one :class:`numpy.random.SeedSequence`; each purpose
below draws from its own child of it (``SeedSequence(seed, spawn_key=(purpose,))``, which is
what ``SeedSequence(seed).spawn`` gives), so the streams are statistically independent and
using one never shifts another:

====================  =========================================================================
``TRAIN_EXPLORE``     a learner's exploration draws while training (``learn``, ``act``)
``TRAIN_ENV``         the seeds of the environment's first reset in each ``learn`` call
``EVAL_ENV``          the seed of the environment's first reset in ``evaluate``
``EVAL_EXPLORE``      ``evaluate``'s exploration draws
``PREDICT_EXPLORE``   ``predict(..., deterministic=False)`` of a learner or a ``TreePolicy``
``DISTILL_ROLLOUT``   distillation's rollouts (their resets and exploration)
``DISTILL_VALIDATE``  the seed of distillation's validation episodes
``KEEP_BEST``         the seed of the episodes ``KeepBest`` judges policies on
``RESTART``           the seeds of a procedure's restarts 1, 2, ... (restart 0 takes the seed itself)
``DERIVE_PROBE``      the random steps that derived settings are measured on
``JUDGE_EXPLORE``     the exploration draws of a ``Judge``'s episodes (``cqi.training.judge``)
``REFINE``            the search episodes and draws of ``cqi.refine`` (one child per restart)
``REFINE_VALIDATE``   the validation episodes of ``cqi.refine`` (their seeds and exploration)
====================  =========================================================================

No seed (``None``) means a fresh seed drawn from the operating system's entropy: a 63-bit
integer (at most 19 digits, small enough to read and retype, and an int64 for any consumer),
which is kept (``agent.seed``, ``Evaluation.seed``, the CLI's ``metrics.json`` and its printed
line) so that any run can be repeated exactly by passing it back. The global numpy and
``random`` generators are never used.

Exploration is epsilon-greedy from one uniform ``u`` per decision everywhere (training,
evaluation, ``predict``): explore iff ``u < epsilon``, and then ``u / epsilon``, itself uniform on
[0, 1), picks the action (``cqi.core.tree.explore_action``).
"""

from __future__ import annotations

import numpy as np

TRAIN_EXPLORE = 0
TRAIN_ENV = 1
EVAL_ENV = 2
EVAL_EXPLORE = 3
PREDICT_EXPLORE = 4
DISTILL_ROLLOUT = 5
DISTILL_VALIDATE = 6
KEEP_BEST = 7
RESTART = 8
DERIVE_PROBE = 9
JUDGE_EXPLORE = 10
REFINE = 11
REFINE_VALIDATE = 12


SEED_BITS = 63
"""Size of a drawn seed: 2**63 seeds are plenty to never repeat one, and it prints as at most 19 digits."""


def resolve_seed(seed: int | None) -> int:
    """``seed`` itself, or, when it is None, a fresh seed in [0, 2**63): 63 bits of the 128 bits
    of operating-system entropy a ``SeedSequence`` gathers (the seed is what is recorded and
    repeats the run, so the run is a function of these 63 bits alone)."""
    if seed is not None:
        return int(seed)
    state = np.random.SeedSequence().generate_state(1, np.uint64)[0]
    return int(state) >> (64 - SEED_BITS)


def stream(seed: int, purpose: int) -> np.random.Generator:
    """The generator of ``purpose`` for ``seed`` (see the module docstring)."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=(purpose,))))


def env_seed(seed: int, purpose: int) -> int:
    """One reset seed for ``purpose`` (a 31-bit integer, what ``env.reset(seed=...)`` accepts)."""
    return int(stream(seed, purpose).integers(0, 2**31 - 1))


def explore_actions(actions: np.ndarray, epsilon: float, uniforms: np.ndarray, n_actions: int) -> np.ndarray:
    """Epsilon-greedy over a batch of greedy ``actions``, one uniform each (the compiled
    ``explore_action`` rule, vectorised)."""
    random_actions = np.minimum((uniforms / epsilon * n_actions).astype(np.int64), n_actions - 1) if epsilon > 0 else 0
    return np.where(uniforms < epsilon, random_actions, actions).astype(np.int64)
