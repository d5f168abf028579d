"""cqi: interpretable decision-tree policies learnt by reinforcement learning.

The heart is Conservative Q-Improvement (Roth et al. 2019): Q-learning whose state abstraction
is a binary decision tree that grows only when a split would improve the policy.
"""

import importlib
from typing import TYPE_CHECKING, Any

from cqi.core.lazy import submodules
from cqi.core.numba_cache import drop_stale_cache

drop_stale_cache()  # before any kernel module is imported

from cqi import envs  # registers the cqi/ environments
from cqi.errors import PolicyFormatError
from cqi.version import __version__

# The rest of the API is imported when first used (PEP 562), so that a command that needs only
# part of it (``cqi show`` reads and prints a policy) does not pay for numba kernels, Gymnasium
# wrappers and matplotlib it never calls.
_LAZY = {
    "ActionSet": "cqi.core.actions",
    "CQI": "cqi.learners.cqi",
    "CQIConfig": "cqi.learners.cqi",
    "Callback": "cqi.training.callbacks",
    "ConstantSchedule": "cqi.training.schedules",
    "Distillation": "cqi.tailor.distill",
    "EpisodeLog": "cqi.training.callbacks",
    "Evaluation": "cqi.training.records",
    "Judge": "cqi.training.judge",
    "KeepBest": "cqi.training.keep_best",
    "LinearSchedule": "cqi.training.schedules",
    "Outcome": "cqi.tailor.procedure",
    "Procedure": "cqi.tailor.procedure",
    "Progress": "cqi.training.callbacks",
    "Pyeatt": "cqi.learners.pyeatt",
    "PyeattConfig": "cqi.learners.pyeatt",
    "Refinement": "cqi.tailor.refine",
    "Schedule": "cqi.training.schedules",
    "SplitSnapshots": "cqi.training.callbacks",
    "TreePolicy": "cqi.policy",
    "distill": "cqi.tailor.distill",
    "evaluate": "cqi.training.evaluation",
    "load_learner": "cqi.learners.base",
    "load_policy": "cqi.policy",
    "refine": "cqi.tailor.refine",
    "save_policy": "cqi.policy",
    "train": "cqi.tailor.procedure",
}

if TYPE_CHECKING:
    from cqi.core.actions import ActionSet
    from cqi.learners.base import load_learner
    from cqi.learners.cqi import CQI, CQIConfig
    from cqi.learners.pyeatt import Pyeatt, PyeattConfig
    from cqi.policy import TreePolicy, load_policy, save_policy
    from cqi.tailor.distill import Distillation, distill
    from cqi.tailor.procedure import Outcome, Procedure, train
    from cqi.tailor.refine import Refinement, refine
    from cqi.training.callbacks import Callback, EpisodeLog, Progress, SplitSnapshots
    from cqi.training.evaluation import evaluate
    from cqi.training.judge import Judge
    from cqi.training.keep_best import KeepBest
    from cqi.training.records import Evaluation
    from cqi.training.schedules import ConstantSchedule, LinearSchedule, Schedule


_submodule = submodules("cqi")


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        return _submodule(name)  # (cqi.learners, cqi.plots, ...: imported on first use too)
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # (found directly from now on)
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY})


__all__ = [
    "CQI",
    "ActionSet",
    "CQIConfig",
    "Callback",
    "ConstantSchedule",
    "Distillation",
    "EpisodeLog",
    "Evaluation",
    "Judge",
    "KeepBest",
    "LinearSchedule",
    "Outcome",
    "PolicyFormatError",
    "Procedure",
    "Progress",
    "Pyeatt",
    "PyeattConfig",
    "Refinement",
    "Schedule",
    "SplitSnapshots",
    "TreePolicy",
    "__version__",
    "distill",
    "envs",
    "evaluate",
    "load_learner",
    "load_policy",
    "refine",
    "save_policy",
    "train",
]
