"""Stable-Baselines3 models as teachers and from files (the ``cqi[sb3]`` extra).

Imported only when a teacher is an SB3 model or a model file is named; the core install needs
neither SB3 nor torch.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from cqi.errors import first_line
from cqi.tailor.teachers import Teacher

INSTALL = "pip install 'cqi[sb3]'"


def import_sb3() -> Any:
    try:
        import stable_baselines3
    except ImportError:
        raise ImportError(f"SB3 teachers need Stable-Baselines3: {INSTALL}") from None
    return stable_baselines3


def algorithms() -> dict[str, Any]:
    """SB3's algorithms by their lower-case names (``dqn``, ``ppo``, ``a2c``, ...)."""
    sb3 = import_sb3()
    base = sb3.common.base_class.BaseAlgorithm
    found = (getattr(sb3, name) for name in sb3.__all__)
    return {cls.__name__.lower(): cls for cls in found if isinstance(cls, type) and issubclass(cls, base)}


def load_model(path: str, algo: str, env: gym.Env) -> Any:
    """The SB3 model saved at ``path`` by the algorithm ``algo``, checked against ``env``'s spaces."""
    known = algorithms()
    if algo.lower() not in known:
        raise ValueError(f"--teacher-algo {algo!r} is not an SB3 algorithm; give one of {', '.join(sorted(known))}")
    file = Path(path)
    if not file.is_file():
        raise ValueError(f"--teacher {path}: no such model file")
    try:
        model = known[algo.lower()].load(str(file), device="cpu")
    except Exception as e:  # a zip that is not a model, a model of another algorithm, a damaged file
        first = first_line(e)
        raise ValueError(f"--teacher {path} is not an SB3 {algo.upper()} model ({type(e).__name__}: {first})") from None
    for kind in ("observation_space", "action_space"):
        mine, theirs = getattr(env, kind), getattr(model, kind)
        if not same_space(mine, theirs):
            raise ValueError(
                f"the model's {kind.replace('_', ' ')} {theirs} does not match the environment's {mine}; "
                "give the --env the model was trained on"
            )
    return model


def same_space(a: gym.Space, b: gym.Space) -> bool:
    if type(a) is not type(b):
        return False
    if isinstance(a, gym.spaces.Discrete):
        return int(a.n) == int(b.n) and int(a.start) == int(b.start)
    if isinstance(a, gym.spaces.Box):
        return a.shape == b.shape and np.array_equal(a.low, b.low) and np.array_equal(a.high, b.high)
    return a == b


def sb3_teacher(model: Any, env: gym.Env, action_set: Any = None) -> Teacher:
    """An SB3 model as a teacher: its greedy actions in batches, and, for a DQN, its Q values."""
    sb3 = import_sb3()

    def act(x: np.ndarray) -> Any:
        return model.predict(np.asarray(x, dtype=np.float32), deterministic=True)[0]

    q_values = None
    if isinstance(model, sb3.DQN):
        import torch

        def q_values(x: np.ndarray) -> np.ndarray:
            obs, _ = model.policy.obs_to_tensor(np.atleast_2d(np.asarray(x, dtype=np.float32)))
            with torch.no_grad():
                return model.q_net(obs).cpu().numpy().astype(np.float64)

    return Teacher(
        act, env, type(model).__name__, batch_act=act, q_values=q_values, batch_q=True, action_set=action_set
    )
